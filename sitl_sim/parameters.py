"""The vehicle's parameter table: ArduCopter's names, units and defaults for what matters here.

Parameters change behaviour: the autopilot reads them on every use, so a PARAM_SET takes
effect at once, as on a real vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass

# MAV_PARAM_TYPE
INT8, INT16, INT32, REAL32 = 2, 4, 6, 9


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    minimum: float
    maximum: float
    ptype: int = REAL32
    doc: str = ""


SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("SYSID_THISMAV", 1, 1, 255, INT16, "MAVLink system id"),
    ParamSpec("SYSID_MYGCS", 255, 1, 255, INT16, "ground station sysid"),
    ParamSpec("GUID_TIMEOUT", 3.0, 0.1, 5.0, REAL32, "s without a GUIDED velocity target before braking"),
    ParamSpec("FS_GCS_ENABLE", 0, 0, 7, INT8, "GCS failsafe: 0 off, 1 RTL, 2 continue mission (RTL), 5 LAND"),
    ParamSpec("FS_GCS_TIMEOUT", 5.0, 2.0, 120.0, REAL32, "s without a GCS heartbeat"),
    ParamSpec("FS_BATT_ENABLE", 0, 0, 4, INT8, "legacy: battery failsafe action (see BATT_FS_LOW_ACT)"),
    ParamSpec("BATT_FS_LOW_ACT", 0, 0, 5, INT8, "low battery action: 0 none, 1 LAND, 2 RTL"),
    ParamSpec("BATT_FS_CRT_ACT", 0, 0, 5, INT8, "critical battery action: 0 none, 1 LAND, 2 RTL"),
    ParamSpec("BATT_LOW_VOLT", 10.5, 0, 100, REAL32, "V"),
    ParamSpec("BATT_CRT_VOLT", 10.0, 0, 100, REAL32, "V"),
    ParamSpec("BATT_CAPACITY", 5000, 0, 100000, INT32, "mAh"),
    ParamSpec("WPNAV_SPEED", 1000, 10, 2000, REAL32, "cm/s horizontal speed ceiling"),
    ParamSpec("WPNAV_SPEED_UP", 250, 10, 1000, REAL32, "cm/s"),
    ParamSpec("WPNAV_SPEED_DN", 150, 10, 500, REAL32, "cm/s"),
    ParamSpec("WPNAV_ACCEL", 250, 50, 500, REAL32, "cm/s/s horizontal acceleration"),
    ParamSpec("PILOT_SPEED_UP", 250, 50, 500, INT16, "cm/s"),
    ParamSpec("PILOT_SPEED_DN", 0, 0, 500, INT16, "cm/s, 0 = PILOT_SPEED_UP"),
    ParamSpec("PILOT_ACCEL_Z", 250, 50, 500, INT16, "cm/s/s"),
    ParamSpec("ANGLE_MAX", 3000, 1000, 8000, INT16, "cdeg tilt limit"),
    ParamSpec("ATC_RATE_Y_MAX", 90, 0, 1080, REAL32, "deg/s yaw rate limit (0 = none, read as 360)"),
    ParamSpec("LAND_SPEED", 50, 30, 200, INT16, "cm/s final descent"),
    ParamSpec("LAND_SPEED_HIGH", 0, 0, 500, INT16, "cm/s descent above 10 m, 0 = WPNAV_SPEED_DN"),
    ParamSpec("RTL_ALT", 1500, 200, 300000, INT32, "cm"),
    ParamSpec("RTL_SPEED", 0, 0, 2000, INT16, "cm/s, 0 = WPNAV_SPEED"),
    ParamSpec("RTL_LOIT_TIME", 5000, 0, 60000, INT32, "ms loitering over home before the final descent"),
    ParamSpec("DISARM_DELAY", 10, 0, 127, INT8, "s on the ground before auto-disarm"),
    ParamSpec("ARMING_CHECK", 1, 0, 1048575, INT32, "0 disables pre-arm checks"),
    ParamSpec("SR0_EXT_STAT", 0, 0, 50, INT16, "Hz, stream group EXTENDED_STATUS"),
    ParamSpec("SR0_POSITION", 0, 0, 50, INT16, "Hz, stream group POSITION"),
    ParamSpec("SR0_EXTRA1", 0, 0, 50, INT16, "Hz, stream group EXTRA1 (ATTITUDE)"),
    ParamSpec("SR0_EXTRA2", 0, 0, 50, INT16, "Hz, stream group EXTRA2 (VFR_HUD)"),
    ParamSpec("SR0_EXTRA3", 0, 0, 50, INT16, "Hz, stream group EXTRA3 (SYSTEM_TIME, EKF_STATUS_REPORT)"),
    ParamSpec("SR0_RAW_SENS", 0, 0, 50, INT16, "Hz"),
    ParamSpec("SR0_RC_CHAN", 0, 0, 50, INT16, "Hz"),
    ParamSpec("SIM_SPEEDUP", 1, 0.1, 100, REAL32, "simulation speed-up (read only here)"),
    ParamSpec("SIM_EKF_WARMUP", 8.0, 0.0, 120.0, REAL32, "s from boot until GPS lock and EKF origin"),
    ParamSpec("SIM_GPS_HZ", 5, 1, 20, INT8, "GPS update rate"),
    ParamSpec("SIM_GPS_NOISE", 0.3, 0, 10, REAL32, "m, GPS horizontal noise (1 sigma, correlated)"),
    ParamSpec("SIM_WIND_SPD", 0, 0, 30, REAL32, "m/s mean wind"),
    ParamSpec("SIM_WIND_DIR", 180, 0, 360, REAL32, "deg the wind comes from"),
    ParamSpec("SIM_WIND_TURB", 0, 0, 10, REAL32, "m/s gust strength"),
    ParamSpec("SIM_BATT_VOLTAGE", 12.6, 0, 60, REAL32, "V full"),
)


class ParamError(KeyError):
    pass


class ParamTable:
    """An ordered table; index order is the order of SPECS (PARAM_VALUE.param_index)."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self._specs = {s.name: s for s in SPECS}
        self._order = [s.name for s in SPECS]
        self._values = {s.name: float(s.default) for s in SPECS}
        for name, value in (overrides or {}).items():
            if not self.set(name, value):
                raise ParamError(f"parameter {name}: {value} is unknown or out of range")

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, name: str) -> bool:
        return name in self._specs

    def __getitem__(self, name: str) -> float:
        try:
            return self._values[name]
        except KeyError:
            raise ParamError(name) from None

    def names(self) -> list[str]:
        return list(self._order)

    def index(self, name: str) -> int:
        return self._order.index(name)

    def name_at(self, index: int) -> str:
        return self._order[index]

    def spec(self, name: str) -> ParamSpec:
        return self._specs[name]

    def set(self, name: str, value: float) -> bool:
        """Set a value inside its range; False (and unchanged) when unknown or out of range."""
        spec = self._specs.get(name)
        if spec is None or value != value or not (spec.minimum <= value <= spec.maximum):
            return False
        if spec.ptype != REAL32:
            value = float(round(value))
        self._values[name] = float(value)
        return True
