"""rangeloc-mav: range-only active target localisation guidance for PX4/ArduPilot companions.

Functional core (pure, synchronous, SI units, local NED frame):
  guidance/    the paper's optimal heading, information metrics, reference solvers
  estimation/  range measurements, the EKF, its initialisers
  localiser    the one step that the simulator and the service both run
Imperative shell: mavlink/ (links, tlog), service/ (supervisor, streamer, systemd), cli.
"""

__version__ = "0.1.0"
