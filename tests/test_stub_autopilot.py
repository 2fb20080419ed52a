"""The stub's autopilot mode logic as pure code (no sockets): PX4 offboard, ArduPilot guided."""

from __future__ import annotations

import math

import pytest
from rangeloc_sim.autopilot import (
    ACCEPTED,
    SETPOINT_TYPE_MASK,
    TEMPORARILY_REJECTED,
    ArduPilot,
    Autopilot,
    Px4,
    px4_custom_mode,
)
from rangeloc_sim.world import Observer, ObserverLimits

LOCAL_NED = 1
DT = 0.02


def fly(ap: Autopilot, obs: Observer, t0: float, seconds: float, setpoint: tuple | None = None,
        sp_period: float = 0.1) -> float:
    """Step the vehicle like the stub does; optionally stream a setpoint; returns the end time."""
    t = t0
    next_sp = t0
    for _ in range(round(seconds / DT)):
        if setpoint is not None and t + 1e-9 >= next_sp:
            assert ap.accept_setpoint(t, SETPOINT_TYPE_MASK, LOCAL_NED, *setpoint).ok
            next_sp += sp_period
        ap.update(t)
        cmd = ap.control(t, obs, DT)
        obs.step(DT, cmd)
        ap.after_step(t + DT, obs)
        t += DT
    return t


def test_px4_custom_mode_numbers() -> None:
    assert px4_custom_mode(6) == 6 << 16
    ap = Px4()
    assert ap.custom_mode == (4 << 16) | (3 << 24)  # boots in HOLD, like the real SITL
    assert ap.modes["POSCTL"] == 3 << 16


def test_px4_offboard_needs_a_recent_setpoint() -> None:
    ap = Px4(com_of_loss_t=1.0)
    r = ap.set_mode(0.0, "OFFBOARD")
    assert r.result == TEMPORARILY_REJECTED and r.text
    ap.accept_setpoint(1.0, SETPOINT_TYPE_MASK, LOCAL_NED, 0.0, 0.0, 0.0, 0.0)
    assert ap.set_mode(2.1, "OFFBOARD").result == TEMPORARILY_REJECTED  # 1.1 s old
    assert ap.set_mode(1.9, "OFFBOARD").result == ACCEPTED  # a single recent one is enough
    assert ap.mode == "OFFBOARD"


def test_px4_climb_hold_fallback_and_return() -> None:
    ap, obs = Px4(com_of_loss_t=1.0), Observer(limits=ObserverLimits(max_speed=8.0))
    assert ap.arm(0.0, True).ok
    ap.accept_setpoint(0.0, SETPOINT_TYPE_MASK, LOCAL_NED, 0.0, 0.0, -2.0, 0.0)
    assert ap.set_mode(0.0, "OFFBOARD").ok
    t = fly(ap, obs, 0.0, 5.0, (0.0, 0.0, -2.0, 0.0))
    assert obs.altitude == pytest.approx(10.0, abs=0.1) and ap.in_air
    t = fly(ap, obs, t, 3.0, (4.0, 0.0, 0.0, 0.5))
    assert obs.vn == pytest.approx(4.0) and obs.yaw == pytest.approx(0.5)
    # setpoints stop: after COM_OF_LOSS_T it holds, with OFFBOARD still intended
    t_last = t - 0.1
    t = fly(ap, obs, t, 0.9)
    assert ap.mode == "OFFBOARD"
    t = fly(ap, obs, t, 0.3)
    assert ap.mode == "AUTO_LOITER" and ap.intended == "OFFBOARD"
    assert t - t_last >= 1.0
    t = fly(ap, obs, t, 2.0)
    assert obs.speed < 1e-6 and obs.altitude == pytest.approx(10.0, abs=0.15)
    # setpoints resume: back to OFFBOARD with no mode command
    t = fly(ap, obs, t, 0.1, (0.0, 3.0, 0.0, 0.0))
    assert ap.mode == "OFFBOARD"
    assert ap.statustexts  # it says so


def test_px4_no_return_after_another_mode_was_selected() -> None:
    ap, obs = Px4(), Observer()
    ap.arm(0.0, True)
    t = fly(ap, obs, 0.0, 0.1, (0.0, 0.0, -1.0, 0.0))
    ap.set_mode(t, "OFFBOARD")
    t = fly(ap, obs, t, 1.0, (0.0, 0.0, -1.0, 0.0))
    t = fly(ap, obs, t, 2.0)
    assert ap.mode == "AUTO_LOITER"
    assert ap.set_mode(t, "POSCTL").ok  # the pilot or the GCS takes over
    fly(ap, obs, t, 1.0, (1.0, 0.0, 0.0, 0.0))
    assert ap.mode == "POSCTL"


