# fast-target.yaml: the paper's geometry with a target at 12 m/s (60% of the observer's 20 m/s), where
# the observer can no longer circle the target freely; 30 s.
duration: 30
dt: 0.1
observer: {position: [20, 50], heading: 0.0, speed: 20, max_speed: 20, max_turn_rate: 1.0, altitude: 15}
target: {position: [0, 0], speed: 12.0, heading: 0.54, motion: constant_velocity}
sensor: {sigma: 1.0, rate: 10}
estimator:
  q: 0.01
  init: {mode: prior, position_sigma: 10.0, velocity_sigma: 2.0}
guidance: {speed: 20, max_turn_rate: 1.0, period: 0.1}
