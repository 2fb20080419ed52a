"""Range-only estimator: EKF algebra, gating, health, re-initialisation, ring bank, closed loop.

Every random number is seeded. The closed-loop simulation here is deliberately tiny and local
(observer kinematics + constant-velocity target + gaussian ranges) so the estimator is tested on
its own.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from concurrent.futures import Executor

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from rangeloc_mav.config import EstimatorConfig, GuidanceConfig, InitConfig
from rangeloc_mav.estimation.ekf import RangeEKF, chi2_1_quantile, process_noise, transition
from rangeloc_mav.estimation.initiator import VELOCITY_SPLIT_SIGMA, RingBank, velocity_split
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.estimation.model_set import TargetModelSet
from rangeloc_mav.estimation.tracker import GATE_REASON, TargetTracker
from rangeloc_mav.evaluation.nees import (
    NeesRun,
    TrackerFilter,
    band_fractions,
    chi2_interval,
    circle_run,
    law_run,
)
from rangeloc_mav.guidance import optimal_heading
from rangeloc_mav.guidance.band import make_band
from rangeloc_mav.guidance.strategies import GuidanceProblem

DT = 0.1


def prior_config(position: tuple[float, float], sigma: float, vel: tuple[float, float], vsig: float,
                 **kw: float) -> EstimatorConfig:
    init = InitConfig(mode="prior", position=position, position_sigma=sigma, velocity=vel,
                      velocity_sigma=vsig)
    return EstimatorConfig(init=init, **kw)


# --- the EKF algebra ----------------------------------------------------------------------------


def test_chi2_quantile_known_values() -> None:
    assert chi2_1_quantile(0.95) == pytest.approx(3.841459, abs=1e-5)
    assert chi2_1_quantile(0.99) == pytest.approx(6.634897, abs=1e-5)
    assert chi2_1_quantile(0.9999) == pytest.approx(15.136705, abs=1e-4)


def test_chi2_interval_known_values() -> None:
    lo, hi = chi2_interval(100)  # scipy.stats.chi2.ppf(0.025 / 0.975, 100): 74.2219, 129.5612
    assert lo == pytest.approx(74.2219, rel=1e-3) and hi == pytest.approx(129.5612, rel=1e-3)
    lo, hi = chi2_interval(400, 0.99)  # 0.005 / 0.995 quantiles: 330.9028, 476.6064
    assert lo == pytest.approx(330.9028, rel=1e-4) and hi == pytest.approx(476.6064, rel=1e-4)
    with pytest.raises(ValueError):
        chi2_interval(0)


def test_band_fractions_tell_the_two_sides_apart() -> None:
    nees = np.random.default_rng(0).chisquare(4, (100, 200))  # a consistent filter's NEES, 4 dof
    f = band_fractions(nees, 0)
    assert f.inside >= 0.9 and abs(f.mean - 4.0) < 0.1 and f.inside + f.below + f.above == pytest.approx(1.0)
    assert band_fractions(1.3 * nees, 0).above > 0.9  # overconfident: P too small by 1.3
    assert band_fractions(0.7 * nees, 0).below > 0.9  # underconfident


def test_process_noise_is_cwna() -> None:
    q, dt = 0.3, 0.7
    qm = process_noise(q, dt)
    assert qm[0, 0] == pytest.approx(q * dt**3 / 3) and qm[1, 1] == pytest.approx(q * dt**3 / 3)
    assert qm[0, 2] == pytest.approx(q * dt**2 / 2) and qm[3, 1] == pytest.approx(q * dt**2 / 2)
    assert qm[2, 2] == pytest.approx(q * dt) and qm[0, 1] == 0.0 and qm[0, 3] == 0.0
    np.testing.assert_allclose(qm, qm.T)


def test_matches_filterpy_generic_predict_update() -> None:
    rng = np.random.default_rng(3)
    x0 = np.array([3.0, -4.0, 1.0, 0.5])
    a = rng.normal(size=(4, 4))
    p0 = a @ a.T + np.eye(4)
    ours = RangeEKF(x0, p0, 0.0, q=0.2)
    ref = ExtendedKalmanFilter(dim_x=4, dim_z=1)
    ref.x, ref.P, ref.R = x0.reshape(4, 1).copy(), p0.copy(), np.array([[1.5**2]])
    t = 0.0
    for k in range(50):
        dt = 0.05 + 0.1 * (k % 3)
        t += dt
        obs = (30.0 * math.cos(0.2 * t), 30.0 * math.sin(0.2 * t), 0.0)
        z = float(rng.uniform(20, 40))
        ours.predict(t)
        ok, _, _ = ours.update(z, 1.5, obs)
        assert ok
        ref.F, ref.Q = transition(dt), process_noise(0.2, dt)
        ref.predict()

        def hx(x: np.ndarray, o: tuple[float, float] = obs) -> np.ndarray:
            return np.array([[math.hypot(x[0, 0] - o[0], x[1, 0] - o[1])]])

        def jac(x: np.ndarray, o: tuple[float, float] = obs) -> np.ndarray:
            d = math.hypot(x[0, 0] - o[0], x[1, 0] - o[1])
            return np.array([[(x[0, 0] - o[0]) / d, (x[1, 0] - o[1]) / d, 0.0, 0.0]])

        ref.update(np.array([[z]]), jac, hx)
        np.testing.assert_allclose(ours.x, ref.x.ravel(), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ours.P, ref.P, rtol=1e-9, atol=1e-9)


def test_window_mean_follows_every_new_range_and_the_learned_noise() -> None:
    """The monitor's mean NIS is computed once per range and reused by the estimate; the reuse must
    never outlive a new entry in the window (the deque at its maxlen keeps its length) or a new
    learned noise bound."""
    tr = TargetTracker(EstimatorConfig(consistency_window=3))
    tr._bank, tr._ekf = None, RangeEKF(np.zeros(4), np.eye(4), 0.0, q=0.1)

    def expected() -> float:
        now = tr.noise.upper_scale_sq
        return sum(n * min(1.0, s2 / now) for n, s2 in tr._nis) / len(tr._nis)

    for nis in (1.0, 2.0, 3.0, 9.0, 0.5):  # the last two push out the oldest: the length stays 3
        tr._nis.append((nis, 1.0))
        assert tr.mean_nis() == pytest.approx(expected(), rel=1e-12)
        assert tr.mean_nis() == pytest.approx(expected(), rel=1e-12)  # the cached value
    before = tr.mean_nis()
    for k in range(12):  # noisy ranges: the learned scale, and its bound, go up
        tr.noise.add(0.1 * k, 50.0 + (4.0 if k % 2 else -4.0), 1.0)
    assert tr.noise.upper_scale_sq > 1.0
    assert tr.mean_nis() == pytest.approx(expected(), rel=1e-12)
    assert tr.mean_nis() < before


def _circle_flight(tr: TargetTracker, rng: np.random.Generator, t0: float, steps: int,
                   sigma_m: float | None = None) -> None:
    """A target at the origin ranged with 1 m of noise from 40 m away, circling at 0.25 rad/s."""
    for k in range(steps):
        t = t0 + 0.1 * k
        o = (40.0 * math.cos(0.25 * t), 40.0 * math.sin(0.25 * t), 0.0)
        tr.process(RangeMeasurement(t, 40.0 + rng.normal(0.0, 1.0), sigma_m), o)


def test_the_learned_noise_is_taken_at_face_value_only_once_the_start_is_over() -> None:
    """noise.py (N6): a filter told 2 m with a 1 m radio uses the cautious reading ((N4'), at or
    above the face-value one) while it starts, the face-value reading once it has converged and its
    batch start is over, and the cautious one again from a restart."""
    init = InitConfig(mode="prior", position=(0.0, 0.0), position_sigma=2.0, velocity_sigma=0.5)
    tr = TargetTracker(EstimatorConfig(init=init, sigma_r=2.0, range_geometry="horizontal"))
    rng = np.random.default_rng(7)
    _circle_flight(tr, rng, 0.0, 20)  # 2 s: inside the 5 s batch start
    assert tr._batch is not None and tr.noise_scale == tr.noise.scale
    assert tr.noise.settled_scale < tr.noise.scale  # the ranges read quieter than told
    _circle_flight(tr, rng, 2.0, 180)  # 20 s in all: converged, the batch start long over
    e = tr.estimate()
    assert e is not None and e.converged
    assert tr.noise_scale == tr.noise.settled_scale
    assert tr.range_sigma_m == pytest.approx(2.0 * tr.noise.settled_scale)
    assert 0.85 <= tr.range_sigma_m <= 1.15  # the truth, 1 m (200 triplets: ~6% sd)
    assert tr.noise.settled_scale < tr.noise.scale  # (N4') stays above it: 1.10 m here
    _circle_flight(tr, rng, 1.0, 1)  # time went backwards: a restart
    assert tr.reinitialisations == 1 and tr.noise_scale == tr.noise.scale


def test_range_sigma_reports_the_learned_sigma_of_a_message_covariance() -> None:
    """A radio whose covariance claims 1 cm with 1 m of noise: the sigma the filters take (and the
    tlog, the summary and `plan` read) is the message's 1 cm times the learned scale, about 1 m, not
    sigma_r times it (which said 100 m before)."""
    init = InitConfig(mode="prior", position=(0.0, 0.0), position_sigma=2.0, velocity_sigma=0.5)
    tr = TargetTracker(EstimatorConfig(init=init, sigma_r=1.0, range_geometry="horizontal"))
    _circle_flight(tr, np.random.default_rng(3), 0.0, 200, sigma_m=0.01)
    assert 50.0 <= tr.noise_scale <= 150.0
    assert 0.5 <= tr.range_sigma_m <= 1.5
    e = tr.estimate()
    assert e is not None and e.range_sigma_m == pytest.approx(tr.range_sigma_m)


def test_gated_update_leaves_state_and_health_detects_problems() -> None:
    f = RangeEKF(np.array([0.0, 0.0, 0.0, 0.0]), np.eye(4), 0.0, q=0.1)
    x, p = f.x.copy(), f.P.copy()
    ok, nis, _ = f.update(100.0, 1.0, (50.0, 0.0, 0.0), gate=chi2_1_quantile(0.9999))
    assert not ok and nis > 1000
    np.testing.assert_array_equal(f.x, x)
    np.testing.assert_array_equal(f.P, p)
    assert f.health(1e4) is None
    f.kf.P = np.diag([1e-12, 1e-12, 1.0, 1.0])
    assert f.health(1e4) == "covariance collapsed"
    f.kf.P = np.diag([1e9, 1e9, 1.0, 1.0])
    assert f.health(1e4) == "covariance exploded"
    f.kf.P = np.diag([1.0, -1.0, 1.0, 1.0])
    assert f.health(1e4) == "covariance not positive definite"
    f.kf.P = np.eye(4)
    f.kf.x = np.array([np.nan, 0.0, 0.0, 0.0])
    assert f.health(1e4) == "state or covariance not finite"


# --- the tracker's rules ------------------------------------------------------------------------


def _started_tracker() -> TargetTracker:
    # converged_radius 5 m: the 40 m circle about the target holds the position sigma at 3.6-3.9 m,
    # and only a filter that has been converged for inflate_min_track s is inflated (not restarted);
    # a 2 m prior at 40 m is one EKF from the start (initiator.prior_is_nonlinear (A0): 6^2 < 2 x 40 x 1)
    cfg = prior_config((0.0, 0.0), 2.0, (0.0, 0.0), 1.0, min_range=1.0, max_range=500.0,
                       converged_radius=5.0)
    tr = TargetTracker(cfg)
    assert tr.process(RangeMeasurement(0.0, 40.0), (40.0, 0.0, 0.0)).accepted
    return tr


@pytest.mark.parametrize(
    ("range_m", "sigma", "reason"),
    [
        (math.nan, None, "range not finite"),
        (math.inf, None, "range not finite"),
        (-3.0, None, "range not positive"),
        (0.0, None, "range not positive"),
        (0.5, None, "range below sensor minimum"),
        (501.0, None, "range above sensor maximum"),
        (40.0, -1.0, "sigma not positive and finite"),
        (40.0, math.nan, "sigma not positive and finite"),
    ],
)
def test_invalid_ranges_rejected_before_the_filter(
    range_m: float, sigma: float | None, reason: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    tr = _started_tracker()
    f = tr.filter
    assert f is not None
    x, p, t = f.x.copy(), f.P.copy(), f.time_s

    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("an invalid range reached the filter")

    monkeypatch.setattr(RangeEKF, "predict", boom)
    monkeypatch.setattr(RangeEKF, "update", boom)
    monkeypatch.setattr(f.kf, "predict", boom)
    monkeypatch.setattr(f.kf, "update", boom)
    for _ in range(30):  # many in a row: garbage readings must not trigger re-initialisation
        u = tr.process(RangeMeasurement(1.0, range_m, sigma), (40.0, 1.0, 0.0))
        assert not u.accepted and u.rejection is not None and u.rejection.reason == reason
        assert not u.reinitialised and u.estimate is not None
    assert tr.rejected == 30 and tr.accepted == 1 and tr.rejections_by_reason == {reason: 30}
    assert tr.reinitialisations == 0 and tr.filter is f
    np.testing.assert_array_equal(f.x, x)
    np.testing.assert_array_equal(f.P, p)
    assert f.time_s == t


def test_nonfinite_observer_and_time_rejected() -> None:
    tr = _started_tracker()
    u = tr.process(RangeMeasurement(1.0, 40.0), (math.nan, 0.0, 0.0))
    assert u.rejection.reason == "observer position not finite"
    u = tr.process(RangeMeasurement(math.inf, 40.0), (40.0, 0.0, 0.0))
    assert u.rejection.reason == "time not finite"
    assert tr.rejected == 2


def test_invalid_first_range_gives_no_estimate() -> None:
    tr = TargetTracker(EstimatorConfig())
    u = tr.process(RangeMeasurement(0.0, math.nan), (0.0, 0.0, 0.0))
    assert not u.accepted and u.estimate is None and tr.mode == "empty"


def test_time_backwards_and_long_gap_reinitialise() -> None:
    tr = _started_tracker()
    assert tr.process(RangeMeasurement(0.1, 40.0), (40.0, 2.0, 0.0)).accepted
    u = tr.process(RangeMeasurement(0.05, 40.0), (40.0, 4.0, 0.0))  # autopilot reboot: time_boot_ms restarts
    assert u.accepted and u.reinitialised and tr.reinitialisations == 1
    assert tr.last_reinit_reason == "time went backwards" and tr.time_s == 0.05
    assert tr.mode == "ring"  # default reinit_mode
    u = tr.process(RangeMeasurement(0.05 + 31.0, 40.0), (40.0, 4.0, 0.0))
    assert u.reinitialised and tr.last_reinit_reason == "gap longer than max_predict_gap"


def test_consecutive_rejections_reinitialise() -> None:
    """rejection_recovery=restart: a run of rejections restarts from a ring at once."""
    cfg = prior_config((0.0, 0.0), 5.0, (0.0, 0.0), 1.0, min_range=1.0, max_range=500.0,
                       rejection_recovery="restart")
    tr = TargetTracker(cfg)
    assert tr.process(RangeMeasurement(0.0, 40.0), (40.0, 0.0, 0.0)).accepted
    n = tr.config.max_consecutive_rejections
    for k in range(1, n):
        u = tr.process(RangeMeasurement(0.1 * k, 140.0), (40.0, 0.0, 0.0))  # 100 m off: gated
        # > 100, not ~ 10^4: the learned noise (estimation/noise.py) takes the step as a little noise
        assert not u.accepted and u.rejection.reason == GATE_REASON and u.rejection.nis > 100
    u = tr.process(RangeMeasurement(0.1 * n, 140.0), (40.0, 0.0, 0.0))
    assert u.accepted and u.reinitialised and tr.last_reinit_reason == "too many consecutive rejections"
    assert tr.rejections_by_reason == {GATE_REASON: n - 1} and tr.mode == "ring"


def _tracked_tracker(seconds: float) -> tuple[TargetTracker, float]:
    """A prior tracker that has tracked a target at the origin for `seconds` (observer on a 40 m
    circle, exact ranges). Returns it and the time of its last range."""
    tr = _started_tracker()
    k = 0
    for k in range(1, round(seconds / DT) + 1):
        t = k * DT
        assert tr.process(RangeMeasurement(t, 40.0), (*_on_circle(t), 0.0)).accepted
    return tr, k * DT


def _on_circle(t: float) -> tuple[float, float]:
    return (40.0 * math.cos(0.25 * t), 40.0 * math.sin(0.25 * t))


def test_consecutive_rejections_inflate_first_then_restart() -> None:
    """Default: the first run of rejections from a filter that has tracked for inflate_min_track s
    keeps the EKF's state and widens its covariance to fit the range; a second run within
    inflate_hold restarts from a ring."""
    tr, t0 = _tracked_tracker(6.0)
    n = tr.config.max_consecutive_rejections
    f = tr.filter
    for k in range(1, n):
        t = t0 + 0.1 * k
        assert not tr.process(RangeMeasurement(t, 140.0), (*_on_circle(t), 0.0)).accepted
    t0 += 0.1 * n
    u = tr.process(RangeMeasurement(t0, 140.0), (*_on_circle(t0), 0.0))
    assert u.accepted and u.reinitialised and tr.mode == "ekf" and tr.filter is f
    assert tr.last_reinit_reason == "too many consecutive rejections (covariance inflated)"
    assert u.estimate.position_sigma_m > 50.0  # widened to the 100 m disagreement
    # make the filter confident again, then let the ranges disagree by 100 m once more: a second
    # run of rejections within inflate_hold gives up on the filter and restarts from a ring
    tr.filter.kf.P = np.diag([0.25, 0.25, 0.01, 0.01])
    for k in range(1, n + 1):
        t = t0 + 0.1 * k
        c = _on_circle(t)
        z = math.hypot(tr.filter.x[0] - c[0], tr.filter.x[1] - c[1]) + 100.0
        u = tr.process(RangeMeasurement(t, z), (*c, 0.0))
    assert u.reinitialised and tr.mode == "ring"
    assert tr.last_reinit_reason == "too many consecutive rejections"
    assert tr.reinitialisations == 2


@pytest.mark.parametrize(("tracked", "inflated"), [(2.0, False), (6.0, True)])
def test_a_young_filter_is_restarted_not_inflated(tracked: float, inflated: bool) -> None:
    """A run of rejections that starts less than inflate_min_track (5 s) after the single filter
    began (a fresh ring collapse that picked the wrong hypothesis: ring-start run 81) restarts from
    a ring; after a longer good track the same run inflates."""
    tr, t0 = _tracked_tracker(tracked)
    n = tr.config.max_consecutive_rejections
    for k in range(1, n + 1):
        u = tr.process(RangeMeasurement(t0 + 0.1 * k, 140.0), (*_on_circle(t0 + 0.1 * k), 0.0))
    assert u.reinitialised
    assert (tr.mode == "ekf") is inflated
    assert tr.last_reinit_reason == ("too many consecutive rejections (covariance inflated)" if inflated
                                     else "too many consecutive rejections")


@pytest.mark.parametrize("revert", [10, 0])
def test_outlier_burst_goes_back_to_the_kept_track(revert: int) -> None:
    """A 2 s burst of +25 m outliers after a good track: the run inflates the filter, which swallows
    the burst's last range; the state kept from before the inflation accepts the good ranges after
    the burst and, after inflate_revert of them in a row, the tracker goes back to it. Without the
    revert (inflate_revert 0) the inflated filter keeps the outlier's error."""
    cfg = dataclasses.replace(_started_tracker().config, inflate_revert=revert)
    tr = TargetTracker(cfg)
    assert tr.process(RangeMeasurement(0.0, 40.0), (40.0, 0.0, 0.0)).accepted
    t = 0.0
    for k in range(1, 121):  # 12 s on the circle
        t = k * DT
        tr.process(RangeMeasurement(t, 40.0), (*_on_circle(t), 0.0))
    n = cfg.max_consecutive_rejections
    for k in range(1, n + 1):  # the burst: exactly one run of rejections, then the inflation
        t = (120 + k) * DT
        tr.process(RangeMeasurement(t, 65.0), (*_on_circle(t), 0.0))
    assert tr.last_reinit_reason == "too many consecutive rejections (covariance inflated)"
    for k in range(1, 31):  # 3 s of good ranges
        t = (120 + n + k) * DT
        tr.process(RangeMeasurement(t, 40.0), (*_on_circle(t), 0.0))
    e = tr.estimate()
    err = math.hypot(*e.position)
    if revert:
        assert tr.last_reinit_reason == "outlier run over: back to the track kept before the inflation"
        assert err < 0.5 and e.position_sigma_m < 3.0, (err, e.position_sigma_m)
        # the track went back is the 12 s old one, not one born at the revert: a second burst at once
        # inflates it again (with its shadow) rather than restarting a ring (inflate_min_track 5 s)
        t1 = t
        for k in range(1, n + 1):
            t = t1 + k * DT
            tr.process(RangeMeasurement(t, 65.0), (*_on_circle(t), 0.0))
        assert tr.mode == "ekf" and tr.reinitialisations == 2, (tr.mode, tr.last_reinit_reason)
        assert tr.last_reinit_reason == "too many consecutive rejections (covariance inflated)"
    else:
        assert err > 2.0, (err, e.position_sigma_m)  # the baseline really is worse


@pytest.mark.usefixtures("single_ekf_prior")
@pytest.mark.parametrize(("window", "limit"), [(5.0, 0.05), (0.0, None)])
def test_batch_start_relinearises_a_poor_prior(window: float, limit: float | None) -> None:
    """Noise-free ranges from a 40 m circle, prior 10 m off with sigma 10 m at a 50 m range: the batch
    start (MAP over prior + all ranges) lands on the truth; the recursive EKF alone keeps the error
    of its first, badly placed linearisations (measured 0.18 m at 3 s against 0.03 m)."""
    tgt = np.array([5.0, -3.0])
    cfg = prior_config((tgt[0] + 8.0, tgt[1] - 6.0), 10.0, (0.0, 0.0), 0.5, q=1e-6, batch_window=window)
    tr = TargetTracker(cfg)
    for k in range(31):
        t = k * DT
        c = (40.0 * math.cos(0.5 * t), 40.0 * math.sin(0.5 * t))
        e = tr.process(RangeMeasurement(t, math.hypot(c[0] - tgt[0], c[1] - tgt[1]), 0.1), (*c, 0.0)).estimate
    err = math.hypot(e.position[0] - tgt[0], e.position[1] - tgt[1])
    if limit is None:
        assert err > 0.1  # the baseline really is worse: the test above can fail
    else:
        assert err < limit


@pytest.mark.usefixtures("single_ekf_prior")
@pytest.mark.parametrize("cold_start", [True, False])
def test_batch_start_leaves_a_wrong_mode_for_the_prior_means(cold_start: bool,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """paper.yaml, band, seed 100, run 998 (a 1.1-sigma prior draw, 11.5 m off): at 2.0 s two modes of
    the start's posterior fit equally (costs 26.1 / 26.3) and Gauss-Newton, warm-started from its last
    solution, follows the wrong one (42 m off at 2.4 s, cost 38.1 against 28.8 for the mode Gauss-Newton
    finds from the prior mean); the monitor restarted the filter from a ring at 4.6 s and the ring
    bank was still 5-10 m off after 10 s. Solving from the prior mean as well and keeping the lower
    cost (StartBatch.COLD_START_MARGIN) leaves the wrong mode at 2.4 s: no restart, 0.4 m at 3 s, below
    2 m from 5 s. (paper.yaml's prior now starts a prior bank, initiator.prior_arc; this pins the
    batch start of a single EKF, which a narrower prior still gets.)"""
    from rangeloc_sim.scenario import load_scenario

    from rangeloc_mav.estimation.batch import StartBatch
    from rangeloc_mav.evaluation.closed_loop import run_closed_loop, run_seed
    from rangeloc_mav.resources import config_file

    if not cold_start:
        monkeypatch.setattr(StartBatch, "COLD_START_MARGIN", math.inf)  # the warm start only (before)
    sc = load_scenario(config_file("scenarios", "paper.yaml"))
    rec = run_closed_loop(sc, "band", run_seed(100, 998))
    late = float(np.nanmax(rec.error_m[rec.time_s >= 5.0]))
    if cold_start:
        assert rec.reinitialisations == 0 and late < 2.0, (rec.reinitialisations, late)
    else:
        assert rec.reinitialisations >= 1 and late > 20.0  # the baseline really is worse


@pytest.mark.usefixtures("single_ekf_prior")
@pytest.mark.parametrize("upper_bound", [True, False])
def test_a_low_reading_of_the_learned_noise_does_not_restart_a_good_track(
        upper_bound: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """paper.yaml, analytic, the radio's sigma 2 m and the filter told 1 m (benchmarks/noise_study.py,
    seed 5, run 148): the learned sigma reads 1.44-1.57 m from 5 s to 8 s (49-79 triplets, a 1.8-sigma
    low draw), every NIS is inflated by (2 / 1.5)^2 and, judged against the point estimate, the window
    mean reaches 3.4 at 8 s: the monitor restarted a track that was 1.0 m off, and the ring was 127 m
    off at 10 s. Judged against the estimate's upper 2-sigma bound (noise.py (N5)) it does not. (The
    monitor watches a single EKF; paper.yaml's prior now starts a prior bank, so the run is flown with
    the single EKF start a narrower prior gets.)"""
    from rangeloc_sim.scenario import load_scenario

    from rangeloc_mav.estimation.noise import RangeNoiseEstimator
    from rangeloc_mav.evaluation.closed_loop import estimator_config, run_closed_loop, run_seed
    from rangeloc_mav.resources import config_file

    if not upper_bound:  # the point estimate (before)
        monkeypatch.setattr(RangeNoiseEstimator, "upper_scale_sq", property(lambda self: self.scale**2))
    paper = load_scenario(config_file("scenarios", "paper.yaml"))
    world = dataclasses.replace(paper, sensor=dataclasses.replace(paper.sensor, sigma=2.0))
    rec = run_closed_loop(world, "analytic", run_seed(5, 148),
                          estimator=dataclasses.replace(estimator_config(paper), sigma_r=1.0))
    worst = float(np.nanmax(rec.error_m[rec.time_s >= 6.0]))
    if upper_bound:
        assert rec.reinitialisations == 0 and worst < 3.0, (rec.reinitialisations, worst)
    else:
        assert rec.reinitialisations >= 1 and worst > 20.0, (rec.reinitialisations, worst)


def test_nan_in_filter_reinitialises() -> None:
    tr = _started_tracker()
    tr.filter.kf.P = np.full((4, 4), np.nan)
    u = tr.process(RangeMeasurement(0.1, 40.0), (40.0, 0.0, 0.0))
    assert u.reinitialised and tr.last_reinit_reason.startswith("unhealthy") and u.estimate.healthy


def test_prior_without_position_falls_back_to_ring() -> None:
    tr = TargetTracker(EstimatorConfig(init=InitConfig(mode="prior", position=None)))
    u = tr.process(RangeMeasurement(0.0, 50.0), (0.0, 0.0, 0.0))
    assert u.accepted and tr.mode == "ring" and not u.reinitialised
    assert math.hypot(*u.estimate.position) == pytest.approx(50.0)


def test_estimate_at_predicts_without_changing_state() -> None:
    tr = _started_tracker()
    f = tr.filter
    x, p = f.x.copy(), f.P.copy()
    e0, e1 = tr.estimate_at(0.0), tr.estimate_at(2.0)
    assert e1.time_s == 2.0 and e1.position_sigma_m > e0.position_sigma_m
    np.testing.assert_array_equal(f.x, x)
    np.testing.assert_array_equal(f.P, p)


# --- closed-loop simulation ---------------------------------------------------------------------


def _nees_runs(pool: Executor, moving: bool, runs: int, steps: int) -> np.ndarray:
    q = 0.05 if moving else 1e-3  # the "stationary" target random-walks with a tiny q, as modelled
    fly = functools.partial(circle_run, moving=moving, q_true=q, q_filter=q, steps=steps)
    return np.array([r.nees for r in pool.map(fly, range(1000, 1000 + runs))])


@dataclasses.dataclass(frozen=True)
class _ToldFilter:
    """The tracker told a range sigma `told` (a picklable FilterFactory, for the process pool)."""

    told: float

    def __call__(self, x0: np.ndarray, p0: np.ndarray, q: float) -> TrackerFilter:
        return TrackerFilter(x0, q, sigma_r=self.told)


def _fraction_inside(nees: np.ndarray, start: int) -> float:
    return band_fractions(nees, start).inside


def test_nees_consistency_stationary(process_pool: Executor) -> None:
    # 40 s on a 40 m circle at 0.25 rad/s; "after convergence" = after 15 s (0.6 of a loop)
    nees = _nees_runs(process_pool, False, 100, 400)
    inside = _fraction_inside(nees, 150)
    assert inside >= 0.90, f"averaged NEES inside the 95% band for {inside:.0%} of steps"


def test_nees_consistency_moving(process_pool: Executor) -> None:
    """Issue 3's moving-target NEES on the paper's Section 5 scenario in closed loop: the law flying
    on the tracker's estimate (evaluation/nees.py law_run). Seeds, prior (drawn from itself), q and
    judged window (after 5 s) are the circle run's below; only the observer's path differs. The
    estimator is the target model set, as the service runs it. Measured 93.6% of steps inside, mean
    NEES 3.96 after 5 s; the 100-seed sets from 2000, 3000, 4000 and 5000: 83-94%, means 3.88-4.06
    on 7d54809 (92.4% and 3.85 here, 79-92% over other sets, while the learned noise stayed at its cautious
    reading, estimation/noise.py (N6); benchmarks/nees_study.py; docs/estimator.md)."""
    fly = functools.partial(law_run, steps=300)
    nees = np.array([r.nees for r, _ in process_pool.map(fly, range(1000, 1100))])
    inside = _fraction_inside(nees, 50)
    assert inside >= 0.90, f"averaged NEES inside the 95% band for {inside:.0%} of steps"
    assert 3.6 <= float(nees[:, 50:].mean()) <= 4.4  # unbiased, not just inside on average


@pytest.mark.parametrize("told", [0.5, 2.0])
def test_nees_consistency_moving_with_the_noise_learned(told: float, process_pool: Executor) -> None:
    """The same runs with the tracker told a range sigma 2x off the truth (1 m): it learns the noise
    (estimation/noise.py) and should stay consistent. Told 0.5 m: 95% of steps inside, mean 4.01
    with the target model set (the single tracker: 95%, 4.07; 73% and 4.51 before the ring bank's
    velocity split: run 98 is restarted by the consistency monitor at 12 s, and its ring bank then
    reached NEES 550). Told 2 m: 91.6% of steps inside, mean 3.81 (57% and 3.51 while the learned
    noise stayed at its cautious reading after the start, estimation/noise.py (N6)); over the
    seed sets from 2000, 3000, 4000 and 5000 74-90%, means 3.74-3.91, where the truthful filter
    gets 83-94% (7d54809): a little below it, as a filter that starts told too much noise must be."""
    fly = functools.partial(law_run, steps=300, make_filter=_ToldFilter(told))
    nees = np.array([r.nees for r, _ in process_pool.map(fly, range(1000, 1100))])
    inside = _fraction_inside(nees, 50)
    mean = float(nees[:, 50:].mean())
    print(f"told {told} m: {inside:.0%} of steps inside, mean NEES {mean:.2f}")
    assert inside >= 0.90, f"averaged NEES inside the 95% band for {inside:.0%} of steps"
    assert 3.6 <= mean <= 4.4


@pytest.fixture(scope="module")
def circle_moving_nees(process_pool: Executor) -> np.ndarray:
    return _nees_runs(process_pool, True, 100, 300)


def test_nees_circle_geometry_mean_close_to_dof(circle_moving_nees: np.ndarray) -> None:
    # the circle run (observer circling the true target at 40 m): mean NEES within 25% of 4 after 5 s
    assert 3.5 <= float(circle_moving_nees[:, 50:].mean()) <= 5.0


@pytest.mark.xfail(strict=False, reason=(
    "a known limit of an EKF, kept as a stress case: with the observer circling the true target at "
    "40 m and 0.25 rad/s the tangential sigma stays ~2 m, 5% of the range, and the EKF is overconfident: "
    "88% of steps inside, mean NEES 4.15 after 5 s with the noise fixed at the truth, where a linear KF "
    "linearised at the true position on the same draws gets 93% and 4.00 (4-7% over five seed sets). "
    "With the learned range noise taken at face value once converged (estimation/noise.py (N6)) and "
    "the target model set's widened covariance 85.2%, mean 4.13 (84-94%, 4.11-4.28 over five sets; "
    "90.4%, 4.02 while the learned noise stayed at its cautious reading, 2.4% conservative): not counted "
    "as met. Second-order terms, sigma points, an iterated update and a 5-component Gaussian sum "
    "were tried (docs/estimator.md)"))
def test_nees_circle_geometry_moving(circle_moving_nees: np.ndarray) -> None:
    inside = _fraction_inside(circle_moving_nees, 50)
    assert inside >= 0.90, f"averaged NEES inside the 95% band for {inside:.0%} of steps"


def test_outliers_raise_final_rmse_by_at_most_20_percent(process_pool: Executor) -> None:
    runs, steps = 100, 300
    fly = functools.partial(circle_run, moving=True, q_true=0.05, q_filter=0.05, steps=steps)
    seeds = range(2000, 2000 + runs)
    clean = np.array([r.error[-1] for r in process_pool.map(fly, seeds)])
    dirty_runs = list(process_pool.map(functools.partial(fly, outliers=0.05), seeds))
    dirty = np.array([r.error[-1] for r in dirty_runs])
    rmse_c, rmse_d = math.sqrt(np.mean(clean**2)), math.sqrt(np.mean(dirty**2))
    assert rmse_d <= 1.2 * rmse_c, (rmse_c, rmse_d)
    trackers = [_tracker(r) for r in dirty_runs]
    gated = sum(tr.rejections_by_reason.get(GATE_REASON, 0) for tr in trackers)
    assert gated >= 0.04 * runs * steps  # the +50 m readings were gated, not absorbed
    assert all(tr.reinitialisations == 0 for tr in trackers)


def _tracker(run: NeesRun) -> TargetModelSet:
    assert isinstance(run.filter, TrackerFilter)
    return run.filter.tracker


def test_three_second_gap_predicts_only_and_recovers() -> None:
    steps = 300
    run = circle_run(7, True, 0.05, 0.05, steps, gap=(10.0, 13.0))
    nees, err, sig, tr = run.nees, run.error, run.sigma, _tracker(run)
    assert tr.accepted == steps - 30 and tr.rejected == 0 and tr.reinitialisations == 0
    assert np.all(np.diff(sig[100:130]) > 0)  # predicting only: the uncertainty grows every step
    assert sig[129] > 1.5 * sig[99]
    assert err[-1] < 2.0 and sig[-1] < sig[129]  # recovered after the gap
    assert np.nanmean(nees[200:]) < 8.0


# --- ring initialisation with the guidance law flying on the estimate ---------------------------


def _ring_run(seed: int, random_target: bool, t_end: float, sigma_r: float = 1.0,
              band: GuidanceConfig | None = None) -> np.ndarray:
    """The paper's start geometry (observer (20, 50), heading 0, 20 m/s, 1 rad/s, Ts 0.1 s) with the
    law flying on the tracker's estimate: the paper's one-step law, or with `band` the project's
    range-band strategy (guidance/band.py). Returns the position error per step."""
    rng = np.random.default_rng(seed)
    obs, heading, speed, rate = np.array([20.0, 50.0]), 0.0, 20.0, 1.0
    if random_target:
        d, b = rng.uniform(50.0, 200.0), rng.uniform(-math.pi, math.pi)
        tgt = obs + d * np.array([math.cos(b), math.sin(b)])
        th = rng.uniform(-math.pi, math.pi)
    else:
        tgt, th = np.array([0.0, 0.0]), 0.54
    vt = 5.83 * np.array([math.cos(th), math.sin(th)])
    tr = TargetTracker(EstimatorConfig(sigma_r=sigma_r))
    strategy = make_band(band) if band is not None else None
    steps = round(t_end / DT) + 1
    err = np.zeros(steps)
    for k in range(steps):
        z = math.hypot(*(obs - tgt)) + rng.normal(0.0, sigma_r)
        e = tr.process(RangeMeasurement(k * DT, z), (float(obs[0]), float(obs[1]), 0.0)).estimate
        err[k] = math.hypot(e.position[0] - tgt[0], e.position[1] - tgt[1])
        rel = (obs[0] - e.position[0], obs[1] - e.position[1])
        step = (e.velocity[0] * DT, e.velocity[1] * DT)
        if strategy is None:
            heading = optimal_heading(rel, step, heading, speed, DT, rate)
        else:
            heading = strategy(GuidanceProblem(rel, step, heading, speed, DT, rate)).heading
        obs = obs + speed * DT * np.array([math.cos(heading), math.sin(heading)])
        tgt = tgt + vt * DT
    return err


def _converged_within(err: np.ndarray, limit: float = 2.0, hold: int = 10) -> bool:
    """Error below limit for `hold` consecutive steps (1 s) somewhere in the run."""
    below = (err < limit).astype(int)
    return bool((np.convolve(below, np.ones(hold, dtype=int), "valid") == hold).any())


def test_ring_init_converges_from_paper_geometry(process_pool: Executor) -> None:
    fly = functools.partial(_ring_run, random_target=False, t_end=15.0)
    ok = [_converged_within(e) for e in process_pool.map(fly, range(3000, 3100))]
    assert sum(ok) >= 95, f"{sum(ok)}/100 runs below 2 m (held 1 s) within 15 s"


# The band strategy as the product flies it on the paper's vehicle (20 m/s, 1 rad/s), defaults
# otherwise (band 15-40 m).
FAR_BAND = GuidanceConfig(strategy="band", speed=20.0, max_turn_rate=1.0, period=DT)


@pytest.mark.slow
def test_ring_init_converges_target_anywhere_50_200m(process_pool: Executor) -> None:
    """Issue 3: ring init, target anywhere 50-200 m away, "the law flying on its estimate". The
    paper's one-step law never closes range (Corollary 1) and drifts away from a far target (59/100
    measured, final ranges 150-400 m), so the geometry, not the estimator, limits the error there.
    The project's law for this case is the range-band strategy (docs/band.md, issue 11): it flies the
    paper's law inside the band and closes range outside it, so this test flies `band`. The
    paper-geometry ring test above keeps the paper's law."""
    fly = functools.partial(_ring_run, random_target=True, t_end=30.0, band=FAR_BAND)
    ok = [_converged_within(e) for e in process_pool.map(fly, range(4000, 4100))]
    assert sum(ok) >= 90, f"{sum(ok)}/100 runs below 2 m (held 1 s) within 30 s"


@pytest.mark.slow
@pytest.mark.parametrize(("strategy", "seed"), [("plan", 3), ("plan", 0), ("analytic", 3)])
def test_ring_start_error_at_the_instant(strategy: str, seed: int, process_pool: Executor) -> None:
    """Issue 16 on config/scenarios/ring-start.yaml (no prior, slant ranges from 15 m), flown with
    the default (`plan`) and with the paper's law, 200 runs, the error at the instant: below 2 m at
    15 s in >= 98% of runs and at 30 s in >= 99%, and no run above 10 m at any step after 20 s.
    Measured with plan 100 / 100% / 0 (worst 1.7 / 1.6 m) on seeds 3 and 0; with analytic 100 / 99.0% / 0
    on seed 3 (seed 0, not flown here: 99.5 / 100% / 0); before the velocity split and the converged
    collapse (analytic) 97.0 / 97.5% / 1 (30 m) and 97.5 / 98.0% / 1 (38 m). benchmarks/ring_tail.py prints
    these figures."""
    from rangeloc_sim.scenario import load_scenario

    from rangeloc_mav.evaluation.closed_loop import run_monte_carlo
    from rangeloc_mav.resources import config_file

    sc = load_scenario(config_file("scenarios", "ring-start.yaml"))
    r = run_monte_carlo(sc, strategy=strategy, runs=200, seed=seed, executor=process_pool)
    e15, e30 = r.error_m[:, r.index(15.0)], r.error_m[:, r.index(30.0)]
    late = np.nanmax(r.error_m[:, r.time_s > 20.0 + 1e-9], axis=1)
    print(f"{strategy} seed {seed}: < 2 m at 15 s {np.mean(e15 < 2):.1%}, at 30 s {np.mean(e30 < 2):.1%}, "
          f"runs > 10 m after 20 s {int(np.sum(late > 10))} (worst {np.nanmax(late):.1f} m)")
    assert np.mean(e15 < 2.0) >= 0.98
    assert np.mean(e30 < 2.0) >= 0.99
    assert not (late > 10.0).any()


def test_straight_path_keeps_the_mirror_alive() -> None:
    """Observer flying a straight line: the target and its mirror give the same ranges, so the bank
    must not collapse, and the estimate must be a point on the ring (a hypothesis), not the mean of
    the mirror pair, which lies on the observer's line."""
    rng = np.random.default_rng(11)
    tgt = np.array([0.0, 40.0])  # 40 m east of the observer's line (east = 0)
    tr = TargetTracker(EstimatorConfig())
    for k in range(100):
        obs = (-50.0 + 10.0 * k * DT, 0.0)
        z = math.hypot(obs[0] - tgt[0], obs[1] - tgt[1]) + rng.normal(0.0, 1.0)
        e = tr.process(RangeMeasurement(k * DT, z), (*obs, 0.0)).estimate
    assert tr.mode == "ring"  # not collapsed: the path never turned
    # the estimate is a hypothesis on the ring (with unknown velocity a straight path leaves more
    # than the mirror open), not the mean of the mirror pair, which lies near the observer's line
    est_range = math.hypot(e.position[0] - obs[0], e.position[1] - obs[1])
    assert abs(est_range - math.hypot(*(np.array(obs) - tgt))) < 3.0
    assert abs(e.position[1]) > 20.0
    assert not e.converged  # the mixture covariance carries the other modes


def test_a_bank_is_never_converged_only_the_filter_it_collapses_to() -> None:
    """`converged` (what the service's `tracking` state waits for) needs one filter: a bank whose
    mixture sigma is under `converged_radius` has still not ruled out the mirror its path leaves open
    (PX4 prior flight seed 1 reported `tracking` for 4.6 s 10-13 m off, docs/real-firmware.md). The
    straight leg above with a radius so large that every sigma is under it: not converged while the
    bank runs; once the observer turns and the bank collapses, converged."""
    rng = np.random.default_rng(11)
    tgt = np.array([0.0, 40.0])
    tr = TargetTracker(EstimatorConfig(converged_radius=1000.0))
    obs, t = np.array([-50.0, 0.0]), 0.0
    heading, turned = 0.0, []
    for k in range(400):
        t = k * DT
        if k >= 100:  # turn towards the target's side at 0.3 rad/s, then keep circling
            heading += 0.3 * DT
        z = float(np.hypot(*(obs - tgt))) + rng.normal(0.0, 1.0)
        e = tr.process(RangeMeasurement(t, z), (*obs, 0.0)).estimate
        assert e is not None and e.position_sigma_m < 1000.0
        if tr.mode == "ring":
            assert not e.converged, t
        else:
            turned.append(e.converged)
        obs = obs + 10.0 * DT * np.array([math.cos(heading), math.sin(heading)])
    assert turned and all(turned[-10:])  # collapsed, and the single filter is converged


@pytest.mark.parametrize("sigma_v", [0.0, 1.0, VELOCITY_SPLIT_SIGMA, 5.0, 10.0, 20.0])
def test_velocity_split_is_a_gaussian_sum_of_the_prior(sigma_v: float) -> None:
    """(S1)-(S2): symmetric means spaced 2 s, weights summing to 1, the sum's variance within 25% of
    the prior's (the tails beyond 2 sigma are cut); a prior no wider than VELOCITY_SPLIT_SIGMA is one
    component, unchanged (a known velocity, sigma 0, too: it divided by zero)."""
    c, s, logw = velocity_split(sigma_v)
    w = np.exp(logw)
    assert w.sum() == pytest.approx(1.0) and np.allclose(c, -c[::-1]) and np.allclose(w, w[::-1])
    if sigma_v <= VELOCITY_SPLIT_SIGMA:
        assert (c.tolist(), s, w.tolist()) == ([0.0], sigma_v, [1.0])
        return
    assert s == VELOCITY_SPLIT_SIGMA and np.allclose(np.diff(c), 2.0 * s)
    assert 0.75 * sigma_v**2 <= s * s + float(w @ c**2) <= sigma_v**2


def test_a_hypothesis_on_the_observer_does_not_vouch_for_a_range() -> None:
    """A ring hypothesis exactly at the observer (range model undefined there) does not pass an
    outlier through the bank's gate: the gate is the other hypotheses' (it read NIS 0 there, so any
    range was accepted), as a single RangeEKF gates it."""
    bank = RingBank(EstimatorConfig(range_geometry="horizontal"), 50.0, 1.0, 0.0, (0.0, 0.0, 0.0))
    bank.x[0, :2] = (3.0, 4.0)  # one hypothesis on the observer below
    accepted, best_nis, _ = bank.process(500.0, 1.0, (3.0, 4.0, 0.0), 0.1, gate=15.0)
    assert not accepted and best_nis > 15.0, best_nis


def test_ring_bank_collapses_only_once_it_is_converged() -> None:
    """Weight near the best hypothesis counts every hypothesis within 3 sigma of it: two hypotheses
    10 m apart with 5 m of sigma each are one cluster to that rule, but not a converged estimate
    (ring-start seed 0 run 188 collapsed onto the wrong one and stayed 3-4 m off; RingBank.collapsed)."""
    cfg = EstimatorConfig()
    bank = RingBank(cfg, 50.0, 1.0, 0.0, (0.0, 0.0, 0.0))
    for k in range(1, 60):  # a path that turned: the mirror rules are met
        a = 0.05 * k
        bank.path.add((20.0 * math.sin(a), 20.0 * (1.0 - math.cos(a))))
    assert bank.path_deviation() >= cfg.init.ring_min_path_deviation
    assert bank.path.turn() >= cfg.init.ring_min_turn
    p = np.diag([25.0, 25.0, 1.0, 1.0])
    bank.x = np.array([[50.0, 0.0, 1.0, 0.0], [50.0, 10.0, 1.0, 0.0]])
    bank.P = np.array([p, p])
    bank.logw = np.log([0.6, 0.4])
    assert bank.collapsed() is None  # one cluster by weight, 5.9 m of mixture sigma
    bank.P = np.array([p / 25.0, p / 25.0])
    bank.x[1, :2] = (50.0, 1.0)
    single = bank.collapsed()
    assert single is not None and single.x[1] == 0.0  # converged: the best hypothesis goes on


class _ReferenceBank:
    """The ring bank as a list of RangeEKF objects, one predict / innovation / update per
    hypothesis (the code RingBank had before it was vectorised): the reference it must match."""

    def __init__(self, cfg: EstimatorConfig, z: float, sigma: float, t: float,
                 obs: tuple[float, float]) -> None:
        n = cfg.init.ring_hypotheses
        sigma_t = cfg.init.ring_spacing_sigma * 2.0 * math.pi * z / n
        self.filters = []
        for i in range(n):
            th = 2.0 * math.pi * i / n
            u = np.array([math.cos(th), math.sin(th)])
            tn = np.array([-u[1], u[0]])
            p0 = np.zeros((4, 4))
            p0[:2, :2] = sigma**2 * np.outer(u, u) + sigma_t**2 * np.outer(tn, tn)
            p0[2, 2] = p0[3, 3] = cfg.init.ring_velocity_sigma**2
            x0 = np.array([obs[0] + z * u[0], obs[1] + z * u[1], 0.0, 0.0])
            self.filters.append(RangeEKF(x0, p0, t, cfg.q, False, cfg.iterations))
        self.logw = np.full(n, -math.log(n))
        self.prune = math.log(cfg.init.ring_prune_weight)

    def split(self, obs: tuple[float, float, float]) -> None:
        """(S3), one filter at a time: N(m, P) along g = P a / sigma, a = [0, 0, t] the tangential
        velocity about obs, into velocity_split's components (scaled by 1 / sigma)."""
        filters, logw = [], []
        for f, lw in zip(self.filters, self.logw, strict=True):
            rel = f.x[:2] - np.array(obs[:2])
            tn = np.array([-rel[1], rel[0]]) / math.hypot(*rel)
            a = np.concatenate([[0.0, 0.0], tn])
            sigma = math.sqrt(a @ f.P @ a)
            g = f.P @ a / sigma
            c, s, lws = velocity_split(sigma)
            for cj, lj in zip(c, lws, strict=True):
                if len(c) == 1:
                    filters.append(f)
                    logw.append(lw)
                    continue
                pj = f.P - (1.0 - (s / sigma) ** 2) * np.outer(g, g)
                fj = RangeEKF(f.x + cj / sigma * g, pj, f.time_s, f.q, False, f.iterations)
                fj.kf.x, fj.kf.P = f.x + cj / sigma * g, 0.5 * (pj + pj.T)
                filters.append(fj)
                logw.append(lw + lj)
        self.filters, self.logw = filters, np.array(logw)

    def process(self, z: float, sigma: float, obs: tuple[float, float, float], t: float,
                gate: float) -> tuple[bool, float]:
        for f in self.filters:
            f.predict(t)
        nis = np.array([f.innovation(z, sigma, obs)[2] for f in self.filters])
        best_nis = float(np.nanmin(nis)) if np.isfinite(nis).any() else math.inf
        if not best_nis <= gate:
            return False, best_nis
        loglik = np.array([f.update(z, sigma, obs)[2] for f in self.filters])
        logw = self.logw + loglik
        logw -= logw.max()
        logw -= math.log(np.exp(logw).sum())
        keep = logw >= self.prune
        keep[int(np.argmax(logw))] = True
        self.filters = [f for f, k in zip(self.filters, keep, strict=True) if k]
        logw = logw[keep]
        self.logw = logw - math.log(np.exp(logw).sum())
        return True, best_nis

    def estimate(self, t: float, best: int) -> tuple[np.ndarray, np.ndarray]:
        w = np.exp(self.logw)
        states = [f.predicted(t) for f in self.filters]
        xb = states[best][0]
        p = np.zeros((4, 4))
        for wi, (x, pi) in zip(w, states, strict=True):
            d = x - xb
            p += wi * (pi + np.outer(d, d))
        return xb, 0.5 * (p + p.T)


@pytest.mark.parametrize(("iterations", "velocity_sigma"), [(1, 10.0), (3, 10.0), (1, 3.0)])
def test_vectorised_ring_bank_matches_per_hypothesis_filters(iterations: int, velocity_sigma: float) -> None:
    """RingBank runs all hypotheses as (N, 4) / (N, 4, 4) arrays; on the same ranges (a straight leg,
    then a turn; an outlier every 25th range that every hypothesis gates out; uneven dt) it must give
    the states, covariances, weights, pruning, NIS and estimate of one RangeEKF per hypothesis; once
    the observer sits exactly on a hypothesis (h = 0: no update, weight -> 0). After the first range
    both banks split the velocity (RingBank.split_velocity, as the tracker does once the observer
    moves): the default 10 m/s into 5 components per hypothesis; 3 m/s is not split."""
    cfg = EstimatorConfig(q=0.05, iterations=iterations,
                          init=InitConfig(ring_velocity_sigma=velocity_sigma))
    gate = chi2_1_quantile(cfg.gate_probability)
    rng = np.random.default_rng(5)
    tgt, vt = np.array([30.0, 45.0]), np.array([1.5, -0.8])
    obs = np.array([0.0, 0.0])
    z0 = math.hypot(*(obs - tgt))
    new = RingBank(cfg, z0, 1.0, 0.0, (0.0, 0.0, 0.0))
    ref = _ReferenceBank(cfg, z0, 1.0, 0.0, (0.0, 0.0, 0.0))
    t, heading, sizes, rejected = 0.0, 0.0, set(), 0
    for k in range(1, 150):
        dt = 0.1 if k % 7 else 0.25
        t += dt
        heading += (0.0 if k < 40 else 0.6) * dt
        obs = obs + 10.0 * dt * np.array([math.cos(heading), math.sin(heading)])
        if k == 1:  # the observer exactly on hypothesis 0 (velocity 0): h = 0, its update is skipped
            obs = new.x[0, :2].copy()
        tgt = tgt + vt * dt
        z = math.hypot(*(obs - tgt)) + rng.normal(0.0, 1.0) + (80.0 if k % 25 == 0 else 0.0)
        o = (float(obs[0]), float(obs[1]), 0.0)
        if k == 2:  # the velocity split, from a moved observer (at k = 1 it sits on hypothesis 0)
            before = len(new)
            new.split_velocity(o)
            ref.split(o)
            k_split = 5 if velocity_sigma > VELOCITY_SPLIT_SIGMA else 1
            assert len(new) == len(ref.filters) == before * k_split
            np.testing.assert_allclose(new.logw, ref.logw, rtol=1e-12, atol=1e-12)
        a = new.process(z, 1.0, o, t, gate)
        b = ref.process(z, 1.0, o, t, gate)
        assert a[0] == b[0] and a[1] == pytest.approx(b[1], rel=1e-9, abs=1e-9)
        rejected += not a[0]
        assert len(new) == len(ref.filters)
        sizes.add(len(new))
        np.testing.assert_allclose(new.x, [f.x for f in ref.filters], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(new.P, [f.P for f in ref.filters], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(new.logw, ref.logw, rtol=1e-9, atol=1e-9)
        # the best hypothesis: a mirror pair has equal weights (to rounding) on the straight leg, so
        # either may be the argmax; it must be one of the heaviest, and the estimate the same about it
        best_i = new.best_index()
        assert ref.logw[best_i] >= ref.logw.max() - 1e-9
        for te in (t, t + 0.3):
            xe, pe = new.estimate(te)
            xr, pr = ref.estimate(te, best_i)
            np.testing.assert_allclose(xe, xr, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(pe, pr, rtol=1e-9, atol=1e-9)
        best = new.best()
        assert best.health(1e4) == ref.filters[best_i].health(1e4) == new.health(1e4)
        np.testing.assert_array_equal(best.x, new.x[best_i])  # the bank's own numbers
        np.testing.assert_array_equal(best.P, new.P[best_i])
        assert best.time_s == t and not best.second_order
    assert rejected >= 4  # the outliers were gated
    assert len(sizes) > 3 and min(sizes) < cfg.init.ring_hypotheses  # pruning happened, in steps


def test_tracker_update_is_frozen() -> None:
    u = _started_tracker().process(RangeMeasurement(0.1, 40.0), (40.0, 1.0, 0.0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        u.accepted = False  # type: ignore[misc]


# --- the prior bank (initiator.prior_is_nonlinear (A0), prior_arc (A1)-(A3)) -------------------


def test_prior_is_a_bank_only_when_the_range_ring_curves_over_it() -> None:
    """(A0): (3 s)^2 / (2 d) against the range noise. 15 m at 80 m (slow-observer-crossing) and 10 m
    at 54 m (paper.yaml) are banks; 2 m at 40 m is one EKF."""
    from rangeloc_mav.estimation.initiator import prior_is_nonlinear

    def wide(sigma: float, d: float, sigma_r: float = 1.0) -> bool:
        return prior_is_nonlinear(InitConfig(mode="prior", position=(d, 0.0), position_sigma=sigma),
                                  (0.0, 0.0, 0.0), sigma_r)

    assert wide(15.0, 80.0) and wide(10.0, 54.0)
    assert not wide(2.0, 40.0)
    assert wide(3.0, 40.0, 1.0) and not wide(3.0, 40.0, 2.0)  # 81 against 80 and 160: the boundary


def test_prior_bank_spans_the_priors_disc_and_is_weighted_by_it() -> None:
    """(A1)-(A3): the hypotheses' bearings cover exactly the 3-sigma disc's (asin(3 s / d) either
    side), each on the range ring, the one nearest the prior's mean heaviest, with the prior's
    velocity; inside the disc, the whole ring."""
    from rangeloc_mav.estimation.initiator import PRIOR_ARC_HYPOTHESES, prior_arc

    obs = (10.0, -5.0, 0.0)
    init = InitConfig(mode="prior", position=(10.0 + 80.0, -5.0 + 0.0), position_sigma=15.0,
                      velocity=(1.0, -2.0), velocity_sigma=2.0)
    angles, _n = prior_arc(init, obs)
    assert len(angles) == PRIOR_ARC_HYPOTHESES
    half = math.asin(45.0 / 80.0)
    assert min(angles) == pytest.approx(-half) and max(angles) == pytest.approx(half)
    cfg = EstimatorConfig(init=init)
    bank = RingBank(cfg, 78.0, 1.0, 0.0, obs, around_prior=True)
    r = np.hypot(bank.x[:, 0] - obs[0], bank.x[:, 1] - obs[1])
    np.testing.assert_allclose(r, 78.0, atol=1e-9)
    np.testing.assert_allclose(bank.x[:, 2:], np.tile([1.0, -2.0], (len(bank), 1)))
    np.testing.assert_allclose(bank.P[:, 2, 2], 4.0)
    w = bank.weights
    assert w.sum() == pytest.approx(1.0)
    assert bank.best_index() == PRIOR_ARC_HYPOTHESES // 2  # the bearing of the prior's mean
    assert w[0] == pytest.approx(w[-1]) and w[0] < 0.05 * w.max()  # 3 sigma out: exp(-4.5) ~ 0.01
    # the estimate is the mixture's mean, not the best hypothesis: between the ring and the chord
    x, p = bank.estimate()
    best = bank.best_index()
    assert x[0] - obs[0] < 78.0 and math.hypot(x[0] - bank.x[best, 0], x[1] - bank.x[best, 1]) > 0.5
    # each hypothesis' tangential sigma is ring_spacing_sigma of the arc spacing (the ring's rule)
    step = 2.0 * half / (PRIOR_ARC_HYPOTHESES - 1)
    t = np.array([-math.sin(angles[best]), math.cos(angles[best])])
    assert math.sqrt(t @ bank.P[best, :2, :2] @ t) == pytest.approx(init.ring_spacing_sigma * 78.0 * step)
    assert math.sqrt(p[0, 0] + p[1, 1]) > 5.0  # the arc's spread is in the covariance
    inside = dataclasses.replace(init, position=(obs[0] + 30.0, obs[1]))
    angles, n = prior_arc(inside, obs)
    assert len(angles) == init.ring_hypotheses and n == init.ring_hypotheses


def test_prior_bank_uses_the_prior_and_collapses_after_the_turn() -> None:
    """A stationary target 60 m from an observer on a 100 m circle at 10 m/s (0.1 rad/s), noise-free
    ranges, prior 15 m off. The prior bank is within 1 m by 5 s, where a ring bank on the same ranges
    is 81 m off (the prior's information); it collapses as a ring does, once the path has turned
    ring_min_turn (1 rad, 10 s: a mirror across the path can lie inside the prior), at 10.1 s."""
    tgt = (60.0, 0.0)

    def path(t: float) -> tuple[float, float, float]:
        return (100.0 * (1.0 - math.cos(0.1 * t)), -40.0 + 100.0 * math.sin(0.1 * t), 0.0)

    flown = {}
    for mode in ("prior", "ring"):
        init = InitConfig(mode=mode, position=(tgt[0] + 9.0, tgt[1] + 12.0), position_sigma=15.0,
                          velocity_sigma=0.5)
        tr = TargetTracker(EstimatorConfig(init=init, q=1e-4, range_geometry="horizontal"))
        errors, collapsed = [], None
        for k in range(200):
            o = path(0.1 * k)
            u = tr.process(RangeMeasurement(0.1 * k, math.hypot(tgt[0] - o[0], tgt[1] - o[1])), o)
            if k == 0:
                assert tr.mode == "ring" and tr.bank.around_prior == (mode == "prior")
            if collapsed is None and tr.mode == "ekf":
                collapsed = 0.1 * k
            errors.append(math.hypot(u.estimate.position[0] - tgt[0], u.estimate.position[1] - tgt[1]))
        assert tr.reinitialisations == 0
        flown[mode] = (errors[50], errors[-1], collapsed)
    at5, final, collapsed = flown["prior"]
    assert at5 < 1.0 and final < 0.5, flown
    assert collapsed is not None and 9.9 <= collapsed < 12.0, flown
    assert flown["ring"][0] > 20.0, flown  # the test can fail: without the prior, no bearing at 5 s


def test_prior_bank_collapse_re_solves_the_priors_batch() -> None:
    """A prior bank that collapses within COLLAPSE_BATCH_S of its start continues as a single EKF
    start would: the batch over the configured prior and every range since the start (the first one
    included), refining until batch_window, then dropped. A 15 m/s observer turning at 0.6 rad/s,
    1 m range noise: collapsed at 3.0 s with 31 ranges, 0.8 m off."""
    tgt = (60.0, 10.0)

    def path(t: float) -> tuple[float, float, float]:
        return (25.0 * math.sin(0.6 * t), 25.0 * (1.0 - math.cos(0.6 * t)), 0.0)

    init = InitConfig(mode="prior", position=(70.0, -2.0), position_sigma=15.0, velocity_sigma=0.5)
    tr = TargetTracker(EstimatorConfig(init=init, q=1e-4, range_geometry="horizontal"))
    rng = np.random.default_rng(1)
    collapsed = None
    for k in range(70):
        t = 0.1 * k
        o = path(t)
        z = math.hypot(tgt[0] - o[0], tgt[1] - o[1]) + rng.normal(0.0, 1.0)
        u = tr.process(RangeMeasurement(t, z), o)
        if collapsed is None and tr.mode == "ekf":
            collapsed = t
            batch = tr._batch  # the prior start's batch, not the ring's 5 m window about the survivor
            assert batch is not None and batch.t0 == 0.0 and len(batch) == tr.accepted
            np.testing.assert_allclose(batch.x0[:2], init.position)
    assert collapsed is not None and collapsed < 5.0
    assert tr._batch is None  # dropped after batch_window (5 s)
    assert tr.reinitialisations == 0
    # within twice its own position sigma (sqrt of the trace; P(error > 2 sigma) ~ 2% in 2-D):
    # 1.03 m off with a 1.58 m sigma at 6.9 s (0.99 m before the learned noise settled, noise.py (N6))
    e = u.estimate
    error = math.hypot(e.position[0] - tgt[0], e.position[1] - tgt[1])
    assert error < 2.0 * math.sqrt(e.covariance[0, 0] + e.covariance[1, 1]), error


def test_a_first_range_the_prior_rules_out_starts_no_prior_bank() -> None:
    """An outlier first range (300 m; the target is 80 m out, inside the prior): its ring would put
    every hypothesis of a prior bank where the prior says the target is not, and the good ranges
    after it would be rejected until a ring restart (219 m off before the fix). The prior EKF's gate
    rejects it and the single EKF tracks from the next range (0.24 m at 5 s, no restart)."""
    tgt = (80.0, 5.0)

    def path(t: float) -> tuple[float, float, float]:
        return (30.0 * math.sin(0.3 * t), 30.0 * (1.0 - math.cos(0.3 * t)), 0.0)

    init = InitConfig(mode="prior", position=(80.0, 0.0), position_sigma=15.0)
    tr = TargetTracker(EstimatorConfig(init=init, range_geometry="horizontal"))
    u = tr.process(RangeMeasurement(0.0, 300.0), path(0.0))
    assert not u.accepted and tr.mode == "ekf"
    for k in range(1, 51):
        o = path(0.1 * k)
        u = tr.process(RangeMeasurement(0.1 * k, math.hypot(tgt[0] - o[0], tgt[1] - o[1])), o)
    assert tr.reinitialisations == 0
    assert math.hypot(u.estimate.position[0] - tgt[0], u.estimate.position[1] - tgt[1]) < 1.0
