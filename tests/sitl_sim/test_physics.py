"""The truth model on its own: ground contact, hover balance, free fall, torque signs, wind, params."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sitl_sim import physics
from sitl_sim.physics import GRAVITY, load_params, quat_to_euler, step
from sitl_sim.types import FleetTruth
from sitl_sim.wind import Wind

DT = 1.0 / 400.0
P = load_params()


def airborne(n: int = 1, height: float = 20.0, command: float | None = None) -> FleetTruth:
    """Vehicles in the air, rotors already spinning at `command` (hover by default)."""
    truth = FleetTruth.at_rest(n)
    truth.pos[:, 2] = -height
    truth.on_ground[:] = False
    truth.rotor[:] = P.w_max * np.sqrt(P.hover_throttle if command is None else command)
    return truth


def run(truth: FleetTruth, cmd: np.ndarray | float, seconds: float, wind: np.ndarray | None = None) -> None:
    motor = np.broadcast_to(np.asarray(cmd, dtype=float), (truth.pos.shape[0], 4))
    for _ in range(int(round(seconds / DT))):
        step(truth, motor, DT, P, wind)


def test_default_vehicle_is_a_realistic_quad():
    assert P.mass == pytest.approx(1.5)
    assert 0.4 <= P.hover_throttle <= 0.5
    assert 2.0 <= P.max_thrust / (P.mass * GRAVITY) <= 2.5
    assert P.idle_fraction * P.max_thrust < P.mass * GRAVITY  # idle never lifts off


def test_rests_on_the_ground_at_idle_without_drifting():
    truth = FleetTruth.at_rest(3)
    wind = np.array([[0.0, 0.0, 0.0], [6.0, -3.0, 0.0], [0.0, 8.0, 1.0]])  # friction holds it in wind too
    run(truth, P.idle_fraction, 10.0, wind)
    assert truth.on_ground.all()
    np.testing.assert_array_equal(truth.pos, 0.0)
    np.testing.assert_array_equal(truth.vel, 0.0)
    np.testing.assert_allclose(truth.quat, [[1.0, 0.0, 0.0, 0.0]] * 3, atol=1e-12)
    np.testing.assert_allclose(truth.accel_body, [[0.0, 0.0, -GRAVITY]] * 3, atol=1e-12)
    np.testing.assert_allclose(truth.rotor, P.w_idle, rtol=1e-6)


def test_hover_throttle_balances_gravity():
    truth = airborne()
    run(truth, P.hover_throttle, 2.0)
    assert abs(truth.pos[0, 2] + 20.0) < 1e-6
    np.testing.assert_allclose(truth.vel, 0.0, atol=1e-9)
    np.testing.assert_allclose(truth.accel_body[0], [0.0, 0.0, -GRAVITY], atol=1e-9)


def test_free_fall_with_motors_off_accelerates_at_g():
    truth = airborne(command=0.0)
    truth.rotor[:] = 0.0
    run(truth, 0.0, 0.1)  # short: at 1 m/s the air friction is 0.16 N, 1 % of the weight
    assert truth.vel[0, 2] == pytest.approx(GRAVITY * 0.1, rel=5e-3)
    np.testing.assert_allclose(truth.vel[0, :2], 0.0, atol=1e-12)
    # an IMU in free fall reads nothing but that friction
    assert np.abs(truth.accel_body).max() < 0.02 * GRAVITY


def test_lift_off_and_touchdown_set_on_ground():
    truth = FleetTruth.at_rest(1)
    run(truth, P.hover_throttle * 0.99, 1.0)  # just below the weight: stays put
    assert truth.on_ground[0] and truth.pos[0, 2] == 0.0
    run(truth, 0.6, 1.0)
    assert not truth.on_ground[0] and truth.pos[0, 2] < -0.5
    for _ in range(int(10.0 / DT)):  # sink back at slightly less than hover thrust
        step(truth, np.full((1, 4), P.hover_throttle * 0.9), DT, P)
        if truth.on_ground[0]:
            break
    assert truth.on_ground[0]
    assert truth.pos[0, 2] == 0.0 and not truth.vel.any()  # no sinking, no bounce
    run(truth, P.hover_throttle * 0.9, 1.0)
    assert truth.on_ground[0] and truth.pos[0, 2] == 0.0


def test_touchdown_levels_the_attitude():
    truth = airborne(height=0.5, command=0.3)
    truth.quat[:] = physics.quat_from_euler(np.array([0.2]), np.array([-0.1]), np.array([1.0]))
    run(truth, 0.3, 2.0)
    assert truth.on_ground[0]
    roll, pitch, yaw = quat_to_euler(truth.quat)
    assert abs(roll[0]) < 1e-12 and abs(pitch[0]) < 1e-12
    assert yaw[0] == pytest.approx(1.0, abs=0.05)  # heading kept


def test_more_speed_on_the_ccw_rotors_yaws_clockwise():
    """Motors 1 and 2 spin counter-clockwise: their drag turns the frame clockwise (positive yaw)."""
    truth = airborne()
    cmd = np.full((1, 4), P.hover_throttle)
    cmd[0, :2] += 0.05
    cmd[0, 2:] -= 0.05  # same total thrust, no roll or pitch
    run(truth, cmd, 0.5)
    assert truth.omega[0, 2] > 0.1
    assert quat_to_euler(truth.quat)[2][0] > 0.0
    assert np.abs(truth.omega[0, :2]).max() < 1e-9


@pytest.mark.parametrize(
    ("motors", "axis", "sign"),
    [((1, 3), 1, 1.0), ((2, 4), 1, -1.0), ((2, 3), 0, 1.0), ((1, 4), 0, -1.0)],
    ids=["front-pitches-up", "rear-pitches-down", "left-rolls-right", "right-rolls-left"],
)
def test_motor_positions_follow_the_x_layout(motors: tuple[int, int], axis: int, sign: float):
    truth = airborne()
    cmd = np.full((1, 4), P.hover_throttle)
    for m in motors:
        cmd[0, m - 1] += 0.02
    run(truth, cmd, 0.1)
    assert sign * truth.omega[0, axis] > 0.1


def test_rotor_lag_is_first_order():
    truth = airborne(command=P.hover_throttle)
    w0, w1 = truth.rotor[0, 0], P.w_max * np.sqrt(0.8)
    run(truth, 0.8, P.tau_motor)
    assert truth.rotor[0, 0] == pytest.approx(w1 + (w0 - w1) * np.exp(-1.0), rel=1e-3)


def test_air_friction_and_rotor_drag_oppose_the_airspeed():
    truth = airborne()
    truth.vel[:] = [5.0, 0.0, 0.0]
    step(truth, np.full((1, 4), P.hover_throttle), DT, P)
    assert truth.accel_body[0, 0] < -1.0  # ~0.4 N/(m/s) rotor drag + friction on 1.5 kg
    # a wind blowing with the vehicle at its speed means no airspeed and no drag
    truth = airborne()
    truth.vel[:] = [5.0, 0.0, 0.0]
    step(truth, np.full((1, 4), P.hover_throttle), DT, P, np.array([[5.0, 0.0, 0.0]]))
    assert abs(truth.accel_body[0, 0]) < 1e-9


def test_step_is_deterministic_and_keeps_the_quaternion_unit():
    a, b = airborne(4), airborne(4)
    rng = np.random.default_rng(3)
    cmds = rng.uniform(0.3, 0.7, (400, 4, 4))
    for cmd in cmds:
        step(a, cmd, DT, P)
        step(b, cmd, DT, P)
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.quat, b.quat)
    np.testing.assert_allclose(np.linalg.norm(a.quat, axis=1), 1.0, atol=1e-12)


# --- wind -------------------------------------------------------------------------------------


def test_wind_is_deterministic_for_a_seed():
    times = np.arange(0.0, 30.0, 0.5)
    a = np.array([Wind(5, 6.0, 200.0, 2.0, seed=7).sample(t) for t in times])
    w = Wind(5, 6.0, 200.0, 2.0, seed=7)
    b = np.array([w.sample(t) for t in times[::-1]])[::-1]  # order of sampling does not matter
    np.testing.assert_array_equal(a, b)
    c = np.array([Wind(5, 6.0, 200.0, 2.0, seed=8).sample(t) for t in times])
    assert np.abs(a - c).max() > 0.5
    assert np.abs(a[:, 0] - a[:, 1]).max() > 0.5  # each vehicle has its own gusts


def test_wind_is_zero_when_calm_and_blows_from_its_direction():
    calm = Wind(3, 0.0, 123.0, 0.0, seed=1)
    assert not np.any([calm.sample(t) for t in (0.0, 1.3, 100.0)])
    steady = Wind(2, 5.0, 90.0, 0.0, seed=1).sample(12.0)  # from the east: air moves west
    np.testing.assert_allclose(steady, [[0.0, -5.0, 0.0]] * 2, atol=1e-12)


def test_gusts_have_the_requested_strength():
    w = Wind(20, 4.0, 0.0, 1.5, seed=2)
    samples = np.array([w.sample(t) for t in np.arange(0.0, 600.0, 0.25)])
    np.testing.assert_allclose(samples.mean(axis=(0, 1)), [-4.0, 0.0, 0.0], atol=0.3)
    std = samples.std(axis=0).mean(axis=0)
    assert std[:2] == pytest.approx([1.5, 1.5], rel=0.25)
    assert std[2] == pytest.approx(0.75, rel=0.25)


# --- parameters -------------------------------------------------------------------------------


def test_param_file_overrides_key_by_key(tmp_path: Path):
    path = tmp_path / "heavy.yaml"
    path.write_text("mass: 2.0\ninertia: [0.02, 0.02, 0.035]\n")
    heavy = load_params(path)
    assert heavy.mass == 2.0 and heavy.inertia == (0.02, 0.02, 0.035)
    assert heavy.k_thrust == P.k_thrust


def test_param_file_with_an_unknown_key_is_refused(tmp_path: Path):
    path = tmp_path / "typo.yaml"
    path.write_text("mass: 1.6\nmotor_lag: 0.05\n")
    with pytest.raises(ValueError, match="motor_lag") as err:
        load_params(path)
    assert str(path) in str(err.value)


def test_param_file_with_a_bad_value_is_refused(tmp_path: Path):
    path = tmp_path / "bad.yaml"
    path.write_text("mass: -1\n")
    with pytest.raises(ValueError, match="mass"):
        load_params(path)


def test_bundled_params_document_every_key():
    lines = [ln for ln in physics.DEFAULT_PARAMS.read_text().splitlines() if ln and not ln.startswith("#")]
    assert len(lines) == len(physics.dataclasses.fields(physics.QuadParams))
    assert all("#" in ln for ln in lines)  # a unit and a why on every line