def test_px4_takeoff_and_refused_disarm_in_air() -> None:
    ap, obs = Px4(takeoff_altitude=5.0), Observer()
    assert ap.takeoff(0.0, None).result == TEMPORARILY_REJECTED  # disarmed
    ap.arm(0.0, True)
    assert ap.takeoff(0.0, None).ok and ap.mode == "AUTO_TAKEOFF"
    fly(ap, obs, 0.0, 8.0)
    assert obs.altitude == pytest.approx(5.0, abs=0.25) and ap.mode == "AUTO_LOITER"
    assert not ap.arm(8.0, False).ok
    assert ap.arm(8.0, False, force=True).ok


def test_setpoint_masks_and_frames_refused_with_text() -> None:
    for ap in (Px4(), ArduPilot()):
        r = ap.accept_setpoint(0.0, 0x0DF8, LOCAL_NED, 1.0, 0.0, 0.0, 0.0)  # position mask
        assert not r.ok and "type_mask" in (r.text or "")
        r = ap.accept_setpoint(0.0, SETPOINT_TYPE_MASK, 8, 1.0, 0.0, 0.0, 0.0)  # BODY_NED
        assert not r.ok and r.text
        assert not ap.accept_setpoint(0.0, SETPOINT_TYPE_MASK, LOCAL_NED, math.nan, 0, 0, 0).ok


def _ardupilot_in_air() -> tuple[ArduPilot, Observer, float]:
    ap, obs = ArduPilot(takeoff_altitude=10.0, guid_timeout=3.0), Observer(limits=ObserverLimits(8.0, 0.5))
    assert not ap.takeoff(0.0, None).ok  # not GUIDED
    assert ap.set_mode(0.0, "GUIDED").ok and ap.arm(0.0, True).ok
    assert ap.takeoff(0.0, None).ok
    # velocity targets during take-off are ignored silently
    t = fly(ap, obs, 0.0, 4.0, (5.0, 0.0, 0.0, 0.0))
    assert ap.taking_off and obs.speed == 0.0 and obs.altitude > 5.0
    t = fly(ap, obs, t, 8.0)
    assert obs.altitude == pytest.approx(10.0, abs=0.25) and not ap.taking_off
    return ap, obs, t


def test_ardupilot_ignores_targets_outside_guided_and_on_ground() -> None:
    ap, obs = ArduPilot(), Observer()
    ap.arm(0.0, True)
    fly(ap, obs, 0.0, 2.0, (5.0, 0.0, -1.0, 0.0))  # STABILIZE, on the ground
    assert ap.setpoint is None and obs.speed == 0.0 and obs.altitude == 0.0
    ap2, obs2, t = _ardupilot_in_air()
    ap2.set_mode(t, "LOITER")
    fly(ap2, obs2, t, 2.0, (5.0, 0.0, 0.0, 0.0))
    assert obs2.speed < 1e-6


def test_ardupilot_guid_timeout_then_brake() -> None:
    ap, obs, t = _ardupilot_in_air()
    t = fly(ap, obs, t, 2.0, (6.0, 0.0, 0.0, 1.0))
    assert obs.vn == pytest.approx(6.0, abs=1e-6)
    t_last = t - 0.1
    speeds = []
    while t < t_last + 6.0:
        t = fly(ap, obs, t, 0.1)
        speeds.append((t - t_last, obs.speed))
    # keeps the velocity for exactly GUID_TIMEOUT, then stops within ~1.5 s; yaw and altitude held
    assert all(v == pytest.approx(6.0) for dt, v in speeds if dt < 2.95)
    assert all(v < 6.0 for dt, v in speeds if dt > 3.1)
    assert all(v < 1e-6 for dt, v in speeds if dt > 4.5)
    assert obs.yaw == pytest.approx(1.0) and obs.altitude == pytest.approx(10.0, abs=0.15)


def test_ardupilot_auto_disarm_on_ground() -> None:
    ap, obs = ArduPilot(), Observer()
    ap.set_mode(0.0, "GUIDED")
    ap.arm(0.0, True)
    fly(ap, obs, 0.0, 11.0)
    assert not ap.armed and ap.statustexts


def test_mode_aliases_across_flavours() -> None:
    assert ArduPilot().resolve("POSCTL") == "LOITER"
    assert Px4().resolve("LOITER") == "AUTO_LOITER"
    assert Px4().resolve("hold") == "AUTO_LOITER"
    assert Px4().resolve("nonsense") is None
