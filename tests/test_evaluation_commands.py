"""`rangeloc-mav simulate` and `compare`: JSON keys, PNGs, one-line config errors with exit 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rangeloc_mav import cli

PAPER = str(Path(__file__).resolve().parents[1] / "config" / "scenarios" / "paper.yaml")

REQUIRED = ("scenario", "strategy", "runs", "time_s", "rmse_m", "error_m", "pcrlb_m", "det_fim",
            "max_abs_turn_rate_rad_s", "min_range_m", "final_rmse_m")


def test_simulate_json_has_every_key(tmp_path: Path, capsys) -> None:
    out = tmp_path / "sim.json"
    rc = cli.main(["simulate", "--scenario", PAPER, "--runs", "3", "--seed", "2", "--json", str(out),
                   "--quiet"])
    assert rc == 0
    data = json.loads(out.read_text())
    for key in REQUIRED:
        assert key in data, key
    n = len(data["time_s"])
    assert n == 201 and data["time_s"][-1] == pytest.approx(20.0)
    assert data["scenario"] == "paper" and data["strategy"] == "analytic" and data["runs"] == 3
    assert len(data["error_m"]) == 3 and all(len(e) == n for e in data["error_m"])
    assert len(data["rmse_m"]) == len(data["pcrlb_m"]) == len(data["det_fim"]) == n
    assert data["final_rmse_m"] == pytest.approx(data["rmse_m"][-1])
    assert 0 < data["max_abs_turn_rate_rad_s"] <= 1.0 + 1e-9
    assert "RMSE" in capsys.readouterr().out


def test_simulate_plots_write_pngs(tmp_path: Path) -> None:
    rc = cli.main(["simulate", "--scenario", PAPER, "--runs", "1", "--plots", str(tmp_path), "--quiet"])
    assert rc == 0
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    kinds = ("trajectories", "det_fim", "turn_rate", "rmse")
    assert names == sorted(f"paper_analytic_{k}.png" for k in kinds)
    for p in tmp_path.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert 5_000 < p.stat().st_size < 150_000


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--set", "estimator.qq=1"], "estimator.qq"),
        (["--set", "guidance.speed=-1"], "guidance.speed"),
        (["--strategy", "nope"], "--strategy nope"),
        (["--runs", "0"], "--runs"),
    ],
)
def test_simulate_config_errors_one_line_exit_2(argv: list[str], needle: str, capsys) -> None:
    rc = cli.main(["simulate", "--scenario", PAPER, "--quiet", *argv])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err


def test_bad_scenario_file_names_the_key(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("duration: 10\ntarget: {sped: 3}\n")
    assert cli.main(["simulate", "--scenario", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "target.sped" in err and "\n" not in err


def test_compare_table_and_goal_lines(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cmp.json"
    rc = cli.main(["compare", "--scenario", PAPER, "--runs", "2", "--strategies", "analytic,straight",
                   "--checkpoints", "2,5,10,20,30", "--json", str(out), "--plots", str(tmp_path / "fig"),
                   "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "| analytic" in text and "| straight" in text and "RMSE 30s" in text
    assert "analytic RMSE at 10 s / PCRLB = " in text and "(goal <= 1.25)" in text
    assert "per 100 runs (goal <= 10 s)" in text
    data = json.loads(out.read_text())
    assert set(data["strategies"]) == {"analytic", "straight"}
    assert (tmp_path / "fig" / "paper_rmse.png").exists()
    assert (tmp_path / "fig" / "paper_straight_trajectories.png").exists()


def test_compare_rejects_unknown_strategy(capsys) -> None:
    assert cli.main(["compare", "--scenario", PAPER, "--strategies", "analytic,warp"]) == 2
    assert "warp" in capsys.readouterr().err


def test_console_script_simulate(tmp_path: Path) -> None:
    """The installed entry point, as a user runs it (one short run)."""
    out = tmp_path / "s.json"
    proc = subprocess.run(
        [sys.executable, "-m", "rangeloc_mav.cli", "simulate", "--scenario", PAPER, "--runs", "2",
         "--json", str(out)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert set(REQUIRED) <= set(json.loads(out.read_text()))
    assert "analytic: 2 runs in" in proc.stderr  # the progress line (not a terminal here)
