"""TlogWriter/read_tlog: read by mavutil and mavlogdump.py; flush, fsync, rotation, caps, full disk."""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.estimation.estimate import Estimate
from rangeloc_mav.mavlink import messages as m
from rangeloc_mav.mavlink import tlog as tlog_module
from rangeloc_mav.mavlink.codec import MavCodec
from rangeloc_mav.mavlink.tlog import (
    LINK_AUTOPILOT,
    LINK_RANGE,
    LINK_SENT,
    LINK_SERVICE,
    TlogWriter,
    read_tlog,
    tlog_name,
)
from tests.tools import require_tool

T0 = 1_797_200_000.0  # a fixed wall clock for names and stamps


class Clock:
    def __init__(self) -> None:
        self.t = T0

    def __call__(self) -> float:
        return self.t


def write_sample(w: TlogWriter) -> list[tuple[int, str]]:
    """One record per link number, in order; returns (link, type) as written."""
    ap, us = MavCodec(1, 1), MavCodec(1, 191)
    radio = MavCodec(1, 158)
    est = Estimate(12.0, (40.0, 30.0), (1.0, 2.0), np.eye(4))
    w.write(ap.encode(mavlink2.MAVLink_heartbeat_message(2, 12, 0, 6 << 16, 4, 3)), LINK_AUTOPILOT, 1_000_000)
    ds = mavlink2.MAVLink_distance_sensor_message(1, 20, 20000, 5000, 3, 7, 0, 0)
    w.write(radio.encode(ds), LINK_RANGE, 2_000_000)
    w.write(us.encode(m.velocity_setpoint(1, 1, 1, 1.0, 0.0, 0.0, 0.0)), LINK_SENT, 3_000_000)
    w.write(us.encode_record(m.estimate_record(est)), LINK_SERVICE, 4_000_000)
    w.write(us.encode_record(m.state_record("tracking")), LINK_SERVICE, 5_000_000)
    return [
        (0, "HEARTBEAT"),
        (1, "DISTANCE_SENSOR"),
        (3, "SET_POSITION_TARGET_LOCAL_NED"),
        (2, "DEBUG_FLOAT_ARRAY"),
        (2, "STATUSTEXT"),
    ]


def test_file_named_by_utc_start_time(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, clock=Clock())
    w.close()
    assert w.path is not None and w.path.name == "2026-12-13T22-13-20Z.tlog" == tlog_name(T0)


def test_round_trip_read_tlog_and_mavutil(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, clock=Clock())
    expected = write_sample(w)
    w.close()
    recs = list(read_tlog(w.path))
    assert [(r.link_number, r.msg.get_type()) for r in recs] == expected
    assert [r.time_us for r in recs] == [1_000_000, 2_000_000, 3_000_000, 4_000_000, 5_000_000]
    assert m.decode_estimate_record(recs[3].msg).position == (40.0, 30.0)
    assert m.decode_state_record(recs[4].msg) == "tracking"

    conn = mavutil.mavlink_connection(str(w.path), dialect="ardupilotmega")
    seen = []
    while (msg := conn.recv_match()) is not None:
        seen.append((msg.get_type(), round(msg._timestamp * 1e6)))
    assert [t for t, _ in seen] == [t for _, t in expected]
    assert [ts & 3 for _, ts in seen] == [0, 1, 3, 2, 2]  # the link bits survive in mavutil's timestamps


def test_mavlogdump_reads_it(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0)
    write_sample(w)
    w.close()
    tool = Path(sys.executable).parent / "mavlogdump.py"
    require_tool(tool.exists(), "mavlogdump.py (pymavlink's tlog reader)",
                 "pymavlink installs it next to Python")
    out = subprocess.run(
        [sys.executable, str(tool), "--show-source", str(w.path)], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 5
    assert "DISTANCE_SENSOR" in lines[1] and "srcComponent=158" in lines[1]
    assert "RL_EST" in lines[3] and "RL_STATE tracking" in lines[4]


def test_flush_within_a_second_on_the_event_loop(tmp_path: Path) -> None:
    """SIGKILL loses at most the last second: the timer flushes even when no more writes come."""

    async def main() -> None:
        w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, flush_interval=0.2)
        w.write(MavCodec(1, 1).encode(m.statustext("one")), 0)
        assert w.path.stat().st_size == 0  # still in the buffer
        await asyncio.sleep(0.35)
        assert w.path.stat().st_size > 0
        w.close()

    asyncio.run(main())


