"""Estimator consistency (NEES) runs: the simulations issue 3's tests and benchmarks/nees_study.py share.

Two geometries, with the target moving exactly as the filter models it (CWNA with the filter's q)
and the prior drawn from itself, so any excess of the NEES over the state's 4 dof is the filter's:

- `circle_run`: the observer on a 40 m circle at 0.25 rad/s around the target's nominal track
  (around the *true* target when it moves). Used with a moving and a stationary target, with
  outliers and with a gap in the ranges.
- `law_run`: the paper's Section 5 scenario in closed loop: observer from (20, 50) heading north at
  20 m/s and <= 1 rad/s, the paper's law flying on the filter's estimate; target from the origin
  at 5.83 m/s, heading 0.54 rad.

A run's filter is anything with `step(t, z, observer, truth) -> (x, P)` (z None: no range, predict
only): the estimator as the service runs it (`TrackerFilter`), a bare RangeEKF (`BareEKF`), or the
linear filter linearised at the true position (`TruthLinearisedKF`, the exact filter for a path
that does not depend on the estimate, so consistent by construction).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from statistics import NormalDist
from typing import Protocol

import numpy as np

from rangeloc_mav.config import EstimatorConfig, InitConfig
from rangeloc_mav.estimation.ekf import RangeEKF, process_noise, transition
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.estimation.model_set import TargetModelSet
from rangeloc_mav.guidance import optimal_heading

DT = 0.1  # s, range and guidance period
SIGMA_R = 1.0  # m, range noise (drawn and modelled)
PRIOR_POS, PRIOR_VEL = 2.0, 0.5  # m, m/s: 1-sigma per axis of the prior, drawn from itself


def chi2_interval(dof: int, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided interval holding a chi-square(dof) variable with probability prob (Wilson-Hilferty
    cube-root normal approximation; within 0.1% for dof >= 100). An N-run average of a d-dof NEES
    is checked against chi2_interval(N d) / N."""
    if dof < 1 or not 0.0 < prob < 1.0:
        raise ValueError(f"need dof >= 1 and 0 < prob < 1, got {dof}, {prob}")
    z = NormalDist().inv_cdf(0.5 * (1.0 + prob))
    c = 2.0 / (9.0 * dof)
    return dof * (1 - c - z * math.sqrt(c)) ** 3, dof * (1 - c + z * math.sqrt(c)) ** 3


@dataclass(frozen=True)
class BandFractions:
    """Where the run-averaged NEES sits, as fractions of the judged steps, and its mean."""

    inside: float
    below: float  # underconfident side
    above: float  # overconfident side
    mean: float


def band_fractions(nees: np.ndarray, start: int, dof: int = 4, prob: float = 0.95) -> BandFractions:
    """nees (runs, steps): average over runs per step, judged from step `start` on."""
    runs = nees.shape[0]
    lo, hi = chi2_interval(dof * runs, prob)
    mean = nees[:, start:].mean(axis=0)
    below, above = float(np.mean(mean < lo / runs)), float(np.mean(mean > hi / runs))
    return BandFractions(1.0 - below - above, below, above, float(mean.mean()))


class NeesFilter(Protocol):
    def step(self, t: float, z: float | None, observer: tuple[float, float], truth: np.ndarray,
             ) -> tuple[np.ndarray, np.ndarray]: ...


