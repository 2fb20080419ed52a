"""sd_notify end to end: the real service process against the real SITL stub, NOTIFY_SOCKET bound here.

The test is systemd: it binds the unix datagram socket, starts `rangeloc-mav run` with
NOTIFY_SOCKET and WATCHDOG_USEC, starts the stub only once the service listens, and checks
READY=1 (only once the autopilot is heard), STATUS= with the supervisor state, WATCHDOG=1 at half
the period while healthy, STOPPING=1 on SIGTERM, and exit 0 within 2 s. Every process is ended in
a `finally`. Helpers here are shared with test_service_signals.py and test_service_logging.py.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from rangeloc_sim.testing import StubProcess, free_udp_port

from tests.test_systemd_notify import Receiver
from tests.timing import stop_timed

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "config" / "scenarios" / "paper.yaml"
SPEEDUP = 4.0
WATCHDOG_USEC = 1_000_000  # WatchdogSec=1 s: a ping every 0.5 s

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(60)]


def write_config(tmp: Path, port: int, **sections: Any) -> Path:
    """A service config on loopback port `port`, tlogs into tmp/tlogs, plus `sections` merged in."""
    cfg: dict[str, Any] = {
        "link": {"url": f"udpin:127.0.0.1:{port}"},
        "time_scale": SPEEDUP,
        "logging": {"tlog_dir": str(tmp / "tlogs")},
    }
    for key, value in sections.items():
        cfg[key] = {**cfg.get(key, {}), **value} if isinstance(value, dict) else value
    path = tmp / "service.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


class ServiceProcess:
    """`rangeloc-mav run --config FILE` in a subprocess, stderr to a file; always ended on exit."""

    def __init__(self, config: Path, env: dict[str, str] | None = None) -> None:
        self.args = [sys.executable, "-m", "rangeloc_mav.cli", "run", "--config", str(config)]
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "JOURNAL_STREAM"):
            if key not in (env or {}):
                self.env.pop(key, None)
        self.proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> ServiceProcess:
        self.stderr = tempfile.TemporaryFile("w+b")
        self.proc = subprocess.Popen(self.args, stdout=subprocess.DEVNULL, stderr=self.stderr,
                                     env=self.env, cwd=REPO)
        return self

    def log(self) -> str:
        if self.stderr.closed:
            return self._final_log
        self.stderr.flush()
        self.stderr.seek(0)
        return self.stderr.read().decode(errors="replace")

    def wait_log(self, text: str, timeout: float = 20.0) -> None:
        """Until `text` is in the log (imports take a few seconds on a loaded machine)."""
        assert self.proc is not None
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.log():
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{text!r} not in the service log:\n{self.log()[-3000:]}")

    def signal(self, sig: int) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)

    def wait(self, timeout: float) -> tuple[int | None, float]:
        """(exit code or None if still running after timeout, seconds waited)."""
        assert self.proc is not None
        t0 = time.monotonic()
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            code = None
        return code, time.monotonic() - t0

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self._final_log = self.log()
        self.stderr.close()


def stub_args(port: int, *extra: str, autopilot: str = "px4") -> list[str]:
    return ["--scenario", str(PAPER), "--autopilot", autopilot, "--connect", f"udpout:127.0.0.1:{port}",
            "--speedup", str(SPEEDUP), "--quiet", *extra]


def wait_until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture
def notify_socket() -> Iterator[tuple[str, Receiver]]:
    # a short path: AF_UNIX addresses are limited to ~107 bytes and pytest's tmp_path can be long
    d = tempfile.mkdtemp(prefix="rl-notify-")
    path = os.path.join(d, "notify.sock")
    rx = Receiver(path)
    yield path, rx
    rx.close()
    os.unlink(path)
    os.rmdir(d)


def test_ready_status_watchdog_stopping_from_the_real_service(
    tmp_path: Path, notify_socket: tuple[str, Receiver]
) -> None:
    path, rx = notify_socket
    port = free_udp_port()
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": str(WATCHDOG_USEC)}
    with ServiceProcess(write_config(tmp_path, port), env) as svc:
        svc.wait_log(" ready: ")  # config loaded, link open; no autopilot yet
        time.sleep(1.2)  # > 2 watchdog ticks without a vehicle
        before = [m for _, m in rx.snapshot()]
        assert not any(m.startswith("READY=1") for m in before), before  # the link is not up yet
        # healthy ticks before READY extend the start timeout (one full watchdog period or more)
        extends = [m for m in before if m.startswith("EXTEND_TIMEOUT_USEC=")]
        assert extends, before
        assert all(int(m.split("=")[1]) >= WATCHDOG_USEC for m in extends)
        assert "WATCHDOG=1" not in before  # systemd only arms the watchdog at READY=1
        assert any(m.startswith("STATUS=waiting_for_vehicle") for m in before), before

        with StubProcess(stub_args(port)) as stub:
            t_ready, ready = rx.wait_for(lambda m: m.startswith("READY=1"), timeout=10)
            assert ready.splitlines()[1].startswith("STATUS="), ready  # the state rides along
            rx.wait_for(lambda m: m.startswith("STATUS=standby"), timeout=10)
            wait_until(lambda: len([t for t in rx.times_of("WATCHDOG=1") if t > t_ready]) >= 4, 5,
                       "4 watchdog pings after READY=1")
            assert svc.proc is not None and svc.proc.poll() is None
            t_term = time.monotonic()
            timing = stop_timed(svc.proc, signal.SIGTERM)  # 2 s, CPU waits apart (tests/timing.py)
            stub_log = stub.log()
    log = svc.log()
    assert timing.code == 0 and timing.own_s < 2.0, (timing, log[-2000:], stub_log[-1000:])

    msgs = rx.snapshot()
    texts = [m for _, m in msgs]
    assert sum(m.startswith("READY=1") for m in texts) == 1  # exactly once
    pings = [t for t, m in msgs if m == "WATCHDOG=1"]
    assert pings and min(pings) >= t_ready  # never before READY=1
    gaps = [b - a for a, b in itertools.pairwise(t for t in pings if t < t_term)]
    assert gaps and max(gaps) < WATCHDOG_USEC / 1e6, gaps  # never a whole period without one
    stopping = [(t, m) for t, m in msgs if m.startswith("STOPPING=1")]
    assert len(stopping) == 1 and stopping[0][0] >= t_term
    assert "SIGTERM" in stopping[0][1], stopping  # STOPPING=1 with a STATUS= saying why
    statuses = [m for m in texts if m.startswith("STATUS=")]
    assert any(s.startswith("STATUS=standby") for s in statuses)
    assert all(m.startswith(("READY=1", "STATUS=", "WATCHDOG=1", "EXTEND_TIMEOUT_USEC=", "STOPPING=1"))
               for m in texts), texts
    assert "Traceback" not in log
