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
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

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


@pytest.mark.slow
def test_a_service_restarted_in_the_air_does_not_take_the_vehicle_back(tmp_path: Path) -> None:
    scenario = yaml.safe_load(RING_START.read_text())
    scenario["faults"] = [{"time": PILOT_AT_S, "kind": "pilot_mode", "mode": "POSCTL"}]
    scenario_path = tmp_path / "scenario.yaml"
    scenario_path.write_text(yaml.safe_dump(scenario))
    port, gcs_port = demo.free_udp_port(), demo.free_udp_port()
    cfg = demo.service_config(demo.DEFAULT_CONFIG, scenario, port, SPEEDUP, tmp_path)
    cfg["engagement"] = {"policy": "auto_engage", "arm": True}
    cfg_path = tmp_path / "service.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))

    gcs = demo.Pilot("px4", SPEEDUP, 15.0)  # only listens (and heartbeats): it never commands
    modes: list[tuple[float, str, bool]] = []  # (vehicle s, mode, armed), at each change

    async def watch() -> tuple[bool, bool, bool]:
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
            engaged = await _until(lambda: gcs.mode_ours and gcs.armed, 40.0)
            piloted = engaged and await _until(lambda: gcs.mode_name == "POSCTL", 40.0)
            if not piloted:
                return engaged, piloted, False
            services[0].send_signal(signal.SIGKILL)  # a crash: no clean exit, no last words
            services[0].wait(5.0)
            services.append(await asyncio.to_thread(_start_service, cfg_path, tmp_path / "service-b.log"))
            start = gcs.vehicle_s or 0.0
            watched = await _until(lambda: (gcs.vehicle_s or 0.0) - start >= WATCH_S, 60.0)
            return engaged, piloted, watched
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
        engaged, piloted, watched = asyncio.run(watch())
    finally:
        for proc in services:
            demo.stop_process(proc, demo.STOP_TIMEOUT_S)
        demo.stop_process(stub, demo.STOP_TIMEOUT_S)
    log_b = (tmp_path / "service-b.log").read_text() if (tmp_path / "service-b.log").exists() else ""
    assert engaged, f"service A never engaged: {(tmp_path / 'service-a.log').read_text()[-2000:]}"
    assert piloted and watched, f"modes seen {modes}"
    after = [m for m in modes if m[1] != "POSCTL" and m[0] > PILOT_AT_S + 0.5]
    assert after == [], f"the vehicle left the pilot's mode: {modes}"
    tlog_b = sorted(set(tmp_path.glob("*.tlog")) - tlogs_a, key=lambda p: p.stat().st_mtime)
    assert tlog_b, "service B wrote no tlog"
    records = list(read_tlog(tlog_b[-1]))
    sent = [r.msg for r in records if r.link_number == LINK_SENT]
    estimates = [r.msg for r in records if r.link_number == LINK_SERVICE
                 and r.msg.get_type() == "DEBUG_FLOAT_ARRAY" and r.msg.name == mm.RL_EST]
    assert any(m.get_type() == "HEARTBEAT" for m in sent)  # B ran and spoke on the link
    commands = [m for m in sent if m.get_type() == "COMMAND_LONG" and m.command in (
        mavutil.mavlink.MAV_CMD_DO_SET_MODE, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM)]
    assert commands == [], f"service B sent {commands}"
    assert "engaged by an earlier run and is now in POSCTL" in log_b
    assert (tmp_path / FILE_NAME).is_file()  # still armed: the record stays for the next restart
    # it had what it would have engaged on: ranges and positions gave estimates for most of the watch
    print(f"service B: {len(estimates)} estimates, no command; modes seen {modes}")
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
    scenario_path = tmp_path / "scenario.yaml"
    scenario_path.write_text(yaml.safe_dump(scenario))
    port, gcs_port = demo.free_udp_port(), demo.free_udp_port()
    cfg = demo.service_config(demo.DEFAULT_CONFIG, scenario, port, SPEEDUP, tmp_path)
    cfg["engagement"] = {"policy": policy, **({"arm": True} if policy == "auto_engage" else {})}
    cfg_path = tmp_path / "service.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))

    gcs = demo.Pilot("px4", SPEEDUP, 15.0)
    modes: list[tuple[float, str, bool]] = []  # (vehicle s, mode, armed), at each change
    killed_at: list[float] = []

    async def watch() -> tuple[bool, bool, bool]:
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
            if policy == "wait_for_pilot":
                await asyncio.wait_for(gcs.fly(5.0), 60.0)  # the pilot selects OFFBOARD and arms, once
            engaged = await _until(lambda: gcs.mode_ours and gcs.armed and (gcs.vehicle_s or 0) > 15.0, 60.0)
            if not engaged:
                return engaged, False, False
            services[0].send_signal(signal.SIGKILL)  # a crash, while commanding
            services[0].wait(5.0)
            killed_at.append(gcs.vehicle_s or 0.0)
            failsafe = await _until(lambda: not gcs.mode_ours, 20.0)  # PX4's offboard loss: AUTO_LOITER
            services.append(await asyncio.to_thread(_start_service, cfg_path, tmp_path / "service-b.log"))
            start = gcs.vehicle_s or 0.0
            watched = await _until(lambda: (gcs.vehicle_s or 0.0) - start >= WATCH_S, 80.0)
            return engaged, failsafe, watched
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
        engaged, failsafe, watched = asyncio.run(watch())
    finally:
        for proc in services:
            demo.stop_process(proc, demo.STOP_TIMEOUT_S)
        demo.stop_process(stub, demo.STOP_TIMEOUT_S)
    log_b = (tmp_path / "service-b.log").read_text() if (tmp_path / "service-b.log").exists() else ""
    assert engaged, f"service A never engaged: {(tmp_path / 'service-a.log').read_text()[-2000:]}"
    assert failsafe and watched, f"modes seen {modes}"
    back = [m for m in modes if m[0] > killed_at[0] + 0.5 and m[1] == "OFFBOARD"]
    assert back == [], f"service B took the vehicle back to OFFBOARD: modes {modes}"
    tlog_b = sorted(set(tmp_path.glob("*.tlog")) - tlogs_a, key=lambda p: p.stat().st_mtime)
    assert tlog_b, "service B wrote no tlog"
    sent = [r.msg.get_type() for r in read_tlog(tlog_b[-1]) if r.link_number == LINK_SENT]
    assert "HEARTBEAT" in sent and "SET_POSITION_TARGET_LOCAL_NED" not in sent, sorted(set(sent))
    assert "engaged by an earlier run and is now in AUTO_LOITER" in log_b
