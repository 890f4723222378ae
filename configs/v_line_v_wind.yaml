# A formation change in flight with two branches of the leader tree crossing, in wind.
#
# The wing tree: V1 follows V0; the left wing V2 -> V4 and the right wing V3 -> V5 are each a
# chain from V1. At step 400 (40 s) the V becomes a line abreast with the wings swapped (the left
# wing lines up on the right and the right wing on the left), so V2/V4 and V3/V5 must pass
# through each other's paths; at step 900 (90 s) the line becomes the V again and they cross back.
# The tree stays the same (a change in flight moves offsets, not who follows whom).
#
# The 10 Hz controller (Ts = 0.1 s, p = 30, the bounds of configs/paper_v5_10hz.yaml): with the
# paper's 0.25 m/s^2 at Ts = 1 s and a 3-step horizon, a vehicle that sees the crossing
# coming cannot stop within its horizon (measured offline: 0.67 m between V2 and V3 even
# with the right-of-way rule of companion/safety.py; 0.76 m here).
#
# Wind (SITL only): 3 m/s mean from the north-west with 1 m/s gusts; the offline simulator
# and real vehicles ignore sitl_params.
name: v_line_v_wind
description: V -> line with crossing wings -> V, 5 vehicles, wind 3 m/s, 10 Hz controller
ts_s: 0.1
steps: 1500
horizon: 30
weights: {rho: [10, 10, 10, 200], mu: 0.5, sigma: 1.0, lambda: 0.4}
limits:
  velocity: {vx: 2.5, vy: 2.5, vz: 2.5, yaw_rate: 0.5}
  acceleration: {vx: 1.0, vy: 1.0, vz: 1.0, yaw_rate: 0.5}
collision: {form: soft, safe_distance_m: 0.75}
reference:
  start: {x: 0, y: 0, z: 4, heading_deg: 0}
  speed_mps: 0.3
formation:
  vehicles:
    - {id: 1, leader: 0}
    - {id: 2, leader: 1, forward: -2.5, right: -2.5}
    - {id: 3, leader: 1, forward: -2.5, right: 2.5}
    - {id: 4, leader: 2, forward: -2.5, right: -2.5}
    - {id: 5, leader: 3, forward: -2.5, right: 2.5}
formation_changes:
  - at_step: 400
    formation:
      vehicles:
        - {id: 1, leader: 0}
        - {id: 2, leader: 1, right: 2.5}
        - {id: 3, leader: 1, right: -2.5}
        - {id: 4, leader: 2, right: 2.5}
        - {id: 5, leader: 3, right: -2.5}
  - at_step: 900
    formation:
      vehicles:
        - {id: 1, leader: 0}
        - {id: 2, leader: 1, forward: -2.5, right: -2.5}
        - {id: 3, leader: 1, forward: -2.5, right: 2.5}
        - {id: 4, leader: 2, forward: -2.5, right: -2.5}
        - {id: 5, leader: 3, forward: -2.5, right: 2.5}
start:
  - {id: 1, x: 0, y: 0, z: 4}
  - {id: 2, x: -2.5, y: 2.5, z: 4}
  - {id: 3, x: -2.5, y: -2.5, z: 4}
  - {id: 4, x: -5, y: 5, z: 4}
  - {id: 5, x: -5, y: -5, z: 4}
sitl_params: {SIM_WIND_SPD: 3.0, SIM_WIND_DIR: 315, SIM_WIND_TURB: 1.0}
