# paper.yaml: the paper's Section 5 simulation, with the project's stated defaults for what the paper
# leaves open. Observer at (20, 50) m NED heading north, 20 m/s, turn rate <= 1 rad/s, guidance and
# ranging every 0.1 s; target from the origin at 5.83 m/s, heading 0.54 rad, constant velocity;
# range noise sigma_r = 1 m; 20 s. The estimator starts from truth + N(0, 10 m) per position axis and
# N(0, 2 m/s) per velocity axis with the matching P0; process noise q = 0.001 m^2/s^3 (stated: the paper
# gives none; the target is truly constant-velocity, so q only keeps the filter from over-trusting;
# 0.001, not 0.01: with the batch start (estimator batch_window) a small q no longer locks in an early
# error, and q = 0.01 forgets old ranges: RMSE at 20 s 0.55 m against 0.36 m, bound 0.30 m).
duration: 20
dt: 0.1
observer: {position: [20, 50], heading: 0.0, speed: 20, max_speed: 20, max_turn_rate: 1.0, altitude: 10}
target: {position: [0, 0], speed: 5.83, heading: 0.54, motion: constant_velocity}
sensor: {sigma: 1.0, rate: 10, outlier_probability: 0.0, outlier_size: 0.0, dropout_probability: 0.0, geometry: horizontal}
estimator:
  q: 0.001
  sigma_r: 1.0
  init: {mode: prior, position_sigma: 10.0, velocity_sigma: 2.0}
guidance: {strategy: analytic, speed: 20, max_turn_rate: 1.0, period: 0.1}
