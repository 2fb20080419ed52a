"""The supervisor state machine: every transition, fed events by hand (no I/O, no clocks)."""

from __future__ import annotations

import pytest

from rangeloc_mav.config import EngagementConfig, SafetyConfig
from rangeloc_mav.service.supervisor import (
    RESELECT_CONFIRM_S,
    TRACKING_EXIT_FACTOR,
    TRACKING_HOLD_S,
    ArmCommand,
    EngageCommand,
    State,
    StateChange,
    Stream,
    Supervisor,
    TakeoffCommand,
)

SAFETY = SafetyConfig(geofence_radius=100.0, min_standoff=5.0, max_data_age=0.5, link_timeout=3.0)
ALT = 15.0


def make(policy: str = "wait_for_pilot", **eng: object) -> Supervisor:
    return Supervisor(EngagementConfig(policy=policy, **eng), SAFETY, altitude=ALT)  # type: ignore[arg-type]


def feed(s: Supervisor, t: float, *, mode_ours: bool, flavour: str = "px4", armed: bool = True,
         alt: float = ALT, est: bool = True, converged: bool = False, pos: tuple[float, float] = (0.0, 0.0),
         heartbeat: bool = True, restarted: bool = False, settled: bool | None = None) -> list[object]:
    """Everything fresh at time t."""
    out: list[object] = []
    if heartbeat:
        out += s.heartbeat(t, flavour=flavour, mode_ours=mode_ours, armed=armed,
                           mode_name="OFFBOARD" if mode_ours else "POSCTL")
    out += s.position(t, pos[0], pos[1], alt)
    out += s.range_received(t)
    out += s.estimate(t, valid=est, converged=converged, restarted=restarted, settled=settled)
    return out


def changes(actions: list[object]) -> list[StateChange]:
    return [a for a in actions if isinstance(a, StateChange)]


def test_starts_waiting_and_first_heartbeat_gives_standby() -> None:
    s = make()
    assert s.state == State.WAITING_FOR_VEHICLE and s.stream == Stream.NONE
    acts = s.heartbeat(0.0, flavour="px4", mode_ours=False, armed=False)
    assert s.state == State.STANDBY
    (c,) = changes(acts)
    assert (c.old, c.new) == (State.WAITING_FOR_VEHICLE, State.STANDBY)
    assert c.text.startswith("rangeloc: standby")


def test_px4_standby_streams_hold_only_with_valid_estimate_and_fresh_data() -> None:
    s = make()
    feed(s, 0.0, mode_ours=False, est=False)
    assert (s.state, s.stream) == (State.STANDBY, Stream.NONE)
    feed(s, 0.1, mode_ours=False, est=True)
    assert (s.state, s.stream) == (State.STANDBY, Stream.HOLD)
    s.tick(0.1 + SAFETY.max_data_age + 0.01)  # data stale: offer withdrawn (no latch: never engaged)
    assert (s.state, s.stream) == (State.STANDBY, Stream.NONE)
    assert s.latched is None


def test_ardupilot_standby_streams_nothing() -> None:
    s = make()
    feed(s, 0.0, mode_ours=False, flavour="ardupilot", est=True)
    assert (s.state, s.stream) == (State.STANDBY, Stream.NONE)


def test_pilot_selects_mode_initialising_then_tracking() -> None:
    s = make()
    feed(s, 0.0, mode_ours=False)
    acts = feed(s, 0.1, mode_ours=True)
    assert (s.state, s.stream) == (State.INITIALISING, Stream.GUIDANCE)
    assert [c.new for c in changes(acts)] == [State.INITIALISING]
    feed(s, 0.2, mode_ours=True, converged=True)
    assert (s.state, s.stream) == (State.TRACKING, Stream.GUIDANCE)
    feed(s, 0.3, mode_ours=True, converged=False, restarted=True)  # re-initialised estimator
    assert s.state == State.INITIALISING


