"""The quadrotor truth model: 6-DOF rigid bodies for a whole fleet, stepped on (N, ...) arrays.

Nothing here knows about the controller: it turns motor commands, wind and gravity into the
next FleetTruth. Frames as in sitl_sim.types: earth NED (z down, the ground is z >= 0), body
FRD, quaternions (w, x, y, z) rotating body vectors into NED.

Motor numbering (ArduCopter QUAD X, seen from above, nose up the page):

    3 (CW)   1 (CCW)         1 front-right, spins counter-clockwise
         \\ /                 2 rear-left,   spins counter-clockwise
          X                  3 front-left,  spins clockwise
         / \\                 4 rear-right,  spins clockwise
    2 (CCW)  4 (CW)

The air's drag on a counter-clockwise rotor is a clockwise torque, which its motor passes on to
the frame: more speed on motors 1 and 2 yaws the vehicle clockwise, i.e. positive yaw (nose
towards east).

Motor command: 0..1, ArduCopter's motor output after its thrust linearisation (MOT_THST_EXPO),
so the steady-state thrust is linear in the command: T = k_thrust * w^2 with
w = w_max * sqrt(command). 0 stops the rotor; idle_fraction is the armed idle.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sitl_sim.types import FleetTruth

GRAVITY = 9.80665  # m/s^2, the value FleetTruth.at_rest uses
DEFAULT_PARAMS = Path(__file__).resolve().parent / "params" / "quadrotor.yaml"

_S = np.sqrt(0.5)
# Rotor positions in body FRD divided by the arm length, in motor order 1..4.
MOTOR_XY = np.array([[_S, _S], [-_S, -_S], [_S, -_S], [-_S, _S]])
# +1 counter-clockwise (its drag torque on the frame is +z body, clockwise seen from above), -1 clockwise.
MOTOR_SPIN = np.array([1.0, 1.0, -1.0, -1.0])
# Torque per newton of rotor thrust, per unit arm length: thrust along -z at (x, y) gives
# r x F = (-y T, x T, 0), so rotors on the left roll right and rotors in front pitch the nose up.
ROLL_ARM = -MOTOR_XY[:, 1]
PITCH_ARM = MOTOR_XY[:, 0]


@dataclass(frozen=True)
class QuadParams:
    """One airframe's physical constants; the fleet shares them (see params/quadrotor.yaml)."""

    mass: float  # kg
    inertia: tuple[float, float, float]  # kg m^2, body x y z (diagonal)
    arm_length: float  # m
    k_thrust: float  # N/(rad/s)^2 per rotor
    k_torque: float  # N m/(rad/s)^2 per rotor
    w_max: float  # rad/s
    idle_fraction: float  # motor command at armed idle
    tau_motor: float  # s
    rotor_drag: float  # N/(m/s)/(rad/s) per rotor
    drag_linear: tuple[float, float, float]  # N/(m/s), body x y z
    drag_quadratic: tuple[float, float, float]  # N/(m/s)^2, body x y z

    @property
    def max_thrust(self) -> float:
        """N, all four rotors at full command."""
        return 4.0 * self.k_thrust * self.w_max**2

    @property
    def hover_throttle(self) -> float:
        """The motor command whose thrust balances the weight (thrust is linear in it)."""
        return self.mass * GRAVITY / self.max_thrust

    @property
    def w_idle(self) -> float:
        return self.w_max * float(np.sqrt(self.idle_fraction))


_VECTOR_KEYS = ("inertia", "drag_linear", "drag_quadratic")
_MAY_BE_ZERO = ("rotor_drag", "idle_fraction")


def _read_yaml(path: Path) -> dict[str, Any]:
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of parameter names to values")
    known = {f.name for f in dataclasses.fields(QuadParams)}
    for key in data:
        if key not in known:
            raise ValueError(f"{path}: unknown key {key!r} (known: {', '.join(sorted(known))})")
    return data


