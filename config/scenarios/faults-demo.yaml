# faults-demo.yaml: a longer flight for the SITL stub (and the service's supervision) with faults:
# the link drops for 3 s at 40 s, the ranging radio sends an outlier burst (+25 m) for 2 s at 60 s and
# drops out for 4 s at 75 s, the target turns at 50 s, and at 90 s "the pilot" takes the vehicle
# (POSCTL; the ArduPilot flavour takes its nearest equivalent, LOITER: see docs/sitl.md).
# A realistic companion-computer vehicle: 8 m/s, 0.5 rad/s, a 0.4 s velocity and 0.6 s yaw response.
duration: 120
dt: 0.1
observer:
  position: [0, 0]
  heading: 0.0
  altitude: 15
  max_speed: 8
  max_turn_rate: 0.5
  velocity_time_constant: 0.4
  yaw_time_constant: 0.6
  max_yaw_rate: 1.5
target: {position: [40, 30], speed: 2.0, heading: 1.0, motion: constant_velocity}
sensor: {sigma: 1.0, rate: 10, dropout_probability: 0.02, min_range: 0.5, max_range: 600}
home: {latitude: 47.397742, longitude: 8.545594, altitude: 488.0}
vehicle: {takeoff_altitude: 15, com_of_loss_t: 1.0, guid_timeout: 3.0, system_id: 1, range_component: 158,
          range_sensor_id: 7}
faults:
  - {time: 40, kind: link_drop, duration: 3}
  - {time: 50, kind: target_manoeuvre, heading: 2.5, speed: 3.0}
  - {time: 60, kind: outlier_burst, duration: 2, size: 25}
  - {time: 75, kind: range_dropout, duration: 4}
  - {time: 90, kind: pilot_mode, mode: POSCTL}
estimator:
  q: 0.05
  init: {mode: ring, ring_velocity_sigma: 3.0}  # the target moves at 2-3 m/s; 10 m/s hypotheses outrun an 8 m/s vehicle
# A slow vehicle flies the range-band law (docs/band.md, issue 11): the paper's one-step law never
# closes range and drifts away after the manoeuvre (50 runs, seed 0: final RMSE 54 m, 27 runs > 10 m;
# band 1.4 m, worst 6 m). `compare --strategies analytic,band` still flies both.
guidance: {strategy: band, speed: 8, max_turn_rate: 0.5, period: 0.1, standoff_min: 15, range_max: 40}
