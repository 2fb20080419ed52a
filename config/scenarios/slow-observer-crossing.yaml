# slow-observer-crossing.yaml: a 6 m/s multicopter (turn rate <= 0.5 rad/s) and a 2 m/s target
# crossing its line of sight. Observer at the origin heading east; target from (80, 0) m NED (80 m
# north) heading east (pi/2, perpendicular to the line of sight), constant velocity; sigma_r = 1 m,
# every 0.1 s; 60 s. Prior truth + N(0, 15 m) per position axis and N(0, 2 m/s) per velocity axis;
# q = 0.01 m^2/s^3.
duration: 60
dt: 0.1
observer: {position: [0, 0], heading: 1.5708, speed: 6, max_speed: 6, max_turn_rate: 0.5, altitude: 15}
target: {position: [80, 0], speed: 2.0, heading: 1.5708, motion: constant_velocity}
sensor: {sigma: 1.0, rate: 10, outlier_probability: 0.0, outlier_size: 0.0, dropout_probability: 0.0}
estimator:
  q: 0.01
  sigma_r: 1.0
  init: {mode: prior, position_sigma: 15.0, velocity_sigma: 2.0}
guidance: {speed: 6, max_turn_rate: 0.5, period: 0.1, standoff_min: 15, range_max: 40, band_hysteresis: 2}