def _coerce(key: str, value: Any, path: Path) -> float | tuple[float, float, float]:
    try:
        if key in _VECTOR_KEYS:
            vec = tuple(float(v) for v in value)
            if len(vec) != 3:
                raise ValueError
            if any(v < 0 for v in vec) or (key == "inertia" and min(vec) <= 0):
                raise ValueError
            return vec  # type: ignore[return-value]
        scalar = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {key} = {value!r} is not a valid value") from None
    if scalar < 0 or (scalar == 0 and key not in _MAY_BE_ZERO):
        raise ValueError(f"{path}: {key} = {value!r} must be {'non-negative' if key in _MAY_BE_ZERO else 'positive'}")
    return scalar


def load_params(path: str | Path | None = None) -> QuadParams:
    """The bundled defaults, overridden key by key by `path` when given; unknown keys are refused."""
    values = {key: _coerce(key, v, DEFAULT_PARAMS) for key, v in _read_yaml(DEFAULT_PARAMS).items()}
    if path is not None:
        path = Path(path)
        values.update({key: _coerce(key, v, path) for key, v in _read_yaml(path).items()})
    missing = {f.name for f in dataclasses.fields(QuadParams)} - values.keys()
    if missing:
        raise ValueError(f"{DEFAULT_PARAMS}: missing {', '.join(sorted(missing))}")
    if not values["idle_fraction"] < 1.0:  # type: ignore[operator]
        raise ValueError(f"{path or DEFAULT_PARAMS}: idle_fraction must be below 1")
    return QuadParams(**values)  # type: ignore[arg-type]


