"""What the service tells people and files: log lines, the config keys behind them, the demo's output.

* stderr log: human-readable lines, the level from `logging.level` (WARNING hides INFO), a bad
  level is a config error naming the key (exit 2, one line);
* `range_source.use_covariance`: false ignores DISTANCE_SENSOR.covariance (service and replay);
* `rangeloc-mav demo --json`: human summary listing the tlog and plots, then one JSON object;
  its tlog's RL_CMD records carry det FIM (non-decreasing), which the plot prefers; the demo
  plots with its service config (turn-rate limit line);
* `rangeloc-mav replay --truth` takes the SITL stub's truth file (CSV and JSON lines), its clock
  mapped onto the tlog's: the interpolated observer matches the truth vehicle.
None of this depends on how well the target is localised (the estimator is another's work).
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from rangeloc_sim.testing import free_udp_port

from rangeloc_mav.config import AppConfig, ConfigError, RangeSourceConfig, from_mapping
from rangeloc_mav.evaluation import demo
from rangeloc_mav.evaluation.replay import load_truth, replay_tlog
from rangeloc_mav.mavlink import messages as mm
from rangeloc_mav.mavlink.tlog import LINK_SERVICE, read_tlog
from tests.test_service_notify import REPO, ServiceProcess, write_config

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(60)]

LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (DEBUG|INFO|WARNING|ERROR|CRITICAL) [\w.]+: .+$")
FIXTURE = REPO / "tests" / "fixtures" / "replay-px4-offboard.tlog"


# --- stderr log ---------------------------------------------------------------------------------


def _run_and_stop(tmp: Path, level: str, wait_for: str, env: dict[str, str] | None = None) -> str:
    port = free_udp_port()
    cfg = write_config(tmp, port, logging={"level": level})
    with ServiceProcess(cfg, env) as svc:
        svc.wait_log(wait_for)
        svc.signal(signal.SIGTERM)
        code, _ = svc.wait(5)
        log = svc.log()
    assert code == 0, log
    return log


def test_info_level_logs_human_readable_lines(tmp_path: Path) -> None:
    log = _run_and_stop(tmp_path, "INFO", " ready: ")
    lines = log.strip().splitlines()
    assert lines and all(LINE.match(ln) for ln in lines), lines
    assert any(" INFO rangeloc_mav.service: ready: udpin:127.0.0.1:" in ln for ln in lines)
    assert any("SIGTERM: stopping" in ln for ln in lines) and any("summary:" in ln for ln in lines)


def test_under_journald_lines_carry_no_timestamp(tmp_path: Path) -> None:
    log = _run_and_stop(tmp_path, "INFO", " ready: ", {"JOURNAL_STREAM": "8:12345"})
    lines = log.strip().splitlines()
    assert lines and all(re.match(r"^(INFO|WARNING|ERROR) [\w.]+: ", ln) for ln in lines), lines


def test_warning_level_suppresses_info_lines(tmp_path: Path) -> None:
    # A notification socket nobody listens on makes one WARNING line: proof that logging works.
    env = {"NOTIFY_SOCKET": str(tmp_path / "nobody.sock")}
    log = _run_and_stop(tmp_path, "WARNING", "systemd notification", env)
    lines = log.strip().splitlines()
    assert any(" WARNING rangeloc_mav.service.systemd: systemd notification" in ln for ln in lines), log
    assert not [ln for ln in lines if " INFO " in ln or " DEBUG " in ln], log


@pytest.mark.parametrize("level", ["LOUD", 3])
def test_a_bad_level_is_a_config_error_naming_the_key(tmp_path: Path, level: Any) -> None:
    cfg = write_config(tmp_path, free_udp_port(), logging={"level": level})
    p = subprocess.run([sys.executable, "-m", "rangeloc_mav.cli", "run", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "logging.level" in lines[0], p.stderr


# --- range_source.use_covariance ----------------------------------------------------------------


def _distance_sensor(covariance: int) -> Any:
    msg = mavlink2.MAVLink_distance_sensor_message(1000, 10, 5000, 1234, mavlink2.MAV_DISTANCE_SENSOR_RADAR,
                                                   7, 0, covariance)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=158)
    msg.pack(mav)
    return mavlink2.MAVLink(None).decode(bytearray(msg.get_msgbuf()))


def test_use_covariance_key_default_type_and_effect_in_the_service() -> None:
    from rangeloc_mav.service.app import Service

    assert RangeSourceConfig().use_covariance is True
    with pytest.raises(ConfigError, match=r"range_source\.use_covariance"):
        from_mapping(AppConfig, {"range_source": {"use_covariance": "no"}})
    msg = _distance_sensor(100)  # 100 cm^2 = 0.1 m sigma, while the radio's noise is 1 m
    sigmas = {}
    for use in (True, False):
        data = {"range_source": {"use_covariance": use}, "logging": {"tlog_dir": None}}
        cfg = from_mapping(AppConfig, data)
        ev = Service(cfg, install_signals=False).filter.classify(msg)
        assert isinstance(ev, mm.RangeEvent), ev
        sigmas[use] = ev.measurement.sigma_m
    assert sigmas[True] == pytest.approx(0.1)
    assert sigmas[False] is None  # the estimator then uses estimator.sigma_r


def test_replay_follows_the_configs_use_covariance() -> None:
    def used(use: bool) -> set[float]:
        data = {"range_source": {"use_covariance": use}, "estimator": {"sigma_r": 1.5}}
        cfg = from_mapping(AppConfig, data)
        return {round(s.sigma_m, 6) for s in replay_tlog(FIXTURE, app_config=cfg).steps}

    assert used(False) == {1.5}
    assert used(True) != {1.5}  # the recording's own (garbage) covariance


# --- the demo, its tlog, plots and truth --------------------------------------------------------


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("demo")
    t0 = time.monotonic()
    p = subprocess.run(
        [sys.executable, "-m", "rangeloc_mav.cli", "demo", "--duration", "12", "--speedup", "8",
         "--port", str(free_udp_port()), "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=90, cwd=out)
    return {"proc": p, "out": out, "wall_s": time.monotonic() - t0}


def test_demo_prints_a_summary_then_one_json_object(demo_run: dict[str, Any]) -> None:
    p = demo_run["proc"]
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    lines = p.stdout.strip().splitlines()
    result = json.loads(lines[-1])
    keys = {"tlog", "final_error_m", "setpoints_sent", "ranges_accepted", "ranges_rejected",
            "max_abs_turn_rate_rad_s", "state"}
    assert keys <= set(result), sorted(result)
    assert Path(result["tlog"]).is_file() and result["setpoints_sent"] > 0 and result["ranges_accepted"] > 0
    assert isinstance(result["ranges_rejected"], int) and isinstance(result["state"], str)
    assert result["max_abs_turn_rate_rad_s"] > 0
    # an estimate exists after 12 s of flight, and its error is a number (None would mean no estimate)
    assert result["final_error_m"] is not None and math.isfinite(result["final_error_m"]), result
    human = "\n".join(lines[:-1])
    assert "rangeloc-mav demo:" in human and "final state" in human
    assert f"tlog               {result['tlog']}" in human
    assert len(result["plots"]) == 4 and all(Path(f).is_file() for f in result["plots"])
    assert all(f in human for f in result["plots"])


def test_demo_tlog_rl_cmd_records_carry_det_fim_and_the_plot_prefers_it(demo_run: dict[str, Any]) -> None:
    from rangeloc_mav.evaluation import tlog_plot

    tlog = json.loads(demo_run["proc"].stdout.strip().splitlines()[-1])["tlog"]
    decisions = [d for r in read_tlog(tlog) if r.link_number == LINK_SERVICE
                 and (d := mm.decode_decision_record(r.msg)) is not None]
    assert len(decisions) > 20
    dets = [d.det_fim for d in decisions]
    assert all(math.isfinite(x) and x > 0 for x in dets[1:]), dets[:5]
    # cumulative: never decreases (float32 in the record, so a relative slack)
    assert all(b >= a * (1 - 1e-5) for a, b in itertools.pairwise(dets[1:]))
    report = replay_tlog(tlog)
    _, series, source = tlog_plot.det_fim_series(report, tlog_plot._track(report))
    assert source.startswith("logged") and len(series) == len([x for x in dets if math.isfinite(x)])


def test_demo_plots_with_its_service_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from rangeloc_mav.evaluation import tlog_plot

    seen: dict[str, Any] = {}

    def fake_plot_tlog(path: Any, out: Any, **kw: Any) -> list[Path]:
        seen.update(kw)
        return []

    monkeypatch.setattr(tlog_plot, "plot_tlog", fake_plot_tlog)
    cfg = tmp_path / "service.yaml"
    cfg.write_text("guidance:\n  max_turn_rate: 0.7\n")
    truth = tmp_path / "truth.csv"
    truth.write_text("t,north,east,target_north,target_east\n0,0,0,1,1\n")
    demo._plots(str(FIXTURE), tmp_path, cfg, truth)
    assert seen["app_config"].guidance.max_turn_rate == 0.7  # the limit line of the turn-rate plot
    assert seen["truth"] == truth


def test_replay_truth_takes_the_stubs_truth_file_on_the_tlogs_clock(
    demo_run: dict[str, Any], tmp_path: Path
) -> None:
    out: Path = demo_run["out"]
    result = json.loads(demo_run["proc"].stdout.strip().splitlines()[-1])
    tlog, truth_csv = result["tlog"], out / "truth.csv"
    # the same rows as JSON lines (the stub writes those for --truth FILE.jsonl)
    truth_jsonl = tmp_path / "truth.jsonl"
    with truth_csv.open() as f, truth_jsonl.open("w") as g:
        for row in csv.DictReader(f):
            g.write(json.dumps({k: (v if k == "mode" else float(v)) for k, v in row.items()}) + "\n")
    a, b = load_truth(truth_csv), load_truth(truth_jsonl)
    assert a == b and a[0].boot_clock and len(a) > 100
    for truth in (truth_csv, truth_jsonl):
        p = subprocess.run([sys.executable, "-m", "rangeloc_mav.cli", "replay", tlog, "--truth", str(truth),
                            "--config", str(out / "service.yaml"), "--json"],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        tr = json.loads(p.stdout.strip().splitlines()[-1])["truth"]
        assert tr is not None and tr["samples"] > 50, tr
        # the time alignment: the observer interpolated from the tlog at each range's time_boot_ms
        # lies on the stub's true vehicle track (a 1 s offset would be ~8 m at the demo's speed)
        assert tr["observer_mismatch_max_m"] < 1.0, tr


def test_vehicle_text_cannot_flood_the_log(caplog: pytest.LogCaptureFixture) -> None:
    """Found by fuzzing (2026-12-25): every STATUSTEXT and COMMAND_ACK was a log line, so 17,150
    STATUSTEXT in 4 s made 17,162 lines. The service's handler now lets 20 a second of vehicle time
    through, counts the rest (`vehicle_lines_suppressed` in the summary) and says how many it left out
    with the next line it lets through."""
    import logging

    from rangeloc_mav.config import AppConfig, from_mapping
    from rangeloc_mav.mavlink.codec import MavCodec
    from rangeloc_mav.service.app import Service

    # time_scale != 1: the service clock follows the autopilot's time_boot_ms (on a vehicle it is
    # the monotonic clock), so the 3 s below are 3 s whatever this machine's speed
    cfg = from_mapping(AppConfig, {"logging": {"tlog_dir": None}, "link": {"url": "udpin:127.0.0.1:9"},
                                   "time_scale": 2.0})
    svc = Service(cfg, install_signals=False)
    ap, codec = mavlink2.MAVLink(None, 1, 1), MavCodec(1, 191)
    with caplog.at_level(logging.INFO, logger="rangeloc_mav.service"):
        for k in range(3000):  # 1,000 a second for 3 s of vehicle time, stamped by an ATTITUDE each
            for frame in (mavlink2.MAVLink_attitude_message(k, 0.0, 0.0, 0.0, 0, 0, 0),
                          mavlink2.MAVLink_statustext_message(6, f"line {k}".encode())):
                for msg in codec.decode(bytes(frame.pack(ap))):
                    svc._on_message(msg, None)  # type: ignore[arg-type]
    said = [r.getMessage() for r in caplog.records if r.getMessage().startswith("vehicle: line")]
    assert 40 <= len(said) <= 80, len(said)  # 20 a second
    assert svc.summary()["vehicle_lines_suppressed"] == 3000 - len(said)
    assert any("left out before this one" in line for line in said)
    assert said[0] == "vehicle: line 0"
