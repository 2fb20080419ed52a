"""sd_notify against a real unix datagram socket standing in for systemd's NOTIFY_SOCKET."""

from __future__ import annotations

import asyncio
import itertools
import logging
import os
import socket
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from rangeloc_mav.service.systemd import (
    HealthPolicy,
    SystemdNotifier,
    WatchdogGate,
    run_watchdog,
    supervisor_healthy,
)


class Receiver:
    """Collects (monotonic arrival time, message) from a bound AF_UNIX datagram socket."""

    def __init__(self, address: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.append((time.monotonic(), data.decode()))

    def snapshot(self) -> list[tuple[float, str]]:
        with self._lock:
            return list(self.messages)

    def times_of(self, message: str) -> list[float]:
        return [t for t, m in self.snapshot() if m == message]

    def wait_for(self, predicate, timeout: float = 5.0) -> tuple[float, str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for item in self.snapshot():
                if predicate(item[1]):
                    return item
            time.sleep(0.01)
        raise AssertionError(f"no matching message within {timeout} s; got {self.snapshot()!r}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1)
        self.sock.close()


@pytest.fixture
def path_socket(tmp_path: Path) -> Iterator[tuple[str, Receiver]]:
    path = str(tmp_path / "notify.sock")
    rx = Receiver(path)
    yield path, rx
    rx.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[str, Receiver]]:
    name = f"rangeloc-test-{uuid.uuid4().hex}"
    rx = Receiver("\0" + name)
    yield "@" + name, rx
    rx.close()


def test_ready_status_stopping_arrive_on_a_path_socket(path_socket: tuple[str, Receiver]) -> None:
    path, rx = path_socket
    n = SystemdNotifier({"NOTIFY_SOCKET": path})
    assert n.enabled and not n.is_ready
    assert n.ready(status="link open, waiting for heartbeat")
    assert n.is_ready
    assert n.status("engaged\nsecond line")
    assert n.stopping()
    rx.wait_for(lambda m: m.startswith("STOPPING=1"))
    msgs = [m for _, m in rx.snapshot()]
    assert msgs == [
        "READY=1\nSTATUS=link open, waiting for heartbeat",
        "STATUS=engaged second line",  # a newline would start a new assignment
        "STOPPING=1",
    ]
    n.close()


def test_abstract_namespace_socket(abstract_socket: tuple[str, Receiver]) -> None:
    name, rx = abstract_socket
    n = SystemdNotifier({"NOTIFY_SOCKET": name})
    assert n.ready()
    assert n.watchdog()
    rx.wait_for(lambda m: m == "WATCHDOG=1")
    assert [m for _, m in rx.snapshot()] == ["READY=1", "WATCHDOG=1"]


def test_reloading_carries_monotonic_usec(path_socket: tuple[str, Receiver]) -> None:
    path, rx = path_socket
    assert SystemdNotifier({"NOTIFY_SOCKET": path}).reloading()
    _, msg = rx.wait_for(lambda m: m.startswith("RELOADING=1"))
    key, value = msg.splitlines()[1].split("=")
    assert key == "MONOTONIC_USEC"
    assert abs(int(value) / 1e6 - time.monotonic()) < 5


def test_no_op_without_notify_socket(tmp_path: Path) -> None:
    n = SystemdNotifier({"WATCHDOG_USEC": "2000000"})
    assert not n.enabled
    assert not n.ready() and not n.status("x") and not n.watchdog() and not n.stopping()
    assert not n.is_ready
    # run_watchdog has nothing to do and returns immediately rather than spinning.
    asyncio.run(asyncio.wait_for(run_watchdog(n, lambda: True), timeout=1))


def test_reads_environment_once_at_construction(path_socket: tuple[str, Receiver]) -> None:
    path, _rx = path_socket
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "3000000"}
    n = SystemdNotifier(env)
    env.clear()
    assert n.watchdog_interval_s == pytest.approx(1.5)
    assert n.ready()


def test_watchdog_interval_is_half_of_watchdog_usec_and_respects_watchdog_pid() -> None:
    assert SystemdNotifier({"WATCHDOG_USEC": "5000000"}).watchdog_interval_s == pytest.approx(2.5)
    assert SystemdNotifier({}).watchdog_interval_s is None
    assert SystemdNotifier({"WATCHDOG_USEC": "0"}).watchdog_interval_s is None
    assert SystemdNotifier({"WATCHDOG_USEC": "junk"}).watchdog_interval_s is None
    mine = {"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())}
    assert SystemdNotifier(mine).watchdog_interval_s == pytest.approx(2.5)
    other = {"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid() + 1)}
    assert SystemdNotifier(other).watchdog_interval_s is None
    assert SystemdNotifier(other, pid=os.getpid() + 1).watchdog_interval_s == pytest.approx(2.5)


def test_send_errors_never_raise_and_are_logged_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    n = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens.sock")})
    assert n.enabled
    with caplog.at_level(logging.WARNING, logger="rangeloc_mav.service.systemd"):
        assert not n.ready()
        assert not n.watchdog()
        assert not n.stopping()
    assert not n.is_ready
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1
    assert "nobody-listens.sock" in warnings[0].getMessage()


def test_unsupported_notify_socket_is_disabled_not_fatal() -> None:
    n = SystemdNotifier({"NOTIFY_SOCKET": "vsock:2:1234"})
    assert not n.enabled
    assert not n.ready()


def test_watchdog_pings_at_half_period_while_healthy_and_stop_when_unhealthy(
    path_socket: tuple[str, Receiver],
) -> None:
    path, rx = path_socket
    # WatchdogSec=0.2 s -> one ping every 0.1 s.
    n = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    healthy = True
    marks: dict[str, float] = {}

    async def scenario() -> None:
        nonlocal healthy
        n.ready()
        task = asyncio.create_task(run_watchdog(n, lambda: healthy))
        await asyncio.sleep(1.0)
        healthy = False
        marks["unhealthy"] = time.monotonic()
        await asyncio.sleep(0.6)
        healthy = True
        marks["healthy"] = time.monotonic()
        await asyncio.sleep(0.5)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        marks["end"] = time.monotonic()
        n.stopping()

    asyncio.run(scenario())
    rx.wait_for(lambda m: m == "STOPPING=1")
    pings = rx.times_of("WATCHDOG=1")
    first = [t for t in pings if t < marks["unhealthy"]]
    during = [t for t in pings if marks["unhealthy"] + 0.02 < t < marks["healthy"]]
    after = [t for t in pings if t > marks["healthy"]]
    assert 8 <= len(first) <= 12, first
    gaps = [b - a for a, b in itertools.pairwise(first)]
    assert max(gaps) < 0.2, gaps  # never a full watchdog period without a ping
    assert sum(gaps) / len(gaps) == pytest.approx(0.1, abs=0.03)
    assert during == []
    assert len(after) >= 3  # pings resume when healthy again
    assert not [t for t in pings if t > marks["end"]]


def test_before_ready_healthy_ticks_extend_the_start_timeout(path_socket: tuple[str, Receiver]) -> None:
    path, rx = path_socket
    n = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})

    async def scenario() -> None:
        task = asyncio.create_task(run_watchdog(n, lambda: True))
        await asyncio.sleep(0.35)
        n.ready()
        await asyncio.sleep(0.35)
        task.cancel()

    asyncio.run(scenario())
    time.sleep(0.05)
    msgs = [m for _, m in rx.snapshot()]
    ready_at = msgs.index("READY=1")
    before, after = msgs[:ready_at], msgs[ready_at + 1 :]
    assert before and all(m == "EXTEND_TIMEOUT_USEC=200000" for m in before), before
    assert after and all(m == "WATCHDOG=1" for m in after), after


def test_status_callback_sends_only_changes(path_socket: tuple[str, Receiver]) -> None:
    path, rx = path_socket
    n = SystemdNotifier({"NOTIFY_SOCKET": path})  # no watchdog: status only
    state = ["waiting for vehicle"]

    async def scenario() -> None:
        task = asyncio.create_task(run_watchdog(n, lambda: True, status=lambda: state[0], interval_s=0.05))
        await asyncio.sleep(0.3)
        state[0] = "engaged"
        await asyncio.sleep(0.3)
        task.cancel()

    asyncio.run(scenario())
    time.sleep(0.05)
    statuses = [m for _, m in rx.snapshot() if m.startswith("STATUS=")]
    assert statuses == ["STATUS=waiting for vehicle", "STATUS=engaged"]


def test_health_check_exception_withholds_pings(
    path_socket: tuple[str, Receiver], caplog: pytest.LogCaptureFixture
) -> None:
    path, rx = path_socket
    n = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"})
    n.ready()

    def broken() -> bool:
        raise RuntimeError("bug in health check")

    async def scenario() -> None:
        task = asyncio.create_task(run_watchdog(n, broken))
        await asyncio.sleep(0.3)
        task.cancel()

    with caplog.at_level(logging.ERROR, logger="rangeloc_mav.service.systemd"):
        asyncio.run(scenario())
    assert rx.times_of("WATCHDOG=1") == []
    assert sum("health check raised" in r.getMessage() for r in caplog.records) == 1


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_health_rule() -> None:
    p = HealthPolicy(progress_timeout_s=5.0, link_stale_s=15.0)
    kw = {"last_progress": 99.0, "last_heard": 90.0, "waiting_for_vehicle": False}
    assert supervisor_healthy(100.0, p, **kw)
    assert not supervisor_healthy(104.5, p, **kw)  # supervisor stuck
    assert not supervisor_healthy(100.0, p, **{**kw, "last_progress": None})
    assert not supervisor_healthy(100.0, p, **{**kw, "last_heard": 84.0})  # silent link, not noticed
    assert not supervisor_healthy(100.0, p, **{**kw, "last_heard": None})
    # Deliberately waiting for a vehicle that never comes is healthy, however long it takes...
    assert supervisor_healthy(100.0, p, **{**kw, "last_heard": None, "waiting_for_vehicle": True})
    # ...but a stuck supervisor is not, even while waiting.
    stuck = {"last_progress": 90.0, "last_heard": None, "waiting_for_vehicle": True}
    assert not supervisor_healthy(100.0, p, **stuck)


def test_watchdog_gate_lifecycle() -> None:
    clock = FakeClock()
    gate = WatchdogGate(HealthPolicy(progress_timeout_s=5, link_stale_s=15), clock=clock)
    assert gate.healthy() and gate()  # starts waiting for the vehicle, progress counted from now
    clock.t += 3600  # an hour with the vehicle switched off, supervisor ticking
    gate.progress()
    assert gate.healthy()
    gate.heard()
    gate.set_waiting(False)  # link up, engaged
    clock.t += 10
    gate.progress()
    assert gate.healthy()
    clock.t += 6  # 16 s since the last HEARTBEAT and the supervisor has not noticed
    gate.progress()
    assert not gate.healthy()
    assert "silent" in gate.reason()
    gate.set_waiting(True)  # supervisor handles the loss: back to waiting
    assert gate.healthy() and gate.reason() == ""
    clock.t += 6  # supervisor loop stopped reporting progress
    assert not gate.healthy()
    assert "progress" in gate.reason()


BLOCKED_LOOP_PROGRAM = textwrap.dedent(
    """
    import asyncio, sys, time
    from rangeloc_mav.service.systemd import SystemdNotifier, run_watchdog

    async def main(block: bool) -> None:
        n = SystemdNotifier()
        n.ready()
        asyncio.create_task(run_watchdog(n, lambda: True))
        await asyncio.sleep(0.5)
        n.status("blocking")
        if block:
            time.sleep(30)  # a coroutine that blocks the event loop: the service is hung
        else:
            await asyncio.sleep(30)

    asyncio.run(main(sys.argv[1] == "block"))
    """
)


@pytest.mark.parametrize("mode", ["block", "await"])
def test_a_blocked_event_loop_sends_no_pings(path_socket: tuple[str, Receiver], mode: str) -> None:
    path, rx = path_socket
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"}
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen([sys.executable, "-c", BLOCKED_LOOP_PROGRAM, mode], env=env)
    try:
        blocked_at, _ = rx.wait_for(lambda m: m == "STATUS=blocking", timeout=10)
        time.sleep(1.0)
        assert proc.poll() is None, "helper program died"
        pings = rx.times_of("WATCHDOG=1")
    finally:
        proc.kill()
        proc.wait(5)
    assert [t for t in pings if t < blocked_at], "no pings before the loop blocked"
    later = [t for t in pings if t > blocked_at + 0.05]
    if mode == "block":
        assert later == []
    else:  # control: the same program with a non-blocking await keeps pinging
        assert len(later) >= 7
