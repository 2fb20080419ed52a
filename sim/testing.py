"""Helpers for tests that fly against the stub as a real process (ours and the app's e2e tests)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nobody is bound to right now.

    Under pytest-xdist (PYTEST_XDIST_WORKER gwK of PYTEST_XDIST_WORKER_COUNT N) only ports with
    port % N == K: two workers that each pick a port between their checks and their binds never
    pick the same one."""
    worker, count = os.environ.get("PYTEST_XDIST_WORKER", ""), os.environ.get("PYTEST_XDIST_WORKER_COUNT", "")
    residue, modulus = (int(worker[2:]), int(count)) if worker[2:].isdigit() and count.isdigit() else (0, 1)
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port % modulus == residue:
            return port


def stop_process(proc: subprocess.Popen[Any], timeout: float = 5.0, sig: int = signal.SIGTERM) -> float:
    """Send `sig` (SIGTERM: a clean stop), wait up to timeout, then SIGKILL; returns the seconds to exit."""
    if proc.poll() is not None:
        return 0.0
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return time.monotonic() - t0


class StubProcess:
    """`python -m rangeloc_sim.stub ARGS` in a subprocess; started on enter, always ended on exit.

    Waits for the start line, so the sockets are open when the block starts.
    """

    def __init__(self, args: Sequence[str], start_timeout: float = 10.0) -> None:
        self.args = [sys.executable, "-m", "rangeloc_sim.stub", *args]
        self.start_timeout = start_timeout
        self.proc: subprocess.Popen[str] | None = None
        self.start_line = ""

    def __enter__(self) -> StubProcess:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        root = Path(__file__).resolve().parents[1]
        # stderr to a file: a pipe nobody reads would block a chatty stub
        self.stderr = tempfile.TemporaryFile("w+")
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=self.stderr, text=True,
                                     env=env, cwd=root)
        assert self.proc.stdout is not None
        deadline = time.monotonic() + self.start_timeout
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if line.startswith("rangeloc-sim:"):
                self.start_line = line.strip()
                return self
            if not line and self.proc.poll() is not None:
                break
        self.stop()
        raise RuntimeError(f"the stub did not start: {self.log().strip()}")

    def log(self) -> str:
        """What the stub wrote to stderr so far."""
        self.stderr.flush()
        self.stderr.seek(0)
        return self.stderr.read()

    def stop(self, timeout: float = 5.0) -> float:
        """SIGTERM, wait; returns the seconds it took to exit (kills it if it does not)."""
        return 0.0 if self.proc is None else stop_process(self.proc, timeout)

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
