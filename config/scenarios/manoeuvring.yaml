# manoeuvring.yaml: a target that breaks the estimator's constant-velocity assumption: it drives
# straight, turns at 0.15 rad/s from 8 s, then at 16 s turns hard right to heading -1.0 rad and speeds
# up to 8 m/s, straight again (turn_rate 0). 30 s. A larger q lets the filter follow.
duration: 30
dt: 0.1
observer: {position: [20, 50], heading: 0.0, speed: 20, max_speed: 20, max_turn_rate: 1.0, altitude: 15}
target:
  position: [0, 0]
  speed: 5.0
  heading: 0.54
  motion: constant_turn
  turn_rate: 0.0
  manoeuvres:
    - {time: 8.0, turn_rate: 0.15}
    - {time: 16.0, heading: -1.0, speed: 8.0, turn_rate: 0.0}
sensor: {sigma: 1.0, rate: 10}
estimator:
  q: 0.5
  init: {mode: prior, position_sigma: 10.0, velocity_sigma: 2.0}
guidance: {speed: 20, max_turn_rate: 1.0, period: 0.1}
