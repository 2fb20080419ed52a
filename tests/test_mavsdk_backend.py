"""The service over MAVSDK (backend: mavsdk): the issue-6 end-to-end checks against the real stub.

Each flight is `rangeloc_mav.evaluation.demo.fly` (stub and service as two processes over UDP loopback,
a pilot client on a second stub link) with `backend: mavsdk`; the demo's `finally` stops both
processes (SIGTERM, then SIGKILL) and pytest-timeout bounds each test.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import threading
import time
from pathlib import Path
from typing import Any

import mavsdk.asyncio  # noqa: F401  (a hard dependency: imported, never skipped)
import pytest
import yaml
from pymavlink import mavutil

from rangeloc_mav.config import AppConfig, ConfigError, from_mapping
from rangeloc_mav.evaluation import demo
from rangeloc_mav.mavlink import mavsdk_link
from rangeloc_mav.mavlink import messages as mm
from rangeloc_mav.mavlink.codec import MavCodec
from rangeloc_mav.mavlink.mavsdk_link import MavsdkLink
from rangeloc_mav.mavlink.tlog import LINK_AUTOPILOT, LINK_SENT, read_tlog
from rangeloc_mav.service.app import FAMILY_CODES
from tests.timing import ExitTiming, recording_stop_process

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "config" / "scenarios" / "ring-start.yaml"  # the real geometry: 15 m up, slant ranges
SPEEDUP = 8.0
ERROR_BOUND_M = 3.0  # as the pymavlink e2e tests: final estimate vs truth after 25 s of guidance
TURN_RATE = 1.0  # rad/s, the paper scenario's limit


def fly(tmp: Path, autopilot: str, *, scenario: Path = PAPER, duration: float = 25.0) -> dict[str, Any]:
    args = argparse.Namespace(
        duration=duration, speedup=SPEEDUP, autopilot=autopilot, port=demo.free_udp_port(), out=str(tmp),
        json=True, scenario=str(scenario), config=str(demo.DEFAULT_CONFIG), seed=3, no_plots=True,
        backend="mavsdk", config_overrides={},  # the demo flag under test (--backend mavsdk)
    )
    timings: list[ExitTiming] = []
    with pytest.MonkeyPatch.context() as mp:  # a generous stop: a busy machine must not turn into SIGKILL
        mp.setattr(demo, "stop_process", recording_stop_process(timings))
        result = demo.fly(args)
    assert result["outcome"] == "flown", Path(result["service_log"]).read_text()[-3000:]
    assert result["service_exit_code"] == 0, (timings, Path(result["service_log"]).read_text()[-3000:])
    return result


def summary(r: dict[str, Any]) -> dict[str, Any]:
    return json.loads((Path(r["tlog"]).parent / "service-summary.json").read_text())


def sent_with_vehicle_time(tlog: str) -> list[tuple[float, Any]]:
    """Frames that left on the autopilot link, each with the vehicle time last heard before it."""
    vt, out = 0.0, []
    for rec in read_tlog(tlog):
        if rec.link_number == LINK_AUTOPILOT and hasattr(rec.msg, "time_boot_ms"):
            vt = max(vt, rec.msg.time_boot_ms / 1000.0)
        elif rec.link_number == LINK_SENT:
            out.append((vt, rec.msg))
    return out


# --- config -------------------------------------------------------------------------------------


def test_backend_setting_is_validated() -> None:
    assert from_mapping(AppConfig, {}).backend == "pymavlink"
    assert from_mapping(AppConfig, {"backend": "mavsdk"}).backend == "mavsdk"
    with pytest.raises(ConfigError) as exc:
        from_mapping(AppConfig, {"backend": "grpc"})
    assert exc.value.key == "backend"
    with pytest.raises(ConfigError) as exc:  # MAVSDK cannot sign: refuse rather than fly unsigned
        from_mapping(AppConfig, {"backend": "mavsdk", "signing": {"key_file": "/etc/key"}})
    assert exc.value.key == "signing.key_file"


def test_demo_has_backend_flag() -> None:
    p = argparse.ArgumentParser()
    demo.add_arguments(p)
    assert p.parse_args([]).backend == "pymavlink"
    assert p.parse_args(["--backend", "mavsdk"]).backend == "mavsdk"
    with pytest.raises(SystemExit):
        p.parse_args(["--backend", "grpc"])


# --- shutdown -----------------------------------------------------------------------------------


@pytest.mark.timeout(30)
@pytest.mark.parametrize(("wait_s", "expected"), [
    (3.0, ["call returned", "destroy", "closed"]),  # the call ends within the wait: then destroy
    (0.05, ["closed", "call returned"]),  # it outlives the wait: MAVSDK is not destroyed under it
])
def test_close_waits_for_the_mavsdk_call_in_flight(wait_s: float, expected: list[str],
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Destroying MAVSDK while one of its blocking calls ran crashed the service at SIGTERM (exit
    -11, 1 MAVSDK flight in 200 of scripts/repeat_e2e.py: the shutdown STATUSTEXT was still inside
    send_message). close() waits for the call in flight, then destroys; a call that outlives the
    wait leaves MAVSDK to the exit instead. The real MAVSDK, a stand-in call for the slow one."""

    monkeypatch.setattr(mavsdk_link, "CLOSE_WAIT_S", wait_s)

    async def go() -> list[str]:
        link = MavsdkLink("udpin:127.0.0.1:0", MavCodec(1, 191), lambda *_: None)
        await link.open()
        events: list[str] = []
        sdk = link._sdk
        assert sdk is not None
        real_destroy = sdk.destroy

        def destroy() -> None:
            events.append("destroy")
            real_destroy()

        sdk.destroy = destroy  # type: ignore[method-assign]
        started = threading.Event()

        def slow_call() -> None:
            started.set()
            time.sleep(0.3)
            events.append("call returned")

        call = asyncio.ensure_future(link._blocking(slow_call))
        assert await asyncio.to_thread(started.wait, 5.0)
        link.close()  # as the service's shutdown: the worker task cancelled, the thread still in the call
        events.append("closed")
        await asyncio.sleep(0.5)  # the slow call has returned by now
        call.cancel()
        return events

    assert asyncio.run(go()) == expected


