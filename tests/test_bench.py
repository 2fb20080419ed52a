"""`rangeloc-mav bench --quick --json FILE`: a real subprocess (which starts the service as its own
process) writes every figure as a finite number, the goals and the machine. Values are not judged:
they depend on the machine and its load."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from rangeloc_mav.evaluation.bench import GOALS, KEYS

pytestmark = pytest.mark.slow


def test_bench_quick_writes_every_key(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, "-m", "rangeloc_mav.cli", "bench", "--quick", "--json", str(out)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads(out.read_text())
    for key in KEYS:
        value = data[key]
        assert isinstance(value, (int, float)) and not isinstance(value, bool), key
        assert math.isfinite(value), f"{key} = {value}"
    assert set(data["goals"]) == set(GOALS)
    for key, goal in data["goals"].items():
        assert isinstance(goal["met"], bool) and goal["goal"], key
    for key in ("platform", "python", "cpu_count"):
        assert data["machine"][key], key
    assert data["date"]
    assert data["details"]["e2e_samples"] > 0 and data["details"]["e2e_loaded_samples"] > 0
    for key in KEYS:  # the table names every figure
        assert key in proc.stdout, key


def test_bench_without_psutil_says_what_to_install() -> None:
    """A plain `pip install .` (the /opt venv of docs/service.md) has no psutil: bench said so with a
    traceback after a few stages. psutil is hidden from the child (None in sys.modules, as Python
    treats a module that cannot be imported); nothing of the bench runs."""
    code = ("import sys; sys.modules['psutil'] = None; from rangeloc_mav.cli import main; "
            "sys.argv = ['rangeloc-mav', 'bench', '--quick']; sys.exit(main())")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "rangeloc-mav bench: needs psutil, which a plain install leaves out: "
        "pip install 'rangeloc-mav[bench]' (or pip install psutil)"]
