"""A target manoeuvre raises a constant-velocity filter's NIS legitimately: widen, do not restart.

faults-demo, band, seed 1, run 0 (before the fix): the target turns at 50 s (heading 1.0 -> 2.5 rad,
2 -> 3 m/s); the filter, converged since ~20 s, falls 10-11 m behind and the mean NIS of its last 20
ranges reaches 3.0 at 54.4 s. The consistency monitor restarted it from a ring (error 11 -> 40-58 m);
the outlier burst at 60 s then hit the ring bank (a run of rejections: restart again at 61.9 s), the
bank collapsed onto a phantom 28 m off (sigma 3 m) and the run ended 26.5 m off, with 4 restarts.
Now an established filter (converged for `widen_min_track` s when its NIS window began) is widened
instead; the burst is then handled by the inflation and its shadow, and the run is 1.9 m off at 66 s.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
from rangeloc_sim.scenario import load_scenario

from rangeloc_mav.config import EstimatorConfig, InitConfig
from rangeloc_mav.estimation import TargetTracker
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.evaluation.closed_loop import run_closed_loop, run_seed

SCENARIO = Path(__file__).resolve().parents[1] / "config" / "scenarios" / "faults-demo.yaml"


def test_faults_demo_seed1_run0_keeps_its_track_through_the_manoeuvre_and_the_burst() -> None:
    sc = dataclasses.replace(load_scenario(SCENARIO), duration=66.0)
    rec = run_closed_loop(sc, "band", run_seed(1, 0))
    err = rec.error_m
    sigma = np.sqrt(rec.covariance[:, 0, 0] + rec.covariance[:, 1, 1])
    after = (rec.time_s >= 54.0) & (rec.time_s <= 60.0) & np.isfinite(sigma)
    print(f"error at 66 s {err[-1]:.2f} m; max sigma 54-60 s {np.max(sigma[after]):.1f} m; "
          f"restarts {rec.reinitialisations}")
    assert np.max(sigma[after]) < 15.0, "the track was thrown away (ring bank) after the manoeuvre"
    # 5.6 m since the range noise is learned (it was 1.9 m): a single run. Over its 100 runs (seed 1)
    # the end RMSE went from 1.12 to 0.88 m and no run ends above 5 m; the mechanism this test is
    # about (widen, not restart) is the two other asserts
    assert np.max(err[rec.time_s >= 64.0]) < 7.0
    assert rec.reinitialisations <= 2  # one widening (manoeuvre), one inflation (burst)


def _circle(t: float) -> tuple[float, float]:
    return (40.0 * math.cos(0.25 * t), 40.0 * math.sin(0.25 * t))


def _target(t: float) -> tuple[float, float]:
    """1 m/s north, then from 12 s 1.5 m/s east (a 1.8 m/s velocity change: the NIS rises, under
    the gate, and the monitor fires at 15.7 s)."""
    if t <= 12.0:
        return (t, 0.0)
    return (12.0, 1.5 * (t - 12.0))


def _run(cfg: EstimatorConfig, until: float) -> TargetTracker:
    """Ranges with the configured noise (a radio has some: exact ones would teach the learned range
    noise, estimation/noise.py, a quarter of it, and the monitor's NIS would not be the one meant)."""
    tr = TargetTracker(cfg)
    noise = np.random.default_rng(4).normal(0.0, cfg.sigma_r, round(until / 0.1) + 1)
    for k in range(round(until / 0.1) + 1):
        t = 0.1 * k
        c, p = _circle(t), _target(t)
        tr.process(RangeMeasurement(t, math.hypot(p[0] - c[0], p[1] - c[1]) + noise[k]), (*c, 0.0))
        if k == round(11.9 / 0.1):
            assert tr.estimate().converged and tr.reinitialisations == 0
    return tr


def test_monitor_widens_an_established_filter_after_a_manoeuvre() -> None:
    """Ranges with 0.3 m noise, a filter converged for 12 s, then the target turns: the monitor fires and the
    tracker widens the single EKF (mode stays 'ekf'), which then follows the new velocity."""
    init = InitConfig(mode="prior", position=(0.0, 0.0), velocity=(1.0, 0.0), position_sigma=1.0,
                      velocity_sigma=1.0)
    cfg = EstimatorConfig(init=init, q=1e-4, sigma_r=0.3, batch_window=0.0)
    tr = _run(cfg, 30.0)
    assert tr.last_reinit_reason is not None
    assert tr.last_reinit_reason.endswith("(covariance widened)"), tr.last_reinit_reason
    assert tr.mode == "ekf"
    est, p = tr.estimate(), _target(30.0)
    assert math.hypot(est.position[0] - p[0], est.position[1] - p[1]) < 0.5
    # the same with recovery 'restart': the monitor restarts from a ring as before
    tr = _run(dataclasses.replace(cfg, rejection_recovery="restart"), 16.5)
    assert tr.reinitialisations >= 1 and tr.last_reinit_reason.startswith("inconsistent")
    assert not tr.last_reinit_reason.endswith("(covariance widened)")


def test_a_short_lived_collapse_onto_a_phantom_is_restarted_not_widened() -> None:
    """slow-observer-crossing, band, seed 0, run 86: the ring bank collapses at ~51 s onto a phantom
    20 m off with a sigma of 1.5 m; the monitor fires at 58.3 s, 5.4 s after it converged. Widening
    it (with the 5 s of `inflate_min_track`) left it 19.9 m off at 60 s; restarted (it had not been
    converged for `widen_min_track`), 1.7 m."""
    crossing = SCENARIO.with_name("slow-observer-crossing.yaml")
    rec = run_closed_loop(load_scenario(crossing), "band", run_seed(0, 86))
    print(f"run 86: error at 60 s {rec.error_m[-1]:.2f} m")
    assert rec.error_m[-1] < 10.0