@pytest.mark.timeout(30)
def test_an_engage_command_that_waited_too_long_is_dropped_not_run() -> None:
    """Mode, arm and takeoff commands wait in one queue behind each other, and an unanswered one holds
    the worker for up to COMMAND_TIMEOUT_S. One that waited longer than ENGAGE_MAX_AGE_S is dropped
    and counted: run late, an offboard.start could follow the pilot's takeover (the review of
    2026-12-25); the supervisor re-sends it while it still wants it. The real MAVSDK link and worker,
    stand-in calls for the slow command and for offboard.start (no autopilot answers here)."""

    async def go() -> tuple[list[str], dict[str, int]]:
        link = MavsdkLink("udpin:127.0.0.1:0", MavCodec(1, 191), lambda *_: None)
        await link.open()
        link._found.set()  # as if MAVSDK had found the autopilot
        events: list[str] = []

        async def unanswered() -> None:
            await asyncio.sleep(mavsdk_link.ENGAGE_MAX_AGE_S + 0.5)
            events.append("slow command done")

        async def start(tag: str) -> None:
            events.append(tag)

        try:
            link._queue("send_command 511", unanswered)
            link._queue("offboard.start", lambda: start("late start"))  # waits behind it: too long
            await asyncio.sleep(mavsdk_link.ENGAGE_MAX_AGE_S + 1.0)
            link._queue("offboard.start", lambda: start("fresh start"))  # the worker is idle: runs
            await asyncio.sleep(0.3)
        finally:
            link.close()
        return events, dict(link.stats.mavsdk_errors)

    events, errors = asyncio.run(go())
    assert events == ["slow command done", "fresh start"], events
    assert errors == {"offboard.start: stale, dropped": 1}, errors