def test_tracking_rides_out_a_brief_loss_of_converged() -> None:
    """A converged estimate that is not converged for a range or two (a sigma or NIS window
    crossing its bound) stays `tracking`: no StateChange, no STATUSTEXT. Sustained for
    TRACKING_HOLD_S it is `initialising`; a restart, or no valid estimate, leaves at once."""
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    assert s.state == State.TRACKING
    dt = 0.125  # exact in binary: the hold's end is compared without rounding noise
    acts = feed(s, dt, mode_ours=True, converged=False) + feed(s, 2 * dt, mode_ours=True, converged=True)
    assert s.state == State.TRACKING and changes(acts) == []
    acts = []
    k = 3
    while k * dt < 2 * dt + TRACKING_HOLD_S:  # last converged at 2 dt: held for TRACKING_HOLD_S
        acts += feed(s, k * dt, mode_ours=True, converged=False)
        assert s.state == State.TRACKING, k * dt
        k += 1
    acts += feed(s, k * dt, mode_ours=True, converged=False)
    assert (s.state, s.stream, s.reason) == (State.INITIALISING, Stream.GUIDANCE, "estimate not converged")
    assert [(c.new, c.time) for c in changes(acts)] == [(State.INITIALISING, 2 * dt + TRACKING_HOLD_S)]
    # the hold is counted from the last converged estimate, also on ticks without ranges
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    feed(s, 0.1, mode_ours=True, converged=False)
    s.tick(0.5)
    assert s.state == State.TRACKING
    feed(s, 0.6, mode_ours=True, converged=False, restarted=True)
    assert s.state == State.INITIALISING
    # no valid estimate: at once, and holding position
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    feed(s, 0.1, mode_ours=True, est=False)
    assert (s.state, s.stream, s.reason) == (State.INITIALISING, Stream.HOLD, "no estimate yet")


def test_tracking_stays_while_the_estimate_is_settled() -> None:
    """Hysteresis: `tracking` is entered on `converged` (1-sigma < converged_radius) and left only
    when the estimate is no longer `settled` (1-sigma < TRACKING_EXIT_FACTOR x converged_radius) for
    TRACKING_HOLD_S, or at once on a restart. A settled estimate does not enter `tracking`."""
    assert TRACKING_EXIT_FACTOR > 1.0
    s = make()
    feed(s, 0.0, mode_ours=True, converged=False, settled=True)
    assert s.state == State.INITIALISING  # settled alone never enters
    acts = feed(s, 0.5, mode_ours=True, converged=True)
    assert [c.new for c in changes(acts)] == [State.TRACKING]
    acts = []
    for k in range(1, 101):  # 10 s with the 1-sigma between the two thresholds
        acts += feed(s, 0.5 + 0.1 * k, mode_ours=True, converged=False, settled=True)
    assert s.state == State.TRACKING and changes(acts) == []
    # above the exit threshold: out once the hold since the last converged estimate is over (long ago)
    acts = feed(s, 10.6, mode_ours=True, converged=False, settled=False)
    assert [(c.new, c.time) for c in changes(acts)] == [(State.INITIALISING, 10.6)]
    # a restart leaves at once, settled or not
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    feed(s, 0.1, mode_ours=True, converged=False, settled=True, restarted=True)
    assert s.state == State.INITIALISING


def test_engaged_without_estimate_holds_and_climbing_holds() -> None:
    s = make()
    feed(s, 0.0, mode_ours=True, est=False)
    assert (s.state, s.stream, s.reason) == (State.INITIALISING, Stream.HOLD, "no estimate yet")
    feed(s, 0.1, mode_ours=True, alt=3.0)
    assert (s.state, s.stream, s.reason) == (State.INITIALISING, Stream.HOLD, "climbing")
    feed(s, 0.2, mode_ours=True, alt=ALT - 1.0)
    assert s.stream == Stream.GUIDANCE


def test_pilot_mode_change_stops_at_once_and_never_reengages() -> None:
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    assert s.state == State.TRACKING
    acts = s.heartbeat(1.0, flavour="px4", mode_ours=False, armed=True, mode_name="POSCTL")
    assert (s.state, s.stream) == (State.STANDBY, Stream.NONE)
    (c,) = changes(acts)
    assert "pilot" in c.reason and c.severity == 4
    # everything fresh and valid again: a PX4 would accept hold setpoints, we still send none
    for k in range(20):
        feed(s, 1.1 + 0.1 * k, mode_ours=False)
        assert s.stream == Stream.NONE
    assert s.latched == "pilot"


