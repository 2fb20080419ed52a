# multicopter.yaml: a small multicopter (6-12 m/s, 0.4-0.8 rad/s, 10-30 m up) with a UWB/radio
# ranging module (slant ranges), looking for a target 30-120 m away in any direction, parked or
# walking/driving slowly (up to 3 m/s), with no prior: the estimator starts from the first range.
#   rangeloc-mav campaign --spec config/campaigns/multicopter.yaml --strategies analytic,band,orbit,plan
# Every key, what is drawn and how: docs/campaign.md. A number instead of [low, high] fixes a value.
description: small multicopter, radio ranging, target 30-120 m away, parked or up to 3 m/s
duration: 60          # s per run
dt: 0.1               # s
start: ring           # the estimator's start (estimator.init.mode): ring = no prior
geometries: 50        # --geometries
runs: 4               # --runs: per geometry and strategy, the same seeds for every strategy
seed: 0               # --seed
strategies: [analytic, band, plan]   # --strategies
vehicle:
  speed: [6, 12]          # m/s: initial = maximum = the guidance's commanded speed
  max_turn_rate: [0.4, 0.8]   # rad/s: the vehicle's limit and guidance.max_turn_rate
  altitude: [10, 30]      # m above home
  heading: [-3.14159265, 3.14159265]   # rad, initial course: any
target:
  distance: [30, 120]     # m, horizontal, from the vehicle's start
  bearing: [-3.14159265, 3.14159265]   # rad: any direction
  parked_probability: 0.5 # half the targets do not move
  speed: [0.5, 3.0]       # m/s of the others (constant velocity)
  heading: [-3.14159265, 3.14159265]   # rad: any heading
sensor:
  geometry: slant         # a radio measures the 3-D distance
  sigma: [0.5, 1.5]       # m, range noise 1-sigma (the estimator's sigma_r unless it sets one)
  rate: 10                # Hz
report:
  checkpoints: [10, 20, 30, 60]   # s
  within: 3.0             # m
  late_after: 30.0        # s
  late_error: 10.0        # m
estimator:                # passed through (docs/estimator.md); init.mode comes from `start`
  q: 0.01
  init: {velocity_sigma: 3.0}
guidance:                 # passed through (speed and max_turn_rate are drawn per geometry)
  period: 0.1
