"""How the range-only estimator starts: from a prior, or from the first range ring alone.

`prior`: the configured position +- position_sigma (and velocity +- velocity_sigma). One EKF when
the range is nearly linear over the prior; otherwise (prior_is_nonlinear (A0): a 15 m prior 80 m out
is a 90 m arc of the first range ring) a prior bank (prior_arc (A1)-(A3)): RingBank's hypotheses on
the arc of the ring inside the prior's 3-sigma disc, weighted by the prior. A single EKF linearised at
the prior's mean fits the ranges along one line of sight and, from a slow observer, can settle on a
wrong linearisation it never leaves (slow-observer-crossing: 87-167 m off at 10 s in 3 of 100 runs,
docs/estimator.md); the bank keeps the arc until the ranges decide it.

`ring`: one range says only "the target is somewhere on this circle". A range-parameterised
bank (cf. MATLAB's initapekf, which does the same along the range for bearings-only) puts
`ring_hypotheses` EKFs evenly around the circle, each with a radial 1-sigma of the range noise
(of the horizontal radius a slant range implies, range_model.ring_radius (R5), from a height
above the target) and a tangential 1-sigma of `ring_spacing_sigma` x the arc spacing, so that
together they cover the ring; velocity is unknown (0 +- ring_velocity_sigma per axis). Each range
updates every hypothesis and multiplies its weight by the measurement likelihood (log weights,
normalised every step). Hypotheses below `ring_prune_weight` are dropped.

The velocity is split too (velocity_split, (S1)-(S3)). Along the line of sight it is the range
rate, which the ranges measure almost linearly within a second; across it (the tangent t) it is seen
only as the line of sight turns, and a first-order EKF with 10 m/s of tangential sigma linearises
each range at a position that drifts 10 m per second: the hypothesis nearest the truth became
inconsistent and was pruned. So once the observer sets off, each hypothesis becomes the Gaussian
sum of velocity_split along t (RingBank.split_velocity; at a fresh ring):

    (S3) x_ij = [p_i, c_j t_i],  P_ij(velocity) = sigma_v^2 u_i u_i^T + s^2 t_i t_i^T,
         w_ij = w_i w_j

(24 angles x 5 velocities for the default 10 m/s). A `ring_velocity_sigma` at or below
VELOCITY_SPLIT_SIGMA is not split, and neither is a bank that ran on a hover (a ring bank is
started again when the hover ends, and that bank is split; a prior bank is reopened instead).

The mirror ambiguity: while the observer flies a straight line, a target and its mirror image
across that line (with mirrored velocity, still a constant-velocity target) give identical
ranges, so the weights cannot tell them apart and any lead one has is noise. The bank therefore
collapses to a single EKF only when the weight near the best hypothesis reaches
`ring_collapse_weight`, the observer path has left its best-fit straight line by an RMS of at
least `ring_min_path_deviation` metres (and turned by `ring_min_turn`), and the bank's estimate
below is itself converged (position sigma under `converged_radius`; RingBank.collapsed says why).
Until then the estimate handed out is the best hypothesis (never the weighted mean: the mean of a
mirror pair sits on the observer's line, where the target is not; a prior bank, whose prior weighs
the two sides differently, hands out the mean), with the covariance of the whole mixture about that
point, so the reported uncertainty includes the other modes. Flying the
guidance law on the best hypothesis turns the observer, and the turn is what drains the weight of
the mirror.
"""

from __future__ import annotations

import math

import numpy as np

from rangeloc_mav.config import EstimatorConfig, InitConfig
from rangeloc_mav.estimation.ekf import _LN_2PI, RangeEKF, _health, process_noise, transition
from rangeloc_mav.estimation.range_model import Geometry, ring_radius, slant_ranges

_EYE4 = np.eye(4)


