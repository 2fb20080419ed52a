# rangeloc-mav service configuration (rangeloc-mav run --config FILE).
# Works as-is against `rangeloc-mav sitl` (the SITL stub sends to udpout:127.0.0.1:14540) and
# against PX4 SITL's offboard API port. Every key is optional; docs/configuration.md lists them all
# with types, defaults and units. An unknown key, a wrong type or an impossible value stops the
# service with one line naming the key and exit code 2.

link:
  url: "udpin:127.0.0.1:14540"   # autopilot link: udpin:/udpout:/tcp:HOST:PORT, or /dev/ttyAMA0,921600
  baud: 57600                    # serial only, when the URL carries no ,BAUD

range_link:
  url: null                      # a ranging radio on its own link (e.g. "udpin:127.0.0.1:14600"); null = same link

range_source:                    # which DISTANCE_SENSOR carries the target ranges (not the downward rangefinder)
  system_id: null                # null = the autopilot's system id
  component_id: 158
  sensor_id: 7
  use_covariance: true           # noise from DISTANCE_SENSOR.covariance; false = always estimator.sigma_r
                                 # (set false for radios that put something else there, e.g. 100 or 1 cm^2)

autopilot:
  system_id: 1                   # only this system's component-1 heartbeats are the vehicle's (not the GCS's)
  flavour: auto                  # auto | px4 | ardupilot (auto: from HEARTBEAT.autopilot)

identity:
  system_id: null                # null = the vehicle's system id
  component_id: 191              # MAV_COMP_ID_ONBOARD_COMPUTER

guidance:
  strategy: plan                 # separate the ring's hypotheses, then band (docs/guidance.md);
                                 # analytic = the paper's one-step law
  speed: 8.0                     # m/s
  max_turn_rate: 0.5             # rad/s, the heading never changes faster
  setpoint_rate: 10.0            # Hz (>= 5; PX4 needs > 2 to stay in OFFBOARD)
  altitude: 15.0                 # m above home, held by a P controller on the down velocity

estimator:
  q: 0.05                        # m^2/s^3, target acceleration noise at its worst (q/10 runs too)
  sigma_r: 1.0                   # m, range noise when DISTANCE_SENSOR carries no covariance
  init: {mode: ring}             # start from the first range alone (no prior on the target)

engagement:
  policy: wait_for_pilot         # wait_for_pilot: the pilot/GCS selects OFFBOARD/GUIDED | auto_engage
  arm: false                     # auto_engage only
  takeoff: false                 # auto_engage only (needs arm)
  takeoff_altitude: 15.0         # m
  resume_after_failsafe: false   # after stale data / link loss, stay stopped until the pilot acts

safety:
  geofence_radius: 300.0         # m around home: outside it the service holds position
  min_standoff: 5.0              # m (3-D): never close on the target inside this, by estimate or measured range
  max_data_age: 1.0              # s: older position or range data stops commanding
  link_timeout: 3.0              # s without an autopilot heartbeat = link lost

logging:
  tlog_dir: tlogs                # one tlog per run, named by its UTC start time; null = none
  tlog_max_file_bytes: 67108864  # 64 MiB, then a new file
  tlog_max_total_bytes: 1073741824  # 1 GiB for the directory, oldest deleted first
  tlog_min_free_bytes: 268435456    # stop writing tlogs below 256 MiB free (the service keeps flying)
  level: INFO                    # DEBUG | INFO | WARNING | ERROR (stderr; journald under systemd)

signing:
  key_file: null                 # MAVLink 2 signing key (32 bytes or 64 hex digits, chmod 600); null = unsigned

backend: pymavlink
