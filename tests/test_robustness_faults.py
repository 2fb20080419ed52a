"""Faults with real processes over loopback: link loss, autopilot reboot, range dropouts and outlier
bursts, estimator divergence, SIGKILL, a full disk for tlogs. The stub flies (speed-up 4: every
vehicle-time figure below is 4x the wall time), the service reads it through its normal link."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import random
import re
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from rangeloc_mav.mavlink import messages as mm
from rangeloc_mav.mavlink.tlog import LINK_AUTOPILOT, LINK_SERVICE, read_tlog
from tests.test_robustness_common import (
    SPEEDUP,
    FakeAutopilot,
    ServiceProcess,
    StubProcess,
    UdpRelay,
    fake_config,
    flight_config,
    free_udp_port,
    open_fake,
    sent_setpoints,
    tlog_records,
    truth_rows,
    truth_time,
    wait_for,
    wait_vehicle_time,
    write_scenario,
)

pytestmark = [pytest.mark.slow, pytest.mark.e2e, pytest.mark.timeout(90)]


def _stub_args(scenario: Path, port: int, tmp: Path, name: str = "truth.csv") -> list[str]:
    return ["--scenario", str(scenario), "--connect", f"udpout:127.0.0.1:{port}", "--speedup", str(SPEEDUP),
            "--truth", str(tmp / name), "--quiet"]


def _setpoint_finite(msg: Any) -> bool:
    return all(math.isfinite(v) for v in (msg.vx, msg.vy, msg.vz, msg.yaw))


def _estimates(records: list[Any]) -> list[tuple[int, Any]]:
    out = []
    for r in records:
        if r.link_number == LINK_SERVICE:
            e = mm.decode_estimate_record(r.msg)
            if e is not None:
                out.append((r.time_us, e))
    return out


@pytest.mark.parametrize("resume", [False, True], ids=["wait_for_pilot", "resume_after_failsafe"])
def test_link_loss_5s_no_stale_commands_resume_per_policy(tmp_path: Path, resume: bool) -> None:
    """link_drop for 5 s mid-track: no setpoint leaves later than max_data_age after the last data
    (tlog link-3 records against link-0), nothing during the loss; after it, commanding resumes only
    with engagement.resume_after_failsafe (default: stays in failsafe, the vehicle keeps its hold)."""
    t_fault, dur = 10.0, 5.0
    fault = {"time": t_fault, "kind": "link_drop", "duration": dur}
    scenario = write_scenario(tmp_path / "s.yaml", faults=[fault])
    port = free_udp_port()
    cfg = flight_config(port, tmp_path, scenario=scenario, engagement={"resume_after_failsafe": resume})
    max_age = cfg["safety"]["max_data_age"]
    with ServiceProcess(cfg, tmp_path) as svc, StubProcess(_stub_args(scenario, port, tmp_path)):
        wait_for(lambda: "setpoints: guidance" in svc.log(), 20, "guidance streaming")
        wait_vehicle_time(tmp_path / "truth.csv", t_fault + dur + 6.0, "6 s after the link is back")
        assert svc.stop() == 0
    recs = tlog_records(tmp_path)
    rx = [r.time_us / 1e6 for r in recs if r.link_number == LINK_AUTOPILOT]
    gaps = [(a, b) for a, b in itertools.pairwise(rx) if b - a > 0.5 * dur / SPEEDUP]
    assert len(gaps) == 1, gaps  # the link loss, seen in the tlog
    lost, back = gaps[0]
    sps = [r.time_us / 1e6 for r in sent_setpoints(recs)]
    # data age limit in wall time: the send path itself refuses once the data is older (no supervisor
    # tick to wait for); 10 ms for the service clock re-anchoring on a later message than the last
    # position (stub lag) and tlog time.time() against the service's monotonic clock
    limit = lost + max_age / SPEEDUP + 0.01
    late = [t - lost for t in sps if limit < t < back]
    assert not late, f"setpoints {late} s after the last data"
    assert any(lost - 0.5 < t <= lost for t in sps)  # it was streaming right up to the loss
    after = [t for t in sps if t > back]
    log = svc.log()
    assert "-> failsafe" in log and svc.summary()["handler_errors"] == 0
    if resume:
        assert len(after) > 20, "resume_after_failsafe: commanding resumes once data is fresh"
    else:
        assert not after, "wait_for_pilot: the service must not take the vehicle back by itself"
        assert "failsafe -> stopped" in log


def test_autopilot_reboot(tmp_path: Path) -> None:
    """The stub process is killed and a new one starts on the same port (time_boot_ms restarts at 0,
    new source port): the service relocks on the new autopilot after link_timeout of silence, the
    estimator restarts on the new clock (RL_EST time goes back), no crash, no handler errors, and the
    service does not re-take the vehicle (auto_engage acts only before the first engagement)."""
    scenario = write_scenario(tmp_path / "s.yaml")
    port = free_udp_port()
    cfg = flight_config(port, tmp_path, scenario=scenario)
    with ServiceProcess(cfg, tmp_path) as svc:
        with StubProcess(_stub_args(scenario, port, tmp_path, "truth1.csv")) as first:
            wait_for(lambda: "setpoints: guidance" in svc.log(), 20, "guidance streaming")
            t_guided = truth_time(tmp_path / "truth1.csv")
            wait_vehicle_time(tmp_path / "truth1.csv", t_guided + 8.0, "8 s of guidance")
            assert first.proc is not None
            first.proc.kill()  # the autopilot goes away at once, no goodbye
            t_kill = time.time()
        with StubProcess(_stub_args(scenario, port, tmp_path, "truth2.csv")):
            wait_for(lambda: "silent for" in svc.log(), 30, "the service to relock on the new autopilot")
            wait_vehicle_time(tmp_path / "truth2.csv", 12.0, "12 s of the rebooted autopilot")
            assert svc.proc is not None and svc.proc.poll() is None
            code = svc.stop()
    assert code == 0
    s, log = svc.summary(), svc.log()
    assert s["handler_errors"] == 0 and s["links"]["autopilot"]["callback_errors"] == 0
    assert "silent for" in log, "the service never heard the rebooted autopilot"
    ests = _estimates(tlog_records(tmp_path))
    before = [e for t, e in ests if t / 1e6 < t_kill]
    after = [e for t, e in ests if t / 1e6 > t_kill]
    assert before and after, "no estimates after the reboot: the new autopilot's ranges never arrived"
    assert after[0].time_s < before[-1].time_s  # the new boot clock
    assert all(math.isfinite(e.position[0]) and math.isfinite(e.position[1]) for e in after)
    # The rebooted vehicle is never put into OFFBOARD by the service.
    rows = truth_rows(tmp_path / "truth2.csv")
    assert rows and all(r["mode"] != "OFFBOARD" for r in rows)
    assert all(_setpoint_finite(r.msg) for r in sent_setpoints(tlog_records(tmp_path)))


def test_range_dropouts_and_outlier_bursts(tmp_path: Path) -> None:
    """An outlier burst (+25 m for 2 s) is gated and counted, guidance continues; a dropout shorter
    than max_data_age is ridden through; one longer stops commanding (failsafe, latched)."""
    faults = [{"time": 8.0, "kind": "outlier_burst", "duration": 2.0, "size": 25.0},
              {"time": 14.0, "kind": "range_dropout", "duration": 0.5},
              {"time": 20.0, "kind": "range_dropout", "duration": 4.0}]
    scenario = write_scenario(tmp_path / "s.yaml", faults=faults)
    port = free_udp_port()
    cfg = flight_config(port, tmp_path, scenario=scenario)
    with ServiceProcess(cfg, tmp_path) as svc, StubProcess(_stub_args(scenario, port, tmp_path)):
        wait_for(lambda: "setpoints: guidance" in svc.log(), 20, "guidance streaming")
        wait_vehicle_time(tmp_path / "truth.csv", 27.0, "3 s after the long dropout")
        assert svc.stop() == 0
    s, log = svc.summary(), svc.log()
    assert s["handler_errors"] == 0 and s["setpoints_nonfinite"] == 0
    assert s["ranges_rejected_by_reason"].get("innovation outside gate", 0) >= 5, s
    failsafes = [ln for ln in log.splitlines() if "-> failsafe" in ln]
    assert len(failsafes) == 1 and "range data stale" in failsafes[0], failsafes
    recs = tlog_records(tmp_path)
    ranges = [r.time_us / 1e6 for r in recs if r.link_number == LINK_AUTOPILOT
              and r.msg.get_type() == "DISTANCE_SENSOR" and r.msg.get_srcComponent() == 158]
    gaps = [(a, b) for a, b in itertools.pairwise(ranges) if b - a > 2.0 / SPEEDUP]
    assert len(gaps) == 1  # the long dropout
    sps = [r.time_us / 1e6 for r in sent_setpoints(recs)]
    assert not [t for t in sps if t > gaps[0][0] + cfg["safety"]["max_data_age"] / SPEEDUP + 0.05]
    assert all(_setpoint_finite(r.msg) for r in sent_setpoints(recs))


def test_estimator_divergence_on_nonsense_ranges(tmp_path: Path) -> None:
    """Ranges that are random numbers for 3 s (a broken radio), then good ones again: the estimator
    re-initialises, and every setpoint that left the service (tlog link 3) and that the peer received
    is finite."""
    rng = random.Random(5)
    nonsense = (1.0, 4.0)

    def range_fn(t: float, r: float) -> int:
        if nonsense[0] <= t - t0[0] < nonsense[1]:
            return rng.choice([rng.randrange(50, 60000), 51, 59999])
        return round(r * 100)

    t0 = [0.0]
    port = free_udp_port()
    cfg = fake_config(port, tmp_path)
    fake = FakeAutopilot(port, range_fn=range_fn)
    t0[0] = fake.t()

    async def main() -> None:
        tr = await open_fake(fake)
        try:
            await fake.run(6.0, range_hz=20.0)
        finally:
            tr.close()

    with ServiceProcess(cfg, tmp_path) as svc:
        asyncio.run(main())
        assert svc.stop() == 0
    s = svc.summary()
    assert s["handler_errors"] == 0 and s["setpoints_nonfinite"] == 0
    assert s.get("estimator", {}).get("reinitialisations", 0) >= 1, s
    sps = sent_setpoints(tlog_records(tmp_path))
    assert len(sps) > 30 and all(_setpoint_finite(r.msg) for r in sps)
    got = fake.received_of("SET_POSITION_TARGET_LOCAL_NED")
    assert len(got) > 30 and all(_setpoint_finite(m) for _, m in got)


def test_sigkill_tlog_reads_back_to_1s_before(tmp_path: Path) -> None:
    """SIGKILL while tracking: the tlog reads back (our reader and mavutil) up to at most 1 s before
    the kill (the flush timer's interval; 0.1 s allowed for scheduling)."""
    from pymavlink import mavutil

    scenario = write_scenario(tmp_path / "s.yaml")
    port = free_udp_port()
    cfg = flight_config(port, tmp_path, scenario=scenario)
    with ServiceProcess(cfg, tmp_path) as svc, StubProcess(_stub_args(scenario, port, tmp_path)):
        wait_for(lambda: "setpoints: guidance" in svc.log(), 20, "guidance streaming")
        time.sleep(2.0 + random.random())  # not in phase with the flush timer
        assert svc.proc is not None
        t_kill = time.time()
        svc.proc.kill()
        svc.proc.wait()
    (path,) = tmp_path.glob("*.tlog")
    recs = list(read_tlog(path))
    assert recs and recs[-1].time_us / 1e6 >= t_kill - 1.1, t_kill - recs[-1].time_us / 1e6
    conn = mavutil.mavlink_connection(str(path))
    n = 0
    try:
        while conn.recv_match() is not None:
            n += 1
    finally:
        conn.close()
    assert n >= 0.9 * len(recs)


def _tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                       capture_output=True, check=False)
    return r.returncode == 0


