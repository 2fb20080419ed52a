# slow-observer-fleeing.yaml: a target running straight away at 5 m/s from an 8 m/s multicopter, so the
# vehicle can close at 3 m/s at most. Observer at the origin heading north, turn rate <= 0.5 rad/s;
# target from (60, 40) m NED (72 m away) on heading 0.588 rad (directly away from the observer),
# constant velocity; sigma_r = 1 m, every 0.1 s; 60 s. Prior truth + N(0, 15 m) per position axis and
# N(0, 2 m/s) per velocity axis; q = 0.01 m^2/s^3.
duration: 60
dt: 0.1
observer: {position: [0, 0], heading: 0.0, speed: 8, max_speed: 8, max_turn_rate: 0.5, altitude: 15}
target: {position: [60, 40], speed: 5.0, heading: 0.588, motion: constant_velocity}
sensor: {sigma: 1.0, rate: 10, outlier_probability: 0.0, outlier_size: 0.0, dropout_probability: 0.0}
estimator:
  q: 0.01
  sigma_r: 1.0
  init: {mode: prior, position_sigma: 15.0, velocity_sigma: 2.0}
guidance: {speed: 8, max_turn_rate: 0.5, period: 0.1, standoff_min: 15, range_max: 40, band_hysteresis: 2}
