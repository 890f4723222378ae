# 50 vehicles in a grid at 3 m (companion formation shape grid --count 50 --spacing 3), wing tree;
# they take off 3 m behind their places to V0's 4 m. For the 50-vehicle run at speedup 1.
name: grid50
description: 50 vehicles, grid at 3 m, wing tree, the paper's controller (Ts = 1 s, p = 3)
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
  - {id: 6, leader: 4, forward: 0.0, right: -3.0, up: 0.0, heading_deg: 0.0}
  - {id: 7, leader: 5, forward: 0.0, right: 3.0, up: 0.0, heading_deg: 0.0}
  - {id: 8, leader: 7, forward: 0.0, right: 3.0, up: 0.0, heading_deg: 0.0}
  - {id: 9, leader: 1, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 10, leader: 2, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 11, leader: 3, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 12, leader: 4, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 13, leader: 5, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 14, leader: 6, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 15, leader: 7, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 16, leader: 8, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 17, leader: 9, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 18, leader: 10, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 19, leader: 11, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 20, leader: 12, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 21, leader: 13, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 22, leader: 14, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 23, leader: 15, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 24, leader: 16, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 25, leader: 17, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 26, leader: 18, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 27, leader: 19, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 28, leader: 20, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 29, leader: 21, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 30, leader: 22, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 31, leader: 23, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 32, leader: 24, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 33, leader: 25, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 34, leader: 26, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 35, leader: 27, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 36, leader: 28, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 37, leader: 29, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 38, leader: 30, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 39, leader: 31, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 40, leader: 32, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 41, leader: 33, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 42, leader: 34, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 43, leader: 35, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 44, leader: 36, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 45, leader: 37, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 46, leader: 38, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 47, leader: 39, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 48, leader: 40, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 49, leader: 41, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
  - {id: 50, leader: 42, forward: -3.0, right: 0.0, up: 0.0, heading_deg: 0.0}
start:
- {id: 1, x: -3.0, y: 0.0, z: 4}
- {id: 2, x: -3.0, y: 3.0, z: 4}
- {id: 3, x: -3.0, y: -3.0, z: 4}
- {id: 4, x: -3.0, y: 6.0, z: 4}
- {id: 5, x: -3.0, y: -6.0, z: 4}
- {id: 6, x: -3.0, y: 9.0, z: 4}
- {id: 7, x: -3.0, y: -9.0, z: 4}
- {id: 8, x: -3.0, y: -12.0, z: 4}
- {id: 9, x: -6.0, y: 0.0, z: 4}
- {id: 10, x: -6.0, y: 3.0, z: 4}
- {id: 11, x: -6.0, y: -3.0, z: 4}
- {id: 12, x: -6.0, y: 6.0, z: 4}
- {id: 13, x: -6.0, y: -6.0, z: 4}
- {id: 14, x: -6.0, y: 9.0, z: 4}
- {id: 15, x: -6.0, y: -9.0, z: 4}
- {id: 16, x: -6.0, y: -12.0, z: 4}
- {id: 17, x: -9.0, y: 0.0, z: 4}
- {id: 18, x: -9.0, y: 3.0, z: 4}
- {id: 19, x: -9.0, y: -3.0, z: 4}
- {id: 20, x: -9.0, y: 6.0, z: 4}
- {id: 21, x: -9.0, y: -6.0, z: 4}
- {id: 22, x: -9.0, y: 9.0, z: 4}
- {id: 23, x: -9.0, y: -9.0, z: 4}
- {id: 24, x: -9.0, y: -12.0, z: 4}
- {id: 25, x: -12.0, y: 0.0, z: 4}
- {id: 26, x: -12.0, y: 3.0, z: 4}
- {id: 27, x: -12.0, y: -3.0, z: 4}
- {id: 28, x: -12.0, y: 6.0, z: 4}
- {id: 29, x: -12.0, y: -6.0, z: 4}
- {id: 30, x: -12.0, y: 9.0, z: 4}
- {id: 31, x: -12.0, y: -9.0, z: 4}
- {id: 32, x: -12.0, y: -12.0, z: 4}
- {id: 33, x: -15.0, y: 0.0, z: 4}
- {id: 34, x: -15.0, y: 3.0, z: 4}
- {id: 35, x: -15.0, y: -3.0, z: 4}
- {id: 36, x: -15.0, y: 6.0, z: 4}
- {id: 37, x: -15.0, y: -6.0, z: 4}
- {id: 38, x: -15.0, y: 9.0, z: 4}
- {id: 39, x: -15.0, y: -9.0, z: 4}
- {id: 40, x: -15.0, y: -12.0, z: 4}
- {id: 41, x: -18.0, y: 0.0, z: 4}
- {id: 42, x: -18.0, y: 3.0, z: 4}
- {id: 43, x: -18.0, y: -3.0, z: 4}
- {id: 44, x: -18.0, y: 6.0, z: 4}
- {id: 45, x: -18.0, y: -6.0, z: 4}
- {id: 46, x: -18.0, y: 9.0, z: 4}
- {id: 47, x: -18.0, y: -9.0, z: 4}
- {id: 48, x: -18.0, y: -12.0, z: 4}
- {id: 49, x: -21.0, y: 0.0, z: 4}
- {id: 50, x: -21.0, y: 3.0, z: 4}