def test_ardupilot_pilot_reselecting_guided_is_their_choice() -> None:
    """Once every heartbeat has shown GUIDED for RESELECT_CONFIRM_S (two at ArduPilot's 4 Hz)."""
    s = make()
    feed(s, 0.0, mode_ours=True, flavour="ardupilot", converged=True)
    feed(s, 1.0, mode_ours=False, flavour="ardupilot")
    assert s.stream == Stream.NONE
    feed(s, 2.0, mode_ours=True, flavour="ardupilot", converged=True)
    assert s.stream == Stream.NONE and s.latched == "pilot"
    feed(s, 2.0 + RESELECT_CONFIRM_S, mode_ours=True, flavour="ardupilot", converged=True)
    assert (s.state, s.stream) == (State.TRACKING, Stream.GUIDANCE)


@pytest.mark.parametrize("late", [[1.05], [1.05, 1.06, 1.07], [1.1, 1.35, 1.6]])
def test_late_heartbeats_in_our_mode_do_not_clear_a_pilot_latch(late: list[float]) -> None:
    """After the pilot's LOITER, heartbeats still showing GUIDED arrive late: one, a burst, or
    interleaved with the real ones over a second route (each real one, showing LOITER, follows
    a late copy). None of them clears the latch: nothing is streamed."""
    s = make()
    feed(s, 0.0, mode_ours=True, flavour="ardupilot", converged=True)
    feed(s, 1.0, mode_ours=False, flavour="ardupilot")
    assert s.latched == "pilot"
    streams = []
    for t in late:
        s.heartbeat(t, flavour="ardupilot", mode_ours=True, armed=True, mode_name="GUIDED")  # a late copy
        streams.append(s.stream)
        feed(s, t + 0.01, mode_ours=False, flavour="ardupilot")  # the real one after it
        streams.append(s.stream)
    assert set(streams) == {Stream.NONE} and s.latched == "pilot"


@pytest.mark.parametrize("stale", ["position", "range"])
def test_stale_data_while_engaged_is_failsafe_and_latches(stale: str) -> None:
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    t = 0.4
    s.heartbeat(t, flavour="px4", mode_ours=True, armed=True)
    if stale == "position":
        s.range_received(t)
    else:
        s.position(t, 0.0, 0.0, ALT)
    s.tick(0.6)
    assert (s.state, s.stream) == (State.FAILSAFE, Stream.NONE)
    assert stale in s.reason
    feed(s, 0.7, mode_ours=True, converged=True)  # fresh again: still stopped (resuming is a decision)
    assert (s.state, s.stream) == (State.FAILSAFE, Stream.NONE)
    feed(s, 0.8, mode_ours=False, converged=True)  # PX4 fell back: still no hold offer
    assert s.stream == Stream.NONE


@pytest.mark.parametrize("stale", ["position", "range"])
def test_may_stream_is_the_data_age_rule_and_a_refused_send_stops_at_once(stale: str) -> None:
    """may_stream(now) is pure (no state change, no latch) and says no exactly when the data is
    older than max_data_age; send_refused(now) then gives failsafe at that time, not a tick later."""
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    if stale == "position":
        s.range_received(0.25)
    else:
        s.position(0.25, 0.0, 0.0, ALT)
    assert s.may_stream(0.5) and s.may_stream(SAFETY.max_data_age)  # age == max: still fresh
    assert not s.may_stream(0.5001) and not s.may_stream(0.6)
    assert (s.state, s.stream, s.latched, s.changes[-1].time) == (State.TRACKING, Stream.GUIDANCE, None, 0.0)
    acts = s.send_refused(0.5001)
    (c,) = changes(acts)
    assert (c.old, c.new, c.time) == (State.TRACKING, State.FAILSAFE, 0.5001)
    assert stale in c.reason and (s.stream, s.latched) == (Stream.NONE, "failsafe")


def test_may_stream_says_no_once_the_link_is_lost() -> None:
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    for k in range(1, 30):  # data flowing, heartbeats gone for link_timeout
        feed(s, 0.1 * k, mode_ours=True, converged=True, heartbeat=False)
    assert s.may_stream(3.0) and not s.may_stream(3.05)
    s.send_refused(3.05)
    assert (s.state, s.stream, s.reason) == (State.FAILSAFE, Stream.NONE, "link lost")


