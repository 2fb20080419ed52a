"""Range-only EKF for a constant-velocity target, on filterpy's ExtendedKalmanFilter.

State x = [north, east, v_north, v_east] of the target (local NED, m and m/s).
filterpy's `ExtendedKalmanFilter` holds the state (x, P, F, Q, R, y, S, SI, K, x_prior,
P_prior, x_post, P_post keep their filterpy meaning), but the 4x4 algebra is written out
here: filterpy's generic `predict()`/`update()` rebuild F and H, invert a 1x1 S with
`linalg.inv` and call Python callbacks for h and H, about 2x slower (see
benchmarks/bench_ekf.py). The equations are the same ones filterpy implements, and
tests/test_estimator.py checks the two agree to 1e-9.

Equations (numbered for the comments below; CWNA model, Bar-Shalom, Li & Kirubarajan,
"Estimation with Applications to Tracking and Navigation", 2001, sec. 6.2.2):

    (1)  F  = [[I, dt I], [0, I]]
    (2)  Q  = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]
    (3)  x- = F x
    (4)  P- = F P F^T + Q
    (5)  h(x) = |p_obs - p_target| in 3-D,   H = dh/dx = [(p_target - p_obs)_horizontal^T / h, 0, 0]
         (estimation/range_model.py (R1)-(R3): the observer's height above the target enters h)
    (6)  y  = z - h(x-)
    (7)  S  = H P- H^T + R,           R = sigma^2
    (8)  NIS = y^2 / S;  gate: NIS <= chi2_1^{-1}(gate_probability)
    (9)  K  = P- H^T / S
    (10) x+ = x- + K y
    (11) P+ = (I - K H) P- (I - K H)^T + K R K^T        (Joseph form, stays SPD)
    (12) log-likelihood = -1/2 (NIS + ln(2 pi S))

Optional iterated update (`iterations` > 1, Gauss-Newton on the range; Bar-Shalom et al. sec.
10.3.2), from x_0 = x-, each pass re-linearised at the last iterate with the prior's P-:
    (13) h(x_i), H_i = dh/dx at x_i
    (14) y_i = z - h(x_i) - H_i (x- - x_i),   S_i = H_i P- H_i^T + R
    (15) x_{i+1} = x- + K_i y_i,               K_i = P- H_i^T / S_i
    (16) P+ = (I - K_i H_i) P- (I - K_i H_i)^T + K_i R K_i^T   with the last pass's K_i, H_i
One pass is (9)-(11). Stopped once a pass moves the position by well below the range noise.

Optional second-order correction (`second_order=True`, the Gaussian second-order filter,
Bar-Shalom et al. sec. 10.3.3, written out for the range): the range is curved across the line
of sight, d2h/dp2 = t t^T / h with t the unit tangent in the plane (range_model.second_order_terms,
(R4), adds the radial curvature (height / h)^2 / h of a slant range), so with the tangential
position variance v_t = t^T P- t
    (6')  y = z - (h(x-) + v_t / (2 h))
    (7')  S = H P- H^T + R + v_t^2 / (2 h^2)
Both terms vanish once the position is known to well below the range (v_t << h^2) and the filter
is then the plain EKF; while the position is a wide arc (the ring bank, a poor prior) they keep
the filter from becoming overconfident, which is how range-only EKFs usually lock onto a wrong
answer.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from rangeloc_mav.estimation.range_model import Geometry, second_order_terms, slant_range

_LN_2PI = math.log(2.0 * math.pi)
_EYE4 = np.eye(4)
# Position variance below this (m^2) means the covariance collapsed: the filter would
# ignore every future range. 1e-8 m^2 is (0.1 mm)^2, far below any real range sensor.
_MIN_POSITION_VARIANCE = 1e-8


def chi2_1_quantile(p: float) -> float:
    """Quantile p of chi-square with 1 dof: a squared standard normal, so ((Phi^-1((1+p)/2))^2."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {p}")
    return NormalDist().inv_cdf(0.5 * (1.0 + p)) ** 2


def process_noise(q: float, dt: float) -> np.ndarray:
    """Eq. (2): discretised continuous white-noise acceleration, spectral density q (m^2/s^3)."""
    a, b, c = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
    return np.array([[a, 0.0, b, 0.0], [0.0, a, 0.0, b], [b, 0.0, c, 0.0], [0.0, b, 0.0, c]])