def test_flush_without_a_loop_happens_at_the_next_write(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, flush_interval=0.05)
    frame = MavCodec(1, 1).encode(m.statustext("one"))
    w.write(frame, 0)
    time.sleep(0.06)
    w.write(frame, 0)
    assert w.path.stat().st_size == 2 * (8 + len(frame))
    w.close()


class FsyncSpy:
    """Counts os.fsync calls, with the file (inode) and thread of each, and calls the real os.fsync.

    A power cut cannot be simulated here, so these tests show that the fsync is made, on the right
    file, at the right time and off the event loop; that the kernel then keeps the data is its job.
    """

    def __init__(self) -> None:
        self.real = os.fsync
        self.inodes: list[int] = []
        self.threads: list[int] = []

    def __call__(self, fd: int) -> None:
        self.inodes.append(os.fstat(fd).st_ino)
        self.threads.append(threading.get_ident())
        self.real(fd)


async def wait_until(cond: Callable[[], bool], timeout: float = 10.0) -> bool:
    """Poll on the loop, bounded: a busy machine may be slow, never stuck."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        await asyncio.sleep(0.01)
    return True


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc/self/fd")
def test_timed_flush_is_followed_by_an_fsync_in_a_worker_thread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    spy = FsyncSpy()
    monkeypatch.setattr(tlog_module.os, "fsync", spy)  # tlog.py calls os.fsync
    frame = MavCodec(1, 1).encode(m.statustext("one"))

    async def main() -> None:
        w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, flush_interval=0.05)
        inode, fds = w.path.stat().st_ino, open_fds()
        w.write(frame, 0)
        assert spy.inodes == []  # nothing before the flush interval
        assert await wait_until(lambda: len(spy.inodes) >= 1)
        assert spy.inodes[0] == inode  # this tlog's file
        assert spy.threads[0] != threading.get_ident()  # not on the event loop's thread
        assert w.path.stat().st_size == 8 + len(frame)  # flushed before the fsync
        assert await wait_until(lambda: open_fds() == fds)  # the worker closed its dup'ed fd
        w.close()

    asyncio.run(main())


def test_close_and_rotate_flush_and_fsync_synchronously(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    spy = FsyncSpy()
    monkeypatch.setattr(tlog_module.os, "fsync", spy)
    frame = MavCodec(1, 1).encode(m.statustext("one"))

    async def main() -> None:
        w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, clock=Clock(), flush_interval=60.0)  # no timed flush
        first = w.path
        w.write(frame, 0)
        assert spy.inodes == []
        w.rotate()  # SIGHUP
        # done when rotate() returns, in the caller's thread, with the buffer on disk
        assert spy.inodes == [first.stat().st_ino] and spy.threads == [threading.get_ident()]
        assert first.stat().st_size == 8 + len(frame)
        w.write(frame, 0)
        w.close()
        assert spy.inodes == [first.stat().st_ino, w.path.stat().st_ino]
        assert w.path.stat().st_size == 8 + len(frame) and w.error is None

    asyncio.run(main())


def test_timed_fsync_after_the_executor_shut_down_runs_on_the_loop_thread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """asyncio.run shuts the default executor down while the loop still runs due timers."""
    spy = FsyncSpy()
    monkeypatch.setattr(tlog_module.os, "fsync", spy)
    loop_errors: list[dict] = []

    async def main() -> None:
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(lambda _loop, ctx: loop_errors.append(ctx))
        w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, flush_interval=0.05)
        w.write(MavCodec(1, 1).encode(m.statustext("one")), 0)
        await loop.shutdown_default_executor()
        assert await wait_until(lambda: len(spy.inodes) >= 1)
        assert spy.threads == [threading.get_ident()] and not w.stopped
        w.close()

    asyncio.run(main())
    assert loop_errors == []


def test_fsync_error_stops_writing_like_a_failed_flush(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def failing_fsync(fd: int) -> None:
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(tlog_module.os, "fsync", failing_fsync)
    frame = MavCodec(1, 1).encode(m.statustext("one"))
    loop_errors: list[dict] = []

    async def main() -> TlogWriter:
        asyncio.get_running_loop().set_exception_handler(lambda _loop, ctx: loop_errors.append(ctx))
        w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, flush_interval=0.05)
        assert w.write(frame, 0)
        assert await wait_until(lambda: w.stopped)
        assert not w.write(frame, 0) and w.dropped == 1
        w.close()
        return w

    with caplog.at_level(logging.ERROR, logger="rangeloc_mav.tlog"):
        w = asyncio.run(main())
        # without a loop the fsync runs at the write after the interval, and fails the same way
        w2 = TlogWriter(tmp_path / "sync", 1 << 20, 1 << 22, 0, flush_interval=0.05)
        assert w2.write(frame, 0)
        time.sleep(0.06)
        w2.write(frame, 0)
        assert w2.stopped and not w2.write(frame, 0)
        w2.close()
    assert "fsync failed" in (w.error or "") and "Input/output error" in w.error
    assert "fsync failed" in (w2.error or "")
    assert loop_errors == []  # nothing escaped into the event loop
    assert len([r for r in caplog.records if r.levelno >= logging.ERROR]) == 2  # one per writer


def test_fsync_error_at_close_is_reported_not_raised(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def failing_fsync(fd: int) -> None:
        raise OSError(errno.EIO, "Input/output error")

    w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, flush_interval=60.0)
    w.write(MavCodec(1, 1).encode(m.statustext("one")), 0)
    monkeypatch.setattr(tlog_module.os, "fsync", failing_fsync)
    w.close()
    assert w.stopped and "fsync at close failed" in (w.error or "")
    assert w.path.stat().st_size > 0  # the flush before it still reached the file


def test_slow_fsync_does_not_block_the_event_loop(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An SD card's fsync can take tens of ms: guidance on the loop must keep running meanwhile."""
    started, released = threading.Event(), threading.Event()
    outcome: list[bool] = []

    def slow_fsync(fd: int) -> None:
        # Blocks like a slow card until a loop task releases it. If the fsync ran on the loop's
        # thread, that task could not run and this would give up after 5 s: no timing bound to flake.
        started.set()
        outcome.append(released.wait(5.0))

    monkeypatch.setattr(tlog_module.os, "fsync", slow_fsync)

    ran_during_fsync: list[bool] = []

    async def loop_task() -> None:  # stands for guidance: scheduled while the fsync runs
        ran_during_fsync.append(started.is_set() and outcome == [])
        released.set()

    async def main() -> None:
        w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, flush_interval=0.05)
        w.write(MavCodec(1, 1).encode(m.statustext("one")), 0)
        assert await wait_until(started.is_set)
        await asyncio.get_running_loop().create_task(loop_task())
        assert await wait_until(lambda: outcome != [])
        w.close()  # its own fsync (synchronous) comes after: outcome[1]

    asyncio.run(main())
    assert ran_during_fsync == [True]
    assert outcome[0] is True  # released by the loop task, not by the 5 s give-up