@pytest.mark.parametrize("how", ["min_free_bytes", "tmpfs_enospc"])
def test_full_disk_for_tlogs_keeps_flying(tmp_path: Path, how: str) -> None:
    """No room for tlogs (min_free_bytes above the free space, or a 64 KiB tmpfs that fills with
    ENOSPC mid-run): exactly one error line, the service keeps tracking and streaming to the vehicle."""
    tlog_dir = tmp_path / "tlogs"
    logging_cfg: dict[str, Any] = {"tlog_dir": str(tlog_dir), "tlog_min_free_bytes": 0}
    if how == "min_free_bytes":
        logging_cfg["tlog_min_free_bytes"] = 1 << 60
    elif not _tmpfs(tlog_dir, "64k"):
        pytest.skip("cannot mount a tmpfs here (not root)")
    scenario = write_scenario(tmp_path / "s.yaml")
    port = free_udp_port()
    cfg = flight_config(port, tmp_path, scenario=scenario, logging=logging_cfg)
    try:
        with ServiceProcess(cfg, tmp_path) as svc, UdpRelay(port) as relay, StubProcess(
                _stub_args(scenario, relay.port, tmp_path)):
            wait_for(lambda: "setpoints: guidance" in svc.log(), 20, "guidance streaming")
            wait_for(lambda: "tlog writing stopped" in svc.log(), 60, "the tlog to stop (disk full)")
            t_mid = time.monotonic()
            time.sleep(6.0 / SPEEDUP)  # a window for the setpoint rate, on the service's (wall x K) clock
            assert svc.proc is not None and svc.proc.poll() is None
            late = [t for t in relay.setpoint_times if t > t_mid]
            code = svc.stop()
    finally:
        if how == "tmpfs_enospc":
            with contextlib.suppress(Exception):
                subprocess.run(["umount", str(tlog_dir)], check=False, capture_output=True)
    assert code == 0
    log = svc.log()
    errors = [ln for ln in log.splitlines() if " ERROR " in ln]
    assert len(errors) == 1 and "tlog writing stopped" in errors[0], errors
    assert re.search(r"(tracking|initialising) -> stopped", log)
    rate = cfg["guidance"]["setpoint_rate"] * SPEEDUP
    assert len(late) >= 0.9 * rate * 6.0 / SPEEDUP  # still streaming after the tlog stopped
    assert svc.summary()["tlog_dropped"] > 0