def test_standby_hold_offer_is_refused_without_a_latch() -> None:
    s = make()
    feed(s, 0.0, mode_ours=False)  # PX4 standby: hold offer
    assert s.stream == Stream.HOLD and not s.may_stream(0.6)
    s.send_refused(0.6)
    assert (s.state, s.stream, s.latched) == (State.STANDBY, Stream.NONE, None)


def test_resume_after_failsafe_when_configured() -> None:
    s = make(resume_after_failsafe=True)
    feed(s, 0.0, mode_ours=True, converged=True)
    s.tick(1.0)
    assert s.state == State.FAILSAFE
    feed(s, 1.5, mode_ours=False, converged=True)  # PX4 in its failsafe: offer setpoints again
    assert (s.state, s.stream) == (State.STANDBY, Stream.HOLD)
    feed(s, 1.6, mode_ours=True, converged=True)  # PX4 returned to OFFBOARD by itself
    assert s.state == State.TRACKING


def test_link_loss_while_engaged_is_failsafe_then_standby_latched() -> None:
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    s.position(3.1, 0.0, 0.0, ALT)
    s.range_received(3.1)  # data still flowing (range radio on its own link), heartbeats gone
    s.tick(3.2)
    assert (s.state, s.stream, s.reason) == (State.FAILSAFE, Stream.NONE, "link lost")
    feed(s, 5.0, mode_ours=True, converged=True)  # link back
    assert (s.state, s.stream) == (State.FAILSAFE, Stream.NONE)


def test_link_loss_in_standby_is_waiting_for_vehicle_and_recovers() -> None:
    s = make()
    feed(s, 0.0, mode_ours=False)
    s.tick(3.5)
    assert s.state == State.WAITING_FOR_VEHICLE and s.latched is None
    feed(s, 4.0, mode_ours=False)
    assert (s.state, s.stream) == (State.STANDBY, Stream.HOLD)


def test_disarm_clears_the_latch() -> None:
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    feed(s, 1.0, mode_ours=False)
    assert s.latched == "pilot"
    feed(s, 2.0, mode_ours=False, armed=False)
    assert s.latched is None and s.stream == Stream.HOLD


def test_geofence_holds_and_stays_holding() -> None:
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    feed(s, 0.1, mode_ours=True, converged=True, pos=(80.0, 70.0))  # 106 m from home
    assert (s.state, s.stream) == (State.HOLDING, Stream.HOLD)
    feed(s, 0.2, mode_ours=True, converged=True, pos=(10.0, 0.0))
    assert s.state == State.HOLDING
    feed(s, 0.3, mode_ours=False)  # the pilot takes it from there
    assert (s.state, s.stream) == (State.STANDBY, Stream.NONE)


def test_geofence_centre_is_home() -> None:
    s = make()
    s.home(0.0, 200.0, 0.0)
    feed(s, 0.0, mode_ours=True, converged=True, pos=(250.0, 0.0))
    assert s.state == State.TRACKING


def test_shutdown_stops_everything() -> None:
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    acts = s.shutdown(0.1, "SIGTERM")
    assert (s.state, s.stream) == (State.STOPPED, Stream.NONE)
    assert changes(acts)[0].reason == "SIGTERM"
    feed(s, 0.2, mode_ours=True, converged=True)
    assert s.state == State.STOPPED


def test_wait_for_pilot_never_sends_commands() -> None:
    s = make()
    acts: list[object] = []
    for k in range(50):
        acts += feed(s, 0.1 * k, mode_ours=False, armed=False)
    assert not [a for a in acts if isinstance(a, EngageCommand | ArmCommand | TakeoffCommand)]


