"""Values shared by the SITL's parts: physics truth, controller targets, sensor readings.

Frames follow ArduPilot: earth NED (x north, y east, z down) relative to the vehicle's own
start point, body FRD (x forward, y right, z down), yaw clockwise from north in radians.
The physics steps a whole fleet at once on arrays with a leading vehicle axis (N, ...), in
compiled kernels (numba) that loop over the vehicles: a step costs microseconds per vehicle,
where numpy's per-call overhead on such small arrays cost a millisecond per step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


@dataclass
class FleetTruth:
    """The physical state of N vehicles (the truth the sensors sample)."""

    pos: np.ndarray  # (N, 3) m, NED relative to each vehicle's own start point
    vel: np.ndarray  # (N, 3) m/s, NED
    quat: np.ndarray  # (N, 4) w, x, y, z: body FRD -> NED
    omega: np.ndarray  # (N, 3) rad/s, body FRD
    rotor: np.ndarray  # (N, 4) rotor speeds, rad/s
    on_ground: np.ndarray  # (N,) bool
    accel_body: np.ndarray  # (N, 3) m/s^2 specific force in body FRD (what an IMU reads)

    @classmethod
    def at_rest(cls, n: int) -> FleetTruth:
        quat = np.zeros((n, 4))
        quat[:, 0] = 1.0
        accel = np.zeros((n, 3))
        accel[:, 2] = -9.80665  # an IMU at rest reads -g along body z (FRD)
        return cls(
            pos=np.zeros((n, 3)),
            vel=np.zeros((n, 3)),
            quat=quat,
            omega=np.zeros((n, 3)),
            rotor=np.zeros((n, 4)),
            on_ground=np.ones(n, dtype=bool),
            accel_body=accel,
        )


class MotorState(IntEnum):
    OFF = 0  # disarmed: rotors stop
    IDLE = 1  # armed on the ground: spin at idle, no lift-off
    FLYING = 2  # the cascaded controller drives the motors


class Horizontal(IntEnum):
    POSITION = 0  # hold pos (with vel as feed-forward)
    VELOCITY = 1  # track vel
    LEVEL = 2  # keep the attitude level (STABILIZE / ALT_HOLD without sticks)


class Vertical(IntEnum):
    POSITION = 0  # hold pos[2]
    VELOCITY = 1  # track vel[2] (positive down)
    THROTTLE = 2  # collective thrust = throttle * max (STABILIZE)


@dataclass
class FleetTargets:
    """What each vehicle's autopilot asks its cascaded controller for, one row a vehicle.

    The autopilot (modes, arming, failsafes) fills one row per vehicle at its own rate; the
    vectorised controller reads the arrays at the physics rate.
    """

    motors: np.ndarray  # (N,) MotorState
    horizontal: np.ndarray  # (N,) Horizontal
    vertical: np.ndarray  # (N,) Vertical
    pos: np.ndarray  # (N, 3) m NED target position
    vel: np.ndarray  # (N, 3) m/s NED target or feed-forward velocity
    yaw_hold: np.ndarray  # (N,) bool: True -> track yaw, False -> track yaw_rate
    yaw: np.ndarray  # (N,) rad, clockwise from north
    yaw_rate: np.ndarray  # (N,) rad/s, clockwise positive
    throttle: np.ndarray  # (N,) 0..1, Vertical.THROTTLE only

    @classmethod
    def idle(cls, n: int) -> FleetTargets:
        return cls(
            motors=np.full(n, MotorState.OFF, dtype=int),
            horizontal=np.full(n, Horizontal.POSITION, dtype=int),
            vertical=np.full(n, Vertical.POSITION, dtype=int),
            pos=np.zeros((n, 3)),
            vel=np.zeros((n, 3)),
            yaw_hold=np.ones(n, dtype=bool),
            yaw=np.zeros(n),
            yaw_rate=np.zeros(n),
            throttle=np.zeros(n),
        )


@dataclass(frozen=True)
class ControlLimits:
    """The limits the cascaded controller enforces (set from the parameter table)."""

    max_speed_xy: float = 10.0  # m/s (WPNAV_SPEED-like ceiling for velocity targets)
    max_speed_up: float = 2.5  # m/s (PILOT_SPEED_UP / WPNAV_SPEED_UP)
    max_speed_down: float = 1.5  # m/s (PILOT_SPEED_DN / WPNAV_SPEED_DN)
    max_accel_xy: float = 2.5  # m/s^2 (WPNAV_ACCEL)
    max_accel_z: float = 2.5  # m/s^2 (PILOT_ACCEL_Z)
    max_tilt: float = np.radians(30.0)  # rad (ANGLE_MAX)
    max_yaw_rate: float = np.radians(90.0)  # rad/s (ATC_RATE_Y_MAX-like)


@dataclass
class SensorSample:
    """One vehicle's sensor readings at one instant (what the EKF would output)."""

    time_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    vel_ned: tuple[float, float, float]
    roll: float
    pitch: float
    yaw: float  # rad, clockwise from north
    rates: tuple[float, float, float]  # body rad/s
    baro_alt_m: float
    gps_fix: int  # 0 none .. 3 3D
    satellites: int
    extra: dict = field(default_factory=dict)
