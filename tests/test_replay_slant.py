"""`rangeloc-mav replay` on the slant-range recordings: the truth files' tb/vd layout, the boot-clock
alignment, the JSON per-estimate arrays, and the 3-D estimator's acceptance (issue 15).

Fixtures: tests/fixtures/replay-{ardupilot,px4}-slant* (see replay-README.md): flights at 15 m
altitude whose radio measures the slant range to a target on the ground; their truth files carry
tb (the row's vehicle boot time) and vd (the vehicle's down position). In the PX4 flight the radio
ranges from power-on, 14 s before the truth's t = 0: only tb aligns it.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from rangeloc_mav import cli
from rangeloc_mav.config import AppConfig, EstimatorConfig
from rangeloc_mav.estimation.estimate import Estimate
from rangeloc_mav.evaluation.replay import (
    ReplayReport,
    ReplayStep,
    TruthSample,
    compare_truth,
    load_truth,
    replay_tlog,
)

FIXTURES = Path(__file__).parent / "fixtures"
SLANT = ("ardupilot-slant", "px4-slant")
# issue 15's acceptance: from t = 30 s on the truth's own axis, every replayed estimate within 2 m
ACCEPT_FROM_S = 30.0
ACCEPT_BOUND_M = 2.0
RECORDING_Q = 0.001  # m^2/s^3: the recordings' target drives at a constant velocity


def tlog(name: str) -> Path:
    return FIXTURES / f"replay-{name}.tlog"


def truth(name: str) -> Path:
    return FIXTURES / f"replay-{name}-truth.csv"


@pytest.fixture(scope="module")
def reports() -> dict[str, ReplayReport]:
    # as `rangeloc-mav replay FILE --truth CSV --set estimator.q=0.001` runs it: the default config
    # (target altitude 0; the DISTANCE_SENSOR covariance 255 means unknown, so sigma_r) with the q of
    # a constant-velocity ground vehicle, as for the older recordings (tests/test_tlog_tools.py).
    # With the default q = 0.05 (a manoeuvring target) the worst estimates from 30 s are 2.9 m
    # (ArduPilot) and 2.3 m (PX4): the filter forgets too fast for a 2 m/s constant-velocity target.
    return {n: replay_tlog(tlog(n), EstimatorConfig(q=RECORDING_Q), truth=truth(n)) for n in SLANT}


# --- the truth loader (pure) ------------------------------------------------------------------


def test_truth_loader_reads_the_old_layout(tmp_path: Path) -> None:
    p = tmp_path / "old.csv"
    p.write_text("t,vn,ve,tn,te,mode\n0.1,1,2,41,32,4\n0.0,0.5,1.5,40,30,4\n")
    rows = load_truth(p)
    assert [r.t for r in rows] == [0.0, 0.1]  # sorted by t
    assert rows[0] == TruthSample(0.0, (0.5, 1.5), (40.0, 30.0), 4)
    assert all(r.boot_time is None and r.vehicle_down is None and not r.boot_clock for r in rows)
    old = load_truth(FIXTURES / "replay-ardupilot-guided-truth.csv")
    assert len(old) == 601 and old[0].t == 0.0
    assert all(r.boot_time is None and r.vehicle_down is None for r in old)


def test_truth_loader_reads_tb_and_vd(tmp_path: Path) -> None:
    p = tmp_path / "new.csv"
    p.write_text("t,vn,ve,tn,te,mode,tb,vd\n0.0,0,0,40,30,4,52.231,-13.08\n0.1,0,0,40.1,30.2,4,52.331,-13.28\n")
    rows = load_truth(p)
    assert rows[1] == TruthSample(0.1, (0.0, 0.0), (40.1, 30.2), 4, boot_time=52.331, vehicle_down=-13.28)
    for name, n, offset in (("ardupilot-slant", 601, 52.231), ("px4-slant", 501, 19.284)):
        rows = load_truth(truth(name))
        assert len(rows) == n
        tb = np.array([r.boot_time for r in rows])
        t = np.array([r.t for r in rows])
        assert np.all(np.diff(tb) > 0) and np.allclose(tb - t, offset, atol=1e-6)
        vd = np.array([r.vehicle_down for r in rows])
        assert vd.min() > -16.0 and vd.max() < -8.0  # airborne, about 15 m up


@pytest.mark.parametrize(("text", "says"), [
    ("t,tn,te,tb\n0,1,1,\n", ":2: not a number"),  # a tb column with an empty cell
    ("t,tn,te,vd\n0,1,1,x\n", ":2: not a number"),
    ("t,tn,te,tb\n0,1,1,5\n1,1,1,4\n", "tb does not increase"),
])
def test_truth_loader_names_bad_tb_vd(tmp_path: Path, text: str, says: str) -> None:
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ValueError, match=says):
        load_truth(p)


def _step(t: float, est: tuple[float, float] | None, observer: tuple[float, float, float]) -> ReplayStep:
    e = None if est is None else Estimate(t, est, (0.0, 0.0), np.eye(4))
    return ReplayStep(t, 50.0, 1.0, observer[:2], True, e, None, observer_down=observer[2])


def test_compare_truth_aligns_by_tb_and_compares_down_only_with_vd() -> None:
    # truth t = boot - 100; the target at (t, 0), the vehicle at (0, 0, -15); the first range
    # (boot 95) is before the truth: the old alignment (t since the first range) would be 5 s off
    rows = [TruthSample(float(k), (0.0, 0.0), (float(k), 0.0), 4, boot_time=100.0 + k, vehicle_down=-15.0)
            for k in range(11)]
    steps = [_step(95.0, (0.0, 0.0), (0.0, 0.0, -15.0))]
    steps += [_step(100.0 + k + 0.5, (k + 0.5 + 3.0, 4.0), (0.0, 0.0, -13.0)) for k in range(10)]
    steps.append(_step(120.0, (0.0, 0.0), (0.0, 0.0, -15.0)))  # after the truth: skipped
    tr = compare_truth(steps, 95.0, rows)
    assert tr.truth_times_s == tr.times_s == [k + 0.5 for k in range(10)]
    assert tr.errors_m == pytest.approx([5.0] * 10)  # horizontal: the observer's down plays no part
    assert tr.observer_mismatch_max_m == pytest.approx(2.0)  # 3-D: vd -15 vs the observer's -13
    no_vd = [dataclasses.replace(r, vehicle_down=None) for r in rows]
    assert compare_truth(steps, 95.0, no_vd).observer_mismatch_max_m == 0.0  # horizontal only
    # without tb the same rows' t counts from the first range (boot 95): each step lands 5 s later
    old = compare_truth(steps, 95.0, [dataclasses.replace(r, boot_time=None) for r in rows])
    assert old.truth_times_s == old.times_s == pytest.approx([0.0, 5.5, 6.5, 7.5, 8.5, 9.5])
    assert old.errors_m[1] == pytest.approx(math.hypot(3.5 - 5.5, 4.0))


# --- the recordings ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", SLANT)
def test_slant_truth_is_aligned_by_the_boot_clock(reports: dict[str, ReplayReport], name: str) -> None:
    r = reports[name]
    tr = r.truth
    assert tr is not None and r.first_range_time_s is not None
    # the interpolated observer (3-D) is where the truth says the vehicle was: the clocks agree
    assert tr.observer_mismatch_max_m < 0.5
    rows = load_truth(truth(name))
    assert tr.truth_times_s[0] == pytest.approx(rows[0].t, abs=0.2)
    assert tr.truth_times_s[-1] == pytest.approx(rows[-1].t, abs=0.2)
    # every step with a position and an estimate inside the truth's tb span is compared
    tb0, tb1 = rows[0].boot_time, rows[-1].boot_time
    assert tb0 is not None and tb1 is not None
    inside = [s for s in r.steps if s.estimate is not None and tb0 <= s.time_s <= tb1]
    assert len(tr.errors_m) == len(inside) >= 500
    if name == "px4-slant":
        # ranges began 14 s before the truth's t = 0: aligned by the first range instead, the
        # observer would be compared with where the vehicle was 14 s later
        assert tb0 - rows[0].t > r.first_range_time_s + 10.0
        no_tb = [dataclasses.replace(x, boot_time=None) for x in rows]
        assert compare_truth(r.steps, r.first_range_time_s, no_tb).observer_mismatch_max_m > 5.0


@pytest.mark.parametrize("name", SLANT)
def test_slant_replay_within_2_m_from_30_s(reports: dict[str, ReplayReport], name: str) -> None:
    assert AppConfig().estimator.target_altitude == 0.0  # the target on the ground, from config alone
    tr = reports[name].truth
    assert tr is not None and tr.truth_times_s[-1] > 59.0
    late = [(e, t) for t, e in zip(tr.truth_times_s, tr.errors_m, strict=True) if t >= ACCEPT_FROM_S]
    assert len(late) >= 240  # 30 s of ranges at 8-10 Hz
    worst, at = max(late)
    over = sum(1 for e, _ in late if e > ACCEPT_BOUND_M)
    assert worst <= ACCEPT_BOUND_M, (
        f"{name}: max error from t={ACCEPT_FROM_S:.0f} s {worst:.2f} m at t={at:.2f} s "
        f"({over}/{len(late)} estimates above {ACCEPT_BOUND_M} m); final {tr.final_error_m:.2f} m")


@pytest.mark.parametrize(("name", "extra"), [
    ("px4-slant", []),
    ("ardupilot-guided", ["--ignore-covariance", "--set", "estimator.q=0.001"]),  # the old layout
])
def test_replay_json_has_per_estimate_truth_arrays(capsys: pytest.CaptureFixture[str], name: str,
                                                   extra: list[str]) -> None:
    assert cli.main(["replay", str(tlog(name)), "--json", "--truth", str(truth(name)), *extra]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["truth"]
    times, errors = out["time_s"], out["error_m"]
    assert len(times) == len(errors) == out["samples"] >= 500
    assert all(isinstance(x, float) and math.isfinite(x) for x in times + errors)
    assert all(b >= a for a, b in itertools.pairwise(times))
    assert errors[-1] == out["final_error_m"]
    rows = load_truth(truth(name))  # on the truth file's own t axis
    assert rows[0].t - 0.2 <= times[0] and times[-1] <= rows[-1].t
