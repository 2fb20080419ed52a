# slow-observer.yaml: issue 11's case, a multicopter not much faster than its target. Observer at
# (-60, 50) m NED heading north, 8 m/s, turn rate <= 0.5 rad/s; target from the origin at 3 m/s,
# heading 0.1 rad (about north), constant velocity, starting 78 m away and drawing away from the observer;
# range noise sigma_r = 1 m, ranging and guidance every 0.1 s; 60 s. The estimator starts from
# truth + N(0, 15 m) per position axis and N(0, 2 m/s) per velocity axis with the matching P0;
# q = 0.01 m^2/s^3. The paper's law flies tangentially, the range grows and the estimate drifts
# (Corollary 1); the band strategy keeps the range in [standoff_min, range_max].
duration: 60
dt: 0.1
observer: {position: [-60, 50], heading: 0.0, speed: 8, max_speed: 8, max_turn_rate: 0.5, altitude: 15}
target: {position: [0, 0], speed: 3.0, heading: 0.1, motion: constant_velocity}
sensor: {sigma: 1.0, rate: 10, outlier_probability: 0.0, outlier_size: 0.0, dropout_probability: 0.0}
estimator:
  q: 0.01
  sigma_r: 1.0
  init: {mode: prior, position_sigma: 15.0, velocity_sigma: 2.0}
guidance: {speed: 8, max_turn_rate: 0.5, period: 0.1, standoff_min: 15, range_max: 40, band_hysteresis: 2}
