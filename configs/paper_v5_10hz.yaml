# The paper's Section 4 scenario as ../shared/NDMPC.md reads it.
name: paper_v5_10hz
ts_s: 0.1
steps: 1500
horizon: 30
weights: {rho: [10, 10, 10, 200], mu: 0.5, sigma: 1.0, lambda: 0.4}
limits:
  velocity: {vx: 2.5, vy: 2.5, vz: 2.5, yaw_rate: 0.5}
  acceleration: {vx: 1.0, vy: 1.0, vz: 1.0, yaw_rate: 0.5}
collision: {form: soft, safe_distance_m: 0.75}
reference:
  start: {x: 0, y: 0, z: 3, heading_deg: 0}
  speed_mps: 0.3
  yaw_rate: {amplitude_rps: 0.03, period_s: 100, duration_s: 100}
formation:
  vehicles:
    - {id: 1, leader: 0}
    - {id: 2, leader: 1, forward: -2, right: -2}
    - {id: 3, leader: 2, right: 4}
    - {id: 4, leader: 3, forward: -2, right: -6}
    - {id: 5, leader: 4, right: 8}
start:
  - {id: 1, x: 0, y: 0, z: 0}
  - {id: 2, x: -2, y: -2, z: 3}
  - {id: 3, x: -2, y: 2, z: 0}
  - {id: 4, x: -2, y: -4, z: 3}
  - {id: 5, x: -2, y: 4, z: 0}
