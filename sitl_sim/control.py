"""An ArduCopter-like cascaded controller for a whole fleet, on (N, ...) arrays.

The cascade, as in AC_PosControl / AC_AttitudeControl / AP_MotorsMatrix:

1. Kinematic target (the "shaped" pos/vel/accel): each call moves it towards the request with
   bounded speed (max_speed_*), acceleration (max_accel_*) and jerk (JERK_XY / JERK_Z), using
   square-root controllers like ArduPilot's shape_pos_vel_accel / shape_vel_accel. A velocity
   step thus becomes a smooth ramp, a far position target a trapezoid with rounded corners.
2. Position P on (shaped pos - pos), added to the shaped velocity; velocity PI on the result,
   added to the shaped acceleration. In VELOCITY mode the shaped position integrates the shaped
   velocity, so drift is corrected as in GUIDED velocity control; a leash keeps it from running
   away when the vehicle cannot follow.
3. Thrust vector: gravity minus the commanded acceleration; horizontal part limited so the tilt
   stays within max_tilt; collective from the hover throttle with angle boost.
4. Attitude target from the thrust vector and the shaped heading; angle P -> body rates
   (with the heading rate as feed-forward) -> rate PI -> torque = I * angular accel.
5. Mixer (X frame, motor order of sitl_sim.physics): roll and pitch first, then collective,
   then yaw, each only with the headroom the previous ones left.

Velocity step, measured with the default vehicle and ControlLimits() (2.5 m/s^2, 5 m/s^3 jerk)
in tests/sitl_sim/test_control.py: 0 -> 3 m/s north from a hover reaches 90 % (2.7 m/s) after
1.53 s, never drops below it again, overshoots by 2.6 % at most and stays within 5 % of 3 m/s
from 2.48 s on. The shaped target alone needs 1.66 s to 90 %; the position P and velocity P
lead it slightly, and rotor drag (~1.1 m/s^2 at 3 m/s) is what the velocity I term then trims.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sitl_sim.physics import (
    GRAVITY,
    MOTOR_SPIN,
    PITCH_ARM,
    ROLL_ARM,
    QuadParams,
    quat_from_euler,
    quat_multiply,
)
from sitl_sim.types import ControlLimits, FleetTargets, FleetTruth, Horizontal, MotorState, Vertical

# plain ints: comparing arrays with IntEnum members goes through the enum machinery every call
_FLYING, _IDLE = int(MotorState.FLYING), int(MotorState.IDLE)
_H_POSITION, _H_LEVEL = int(Horizontal.POSITION), int(Horizontal.LEVEL)
_V_POSITION, _V_THROTTLE = int(Vertical.POSITION), int(Vertical.THROTTLE)

# the figures above, rounded up; test_control.py holds the controller to them
VELOCITY_STEP_T90_S = 1.6  # s to 90 % of a 0 -> 3 m/s step
VELOCITY_STEP_SETTLE_S = 2.6  # s until it stays within 5 %


@dataclass(frozen=True)
class Gains:
    """Gains for the default 1.5 kg vehicle (tuned in the truth model; names follow ArduCopter)."""

    jerk_xy: float = 5.0  # m/s^3, PSC_JERK_XY: with 2.5 m/s^2 a 0.5 s ramp into full acceleration
    jerk_z: float = 5.0  # m/s^3, PSC_JERK_Z
    pos_xy_p: float = 1.0  # 1/s, PSC_POSXY_P
    vel_xy_p: float = 2.0  # 1/s, PSC_VELXY_P
    vel_xy_i: float = 1.0  # 1/s^2, PSC_VELXY_I: trims rotor drag and wind
    vel_xy_imax: float = 4.0  # m/s^2: enough for ~10 m/s of wind at this drag
    pos_z_p: float = 1.0  # 1/s, PSC_POSZ_P
    vel_z_p: float = 5.0  # 1/s, PSC_VELZ_P
    vel_z_i: float = 2.0  # 1/s^2: trims the hover-throttle estimate and vertical drag
    vel_z_imax: float = 4.0  # m/s^2
    leash_xy: float = 2.0  # m: the shaped position waits for a vehicle further behind than this
    leash_z: float = 1.0  # m
    ang_rp_p: float = 6.0  # 1/s, ATC_ANG_RLL_P / ATC_ANG_PIT_P: ~1/3 of the rate-loop bandwidth
    ang_y_p: float = 3.0  # 1/s, ATC_ANG_YAW_P
    rate_rp_max: float = 3.5  # rad/s (200 deg/s), ATC_RATE_R_MAX / ATC_RATE_P_MAX
    rate_rp_p: float = 15.0  # 1/s: with the 0.04 s motor lag, ~60 deg phase margin
    rate_rp_i: float = 10.0  # 1/s^2: removes steady torque offsets within ~0.5 s
    rate_y_p: float = 8.0  # 1/s: yaw authority (drag torque) is an order of magnitude below roll
    rate_y_i: float = 4.0  # 1/s^2
    rate_imax: float = 10.0  # rad/s^2
    yaw_accel_max: float = 3.0  # rad/s^2, ATC_ACCEL_Y_MAX: ~40 % of the yaw authority at hover
    input_tc: float = 0.15  # s, ATC_INPUT_TC: how softly the heading rate approaches its request
    yaw_err_max: float = 0.5  # rad: the heading target waits for a vehicle that lags more than this
    min_lift: float = 0.2  # fraction of g: the least upward specific force ever asked (keeps the thrust axis)


def sqrt_controller(error: np.ndarray, p: float, second_ord_lim: float, dt: float) -> np.ndarray:
    """ArduPilot's square-root controller: p * error near zero, sqrt(2 a |e|) far out, no overshoot in dt."""
    mag = np.abs(error)
    linear_dist = second_ord_lim / (p * p)
    far = np.sign(error) * np.sqrt(2.0 * second_ord_lim * np.maximum(mag - 0.5 * linear_dist, 0.0))
    out = np.where(mag > linear_dist, far, p * error)
    return _clip(out, -mag / dt, mag / dt)