def test_auto_engage_px4_prestreams_then_engages_arms_once() -> None:
    s = make("auto_engage", arm=True)
    acts: list[object] = []
    for k in range(10):  # 0.9 s of hold stream: too early for PX4
        acts += feed(s, 0.1 * k, mode_ours=False, armed=False)
    assert not [a for a in acts if isinstance(a, EngageCommand)]
    acts = []
    for k in range(10, 40):
        acts += feed(s, 0.1 * k, mode_ours=False, armed=False)
    engages = [a for a in acts if isinstance(a, EngageCommand)]
    assert 1 <= len(engages) <= 2  # retried every 2 s
    acts = feed(s, 4.0, mode_ours=True, armed=False)
    assert any(isinstance(a, ArmCommand) for a in acts)
    assert not any(isinstance(a, TakeoffCommand) for a in acts)  # PX4 climbs on vd
    feed(s, 4.1, mode_ours=True, armed=True)
    acts = feed(s, 5.0, mode_ours=False, armed=True)  # someone left: never re-enter
    for k in range(50):
        acts += feed(s, 5.1 + 0.1 * k, mode_ours=False, armed=True)
    assert not [a for a in acts if isinstance(a, EngageCommand | ArmCommand)]


def test_auto_engage_ardupilot_arms_and_takes_off_at_once() -> None:
    s = make("auto_engage", arm=True, takeoff=True, takeoff_altitude=12.0)
    acts = feed(s, 0.0, mode_ours=False, flavour="ardupilot", armed=False, alt=0.0)
    assert any(isinstance(a, EngageCommand) for a in acts)
    acts = feed(s, 0.5, mode_ours=True, flavour="ardupilot", armed=False, alt=0.0)
    kinds = [type(a) for a in acts]
    assert ArmCommand in kinds and TakeoffCommand in kinds
    assert kinds.index(ArmCommand) < kinds.index(TakeoffCommand)
    acts = feed(s, 3.0, mode_ours=True, flavour="ardupilot", armed=True, alt=5.0)
    assert not any(isinstance(a, ArmCommand | TakeoffCommand) for a in acts)


def test_every_change_is_recorded() -> None:
    s = make()
    feed(s, 0.0, mode_ours=False)
    feed(s, 0.1, mode_ours=True, converged=True)
    s.tick(1.0)
    # the heartbeat comes before the estimate in this feed: initialising, then tracking
    assert [c.new for c in s.changes] == [State.STANDBY, State.INITIALISING, State.TRACKING, State.FAILSAFE]


def test_an_estimate_older_than_max_data_age_stops_commanding() -> None:
    """Ranges and positions keep coming but no localiser step has run on them (a handler that
    failed): the command being flown is as old as its estimate, so commanding stops."""
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    for t in (0.2, 0.4):
        s.heartbeat(t, flavour="px4", mode_ours=True, armed=True)
        s.position(t, 0.0, 0.0, ALT)
        s.range_received(t)
    assert (s.state, s.stream) == (State.TRACKING, Stream.GUIDANCE) and s.may_stream(0.5)
    assert not s.may_stream(0.51)
    s.send_refused(0.51)
    assert (s.state, s.stream, s.reason) == (State.FAILSAFE, Stream.NONE, "estimate stale")
    assert s.latched == "failsafe"


def test_a_pilot_heartbeat_just_past_link_timeout_still_latches() -> None:
    """The first event after a gap past link_timeout is the heartbeat that shows the pilot's mode:
    no tick has noticed the gap, and it must latch as a takeover, never leave PX4 a hold offer."""
    s = make()
    feed(s, 0.0, mode_ours=True, converged=True)
    for k in range(1, 31):  # 3 s of data, the heartbeats lost
        feed(s, 0.1 * k, mode_ours=True, converged=True, heartbeat=False)
    assert s.state == State.TRACKING  # no tick has run since the link timed out
    s.heartbeat(3.02, flavour="px4", mode_ours=False, armed=True, mode_name="POSCTL")
    assert (s.stream, s.latched) == (Stream.NONE, "pilot")
    for k in range(1, 11):  # the pilot flies on, everything fresh: no hold stream to engage into
        feed(s, 3.02 + 0.1 * k, mode_ours=False)
        assert s.stream == Stream.NONE


