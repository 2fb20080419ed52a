"""The target model set (estimation/model_set.py): the configured q and a steadier one, the one whose
ranges fit better leads, and the other runs beside the hot path without changing any result."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rangeloc_mav.config import EstimatorConfig
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.estimation.model_set import LOW_Q_FACTOR, TargetModelSet
from rangeloc_mav.estimation.tracker import GATE_REASON

DT = 0.1
CONFIG = EstimatorConfig(q=0.05, sigma_r=1.0, range_geometry="horizontal")


def _observer(t: float) -> tuple[float, float, float]:
    """A 60 m circle at 0.2 rad/s about the origin: the bearing to the target keeps changing."""
    return (60.0 * math.cos(0.2 * t), 60.0 * math.sin(0.2 * t), 0.0)


def _straight(t: float) -> tuple[float, float]:
    return (1.0 * t, 0.5 * t)


def _turning(t: float) -> tuple[float, float]:
    """As _straight until 30 s, then 3 m/s east: a 2.8 m/s velocity change."""
    if t <= 30.0:
        return _straight(t)
    n, e = _straight(30.0)
    return (n, e + 3.0 * (t - 30.0))


def _fly(models: TargetModelSet, target, until: float, catch_up: bool = True, outlier_at: float | None = None,
         seed: int = 7) -> list[tuple[float, int, float]]:
    """Ranges every DT with 1 m noise; returns (t, the model that made the update, error of the
    estimate) per range."""
    noise = np.random.default_rng(seed).normal(0.0, 1.0, round(until / DT) + 1)
    out = []
    for k in range(round(until / DT) + 1):
        t = k * DT
        o, p = _observer(t), target(t)
        z = math.hypot(p[0] - o[0], p[1] - o[1]) + noise[k]
        if outlier_at is not None and abs(t - outlier_at) < 1e-9:
            z += 60.0
        up = models.process(RangeMeasurement(t, z), o)
        lead = models.lead
        if catch_up:
            models.catch_up()
        est = up.estimate
        err = math.nan if est is None else math.hypot(est.position[0] - p[0], est.position[1] - p[1])
        out.append((t, lead, err))
    return out


def test_a_target_that_goes_straight_is_tracked_with_the_steadier_model() -> None:
    models = TargetModelSet(CONFIG)
    trace = _fly(models, _straight, 40.0)
    print(f"steady model leads {np.mean([lead for _, lead, _ in trace]):.0%} of the ranges; "
          f"score of the configured model {models.scores[0] - models.scores[1]:+.1f} nats")
    assert all(lead == 1 for _, lead, _ in trace) and models.switches == 0
    assert models.lead == 1 and models.q == pytest.approx(CONFIG.q * LOW_Q_FACTOR)
    est = models.estimate()
    assert est is not None and est.target_q == pytest.approx(CONFIG.q * LOW_Q_FACTOR)
    assert trace[-1][2] < 3.0


def test_a_manoeuvre_hands_the_estimate_back_to_the_configured_model() -> None:
    models = TargetModelSet(CONFIG)
    trace = _fly(models, _turning, 45.0)
    assert [lead for t, lead, _ in trace if 25.0 <= t <= 30.0] == [1] * 51  # steady before the turn
    back = next(t for t, lead, _ in trace if t > 30.0 and lead == 0)
    print(f"configured model leads again {back - 30.0:.1f} s after the turn; at 45 s {trace[-1][2]:.2f} m")
    assert back - 30.0 < 5.0
    assert trace[-1][1] == 0 and trace[-1][2] < 3.0


def test_the_other_model_beside_the_hot_path_changes_nothing() -> None:
    """catch_up() after every range (the service, after the command has left) or never (process()
    does it first): the same leaders, the same estimates, to the bit."""
    a, b = TargetModelSet(CONFIG), TargetModelSet(CONFIG)
    ta, tb = _fly(a, _turning, 40.0, catch_up=True), _fly(b, _turning, 40.0, catch_up=False)
    assert [x[1] for x in ta] == [x[1] for x in tb] and {x[1] for x in ta} == {0, 1}
    assert [x[2] for x in ta] == [x[2] for x in tb]
    b.catch_up()
    assert a.scores == b.scores and a.switches == b.switches >= 1


def test_counters_are_the_leaders_counted_once() -> None:
    """An outlier both models reject is one rejection; a switch is neither a start nor a restart."""
    models = TargetModelSet(CONFIG)
    _fly(models, _turning, 40.0, outlier_at=25.0)
    assert models.rejections_by_reason.get(GATE_REASON) == 1 and models.rejected == 1
    assert models.accepted == round(40.0 / DT) + 1 - 1
    assert models.switches >= 1 and models.starts == 1 and models.reinitialisations == 0


def test_the_steady_estimate_claims_only_what_the_configured_q_allows() -> None:
    """(M3): while the steadier model leads, the estimate is its state with the configured model's
    covariance widened by their difference (issue 3's NEES runs check that it is consistent)."""
    models = TargetModelSet(CONFIG)
    _fly(models, _straight, 40.0)
    est, configured, steady = models.estimate(), models.models[0].estimate(), models.models[1].estimate()
    assert models.lead == 1 and est is not None and configured is not None and steady is not None
    assert est.position == steady.position and est.velocity == steady.velocity
    d = np.subtract([*steady.position, *steady.velocity], [*configured.position, *configured.velocity])
    np.testing.assert_allclose(est.covariance, configured.covariance + np.outer(d, d), rtol=1e-12)
    print(f"position sigma: steady model {steady.position_sigma_m:.3f} m, configured "
          f"{configured.position_sigma_m:.3f} m, the estimate {est.position_sigma_m:.3f} m")
    assert steady.position_sigma_m < 0.9 * configured.position_sigma_m <= est.position_sigma_m


def test_the_widening_holds_converged_back_on_the_hot_path_too() -> None:
    """(M3)'s sigma decides `converged`: with converged_radius between the steadier model's own sigma
    (0.87 m) and the widened one (2.21 m), the steadier model alone is converged and the estimate is
    not. The hot path's estimate (process() before catch_up(): the configured model predicted) is
    widened too."""
    models = TargetModelSet(dataclasses.replace(CONFIG, converged_radius=1.5))
    _fly(models, _straight, 39.9)
    o, p = _observer(40.0), _straight(40.0)
    up = models.process(RangeMeasurement(40.0, math.hypot(p[0] - o[0], p[1] - o[1])), o)
    hot, steady = up.estimate, models.models[1].estimate()
    assert models.lead == 1 and hot is not None and steady is not None
    assert steady.converged and steady.position_sigma_m < 1.5 < hot.position_sigma_m and not hot.converged
    models.catch_up()
    logged = models.estimate()
    assert logged is not None and not logged.converged and logged.position_sigma_m > 1.5
    loose = TargetModelSet(CONFIG)  # converged_radius 3 m: the widened sigma is inside it
    _fly(loose, _straight, 40.0)
    est = loose.estimate()
    assert est is not None and est.converged


def test_the_clock_going_back_restarts_both_models_and_the_steadier_one_leads() -> None:
    """Both models start on the same range: the scores start again and the steadier model leads,
    as at the first range; one re-initialisation, one more start."""
    models = TargetModelSet(CONFIG)
    _fly(models, _turning, 45.0)
    assert models.lead == 0 and models.starts == 1 and models.reinitialisations == 0
    o, p = _observer(5.0), _turning(5.0)
    models.process(RangeMeasurement(5.0, math.hypot(p[0] - o[0], p[1] - o[1])), o)
    models.catch_up()
    assert models.lead == 1 and models.scores == [0.0, 0.0]
    assert models.starts == 2 and models.reinitialisations == 1


def _dash(t: float) -> tuple[float, float]:
    """As _straight, but a 10 m/s dash east from 20 to 23 s."""
    n, e = _straight(t)
    return (n, e + 10.0 * min(max(t - 20.0, 0.0), 3.0))


def test_a_switch_onto_a_track_restarted_while_following_is_a_restart() -> None:
    """The dash makes the steadier model fit badly while the configured one leads: it restarts on
    its own, and leads again later. That switch is a new track to whoever reads the estimate:
    counted as a re-initialisation and a start, and the next update says so."""
    models = TargetModelSet(CONFIG)
    noise = np.random.default_rng(7).normal(0.0, 1.0, 801)
    reasons, flagged, counted = [], set(), set()
    for k in range(801):
        t = k * DT
        o, p = _observer(t), _dash(t)
        r0 = models.reinitialisations
        up = models.process(RangeMeasurement(t, math.hypot(p[0] - o[0], p[1] - o[1]) + noise[k]), o)
        r1 = models.reinitialisations
        models.catch_up()
        if up.reinitialised:
            flagged.add(k)
        if r1 > r0:  # the leader's own restart
            counted.add(k)
        if models.reinitialisations > r1:  # a switch onto a restarted track: the next update says so
            counted.add(k + 1)
            reasons.append(models.last_reinit_reason)
    print(f"{models.switches} switches, re-initialisations {models.reinitialisations}: {reasons}")
    assert reasons and all(r.startswith("target model switched to a track restarted") for r in reasons)
    assert counted <= flagged  # each one reported (an inflation is reported too, not counted)
    assert models.starts == 1 + models.reinitialisations


def test_a_gated_range_costs_both_models_alike() -> None:
    """TrackerUpdate.loglik clips the NIS at the gate: a 60 m outlier moves the score difference by
    less than a normal range does at most, not by thousands of nats."""
    models = TargetModelSet(CONFIG)
    _fly(models, _straight, 24.9)
    before = models.scores[0] - models.scores[1]
    o, p = _observer(25.0), _straight(25.0)
    models.process(RangeMeasurement(25.0, math.hypot(p[0] - o[0], p[1] - o[1]) + 60.0), o)
    models.catch_up()
    change = abs((models.scores[0] - models.scores[1]) - before * math.exp(-DT / 10.0))
    print(f"score difference moved by {change:.2f} nats on the outlier")
    assert change < 2.0
