"""messages.py: SI conversion, mode decoding, encoders, tlog records, and the MessageFilter (fuzzed)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.estimation.estimate import Estimate
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.mavlink import messages as m
from rangeloc_mav.mavlink.codec import MavCodec

RADIO = m.RangeSource(1, 158, 7)


def from_wire(msg: object, system: int = 1, component: int = 1) -> object:
    """Pack with the given ids and decode: the message as the filter meets it."""
    out = MavCodec(system, component).decode(MavCodec(system, component).encode(msg))
    assert len(out) == 1
    return out[0]


def ds(
    cm: int,
    *,
    comp: int = 158,
    sid: int = 7,
    cov: int = 0,
    min_cm: int = 20,
    max_cm: int = 20000,
    orientation: int = 0,
    t_ms: int = 5000,
    system: int = 1,
) -> object:
    msg = mavlink2.MAVLink_distance_sensor_message(t_ms, min_cm, max_cm, cm, 3, sid, orientation, cov)
    return from_wire(msg, system, comp)


def hb(
    custom_mode: int,
    autopilot: int = mavlink2.MAV_AUTOPILOT_PX4,
    base_mode: int = 0,
    system: int = 1,
    comp: int = 1,
) -> object:
    return from_wire(
        mavlink2.MAVLink_heartbeat_message(2, autopilot, base_mode, custom_mode, 4, 3), system, comp
    )


def lpn(t_ms: int, x: float, y: float = 0.0, z: float = -10.0, vx: float = 0.0) -> object:
    return from_wire(mavlink2.MAVLink_local_position_ned_message(t_ms, x, y, z, vx, 0.0, 0.0))


# --- ranges -----------------------------------------------------------------------------------


def test_range_conversion_to_si() -> None:
    r = m.range_from_distance_sensor(ds(5129, cov=100, t_ms=52231), RADIO, None)
    assert isinstance(r, RangeMeasurement)
    assert r.range_m == pytest.approx(51.29) and r.time_s == pytest.approx(52.231)
    assert r.sigma_m == pytest.approx(0.1)  # sqrt(100 cm^2) = 10 cm
    assert r.source == "sys1/comp158/id7"


@pytest.mark.parametrize("cov", [0, 255])
def test_unknown_covariance(cov: int) -> None:
    assert m.range_from_distance_sensor(ds(500, cov=cov), RADIO, None).sigma_m is None
    assert m.range_from_distance_sensor(ds(500, cov=cov), RADIO, 1.5).sigma_m == 1.5
    assert m.range_from_distance_sensor(ds(500, cov=4), RADIO, 1.5, use_covariance=False).sigma_m == 1.5


@pytest.mark.parametrize(
    ("cm", "reason"),
    [
        (0, "zero distance"),
        (10, "below min_distance"),
        (20001, "above max_distance"),
        (65535, "no reading (UINT16_MAX)"),
    ],
)
def test_not_a_measurement(cm: int, reason: str) -> None:
    r = m.range_from_distance_sensor(ds(cm), RADIO, None)
    assert isinstance(r, m.RangeReject) and r.reason == reason


def test_only_the_configured_sensor() -> None:
    downward = ds(1500, comp=1, sid=0, orientation=25)  # PX4's own rangefinder on the same system
    assert m.range_from_distance_sensor(downward, RADIO, None).reason == "other sensor"
    assert m.range_from_distance_sensor(ds(1500, sid=3), RADIO, None).reason == "other sensor"
    assert m.range_from_distance_sensor(ds(1500, system=2), RADIO, None).reason == "wrong system"
    assert isinstance(m.range_from_distance_sensor(ds(1500), RADIO, None), RangeMeasurement)


# --- heartbeats and modes ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("main", "sub", "name"),
    [
        (1, 0, "MANUAL"),
        (2, 0, "ALTCTL"),
        (3, 0, "POSCTL"),
        (4, 2, "AUTO_TAKEOFF"),
        (4, 3, "AUTO_LOITER"),
        (4, 4, "AUTO_MISSION"),
        (4, 5, "AUTO_RTL"),
        (4, 6, "AUTO_LAND"),
        (5, 0, "ACRO"),
        (6, 0, "OFFBOARD"),
        (7, 0, "STABILIZED"),
    ],
)
def test_px4_modes(main: int, sub: int, name: str) -> None:
    s = m.vehicle_status_from_heartbeat(hb((main << 16) | (sub << 24)), 1)
    assert s is not None and s.flavour == "px4" and s.mode_name == name
    assert m.is_offboard_mode(s) == (name == "OFFBOARD")
    if name != "AUTO":
        cmd = m.set_mode_command("px4", name, 1)
        assert (cmd.command, cmd.param1, cmd.param2, cmd.param3) == (176, 1.0, main, sub)


@pytest.mark.parametrize(
    ("num", "name"),
    [
        (0, "STABILIZE"),
        (2, "ALT_HOLD"),
        (3, "AUTO"),
        (4, "GUIDED"),
        (5, "LOITER"),
        (6, "RTL"),
        (9, "LAND"),
        (16, "POSHOLD"),
        (17, "BRAKE"),
    ],
)
def test_ardupilot_copter_modes(num: int, name: str) -> None:
    s = m.vehicle_status_from_heartbeat(hb(num, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, base_mode=128), 1)
    assert s is not None and s.flavour == "ardupilot" and s.mode_name == name and s.armed
    assert m.is_offboard_mode(s) == (name == "GUIDED")
    cmd = m.set_mode_command("ardupilot", name, 1)
    assert (cmd.command, cmd.param1, cmd.param2) == (176, 1.0, num)


def test_heartbeats_that_are_not_the_vehicle() -> None:
    gcs = hb(0, mavlink2.MAV_AUTOPILOT_INVALID, system=255, comp=190)
    ours = from_wire(m.heartbeat(), 1, 191)
    fake_comp1 = hb(0, mavlink2.MAV_AUTOPILOT_INVALID)
    other_vehicle = hb(6 << 16, system=2)
    for msg in (gcs, ours, fake_comp1, other_vehicle):
        assert m.vehicle_status_from_heartbeat(msg, 1) is None
    assert m.heartbeat_reject_reason(gcs, 1) == "wrong system"
    assert m.heartbeat_reject_reason(ours, 1) == "wrong component"
    assert m.heartbeat_reject_reason(fake_comp1, 1) == "heartbeat not from an autopilot"


@pytest.mark.parametrize("vehicle_type", [mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_TYPE_GROUND_ROVER,
                                          mavlink2.MAV_TYPE_VTOL_TILTROTOR, mavlink2.MAV_TYPE_SUBMARINE])
def test_an_ardupilot_vehicle_that_is_not_a_copter_is_not_ours_to_fly(vehicle_type: int) -> None:
    """Its custom_mode 4 is not GUIDED (Plane: ACRO, Rover: HOLD) and our GUIDED request would set
    that mode: its heartbeats are rejected, by reason. PX4's modes do not depend on the vehicle."""
    msg = from_wire(mavlink2.MAVLink_heartbeat_message(vehicle_type, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                       128, 4, 4, 3), 1, 1)
    assert m.vehicle_status_from_heartbeat(msg, 1) is None
    assert m.heartbeat_reject_reason(msg, 1) == "ArduPilot vehicle that is not a copter"
    px4 = from_wire(mavlink2.MAVLink_heartbeat_message(vehicle_type, mavlink2.MAV_AUTOPILOT_PX4,
                                                       128, 6 << 16, 4, 3), 1, 1)
    assert m.vehicle_status_from_heartbeat(px4, 1) is not None
    for copter in sorted(m.ARDUCOPTER_TYPES):
        ok = from_wire(mavlink2.MAVLink_heartbeat_message(copter, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                          128, 4, 4, 3), 1, 1)
        assert m.is_offboard_mode(m.vehicle_status_from_heartbeat(ok, 1))


