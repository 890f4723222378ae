# 25 vehicles in a 5 x 5 grid at 3 m (companion formation shape grid --count 25 --spacing 3), wing
# tree; they take off 3 m behind their places to V0's 4 m. For the 25-vehicle run at speedup 1.
name: grid25
description: 25 vehicles, grid at 3 m, wing tree, the paper's controller (Ts = 1 s, p = 3)
ts_s: 1.0
steps: 120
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
  - {id: 2, leader: 1, forward: 0.0, right: -3.0, up: 0.0, heading_deg: 0.0}
  - {id: 3, leader: 1, forward: 0.0, right: 3.0, up: 0.0, heading_deg: 0.0}
  - {id: 4, leader: 2, forward: 0.0, right: -3.0, up: 0.0, heading_deg: 0.0}
  - {id: 5, leader: 3, forward: 0.0, right: 3.0, up: 0.0, heading_deg: 0.0}
  - {id: 6, leader: 1, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 7, leader: 2, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 8, leader: 3, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 9, leader: 4, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 10, leader: 5, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 11, leader: 6, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 12, leader: 7, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 13, leader: 8, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 14, leader: 9, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 15, leader: 10, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 16, leader: 11, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 17, leader: 12, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 18, leader: 13, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 19, leader: 14, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 20, leader: 15, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 21, leader: 16, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 22, leader: 17, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 23, leader: 18, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 24, leader: 19, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 25, leader: 20, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
start:
- {id: 1, x: -3.0, y: 0.0, z: 4}
- {id: 2, x: -3.0, y: 3.0, z: 4}
- {id: 3, x: -3.0, y: -3.0, z: 4}
- {id: 4, x: -3.0, y: 6.0, z: 4}
- {id: 5, x: -3.0, y: -6.0, z: 4}
- {id: 6, x: -6.0, y: 0.0, z: 4}
- {id: 7, x: -6.0, y: 3.0, z: 4}
- {id: 8, x: -6.0, y: -3.0, z: 4}
- {id: 9, x: -6.0, y: 6.0, z: 4}
- {id: 10, x: -6.0, y: -6.0, z: 4}
- {id: 11, x: -9.0, y: 0.0, z: 4}
- {id: 12, x: -9.0, y: 3.0, z: 4}
- {id: 13, x: -9.0, y: -3.0, z: 4}
- {id: 14, x: -9.0, y: 6.0, z: 4}
- {id: 15, x: -9.0, y: -6.0, z: 4}
- {id: 16, x: -12.0, y: 0.0, z: 4}
- {id: 17, x: -12.0, y: 3.0, z: 4}
- {id: 18, x: -12.0, y: -3.0, z: 4}
- {id: 19, x: -12.0, y: 6.0, z: 4}
- {id: 20, x: -12.0, y: -6.0, z: 4}
- {id: 21, x: -15.0, y: 0.0, z: 4}
- {id: 22, x: -15.0, y: 3.0, z: 4}
- {id: 23, x: -15.0, y: -3.0, z: 4}
- {id: 24, x: -15.0, y: 6.0, z: 4}
- {id: 25, x: -15.0, y: -6.0, z: 4}