def test_one_fsync_in_flight_and_a_flush_during_it_is_fsynced_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    released = threading.Event()
    lock = threading.Lock()
    state = {"calls": 0, "running": 0, "max_running": 0}

    def slow_fsync(fd: int) -> None:
        with lock:
            state["calls"] += 1
            state["running"] += 1
            state["max_running"] = max(state["max_running"], state["running"])
        released.wait(5.0)
        with lock:
            state["running"] -= 1

    monkeypatch.setattr(tlog_module.os, "fsync", slow_fsync)
    frame = MavCodec(1, 1).encode(m.statustext("one"))

    async def main() -> None:
        w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, flush_interval=0.05)
        w.write(frame, 0)
        assert await wait_until(lambda: state["calls"] == 1)
        w.write(frame, 0)  # its timed flush comes while the first fsync still runs
        assert await wait_until(lambda: w.path.stat().st_size == 2 * (8 + len(frame)))
        await asyncio.sleep(0.2)  # a few more intervals: still no second fsync in flight
        assert state["calls"] == 1
        released.set()
        assert await wait_until(lambda: state["calls"] == 2)  # the catch-up for the second flush
        assert await wait_until(lambda: state["running"] == 0)
        w.close()

    asyncio.run(main())
    assert state["max_running"] == 1


def test_killed_writer_process_leaves_a_readable_tlog(tmp_path: Path) -> None:
    code = f"""
import asyncio, sys
sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
from rangeloc_mav.mavlink.codec import MavCodec
from rangeloc_mav.mavlink import messages as m
from rangeloc_mav.mavlink.tlog import TlogWriter
async def main():
    w = TlogWriter({str(tmp_path)!r}, 1 << 20, 1 << 22, 0)
    c = MavCodec(1, 191)
    for i in range(30):
        w.write(c.encode(m.statustext(f"n {{i}}")), 3)
        await asyncio.sleep(0.01)
    print("written", flush=True)
    await asyncio.sleep(30)
asyncio.run(main())
"""
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "written"
        # the flush timer (1 s) runs in the child's loop: wait for its flush (bounded), not a fixed
        # 1.2 s that a busy machine may overrun; the flush deadline itself is the test above's
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            files = list(tmp_path.glob("*.tlog"))
            if files and files[0].stat().st_size > 0 and len(list(read_tlog(files[0]))) == 30:
                break
            time.sleep(0.05)
    finally:
        p.kill()
        p.wait(timeout=10)
    (path,) = tmp_path.glob("*.tlog")
    assert [r.msg.text for r in read_tlog(path)] == [f"n {i}" for i in range(30)]


