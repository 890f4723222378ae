# Nine vehicles in a diamond (companion formation shape diamond --count 9 --spacing 2.5 --tree wing):
# each vehicle follows its lattice neighbour ahead and further out, so the outer edges are two
# wing chains. They start 3 m behind their places on the ground at 2 or 4 m, V0 at 4 m; an
# S-curve of 0.02 rad/s for 100 s, then straight. The paper's controller and bounds.
name: diamond9
description: 9 vehicles, diamond at 2.5 m, wing tree, the paper's controller (Ts = 1 s, p = 3)
ts_s: 1.0
steps: 150
horizon: 3
weights:
  rho: [10, 10, 10, 200]
  mu: 0.5
  sigma: 1.0
  lambda: 0.4
limits:
  velocity: {vx: 2.5, vy: 2.5, vz: 2.5, yaw_rate: 0.075}
  acceleration: {vx: 0.25, vy: 0.25, vz: 0.25, yaw_rate: 0.005}
collision: {form: soft, safe_distance_m: 0.75}
reference:
  start: {x: 0, y: 0, z: 4, heading_deg: 0}
  speed_mps: 0.3
  yaw_rate: {amplitude_rps: 0.02, period_s: 100, duration_s: 100}
formation:
  vehicles:
  - {id: 1, leader: 0, forward: 0.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 2, leader: 1, forward: -2.5, right: -2.5, up: 0.0, heading_deg: 0.0}
  - {id: 3, leader: 1, forward: -2.5, right: 2.5, up: 0.0, heading_deg: 0.0}
  - {id: 4, leader: 2, forward: -2.5, right: 2.5, up: 0.0, heading_deg: 0.0}
  - {id: 5, leader: 2, forward: -2.5, right: -2.5, up: 0.0, heading_deg: 0.0}
  - {id: 6, leader: 3, forward: -2.5, right: 2.5, up: 0.0, heading_deg: 0.0}
  - {id: 7, leader: 5, forward: -2.5, right: 2.5, up: 0.0, heading_deg: 0.0}
  - {id: 8, leader: 6, forward: -2.5, right: -2.5, up: 0.0, heading_deg: 0.0}
  - {id: 9, leader: 7, forward: -2.5, right: 2.5, up: 0.0, heading_deg: 0.0}
start:
- {id: 1, x: -3.0, y: 0.0, z: 2}
- {id: 2, x: -5.5, y: 2.5, z: 4}
- {id: 3, x: -5.5, y: -2.5, z: 2}
- {id: 4, x: -8.0, y: 0.0, z: 4}
- {id: 5, x: -8.0, y: 5.0, z: 2}
- {id: 6, x: -8.0, y: -5.0, z: 4}
- {id: 7, x: -10.5, y: 2.5, z: 2}
- {id: 8, x: -10.5, y: -2.5, z: 4}
- {id: 9, x: -13.0, y: 0.0, z: 2}

