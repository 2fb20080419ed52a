# stationary.yaml: a target that does not move (e.g. a beacon on the ground) 60 m north-east of the
# observer; the paper's observer limits; 30 s. The estimator still assumes a constant-velocity target.
duration: 30
dt: 0.1
observer: {position: [0, 0], heading: 0.0, speed: 20, max_speed: 20, max_turn_rate: 1.0, altitude: 15}
target: {position: [45, 40], speed: 0.0, heading: 0.0, motion: constant_velocity}
sensor: {sigma: 1.0, rate: 10}
estimator:
  q: 0.001
  init: {mode: prior, position_sigma: 10.0, velocity_sigma: 0.5}
guidance: {speed: 20, max_turn_rate: 1.0, period: 0.1}
