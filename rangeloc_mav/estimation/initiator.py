"""How the range-only estimator starts: from a prior, or from the first range ring alone.

`prior`: one EKF at the configured position +- position_sigma (and velocity +- velocity_sigma).

`ring`: one range says only "the target is somewhere on this circle". A range-parameterised
bank (cf. MATLAB's initapekf, which does the same along the range for bearings-only) puts
`ring_hypotheses` EKFs evenly around the circle, each with a radial 1-sigma of the range noise
and a tangential 1-sigma of `ring_spacing_sigma` x the arc spacing, so that together they cover
the ring; velocity is unknown (0 +- ring_velocity_sigma). Each range updates every hypothesis and
multiplies its weight by the measurement likelihood (log weights, normalised every step).
Hypotheses below `ring_prune_weight` are dropped.

The mirror ambiguity: while the observer flies a straight line, a target and its mirror image
across that line (with mirrored velocity, still a constant-velocity target) give identical
ranges, so the weights cannot tell them apart and any lead one has is noise. The bank therefore
collapses to a single EKF only when BOTH the weight near the best hypothesis reaches
`ring_collapse_weight` AND the observer path has left its best-fit straight line by an RMS of at
least `ring_min_path_deviation` metres. Until then the estimate handed out is the best
hypothesis (never the weighted mean: the mean of a mirror pair sits on the observer's line, where
the target is not), with the covariance of the whole mixture about that point, so the reported
uncertainty includes the other modes. Flying the guidance law on the best hypothesis turns the
observer, and the turn is what drains the weight of the mirror.
"""

from __future__ import annotations

import math

import numpy as np

from rangeloc_mav.config import EstimatorConfig, InitConfig
from rangeloc_mav.estimation.ekf import RangeEKF


def prior_filter(
    init: InitConfig, time_s: float, q: float, second_order: bool = False, iterations: int = 1
) -> RangeEKF:
    """One EKF from the configured prior. Raises ValueError when init.position is None."""
    if init.position is None:
        raise ValueError("init.position is required for the prior initialisation")
    x0 = np.array([init.position[0], init.position[1], init.velocity[0], init.velocity[1]], dtype=float)
    p0 = np.diag([init.position_sigma**2] * 2 + [init.velocity_sigma**2] * 2)
    return RangeEKF(x0, p0, time_s, q, second_order, iterations)


class PathSpread:
    """RMS distance of observer positions from their best-fit line, in O(1) per point.

    Zero for a straight path (mirror ambiguous), growing once the observer turns.
    """

    __slots__ = ("_course", "_last", "_n", "_origin", "_sx", "_sxx", "_sxy", "_sy", "_syy", "max_course",
                 "min_course")

    # course is only measured over displacements of at least this (m): position noise while
    # hovering must not look like a turn
    MIN_STEP_M = 0.5

    def __init__(self, origin: tuple[float, float]) -> None:
        self._origin = origin  # subtracted first: sums of squares of large NED numbers lose digits
        self._n = 0
        self._sx = self._sy = self._sxx = self._sxy = self._syy = 0.0
        self._last = origin
        self._course: float | None = None  # unwrapped course, rad
        self.min_course = self.max_course = 0.0

    def turn(self) -> float:
        """Spread (max - min) of the observer's unwrapped course since the start, rad."""
        return self.max_course - self.min_course

    def add(self, p: tuple[float, float]) -> None:
        dn, de = p[0] - self._last[0], p[1] - self._last[1]
        if dn * dn + de * de >= self.MIN_STEP_M**2:
            c = math.atan2(de, dn)
            if self._course is None:
                self._course = self.min_course = self.max_course = c
            else:
                self._course += math.remainder(c - self._course, 2.0 * math.pi)
                self.min_course = min(self.min_course, self._course)
                self.max_course = max(self.max_course, self._course)
            self._last = p
        x, y = p[0] - self._origin[0], p[1] - self._origin[1]
        self._n += 1
        self._sx += x
        self._sy += y
        self._sxx += x * x
        self._sxy += x * y
        self._syy += y * y

    def deviation(self) -> float:
        """sqrt of the smaller eigenvalue of the positions' scatter matrix, m."""
        n = self._n
        if n < 3:
            return 0.0
        mx, my = self._sx / n, self._sy / n
        a = self._sxx / n - mx * mx
        b = self._sxy / n - mx * my
        c = self._syy / n - my * my
        small = 0.5 * (a + c) - math.sqrt(max(0.25 * (a - c) ** 2 + b * b, 0.0))
        return math.sqrt(max(small, 0.0))