# --- flights ------------------------------------------------------------------------------------


@pytest.mark.e2e
@pytest.mark.slow
@pytest.mark.timeout(90)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_target_localised_turn_limit_and_tlog(autopilot: str, tmp_path: Path) -> None:
    r = fly(tmp_path, autopilot)
    print(f"E2E final error mavsdk {autopilot}: {r['final_error_m']} m")  # scripts/repeat_e2e.py reads it
    assert r["final_error_m"] is not None and r["final_error_m"] < ERROR_BOUND_M
    assert "tracking" in r["states"]
    assert r["ranges_accepted"] > 100
    # it flew the default, `plan` while the ring's hypotheses are apart and then tracked (RL_CMD family)
    families = {d.family for rec in read_tlog(r["tlog"]) if (d := mm.decode_decision_record(rec.msg))}
    assert FAMILY_CODES["plan"] in families and families - {FAMILY_CODES["plan"]}, families
    assert 0 < r["max_abs_turn_rate_rad_s"] <= TURN_RATE * (1 + 1e-4)
    s = summary(r)
    link = s["links"]["autopilot"]
    assert link["mavsdk_commands"]["set_velocity_ned"] == s["setpoints_sent"] > 100  # all through MAVSDK
    assert s["handler_errors"] == 0
    # tlog: raw frames both ways, read back with mavutil
    counts = r["message_counts"]
    for t in ("HEARTBEAT", "LOCAL_POSITION_NED", "DISTANCE_SENSOR", "SET_POSITION_TARGET_LOCAL_NED",
              "DEBUG_FLOAT_ARRAY", "STATUSTEXT"):
        assert counts.get(t, 0) > 0, t
    sent = sent_with_vehicle_time(r["tlog"])
    setpoints = [m for _, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    # ours, plus MAVSDK's 20 Hz re-sends; the last call or two before SIGTERM may be handed to
    # MAVSDK but never reach the wire (it is destroyed on shutdown), hence the slack of 2
    assert len(setpoints) >= s["setpoints_sent"] - 2
    assert {(m.type_mask, m.coordinate_frame) for m in setpoints} == {(mm.VELOCITY_YAW_TYPE_MASK, 1)}
    assert {(m.get_srcSystem(), m.get_srcComponent()) for _, m in sent} == {(1, 191)}
    # yaw: degrees into MAVSDK, radians on the wire, equal to what the law commanded
    wire = [m.yaw for m in setpoints]
    assert all(abs(y) <= math.pi + 1e-6 for y in wire)
    # The last decisions before SIGTERM may never reach the wire (MAVSDK sends through mavsdk_server,
    # a separate process, and the tlog closes at the stop): compare the last 20 decisions logged at
    # least 0.5 s (wall) before the last setpoint on the wire, not the last 20 of all (a race at the end).
    recs = list(read_tlog(r["tlog"]))
    last_wire_us = max(rec.time_us for rec in recs if rec.link_number == LINK_SENT
                       and rec.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    cmds = [d for rec in recs if rec.time_us < last_wire_us - 500_000
            and (d := mm.decode_decision_record(rec.msg)) is not None]
    flown = [d.yaw for d in cmds[-20:]]
    assert flown and all(any(abs(math.remainder(y - w, 2 * math.pi)) < 1e-4 for w in wire) for y in flown)
    conn = mavutil.mavlink_connection(r["tlog"])
    try:
        assert conn.recv_match(type="DISTANCE_SENSOR") is not None
    finally:
        conn.close()


@pytest.mark.e2e
@pytest.mark.slow
@pytest.mark.timeout(90)
@pytest.mark.parametrize(("autopilot", "mode"), [("px4", "POSCTL"), ("ardupilot", "LOITER")])
def test_pilot_mode_change_stops_setpoints_and_no_reengage(autopilot: str, mode: str, tmp_path: Path) -> None:
    fault_t = 22.0
    data = yaml.safe_load(PAPER.read_text())
    data["faults"] = [{"time": fault_t, "kind": "pilot_mode", "mode": mode}]
    scenario = tmp_path / "scenario.yaml"
    scenario.write_text(yaml.safe_dump(data))
    # duration is vehicle time after engaging (demo.fly): the flight ends >= 2 s of vehicle time past
    # the fault whenever it engaged
    r = fly(tmp_path, autopilot, scenario=scenario, duration=fault_t + 2.0)
    sent = sent_with_vehicle_time(r["tlog"])
    setpoints = [vt for vt, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert setpoints and min(setpoints) < fault_t - 5  # it was commanding before
    # MAVSDK's own re-sending included: nothing after the pilot's mode change (+0.5 s of vehicle time)
    # seen at the next heartbeat: 4 Hz on ArduPilot (asked for), 1 Hz on PX4 (it refuses a faster one)
    seen_within = 1.1 if autopilot == "px4" else 0.5
    last = max(setpoints)
    assert last <= fault_t + seen_within, f"setpoints until {last:.2f} s, pilot at {fault_t} s"
    mode_cmds = [m for _, m in sent if m.get_type() == "COMMAND_LONG"
                 and m.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE]
    assert mode_cmds == []  # neither offboard.start() nor offboard.stop(): the pilot has the vehicle
    assert r["state"] == "standby"
    assert any("pilot" in m.text for _, m in sent if m.get_type() == "STATUSTEXT")
    assert summary(r)["links"]["autopilot"]["setpoints_gated"] > 0  # MAVSDK did try to go on


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_link_drop_is_survived_and_reported(tmp_path: Path) -> None:
    """Issue 6's link-drop check over MAVSDK: failsafe on the drop, the link comes back, and (with
    resume_after_failsafe false) no setpoint leaves after the stop, MAVSDK's own re-sends included.
    Waits are on vehicle time, as in tests/test_service_e2e.py."""
    drop_t, drop_s = 25.0, 4.0
    data = yaml.safe_load(PAPER.read_text())
    data["faults"] = [{"time": drop_t, "kind": "link_drop", "duration": drop_s}]
    scenario = tmp_path / "scenario.yaml"
    scenario.write_text(yaml.safe_dump(data))
    r = fly(tmp_path, "px4", scenario=scenario, duration=drop_t + drop_s + 6.0)
    sent = sent_with_vehicle_time(r["tlog"])
    tracking = [vt for vt, m in sent if m.get_type() == "STATUSTEXT" and "tracking" in m.text]
    assert tracking and tracking[0] < drop_t, r["states"]  # precondition: engaged before the drop
    states = r["states"]
    assert "failsafe" in states and states.index("failsafe") > states.index("tracking")
    assert any("failsafe" in m.text for _, m in sent if m.get_type() == "STATUSTEXT")
    heard = [rec.msg.time_boot_ms / 1000 for rec in read_tlog(r["tlog"])
             if rec.link_number == LINK_AUTOPILOT and rec.msg.get_type() == "LOCAL_POSITION_NED"]
    assert max(heard) > drop_t + drop_s + 3  # the link came back and the service heard it
    setpoints = [vt for vt, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert max(setpoints) <= drop_t + 1.5  # resuming is a decision: nothing after the stop
    assert summary(r)["handler_errors"] == 0


def test_the_mavsdk_links_summary_shows_what_its_codec_dropped() -> None:
    """The MAVSDK link's stats share the codec's drop counts and first samples, as the pymavlink
    link's do (the service's summary and docs/real-firmware.md read them for either backend)."""
    codec = MavCodec(1, 191)
    link = MavsdkLink("udpin:127.0.0.1:0", codec, lambda *_: None)
    assert codec.decode(b"junk") == []
    summary = link.stats.as_dict()
    assert summary["bad"] == {"bad_prefix": 1} and summary["first_bad"] == {"bad_prefix": b"junk".hex()}
