"""Information metrics: cumulative FIM (Eq. 4), one-step det (Eq. 5), PCRLB recursion."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rangeloc_mav.guidance import FisherAccumulator, PosteriorCRLB, one_step_det, pcrlb_series

EPS = np.finfo(float).eps
points = st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)).filter(lambda p: math.hypot(*p) > 1e-3)
sigmas = st.floats(0.01, 10.0)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.lists(points, min_size=1, max_size=40), sigmas)
def test_fim_det_never_decreases(rels, sigma) -> None:
    fim = FisherAccumulator()
    last = fim.det
    for r in rels:
        fim.add(r, sigma)
        trace = float(np.trace(fim.matrix))
        # Exactly non-decreasing in reals; a*c - b^2 in floats is good to a few eps * trace^2.
        assert fim.det >= last - 8 * EPS * trace * trace
        last = fim.det
    assert fim.count == len(rels)


def test_fim_matrix_is_eq_4() -> None:
    fim = FisherAccumulator()
    for eta in (0.3, 1.2, -2.0):
        fim.add((5.0 * math.cos(eta), 5.0 * math.sin(eta)), 2.0)
    expected = sum(
        np.array([[math.cos(e) ** 2, math.sin(2 * e) / 2], [math.sin(2 * e) / 2, math.sin(e) ** 2]]) / 4.0
        for e in (0.3, 1.2, -2.0)
    )
    np.testing.assert_allclose(fim.matrix, expected, rtol=0, atol=1e-15)
    assert fim.det == pytest.approx(float(np.linalg.det(expected)), rel=1e-12)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(points, points, sigmas)
def test_one_step_det_is_two_measurement_fim_det(a, b, sigma) -> None:
    fim = FisherAccumulator()
    fim.add(a, sigma)
    fim.add(b, sigma)
    d = one_step_det(a, b, sigma)
    assert d == pytest.approx(fim.det, rel=1e-9, abs=16 * EPS * float(np.trace(fim.matrix)) ** 2)
    ea, eb = math.atan2(a[1], a[0]), math.atan2(b[1], b[0])
    assert d == pytest.approx(math.sin(eb - ea) ** 2 / sigma**4, rel=1e-9, abs=1e-12 / sigma**4)


def test_metric_input_errors() -> None:
    with pytest.raises(ValueError, match="rel_pos is zero"):
        FisherAccumulator().add((0.0, 0.0), 1.0)
    with pytest.raises(ValueError, match="sigma_r"):
        FisherAccumulator().add((1.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="rel_pos must be finite"):
        one_step_det((math.nan, 0.0), (1.0, 0.0), 1.0)
    with pytest.raises(ValueError, match="P0 must be symmetric positive definite"):
        PosteriorCRLB(np.zeros((4, 4)), 0.1, 1.0)
    with pytest.raises(ValueError, match="dt must be finite and >= 0"):
        PosteriorCRLB(np.eye(4), 0.1, 1.0).step(-1.0, (1.0, 0.0))
    with pytest.raises(ValueError, match=r"shape \(N, 2\) or \(N, 3\)"):
        pcrlb_series(np.zeros((3, 4)), 0.1, np.eye(4), 0.1, 1.0)


P0 = np.diag([100.0, 100.0, 4.0, 4.0])


def test_pcrlb_hand_computed_one_step() -> None:
    """One step from a diagonal prior, range along north.

    Predicted north variance a = p + v dt^2 + q dt^3/3 (the same for east); the range adds
    1/sigma^2 to north only, and north is uncorrelated with east, so the position block after
    the step is diag(a sigma^2/(a + sigma^2), a).
    """
    p, v, q, dt, sigma = 100.0, 4.0, 0.5, 0.2, 2.0
    a = p + v * dt**2 + q * dt**3 / 3.0
    expected = math.sqrt(a * sigma**2 / (a + sigma**2) + a)
    crlb = PosteriorCRLB(np.diag([p, p, v, v]), q, sigma)
    assert crlb.position_rmse_bound == pytest.approx(math.sqrt(2 * p), rel=1e-12)
    assert crlb.step(dt, (30.0, 0.0)) == pytest.approx(expected, rel=1e-12)
    assert pcrlb_series([(30.0, 0.0)], [dt], np.diag([p, p, v, v]), q, sigma)[0] == pytest.approx(
        expected, rel=1e-12
    )


def _circle(n: int, dt: float) -> np.ndarray:
    t = np.arange(n) * dt
    return np.column_stack((50.0 * np.cos(0.5 * t), 50.0 * np.sin(0.5 * t)))


def test_pcrlb_decreases_on_an_observable_orbit() -> None:
    rel = _circle(200, 0.1)
    b = pcrlb_series(rel, 0.1, P0, 0.0, 1.0)
    assert b[0] < math.sqrt(200.0)
    assert np.all(np.diff(b) <= 1e-12)  # q = 0: information only accumulates
    assert b[-1] < 0.2 * b[0]


def test_pcrlb_straight_radial_path_stays_ambiguous() -> None:
    """Ranges from one bearing only: the cross-range variance is never reduced below its prior."""
    rel = np.column_stack((np.linspace(100.0, 50.0, 100), np.zeros(100)))
    crlb = PosteriorCRLB(P0, 0.0, 1.0)
    for r in rel:
        crlb.step(0.0, r)  # dt = 0: no motion, so the prior's east variance is untouched
    assert crlb.position_rmse_bound >= 10.0 - 1e-9


def test_series_matches_information_form() -> None:
    """pcrlb_series (covariance/Joseph form) and PosteriorCRLB (information form) agree."""
    rng = np.random.default_rng(3)
    rel = _circle(150, 0.1) + rng.normal(0.0, 1.0, (150, 2))
    dts = rng.uniform(0.05, 0.2, 150)
    dts[0] = 0.0
    series = pcrlb_series(rel, dts, P0, 0.3, 0.5)
    crlb = PosteriorCRLB(P0, 0.3, 0.5)
    steps = np.array([crlb.step(d, r) for d, r in zip(dts, rel, strict=True)])
    np.testing.assert_allclose(series, steps, rtol=1e-7)