def make_restarted(policy: str = "auto_engage", **eng: object) -> Supervisor:
    """A run started with the state file's record of an engaged flight (flight_record.py)."""
    return Supervisor(EngagementConfig(policy=policy, **eng), SAFETY, altitude=ALT,  # type: ignore[arg-type]
                      engaged_before=True)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_a_restart_in_the_air_never_auto_engages_the_flight_again(flavour: str) -> None:
    """Restarted in the air (a crash), the service first hears its earlier run's flight armed in the
    pilot's mode: auto_engage sends nothing, however long it waits, and not after the pilot lands
    and disarms either (ArduPilot SITL, flown: the restarted service asked for GUIDED on the landed
    vehicle, and with `arm: true` would have armed it). The earlier run's engagement counts as this
    run's, and the vehicle in another mode is latched as a takeover: no PX4 hold offer either,
    since PX4 returns to OFFBOARD by itself out of its offboard-loss failsafe once setpoints
    resume (the review of 2026-12-25: the offer took a crashed run's vehicle back). A pilot who
    selects the mode again (ArduPilot) is flown, as after any takeover."""
    s = make_restarted(arm=True)
    acts: list[object] = []
    for k in range(100):
        acts += feed(s, 0.1 * k, mode_ours=False, flavour=flavour, armed=True)
    assert s.taken_back and s.flight_engaged and s.latched == "pilot"
    assert not [a for a in acts if isinstance(a, EngageCommand | ArmCommand | TakeoffCommand)]
    assert (s.state, s.stream) == (State.STANDBY, Stream.NONE)
    piloted = make_restarted(arm=True)  # the same start, and the pilot selects the mode: flown
    feed(piloted, 0.0, mode_ours=False, flavour=flavour, armed=True)
    for k in range(1, 8):
        feed(piloted, 0.1 * k, mode_ours=True, flavour=flavour, armed=True)
        if 0.1 * (k - 1) < RESELECT_CONFIRM_S - 1e-9:
            assert piloted.stream == Stream.NONE, k
    assert piloted.state == State.INITIALISING and piloted.stream == Stream.GUIDANCE
    feed(s, 10.0, mode_ours=False, flavour=flavour, armed=False)  # landed, disarmed: the record goes
    assert not s.flight_engaged
    acts = []
    for k in range(1, 40):
        acts += feed(s, 10.0 + 0.1 * k, mode_ours=False, flavour=flavour, armed=False)
    assert not [a for a in acts if isinstance(a, EngageCommand | ArmCommand | TakeoffCommand)]


@pytest.mark.parametrize("policy", ["auto_engage", "wait_for_pilot"])
def test_a_restart_inside_px4s_offboard_loss_timeout_does_not_take_the_vehicle_back(policy: str) -> None:
    """Restarted within COM_OF_LOSS_T of the crash, the run's first heartbeat still shows OFFBOARD,
    and PX4 goes to AUTO_LOITER only then, before this run has commanded anything. That is the
    autopilot's failsafe taking the flight from the earlier run: latched as a takeover, no hold
    offer (the review of 2026-12-25 found the window: the first version latched only on the first
    heartbeat)."""
    s = make_restarted(policy)
    s.heartbeat(0.0, flavour="px4", mode_ours=True, armed=True, mode_name="OFFBOARD")
    assert s.state == State.STANDBY and s.latched is None  # no data yet: nothing commanded
    acts: list[object] = []
    for k in range(1, 60):
        acts += feed(s, 0.1 * k, mode_ours=False, flavour="px4", armed=True)
        assert s.stream == Stream.NONE, (k, s.reason)
    assert s.latched == "pilot" and s.taken_back and "earlier run" in s.reason
    assert not [a for a in acts if isinstance(a, EngageCommand | ArmCommand | TakeoffCommand)]
    flown = make_restarted(policy)  # still in OFFBOARD when the data comes: it flies on, as before
    feed(flown, 0.0, mode_ours=True, flavour="px4", armed=True)
    assert flown.stream == Stream.GUIDANCE and flown.latched is None
    feed(flown, 0.1, mode_ours=False, flavour="px4", armed=True)  # then a takeover, as ever
    assert (flown.stream, flown.latched) == (Stream.NONE, "pilot")


