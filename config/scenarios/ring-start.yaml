# ring-start.yaml: the paper's scenario without a prior: the estimator starts from the first range
# alone (a ring of hypotheses around the observer) and must resolve the ambiguity by moving. 30 s.
duration: 30
dt: 0.1
observer: {position: [20, 50], heading: 0.0, speed: 20, max_speed: 20, max_turn_rate: 1.0, altitude: 15}
target: {position: [0, 0], speed: 5.83, heading: 0.54, motion: constant_velocity}
sensor: {sigma: 1.0, rate: 10}
estimator:
  q: 0.01
  init: {mode: ring, velocity_sigma: 3.0}
guidance: {speed: 20, max_turn_rate: 1.0, period: 0.1}