def test_offboard_and_hold_commands() -> None:
    assert m.offboard_mode_command("px4", 1).param2 == 6
    assert m.offboard_mode_command("ardupilot", 1).param2 == 4
    h = m.hold_mode_command("px4", 1)
    assert (h.param2, h.param3) == (4, 3)
    assert m.hold_mode_command("ardupilot", 1).param2 == 5
    with pytest.raises(ValueError, match="unknown PX4 mode"):
        m.set_mode_command("px4", "GUIDED", 1)


def test_arm_takeoff_interval() -> None:
    a = m.arm_command(1, 1)
    assert (a.command, a.param1) == (400, 1.0)
    t = m.takeoff_command("ardupilot", 1, 1, 15.0)
    assert (t.command, t.param7) == (22, 15.0)
    assert math.isnan(m.takeoff_command("px4", 1, 1, 15.0).param7)
    i = m.message_interval_command(mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20.0, 1, 1)
    assert (i.command, i.param1, i.param2) == (511, 32.0, 50000.0)
    assert m.message_interval_command(32, 0).param2 == -1.0


# --- setpoints --------------------------------------------------------------------------------


def test_velocity_setpoint_on_the_wire() -> None:
    sp = from_wire(m.velocity_setpoint(123456, 1, 1, 3.0, -4.0, 0.5, 4.0), 1, 191)
    assert sp.coordinate_frame == mavlink2.MAV_FRAME_LOCAL_NED and sp.type_mask == 0x09C7 == 2503
    assert (sp.vx, sp.vy, sp.vz) == (3.0, -4.0, 0.5)
    assert sp.yaw == pytest.approx(4.0 - 2 * math.pi, abs=1e-6)  # radians, wrapped to [-pi, pi]
    assert sp.time_boot_ms == 123456 and (sp.target_system, sp.target_component) == (1, 1)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_no_non_finite_setpoint(bad: float) -> None:
    with pytest.raises(ValueError, match="non-finite"):
        m.velocity_setpoint(0, 1, 1, bad, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        m.velocity_setpoint(0, 1, 1, 0.0, 0.0, 0.0, bad)


def test_altitude_hold_vd() -> None:
    assert m.altitude_hold_vd(-10.0, -15.0, 0.5, 2.0) == -2.0  # too low: climb (negative down), clamped
    assert m.altitude_hold_vd(-14.0, -15.0, 0.5, 2.0) == pytest.approx(-0.5)
    assert m.altitude_hold_vd(-16.0, -15.0, 0.5, 2.0) == pytest.approx(0.5)
    assert m.altitude_hold_vd(math.nan, -15.0, 0.5, 2.0) == 0.0


def test_statustext_cut_to_50() -> None:
    s = from_wire(m.statustext("é" + "a" * 60, mavlink2.MAV_SEVERITY_WARNING), 1, 191)
    assert s.text == "?" + "a" * 49 and s.severity == mavlink2.MAV_SEVERITY_WARNING


# --- the service's records --------------------------------------------------------------------


def test_estimate_record_round_trip() -> None:
    cov = np.array([[4.0, 0.5, 0.1, 0.2], [0.5, 9.0, 0.3, 0.4], [0.1, 0.3, 1.0, 0.05], [0.2, 0.4, 0.05, 2.0]])
    est = Estimate(123.456789, (40.5, -30.25), (1.5, -0.5), cov, healthy=True, converged=False,
                   range_sigma_m=1.25, target_q=0.005)
    back = m.decode_estimate_record(from_wire(m.estimate_record(est), 1, 191))
    assert back is not None
    assert back.time_s == pytest.approx(123.456789, abs=1e-6)
    assert back.position == pytest.approx((40.5, -30.25)) and back.velocity == pytest.approx((1.5, -0.5))
    np.testing.assert_allclose(back.covariance, cov, rtol=1e-6)
    assert back.healthy and not back.converged
    assert back.range_sigma_m == pytest.approx(1.25) and back.target_q == pytest.approx(0.005)


def test_decision_and_state_records() -> None:
    msg = from_wire(
        m.decision_record(
            12.5,
            heading=1.25,
            objective=-3.0,
            family=2,
            turn_limited=True,
            det_fim=1e-3,
            range_m=51.29,
            vn=5.0,
            ve=6.0,
            vd=-0.1,
            yaw=1.25,
            state_code=3,
        ),
        1,
        191,
    )
    d = m.decode_decision_record(msg)
    assert d is not None and d.family == 2 and d.turn_limited and d.state_code == 3
    assert (d.time_s, d.heading, d.range_m) == pytest.approx((12.5, 1.25, 51.29))
    assert math.isnan(d.observer_north)
    assert m.decode_estimate_record(msg) is None
    with pytest.raises(TypeError):
        m.decision_record(1.0, no_such_field=1.0)
    st_msg = from_wire(m.state_record("tracking"), 1, 191)
    assert m.decode_state_record(st_msg) == "tracking"
    assert m.decode_state_record(from_wire(m.statustext("hello"), 1, 191)) is None


# --- the message filter -----------------------------------------------------------------------


def test_filter_events_and_reasons() -> None:
    f = m.MessageFilter(range_source=RADIO)
    assert isinstance(f.classify(ds(5000)), m.RangeEvent)
    assert f.classify(ds(0)) == m.Rejected("zero distance", "DISTANCE_SENSOR")
    assert f.classify(ds(1500, comp=1, sid=0, orientation=25)) == m.Rejected(
        "other sensor", "DISTANCE_SENSOR"
    )
    assert isinstance(f.classify(hb(6 << 16)), m.StatusEvent)
    assert f.classify(hb(0, mavlink2.MAV_AUTOPILOT_INVALID, system=255, comp=190)).reason == "wrong system"
    assert f.classify(from_wire(m.heartbeat(), 1, 191)).reason == "wrong component"
    assert f.classify(from_wire(mavlink2.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0))) == m.Ignored(
        "ATTITUDE"
    )
    ack = from_wire(mavlink2.MAVLink_command_ack_message(176, 0, 0, 0, 1, 191))
    assert f.classify(ack) == m.CommandAckEvent(176, 0)
    gcs_ack = from_wire(mavlink2.MAVLink_command_ack_message(176, 0, 0, 0, 255, 190))
    assert f.classify(gcs_ack).reason == "ack for someone else"
    assert f.classify(from_wire(m.statustext("EKF ok"))) == m.StatusTextEvent(6, "EKF ok")
    assert dict(f.accepted) == {"RangeEvent": 1, "StatusEvent": 1, "CommandAckEvent": 1, "StatusTextEvent": 1}
    assert dict(f.rejections) == {
        "zero distance": 1,
        "other sensor": 1,
        "wrong system": 1,
        "wrong component": 1,
        "ack for someone else": 1,
    }