def test_rotation_and_total_cap(tmp_path: Path) -> None:
    clock = Clock()
    frame = MavCodec(1, 1).encode(m.statustext("x" * 50))  # 62 bytes + 8 = 70 per record
    (tmp_path / "notes.txt").write_text("not ours: never deleted")
    w = TlogWriter(tmp_path, max_file_bytes=700, max_total_bytes=2100, min_free_bytes=0, clock=clock)
    for i in range(100):
        clock.t = T0 + i  # new names per second
        assert w.write(frame, 0)
    w.rotate()  # SIGHUP
    w.close()
    files = w.tlog_files()
    sizes = [p.stat().st_size for p in files]
    assert all(s <= 700 for s in sizes)
    assert sum(sizes) <= 2100
    assert files[-1] == w.path and sizes[-1] == 0  # the file opened by rotate()
    assert (tmp_path / "notes.txt").exists()
    # The kept files are the newest: they hold the last records written.
    texts = [r.msg.text for p in files for r in read_tlog(p)]
    assert len(texts) == sum(sizes) // 70 and w.records == 100


def test_same_second_names_do_not_collide(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0, clock=Clock())
    w.rotate()
    w.rotate()
    w.close()
    assert [p.name for p in w.tlog_files()] == [
        "2026-12-13T22-13-20Z.tlog",
        "2026-12-13T22-13-20Z-1.tlog",
        "2026-12-13T22-13-20Z-2.tlog",
    ]


def test_below_min_free_space_stops_with_one_error_line(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    free = shutil.disk_usage(tmp_path).free
    with caplog.at_level(logging.ERROR, logger="rangeloc_mav.tlog"):
        w = TlogWriter(tmp_path, 1 << 20, 1 << 22, min_free_bytes=free * 2)
        frame = MavCodec(1, 1).encode(m.statustext("x"))
        results = [w.write(frame, 0) for _ in range(100)]
        w.flush()
        w.close()
    assert results == [False] * 100 and w.dropped == 100 and w.stopped
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "min_free_bytes" in errors[0].getMessage()
    assert list(tmp_path.glob("*.tlog")) == []


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_enospc_from_the_disk_is_caught(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    class FullDisk(TlogWriter):
        def _open_file(self, path: Path) -> BinaryIO:
            path.touch()
            return open("/dev/full", "wb", buffering=256)  # every real write fails with ENOSPC

    with caplog.at_level(logging.ERROR, logger="rangeloc_mav.tlog"):
        w = FullDisk(tmp_path, 1 << 20, 1 << 22, 0)
        frame = MavCodec(1, 1).encode(m.statustext("x" * 50))
        results = [w.write(frame, 0) for _ in range(50)]
        w.flush()
        w.close()
    assert results[0] is True and results[-1] is False and w.stopped
    assert "No space left" in (w.error or "") or str(errno.ENOSPC) in (w.error or "")
    assert len([r for r in caplog.records if r.levelno >= logging.ERROR]) == 1


def test_rotate_retries_after_a_stop(tmp_path: Path) -> None:
    free = shutil.disk_usage(tmp_path).free
    w = TlogWriter(tmp_path, 1 << 20, 1 << 22, min_free_bytes=free * 2)
    assert w.stopped
    w.min_free_bytes = 0  # space was freed
    w.rotate()
    assert not w.stopped and w.write(MavCodec(1, 1).encode(m.statustext("back")), 0)
    w.close()


def test_read_tlog_stops_at_a_cut_off_tail_and_skips_damage(tmp_path: Path) -> None:
    w = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0)
    c = MavCodec(1, 1)
    frames = [c.encode(m.statustext(f"r{i}")) for i in range(3)]
    for f in frames:
        w.write(f, 0)
    w.close()
    data = bytearray(w.path.read_bytes())
    data[8 + 12] ^= 0xFF  # damage the first record's payload: its CRC fails
    w.path.write_bytes(bytes(data[:-4]))  # and cut the last record short (killed mid-write)
    assert [r.msg.text for r in read_tlog(w.path)] == ["r1"]
