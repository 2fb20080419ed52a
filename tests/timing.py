"""Wall-clock promises judged without blaming the machine (helpers, no tests here).

A promise such as "exits within 2 s of SIGTERM" or "loses at most the last second" is about what the
process does: the time it spends running, or sleeping on a timer, a join, an fsync. On a busy shared
machine it also spends time runnable but waiting for a CPU, and that is not the process's doing. Linux
counts that wait per thread (/proc/PID/task/TID/schedstat, second field: run-queue delay in ns), so a
test can subtract it: `wall - starved` is the time the process would have taken on an idle machine
(to within what the threads that ended early waited after their last sample). A defect (a sleep, a
timeout, a hang) is still counted in full: sleeping is not waiting for a CPU.

Where schedstat is not readable (not Linux, or no CONFIG_SCHED_INFO) `starved` is 0: the plain wall
time, as before.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["ExitTiming", "RunDelay", "stop_timed"]


class RunDelay:
    """The run-queue delay of every thread of `pid`, accumulated from the first sample on.

    Each `sample()` reads every thread's counter; a thread that ends keeps what it had at its last
    sample. `seconds` is the sum over threads of (last - first)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self._first: dict[str, int] = {}
        self._last: dict[str, int] = {}
        self.sample()

    def sample(self) -> None:
        task = Path(f"/proc/{self.pid}/task")
        try:
            tids = os.listdir(task)
        except OSError:
            return
        for tid in tids:
            try:
                delay = int((task / tid / "schedstat").read_text().split()[1])
            except (OSError, IndexError, ValueError):
                continue
            self._first.setdefault(tid, delay)
            self._last[tid] = delay

    @property
    def seconds(self) -> float:
        return sum(self._last[t] - self._first[t] for t in self._last) / 1e9


@dataclass(frozen=True)
class ExitTiming:
    code: int | None  # None: still running at the timeout (then killed)
    wall_s: float  # signal sent -> process exited
    starved_s: float  # of that, waiting for a CPU (run-queue delay of its threads)

    @property
    def own_s(self) -> float:
        """The exit time the process itself is answerable for."""
        return self.wall_s - self.starved_s

    def __str__(self) -> str:
        return f"exit {self.code} after {self.wall_s:.3f} s ({self.starved_s:.3f} s waiting for a CPU)"


def _exited(pid: int) -> bool:
    """Has pid exited? Without reaping it, so that its /proc entry (a zombie) is still readable."""
    try:
        return os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:
        return True


def stop_timed(proc: subprocess.Popen[Any], sig: int = signal.SIGTERM, timeout: float = 30.0) -> ExitTiming:
    """Send `sig`, wait for the exit (SIGKILL after `timeout`), and time it, CPU starvation apart.

    The timeout is generous on purpose: the promise is judged on `own_s`, and a busy machine must not
    turn a slow clean exit into a SIGKILL."""
    if proc.poll() is not None:
        return ExitTiming(proc.returncode, 0.0, 0.0)
    delay = RunDelay(proc.pid)
    t0 = time.monotonic()
    proc.send_signal(sig)
    code: int | None = None
    while True:
        delay.sample()
        if _exited(proc.pid):
            wall = time.monotonic() - t0
            delay.sample()  # the zombie's main thread: its counter up to the exit
            code = proc.wait()
            break
        if time.monotonic() - t0 > timeout:
            wall = time.monotonic() - t0
            proc.kill()
            proc.wait()
            break
        time.sleep(0.005)
    return ExitTiming(code, wall, min(delay.seconds, wall))


def recording_stop_process(into: list[ExitTiming], timeout: float = 30.0, sig: int = signal.SIGTERM) -> Any:
    """A drop-in for rangeloc_sim.testing.stop_process (as demo.fly calls it) that times each stop with
    stop_timed, appends the ExitTiming to `into` and returns `own_s` (so a flight's `service_exit_s`
    is the exit time starvation apart). Its own generous timeout replaces the caller's."""

    def stop(proc: subprocess.Popen[Any], _timeout: float = 5.0, sig_: int = sig) -> float:
        t = stop_timed(proc, sig_, timeout)
        into.append(t)
        return t.own_s

    return stop
