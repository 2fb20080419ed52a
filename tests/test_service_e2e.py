"""End to end: the real SITL stub and the real service, two processes over UDP loopback, at speed-up.

A pilot/GCS client (rangeloc_mav.evaluation.demo.Pilot) engages on its own stub link, as a person
would. Each flight is bounded (the demo's own timeouts plus pytest-timeout) and every process
is stopped (SIGTERM, then SIGKILL) by the demo's `finally`.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from pymavlink import mavutil

from rangeloc_mav.evaluation import demo
from rangeloc_mav.mavlink import messages as mm
from rangeloc_mav.mavlink.tlog import LINK_AUTOPILOT, LINK_SENT, read_tlog
from rangeloc_mav.service.app import FAMILY_CODES
from tests.timing import ExitTiming, recording_stop_process

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(90)]

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "config" / "scenarios" / "ring-start.yaml"  # the real geometry: 15 m up, slant ranges
SPEEDUP = 8.0
ERROR_BOUND_M = 3.0  # final estimate vs truth after 30 s: issue 15's demo bound (100 pymavlink flights of
# scripts/repeat_e2e.py, both flavours, this stop: medians 0.4-0.5 m, worst 1.02 m)
TURN_RATE = 1.0  # rad/s, the paper scenario's limit (the demo takes the scenario's guidance limits)


def scenario_with(tmp: Path, faults: list[dict[str, Any]], vehicle: dict[str, Any] | None = None) -> Path:
    """The e2e scenario with these faults, and these `vehicle:` settings over its own."""
    data = yaml.safe_load(PAPER.read_text())
    data["faults"] = faults
    data["vehicle"] = {**data.get("vehicle", {}), **(vehicle or {})}
    path = tmp / "scenario.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def fly(tmp: Path, autopilot: str, *, scenario: Path = PAPER, duration: float = 30.0,
        overrides: dict[str, Any] | None = None, speedup: float = SPEEDUP) -> dict[str, Any]:
    args = argparse.Namespace(
        duration=duration, speedup=speedup, autopilot=autopilot, port=demo.free_udp_port(), out=str(tmp),
        json=True, scenario=str(scenario), config=str(demo.DEFAULT_CONFIG), seed=3, no_plots=True,
        config_overrides=overrides or {},
    )
    timings: list[ExitTiming] = []
    with pytest.MonkeyPatch.context() as mp:  # the service's exit timed without CPU starvation
        mp.setattr(demo, "stop_process", recording_stop_process(timings))
        result = demo.fly(args)
    assert result["outcome"] == "flown", Path(result["service_log"]).read_text()[-3000:]
    result["service_exit_timing"] = timings[0]  # demo.fly stops the service first, then the stub
    return result


def sent_with_vehicle_time(tlog: str) -> list[tuple[float, Any]]:
    """Messages we sent, each with the vehicle time last heard from the autopilot before it."""
    vt = 0.0
    out = []
    for rec in read_tlog(tlog):
        if rec.link_number == LINK_AUTOPILOT and hasattr(rec.msg, "time_boot_ms"):
            vt = max(vt, rec.msg.time_boot_ms / 1000.0)
        elif rec.link_number == LINK_SENT:
            out.append((vt, rec.msg))
    return out


@pytest.fixture(scope="module")
def px4_flight(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return fly(tmp_path_factory.mktemp("px4"), "px4")


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_target_localised_and_turn_limit_holds(
    autopilot: str, px4_flight: dict[str, Any], tmp_path: Path
) -> None:
    r = px4_flight if autopilot == "px4" else fly(tmp_path, "ardupilot")
    print(f"E2E final error pymavlink {autopilot}: {r['final_error_m']} m")  # scripts/repeat_e2e.py reads it
    assert r["final_error_m"] is not None and r["final_error_m"] < ERROR_BOUND_M
    assert "tracking" in r["states"]
    assert r["ranges_accepted"] > 100
    # a clean flight drops no frame (the first heartbeat, sent before the autopilot spoke, is no drop)
    assert r["dropped_frames"] == 0
    # it flew the default, `plan` while the ring's hypotheses are apart and then tracked (RL_CMD family)
    families = {d.family for rec in read_tlog(r["tlog"]) if (d := mm.decode_decision_record(rec.msg))}
    assert FAMILY_CODES["plan"] in families and families - {FAMILY_CODES["plan"]}, families
    # the turn limit in the commanded headings (RL_CMD records, vehicle time), float32 slack
    assert 0 < r["max_abs_turn_rate_rad_s"] <= TURN_RATE * (1 + 1e-4)
    # and in the setpoints' yaw: no step above max_turn_rate x period between consecutive setpoints
    sent = sent_with_vehicle_time(r["tlog"])
    yaws = [m.yaw for _, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    steps = [abs(math.remainder(b - a, 2 * math.pi)) for a, b in itertools.pairwise(yaws)]
    assert steps and max(steps) <= TURN_RATE * 0.1 + 1e-3


@pytest.mark.slow
def test_a_flight_in_real_time_on_the_monotonic_clock(tmp_path: Path) -> None:
    """Every other flight here runs at a speed-up, so the service keeps its time on the vehicle's
    `time_boot_ms` (time_scale != 1). On a vehicle it runs at time_scale 1 on its own monotonic
    clock: that path flown once end to end, in real time (about 45 s), ArduPilot."""
    r = fly(tmp_path, "ardupilot", speedup=1.0)
    print(f"E2E final error in real time: {r['final_error_m']} m")
    assert yaml.safe_load((tmp_path / "service.yaml").read_text())["time_scale"] == 1.0
    assert r["final_error_m"] is not None and r["final_error_m"] < ERROR_BOUND_M, r["final_error_m"]
    assert "tracking" in r["states"] and r["ranges_accepted"] > 200
    assert r["dropped_frames"] == 0
    assert 0 < r["max_abs_turn_rate_rad_s"] <= TURN_RATE * (1 + 1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_an_autopilot_without_a_position_for_its_first_seconds(autopilot: str, tmp_path: Path) -> None:
    """Real autopilots stream no position for a while after boot (ArduPilot SITL about 40 s) and refuse
    to arm, while the radio already ranges. Here 12 s (vehicle.position_after): the service waits in
    standby on stale position data, counts the ranges it cannot place, keeps asking for the rates
    (every 5 s while no position comes), and then engages and tracks as usual."""
    scenario = scenario_with(tmp_path, [], vehicle={"position_after": 12.0})
    r = fly(tmp_path, autopilot, scenario=scenario)
    assert r["final_error_m"] is not None and r["final_error_m"] < ERROR_BOUND_M, r["final_error_m"]
    assert "tracking" in r["states"]
    assert r["ranges_rejected_by_reason"].get("no position at range time", 0) >= 50  # 10 Hz for 12 s
    sent = sent_with_vehicle_time(r["tlog"])
    position_rate_asks = [m for _, m in sent if m.get_type() == "COMMAND_LONG"
                          and m.command == mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
                          and int(m.param1) == mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
    assert len(position_rate_asks) >= 2, len(position_rate_asks)  # asked again while none came
    log = Path(r["service_log"]).read_text()
    assert "standby (position data stale)" in log


def test_tlog_reads_back_with_mavutil(px4_flight: dict[str, Any]) -> None:
    r = px4_flight
    conn = mavutil.mavlink_connection(r["tlog"])
    counts: dict[str, int] = {}
    while (msg := conn.recv_match()) is not None:
        counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    conn.close()
    assert counts == r["message_counts"]  # the demo's own reading agrees
    assert counts["SET_POSITION_TARGET_LOCAL_NED"] == r["setpoints_sent"]
    assert counts["DEBUG_FLOAT_ARRAY"] == r["estimates"] + r["decisions"]
    assert r["estimates"] >= r["ranges_accepted"]  # one RL_EST per processed range
    assert counts["LOCAL_POSITION_NED"] > 10 * 25  # 20 Hz requested, 25 s and more
    assert counts["HEARTBEAT"] > 25 and counts["DISTANCE_SENSOR"] > 200
    assert counts["COMMAND_LONG"] >= len(["LPN", "HB", "ATT", "DS", "HOME", "ESS"])  # rate requests
    sent = {m.get_type() for _, m in sent_with_vehicle_time(r["tlog"])}
    assert {"HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "STATUSTEXT"} <= sent


def test_sigterm_exits_zero_fast_and_tlog_is_complete(px4_flight: dict[str, Any]) -> None:
    r = px4_flight
    timing = r["service_exit_timing"]
    print(timing)
    assert r["service_exit_code"] == 0 and timing.own_s < 2.0, timing  # the README's 2 s, CPU waits apart
    assert r["states"][-1] == "stopped"  # the last record was written: nothing cut off
    data = Path(r["tlog"]).read_bytes()
    records = list(read_tlog(r["tlog"], include_unknown=True))
    assert sum(8 + len(rec.msg.get_msgbuf()) for rec in records) == len(data)


@pytest.mark.slow
@pytest.mark.parametrize(("autopilot", "mode"), [("px4", "POSCTL"), ("ardupilot", "LOITER")])
def test_pilot_mode_change_stops_setpoints_and_no_reengage(
    autopilot: str, mode: str, tmp_path: Path
) -> None:
    fault_t = 22.0
    scenario = scenario_with(tmp_path, [{"time": fault_t, "kind": "pilot_mode", "mode": mode}])
    # The demo's duration is vehicle time after engaging (counted on the stub's clock, which a busy
    # machine slows): the flight ends after fault_t + 2 s of vehicle time whenever it engaged.
    r = fly(tmp_path, autopilot, scenario=scenario, duration=fault_t + 2.0)
    sent = sent_with_vehicle_time(r["tlog"])
    setpoints = [vt for vt, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert setpoints and min(setpoints) < fault_t - 5  # it was commanding before
    # seen at the next heartbeat: 4 Hz on ArduPilot (asked for), 1 Hz on PX4 (it refuses a faster one)
    seen_within = 1.1 if autopilot == "px4" else 0.5
    last = max(setpoints)
    assert last <= fault_t + seen_within, f"setpoints until {last:.2f} s, pilot at {fault_t} s"
    mode_cmds = [m for vt, m in sent if m.get_type() == "COMMAND_LONG"
                 and m.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE]
    assert mode_cmds == []  # never re-enters the mode itself
    assert r["state"] == "standby"
    assert any("pilot" in m.text for _, m in sent if m.get_type() == "STATUSTEXT")


@pytest.mark.slow
def test_link_drop_is_survived_and_reported(tmp_path: Path) -> None:
    """The fault is at a fixed vehicle time; every wait is on vehicle time too: the demo's duration is
    vehicle time after engaging, counted on the stub's clock (a stub slowed by a busy machine makes the
    flight longer in wall time, not shorter in vehicle time), so the flight ends at least
    drop_t + drop_s + 6 s of vehicle time in, whenever it engaged. (Formerly the demo counted
    duration / speed-up of wall time: under load the stub's vehicle time fell behind and the flight
    could end before the link had been back 3 s, "no heartbeat after the link drop".)"""
    drop_t, drop_s = 25.0, 4.0
    scenario = scenario_with(tmp_path, [{"time": drop_t, "kind": "link_drop", "duration": drop_s}])
    r = fly(tmp_path, "px4", scenario=scenario, duration=drop_t + drop_s + 6.0)
    assert r["service_exit_code"] == 0
    sent = sent_with_vehicle_time(r["tlog"])
    state_times = [(vt, m.text) for vt, m in sent if m.get_type() == "STATUSTEXT" and "tracking" in m.text]
    # the precondition: it was tracking before the drop (engaged in time), else nothing is tested here
    assert state_times and state_times[0][0] < drop_t, (state_times, r["states"])
    states = r["states"]
    assert "tracking" in states and "failsafe" in states
    assert states.index("failsafe") > states.index("tracking")
    texts = [m.text for _, m in sent if m.get_type() == "STATUSTEXT"]
    assert any("failsafe" in t for t in texts)
    # the link came back: the autopilot is heard after the drop, and our heartbeats go on
    heard = [rec.msg.time_boot_ms / 1000 for rec in read_tlog(r["tlog"])
             if rec.link_number == LINK_AUTOPILOT and rec.msg.get_type() == "LOCAL_POSITION_NED"]
    assert max(heard) > drop_t + drop_s + 3
    assert any(vt > drop_t + drop_s + 3 for vt, m in sent if m.get_type() == "HEARTBEAT")
    # resuming is a decision (resume_after_failsafe: false): no setpoints after the stop
    setpoints = [vt for vt, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert max(setpoints) <= drop_t + 1.5


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("safety:\n  max_data_age: -1\n", "safety.max_data_age"),
        ("guidance:\n  setpoint_rate: 2\n", "guidance.setpoint_rate"),
        ("link:\n  url: udp:nowhere\n", "link.url"),
        ("estimator:\n  sigma_rr: 1\n", "estimator.sigma_rr"),
        ("engagement:\n  policy: grab\n", "engagement.policy"),
        ("guidance:\n  period: .inf\n", "guidance.period"),
        ("link:\n  url: /dev/ttyS0\n  baud: 12345\n", "link.baud"),
        ("guidance:\n  speed: " + "9" * 400 + "\n", "guidance.speed"),
    ],
)
def test_bad_config_exits_2_naming_the_key(tmp_path: Path, text: str, key: str) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    p = subprocess.run([sys.executable, "-m", "rangeloc_mav.cli", "run", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0], p.stderr


def test_summary_json_to_a_device_or_a_pipe_is_allowed(tmp_path: Path) -> None:
    """/dev/stdout to a pipe, /dev/null and a FIFO are written as files are (a review: the
    writability check first refused anything that was not a regular file)."""
    cfg = tmp_path / "ok.yaml"  # its tlog in tmp_path, not in the working directory's tlogs/
    cfg.write_text(f"link:\n  url: udpin:127.0.0.1:0\nlogging:\n  tlog_dir: {tmp_path / 'tlogs'}\n")
    p = subprocess.run([sys.executable, "-m", "rangeloc_mav.cli", "run", "--config", str(cfg),
                        "--summary-json", "/dev/stdout", "--duration", "0.5"],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 0 and json.loads(p.stdout)["state"] == "stopped", (p.returncode, p.stderr)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--summary-json", "/nonexistent-dir/summary.json"], "--summary-json"),  # lost at the end before
        (["--duration", "nan"], "--duration"),  # accepted, and exited at once with 0
        (["--duration", "-1"], "--duration"),
    ],
)
def test_bad_command_line_exits_2_before_the_run(tmp_path: Path, argv: list[str], needle: str) -> None:
    cfg = tmp_path / "ok.yaml"
    cfg.write_text(f"link:\n  url: udpin:127.0.0.1:0\nlogging:\n  tlog_dir: {tmp_path / 'tlogs'}\n")
    p = subprocess.run([sys.executable, "-m", "rangeloc_mav.cli", "run", "--config", str(cfg), *argv],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and needle in p.stderr, (p.returncode, p.stderr)