def test_filter_positions_nan_jump_reset() -> None:
    f = m.MessageFilter(max_position_jump_m=5.0, max_speed_m_s=20.0, jump_reset_after=3)
    assert f.classify(lpn(1000, 0.0)) == m.PositionEvent(m.PositionSample(1.0, 0, 0, -10, 0, 0, 0))
    assert f.classify(lpn(1100, 1.0)).reset is False  # 1 m in 0.1 s: plausible
    assert f.classify(lpn(1200, math.nan)).reason == "position not finite"
    assert f.classify(lpn(1200, 1.0, vx=math.inf)).reason == "position not finite"
    assert f.classify(lpn(1300, 500.0)).reason == "position jump"  # 499 m in 0.2 s
    assert f.classify(lpn(1400, 501.0)).reason == "position jump"
    ev = f.classify(lpn(1500, 502.0))  # third in a row: the origin moved, accept and reset
    assert isinstance(ev, m.PositionEvent) and ev.reset
    assert f.classify(lpn(1600, 502.5)).reset is False
    assert f.classify(lpn(200, 0.0)).reason == "position unconfirmed jump"  # time went back...
    assert f.classify(lpn(230, 0.0)).reset is True  # ... and stays back: an autopilot reboot
    assert f.rejections == {"position not finite": 2, "position jump": 2, "position unconfirmed jump": 1}