def transition(dt: float) -> np.ndarray:
    """Eq. (1): constant-velocity transition over dt seconds."""
    return np.array([[1.0, 0.0, dt, 0.0], [0.0, 1.0, 0.0, dt], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def predict_state(x: np.ndarray, p: np.ndarray, q: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (3)-(4) without touching any filter: returns new (x, P)."""
    f = transition(dt)
    return f @ x, f @ p @ f.T + process_noise(q, dt)


class RangeEKF:
    """One EKF on one target hypothesis. `time_s` is the time the state refers to."""

    __slots__ = ("_health", "iterations", "kf", "q", "second_order", "time_s")

    def __init__(
        self, x0: np.ndarray, p0: np.ndarray, time_s: float, q: float, second_order: bool = False,
        iterations: int = 1,
    ) -> None:
        x0 = np.asarray(x0, dtype=float).reshape(4)
        p0 = np.asarray(p0, dtype=float).reshape(4, 4)
        self.kf = ExtendedKalmanFilter(dim_x=4, dim_z=1)
        # 1-D x: the explicit algebra below is written for it (filterpy accepts either shape).
        self.kf.x = x0.copy()
        self.kf.P = 0.5 * (p0 + p0.T)
        self.q = float(q)
        self.second_order = bool(second_order)
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        self.iterations = int(iterations)
        self.time_s = float(time_s)
        self._health: tuple[np.ndarray, np.ndarray, float, str | None] | None = None

    # --- views ------------------------------------------------------------------------------

    @property
    def x(self) -> np.ndarray:
        return self.kf.x

    @property
    def P(self) -> np.ndarray:  # the filterpy / textbook name
        return self.kf.P

    def copy(self) -> RangeEKF:
        return RangeEKF(self.kf.x, self.kf.P, self.time_s, self.q, self.second_order, self.iterations)

    def predicted(self, time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """State and covariance at time_s (>= self.time_s) without changing the filter."""
        return predict_state(self.kf.x, self.kf.P, self.q, max(0.0, time_s - self.time_s))

    # --- the filter -------------------------------------------------------------------------

    def predict(self, time_s: float) -> None:
        """Eqs. (1)-(4) over dt = time_s - self.time_s (the caller guarantees dt >= 0)."""
        dt = time_s - self.time_s
        if dt < 0.0:
            raise ValueError(f"cannot predict backwards (dt = {dt} s)")
        kf = self.kf
        if dt > 0.0:
            f = transition(dt)  # (1)
            kf.F = f
            kf.Q = process_noise(self.q, dt)  # (2)
            kf.x = f @ kf.x  # (3)
            kf.P = f @ kf.P @ f.T + kf.Q  # (4)
        self.time_s = float(time_s)
        kf.x_prior = kf.x
        kf.P_prior = kf.P

    def innovation(self, z: float, sigma: float, observer: Geometry) -> tuple[float, float, float]:
        """Eqs. (5)-(8) at the current (predicted) state: returns (y, S, NIS)."""
        x, p = self.kf.x, self.kf.P
        dn, de = x[0] - observer[0], x[1] - observer[1]
        h = slant_range(dn, de, observer[2])  # (5)
        if h < 1e-9:  # on top of the target hypothesis: H undefined; the range is gated, as in update
            return z - h, math.inf, math.inf
        y, s, _, _ = self._linearised(z, sigma * sigma, dn, de, observer[2], h, p)
        return y, s, y * y / s  # (8)

    def update(
        self, z: float, sigma: float, observer: Geometry, gate: float = math.inf
    ) -> tuple[bool, float, float]:
        """Eqs. (5)-(12), iterated (13)-(16) when `iterations` > 1, second-order (6')-(7') when
        `second_order`. Returns (accepted, NIS, log-likelihood) of the range at the predicted state;
        a gated range leaves x, P unchanged."""
        kf = self.kf
        x, p = kf.x, kf.P
        on, oe, height = observer
        dn, de = x[0] - on, x[1] - oe
        hr = slant_range(dn, de, height)  # (5)
        if hr < 1e-9:
            return False, math.inf, -math.inf
        r = sigma * sigma
        y, s, hrow, ri0 = self._linearised(z, r, dn, de, height, hr, p)  # (6)-(7) or (6')-(7') at x-
        nis = y * y / s  # (8)
        loglik = -0.5 * (nis + _LN_2PI + math.log(s))  # (12)
        if not nis <= gate:  # also catches NaN
            return False, nis, loglik
        # Gauss-Newton on the range (13)-(15); one pass is the EKF's (9)-(10). The first pass is
        # linearised at x_0 = x-, as the gate was: (13)-(14) give the gate's y and S again.
        xi, yi, si, ri = x, y, s, ri0
        for i in range(self.iterations):
            if i:
                dn, de = xi[0] - on, xi[1] - oe
                hi = slant_range(dn, de, height)  # (13) h(x_i)
                if hi < 1e-9:  # the iterate reached the observer: keep the last step
                    break
                yi, si, hrow, ri = self._linearised(z, r, dn, de, height, hi, p)  # at x_i, with P-
                yi -= float(hrow @ (x - xi))  # (14) y_i = z - h(x_i) - H_i (x- - x_i)
            pht = p @ hrow
            k = pht / si  # (9) K_i = P- H_i^T / S_i
            xn = x + k * yi  # (15) x_{i+1} = x- + K_i y_i
            step = abs(xn[0] - xi[0]) + abs(xn[1] - xi[1])
            xi = xn
            if step < 1e-4 * (1.0 + sigma):  # converged (well below the range noise)
                break
        kf.x = xi  # (10)
        ikh = _EYE4 - k[:, None] * hrow  # I - K H (np.outer's own product, without its call)
        # (11)/(16) Joseph form with the last K_i, H_i; with (7') its "R" is S_i - H_i P- H_i^T
        kf.P = ikh @ p @ ikh.T + ri * (k[:, None] * k)
        kf.y = y
        kf.S = s
        kf.SI = 1.0 / s
        kf.K = k
        kf.x_post = kf.x
        kf.P_post = kf.P
        return True, nis, loglik

    def _linearised(
        self, z: float, r: float, dn: float, de: float, height: float, h: float, p: np.ndarray
    ) -> tuple[float, float, np.ndarray, float]:
        """(y, S, H, R_eff) of Eqs. (5)-(7) (or (6')-(7')) linearised at a point dn, de from the observer
        (horizontally) and `height` below it, at slant range h."""
        hn, he = dn / h, de / h
        hrow = np.array([hn, he, 0.0, 0.0])  # H, (5)
        y = z - h  # (6)
        if self.second_order:
            bias, var = second_order_terms(dn, de, height, p)
            y -= bias  # (6') bias 1/2 tr(Hess P)
            r += var  # (7') 1/2 tr(Hess P Hess P), added like noise
        s = hn * hn * p[0, 0] + 2.0 * hn * he * p[0, 1] + he * he * p[1, 1] + r  # (7)
        return y, s, hrow, r

    # --- health -----------------------------------------------------------------------------

    def health(self, max_position_sigma: float) -> str | None:
        """None when healthy, else the reason: NaN/inf, not SPD, collapsed or exploded covariance.

        Cached per (x, P) object: the tracker asks twice per step (after the update and for the
        estimate), and the SPD test is the costly part. predict/update assign new arrays, so a new
        state is always checked; code that edits kf.x or kf.P in place must assign a new array.
        """
        x, p = self.kf.x, self.kf.P
        c = self._health
        if c is not None and c[0] is x and c[1] is p and c[2] == max_position_sigma:
            return c[3]
        reason = _health(x, p, max_position_sigma)
        self._health = (x, p, max_position_sigma, reason)
        return reason


def _health(x: np.ndarray, p: np.ndarray, max_position_sigma: float) -> str | None:
    """The checks, on Python floats and written out for the 4x4 (a Cholesky P = L L^T: P is positive
    definite iff every pivot is > 0): ~3x faster than a loop over generic rows, ~10x than numpy's
    per-call overhead."""
    x0, x1, x2, x3 = x.tolist()
    (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23), (a30, a31, a32, a33) = p.tolist()
    total = (x0 + x1 + x2 + x3 + a00 + a01 + a02 + a03 + a10 + a11 + a12 + a13
             + a20 + a21 + a22 + a23 + a30 + a31 + a32 + a33)
    if not math.isfinite(total):  # any NaN or inf (inf - inf is NaN too)
        return "state or covariance not finite"
    big = 1.0 + max(abs(a00), abs(a01), abs(a02), abs(a03), abs(a10), abs(a11), abs(a12), abs(a13),
                    abs(a20), abs(a21), abs(a22), abs(a23), abs(a30), abs(a31), abs(a32), abs(a33))
    tol = 1e-9 * big
    if (abs(a01 - a10) > tol or abs(a02 - a20) > tol or abs(a03 - a30) > tol or abs(a12 - a21) > tol
            or abs(a13 - a31) > tol or abs(a23 - a32) > tol):
        return "covariance not symmetric"
    if not a00 > 0.0:
        return "covariance not positive definite"
    l00 = math.sqrt(a00)
    l10, l20, l30 = a10 / l00, a20 / l00, a30 / l00
    d = a11 - l10 * l10
    if not d > 0.0:
        return "covariance not positive definite"
    l11 = math.sqrt(d)
    l21, l31 = (a21 - l20 * l10) / l11, (a31 - l30 * l10) / l11
    d = a22 - l20 * l20 - l21 * l21
    if not d > 0.0:
        return "covariance not positive definite"
    l32 = (a32 - l30 * l20 - l31 * l21) / math.sqrt(d)
    d = a33 - l30 * l30 - l31 * l31 - l32 * l32
    if not d > 0.0:
        return "covariance not positive definite"
    if min(a00, a11) < _MIN_POSITION_VARIANCE:
        return "covariance collapsed"
    if a00 + a11 > max_position_sigma**2:
        return "covariance exploded"
    return None
