"""The cascaded controller flying the truth model: take-off, hold, velocity steps, limits, fleets."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

from sitl_sim.control import VELOCITY_STEP_SETTLE_S, VELOCITY_STEP_T90_S, CascadedController
from sitl_sim.physics import load_params, quat_to_euler, step, tilt_angle
from sitl_sim.types import ControlLimits, FleetTargets, FleetTruth, Horizontal, MotorState, Vertical

DT = 1.0 / 400.0
P = load_params()
LIMITS = ControlLimits()


@dataclass
class Log:
    t: np.ndarray  # (T,)
    pos: np.ndarray  # (T, N, 3)
    vel: np.ndarray
    tilt: np.ndarray  # (T, N)
    yaw: np.ndarray
    rates: np.ndarray  # (T, N, 3)
    motors: np.ndarray  # (T, N, 4)
    on_ground: np.ndarray  # (T, N)


def hovering(n: int = 1, height: float = 10.0) -> FleetTruth:
    truth = FleetTruth.at_rest(n)
    truth.pos[:, 2] = -height
    truth.on_ground[:] = False
    truth.rotor[:] = P.w_max * np.sqrt(P.hover_throttle)
    return truth


def hold_here(truth: FleetTruth) -> FleetTargets:
    targets = FleetTargets.idle(truth.pos.shape[0])
    targets.motors[:] = MotorState.FLYING
    targets.pos[:] = truth.pos
    return targets


def fly(
    truth: FleetTruth,
    targets: FleetTargets,
    seconds: float,
    limits: ControlLimits = LIMITS,
    change: Callable[[float, FleetTargets], None] | None = None,
    controller: CascadedController | None = None,
) -> Log:
    n = truth.pos.shape[0]
    ctl = controller or CascadedController(n, P)
    rows: list[tuple] = []
    for k in range(int(round(seconds / DT))):
        t = k * DT
        if change is not None:
            change(t, targets)
        cmd = ctl.update(truth, targets, limits, DT)
        step(truth, cmd, DT, P)
        rows.append(
            (
                t + DT,
                truth.pos.copy(),
                truth.vel.copy(),
                tilt_angle(truth.quat),
                quat_to_euler(truth.quat)[2],
                truth.omega.copy(),
                cmd,
                truth.on_ground.copy(),
            )
        )
    return Log(*(np.array(col) for col in zip(*rows, strict=True)))


def test_off_stops_the_rotors_and_idle_spins_them_without_lifting_off():
    truth = FleetTruth.at_rest(2)
    targets = FleetTargets.idle(2)
    targets.pos[:, 2] = -10.0  # a climb target must not matter outside FLYING
    targets.motors[:] = [MotorState.OFF, MotorState.IDLE]
    log = fly(truth, targets, 3.0)
    np.testing.assert_array_equal(log.motors[:, 0], 0.0)
    np.testing.assert_array_equal(log.motors[:, 1], P.idle_fraction)
    assert log.on_ground.all()
    np.testing.assert_array_equal(truth.pos, 0.0)
    assert truth.rotor[0].max() == 0.0 and truth.rotor[1].min() > 0.99 * P.w_idle


def test_takes_off_and_holds_a_position_target():
    truth = FleetTruth.at_rest(1)
    targets = FleetTargets.idle(1)
    targets.pos[:] = [2.0, -1.0, -5.0]

    def arm(t: float, tg: FleetTargets) -> None:
        tg.motors[:] = MotorState.IDLE if t < 0.5 else MotorState.FLYING

    log = fly(truth, targets, 9.0, change=arm)
    lifted = np.argmax(~log.on_ground[:, 0])
    assert 0.5 < log.t[lifted] < 1.0
    settled = log.t > 7.0
    err = np.linalg.norm(log.pos[settled, 0] - targets.pos[0], axis=1)
    assert err.max() < 0.1
    # the climb respects the vertical speed limit (up is negative z)
    assert log.vel[:, 0, 2].min() > -LIMITS.max_speed_up * 1.05


def test_integrators_do_not_wind_up_on_the_ground():
    truth = FleetTruth.at_rest(1)
    targets = FleetTargets.idle(1)
    targets.motors[:] = MotorState.FLYING
    targets.pos[:] = [8.0, 3.0, 0.0]  # far away but at ground level: nothing to do but wait
    ctl = CascadedController(1, P)
    log = fly(truth, targets, 3.0, controller=ctl)
    assert log.on_ground.all()
    assert not ctl.vel_i.any() and not ctl.rate_i.any()
    np.testing.assert_allclose(log.motors[-1], P.idle_fraction)  # landed: spooled down
    targets.pos[0, 2] = -3.0  # now climb: a clean take-off, no stored tilt
    log = fly(truth, targets, 1.0, controller=ctl)
    assert not log.on_ground[-1, 0]
    assert log.tilt.max() < np.radians(20.0)


def test_velocity_target_down_lands_and_spools_down():
    truth = hovering(height=3.0)
    targets = hold_here(truth)
    targets.vertical[:] = Vertical.VELOCITY
    targets.vel[:] = [0.0, 0.0, 1.0]
    log = fly(truth, targets, 6.0)
    down = np.argmax(log.on_ground[:, 0])
    assert 2.5 < log.t[down] < 4.5  # 3 m at 1 m/s after the ramp
    assert log.on_ground[down:].all()  # no bounce
    np.testing.assert_allclose(log.motors[-1], P.idle_fraction)
    assert np.abs(truth.pos[0, :2]).max() < 0.05


def test_velocity_step_north_is_a_bounded_ramp():
    truth = hovering()
    targets = hold_here(truth)
    targets.horizontal[:] = Horizontal.VELOCITY
    targets.vel[:] = [3.0, 0.0, 0.0]
    log = fly(truth, targets, 8.0)
    vn = log.vel[:, 0, 0]
    t90 = log.t[np.argmax(vn >= 2.7)]
    assert 1.0 < t90 <= VELOCITY_STEP_T90_S  # documented in sitl_sim/control.py
    after = log.t >= t90
    assert vn[after].min() >= 2.7 - 1e-9 and vn.max() <= 3.0 * 1.05
    settled = log.t >= VELOCITY_STEP_SETTLE_S
    assert np.abs(vn[settled] - 3.0).max() <= 0.05 * 3.0
    # bounded: the vehicle's acceleration stays near max_accel_xy (not a step into the tilt limit)
    accel = np.diff(vn) / DT
    assert accel.max() < 1.3 * LIMITS.max_accel_xy
    assert log.tilt.max() < np.radians(25.0)
    assert np.abs(log.vel[:, 0, 1]).max() < 0.01 and np.abs(log.pos[:, 0, 2] + 10.0).max() < 0.1


@pytest.mark.parametrize("max_tilt_deg", [30.0, 15.0])
def test_tilt_never_exceeds_max_tilt(max_tilt_deg: float):
    limits = ControlLimits(max_tilt=np.radians(max_tilt_deg))
    truth = hovering(2)
    targets = hold_here(truth)
    targets.pos[0] = [60.0, 30.0, -25.0]  # far: runs into the speed and accel limits
    targets.horizontal[1] = Horizontal.VELOCITY

    def reverse(t: float, tg: FleetTargets) -> None:
        tg.vel[1] = [10.0, 0.0, 0.0] if t < 4.0 else [-10.0, 5.0, 0.0]  # full-speed reversal

    log = fly(truth, targets, 8.0, limits, reverse)
    assert log.tilt.max() <= limits.max_tilt + np.radians(1.0)
    assert log.tilt.max() >= limits.max_tilt - np.radians(2.0)  # the limit was actually reached


def test_yaw_rate_is_tracked_and_clipped_to_max_yaw_rate():
    truth = hovering(3)
    targets = hold_here(truth)
    targets.yaw_hold[:] = False
    targets.yaw_rate[:] = [0.5, 3.0, -3.0]  # the last two are above the 90 deg/s limit
    log = fly(truth, targets, 4.0)
    steady = log.t > 2.0
    rmax = LIMITS.max_yaw_rate
    np.testing.assert_allclose(log.rates[steady, :, 2].mean(axis=0), [0.5, rmax, -rmax], rtol=0.01)
    assert np.abs(log.rates[:, :, 2]).max() <= rmax * 1.02
    # clockwise yaw rate turns the heading clockwise (yaw grows from north towards east)
    assert 0.0 < log.yaw[int(1.0 / DT), 0] < log.yaw[int(2.0 / DT), 0]
    assert np.abs(log.pos[:, :, :2]).max() < 0.05  # position held while turning


def test_yaw_hold_turns_the_short_way_at_no_more_than_max_yaw_rate():
    truth = hovering(2)
    targets = hold_here(truth)
    targets.yaw[:] = [np.radians(170.0), np.radians(-170.0)]
    limits = ControlLimits(max_yaw_rate=np.radians(60.0))
    log = fly(truth, targets, 6.0, limits)
    final = log.yaw[-1]
    np.testing.assert_allclose(np.degrees(final), [170.0, -170.0], atol=1.0)
    assert np.abs(log.rates[:, :, 2]).max() <= limits.max_yaw_rate * 1.02
    assert (log.rates[:, 0, 2] > -0.05).all() and (log.rates[:, 1, 2] < 0.05).all()  # no long way round


def test_level_and_throttle_modes():
    truth = hovering(2)
    targets = hold_here(truth)
    targets.horizontal[:] = Horizontal.LEVEL
    targets.vertical[:] = [Vertical.THROTTLE, Vertical.POSITION]
    targets.throttle[:] = P.hover_throttle + 0.1
    targets.yaw[:] = 0.5
    log = fly(truth, targets, 3.0)
    assert log.tilt.max() < np.radians(0.5)
    assert truth.pos[0, 2] < -11.0  # more than hover throttle: climbing
    assert abs(truth.pos[1, 2] + 10.0) < 0.05  # altitude hold without position hold
    np.testing.assert_allclose(log.motors[-1, 0].mean(), P.hover_throttle + 0.1, atol=1e-6)
    np.testing.assert_allclose(log.yaw[-1], 0.5, atol=0.02)


def _fleet_scenario(n: int) -> tuple[FleetTruth, FleetTargets]:
    """Fifty vehicles, every mode combination and different starting states and targets."""
    rng = np.random.default_rng(11)
    truth = hovering(n)
    truth.pos += rng.uniform(-2.0, 2.0, (n, 3))
    truth.vel = rng.uniform(-1.0, 1.0, (n, 3))
    truth.omega = rng.uniform(-0.3, 0.3, (n, 3))
    grounded = np.arange(n) % 7 == 0
    truth.pos[grounded] = 0.0
    truth.vel[grounded] = 0.0
    truth.omega[grounded] = 0.0
    truth.on_ground[grounded] = True
    targets = FleetTargets.idle(n)
    i = np.arange(n)
    targets.motors[:] = np.where(i % 11 == 5, MotorState.IDLE, np.where(i % 13 == 3, MotorState.OFF, MotorState.FLYING))
    targets.horizontal[:] = i % 3
    targets.vertical[:] = (i // 3) % 3
    targets.pos[:] = truth.pos + rng.uniform(-5.0, 5.0, (n, 3))
    targets.vel[:] = rng.uniform(-4.0, 4.0, (n, 3))
    targets.yaw_hold[:] = i % 2 == 0
    targets.yaw[:] = rng.uniform(-np.pi, np.pi, n)
    targets.yaw_rate[:] = rng.uniform(-3.0, 3.0, n)
    targets.throttle[:] = rng.uniform(0.3, 0.7, n)
    return truth, targets


def _row(obj, i: int):
    cls = type(obj)
    return cls(**{k: v[i : i + 1].copy() for k, v in vars(obj).items()})


def test_a_fleet_of_fifty_matches_its_vehicles_flown_one_at_a_time():
    n, seconds = 50, 0.3
    truth, targets = _fleet_scenario(n)
    singles = [(_row(truth, i), _row(targets, i)) for i in range(n)]
    fleet = fly(truth, targets, seconds)
    for i, (t1, g1) in enumerate(singles):
        one = fly(t1, g1, seconds)
        np.testing.assert_allclose(one.pos[:, 0], fleet.pos[:, i], rtol=1e-9, atol=1e-9, err_msg=f"vehicle {i}")
        np.testing.assert_allclose(one.motors[:, 0], fleet.motors[:, i], rtol=1e-9, atol=1e-9, err_msg=f"vehicle {i}")
        np.testing.assert_array_equal(one.on_ground[:, 0], fleet.on_ground[:, i])
    assert np.ptp(fleet.pos[-1], axis=0).min() > 1.0  # they really did different things
