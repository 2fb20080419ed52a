"""The test suite's own helpers can fail: a missing tool fails in CI (tests/tools.py), and the exit
timing (tests/timing.py) counts sleeping against the process but not waiting for a CPU."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from tests.timing import stop_timed
from tests.tools import require_tool


def test_a_missing_tool_is_a_skip_locally_and_a_failure_in_ci(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception):
        require_tool(False, "frobnicator", "apt-get install frobnicator")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI: frobnicator"):
        require_tool(False, "frobnicator", "apt-get install frobnicator")
    require_tool(True, "frobnicator", "-")  # present: nothing happens


def _child(on_term: str) -> subprocess.Popen[bytes]:
    code = ("import signal, sys, time\n"
            f"def on_term(*a):\n    {on_term}\n    sys.exit(0)\n"
            "signal.signal(signal.SIGTERM, on_term)\nprint('up', flush=True)\ntime.sleep(60)\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    assert p.stdout is not None and p.stdout.readline() == b"up\n"
    return p


def test_stop_timed_counts_a_slow_exit_against_the_process() -> None:
    """The defect the 2 s checks exist for: an exit that sleeps (a timer, a join) is not excused."""
    t = stop_timed(_child("time.sleep(0.6)"))
    assert t.code == 0 and t.own_s >= 0.55, t


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or not os.path.exists("/proc/self/schedstat"),
                    reason="needs Linux CPU affinity and schedstat")
def test_stop_timed_does_not_count_waiting_for_a_cpu() -> None:
    """A child whose exit takes 0.3 s of CPU, sharing one CPU with two busy loops: its wall time is
    about 0.9 s, of which about 0.6 s waiting for the CPU; own_s stays near the 0.3 s it needed."""
    cpu = min(os.sched_getaffinity(0))
    spin = (f"import os, time\nos.sched_setaffinity(0, {{{cpu}}})\n"
            "t = time.time() + 20\nwhile time.time() < t: pass\n")
    busy = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(2)]
    try:
        child = _child(f"import os; os.sched_setaffinity(0, {{{cpu}}}); t = time.process_time() + 0.3\n"
                       "    while time.process_time() < t: pass")
        time.sleep(0.3)
        t = stop_timed(child)
    finally:
        for b in busy:
            b.kill()
            b.wait()
    print(t)
    assert t.code == 0 and t.wall_s > 0.5 and t.starved_s > 0.2, t
    assert t.own_s < t.wall_s - 0.2, t