def prior_filter(
    init: InitConfig, time_s: float, q: float, second_order: bool = False, iterations: int = 1
) -> RangeEKF:
    """One EKF from the configured prior. Raises ValueError when init.position is None."""
    if init.position is None:
        raise ValueError("init.position is required for the prior initialisation")
    x0 = np.array([init.position[0], init.position[1], init.velocity[0], init.velocity[1]], dtype=float)
    p0 = np.diag([init.position_sigma**2] * 2 + [init.velocity_sigma**2] * 2)
    return RangeEKF(x0, p0, time_s, q, second_order, iterations)


# Each hypothesis' tangential velocity prior is split into Gaussians of at most this 1-sigma (m/s).
# A hypothesis is a first-order EKF, and with 10 m/s of velocity sigma its tangential position sigma
# grows 10 m per second while the line of sight turns: on ring-start.yaml the hypothesis nearest the
# truth went from NEES 4 to 3800 between 2 and 4 s (velocity 20 m/s off with a sigma of 1.2), was
# pruned, and a mirror won (run 0 of seed 0: 35 m off at 30 s, the 2.43 slant / twin ratio). Measured
# with the converged collapse (ring-start, 200 runs, seeds 3 / 0, < 2 m at 15 / 30 s): no split 98.5 /
# 98.0% and 98.5 / 99.0% with the 30 and 38 m runs left; 2.5, 3.5, 5 and 7 m/s (7, 5, 3, 3 components)
# 99.0-100% on both; a ring start on fast-target.yaml (12 m/s) and slow-observer.yaml (band), 100 runs:
# 3.5 m/s best at 30 s (85 / 96% against 79 / 95% with 7). An isotropic split (7 velocities x 24
# angles) did as well as 3.5 m/s along the tangent, with 40% more hypotheses. (Measured with the split
# at the first range; it now comes with the second, once the observer has moved: figures within 0.5%.)
VELOCITY_SPLIT_SIGMA = 3.5


def velocity_split(
    sigma_v: float, sigma_c: float = VELOCITY_SPLIT_SIGMA
) -> tuple[np.ndarray, float, np.ndarray]:
    """A Gaussian sum for N(0, sigma_v^2) on one axis (Alspach & Sorenson 1972): (means, 1-sigma, log
    weights normalised to sum 1 in weight).

        (S1) N(v; 0, sigma_v^2) = integral N(c; 0, sigma_v^2 - s^2) N(v; c, s^2) dc
             with s = min(sigma_v, sigma_c)
        (S2) discretised at c_j = 2 s j, |c_j| <= 2 sqrt(sigma_v^2 - s^2), weights N(c_j; 0, sigma_v^2 - s^2)

    The components are spaced 2 s, as the ring's hypotheses are (tangential sigma = half the arc
    spacing). sigma_v <= sigma_c is one component: (0, sigma_v), no split. sigma_v = 10: five
    components at 0, +-7, +-14 m/s of 3.5 m/s (the sum's sigma 8.7 m/s: the tails beyond 2 sigma cut).
    """
    s = min(sigma_v, sigma_c)
    spread = math.sqrt(max(sigma_v * sigma_v - s * s, 0.0))
    m = math.floor(spread / s + 1e-9) if s > 0 else 0  # |2 s j| <= 2 spread
    if m == 0:
        return np.zeros(1), sigma_v, np.zeros(1)
    c = 2.0 * s * np.arange(-m, m + 1, dtype=float)
    logw = -0.5 * (c / spread) ** 2
    logw -= math.log(np.exp(logw).sum())
    return c, s, logw


# hypotheses on the arc of a prior bank (A2): 9 over a 15 m prior 80 m out are 12 m apart, 6 m of
# tangential sigma each. Measured with 5 / 9 / 15 (100 runs, seed 0, `plan`, RMSE at 10 / 20 s):
# slow-observer-crossing 11.4 / 2.0, 4.3 / 1.4, 10.7 / 2.4 m; slow-observer-fleeing 8.5 / 5.7,
# 5.9 / 2.6, 6.0 / 5.1 m; paper, stationary and slow-observer within 0.3 m of each other
PRIOR_ARC_HYPOTHESES = 9


