"""Faults with real processes over loopback: link loss, autopilot reboot, range dropouts and outlier
bursts, estimator divergence, SIGKILL, a full disk for tlogs. The stub flies (speed-up 4: every
vehicle-time figure below is 4x the wall time), the service reads it through its normal link."""

from __future__ import annotations

import asyncio
import contextlib
import copy
import itertools
import math
import os
import random
import re
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from rangeloc_mav.mavlink import messages as mm
from rangeloc_mav.mavlink.tlog import LINK_AUTOPILOT, LINK_SENT, LINK_SERVICE, read_tlog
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
from tests.timing import RunDelay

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


def check_link_loss(recs: list[Any], *, dur: float, rate: float, max_age: float, margin: float,
                    resume: bool) -> None:
    """The link-loss row on the vehicle clock (the autopilot's time_boot_ms in what it sent, the service
    clock in the setpoints it stamped) and the tlog's order: exactly one gap in what arrived; while it
    lasts, no setpoint stamped later than max_data_age + margin after the last message that arrived;
    streaming right up to the loss (at least half the rate over its last 2 s); after it, streaming again
    (resume) or nothing at all (wait for the pilot)."""
    rx = [(i, r.msg.time_boot_ms / 1000.0) for i, r in enumerate(recs)
          if r.link_number == LINK_AUTOPILOT and isinstance(getattr(r.msg, "time_boot_ms", None), int)]
    gaps = [(a, b) for a, b in itertools.pairwise(rx) if b[1] - a[1] > 0.5 * dur]
    assert len(gaps) == 1, [(a[1], b[1]) for a, b in gaps]  # the link loss, seen in the tlog
    (i_lost, t_lost), (i_back, _) = gaps[0]
    sent = [(i, r.msg.time_boot_ms / 1000.0) for i, r in enumerate(recs)
            if r.link_number == LINK_SENT and r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    during = [t for i, t in sent if i_lost < i < i_back]
    late = [round(t - t_lost, 2) for t in during if t > t_lost + max_age + margin]
    assert not late, f"setpoints {late} s after the last data (max_data_age {max_age:g} s)"
    before = [t for i, t in sent if i < i_lost and t > t_lost - 2.0]
    assert len(before) >= 0.5 * rate * 2.0, before  # it was streaming right up to the loss
    after = [t for i, t in sent if i > i_back]
    if resume:
        assert len(after) > 20, "resume_after_failsafe: commanding resumes once data is fresh"
    else:
        assert not after, "wait_for_pilot: the service must not take the vehicle back by itself"


@pytest.mark.parametrize("resume", [False, True], ids=["wait_for_pilot", "resume_after_failsafe"])
def test_link_loss_5s_no_stale_commands_resume_per_policy(tmp_path: Path, resume: bool) -> None:
    """link_drop for 5 s mid-track: no setpoint is stamped later than max_data_age (+ five send
    periods) after the last data that arrived, nothing during the loss; after it, commanding resumes only
    with engagement.resume_after_failsafe (default: stays in failsafe, the vehicle keeps its hold)."""
    t_fault, dur = 10.0, 5.0
    fault = {"time": t_fault, "kind": "link_drop", "duration": dur}
    scenario = write_scenario(tmp_path / "s.yaml", faults=[fault])
    port = free_udp_port()
    cfg = flight_config(port, tmp_path, scenario=scenario, engagement={"resume_after_failsafe": resume})
    max_age, rate = cfg["safety"]["max_data_age"], cfg["guidance"]["setpoint_rate"]
    with ServiceProcess(cfg, tmp_path) as svc, StubProcess(_stub_args(scenario, port, tmp_path)):
        wait_for(lambda: "setpoints: guidance" in svc.log(), 20, "guidance streaming")
        wait_vehicle_time(tmp_path / "truth.csv", t_fault + dur + 6.0, "6 s after the link is back")
        assert svc.stop() == 0
    recs = tlog_records(tmp_path)
    check_link_loss(recs, dur=dur, rate=rate, max_age=max_age, margin=5.0 / rate, resume=resume)
    log = svc.log()
    assert "-> failsafe" in log and svc.summary()["handler_errors"] == 0
    if not resume:
        assert "failsafe -> stopped" in log
    # The check can fail: a stream stopped 1 s late (setpoints stamped up to max_data_age + 1 s after
    # the last data), and one that resumed by itself, are rejected.
    rx = [(i, r) for i, r in enumerate(recs) if r.link_number == LINK_AUTOPILOT
          and isinstance(getattr(r.msg, "time_boot_ms", None), int)]
    (i_lost, r_lost), _ = next((a, b) for a, b in itertools.pairwise(rx)
                               if (b[1].msg.time_boot_ms - a[1].msg.time_boot_ms) / 1000.0 > 0.5 * dur)
    sp = sent_setpoints(recs)[-1]
    late = copy.deepcopy(sp)
    late.msg.time_boot_ms = r_lost.msg.time_boot_ms + int((max_age + 1.0) * 1000)
    with pytest.raises(AssertionError, match="after the last data"):
        check_link_loss([*recs[: i_lost + 1], late, *recs[i_lost + 1 :]], dur=dur, rate=rate, max_age=max_age,
                        margin=5.0 / rate, resume=resume)
    if not resume:
        with pytest.raises(AssertionError, match="wait_for_pilot"):
            check_link_loss([*recs, sp], dur=dur, rate=rate, max_age=max_age, margin=5.0 / rate, resume=False)


def check_reboot(s: dict[str, Any], before: list[Any], after: list[Any], radius: float) -> None:
    """The tracker re-initialised on the new clock (not just re-stamped): the reason is counted, the
    pose history started again, and the first estimate on the new clock is a fresh, unconverged one.
    (That the pose history is really cleared, not only counted, is shown in process:
    tests/test_robustness_input.py::test_reboot_clears_the_pose_history_and_restarts_the_estimator.)"""
    assert before and after, "no estimates after the reboot: the new autopilot's ranges never arrived"
    assert after[0].time_s < before[-1].time_s  # the new boot clock
    assert s["estimator"]["reinit_reasons"].get("time went backwards", 0) >= 1, \
        f"no 'time went backwards' re-initialisation: {s['estimator']}"
    assert s["position_resets"].get("time went backwards", 0) >= 1, s["position_resets"]
    first_new = next(e for e in after if e.time_s < before[-1].time_s)
    assert not first_new.converged and first_new.position_sigma_m > radius, first_new
    assert all(math.isfinite(e.position[0]) and math.isfinite(e.position[1]) for e in after)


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
    # Split at the clock's discontinuity, not at the wall-clock kill time: ranges of the old autopilot
    # still queued when it was killed are processed (and logged) a few ms after t_kill.
    i_new = next((i for i in range(1, len(ests)) if ests[i][1].time_s < ests[i - 1][1].time_s), len(ests))
    before = [e for _, e in ests[:i_new]]
    after = [e for _, e in ests[i_new:]]
    assert all(t / 1e6 > t_kill for t, _ in ests[i_new:]), "an estimate on a new clock before the reboot"
    radius = cfg["estimator"].get("converged_radius", 3.0)
    check_reboot(s, before, after, radius)
    # The check can fail: the summary of a tracker that only re-stamped its state on the new clock (run
    # once as a mutant: no "time went backwards" re-initialisation, an inconsistency restart instead).
    est = {**s["estimator"], "reinit_reasons": {"inconsistent: mean NIS 3.1 over the last 20 ranges": 1}}
    with pytest.raises(AssertionError, match="time went backwards"):
        check_reboot({**s, "estimator": est}, before, after, radius)
    # The rebooted vehicle is never put into OFFBOARD by the service.
    rows = truth_rows(tmp_path / "truth2.csv")
    assert rows and all(r["mode"] != "OFFBOARD" for r in rows)
    assert all(_setpoint_finite(r.msg) for r in sent_setpoints(tlog_records(tmp_path)))


def _vehicle_times(recs: list[Any]) -> tuple[list[tuple[int, float]], list[tuple[int, float]]]:
    """(tlog index, time_boot_ms / 1000) of the radio's ranges and of the setpoints the service sent:
    one clock, the vehicle's (ranges are stamped by the stub, setpoints by the service clock, which in
    SITL follows the autopilot's time_boot_ms), and one order, the tlog's."""
    ranges = [(i, r.msg.time_boot_ms / 1000.0) for i, r in enumerate(recs) if r.link_number == LINK_AUTOPILOT
              and r.msg.get_type() == "DISTANCE_SENSOR" and r.msg.get_srcComponent() == 158]
    sent = [(i, r.msg.time_boot_ms / 1000.0) for i, r in enumerate(recs) if r.link_number == LINK_SENT
            and r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    return ranges, sent


def check_dropouts(ranges: list[tuple[int, float]], sent: list[tuple[int, float]],
                   states: list[tuple[int, str]], *, rate: float, max_age: float, margin: float) -> None:
    """The "Faults" rows for range dropouts and outlier bursts, on the vehicle clock and the tlog's order.

    Two gaps in the ranges: the short dropout (0.5 s) and the long one (4 s). Through the short one and
    the outlier burst before it, guidance goes on: at least half the configured rate over every window
    of 2 s from the first guidance setpoint to the long dropout (a wrongly triggered failsafe latches
    and leaves such a window empty; one late wake-up of a busy core costs a few setpoints, not half).
    The one failsafe comes after the last range before the long gap; no setpoint is stamped later than
    max_data_age + margin after that range, and none after the gap (latched)."""
    gaps = [(a, b) for a, b in itertools.pairwise(ranges) if b[1] - a[1] > 0.3]
    assert len(gaps) == 2, [(a[1], b[1]) for a, b in gaps]
    (short_a, short_b), (long_a, long_b) = gaps
    assert 0.3 < short_b[1] - short_a[1] < 1.0 and long_b[1] - long_a[1] > 3.0
    fs = [i for i, s in states if s == "failsafe"]
    assert len(fs) == 1, states
    assert long_a[0] < fs[0] < long_b[0], "the failsafe is not the long dropout's"
    t_first = sent[0][1]
    times = [t for _, t in sent]
    starts = [t_first + 0.5 * k for k in range(int((long_a[1] - t_first - 2.0) / 0.5) + 1)]
    windows = [(w, w + 2.0) for w in starts]
    assert windows and windows[-1][1] > short_b[1] + 2.0  # the windows cover the short dropout
    for a, b in windows:
        n = sum(a <= t < b for t in times)
        assert n >= 0.5 * rate * (b - a), f"{n} setpoints in [{a:.1f}, {b:.1f}) s (rate {rate:g} Hz)"
    late = [round(t - long_a[1], 2) for t in times if t > long_a[1] + max_age + margin]
    assert not late, f"setpoints {late} s after the last range (max_data_age {max_age:g} s)"


def test_range_dropouts_and_outlier_bursts(tmp_path: Path) -> None:
    """An outlier burst (+25 m for 2 s) is gated and counted, guidance continues; a dropout shorter
    than max_data_age is ridden through (no failsafe, setpoints go on); one longer stops commanding
    within max_data_age (failsafe, latched). Judged by check_dropouts on the vehicle clock."""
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
    ranges, sent = _vehicle_times(recs)
    states = [(i, st) for i, r in enumerate(recs) if r.link_number == LINK_SERVICE
              and (st := mm.decode_state_record(r.msg)) is not None]
    rate, max_age = cfg["guidance"]["setpoint_rate"], cfg["safety"]["max_data_age"]
    margin = 5.0 / rate  # five send periods of vehicle time
    check_dropouts(ranges, sent, states, rate=rate, max_age=max_age, margin=margin)
    assert all(_setpoint_finite(r.msg) for r in sent_setpoints(recs))
    # The check can fail: the same flight as a failsafe latched at the short dropout would have left it
    # (no setpoint after max_data_age past the short gap's start, the failsafe record moved there).
    gaps = [(a, b) for a, b in itertools.pairwise(ranges) if b[1] - a[1] > 0.3]
    short_a = gaps[0][0]
    cut = short_a[1] + max_age
    mutant_sent = [(i, t) for i, t in sent if t <= cut]
    mutant_states = [(i, st) for i, st in states if st != "failsafe"] + [(short_a[0] + 1, "failsafe")]
    with pytest.raises(AssertionError):
        check_dropouts(ranges, mutant_sent, sorted(mutant_states), rate=rate, max_age=max_age, margin=margin)
    # ... and a stream that is not stopped by the long dropout (setpoints through it) fails it too.
    ticks = [(len(recs) + k, ranges[-1][1] - 2.0 + 0.1 * k) for k in range(5)]
    with pytest.raises(AssertionError, match="after the last range"):
        check_dropouts(ranges, sent + ticks, states, rate=rate, max_age=max_age, margin=margin)


def test_estimator_divergence_on_nonsense_ranges(tmp_path: Path) -> None:
    """Ranges that are random numbers for 3 s (a broken radio), then good ones again: the estimator
    re-initialises, and every setpoint that left the service (tlog link 3) and that the peer received
    is finite."""
    rng = random.Random(5)
    nonsense = (1.0, 4.0)

    sent_nonsense = [0]

    def range_fn(t: float, r: float) -> int:
        if nonsense[0] <= t - t0[0] < nonsense[1]:
            sent_nonsense[0] += 1
            return rng.choice([rng.randrange(50, 60000), 51, 59999])
        return round(r * 100)

    t0 = [0.0]
    port = free_udp_port()
    cfg = fake_config(port, tmp_path)
    fake = FakeAutopilot(port, range_fn=range_fn)

    async def main() -> None:
        # the window counts from the flight's start, not from before the service started: under two
        # busy loops the service took more than 4 s to come up and no nonsense was ever sent
        t0[0] = fake.t()
        tr = await open_fake(fake)
        try:
            await fake.run(6.0, range_hz=20.0)
        finally:
            tr.close()

    with ServiceProcess(cfg, tmp_path) as svc:
        asyncio.run(main())
        assert svc.stop() == 0
    s = svc.summary()
    assert sent_nonsense[0] >= 50, sent_nonsense  # 3 s at 20 Hz
    assert s["handler_errors"] == 0 and s["setpoints_nonfinite"] == 0
    assert s.get("estimator", {}).get("reinitialisations", 0) >= 1, s
    assert "WARNING rangeloc_mav.service: estimator restarted (" in svc.log()  # said when it happens
    sps = sent_setpoints(tlog_records(tmp_path))
    assert len(sps) > 30 and all(_setpoint_finite(r.msg) for r in sps)
    got = fake.received_of("SET_POSITION_TARGET_LOCAL_NED")
    assert len(got) > 30 and all(_setpoint_finite(m) for _, m in got)


FLUSH_SLACK_S = 1.1  # the flush timer's 1 s interval and 0.1 s of scheduling slack


@pytest.mark.parametrize("traffic", ["tracking", "quiet"])
def test_sigkill_tlog_reads_back_to_1s_before(tmp_path: Path, traffic: str) -> None:
    """SIGKILL: the tlog reads back (our reader and mavutil) up to at most 1 s before the kill (the
    flush timer's interval; 0.1 s allowed for scheduling, plus what the service waited for a CPU).

    tracking: the stub's flight; the last record in the file is at most that old. That flight writes
    ~30 KB/s, so Python's file buffer (st_blksize, 4 KiB here) fills and goes to the OS several times a
    second by itself: this variant passed with the flush timer removed. quiet: a peer in HOLD sending
    a few hundred bytes a second, far less than one buffer in the whole run (asserted), so only the
    timer can have put anything on disk; every frame it sent more than the limit before the kill
    must be in the file (a timer removed, or one at 5 s, leaves none)."""
    if traffic == "tracking":
        lost, starved, path = _sigkill_tracking(tmp_path)
        print(f"SIGKILL lost the last {lost:.3f} s ({starved:.3f} s waiting for a CPU)")
        assert lost <= FLUSH_SLACK_S + starved, (lost, starved)
    else:
        sent, t_kill, starved, path = _sigkill_quiet(tmp_path)
        blksize = os.stat(path).st_blksize
        written = sum(len(f) + 8 for _, f in sent)
        assert written < 0.5 * blksize, (written, blksize)  # the buffer cannot have filled by itself
        got = {bytes(r.msg.get_msgbuf()) for r in read_tlog(path) if r.link_number == LINK_AUTOPILOT}
        limit = FLUSH_SLACK_S + starved
        print(f"SIGKILL, quiet link: {len(got)} of the peer's {len(sent)} frames in the tlog "
              f"({written} bytes in all, buffer {blksize}; {starved:.3f} s waiting for a CPU)")
        check_flushed(sent, got, t_kill, limit)
        # The check can fail: the file a tlog without its flush timer leaves (nothing) is rejected.
        with pytest.raises(AssertionError, match="not in the tlog"):
            check_flushed(sent, set(), t_kill, limit)
    recs = list(read_tlog(path))
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    n = 0
    try:
        while conn.recv_match() is not None:
            n += 1
    finally:
        conn.close()
    assert n >= 0.9 * len(recs)


def check_flushed(sent: list[tuple[float, bytes]], got: set[bytes], t_kill: float, limit: float) -> None:
    """Every frame sent more than `limit` s before the kill (wall clock) is in the tlog."""
    due = [f for t, f in sent if t < t_kill - limit]
    assert len(due) >= 5, len(due)
    missing = [t_kill - t for t, f in sent if t < t_kill - limit and f not in got]
    assert not missing, f"{len(missing)} of {len(due)} frames sent {max(missing):.2f} s .. " \
        f"{min(missing):.2f} s before the kill are not in the tlog"


def _sigkill_tracking(tmp_path: Path) -> tuple[float, float, Path]:
    scenario = write_scenario(tmp_path / "s.yaml")
    port = free_udp_port()
    cfg = flight_config(port, tmp_path, scenario=scenario)
    with ServiceProcess(cfg, tmp_path) as svc, StubProcess(_stub_args(scenario, port, tmp_path)):
        wait_for(lambda: "setpoints: guidance" in svc.log(), 20, "guidance streaming")
        time.sleep(0.8 + random.random())  # not in phase with the flush timer
        assert svc.proc is not None
        # The flush timer runs on the service's event loop: on a busy machine it runs late by as long
        # as that loop waited for a CPU (tests/timing.py), which is counted over the last 1.2 s and
        # allowed on top of the 1 s interval and 0.1 s of scheduling slack.
        starved = RunDelay(svc.pid)
        time.sleep(1.2)
        starved.sample()
        t_kill = time.time()
        svc.proc.kill()
        svc.proc.wait()
    (path,) = tmp_path.glob("*.tlog")
    recs = list(read_tlog(path))
    lost = t_kill - recs[-1].time_us / 1e6 if recs else math.inf
    return lost, starved.seconds, path


def _sigkill_quiet(tmp_path: Path) -> tuple[list[tuple[float, bytes]], float, float, Path]:
    """A FakeAutopilot in HOLD (nothing to guide, so no estimate or decision records), heartbeats at
    4 Hz, positions at 5 Hz, one range: ~0.4 KB/s. SIGKILL 2.0-3.0 s after the start."""
    port = free_udp_port()
    fake = FakeAutopilot(port)
    fake.custom_mode = mm.px4_custom_mode(4, 3)  # AUTO_LOITER: not the service's to command
    sent: list[tuple[float, bytes]] = []
    send = fake.send

    def recording(frame: bytes) -> None:
        sent.append((time.time(), frame))
        send(frame)

    fake.send = recording  # type: ignore[method-assign]
    t_kill = [math.inf]
    starved: list[RunDelay] = []
    with ServiceProcess(fake_config(port, tmp_path), tmp_path) as svc:

        async def kill(_ap: FakeAutopilot) -> None:
            await asyncio.sleep(0.8 + random.random())  # not in phase with the flush timer
            starved.append(RunDelay(svc.pid))
            await asyncio.sleep(1.2)
            starved[0].sample()
            t_kill[0] = time.time()
            assert svc.proc is not None
            svc.proc.kill()
            svc.proc.wait()

        async def main() -> None:
            tr = await open_fake(fake)
            try:
                await fake.run(3.5, range_hz=0.1, position_hz=5.0, extra=kill)
            finally:
                tr.close()

        asyncio.run(main())
    assert math.isfinite(t_kill[0]), "the kill did not happen"
    (path,) = tmp_path.glob("*.tlog")
    return [(t, f) for t, f in sent if t < t_kill[0]], t_kill[0], starved[0].seconds, path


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
    # still streaming after the tlog stopped: at least half the rate over the 1.5 s window (a late
    # wake-up of a busy core costs a setpoint or two of the 60, not half)
    assert len(late) >= 0.5 * rate * 6.0 / SPEEDUP, len(late)
    assert svc.summary()["tlog_dropped"] > 0
