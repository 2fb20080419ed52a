"""The 3-D range model (estimation/range_model.py) and the tracker right above or beside the target."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rangeloc_mav.config import EstimatorConfig, InitConfig
from rangeloc_mav.estimation.ekf import RangeEKF
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.estimation.range_model import (
    geometry,
    range_sigma,
    ring_radius,
    second_order_terms,
    slant_range,
)
from rangeloc_mav.estimation.tracker import TargetTracker


def test_geometry_and_slant_range() -> None:
    assert geometry((10.0, 20.0, -15.0), 0.0) == (10.0, 20.0, 15.0)  # 15 m above a ground target
    assert geometry((10.0, 20.0, -15.0), -15.0) == (10.0, 20.0, 0.0)  # a target at our altitude
    assert slant_range(3.0, 4.0, 12.0) == pytest.approx(13.0)
    for dn, de in ((3.1, -4.7), (1e-3, 250.0), (-77.7, 0.2)):
        assert slant_range(dn, de, 0.0) == math.hypot(dn, de)  # the plane: bit for bit


def test_range_sigma_folds_the_target_altitude_along_the_line_of_sight() -> None:
    assert range_sigma(1.0, 50.0, 0.0, 2.0) == 1.0
    assert range_sigma(1.0, 50.0, 15.0, 0.0) == 1.0
    assert range_sigma(1.0, 25.0, 15.0, 2.0) == pytest.approx(math.sqrt(1.0 + (0.6 * 2.0) ** 2))
    assert range_sigma(1.0, 10.0, 15.0, 2.0) == pytest.approx(math.sqrt(5.0))  # shorter than the height


@pytest.mark.parametrize("z", [5.0, 29.0, 30.0, 30.2, 31.0, 50.0])
def test_ring_radius_is_finite_for_every_range(z: float) -> None:
    r, s = ring_radius(z, 1.0, 30.0)
    assert math.isfinite(r) and math.isfinite(s) and r >= 1.0 and s >= 1.0
    if z >= 50.0:
        assert r == pytest.approx(math.sqrt(z * z - 900.0), rel=0.01)
    assert ring_radius(z, 1.0, 0.0) == (z, 1.0)


def test_second_order_terms_match_the_numerical_hessian() -> None:
    p = np.array([[4.0, 1.5, 0, 0], [1.5, 9.0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    for dn, de, height in ((20.0, -7.0, 15.0), (3.0, 2.0, 30.0), (0.0, 0.0, 30.0), (25.0, 5.0, 0.0)):
        eps = 1e-4
        hess = np.empty((2, 2))
        for i in range(2):
            for j in range(2):
                def f(a: float, b: float, i: int = i, j: int = j, at: tuple = (dn, de, height)) -> float:
                    d = [at[0], at[1]]
                    d[i] += a
                    d[j] += b
                    return slant_range(d[0], d[1], at[2])
                hess[i, j] = (f(eps, eps) - f(eps, -eps) - f(-eps, eps) + f(-eps, -eps)) / (4 * eps * eps)
        pp = p[:2, :2]
        bias, var = second_order_terms(dn, de, height, p)
        assert bias == pytest.approx(0.5 * np.trace(hess @ pp), rel=1e-5)
        assert var == pytest.approx(0.5 * np.trace(hess @ pp @ hess @ pp), rel=1e-5)


def test_ekf_update_in_3d_matches_the_plane_at_zero_height() -> None:
    x0, p0 = np.array([30.0, 40.0, 1.0, 0.0]), np.diag([25.0, 25.0, 1.0, 1.0])
    flat = RangeEKF(x0, p0, 0.0, 0.05, second_order=True)
    slant = RangeEKF(x0, p0, 0.0, 0.05, second_order=True)
    flat.update(48.0, 1.0, (0.0, 0.0, 0.0))
    slant.update(math.hypot(48.0, 20.0), 1.0, (0.0, 0.0, 20.0))
    assert np.all(np.isfinite(slant.x)) and np.all(np.isfinite(slant.P))
    # from 20 m up a range says less about the horizontal position, |H|^2 = (r_h / r)^2: the posterior
    # keeps more of the prior's variance along the line of sight
    u = x0[:2] / np.linalg.norm(x0[:2])
    assert u @ slant.P[:2, :2] @ u > u @ flat.P[:2, :2] @ u > 0.0
    assert np.linalg.norm(slant.x[:2] - x0[:2]) > 0.5  # and it did use the range


@pytest.mark.parametrize("offset", [0.0, 10.0])  # right above the target, and beside it
def test_tracker_30_m_above_and_beside_the_target(offset: float) -> None:
    """From 30 m over a ground target (and 10 m to the side of it): ranges shorter than, equal to and
    barely longer than the height (the noise makes them so), a ring start on them, then the
    observer circling at 20 m radius. No NaN, no crash, every estimate finite; healthy throughout,
    and localised once it has flown."""
    rng = np.random.default_rng(11)
    tr = TargetTracker(EstimatorConfig(q=0.01, init=InitConfig(mode="ring")))
    height, tgt = 30.0, np.array([0.0, 0.0])
    t = 0.0
    for z in (29.4, 30.0, 30.2, 29.9, 30.05):  # hovering on top of it (offset 0: the exact geometry)
        u = tr.process(RangeMeasurement(t, z if offset == 0.0 else math.hypot(offset, height) + z - 30.0),
                       (offset, 0.0, -height))
        assert u.accepted and u.estimate is not None
        assert np.all(np.isfinite(u.estimate.covariance)) and all(map(math.isfinite, u.estimate.position))
        t += 0.1
    errs = []
    for k in range(600):  # 60 s circling the point above the start at 8 m/s
        th = 0.4 * k * 0.1
        obs = (offset + 20.0 * math.sin(th), 20.0 * (1.0 - math.cos(th)), -height)
        z = math.sqrt((obs[0] - tgt[0]) ** 2 + (obs[1] - tgt[1]) ** 2 + height**2) + rng.normal(0.0, 1.0)
        u = tr.process(RangeMeasurement(t, z), obs)
        e = u.estimate
        assert e is not None and e.healthy
        assert np.all(np.isfinite(e.covariance)) and all(map(math.isfinite, e.position + e.velocity))
        errs.append(math.dist(e.position, tgt))
        t += 0.1
    assert max(errs[-100:]) < 3.0, f"last 10 s max error {max(errs[-100:]):.2f} m"