def prior_is_nonlinear(init: InitConfig, observer: Geometry, range_sigma: float) -> bool:
    """(A0): the prior start is a bank when the prior's 3-sigma offset across the line of sight
    changes the range by more than its noise (the curvature of the range ring over the prior),

        (3 s)^2 / (2 d) > sigma_r    (d the horizontal distance to the prior's mean, s its sigma)

    and one EKF otherwise: its linearisation at the prior's mean is then good to within the noise."""
    assert init.position is not None
    d = math.hypot(init.position[0] - observer[0], init.position[1] - observer[1])
    offset = 3.0 * init.position_sigma
    return offset * offset > 2.0 * d * range_sigma


def prior_arc(init: InitConfig, observer: Geometry) -> tuple[list[float], float]:
    """The bearings of a prior bank's hypotheses and the ring count n whose spacing they have
    (the arc spacing is 2 pi / n, as a ring of n would have):

        (A1) the bearings of the prior's 3-sigma disc seen from the observer: b +- a,
             a = asin(3 s / d) (d the distance to the prior's mean, s its sigma)
        (A2) PRIOR_ARC_HYPOTHESES evenly over b +- a; `ring_hypotheses` around the whole ring when
             the observer is inside the disc
        (A3) weights N(p_i; prior mean, s^2 I) at the hypotheses' positions p_i on the ring
             (RingBank; the range fixes where on each bearing), velocity the prior's"""
    assert init.position is not None
    dn, de = init.position[0] - observer[0], init.position[1] - observer[1]
    d = math.hypot(dn, de)
    if d <= 3.0 * init.position_sigma:
        n = init.ring_hypotheses
        return [2.0 * math.pi * i / n for i in range(n)], float(n)
    k = PRIOR_ARC_HYPOTHESES
    b = math.atan2(de, dn)
    a = math.asin(3.0 * init.position_sigma / d)
    step = 2.0 * a / (k - 1)
    return [b - a + step * i for i in range(k)], 2.0 * math.pi / step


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
    """A weighted bank of first-order EKFs spread around the first range ring, held as arrays.

    Hypothesis i is row i of `x` (N, 4) and `P` (N, 4, 4); every range predicts, gates, updates
    and reweights all of them in one pass of numpy array operations. The equations are those of
    RangeEKF (estimation/ekf.py, first order: (1)-(12), iterated (13)-(16) when `iterations` > 1),
    applied row by row; tests/test_estimator.py runs a bank of RangeEKF objects on the same ranges
    and checks states, covariances and weights agree to 1e-9. One pass over 24 hypotheses costs
    about what one RangeEKF step costs (numpy's per-call overhead, not the arithmetic, dominates);
    the velocity split's 120 cost ~25% more per range.
    """

    def __init__(
        self, config: EstimatorConfig, range_m: float, sigma: float, time_s: float,
        observer: Geometry, around_prior: bool = False,
    ) -> None:
        init = config.init
        radius, sigma_radial = ring_radius(range_m, sigma, observer[2])  # (R5): horizontal
        if around_prior:  # (A1)-(A3): the arc of the ring inside the prior
            angles, n = prior_arc(init, observer)
            sigma_v = init.velocity_sigma
            velocity = init.velocity
        else:
            n = init.ring_hypotheses
            angles = [2.0 * math.pi * i / n for i in range(n)]
            sigma_v = init.ring_velocity_sigma
            velocity = (0.0, 0.0)
        sigma_t = init.ring_spacing_sigma * 2.0 * math.pi * radius / n  # tangential, m
        x = np.zeros((len(angles), 4))
        p = np.zeros((len(angles), 4, 4))
        for i, th in enumerate(angles):  # once per start; as RangeEKF hypotheses were, to the last bit
            u = np.array([math.cos(th), math.sin(th)])  # observer -> hypothesis
            t = np.array([-u[1], u[0]])
            p[i, :2, :2] = sigma_radial**2 * np.outer(u, u) + sigma_t**2 * np.outer(t, t)
            x[i, :2] = observer[0] + radius * u[0], observer[1] + radius * u[1]
        x[:, 2], x[:, 3] = velocity
        p[:, 2, 2] = p[:, 3, 3] = sigma_v**2  # split once the observer moves (split_velocity)
        self.x = x
        self.P = p
        # plain first-order hypotheses: the bank's spread, not a curvature term, covers the ring
        # (with the second-order terms the weights separate the hypotheses more slowly)
        self.q = float(config.q)
        self.iterations = int(config.iterations)
        self._second_order = config.second_order
        if around_prior:  # (A3)
            assert init.position is not None
            d2 = (x[:, 0] - init.position[0]) ** 2 + (x[:, 1] - init.position[1]) ** 2
            logw = -0.5 * d2 / init.position_sigma**2
            logw -= logw.max()
            self.logw = logw - math.log(np.exp(logw).sum())
        else:
            self.logw = np.full(n, -math.log(n))
        self.time_s = float(time_s)
        self.path = PathSpread((observer[0], observer[1]))
        self.path.add((observer[0], observer[1]))
        self.origin = (float(observer[0]), float(observer[1]))
        self.t0 = float(time_s)
        self._n0 = n  # angles around the ring (the arc spacing of reopen)
        self._spacing_sigma = init.ring_spacing_sigma
        self._velocity_sigma = sigma_v
        self._moved = False  # latched by left_hover: the observer has left where the bank started
        self.after_hover = False  # set by the tracker on a bank it started when a hover ended
        self._prune = math.log(init.ring_prune_weight)
        self._collapse = init.ring_collapse_weight
        self.around_prior = around_prior
        self._min_dev = init.ring_min_path_deviation
        self._min_turn = init.ring_min_turn
        self._converged_radius = config.converged_radius
        self._health: tuple[np.ndarray, float, str | None] | None = None

    def __len__(self) -> int:
        return int(self.x.shape[0])

    # the observer is hovering while it stays within this of where the bank started (m) ...
    HOVER_RADIUS_M = 1.0
    # ... and a bank that has run on a hover this long (s) is started again when the observer moves
    HOVER_RESTART_S = 1.0

    def reopen(self, observer: Geometry) -> None:
        """Give every hypothesis back the tangential position and the velocity uncertainty of a
        fresh ring (about the current observer; states, weights and the radial information kept):
            P_pos += sigma_t^2 t t^T,  P_vel += sigma_v^2 I   (the start's velocity sigma)
        sigma_t = ring_spacing_sigma x arc spacing at the hypothesis' range, t the tangent."""
        dn, de = self.x[:, 0] - observer[0], self.x[:, 1] - observer[1]
        r = np.maximum(np.hypot(dn, de), 1e-9)
        sigma_t = self._spacing_sigma * 2.0 * math.pi * r / self._n0
        t = np.stack([-de / r, dn / r], axis=1)
        self.P[:, :2, :2] += sigma_t[:, None, None] ** 2 * np.einsum("ij,ik->ijk", t, t)
        self.P[:, 2, 2] += self._velocity_sigma**2
        self.P[:, 3, 3] += self._velocity_sigma**2
        self._health = None

    @property
    def moved(self) -> bool:
        """The observer has left HOVER_RADIUS_M of where the bank started (latched by left_hover)."""
        return self._moved

    def split_velocity(self, observer: Geometry) -> None:
        """(S3): every hypothesis as a Gaussian sum along its tangential velocity (the tangent t
        of the ring through it, about the current observer; velocity_split of its variance there).

        With a = [0, 0, t], sigma^2 = a^T P a and g = P a / sigma, a Gaussian is exactly
            N(x; m, P) = integral N(z; 0, 1) N(x; m + g z, P - g g^T) dz
        and z ~ N(0, 1) is replaced by velocity_split's sum, scaled by 1 / sigma:
            m_j = m + (c_j / sigma) g,  P_j = P - (1 - (s / sigma)^2) g g^T,  w_j = w w_j'
        (at a fresh ring: velocity c_j t +- s along t, the radial velocity untouched). A hypothesis
        whose tangential sigma is at or below VELOCITY_SPLIT_SIGMA stays one Gaussian, unchanged.

        The tracker splits once, on the first range from HOVER_RADIUS_M or more away from where the
        bank started, and only a bank that had not yet run HOVER_RESTART_S there (every offline
        start: the observer moves at once). Measured on the live stub flights (ring-start, seed 3,
        8x; final error, e2e bound 6 m): split at the first range, a bank on the ArduPilot flights'
        20 s on the ground and climb went wrong (4 of 16 ended 6-28 m off: the hypotheses' ±14 m/s
        tangential components circle the hovering observer); split after the hover's reopen, 16 of
        16 ArduPilot flights ended within 1 m, but the real PX4 slant recording (tests/
        test_replay_slant.py, 16 s hover) collapsed 25 m off with 1.9 m of sigma (16.9 m from 30 s);
        reopened as before and not split: 16 of 16 ArduPilot and 12 of 12 PX4 flights within 1 m,
        the recordings 0.74 / 1.60 m. A ring bank is now started again when its hover ends
        (left_hover), and the new bank, whose observer moves, is split."""
        xs, ps, lws = [], [], []
        for i in range(len(self)):
            dn, de = self.x[i, 0] - observer[0], self.x[i, 1] - observer[1]
            r = math.hypot(dn, de)
            if r < 1e-9:  # on top of the observer: no tangent to split along
                xs.append(self.x[i : i + 1])
                ps.append(self.P[i : i + 1])
                lws.append(self.logw[i : i + 1])
                continue
            a = np.array([0.0, 0.0, -de / r, dn / r])
            pa = self.P[i] @ a
            sigma = math.sqrt(max(float(a @ pa), 0.0))
            c, s, logw = velocity_split(sigma)
            if len(c) == 1:
                xs.append(self.x[i : i + 1])
                ps.append(self.P[i : i + 1])
                lws.append(self.logw[i : i + 1])
                continue
            g = pa / sigma
            xs.append(self.x[i] + (c / sigma)[:, None] * g)
            pj = self.P[i] - (1.0 - (s / sigma) ** 2) * np.outer(g, g)
            ps.append(np.repeat((0.5 * (pj + pj.T))[None], len(c), axis=0))
            lws.append(self.logw[i] + logw)
        self.x, self.P = np.concatenate(xs), np.concatenate(ps)
        self.logw = np.concatenate(lws)
        self._health = None

    def left_hover(self, observer: Geometry) -> bool:
        """True once, on the first range from HOVER_RADIUS_M or more away from the point the bank
        started from, if the bank has run HOVER_RESTART_S or longer before it.

        Ranges from one point constrain the range and its rate, never the bearing: every rotation
        of the target's track about the observer fits them. Each hypothesis' EKF, linearised at its
        own moving estimate, still gains tangential information it does not have: a 7 s hover
        before the pilot engaged left every hypothesis of the live ArduPilot flight with a velocity
        sigma of 0.7 m/s and errors of 5-10 m/s (NEES in the thousands); the bank collapsed onto
        one of them 1 s after the observer set off, and the track was lost 2 s later. A bank whose
        observer moves at once (every offline scenario: 6-20 m/s, or 8 m/s reached with a 0.4 s
        time constant) leaves the radius well within HOVER_RESTART_S.

        The tracker then starts a ring bank again from this range (a prior bank is reopened,
        reopen, because its weights carry the prior). A fresh ring has all that the hover told a
        ring bank: the range. Measured on the multicopter campaign held still for the first
        10-16 s (`vehicle.hover`, the PX4 wait on the ground and climb; seeds 0 / 1 / 2, 400 runs
        each, within 3 m at 30 s, runs above 10 m after 30 s): reopened 84 / 85 / 86%, 33 / 30 / 26
        runs; started again 94 / 90 / 93%, 4 / 6 / 4 runs; held 1.5-6 s (seed 0) 95% and 8 runs
        against 100% and none. The range that ends the hover must pass the old bank's gate first
        (defer_hover_exit): a fresh ring on an outlier would put every hypothesis off the target.
        (Before the clearance rule and the velocity split, starting again had failed 2 in 12 PX4
        pymavlink e2e flights after a close pass.) A bank the tracker started when a hover ended
        (after_hover) is never started again for one: an observer creeping at under 1 m/s would
        restart it every second."""
        if self._moved:
            return False
        dn, de = observer[0] - self.origin[0], observer[1] - self.origin[1]
        if dn * dn + de * de < self.HOVER_RADIUS_M**2:
            return False
        self._moved = True
        return self.time_s - self.t0 >= self.HOVER_RESTART_S and not self.after_hover

    def defer_hover_exit(self) -> None:
        """The range that left the hover was gated out: left_hover asks again on the next one."""
        self._moved = False

    @property
    def weights(self) -> np.ndarray:
        return np.exp(self.logw)

    # --- the filter, all hypotheses at once ---------------------------------------------------

    def _predicted(self, time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Eqs. (1)-(4) for every hypothesis over dt = time_s - self.time_s (> 0)."""
        dt = time_s - self.time_s
        f = transition(dt)  # (1)
        x = self.x @ f.T  # (3), row-wise F x
        p = f @ self.P @ f.T + process_noise(self.q, dt)  # (4)
        return x, p

    def _linearised(
        self, z: float, sigma: float, observer: Geometry
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Eqs. (5)-(8) at every hypothesis' current state: (h, H_n, H_e, S, y, NIS); NaN/inf where
        h = 0 (the caller masks those)."""
        x, p = self.x, self.P
        dn, de = x[:, 0] - observer[0], x[:, 1] - observer[1]
        h = slant_ranges(dn, de, observer[2])  # (5)
        r = sigma * sigma
        with np.errstate(divide="ignore", invalid="ignore"):
            hn, he = dn / h, de / h
            s = hn * hn * p[:, 0, 0] + 2.0 * hn * he * p[:, 0, 1] + he * he * p[:, 1, 1] + r  # (7)
            y = z - h  # (6)
            nis = y * y / s  # (8)
        return h, hn, he, s, y, nis

    def _update(
        self, z: float, sigma: float, observer: Geometry,
        lin: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    ) -> tuple[np.ndarray, np.ndarray]:
        """Eqs. (9)-(12) (and (13)-(16) when iterated) on every hypothesis, ungated, in place, from
        `_linearised` at the predicted state. Returns (NIS, log-likelihood) per hypothesis; a
        hypothesis on top of the observer (h < 1e-9) keeps its state and gets NIS inf,
        log-likelihood -inf, as RangeEKF.update does."""
        x, p = self.x, self.P
        r = sigma * sigma
        hr, hn, he, s, y, nis = lin
        ok = hr >= 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            loglik = -0.5 * (nis + _LN_2PI + np.log(s))  # (12)
        use = ok & (nis <= math.inf)  # a NaN NIS leaves the hypothesis alone too
        if not ok.all():
            nis = np.where(ok, nis, math.inf)
            loglik = np.where(ok, loglik, -math.inf)
        if not use.all():
            hn, he, s, y = hn[use], he[use], s[use], y[use]
            xs, ps = x[use], p[use]
        else:
            xs, ps = x, p
        m = xs.shape[0]
        hrow = np.zeros((m, 4))
        hrow[:, 0], hrow[:, 1] = hn, he  # H, (5)
        pht = ps[:, :, 0] * hn[:, None] + ps[:, :, 1] * he[:, None]  # P- H^T
        k = pht / s[:, None]  # (9)
        xi = xs + k * y[:, None]  # (10); (15) with i = 0
        if self.iterations > 1:
            xi, k, hrow = self._iterate(z, r, sigma, observer, xs, ps, xi, k, hrow)
        ikh = _EYE4 - k[:, :, None] * hrow[:, None, :]
        kk = k[:, :, None] * k[:, None, :]
        pn = ikh @ ps @ ikh.transpose(0, 2, 1) + r * kk  # (11) Joseph form
        if m == x.shape[0]:
            self.x, self.P = xi, pn
        else:
            xn, pnn = x.copy(), p.copy()
            xn[use], pnn[use] = xi, pn
            self.x, self.P = xn, pnn
        return nis, loglik

    def _iterate(
        self, z: float, r: float, sigma: float, observer: Geometry, x: np.ndarray,
        p: np.ndarray, xi: np.ndarray, k: np.ndarray, hrow: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Passes 2.. of RangeEKF.update's Gauss-Newton (13)-(15), from the first pass's x_1, K, H:
        each hypothesis stops on its own (step below 1e-4 (1 + sigma), or an iterate on the
        observer, which keeps the last K, H). Returns the final (x_i, K_i, H_i)."""
        tol = 1e-4 * (1.0 + sigma)
        active = (np.abs(xi[:, 0] - x[:, 0]) + np.abs(xi[:, 1] - x[:, 1])) >= tol
        xi, k, hrow = xi.copy(), k.copy(), hrow.copy()
        for _ in range(self.iterations - 1):
            if not active.any():
                break
            dn, de = xi[:, 0] - observer[0], xi[:, 1] - observer[1]
            hi = slant_ranges(dn, de, observer[2])  # (13) h(x_i)
            active &= hi >= 1e-9
            a = np.flatnonzero(active)
            if a.size == 0:
                break
            hn, he = dn[a] / hi[a], de[a] / hi[a]
            pa = p[a]
            s = hn * hn * pa[:, 0, 0] + 2.0 * hn * he * pa[:, 0, 1] + he * he * pa[:, 1, 1] + r
            y = z - hi[a] - (hn * (x[a, 0] - xi[a, 0]) + he * (x[a, 1] - xi[a, 1]))  # (14)
            pht = pa[:, :, 0] * hn[:, None] + pa[:, :, 1] * he[:, None]
            ka = pht / s[:, None]  # K_i = P- H_i^T / S_i
            xn = x[a] + ka * y[:, None]  # (15)
            step = np.abs(xn[:, 0] - xi[a, 0]) + np.abs(xn[:, 1] - xi[a, 1])
            xi[a], k[a] = xn, ka
            hrow[a, 0], hrow[a, 1] = hn, he
            active[a] = step >= tol
        return xi, k, hrow

    def process(
        self, z: float, sigma: float, observer: Geometry, time_s: float, gate: float
    ) -> tuple[bool, float, float | None]:
        """Predict all hypotheses to time_s and, unless every one gates the range out, update and
        reweight them. Returns (accepted, smallest NIS, the mixture's log-likelihood of the range:
        ln sum_i w_i N(y_i; 0, S_i), each NIS clipped at the gate as TargetTracker's; None when no
        hypothesis' is finite)."""
        if time_s < self.time_s:
            raise ValueError(f"cannot predict backwards (dt = {time_s - self.time_s} s)")
        if time_s > self.time_s:
            self.x, self.P = self._predicted(time_s)
        self.time_s = float(time_s)
        lin = self._linearised(z, sigma, observer)
        h, nis = lin[0], lin[5]
        if (h < 1e-9).any():  # on top of a hypothesis H is undefined: it cannot vouch for the range
            nis = np.where(h < 1e-9, math.inf, nis)  # (the gate is the others'), as _update's NIS
        best_nis = float(np.nanmin(nis)) if np.isfinite(nis).any() else math.inf
        with np.errstate(divide="ignore", invalid="ignore"):
            term = self.logw - 0.5 * (np.minimum(nis, gate) + _LN_2PI + np.log(lin[3]))  # (12)
        term = term[np.isfinite(term)]
        mixture = None
        if term.size:
            top = float(term.max())
            mixture = top + math.log(float(np.exp(term - top).sum()))
        if not best_nis <= gate:
            # no hypothesis explains it: an outlier (or a bank that is wrong, which the tracker's
            # consecutive-rejection rule handles); the weights are left alone
            return False, best_nis, mixture
        self.path.add((observer[0], observer[1]))
        _nis, loglik = self._update(z, sigma, observer, lin)
        logw = self.logw + loglik
        logw -= logw.max()
        logw -= math.log(np.exp(logw).sum())  # (re)normalise in log space: no underflow
        keep = logw >= self._prune
        keep[int(np.argmax(logw))] = True
        if not keep.all():
            self.x, self.P = self.x[keep], self.P[keep]
            logw = logw[keep]
        self.logw = logw - math.log(np.exp(logw).sum())
        return True, best_nis, mixture

    # --- what the tracker reads --------------------------------------------------------------

    def best_index(self) -> int:
        return int(np.argmax(self.logw))

    def best(self) -> RangeEKF:
        """The best hypothesis as a new RangeEKF (a copy: changing it does not change the bank)."""
        i = self.best_index()
        f = RangeEKF(self.x[i], self.P[i], self.time_s, self.q, False, self.iterations)
        f.kf.x, f.kf.P = self.x[i].copy(), self.P[i].copy()  # exactly the bank's, not re-symmetrised
        return f

    def health(self, max_position_sigma: float) -> str | None:
        """RangeEKF.health of the best hypothesis (cached per state: asked twice per range)."""
        c = self._health
        if c is not None and c[0] is self.P and c[1] == max_position_sigma:
            return c[2]
        i = self.best_index()
        reason = _health(self.x[i], self.P[i], max_position_sigma)
        self._health = (self.P, max_position_sigma, reason)
        return reason

    def _near_best_mass(self) -> float:
        """Weight of the hypotheses within 3 sigma (of the difference) of the best one."""
        b = self.best_index()
        xs = self.x[:, :2] - self.x[b, :2]
        ps = self.P[:, :2, :2] + self.P[b, :2, :2]
        det = ps[:, 0, 0] * ps[:, 1, 1] - ps[:, 0, 1] ** 2
        dn, de = xs[:, 0], xs[:, 1]
        d2 = ps[:, 1, 1] * dn**2 - 2 * ps[:, 0, 1] * dn * de + ps[:, 0, 0] * de**2
        d2 = d2 / np.maximum(det, 1e-300)
        return float(self.weights[d2 <= 9.0].sum())

    def path_deviation(self) -> float:
        return self.path.deviation()

    def collapsed(self) -> RangeEKF | None:
        """The single filter to continue with, once the weights are decisive, the observer has
        turned enough to rule out the mirror, and the bank's own estimate (the best hypothesis
        with the mixture's covariance about it) has a position sigma below `converged_radius`;
        else None.

        Why the last: weight near the best hypothesis counts every hypothesis within 3 sigma of it,
        and at 5 m of sigma each that is a cluster 15-20 m wide. ring-start.yaml seed 0 run 188
        collapsed at 4.9 s onto a hypothesis 16 m off while one 0.5 m off still had weight 0.06: the
        ranges could not yet tell them apart (the batch MAP over the bank's 49 ranges was 14 m off,
        cost 42.2 against 48.4 at the truth) but the single EKF said 3.5 m, and was 3-4 m off from 10
        to 30 s. A bank that is itself converged has no such cluster left."""
        if self.path.deviation() < self._min_dev or self.path.turn() < self._min_turn:
            return None
        if self._near_best_mass() < self._collapse:
            return None
        _x, p = self.estimate()
        if not p[0, 0] + p[1, 1] < self._converged_radius**2:
            return None
        best = self.best()
        best.second_order = self._second_order  # the single filter runs as configured
        return best

    def estimate(self, time_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(x, P): the best hypothesis for a ring (its mirror pairs weigh the same, and their mean
        lies on the observer's line), the mixture's mean (its MMSE point) for a prior bank, whose
        prior weighs the two sides differently; and the mixture's covariance about that point
        (includes the spread of the other modes), optionally predicted to time_s without changing
        the bank."""
        w = self.weights
        if time_s is None or time_s <= self.time_s:
            xs, ps = self.x, self.P
        else:
            xs, ps = self._predicted(time_s)
        xb = w @ xs if self.around_prior else xs[self.best_index()]
        d = xs - xb
        p = np.einsum("i,ijk->jk", w, ps) + (d.T * w) @ d
        return xb.copy(), 0.5 * (p + p.T)
