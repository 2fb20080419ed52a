"""`rangeloc-mav plot` and `rangeloc-mav replay` on trimmed real recordings and on a service-style tlog.

Fixtures: tests/fixtures/replay-* (see replay-README.md): the ArduPilot and PX4 SITL flights'
radio ranges, positions and setpoints, with their truth files.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav import cli
from rangeloc_mav.config import AppConfig, EstimatorConfig, from_mapping
from rangeloc_mav.estimation.model_set import TargetModelSet
from rangeloc_mav.evaluation.replay import ReplayReport, replay_tlog
from rangeloc_mav.evaluation.tlog_plot import plot_tlog, turn_rates
from rangeloc_mav.mavlink import messages as mm
from rangeloc_mav.mavlink.tlog import LINK_AUTOPILOT, LINK_RANGE, LINK_SERVICE, TlogWriter, read_tlog
from rangeloc_mav.pose_history import PoseHistory

FIXTURES = Path(__file__).parent / "fixtures"
FLIGHTS = ("ardupilot-guided", "px4-offboard")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# The recordings' target moves at a constant velocity, and their radio's covariance field is not
# its noise (100 or 1 cm^2 for a 1 m sigma): replay them with a near-CV process noise and the
# configured sigma. With the default q = 0.05 the EKF drifts off on both flights (14 m and
# 100 m final error), which is the estimator's tuning, not the replay.
# The two shared recordings' radio measured the *horizontal* range (the slant ones are
# tests/test_replay_slant.py)
RECORDING_ESTIMATOR = EstimatorConfig(q=0.001, range_geometry="horizontal")
# Measured on these fixtures with RECORDING_ESTIMATOR (commit 4878c42, the hover reopen of the ring
# bank): max error from t = 40 s on 1.4 m (ArduPilot) and 3.7 m (PX4); final 1.3 m and 0.8 m; above
# 95 m in the first 3 s (the ring bank's start). The PX4 flight hovers before it is engaged and the
# reopened bank converges more slowly on this open-loop path (from 25 s: 6.0 m, against 3.1 m before
# the reopen rule), hence 40 s; the closed-loop flights that rule fixed are in the e2e tests.
# Since the ring-bank collapse is re-linearised and the range noise learned (issue 16's work): from
# 40 s 1.5 m (ArduPilot) and 6.7 m (PX4), final 1.4 and 0.3 m. On the PX4 path the bank collapses at
# 12 s onto a cluster 10 m off and q = 0.001 corrects it only slowly (2-5 m from 44 s); over 100
# ring-start runs the same change lifted "< 2 m at 15 s" from 90% to 96-97% and left no run above
# 10 m after 20 s, so the single replay's regression is kept visible here, with its own bound.
# The PX4 flight also holds the range noise's learning to its word (estimation/noise.py (N4')): its
# radio's correlated errors read 0.88 of the configured 1 m, and a noise estimate taken at face value
# there (tried: the upper bound on a low reading over the first 5 s only) left the ring bank on a
# cluster 130 m off from 40 s.
SETTLED_FROM_S = 40.0
SETTLED_BOUND_M = {"ardupilot-guided": 4.0, "px4-offboard": 8.0}
FINAL_BOUND_M = 2.5


def tlog(name: str) -> Path:
    return FIXTURES / f"replay-{name}.tlog"


def truth(name: str) -> Path:
    return FIXTURES / f"replay-{name}-truth.csv"


@pytest.fixture(scope="module")
def reports() -> dict[str, ReplayReport]:
    return {n: replay_tlog(tlog(n), RECORDING_ESTIMATOR, truth=truth(n), use_covariance=False)
            for n in FLIGHTS}


def radio_ranges(path: Path) -> list[tuple[float, float]]:
    """(time s, range m) of every DISTANCE_SENSOR from system 1, component 158, id 7: counted here
    without the code under test."""
    out = []
    for rec in read_tlog(path):
        m = rec.msg
        ids = (m.get_srcSystem(), m.get_srcComponent(), getattr(m, "id", None))
        if m.get_type() == "DISTANCE_SENSOR" and ids == (1, 158, 7):
            out.append((m.time_boot_ms / 1000.0, m.current_distance / 100.0))
    return out


# --- replay on the real recordings ------------------------------------------------------------


@pytest.mark.parametrize("name", FLIGHTS)
def test_replay_converges_against_truth(reports: dict[str, ReplayReport], name: str) -> None:
    tr = reports[name].truth
    assert tr is not None and len(tr.errors_m) >= 590
    early = [e for t, e in zip(tr.times_s, tr.errors_m, strict=True) if t <= 3.0]
    late = [e for t, e in zip(tr.times_s, tr.errors_m, strict=True) if t >= SETTLED_FROM_S]
    assert max(early) > 10.0  # it starts from ranges alone: the bound below is earned
    assert max(late) < SETTLED_BOUND_M[name]
    assert tr.final_error_m < FINAL_BOUND_M
    assert tr.times_s[-1] > 59.0
    # the observer paired with each range is where the truth file says the vehicle was
    assert tr.observer_mismatch_max_m < 0.5


@pytest.mark.parametrize("name", FLIGHTS)
def test_replay_takes_only_the_radios_ranges(reports: dict[str, ReplayReport], name: str) -> None:
    r = reports[name]
    expected = radio_ranges(tlog(name))
    assert len(expected) in (600, 601)
    assert r.range_records == r.ranges_valid == r.ranges_replayed == len(expected)
    assert Counter((s.time_s, s.range_m) for s in r.steps) == Counter(expected)
    assert r.ranges_accepted == len(expected)
    if name == "px4-offboard":  # the vehicle's own downward rangefinder is in the file, and ignored
        assert r.other_distance_sensors > 600
    else:
        assert r.other_distance_sensors == 0


def test_replay_follows_the_service_on_the_covariance_field() -> None:
    # The service's MessageFilter takes DISTANCE_SENSOR.covariance as the noise unless told not to;
    # replay must do the same by default to reproduce its estimates (100 cm^2 -> 0.1 m here).
    default = replay_tlog(tlog("ardupilot-guided"), RECORDING_ESTIMATOR)
    ignored = replay_tlog(tlog("ardupilot-guided"), RECORDING_ESTIMATOR, use_covariance=False)
    assert {s.sigma_m for s in default.steps} == {0.1}
    assert {s.sigma_m for s in ignored.steps} == {1.0}


def test_replay_without_logged_estimates_says_so(reports: dict[str, ReplayReport]) -> None:
    r = reports["px4-offboard"]
    assert r.logged_estimates == 0 and r.max_diff_m is None and r.final_diff_m is None
    assert r.final_estimate is not None


# --- replay on a tlog that carries the service's own estimates --------------------------------


def _service_style_tlog(directory: Path, shift_north_m: float = 0.0) -> tuple[Path, int]:
    """The ArduPilot fixture with an RL_EST record after each radio range, as the service writes
    them: ranges paired with PoseHistory.at(range time), TargetModelSet (as the service), estimate_record
    on link 2.
    Built here independently of replay.py. Returns the path and the number of RL_EST records."""
    tracker = TargetModelSet(RECORDING_ESTIMATOR)
    poses = PoseHistory()
    source = mm.RangeSource(1, 158, 7)
    packer = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    writer = TlogWriter(directory, min_free_bytes=0)
    n = 0
    for rec in read_tlog(tlog("ardupilot-guided")):
        writer.write_message(rec.msg, rec.link_number, rec.time_us)
        msg = rec.msg
        if rec.link_number == LINK_AUTOPILOT and msg.get_type() == "LOCAL_POSITION_NED":
            s = mm.position_from_local_position_ned(msg)
            assert s is not None
            poses.add(s)
        elif rec.link_number == LINK_RANGE and msg.get_type() == "DISTANCE_SENSOR":
            m = mm.range_from_distance_sensor(msg, source, use_covariance=False)
            pos = poses.at(m.time_s)
            assert pos is not None
            est = tracker.process(m, (pos.north, pos.east, pos.down)).estimate  # full NED, as the service
            assert est is not None
            if shift_north_m:
                est = type(est)(est.time_s, (est.position[0] + shift_north_m, est.position[1]), est.velocity,
                                est.covariance, est.healthy, est.converged)
            writer.write(mm.estimate_record(est).pack(packer), LINK_SERVICE, rec.time_us + 1)
            n += 1
    writer.close()
    assert writer.path is not None
    return writer.path, n


@pytest.fixture(scope="module")
def service_tlog(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    return _service_style_tlog(tmp_path_factory.mktemp("svc"))


def test_replay_reproduces_logged_estimates(service_tlog: tuple[Path, int]) -> None:
    path, n = service_tlog
    r = replay_tlog(path, RECORDING_ESTIMATOR, use_covariance=False)
    assert n == 601
    assert r.logged_estimates == r.compared_estimates == n
    assert r.max_diff_m is not None and r.final_diff_m is not None
    assert r.max_diff_m < 1e-3  # float32 in the record: about 1e-5 m at 100 m
    assert r.final_diff_m < 1e-3


def test_replay_measures_a_difference_from_logged_estimates(tmp_path: Path) -> None:
    # Estimates logged 7 m north of what the estimator gives: replay must report 7 m, so a replay
    # that ignored the logged records (or compared them with themselves) fails here.
    path, _ = _service_style_tlog(tmp_path, shift_north_m=7.0)
    r = replay_tlog(path, RECORDING_ESTIMATOR, use_covariance=False)
    assert r.max_diff_m == pytest.approx(7.0, abs=1e-3)
    assert r.final_diff_m == pytest.approx(7.0, abs=1e-3)
    # a different estimator config lands elsewhere, and replay says so
    other = replay_tlog(path, EstimatorConfig(q=0.2), use_covariance=False)
    assert other.max_diff_m is not None and other.max_diff_m > 10.0


# --- a tlog written by the service itself (rangeloc-mav demo, PX4 flavour) ---------------------

SERVICE_TLOG = FIXTURES / "replay-service-px4-demo.tlog"
# what the demo flew with; the stub sent horizontal ranges then
DEMO_CONFIG = {"guidance": {"speed": 20.0, "max_turn_rate": 1.0},
               "estimator": {"range_geometry": "horizontal"}}


def test_replay_reads_the_services_own_records() -> None:
    r = replay_tlog(SERVICE_TLOG, app_config=from_mapping(AppConfig, DEMO_CONFIG))
    assert r.range_records == r.ranges_replayed == 251
    assert r.other_distance_sensors > 200  # the stub's PX4 flavour has the downward rangefinder too
    assert r.logged_estimates == r.compared_estimates == 251  # one RL_EST per range
    assert r.logged_decisions > 150
    # Same ranges, same pairing: a converged estimate lands on the logged one (0.02 m when the
    # fixture was cut; exactly 0.000 m over the whole flight with the estimator it flew).
    assert r.final_diff_m is not None and r.final_diff_m < 1.0


def test_turn_rate_from_logged_decisions_respects_the_limit() -> None:
    r = replay_tlog(SERVICE_TLOG, app_config=from_mapping(AppConfig, DEMO_CONFIG))
    t, rate, source = turn_rates(r)
    assert source == "RL_CMD heading" and len(t) > 150
    assert np.abs(rate).max() <= 1.0 * (1 + 1e-5)  # float32 headings in the record
    assert np.abs(rate).max() > 0.9  # the law did turn at the limit: the check is not vacuous


# --- the commands -----------------------------------------------------------------------------


def _check_pngs(paths: list[Path], directory: Path, stem: str) -> None:
    kinds = ("trajectory", "det_fim", "turn_rate", "residuals")
    assert sorted(p.name for p in paths) == sorted(f"{stem}_{k}.png" for k in kinds)
    for p in paths:
        assert p.parent == directory
        data = p.read_bytes()
        assert data[:8] == PNG_MAGIC
        assert 5_000 < len(data) < 300_000


def test_plot_writes_pngs_for_a_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "figs"
    rc = cli.main(["plot", str(tlog("px4-offboard")), "--out", str(out), "--ignore-covariance",
                   "--set", "estimator.q=0.001", "--max-turn-rate", "0.5",
                   "--truth", str(truth("px4-offboard"))])
    assert rc == 0
    text = capsys.readouterr().out
    assert "no RL_EST records" in text  # a recording of another app: it says what it cannot show
    paths = [Path(line.split(" ", 1)[1]) for line in text.splitlines() if line.startswith("wrote ")]
    _check_pngs(paths, out, "replay-px4-offboard")


def test_plot_uses_logged_estimates(tmp_path: Path) -> None:
    notes: list[str] = []
    paths = plot_tlog(SERVICE_TLOG, tmp_path, app_config=from_mapping(AppConfig, DEMO_CONFIG), notes=notes)
    _check_pngs(paths, tmp_path, SERVICE_TLOG.stem)
    assert not any("RL_EST" in n for n in notes)
    assert not any("limit unknown" in n for n in notes)  # the config gives the turn-rate limit


def test_replay_command_json(capsys: pytest.CaptureFixture[str]) -> None:
    name = "ardupilot-guided"
    rc = cli.main(["replay", str(tlog(name)), "--json", "--ignore-covariance", "--set", "estimator.q=0.001",
                   "--set", "estimator.range_geometry=horizontal", "--truth", str(truth(name))])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["range_records"] == 601 and out["ranges_replayed"] == 601
    assert out["logged_estimates"] == 0 and out["max_diff_m"] is None
    assert out["truth"]["final_error_m"] < FINAL_BOUND_M
    assert math.isfinite(out["final_estimate"]["north"])


def test_replay_command_human_and_errors(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert cli.main(["replay", str(tlog("px4-offboard")), "--ignore-covariance"]) == 0
    text = capsys.readouterr().out
    assert "600 records" in text and "no logged estimates" in text and "other sources" in text
    assert cli.main(["replay", str(tlog("px4-offboard")), "--set", "estimator.qq=1"]) == 2
    assert "estimator.qq" in capsys.readouterr().err
    assert cli.main(["replay", str(tmp_path / "missing.tlog")]) == 2
    assert cli.main(["plot", str(tmp_path / "missing.tlog"), "--out", str(tmp_path)]) == 2