class TrackerFilter:
    """The estimator as the service runs it (TargetModelSet, estimation/model_set.py) with a `prior`
    start at x0 +- the prior sigmas, q as given; the other model catches up after each step, as
    Localiser.refresh does after the command has left."""

    def __init__(self, x0: np.ndarray, q: float, pos_sigma: float = PRIOR_POS, vel_sigma: float = PRIOR_VEL,
                 sigma_r: float = SIGMA_R) -> None:
        init = InitConfig(mode="prior", position=(float(x0[0]), float(x0[1])), position_sigma=pos_sigma,
                          velocity=(float(x0[2]), float(x0[3])), velocity_sigma=vel_sigma)
        # sigma_r: the noise the tracker is told (the prior of the noise it learns, estimation/noise.py)
        self.tracker = TargetModelSet(EstimatorConfig(init=init, q=q, sigma_r=sigma_r))

    def step(self, t: float, z: float | None, observer: tuple[float, float], truth: np.ndarray,
             ) -> tuple[np.ndarray, np.ndarray]:
        tr = self.tracker
        if z is None:
            e = tr.estimate_at(t)
        else:  # the estimate as the service logs it: both target models have the range
            tr.process(RangeMeasurement(t, z), (*observer, 0.0))
            tr.catch_up()
            e = tr.estimate()
        assert e is not None  # a prior start has an estimate from the first call
        return np.array([*e.position, *e.velocity]), e.covariance


class BareEKF:
    """One RangeEKF, ungated, no tracker around it (first order unless told)."""

    def __init__(self, x0: np.ndarray, p0: np.ndarray, q: float, second_order: bool = False,
                 iterations: int = 1) -> None:
        self.ekf = RangeEKF(x0, p0, 0.0, q, second_order=second_order, iterations=iterations)

    def step(self, t: float, z: float | None, observer: tuple[float, float], truth: np.ndarray,
             ) -> tuple[np.ndarray, np.ndarray]:
        self.ekf.predict(t)
        if z is not None:
            self.ekf.update(z, SIGMA_R, (*observer, 0.0))  # in the plane: height 0
        return self.ekf.x, self.ekf.P


class TruthLinearisedKF(BareEKF):
    """The linear Kalman filter of the range linearised at the *true* position: z - h(truth) =
    H (truth - x) + noise holds exactly, so on a path that does not depend on the estimate (the
    circle) it is the exact filter and consistent by construction. On `law_run` the path follows
    the tracker's estimate, so run it there as a reference only beside a tracker."""

    def step(self, t: float, z: float | None, observer: tuple[float, float], truth: np.ndarray,
             ) -> tuple[np.ndarray, np.ndarray]:
        ekf = self.ekf
        ekf.predict(t)
        if z is None:
            return ekf.x, ekf.P
        u = truth[:2] - np.asarray(observer)
        h = math.hypot(u[0], u[1])
        hrow = np.array([u[0] / h, u[1] / h, 0.0, 0.0])
        x, p = ekf.kf.x, ekf.kf.P
        s = hrow @ p @ hrow + SIGMA_R**2
        k = p @ hrow / s
        ikh = np.eye(4) - np.outer(k, hrow)
        ekf.kf.x = x + k * (z - h - hrow @ (x - truth))
        ekf.kf.P = ikh @ p @ ikh.T + SIGMA_R**2 * np.outer(k, k)
        return ekf.kf.x, ekf.kf.P


FilterFactory = Callable[[np.ndarray, np.ndarray, float], NeesFilter]  # (x0, p0, q) -> filter


def tracker_filter(x0: np.ndarray, p0: np.ndarray, q: float) -> TrackerFilter:
    return TrackerFilter(x0, q, math.sqrt(p0[0, 0]), math.sqrt(p0[2, 2]))


@dataclass
class NeesRun:
    """One run, per step: NEES, position error (m), position 1-sigma (m); and its filter."""

    nees: np.ndarray
    error: np.ndarray
    sigma: np.ndarray
    filter: NeesFilter


def _prior(rng: np.random.Generator, x: np.ndarray, pos_sigma: float, vel_sigma: float,
           ) -> tuple[np.ndarray, np.ndarray]:
    p0 = np.diag([pos_sigma**2, pos_sigma**2, vel_sigma**2, vel_sigma**2])
    return x + rng.multivariate_normal(np.zeros(4), p0), p0


