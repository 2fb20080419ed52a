"""Signals, with the real service process and the real SITL stub over UDP loopback.

SIGHUP rotates the tlog (two files, both readable, records continue in the new one); SIGINT
stops an engaged service exactly like SIGTERM (exit 0 within 2 s, tlog complete); shutdown
never sends a disarm (nor a mode, land or RTL command): the vehicle keeps its own failsafe.
Every process is ended in a `finally` (ServiceProcess/StubProcess, demo.fly).
"""

from __future__ import annotations

import argparse
import signal
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from rangeloc_sim.testing import StubProcess, free_udp_port

from rangeloc_mav.evaluation import demo
from rangeloc_mav.mavlink import messages as mm
from rangeloc_mav.mavlink.tlog import LINK_AUTOPILOT, LINK_SENT, LINK_SERVICE, read_tlog
from tests.test_service_notify import PAPER, ServiceProcess, stub_args, write_config
from tests.timing import ExitTiming, recording_stop_process, stop_timed

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(60)]

# Commands a stopping service must never send: disarm is COMPONENT_ARM_DISARM with param1 0.
FORBIDDEN_ON_STOP = {mavutil.mavlink.MAV_CMD_DO_SET_MODE, mavutil.mavlink.MAV_CMD_NAV_LAND,
                     mavutil.mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH}


def _records(path: Path) -> list[Any]:
    return list(read_tlog(path))


def test_sighup_rotates_the_tlog_and_records_continue(tmp_path: Path) -> None:
    port = free_udp_port()
    tlog_dir = tmp_path / "tlogs"
    with ServiceProcess(write_config(tmp_path, port)) as svc:
        svc.wait_log(" ready: ")
        with StubProcess(stub_args(port)):
            svc.wait_log("state waiting_for_vehicle -> standby", timeout=10)
            time.sleep(0.5)  # records in the first file
            t_hup = time.time()
            svc.signal(signal.SIGHUP)
            svc.wait_log("tlog rotated", timeout=5)
            time.sleep(1.0)  # records in the second file
            assert svc.proc is not None and svc.proc.poll() is None, "SIGHUP must not stop the service"
            assert svc.proc is not None
            timing = stop_timed(svc.proc, signal.SIGTERM)
    assert timing.code == 0 and timing.own_s < 2.0, (timing, svc.log()[-2000:])
    files = list(tlog_dir.glob("*.tlog"))
    assert len(files) == 2, files
    first, second = sorted((_records(f) for f in files), key=lambda recs: recs[0].time_us)
    assert len(first) > 20 and len(second) > 20
    # nothing lost or interleaved at the cut: the old file ends before the new one starts
    assert first[-1].time_us <= second[0].time_us
    assert first[-1].time_us / 1e6 <= t_hup + 0.5 <= second[-1].time_us / 1e6
    # the new file carries on with everything: the autopilot, what we send, our own records
    links = {r.link_number for r in second}
    assert {LINK_AUTOPILOT, LINK_SENT, LINK_SERVICE} <= links
    heard = [r.time_us / 1e6 for r in second if r.link_number == LINK_AUTOPILOT]
    assert heard and heard[-1] - heard[0] > 0.5  # still receiving well after the rotation
    states = [s for r in second if (s := mm.decode_state_record(r.msg)) is not None]
    assert states and states[-1] == "stopped"  # the shutdown record is in the new file


def test_sigint_stops_an_engaged_service_like_sigterm_and_never_disarms(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # demo's stop, with SIGINT instead of SIGTERM (Ctrl-C in a terminal)
    timings: list[ExitTiming] = []
    monkeypatch.setattr(demo, "stop_process", recording_stop_process(timings, sig=signal.SIGINT))
    args = argparse.Namespace(
        duration=12.0, speedup=8.0, autopilot="px4", port=free_udp_port(), out=str(tmp_path), json=True,
        scenario=str(PAPER), config=str(demo.DEFAULT_CONFIG), seed=3, no_plots=True, config_overrides={},
    )
    r = demo.fly(args)
    log = Path(r["service_log"]).read_text()
    assert r["outcome"] == "flown", log[-3000:]
    # within 2 s, CPU waits apart (tests/timing.py); demo.fly stops the service first
    assert r["service_exit_code"] == 0 and timings[0].own_s < 2.0, (timings[0], log[-3000:])
    assert "SIGINT: stopping" in log and "Traceback" not in log and "KeyboardInterrupt" not in log
    states = r["states"]
    assert {"initialising", "tracking"} & set(states), states  # it was commanding when stopped
    assert states[-1] == "stopped"
    records = _records(Path(r["tlog"]))
    sent = [rec.msg for rec in records if rec.link_number == LINK_SENT]
    assert any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in sent)
    commands = [m for m in sent if m.get_type() in ("COMMAND_LONG", "COMMAND_INT")]
    disarms = [m for m in commands
               if m.command == mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 0]
    assert disarms == []
    assert [m for m in commands if m.command in FORBIDDEN_ON_STOP] == []
    # the vehicle was still armed when the service stopped: the stub's last heartbeats say so
    heartbeats = [rec.msg for rec in records if rec.link_number == LINK_AUTOPILOT
                  and rec.msg.get_type() == "HEARTBEAT"]
    assert heartbeats and heartbeats[-1].base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
