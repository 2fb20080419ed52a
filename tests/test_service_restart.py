"""End to end: a service that crashes in the air and is restarted (as systemd does) never takes the
vehicle back from the pilot. The real SITL stub and two real service processes in turn, over UDP
loopback, at speed-up.

Service A, with `auto_engage` and `arm: true`, engages and flies; at 12 s "the pilot" selects
POSCTL (the stub's pilot_mode fault). A is killed (SIGKILL: a crash, no clean exit) and B starts
with the same configuration, first hearing a vehicle armed in the pilot's mode, with A's record
of the engaged flight in its state directory (here the tlog directory). Before that record, B's
auto_engage asked for OFFBOARD again within ~2 s and the vehicle left the pilot's mode.
"""

from __future__ import annotations

import asyncio
import math
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml
from pymavlink import mavutil

from rangeloc_mav.evaluation import demo
from rangeloc_mav.mavlink import messages as mm
from rangeloc_mav.mavlink.tlog import LINK_SENT, LINK_SERVICE, read_tlog
from rangeloc_mav.service.flight_record import FILE_NAME

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(120)]

REPO = Path(__file__).resolve().parents[1]
RING_START = REPO / "config" / "scenarios" / "ring-start.yaml"
SPEEDUP = 8.0
PILOT_AT_S = 12.0  # vehicle time of the pilot's POSCTL
WATCH_S = 12.0  # vehicle time the restarted service is watched for