class RingBank:
    """A weighted bank of RangeEKFs spread around the first range ring."""

    def __init__(
        self, config: EstimatorConfig, range_m: float, sigma: float, time_s: float,
        observer: tuple[float, float],
    ) -> None:
        init = config.init
        n = init.ring_hypotheses
        sigma_t = init.ring_spacing_sigma * 2.0 * math.pi * range_m / n  # tangential, m
        sigma_v = init.ring_velocity_sigma
        self.filters: list[RangeEKF] = []
        for i in range(n):
            th = 2.0 * math.pi * i / n
            u = np.array([math.cos(th), math.sin(th)])  # observer -> hypothesis
            t = np.array([-u[1], u[0]])
            p0 = np.zeros((4, 4))
            p0[:2, :2] = sigma**2 * np.outer(u, u) + sigma_t**2 * np.outer(t, t)
            p0[2, 2] = p0[3, 3] = sigma_v**2
            x0 = np.array([observer[0] + range_m * u[0], observer[1] + range_m * u[1], 0.0, 0.0])
            # plain first-order hypotheses: the bank's spread, not a curvature term, covers the ring
            # (with the second-order terms the weights separate the hypotheses more slowly)
            self.filters.append(RangeEKF(x0, p0, time_s, config.q, False, config.iterations))
        self._second_order = config.second_order
        self.logw = np.full(n, -math.log(n))
        self.time_s = float(time_s)
        self.path = PathSpread(observer)
        self.path.add(observer)
        self._prune = math.log(init.ring_prune_weight)
        self._collapse = init.ring_collapse_weight
        self._min_dev = init.ring_min_path_deviation
        self._min_turn = init.ring_min_turn

    def __len__(self) -> int:
        return len(self.filters)

    @property
    def weights(self) -> np.ndarray:
        return np.exp(self.logw)

    def process(
        self, z: float, sigma: float, observer: tuple[float, float], time_s: float, gate: float
    ) -> tuple[bool, float]:
        """Predict all hypotheses to time_s and, unless every one gates the range out, update and
        reweight them. Returns (accepted, smallest NIS)."""
        for f in self.filters:
            f.predict(time_s)
        self.time_s = float(time_s)
        nis = np.array([f.innovation(z, sigma, observer)[2] for f in self.filters])
        best_nis = float(np.nanmin(nis)) if np.isfinite(nis).any() else math.inf
        if not best_nis <= gate:
            # no hypothesis explains it: an outlier (or a bank that is wrong, which the tracker's
            # consecutive-rejection rule handles); the weights are left alone
            return False, best_nis
        self.path.add(observer)
        loglik = np.array([f.update(z, sigma, observer)[2] for f in self.filters])
        logw = self.logw + loglik
        logw -= logw.max()
        logw -= math.log(np.exp(logw).sum())  # (re)normalise in log space: no underflow
        keep = logw >= self._prune
        keep[int(np.argmax(logw))] = True
        self.filters = [f for f, k in zip(self.filters, keep, strict=True) if k]
        logw = logw[keep]
        self.logw = logw - math.log(np.exp(logw).sum())
        return True, best_nis

    def best(self) -> RangeEKF:
        return self.filters[int(np.argmax(self.logw))]

    def _near_best_mass(self) -> float:
        """Weight of the hypotheses within 3 sigma (of the difference) of the best one."""
        b = self.best()
        xs = np.array([f.x[:2] for f in self.filters]) - b.x[:2]
        ps = np.array([f.P[:2, :2] for f in self.filters]) + b.P[:2, :2]
        det = ps[:, 0, 0] * ps[:, 1, 1] - ps[:, 0, 1] ** 2
        dn, de = xs[:, 0], xs[:, 1]
        d2 = ps[:, 1, 1] * dn**2 - 2 * ps[:, 0, 1] * dn * de + ps[:, 0, 0] * de**2
        d2 = d2 / np.maximum(det, 1e-300)
        return float(self.weights[d2 <= 9.0].sum())

    def path_deviation(self) -> float:
        return self.path.deviation()

    def collapsed(self) -> RangeEKF | None:
        """The single filter to continue with, once the weights are decisive and the observer
        has turned enough to rule out the mirror; else None."""
        if self.path.deviation() < self._min_dev or self.path.turn() < self._min_turn:
            return None
        if self._near_best_mass() < self._collapse:
            return None
        best = self.best()
        best.second_order = self._second_order  # the single filter runs as configured
        return best

    def estimate(self, time_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(x, P): the best hypothesis, and the mixture's covariance about it (includes the spread
        of the other modes), optionally predicted to time_s without changing the bank."""
        w = self.weights
        if time_s is None or time_s <= self.time_s:
            states = [(f.x, f.P) for f in self.filters]
        else:
            states = [f.predicted(time_s) for f in self.filters]
        xb = states[int(np.argmax(self.logw))][0]
        p = np.zeros((4, 4))
        for wi, (x, pi) in zip(w, states, strict=True):
            d = x - xb
            p += wi * (pi + np.outer(d, d))
        return xb.copy(), 0.5 * (p + p.T)