def test_filter_drops_duplicate_and_late_samples_and_passes_a_reboot() -> None:
    """Found by fuzzing the service (2026-12-25): one range 150 ms late restarted a converged track
    (time went backwards), 200 copies of one range were all used (the error 0.2 -> 11 m, the sigma
    shrinking), and one position 120 ms late cleared the pose history as a reboot. A stamp equal to
    the last is a duplicate, one up to OUT_OF_ORDER_S before it is late: both dropped, counted.
    Further back is a reboot only once the next sample confirms it (a review: one range 1.5 s
    stale still restarted the track): the range then goes on (the tracker restarts), the position
    resets."""
    f = m.MessageFilter()
    assert isinstance(f.classify(ds(1000, t_ms=5000)), m.RangeEvent)
    assert f.classify(ds(1000, t_ms=5000)).reason == "range duplicate"
    assert f.classify(ds(1200, t_ms=5000)).reason == "range duplicate"  # same instant, another reading
    assert f.classify(ds(1000, t_ms=4850)).reason == "range out of order"
    assert isinstance(f.classify(ds(1000, t_ms=5100)), m.RangeEvent)
    assert f.classify(ds(1000, t_ms=3500)).reason == "range unconfirmed jump"  # 1.6 s stale, alone
    assert isinstance(f.classify(ds(1000, t_ms=5200)), m.RangeEvent)  # the timeline goes on
    assert f.classify(ds(1000, t_ms=300)).reason == "range unconfirmed jump"  # the radio rebooted...
    assert isinstance(f.classify(ds(1000, t_ms=400)), m.RangeEvent)  # ... confirmed: passed on
    assert isinstance(f.classify(lpn(5000, 0.0)), m.PositionEvent)
    assert f.classify(lpn(5000, 0.0)).reason == "position duplicate"
    assert f.classify(lpn(4880, 0.0)).reason == "position out of order"
    assert f.classify(lpn(5100, 0.5)).reset is False  # the history was not cleared
    assert f.classify(lpn(300, 0.0)).reason == "position unconfirmed jump"  # the autopilot rebooted...
    assert f.classify(lpn(333, 0.0)).reset is True  # ... confirmed: the pose history starts again
    assert f.rejections == {"range duplicate": 2, "range out of order": 1, "range unconfirmed jump": 2,
                            "position duplicate": 1, "position out of order": 1,
                            "position unconfirmed jump": 1}