async def _until(cond: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        await asyncio.sleep(0.02)
    return False


def _start_service(cfg_path: Path, log_path: Path) -> subprocess.Popen[bytes]:
    with log_path.open("wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "rangeloc_mav.cli", "run", "--config", str(cfg_path)],
                                stdout=log, stderr=subprocess.STDOUT)
    demo._wait_ready(log_path, proc)
    return proc


@dataclass
class Restart:
    """What one crash-and-restart flight showed. `stage`: the last stage reached, "watched" when
    every one was; modes (vehicle s, mode, armed) at each change; the logs; B's tlog."""

    stage: str
    modes: list[tuple[float, str, bool]]
    killed_at: float
    log_a: str
    log_b: str
    tlog_b: Path | None


def _crash_and_restart(tmp_path: Path, scenario: dict[str, Any], engagement: dict[str, Any], *,
                       kill_when: Callable[[demo.Pilot], bool],
                       restart_when: Callable[[demo.Pilot], bool] = lambda _: True,
                       pilot_engages: bool = False) -> Restart:
    """The stub (PX4) and service A; A is killed (SIGKILL: a crash, no clean exit, no last words)
    once `kill_when(gcs)`, and B, with the same configuration, started once `restart_when(gcs)`,
    then watched for WATCH_S of vehicle time. A ground station on its own stub link listens and
    heartbeats, and engages the vehicle once if `pilot_engages`; it never commands otherwise."""
    scenario_path = tmp_path / "scenario.yaml"
    scenario_path.write_text(yaml.safe_dump(scenario))
    port, gcs_port = demo.free_udp_port(), demo.free_udp_port()
    cfg = demo.service_config(demo.DEFAULT_CONFIG, scenario, port, SPEEDUP, tmp_path)
    cfg["engagement"] = engagement
    cfg_path = tmp_path / "service.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    gcs = demo.Pilot("px4", SPEEDUP, 15.0)
    modes: list[tuple[float, str, bool]] = []
    killed_at = [math.nan]

    async def watch() -> str:
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: gcs, local_addr=("127.0.0.1", gcs_port))

        async def record() -> None:
            hb = demo._gcs_heartbeat()
            while True:
                gcs.send(hb)
                if not modes or modes[-1][1:] != (gcs.mode_name, gcs.armed):
                    modes.append((gcs.vehicle_s or 0.0, gcs.mode_name, gcs.armed))
                await asyncio.sleep(0.02)

        task = asyncio.create_task(record())
        try:
            if pilot_engages:
                await asyncio.wait_for(gcs.fly(5.0), 60.0)  # the pilot selects OFFBOARD and arms, once
            if not await _until(lambda: gcs.mode_ours and gcs.armed, 60.0):
                return "started"
            if not await _until(lambda: kill_when(gcs), 60.0):
                return "engaged"
            services[0].send_signal(signal.SIGKILL)
            services[0].wait(5.0)
            killed_at[0] = gcs.vehicle_s or 0.0
            if not await _until(lambda: restart_when(gcs), 20.0):
                return "killed"
            services.append(await asyncio.to_thread(_start_service, cfg_path, tmp_path / "service-b.log"))
            start = gcs.vehicle_s or 0.0
            if not await _until(lambda: (gcs.vehicle_s or 0.0) - start >= WATCH_S, 80.0):
                return "restarted"
            return "watched"
        finally:
            task.cancel()
            if gcs.transport is not None:
                gcs.transport.close()

    services = [_start_service(cfg_path, tmp_path / "service-a.log")]
    tlogs_a = set(tmp_path.glob("*.tlog"))
    stub = subprocess.Popen(
        [sys.executable, "-m", "rangeloc_sim.stub", "--scenario", str(scenario_path), "--autopilot", "px4",
         "--connect", f"udpout:127.0.0.1:{port}", "--connect", f"udpout:127.0.0.1:{gcs_port}",
         "--speedup", str(SPEEDUP), "--seed", "3"], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        stage = asyncio.run(watch())
    finally:
        for proc in services:
            demo.stop_process(proc, demo.STOP_TIMEOUT_S)
        demo.stop_process(stub, demo.STOP_TIMEOUT_S)
    log_b = tmp_path / "service-b.log"
    tlog_b = sorted(set(tmp_path.glob("*.tlog")) - tlogs_a, key=lambda p: p.stat().st_mtime)
    return Restart(stage, modes, killed_at[0], (tmp_path / "service-a.log").read_text(),
                   log_b.read_text() if log_b.exists() else "", tlog_b[-1] if tlog_b else None)


@pytest.mark.slow
def test_a_service_restarted_in_the_air_does_not_take_the_vehicle_back(tmp_path: Path) -> None:
    scenario = yaml.safe_load(RING_START.read_text())
    scenario["faults"] = [{"time": PILOT_AT_S, "kind": "pilot_mode", "mode": "POSCTL"}]
    r = _crash_and_restart(tmp_path, scenario, {"policy": "auto_engage", "arm": True},
                           kill_when=lambda gcs: gcs.mode_name == "POSCTL")
    assert r.stage == "watched", f"{r.stage}; modes seen {r.modes}; service A: {r.log_a[-2000:]}"
    after = [m for m in r.modes if m[1] != "POSCTL" and m[0] > PILOT_AT_S + 0.5]
    assert after == [], f"the vehicle left the pilot's mode: {r.modes}"
    assert r.tlog_b is not None, "service B wrote no tlog"
    records = list(read_tlog(r.tlog_b))
    sent = [rec.msg for rec in records if rec.link_number == LINK_SENT]
    estimates = [rec.msg for rec in records if rec.link_number == LINK_SERVICE
                 and rec.msg.get_type() == "DEBUG_FLOAT_ARRAY" and rec.msg.name == mm.RL_EST]
    assert any(m.get_type() == "HEARTBEAT" for m in sent)  # B ran and spoke on the link
    commands = [m for m in sent if m.get_type() == "COMMAND_LONG" and m.command in (
        mavutil.mavlink.MAV_CMD_DO_SET_MODE, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM)]
    assert commands == [], f"service B sent {commands}"
    assert "engaged by an earlier run and is now in POSCTL" in r.log_b
    assert (tmp_path / FILE_NAME).is_file()  # still armed: the record stays for the next restart
    # it had what it would have engaged on: ranges and positions gave estimates for most of the watch
    print(f"service B: {len(estimates)} estimates, no command; modes seen {r.modes}")
    assert len(estimates) >= 0.5 * WATCH_S * scenario["sensor"]["rate"], len(estimates)


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["auto_engage", "wait_for_pilot"])
def test_a_restarted_service_does_not_pull_px4_out_of_its_offboard_loss_failsafe(
        tmp_path: Path, policy: str) -> None:
    """A engages (by itself, or the pilot selects OFFBOARD) and is killed while it commands: PX4
    (the stub, as measured on PX4 SITL) goes to AUTO_LOITER and keeps OFFBOARD as the mode it means
    to return to once setpoints resume. B must send none, not even the standby hold offer: on the
    code before (found by the review of 2026-12-25), B's hold offer took the vehicle back to
    OFFBOARD and B flew guidance, with either policy (with wait_for_pilot there was no record)."""
    scenario = yaml.safe_load(RING_START.read_text())
    scenario["faults"] = []
    engagement = {"policy": policy, **({"arm": True} if policy == "auto_engage" else {})}
    r = _crash_and_restart(tmp_path, scenario, engagement, pilot_engages=policy == "wait_for_pilot",
                           kill_when=lambda gcs: (gcs.vehicle_s or 0.0) > 15.0,  # while commanding
                           restart_when=lambda gcs: not gcs.mode_ours)  # PX4's offboard loss: AUTO_LOITER
    assert r.stage == "watched", f"{r.stage}; modes seen {r.modes}; service A: {r.log_a[-2000:]}"
    back = [m for m in r.modes if m[0] > r.killed_at + 0.5 and m[1] == "OFFBOARD"]
    assert back == [], f"service B took the vehicle back to OFFBOARD: modes {r.modes}"
    assert r.tlog_b is not None, "service B wrote no tlog"
    sent = [rec.msg.get_type() for rec in read_tlog(r.tlog_b) if rec.link_number == LINK_SENT]
    assert "HEARTBEAT" in sent and "SET_POSITION_TARGET_LOCAL_NED" not in sent, sorted(set(sent))
    assert "engaged by an earlier run and is now in AUTO_LOITER" in r.log_b