def test_the_record_is_kept_while_engaged_and_dropped_on_the_ground() -> None:
    """flight_engaged (what the state file says) turns on at the first engagement and off at the
    disarm; a record from a flight first heard on the ground is dropped at once and engages as
    usual; one first heard in our own mode (ArduPilot keeps GUIDED) flies on, as before."""
    s = make("auto_engage")
    feed(s, 0.0, mode_ours=False, armed=False)
    assert not s.flight_engaged
    feed(s, 0.1, mode_ours=True, armed=True)
    assert s.flight_engaged
    feed(s, 0.2, mode_ours=False, armed=True)  # the pilot: latched, still this flight
    assert s.flight_engaged
    feed(s, 0.3, mode_ours=False, armed=False)
    assert not s.flight_engaged
    grounded = make_restarted()
    acts: list[object] = []
    for k in range(40):
        acts += feed(grounded, 0.1 * k, mode_ours=False, armed=False)
    assert not grounded.flight_engaged and any(isinstance(a, EngageCommand) for a in acts)
    ours = make_restarted()
    feed(ours, 0.0, mode_ours=True, flavour="ardupilot", armed=True)
    assert not ours.taken_back and ours.stream == Stream.GUIDANCE


def test_a_first_start_auto_engages_a_vehicle_already_flying() -> None:
    """Without a record (the service's first run for this flight, the stub started in the air)
    auto_engage selects the mode as it always did: the rule is about our own earlier flight."""
    s = make("auto_engage")
    acts: list[object] = []
    for k in range(40):
        acts += feed(s, 0.1 * k, mode_ours=False, armed=True)
    assert not s.taken_back and any(isinstance(a, EngageCommand) for a in acts)


@pytest.mark.parametrize("outage", ["range data stale", "link lost"])
def test_a_failsafe_resume_keeps_the_geofence_latch(outage: str) -> None:
    """A stop for stale data or link loss while holding outside the geofence, then fresh data with
    `resume_after_failsafe`: the hold stays latched "until the pilot takes over" (rule 4). Before
    (found by the review of 2026-12-25) the failsafe latch replaced the geofence's and the resume
    cleared both: a PX4 flown back inside by its failsafe's RTL got the hold offer, returned to
    OFFBOARD by itself and was flown on guidance. Now no stream goes to a latched vehicle in
    another mode, and in our mode it gets the hold."""
    s = make(resume_after_failsafe=True)
    for k in range(10):
        feed(s, 0.1 * k, mode_ours=True, converged=True, pos=(50.0, 0.0))
    assert s.state == State.TRACKING
    t = 1.0
    feed(s, t, mode_ours=True, converged=True, pos=(150.0, 0.0))
    assert (s.state, s.stream) == (State.HOLDING, Stream.HOLD)
    if outage == "link lost":
        t += 4.0
    else:
        t += 1.0
        s.heartbeat(t, flavour="px4", mode_ours=True, armed=True, mode_name="OFFBOARD")
    s.tick(t)
    assert (s.state, s.stream) == (State.FAILSAFE, Stream.NONE)
    for _ in range(5):  # back inside in the autopilot's RTL, data fresh: resumed, still latched
        t += 0.1
        feed(s, t, mode_ours=False, converged=True, pos=(20.0, 0.0))
        assert (s.state, s.stream, s.latched) == (State.STANDBY, Stream.NONE, "geofence"), s.reason
        assert s.reason == "outside geofence (latched)"  # the fence's reason, not the failsafe's
    feed(s, t + 0.1, mode_ours=True, converged=True, pos=(20.0, 0.0))
    assert (s.state, s.stream) == (State.HOLDING, Stream.HOLD)


def test_state_changes_are_counted_and_only_the_latest_kept() -> None:
    """A flight of hours whose state flaps must not grow a list without end."""
    from rangeloc_mav.service.supervisor import CHANGES_KEPT

    s = make()
    t = 0.0
    for _ in range(CHANGES_KEPT):  # tracking -> initialising (a restart leaves at once) -> tracking ...
        t += 0.1
        feed(s, t, mode_ours=True, converged=True)
        t += 0.1
        feed(s, t, mode_ours=True, restarted=True)
    assert s.change_count > CHANGES_KEPT and len(s.changes) == CHANGES_KEPT
    assert s.changes[-1].time == pytest.approx(t)