def _sqrt_rate_bias(error: np.ndarray, rate_cmd: np.ndarray, rate: np.ndarray, p: float, lim: float) -> np.ndarray:
    """How fast sqrt_controller's output is changing while closing at `rate` (its chain rule).

    Adding it (divided by the inner gain) to the command cancels the inner loop's lag, which is
    what lets the jerk-limited trajectory stop on the target instead of overshooting.
    """
    linear_dist = lim / (p * p)
    slope = np.where(np.abs(error) <= linear_dist, p, lim / np.maximum(np.abs(rate_cmd), 1e-9))
    return np.where(rate_cmd * rate > 0.0, -slope * rate, 0.0)


def _clip(x: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float) -> np.ndarray:
    # np.clip costs twice as much on small arrays
    return np.minimum(np.maximum(x, lo), hi)


def _norm2(v: np.ndarray) -> np.ndarray:
    """Lengths of the rows of an (N, 2) array."""
    return np.hypot(v[:, 0], v[:, 1])


def _limit_norm(v: np.ndarray, limit: np.ndarray | float) -> np.ndarray:
    """Rows of an (N, 2) array shortened to at most `limit`."""
    scale = np.minimum(1.0, limit / np.maximum(_norm2(v), 1e-12))
    return v * scale[:, None]