def test_a_stamp_far_ahead_waits_for_confirmation() -> None:
    """Fuzzing: a position 30 km off stamped 1000 s ahead passed the jump check (5 m + 40 m/s x
    1000 s) and latched a geofence hold; and (a review) one stamped 2**32-1 ms at the same place was
    accepted, so the next real one read as a reboot. A step over MAX_FORWARD_S (60 s) waits for the
    next sample to confirm it; a real gap within it is still allowed its distance."""
    f = m.MessageFilter()
    f.classify(lpn(5000, 0.0))
    assert f.classify(lpn(1_005_000, 30_000.0)).reason == "position unconfirmed jump"
    assert f.classify(lpn((1 << 32) - 1, 0.0)).reason == "position unconfirmed jump"
    assert f.classify(lpn(5100, 1.0)).reset is False
    assert isinstance(f.classify(lpn(27_700, 130.0)), m.PositionEvent)  # 22.6 s, 129 m: a real gap
    assert f.classify(ds(1000, t_ms=5000)).__class__ is m.RangeEvent
    assert f.classify(ds(1000, t_ms=(1 << 32) - 1)).reason == "range unconfirmed jump"
    assert isinstance(f.classify(ds(1000, t_ms=5100)), m.RangeEvent)


ALL_TYPES = sorted(mavlink2.mavlink_map.values(), key=lambda c: c.id)


