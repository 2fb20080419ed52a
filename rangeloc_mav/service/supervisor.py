"""The supervisor: when the service may command the vehicle, as pure code.

Inputs are events with times (the service clock, seconds; under SITL speed-up it runs at the
vehicle's rate); outputs are the state, what the setpoint stream must carry (`stream`), and
actions for the shell (state changes to log and send as STATUSTEXT, engagement commands).
No I/O, no clocks: every rule is unit-testable by feeding events.

States (docs/service-behaviour.md):
  waiting_for_vehicle  no autopilot heartbeat for link_timeout (or never)
  standby              vehicle heard, not in OFFBOARD/GUIDED (or the pilot has control)
  initialising         in OFFBOARD/GUIDED, estimate not converged (or climbing, or no estimate yet)
  tracking             in OFFBOARD/GUIDED, estimate converged
  holding              in OFFBOARD/GUIDED, outside the geofence: zero-velocity setpoints
  failsafe             we stopped commanding: stale position/range data or link lost while engaged
  stopped              shutting down

Rules that never bend:
- Someone else leaving OFFBOARD/GUIDED while we command (the pilot, the GCS, an autopilot
  failsafe) stops the stream at once and latches: the service never re-enters the mode itself.
- A stop for stale data or link loss latches too: PX4 returns to OFFBOARD by itself when
  setpoints resume after its failsafe, so resuming is a decision (`resume_after_failsafe`).
- A latch clears when the vehicle disarms (a new flight), on `resume_after_failsafe` for
  failsafe latches once data is fresh again (back to a geofence latch the failsafe replaced, not
  past it), and when the pilot selects the mode again while we send nothing, shown by every
  heartbeat for RESELECT_CONFIRM_S (possible on ArduPilot; PX4 refuses OFFBOARD without setpoints).
- auto_engage sends mode/arm/takeoff commands only before the first engagement of this run, and
  an earlier run's engagement of the flight still under way counts as this run's
  (`engaged_before`, from the state file the shell keeps, and the vehicle first heard armed): a
  service that systemd restarted in the air, after a pilot's takeover or after its own crash let
  the autopilot's failsafe take over, leaves the vehicle in the mode it finds, and does not arm
  or take off again after the pilot lands it. With either policy, such a flight in another mode
  before this run has commanded it is latched as a takeover: no stream, so no PX4 hold offer,
  which would take PX4 back out of its offboard-loss failsafe. The pilot may still select the
  mode where the autopilot allows it (ArduPilot).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import StrEnum

from rangeloc_mav.config import EngagementConfig, SafetyConfig


class State(StrEnum):
    WAITING_FOR_VEHICLE = "waiting_for_vehicle"
    STANDBY = "standby"
    INITIALISING = "initialising"
    TRACKING = "tracking"
    HOLDING = "holding"
    FAILSAFE = "failsafe"
    STOPPED = "stopped"


# Numbers for the tlog's decision records (state_code).
STATE_CODES = {s: i for i, s in enumerate(State)}


class Stream(StrEnum):
    NONE = "none"  # send no setpoints
    HOLD = "hold"  # zero horizontal velocity, yaw held, altitude held
    GUIDANCE = "guidance"  # the localiser's last command


ENGAGED_STATES = frozenset({State.INITIALISING, State.TRACKING, State.HOLDING})

# MAV_SEVERITY
SEVERITY_WARNING = 4
SEVERITY_NOTICE = 5
SEVERITY_INFO = 6


@dataclass(frozen=True, slots=True)
class StateChange:
    time: float
    old: State
    new: State
    reason: str
    stream: Stream
    severity: int

    @property
    def text(self) -> str:
        """The STATUSTEXT line (cut to 50 characters by the encoder)."""
        return f"rangeloc: {self.new} ({self.reason})"


@dataclass(frozen=True, slots=True)
class EngageCommand:
    """Ask the vehicle into OFFBOARD/GUIDED (auto_engage only)."""


@dataclass(frozen=True, slots=True)
class ArmCommand:
    """Arm the vehicle (auto_engage with arm: true only)."""


@dataclass(frozen=True, slots=True)
class TakeoffCommand:
    """MAV_CMD_NAV_TAKEOFF (ArduPilot, auto_engage with takeoff: true only)."""

    altitude: float


Action = StateChange | EngageCommand | ArmCommand | TakeoffCommand

GEOFENCE_REASON = "outside geofence"

# Latch kinds.
_PILOT = "pilot"
_FAILSAFE = "failsafe"
_GEOFENCE = "geofence"
_SHUTDOWN = "shutdown"

# PX4 enters OFFBOARD only after setpoints streamed for about 1 s (measured on PX4 SITL, docs/sitl.md);
# wait a bit longer.
PX4_PRESTREAM_S = 1.5
# A pilot latch clears when the pilot selects our mode again while we send nothing, once every
# heartbeat has shown it for this long: one heartbeat that comes late, or a late burst over a second
# route (a range_link that also carries the autopilot), still showing our mode after the pilot's,
# must not clear it (docs/service-behaviour.md). Two ArduPilot heartbeats at 4 Hz, one at 1 Hz.
RESELECT_CONFIRM_S = 0.5
# Resend an unanswered auto-engage command after this long.
COMMAND_RETRY_S = 2.0
# Horizontal guidance waits while the vehicle is this far below the guidance altitude.
CLIMB_MARGIN_M = 2.0
# A converged estimate that drops out of `converged` for less than this stays `tracking`. Measured
# when a ring bank could still count as converged: its mixture covariance spiked for a range or two
# (1.8 -> 5.3 -> 2.8 m on the demo flight), and the state (and its STATUSTEXT) flapped 2-4 times per
# flight. A bank no longer counts (docs/estimator.md "Healthy and converged"); the hold stays for a
# single filter's sigma or NIS window crossing its bound briefly. Both states stream guidance, so
# this trades at most 1 s of reporting lag for no flapping. A restart or widening leaves at once.
TRACKING_HOLD_S = 1.0
# ... and one that is still within this factor of `converged_radius` stays `tracking` (hysteresis:
# enter below 3 m of position 1-sigma, leave above 4.5 m). Against real firmware (six flights of
# `plan`, ArduPilot Copter and PX4 SIH SITL, q = 0.05) the 1-sigma hovered at 2.7-3.7 m (median)
# after it first converged, while the error was 0.2-1.5 m: the state entered `tracking` 18 times in
# the six flights (1-5 each); flown again with this band, 10 times (1-3), the rest the 1-sigma really
# rising above 4.5 m, a restart or the pilot. The price: a falsely converged estimate (a bank
# collapsed onto a wrong cluster) stays `tracking` while its 1-sigma grows from 3 to 4.5 m (1.5 s
# on the one such flight, docs/real-firmware.md); the stream is guidance in both states.
TRACKING_EXIT_FACTOR = 1.5
# State changes kept in memory (a flight of hours must not grow a list); all are counted and logged.
CHANGES_KEPT = 256
# A vehicle below this altitude is on the ground (for the takeoff command).
AIRBORNE_M = 1.0


def inside_geofence(north: float, east: float, home: tuple[float, float], radius: float) -> bool:
    return math.hypot(north - home[0], east - home[1]) <= radius


class Supervisor:
    """Feed events, read `state` and `stream`; each event returns the actions it caused."""

    def __init__(
        self,
        engagement: EngagementConfig,
        safety: SafetyConfig,
        *,
        altitude: float,
        engaged_before: bool = False,
    ) -> None:
        self.engagement = engagement
        self.safety = safety
        self.altitude = altitude  # m, the guidance altitude (for the climb rule)
        self.state = State.WAITING_FOR_VEHICLE
        self.stream = Stream.NONE
        self.reason = "no heartbeat yet"
        self.changes: deque[StateChange] = deque(maxlen=CHANGES_KEPT)  # the latest, for tests and logs
        self.change_count = 0  # all of them (the summary's state_changes)
        # facts
        self._hb_time: float | None = None
        self._flavour: str | None = None
        self._mode_ours = False
        self._ours_since = math.inf  # since when every heartbeat has shown our mode (inf: the last did not)
        self._mode_name = ""
        self._armed = False
        self._pos_time: float | None = None
        self._pos: tuple[float, float] | None = None
        self._alt: float | None = None
        self._range_time: float | None = None
        self._est_time: float | None = None  # the last localiser step's
        self._est_valid = False
        self._est_converged = False
        self._est_settled = False  # within TRACKING_EXIT_FACTOR of converged: tracking may stay
        self._last_converged: float | None = None  # when the estimate was last converged (TRACKING_HOLD_S)
        self._home = (0.0, 0.0)
        # decisions
        self._latch: str | None = None
        self._latch_reason = ""
        # a failsafe latch that replaced a geofence latch: a resume goes back to the geofence's
        self._fence_under_failsafe = False
        self._engaged_once = False
        self._hold_since: float | None = None
        self._last_engage_cmd: float | None = None
        self._last_arm_cmd: float | None = None
        self._last_takeoff_cmd: float | None = None
        self._armed_once = False  # armed while engaged: auto-arm is done for this run
        self._takeoff_done = False
        # This flight was engaged, by this run or (engaged_before) an earlier one, and has not been
        # disarmed since: what the shell's state file records.
        self._flight_engaged = engaged_before
        self._taken_back = False  # this run started on an earlier run's flight, in another mode
        self._inherited = False  # ... on an earlier run's flight, and has not commanded it yet

    # --- events -------------------------------------------------------------------------------

    def heartbeat(
        self, now: float, *, flavour: str, mode_ours: bool, armed: bool, mode_name: str = ""
    ) -> list[Action]:
        """The autopilot's HEARTBEAT (only the configured autopilot's: a GCS heartbeat is not it)."""
        # Ours before: the last heartbeat said so and the link was up, or we are still commanding
        # on it (a heartbeat just past link_timeout, before any tick noticed the gap, that shows
        # the pilot's mode must still latch, not read as "it was not ours").
        was_ours = self._mode_ours and (self._link_up(now) or self.state in ENGAGED_STATES)
        was_armed = self._armed
        if self._hb_time is None:  # the first heartbeat of this run
            if self._flight_engaged and armed:  # an earlier run's flight, under way: engaged, as if by us
                self._engaged_once = self._armed_once = self._takeoff_done = True
                self._inherited = True
            self._flight_engaged = self._flight_engaged and armed  # on the ground: a new flight
        self._hb_time, self._flavour = now, flavour
        if not mode_ours:
            self._ours_since = math.inf
        elif self._ours_since == math.inf:
            self._ours_since = now  # the first of a run of heartbeats in our mode
        self._mode_ours, self._mode_name, self._armed = mode_ours, mode_name, armed
        if was_armed and not armed:  # disarmed: the flight is over
            self._flight_engaged = False
            if self._latch in (_PILOT, _FAILSAFE, _GEOFENCE):
                self._latch = None  # a new engagement is the pilot's
            self._fence_under_failsafe = False
            self._inherited = False
        if self._inherited and not mode_ours and self._latch is None and self.state not in ENGAGED_STATES:
            # An earlier run's flight in another mode before this run commanded it: someone else has
            # it (the pilot, or the autopilot's failsafe when the earlier run's setpoints stopped;
            # PX4 leaves OFFBOARD COM_OF_LOSS_T after them, so the first heartbeat may still show
            # it), as if they took it from this run: a pilot latch. On PX4 a hold offer would take
            # the vehicle back out of its offboard-loss failsafe, which returns to OFFBOARD by itself.
            self._taken_back = True
            self._set_latch(_PILOT, f"an earlier run's flight, in {mode_name or 'another mode'}")
        elif was_ours and not mode_ours and self.state in ENGAGED_STATES:
            self._set_latch(_PILOT, f"pilot took over ({mode_name or 'mode changed'})")
        elif (
            mode_ours and self._latch == _PILOT and self.stream == Stream.NONE
            and now - self._ours_since >= RESELECT_CONFIRM_S
        ):
            self._latch = None  # the pilot selected the mode while we sent nothing: their choice
        if mode_ours:
            self._engaged_once = True
            self._armed_once = self._armed_once or armed
        return self._update(now)

    def position(self, now: float, north: float, east: float, altitude: float) -> list[Action]:
        """A fresh LOCAL_POSITION_NED (altitude = -down, m above the local origin)."""
        if all(map(math.isfinite, (north, east, altitude))):
            self._pos_time, self._pos, self._alt = now, (north, east), altitude
        return self._update(now)

    def home(self, now: float, north: float, east: float) -> list[Action]:
        """HOME_POSITION in the local frame: the geofence centre (the origin until it arrives)."""
        if math.isfinite(north) and math.isfinite(east):
            self._home = (north, east)
        return self._update(now)

    def range_received(self, now: float) -> list[Action]:
        """A range from the configured source that the localiser can use arrived (accepted or gated:
        data is flowing). One that cannot be paired with a position is not: it says nothing new."""
        self._range_time = now
        return self._update(now)

    def estimate(self, now: float, *, valid: bool, converged: bool, restarted: bool = False,
                 settled: bool | None = None) -> list[Action]:
        """After each localiser step: is there an estimate to fly on, has it converged, was the
        filter restarted (or widened) on this step; `settled`: its position 1-sigma is within
        TRACKING_EXIT_FACTOR x converged_radius (None: the same as `converged`)."""
        self._est_time = now
        self._est_valid, self._est_converged = valid, valid and converged
        self._est_settled = valid and not restarted and (converged if settled is None else settled)
        if self._est_converged:
            self._last_converged = now
        elif restarted or not valid:
            self._last_converged = None
        return self._update(now)

    def tick(self, now: float) -> list[Action]:
        """Periodic: timeouts (link, data age) are noticed here, or at a refused send, if sooner."""
        return self._update(now)

    def send_refused(self, now: float) -> list[Action]:
        """The streamer did not send at `now` because `may_stream(now)` said no: the stop happens at
        this event (failsafe while commanding), not at the next tick."""
        return self._update(now)

    def shutdown(self, now: float, reason: str = "shutdown") -> list[Action]:
        """Stop commanding for good (SIGTERM/SIGINT)."""
        self._latch, self._latch_reason = _SHUTDOWN, reason
        return self._update(now)

    # --- facts --------------------------------------------------------------------------------

    @property
    def flight_engaged(self) -> bool:
        """This flight has been engaged (by this run or an earlier one) and not disarmed since: the
        shell keeps it in a file, so that a restarted service knows (`engaged_before`)."""
        return self._flight_engaged

    @property
    def taken_back(self) -> bool:
        """This run started on an earlier run's flight and found it in another mode (the pilot's, or
        a failsafe's) before commanding it: latched as a takeover, and auto_engage sends nothing in
        this run, as after any engagement of its own."""
        return self._taken_back

    @property
    def latched(self) -> str | None:
        return self._latch

    def may_stream(self, now: float) -> bool:
        """May a setpoint leave at `now`? The link is up and position, range and (once valid)
        estimate are no older than safety.max_data_age. Pure and cheap: the streamer asks it right
        before every send. It is the timing part of `_decide` (the same `_link_up` and
        `_stale_reason`), so a no here means `_decide(now)` streams nothing; `send_refused(now)`
        applies it."""
        return self._link_up(now) and self._stale_reason(now) is None

    def _link_up(self, now: float) -> bool:
        return self._hb_time is not None and now - self._hb_time <= self.safety.link_timeout

    def _fresh(self, t: float | None, now: float) -> bool:
        return t is not None and now - t <= self.safety.max_data_age

    def _stale_reason(self, now: float) -> str | None:
        if not self._fresh(self._pos_time, now):
            return "position data stale"
        if not self._fresh(self._range_time, now):
            return "range data stale"
        if self._est_valid and not self._fresh(self._est_time, now):
            # ranges arrive but no step has run on them (a handler failure): the command flown
            # is as old as the estimate it came from
            return "estimate stale"
        return None

    def _set_latch(self, kind: str, reason: str) -> None:
        if kind == _FAILSAFE and self._latch == _GEOFENCE:
            self._fence_under_failsafe = True
        elif kind == _PILOT:  # the pilot has taken over: the geofence latch is theirs to clear
            self._fence_under_failsafe = False
        self._latch, self._latch_reason = kind, reason

    # --- the rule -----------------------------------------------------------------------------

    def _update(self, now: float) -> list[Action]:
        state, stream, reason = self._decide(now)
        actions: list[Action] = []
        if stream == Stream.HOLD and self.stream == Stream.NONE:
            self._hold_since = now
        elif stream == Stream.NONE:
            self._hold_since = None
        if state != self.state:
            severity = SEVERITY_WARNING if state == State.FAILSAFE or self._latch == _PILOT else (
                SEVERITY_NOTICE if state in ENGAGED_STATES else SEVERITY_INFO)
            change = StateChange(now, self.state, state, reason, stream, severity)
            self.changes.append(change)
            self.change_count += 1
            actions.append(change)
        self.state, self.stream, self.reason = state, stream, reason
        if state in ENGAGED_STATES:
            self._flight_engaged = True
            self._inherited = False
        actions += self._engagement_actions(now)
        return actions

    def _decide(self, now: float) -> tuple[State, Stream, str]:
        """The state, the stream and why, from the facts and the latch; sets latches on breaches."""
        if self._latch == _SHUTDOWN:
            return State.STOPPED, Stream.NONE, self._latch_reason
        link_up = self._link_up(now)
        stale = self._stale_reason(now)
        if self._latch == _FAILSAFE and self.engagement.resume_after_failsafe and link_up and stale is None \
                and self._est_valid:
            # configured: resuming after our own failsafe is allowed, but not out of a geofence hold
            if self._fence_under_failsafe:
                self._set_latch(_GEOFENCE, GEOFENCE_REASON)
            else:
                self._latch = None
            self._fence_under_failsafe = False
        if not link_up:
            if self.state in ENGAGED_STATES:
                self._set_latch(_FAILSAFE, "link lost")
            if self._latch in (_FAILSAFE, _GEOFENCE):
                return State.FAILSAFE, Stream.NONE, "link lost" if self._hb_time else self._latch_reason
            why = "no heartbeat" if self._hb_time else "no heartbeat yet"
            return State.WAITING_FOR_VEHICLE, Stream.NONE, why
        if self._latch == _PILOT:
            return State.STANDBY, Stream.NONE, self._latch_reason
        if self._latch == _FAILSAFE:
            return State.FAILSAFE, Stream.NONE, self._latch_reason
        if not self._mode_ours:
            if self._latch == _GEOFENCE:
                # latched, in another mode without a pilot latch (a resume after a failsafe that
                # stopped a hold, the autopilot's RTL flying it in): no stream, so no PX4 re-entry
                return State.STANDBY, Stream.NONE, self._latch_reason + " (latched)"
            # PX4 refuses OFFBOARD without recent setpoints: offer a hold stream to engage into.
            offer = self._flavour == "px4" and stale is None and self._est_valid
            if offer:
                return State.STANDBY, Stream.HOLD, f"ready, {self._mode_name or 'not engaged'}"
            why = stale or ("no estimate yet" if not self._est_valid else self._mode_name or "not engaged")
            return State.STANDBY, Stream.NONE, why
        # in OFFBOARD/GUIDED
        if stale is not None:
            if self.state not in ENGAGED_STATES:  # not commanding yet: nothing to stop
                return State.STANDBY, Stream.NONE, stale
            self._set_latch(_FAILSAFE, stale)
            return State.FAILSAFE, Stream.NONE, stale
        if self._latch == _GEOFENCE or (
            self._pos is not None and not inside_geofence(*self._pos, self._home, self.safety.geofence_radius)
        ):
            self._set_latch(_GEOFENCE, GEOFENCE_REASON)
            return State.HOLDING, Stream.HOLD, GEOFENCE_REASON
        if self._alt is not None and self._alt < self.altitude - CLIMB_MARGIN_M:
            return State.INITIALISING, Stream.HOLD, "climbing"
        if not self._est_valid:
            return State.INITIALISING, Stream.HOLD, "no estimate yet"
        if not self._est_converged and not (
            self.state == State.TRACKING and (self._est_settled or (
                self._last_converged is not None and now - self._last_converged < TRACKING_HOLD_S))
        ):
            return State.INITIALISING, Stream.GUIDANCE, "estimate not converged"
        return State.TRACKING, Stream.GUIDANCE, "estimate converged"

    def _engagement_actions(self, now: float) -> list[Action]:
        """auto_engage: mode, arm and takeoff commands, before the first engagement of this run only."""
        e = self.engagement
        if e.policy != "auto_engage" or self._latch is not None or not self._link_up(now):
            return []
        actions: list[Action] = []
        if not self._mode_ours and not self._engaged_once and self.state == State.STANDBY:
            ready = self._est_valid and self._stale_reason(now) is None
            if self._flavour == "px4":
                ready = ready and self._hold_since is not None and now - self._hold_since >= PX4_PRESTREAM_S
            if ready and _due(self._last_engage_cmd, now):
                self._last_engage_cmd = now
                actions.append(EngageCommand())
        if self._mode_ours and e.arm and not self._armed and not self._armed_once \
                and _due(self._last_arm_cmd, now):
            self._last_arm_cmd = now
            actions.append(ArmCommand())
            # ArduPilot disarms on the ground if the takeoff does not follow at once (docs/sitl.md);
            # PX4 climbs on the setpoints' vd instead.
            if e.takeoff and self._flavour == "ardupilot" and (self._alt or 0.0) < AIRBORNE_M:
                self._last_takeoff_cmd = now
                actions.append(TakeoffCommand(e.takeoff_altitude))
        if self._mode_ours and self._armed and e.takeoff and self._flavour == "ardupilot" \
                and not self._takeoff_done:
            if (self._alt or 0.0) >= AIRBORNE_M:
                self._takeoff_done = True  # airborne: the takeoff worked
            elif _due(self._last_takeoff_cmd, now):
                self._last_takeoff_cmd = now
                actions.append(TakeoffCommand(e.takeoff_altitude))
        return actions


def _due(last: float | None, now: float) -> bool:
    return last is None or now - last >= COMMAND_RETRY_S


