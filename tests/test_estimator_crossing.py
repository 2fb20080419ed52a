"""The start that goes confidently wrong: slow-observer-crossing, band, the runs that diverged.

A 2.4-sigma prior draw (run 37: 36 m off) makes the batch start's Gauss-Newton MAP settle on a wrong
mode of the range-only posterior (the target closing radially from the wrong side); its covariance,
the local curvature, says 7-9 m while the error is 75-90 m, and the sigma collapses to ~1.3 m as the
observer closes on the phantom. The filter still accepts most ranges (NIS 2-16, under the 15.1 gate)
for seconds. The consistency monitor (mean NIS of the last 20 accepted ranges above 3) restarts it
from a ring; a run of rejections from a filter that never converged restarts instead of inflating
(run 65). Before the fix: 84 m (run 37) and 56 m (run 65) off at 15 s with a sigma of 2-5 m.

That was a single EKF started from the prior. A 15 m prior 80 m out now starts a prior bank
(initiator.prior_arc): the same runs are 2-4 m off at 10 s and never restarted. The monitor's tests
below fly the single-EKF start (what a narrower prior gets) to pin the monitor itself.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from rangeloc_sim.scenario import load_scenario

from rangeloc_mav.config import EstimatorConfig, InitConfig
from rangeloc_mav.estimation import TargetTracker
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.evaluation.closed_loop import run_closed_loop, run_seed

SCENARIO = Path(__file__).resolve().parents[1] / "config" / "scenarios" / "slow-observer-crossing.yaml"


@pytest.mark.parametrize("strategy", ["band", "plan"])
@pytest.mark.parametrize(("run", "geometry"), [(37, "horizontal"), (65, "horizontal"), (37, "slant"),
                                              (65, "slant")])
def test_crossing_prior_bank_keeps_the_divergent_starts(run: int, geometry: str, strategy: str) -> None:
    """The prior bank on the draws that sent a single EKF 56-84 m off: measured 1.8-4.2 m at 10 s and
    0.9-2.3 m at 16 s, no re-initialisation, error within 1.3 sigma from 12 s."""
    sc = load_scenario(SCENARIO)
    sc = dataclasses.replace(sc, duration=16.0, sensor=dataclasses.replace(sc.sensor, geometry=geometry))
    rec = run_closed_loop(sc, strategy, run_seed(0, run))
    err = rec.error_m
    sigma = np.sqrt(rec.covariance[:, 0, 0] + rec.covariance[:, 1, 1])
    late = rec.time_s >= 12.0
    print(f"run {run}: error at 10 s {err[100]:.2f} m, at 16 s {err[-1]:.2f} m (sigma {sigma[-1]:.2f} m)")
    assert rec.reinitialisations == 0
    assert err[100] < 6.0 and err[-1] < 3.5
    assert np.max(err[late] / sigma[late]) < 2.5


@pytest.mark.usefixtures("single_ekf_prior")
@pytest.mark.parametrize(("run", "restarted_by", "geometry"),
                         [(37, 8.0, "horizontal"), (65, None, "horizontal"), (37, None, "slant"),
                          (65, None, "slant")])
def test_crossing_divergent_starts_are_restarted_or_uncertain_never_confidently_wrong(
        run: int, restarted_by: float | None, geometry: str) -> None:
    """In the plane (where these runs were found), the monitor restarts run 37 at 7.4 s (7.2 s before
    it allowed for the learned noise's own uncertainty, noise.py (N5)); it was 2 m off at 16 s before
    the range noise was learned, 10.7 m with a sigma of 30 m after, 13.4 m with a sigma of 23 m
    since (N5): a chaotic path, uncertain and saying so; the crossing scenario's 100 runs end with
    an RMSE of 0.73 m, none above 5 m);
    run 65 restarts at 11 s and is still in its ring bank at 16 s (error and sigma both ~80 m:
    wrong, but it says so). From the scenario's 15 m with slant ranges the same draws fly other
    paths (run 37 is 34 m off at 16 s, 2.4 m at 20 s): never confidently wrong is asked of both."""
    sc = load_scenario(SCENARIO)
    sc = dataclasses.replace(sc, duration=16.0, sensor=dataclasses.replace(sc.sensor, geometry=geometry))
    rec = run_closed_loop(sc, "band", run_seed(0, run))
    err = rec.error_m
    sigma = np.sqrt(rec.covariance[:, 0, 0] + rec.covariance[:, 1, 1])
    late = rec.time_s >= 12.0
    wrong = late & (err > 10.0) & (err > 4.0 * sigma)
    print(f"run {run}: error at 16 s {err[-1]:.2f} m, sigma {sigma[-1]:.2f} m, "
          f"max error/sigma from 12 s {np.max(err[late] / sigma[late]):.2f}")
    assert not wrong.any(), f"confidently wrong at t = {rec.time_s[wrong][:5]} (error {err[wrong][:5]})"
    if restarted_by is not None:  # the monitor caught the confidently wrong start
        early = run_closed_loop(dataclasses.replace(sc, duration=restarted_by), "band", run_seed(0, run))
        assert early.reinitialisations >= 1


def _circle(t: float) -> tuple[float, float]:
    return (40.0 * math.cos(0.25 * t), 40.0 * math.sin(0.25 * t))


def test_consistency_monitor_restarts_a_filter_that_fits_its_ranges_badly() -> None:
    """Ranges 3 sigma off the filter's track (NIS ~9 each: every one passes the 15.1 gate, so the
    rejection rule never fires): after consistency_window of them the mean NIS says the filter is
    wrong and the tracker restarts from a ring, within one window."""
    init = InitConfig(mode="prior", position=(0.0, 0.0), position_sigma=0.5, velocity_sigma=0.05)
    cfg = EstimatorConfig(init=init, q=1e-6, batch_window=0.0, converged_radius=5.0)
    tr = TargetTracker(cfg)
    assert tr.process(RangeMeasurement(0.0, 40.0), (*_circle(0.0), 0.0)).accepted
    for k in range(1, 31):  # consistent ranges: converged
        u = tr.process(RangeMeasurement(0.1 * k, 40.0), (*_circle(0.1 * k), 0.0))
    assert u.estimate.converged and tr.mean_nis() < 1.0
    for k in range(31, 31 + cfg.consistency_window):
        t = 0.1 * k
        f = tr.filter
        c = _circle(t)
        x, p = f.predicted(t)
        sigma = cfg.sigma_r * tr.noise_scale  # the noise the tracker has learned and uses
        s = float(np.array([*(x[:2] - c) / math.hypot(*(x[:2] - c))]) @ p[:2, :2]
                  @ ((x[:2] - c) / math.hypot(*(x[:2] - c)))) + sigma**2
        z = math.hypot(*(x[:2] - c)) + 3.0 * math.sqrt(s)
        u = tr.process(RangeMeasurement(t, z), (*c, 0.0))
        assert u.accepted
        if u.reinitialised:
            break
    assert tr.mode == "ring" and u.reinitialised
    assert tr.last_reinit_reason.startswith("inconsistent: mean NIS")


@pytest.mark.usefixtures("single_ekf_prior")
def test_monitor_off_keeps_the_old_behaviour() -> None:
    sc = dataclasses.replace(load_scenario(SCENARIO), duration=16.0)
    from rangeloc_mav.evaluation.closed_loop import estimator_config
    ecfg = dataclasses.replace(estimator_config(sc), consistency_window=0)
    rec = run_closed_loop(sc, "band", run_seed(0, 37), estimator=ecfg)
    # the failure the monitor removes is real: confidently wrong at 12 s (measured 86 m off with a
    # 1-sigma of 1.6 m), until a run of rejections restarts it at 13 s; with the monitor, restarted
    # by 8 s (the test above). Before the target model set: still 42.8 m off at 16 s.
    sigma = math.sqrt(rec.covariance[120, 0, 0] + rec.covariance[120, 1, 1])
    assert rec.time_s[120] == pytest.approx(12.0)
    assert rec.error_m[120] > 20.0 and rec.error_m[120] > 4.0 * sigma