def _wrap_pi(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class CascadedController:
    """One controller state per vehicle; update() maps truth + targets to motor commands (N, 4)."""

    def __init__(self, n: int, params: QuadParams, gains: Gains | None = None):
        self.n = n
        self.params = params
        self.gains = gains or Gains()
        self._inertia = np.asarray(params.inertia)
        g = self.gains
        self._kp_angle = np.array([g.ang_rp_p, g.ang_rp_p, g.ang_y_p])
        self._kp_rate = np.array([g.rate_rp_p, g.rate_rp_p, g.rate_y_p])
        self._ki_rate = np.array([g.rate_rp_i, g.rate_rp_i, g.rate_y_i])
        # mixer scales: motor command per N m of torque (thrust is linear in the command)
        thrust_per_cmd = params.k_thrust * params.w_max**2
        self._cmd_per_roll = 1.0 / (params.arm_length * thrust_per_cmd * np.sum(ROLL_ARM**2))
        self._cmd_per_pitch = 1.0 / (params.arm_length * thrust_per_cmd * np.sum(PITCH_ARM**2))
        self._cmd_per_yaw = 1.0 / (params.k_torque / params.k_thrust * thrust_per_cmd * np.sum(MOTOR_SPIN**2))
        self.hover_throttle = params.hover_throttle
        # the kinematic target
        self.pos_s = np.zeros((n, 3))
        self.vel_s = np.zeros((n, 3))
        self.acc_s = np.zeros((n, 3))
        self.yaw_s = np.zeros(n)
        self.yaw_rate_s = np.zeros(n)
        self.yaw_accel_s = np.zeros(n)
        # integrators
        self.vel_i = np.zeros((n, 3))
        self.rate_i = np.zeros((n, 3))
        self._started = False

    # --- state resets ---------------------------------------------------------------------------

    def _reset_xy(self, mask: np.ndarray, truth: FleetTruth) -> None:
        if not mask.any():
            return
        self.pos_s[mask, :2] = truth.pos[mask, :2]
        self.vel_s[mask, :2] = truth.vel[mask, :2]
        self.acc_s[mask, :2] = 0.0
        self.vel_i[mask, :2] = 0.0

    def _reset_z(self, mask: np.ndarray, truth: FleetTruth) -> None:
        if not mask.any():
            return
        self.pos_s[mask, 2] = truth.pos[mask, 2]
        self.vel_s[mask, 2] = truth.vel[mask, 2]
        self.acc_s[mask, 2] = 0.0
        self.vel_i[mask, 2] = 0.0

    # --- 1. kinematic target ----------------------------------------------------------------------

    def _shape_xy(self, targets: FleetTargets, limits: ControlLimits, dt: float) -> None:
        g = self.gains
        k_v = g.jerk_xy / limits.max_accel_xy
        amax = limits.max_accel_xy
        vel_ff = _limit_norm(targets.vel[:, :2], limits.max_speed_xy)
        pos_s, vel_s = self.pos_s[:, :2], self.vel_s[:, :2]

        position = targets.horizontal == _H_POSITION
        acc_target = np.zeros((self.n, 2))
        # Each branch runs only when some vehicle needs it: fleets mostly fly one mode at a time.
        if position.any():
            # a velocity correction towards the target position on top of the feed-forward
            err = targets.pos[:, :2] - pos_s
            dist = _norm2(err)
            unit = err / np.maximum(dist, 1e-12)[:, None]
            corr = sqrt_controller(dist, k_v, amax, dt)
            closing = np.einsum("ni,ni->n", vel_s - vel_ff, unit)
            corr = np.minimum(corr + _sqrt_rate_bias(dist, corr, closing, k_v, amax) / k_v, limits.max_speed_xy)
            vel_pos = _limit_norm(vel_ff + unit * corr[:, None], limits.max_speed_xy)
            acc_target = _limit_norm((vel_pos - vel_s) * np.asarray(k_v)[..., None], amax)  # k_v: scalar or (N,)
        if not position.all():
            # the square-root controller on the velocity error eases into and out of the ramp
            verr = vel_ff - vel_s
            vmag = _norm2(verr)
            acc_vel = verr * (sqrt_controller(vmag, k_v, g.jerk_xy, dt) / np.maximum(vmag, 1e-12))[:, None]
            acc_target = np.where(position[:, None], acc_target, _limit_norm(acc_vel, amax))
        acc = self.acc_s[:, :2] + _limit_norm(acc_target - self.acc_s[:, :2], g.jerk_xy * dt)
        self.acc_s[:, :2] = acc
        self.pos_s[:, :2] += vel_s * dt + 0.5 * acc * dt * dt
        self.vel_s[:, :2] = _limit_norm(vel_s + acc * dt, limits.max_speed_xy)

    def _shape_z(self, targets: FleetTargets, limits: ControlLimits, dt: float) -> None:
        g = self.gains
        amax = limits.max_accel_z
        k_v = g.jerk_z / amax
        vmin, vmax = -limits.max_speed_up, limits.max_speed_down  # NED: up is negative
        vel_ff = _clip(targets.vel[:, 2], vmin, vmax)
        pos_s, vel_s = self.pos_s[:, 2], self.vel_s[:, 2]

        position = targets.vertical == _V_POSITION
        acc_target = np.zeros(self.n)
        if position.any():
            err = targets.pos[:, 2] - pos_s
            corr = sqrt_controller(err, k_v, amax, dt)
            corr = corr + _sqrt_rate_bias(err, corr, vel_s - vel_ff, k_v, amax) / k_v
            vel_pos = _clip(vel_ff + corr, vmin, vmax)
            acc_target = _clip((vel_pos - vel_s) * k_v, -amax, amax)
        if not position.all():
            acc_vel = _clip(sqrt_controller(vel_ff - vel_s, k_v, g.jerk_z, dt), -amax, amax)
            acc_target = np.where(position, acc_target, acc_vel)
        acc = self.acc_s[:, 2] + _clip(acc_target - self.acc_s[:, 2], -g.jerk_z * dt, g.jerk_z * dt)
        self.acc_s[:, 2] = acc
        self.pos_s[:, 2] += vel_s * dt + 0.5 * acc * dt * dt
        self.vel_s[:, 2] = _clip(vel_s + acc * dt, vmin, vmax)

    def _shape_yaw(self, targets: FleetTargets, limits: ControlLimits, yaw: np.ndarray, dt: float) -> None:
        g = self.gains
        rmax = limits.max_yaw_rate
        hold = sqrt_controller(_wrap_pi(targets.yaw - self.yaw_s), g.ang_y_p, g.yaw_accel_max, dt)
        request = _clip(np.where(targets.yaw_hold, hold, targets.yaw_rate), -rmax, rmax)
        # ArduPilot's input shaping: approach the requested rate with time constant ATC_INPUT_TC,
        # never faster than the yaw acceleration limit; easing in keeps the motor lag from overshooting
        accel = _clip((request - self.yaw_rate_s) / g.input_tc, -g.yaw_accel_max, g.yaw_accel_max)
        rate = _clip(self.yaw_rate_s + accel * dt, -rmax, rmax)
        self.yaw_accel_s = (rate - self.yaw_rate_s) / dt
        self.yaw_rate_s = rate
        lag = _clip(_wrap_pi(self.yaw_s + self.yaw_rate_s * dt - yaw), -g.yaw_err_max, g.yaw_err_max)
        self.yaw_s = _wrap_pi(yaw + lag)

    # --- the update -------------------------------------------------------------------------------

    def update(self, truth: FleetTruth, targets: FleetTargets, limits: ControlLimits, dt: float) -> np.ndarray:
        """Motor commands (N, 4) in 0..1 for this physics step."""
        g, p = self.gains, self.params
        n = self.n
        motors = np.asarray(targets.motors)
        flying = motors == _FLYING
        airborne = flying & ~truth.on_ground
        q = truth.quat
        yaw = np.arctan2(2.0 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1.0 - 2.0 * (q[:, 2] ** 2 + q[:, 3] ** 2))
        # the earth's down axis in body axes (the last row of body -> NED): heading rate feed-forward and tilt
        down_b = np.empty((n, 3))
        down_b[:, 0] = 2.0 * (q[:, 1] * q[:, 3] - q[:, 0] * q[:, 2])
        down_b[:, 1] = 2.0 * (q[:, 2] * q[:, 3] + q[:, 0] * q[:, 1])
        down_b[:, 2] = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2)

        # Outside flight everything follows the vehicle, so entering flight is bumpless.
        if not self._started:
            self._reset_xy(np.ones(n, dtype=bool), truth)
            self._reset_z(np.ones(n, dtype=bool), truth)
            self.yaw_s = yaw.copy()
            self._started = True
        level = targets.horizontal == _H_LEVEL
        self._reset_xy(~airborne | level, truth)
        self._reset_z(~flying | (targets.vertical == _V_THROTTLE), truth)
        grounded = ~airborne
        if grounded.any():
            self.yaw_s = np.where(grounded, yaw, self.yaw_s)
            self.yaw_rate_s[grounded] = 0.0
            self.rate_i[grounded] = 0.0
            self.vel_i[grounded] = 0.0

        self._shape_xy(targets, limits, dt)
        self._shape_z(targets, limits, dt)
        self._shape_yaw(targets, limits, yaw, dt)
        # On the ground the vertical target may climb but not dig in.
        sunk = flying & truth.on_ground & (self.pos_s[:, 2] >= truth.pos[:, 2])
        if sunk.any():
            self.pos_s[sunk, 2] = truth.pos[sunk, 2]
            self.vel_s[sunk, 2] = np.minimum(self.vel_s[sunk, 2], 0.0)
            self.acc_s[sunk, 2] = np.minimum(self.acc_s[sunk, 2], 0.0)

        # --- 2. position P, velocity PI ----------------------------------------------------------
        pos_err = self.pos_s - truth.pos
        pos_err[:, :2] = _limit_norm(pos_err[:, :2], g.leash_xy)
        pos_err[:, 2] = _clip(pos_err[:, 2], -g.leash_z, g.leash_z)
        self.pos_s = truth.pos + pos_err
        vel_cmd = self.vel_s.copy()
        vel_cmd[:, :2] += g.pos_xy_p * pos_err[:, :2]
        vel_cmd[:, 2] += g.pos_z_p * pos_err[:, 2]
        vel_err = vel_cmd - truth.vel
        acc_cmd = self.acc_s.copy()
        acc_cmd[:, :2] += g.vel_xy_p * vel_err[:, :2] + self.vel_i[:, :2]
        acc_cmd[:, 2] += g.vel_z_p * vel_err[:, 2] + self.vel_i[:, 2]

        # --- 3. thrust vector ---------------------------------------------------------------------
        throttle_mode = targets.vertical == _V_THROTTLE
        lift = np.maximum(GRAVITY - acc_cmd[:, 2], g.min_lift * GRAVITY)  # upward specific force
        lift_att = np.where(throttle_mode, GRAVITY, lift)  # the pilot's throttle: lean as if in balance
        acc_xy_max = lift_att * np.tan(limits.max_tilt)
        acc_xy = np.where(level[:, None], 0.0, _limit_norm(acc_cmd[:, :2], acc_xy_max))
        xy_saturated = _norm2(acc_cmd[:, :2]) > acc_xy_max

        cos_tilt = np.maximum(down_b[:, 2], 0.5)  # ArduPilot's angle boost, capped at 60 degrees
        collective = np.where(throttle_mode, targets.throttle, self.hover_throttle * lift / GRAVITY / cos_tilt)
        # landed and not asked to climb: spool down to idle as ArduCopter's land detector does,
        # instead of balancing the weight exactly and hopping on rounding errors
        collective = np.where(sunk, p.idle_fraction, collective)

        # --- 4. attitude and rates ---------------------------------------------------------------
        cy, sy = np.cos(self.yaw_s), np.sin(self.yaw_s)
        acc_fwd = acc_xy[:, 0] * cy + acc_xy[:, 1] * sy
        acc_right = -acc_xy[:, 0] * sy + acc_xy[:, 1] * cy
        pitch_t = np.arctan(-acc_fwd / lift_att)
        roll_t = np.arctan(acc_right * np.cos(pitch_t) / lift_att)
        q_t = quat_from_euler(roll_t, pitch_t, self.yaw_s)
        q_conj = truth.quat * np.array([1.0, -1.0, -1.0, -1.0])
        q_err = quat_multiply(q_conj, q_t)
        q_err *= np.where(q_err[:, :1] < 0.0, -1.0, 1.0)  # the short way round
        vec_norm = np.sqrt(np.einsum("ni,ni->n", q_err[:, 1:], q_err[:, 1:]))
        angle = 2.0 * np.arctan2(vec_norm, q_err[:, 0])
        att_err = q_err[:, 1:] * (angle / np.maximum(vec_norm, 1e-12))[:, None]  # body rotation vector

        rate_cmd = att_err * self._kp_angle
        rate_cmd += down_b * self.yaw_rate_s[:, None]  # heading rate, earth down axis in body
        rate_cmd[:, :2] = _clip(rate_cmd[:, :2], -g.rate_rp_max, g.rate_rp_max)
        rate_cmd[:, 2] = _clip(rate_cmd[:, 2], -limits.max_yaw_rate, limits.max_yaw_rate)
        rate_err = rate_cmd - truth.omega
        # the heading's angular acceleration as feed-forward, so the I term need not learn the ramps
        ang_acc = self._kp_rate * rate_err + self.rate_i + down_b * self.yaw_accel_s[:, None]
        torque = ang_acc * self._inertia
        torque[sunk] = 0.0  # spooled down on the ground: nothing to steer

        # --- 5. mixer ------------------------------------------------------------------------------
        u_min = p.idle_fraction
        roll_cmd, pitch_cmd = torque[:, 0] * self._cmd_per_roll, torque[:, 1] * self._cmd_per_pitch
        rp = np.outer(roll_cmd, ROLL_ARM) + np.outer(pitch_cmd, PITCH_ARM)
        span = rp.max(axis=1) - rp.min(axis=1)
        rp_scale = np.minimum(1.0, (1.0 - u_min) / np.maximum(span, 1e-12))
        rp *= rp_scale[:, None]
        thr = _clip(collective, u_min - rp.min(axis=1), 1.0 - rp.max(axis=1))
        base = thr[:, None] + rp
        ccw = MOTOR_SPIN > 0
        up_room = np.where(ccw, 1.0 - base, base - u_min).min(axis=1)
        down_room = np.where(ccw, base - u_min, 1.0 - base).min(axis=1)
        yaw_cmd = torque[:, 2] * self._cmd_per_yaw
        yaw_out = _clip(yaw_cmd, -down_room, up_room)
        out = base + np.outer(yaw_out, MOTOR_SPIN)

        # --- integrators: only in the air, and frozen where their output is being cut off ---------
        grow_xy = airborne & ~xy_saturated & ~level
        self.vel_i[:, :2] = np.where(
            grow_xy[:, None],
            _limit_norm(self.vel_i[:, :2] + g.vel_xy_i * vel_err[:, :2] * dt, g.vel_xy_imax),
            self.vel_i[:, :2],
        )
        grow_z = airborne & ~throttle_mode & (np.abs(thr - collective) < 1e-9)
        vel_i_z = _clip(self.vel_i[:, 2] + g.vel_z_i * vel_err[:, 2] * dt, -g.vel_z_imax, g.vel_z_imax)
        self.vel_i[:, 2] = np.where(grow_z, vel_i_z, self.vel_i[:, 2])
        rp_free = airborne & (rp_scale >= 1.0)
        grow_rate = np.column_stack((rp_free, rp_free, airborne & (np.abs(yaw_out - yaw_cmd) < 1e-12)))
        rate_i = _clip(self.rate_i + self._ki_rate * rate_err * dt, -g.rate_imax, g.rate_imax)
        self.rate_i = np.where(grow_rate, rate_i, self.rate_i)

        out = np.where(flying[:, None], out, 0.0)
        out = np.where((motors == _IDLE)[:, None], u_min, out)
        return _clip(out, 0.0, 1.0)
