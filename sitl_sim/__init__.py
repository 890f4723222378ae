"""A bundled Python SITL: quadrotor physics and an ArduCopter-like autopilot over MAVLink 2."""