# --- quaternion helpers, (N, 4) w x y z, shared with the controller ---------------------------


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices body -> NED."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b, row by row."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    out = np.empty((a.shape[0], 4))
    out[:, 0] = aw * bw - ax * bx - ay * by - az * bz
    out[:, 1] = aw * bx + ax * bw + ay * bz - az * by
    out[:, 2] = aw * by - ax * bz + ay * bw + az * bx
    out[:, 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Unit quaternions of the rotations by the rotation vectors v (N, 3)."""
    angle = np.sqrt(np.einsum("ni,ni->n", v, v))
    out = np.empty((v.shape[0], 4))
    out[:, 0] = np.cos(0.5 * angle)
    # sin(a/2)/a stays finite at a = 0 through sinc
    out[:, 1:] = v * (0.5 * np.sinc(angle / (2.0 * np.pi)))[:, None]
    return out


def quat_from_euler(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """ZYX (yaw, then pitch, then roll) Euler angles to quaternions, as ArduPilot's from_euler."""
    cr, sr = np.cos(0.5 * roll), np.sin(0.5 * roll)
    cp, sp = np.cos(0.5 * pitch), np.sin(0.5 * pitch)
    cy, sy = np.cos(0.5 * yaw), np.sin(0.5 * yaw)
    out = np.empty((roll.shape[0], 4))
    out[:, 0] = cr * cp * cy + sr * sp * sy
    out[:, 1] = sr * cp * cy - cr * sp * sy
    out[:, 2] = cr * sp * cy + sr * cp * sy
    out[:, 3] = cr * cp * sy - sr * sp * cy
    return out


def quat_to_euler(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, yaw) in rad, ZYX; yaw clockwise from north in (-pi, pi]."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def tilt_angle(q: np.ndarray) -> np.ndarray:
    """Angle between body z and the vertical, rad."""
    return np.arccos(np.clip(1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1.0, 1.0))


def _level(q: np.ndarray) -> np.ndarray:
    """The same heading with roll = pitch = 0."""
    yaw = quat_to_euler(q)[2]
    out = np.zeros_like(q)
    out[:, 0] = np.cos(0.5 * yaw)
    out[:, 3] = np.sin(0.5 * yaw)
    return out


# --- the step ---------------------------------------------------------------------------------


def step(
    truth: FleetTruth,
    motor_cmd: np.ndarray,
    dt: float,
    params: QuadParams,
    wind_ned: np.ndarray | None = None,
) -> None:
    """Advance every vehicle by dt (semi-implicit Euler), in place; deterministic.

    wind_ned is the air's velocity (N, 3) NED, m/s; None means still air.
    """
    n = truth.pos.shape[0]
    cmd = np.clip(np.asarray(motor_cmd, dtype=float), 0.0, 1.0)
    if cmd.shape != (n, 4):
        raise ValueError(f"motor_cmd has shape {cmd.shape}, expected ({n}, 4)")

    # Exact discretisation of the first-order lag: stable for any dt.
    w_target = params.w_max * np.sqrt(cmd)
    truth.rotor += (w_target - truth.rotor) * (1.0 - np.exp(-dt / params.tau_motor))
    w = truth.rotor
    w2 = w * w
    thrust = params.k_thrust * w2  # (N, 4)

    rot = quat_to_rotmat(truth.quat)
    air = truth.vel if wind_ned is None else truth.vel - wind_ned
    air_b = np.einsum("nji,nj->ni", rot, air)  # R^T: NED -> body

    # Forces in body FRD, without gravity: what the IMU feels.
    force_b = -(np.asarray(params.drag_linear) + np.asarray(params.drag_quadratic) * np.abs(air_b)) * air_b
    force_b[:, 2] -= thrust.sum(axis=1)
    # Induced (rotor) drag: each disc sheds momentum in proportion to its speed and the in-plane airspeed.
    force_b[:, :2] -= (params.rotor_drag * w.sum(axis=1))[:, None] * air_b[:, :2]
    specific_b = force_b / params.mass
    accel_ned = np.einsum("nij,nj->ni", rot, specific_b)
    accel_ned[:, 2] += GRAVITY

    torque = np.empty((n, 3))
    torque[:, 0] = params.arm_length * thrust @ ROLL_ARM
    torque[:, 1] = params.arm_length * thrust @ PITCH_ARM
    torque[:, 2] = params.k_torque * w2 @ MOTOR_SPIN
    ixx, iyy, izz = params.inertia
    p, q, r = truth.omega[:, 0], truth.omega[:, 1], truth.omega[:, 2]
    # Euler's equations for a diagonal inertia: I w' = tau - w x I w
    omega_dot = np.empty((n, 3))
    omega_dot[:, 0] = (torque[:, 0] - (izz - iyy) * q * r) / ixx
    omega_dot[:, 1] = (torque[:, 1] - (ixx - izz) * r * p) / iyy
    omega_dot[:, 2] = (torque[:, 2] - (iyy - ixx) * p * q) / izz

    # The ground holds a grounded vehicle until the net force points up.
    grounded = truth.on_ground & (accel_ned[:, 2] >= 0.0)
    flying = ~grounded

    truth.omega = np.where(flying[:, None], truth.omega + omega_dot * dt, 0.0)
    quat = quat_multiply(truth.quat, quat_from_rotvec(truth.omega * dt))
    quat /= np.sqrt(np.einsum("ni,ni->n", quat, quat))[:, None]
    truth.vel = np.where(flying[:, None], truth.vel + accel_ned * dt, 0.0)
    truth.pos = truth.pos + truth.vel * dt
    truth.accel_body = specific_b

    # Touchdown (or still resting): no sinking, no bounce, no sliding, no tipping.
    on_ground = truth.pos[:, 2] >= 0.0
    if on_ground.any():
        truth.pos[on_ground, 2] = 0.0
        truth.vel[on_ground] = 0.0
        truth.omega[on_ground] = 0.0
        quat[on_ground] = _level(quat[on_ground])
        # the ground's reaction makes the IMU read exactly -g on body z
        truth.accel_body[on_ground] = (0.0, 0.0, -GRAVITY)
    truth.quat = quat
    truth.on_ground = on_ground