def _record(run: NeesRun, k: int, x: np.ndarray, xe: np.ndarray, p: np.ndarray) -> None:
    d = x - xe
    run.nees[k] = d @ np.linalg.solve(p, d)
    run.error[k] = math.hypot(d[0], d[1])
    run.sigma[k] = math.sqrt(max(p[0, 0] + p[1, 1], 0.0))


def circle_run(
    seed: int, moving: bool, q_true: float, q_filter: float, steps: int, *, outliers: float = 0.0,
    gap: tuple[float, float] | None = None, make_filter: FilterFactory = tracker_filter,
) -> NeesRun:
    """The circle geometry. outliers: probability of a +50 m range; gap: (t0, t1) s without ranges
    (the filter predicts only)."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, SIGMA_R, steps)
    bad = rng.random(steps) < outliers
    x = np.array([0.0, 0.0, 2.0, -1.0]) if moving else np.zeros(4)
    x0, p0 = _prior(rng, x, PRIOR_POS, PRIOR_VEL)
    filt = make_filter(x0, p0, q_filter)
    qd, f = process_noise(q_true, DT), transition(DT)
    run = NeesRun(np.full(steps, np.nan), np.zeros(steps), np.zeros(steps), filt)
    for k in range(steps):
        t = k * DT
        if k > 0:
            x = f @ x + (rng.multivariate_normal(np.zeros(4), qd) if q_true > 0 else 0.0)
        centre = (x[0], x[1]) if moving else (0.0, 0.0)
        obs = (centre[0] + 40.0 * math.cos(0.25 * t), centre[1] + 40.0 * math.sin(0.25 * t))
        z = None
        if gap is None or not gap[0] <= t < gap[1]:
            z = math.hypot(obs[0] - x[0], obs[1] - x[1]) + noise[k] + (50.0 if bad[k] else 0.0)
        xe, p = filt.step(t, z, obs, x)
        _record(run, k, x, xe, p)
    return run


def law_run(
    seed: int, steps: int, *, q: float = 0.05, pos_sigma: float = PRIOR_POS, vel_sigma: float = PRIOR_VEL,
    make_filter: FilterFactory = tracker_filter, reference: FilterFactory | None = None,
) -> tuple[NeesRun, NeesRun | None]:
    """The paper's scenario in closed loop, the law flying on `make_filter`'s estimate. With
    `reference`, a second filter runs on the same ranges and path (it does not steer)."""
    rng = np.random.default_rng(seed)
    obs, heading, speed, rate = np.array([20.0, 50.0]), 0.0, 20.0, 1.0
    x = np.array([0.0, 0.0, 5.83 * math.cos(0.54), 5.83 * math.sin(0.54)])
    x0, p0 = _prior(rng, x, pos_sigma, vel_sigma)
    filt = make_filter(x0, p0, q)
    ref = None if reference is None else reference(x0, p0, q)
    qd, f = process_noise(q, DT), transition(DT)
    run = NeesRun(np.zeros(steps), np.zeros(steps), np.zeros(steps), filt)
    ref_run = None if ref is None else NeesRun(np.zeros(steps), np.zeros(steps), np.zeros(steps), ref)
    for k in range(steps):
        t = k * DT
        if k > 0:
            x = f @ x + rng.multivariate_normal(np.zeros(4), qd)
        o = (float(obs[0]), float(obs[1]))
        z = math.hypot(o[0] - x[0], o[1] - x[1]) + rng.normal(0.0, SIGMA_R)
        xe, p = filt.step(t, z, o, x)
        _record(run, k, x, xe, p)
        if ref is not None and ref_run is not None:
            _record(ref_run, k, x, *ref.step(t, z, o, x))
        rel = (o[0] - xe[0], o[1] - xe[1])
        heading = optimal_heading(rel, (xe[2] * DT, xe[3] * DT), heading, speed, DT, rate)
        obs = obs + speed * DT * np.array([math.cos(heading), math.sin(heading)])
    return run, ref_run