def _field_values(cls: type, draw: st.DrawFn) -> list[object]:
    """Arbitrary values of the right wire types (so the message packs), including edge cases."""
    out: list[object] = []
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # wire order
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        alen = lengths[name]
        if ftype == "char":
            out.append(draw(st.binary(max_size=max(alen, 1))))
            continue
        if ftype in ("float", "double"):
            elem = st.floats(width=32 if ftype == "float" else 64)
        else:
            bits = int("".join(c for c in ftype if c.isdigit()) or 8)
            lo, hi = (
                (-(1 << (bits - 1)), (1 << (bits - 1)) - 1)
                if ftype.startswith("int")
                else (0, (1 << bits) - 1)
            )
            elem = st.one_of(st.sampled_from([lo, hi, 0]), st.integers(lo, hi))
        out.append(draw(st.lists(elem, min_size=alen, max_size=alen)) if alen else draw(elem))
    return out


@st.composite
def any_message(draw: st.DrawFn) -> object:
    cls = draw(
        st.sampled_from(
            [
                mavlink2.MAVLink_distance_sensor_message,
                mavlink2.MAVLink_heartbeat_message,
                mavlink2.MAVLink_local_position_ned_message,
                mavlink2.MAVLink_command_ack_message,
                mavlink2.MAVLink_statustext_message,
                *ALL_TYPES,
            ]
        )
    )
    msg = cls(*_field_values(cls, draw))
    system = draw(st.sampled_from([0, 1, 2, 255]))
    comp = draw(st.sampled_from([0, 1, 158, 190, 191, 255]))
    return from_wire(msg, system, comp)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(any_message(), min_size=1, max_size=8))
def test_filter_fuzz_never_raises_and_never_passes_garbage(msgs: list[object]) -> None:
    f = m.MessageFilter(range_source=RADIO)
    for msg in msgs:
        ev = f.classify(msg)
        if isinstance(ev, m.RangeEvent):
            r = ev.measurement
            assert (msg.get_srcSystem(), msg.get_srcComponent(), msg.id) == (1, 158, 7)
            assert math.isfinite(r.range_m) and 0 < r.range_m <= 655.34 and math.isfinite(r.time_s)
            assert r.sigma_m is None or (math.isfinite(r.sigma_m) and r.sigma_m > 0)
        elif isinstance(ev, m.PositionEvent):
            s = ev.sample
            assert all(math.isfinite(v) for v in (s.north, s.east, s.down, s.vn, s.ve, s.vd))
            assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1)
        elif isinstance(ev, m.StatusEvent):
            assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1)
            assert msg.autopilot in (mavlink2.MAV_AUTOPILOT_PX4, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
    total = sum(f.accepted.values()) + sum(f.rejections.values()) + sum(f.ignored.values())
    assert total == len(msgs)  # every message is accounted for exactly once


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=400), max_size=10))
def test_random_bytes_through_codec_and_filter(datagrams: list[bytes]) -> None:
    codec, f = MavCodec(1, 191), m.MessageFilter(range_source=RADIO)
    for d in datagrams:
        for msg in codec.decode(d):
            f.classify(msg)
    assert codec.stats.datagrams == len(datagrams)


def test_decision_family_codes_are_stable() -> None:
    """RL_CMD's `family` is the index in guidance.law.Family: the tlogs already written keep their
    meaning (the first four codes predate the others), and every family a strategy returns has one."""
    from rangeloc_mav.service.app import FAMILY_CODES

    assert [FAMILY_CODES[f] for f in ("tangent", "orthogonal", "arc_end", "previous")] == [0, 1, 2, 3]
    assert [FAMILY_CODES[f] for f in ("band_close", "band_open", "plan", "orbit", "pso")] == [4, 5, 6, 7, 8]
