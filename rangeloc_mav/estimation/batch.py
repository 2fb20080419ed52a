"""Batch re-linearisation of the start: Gauss-Newton MAP over the prior and every range so far.

A recursive EKF linearises each range once, at the estimate it has at that moment. At the start
the estimate is poor (a 10 m prior at 50 m is a 20 m arc of the range ring), so the first ranges
are linearised far from the truth and the errors of those early linearisations stay in the state
(with a small q they are never forgotten). The cure is to re-linearise them at the current best
estimate: for the first `batch_window` seconds after a prior start, the tracker keeps the accepted
ranges and, after each EKF update, replaces the EKF's state and covariance with the maximum a
posteriori estimate of the target's state at the window's start given the prior and all those
ranges, found by Gauss-Newton (Bar-Shalom, Li & Kirubarajan 2001, sec. 3.4; the batch counterpart
of the iterated EKF):

    (B1) p_k(x) = p + (t_k - t0) v                      x = [p, v] at t0 (CV, no process noise)
    (B2) h_k(x) = sqrt(|p_k(x) - o_k|^2 + height_k^2)   (range_model (R1): the slant range)
         J_k = dh_k/dx = [u_k^T, (t_k - t0) u_k^T],  u_k = (p_k - o_k)/h_k
    (B3) cost(x) = (x - x0)^T P0^-1 (x - x0) + sum_k (z_k - h_k(x))^2 / sigma_k^2
    (B4) A = P0^-1 + sum_k J_k^T J_k / sigma_k^2          (Gauss-Newton Hessian / 2)
    (B5) b = P0^-1 (x0 - x) + sum_k J_k^T (z_k - h_k(x)) / sigma_k^2
    (B6) x <- x + A^-1 b                                 (halved while the cost grows)
    (B7) P(t0) = A^-1;  at t: x(t) = F x,  P(t) = F A^-1 F^T + Q(q, t - t0)
    (B8) each solve runs (B4)-(B6) from the last solution and from the prior mean x0, and keeps the
         second only when its cost is lower by more than 2 ln 99 (COLD_START_MARGIN)

Within the window the model has no process noise (B1); (B7) adds the process noise of the
window's length, so the hand-over to the EKF (q > 0) is not overconfident. The window is short
(seconds), so its cost is bounded: at most window x rate ranges, vectorised, twice (B8).

Why (B8): the range-only posterior of a start has more than one local mode, and a Gauss-Newton
warm-started from its last solution stays in whichever it is in. paper.yaml, band, seed 100, run 998
(a prior 11.5 m off, 1.1 sigma): at 2.0 s two modes fit equally (costs 26.1 / 26.3), the warm start
took the wrong one and followed it (42 m off at 2.4 s, cost 38.1 against 28.8 for the mode found from
the prior mean; 60 m at 3.5 s), the consistency monitor restarted from a ring at 4.6 s, and the ring
bank was still 5-10 m off after 10 s. With (B8) the filter leaves the wrong mode at 2.4 s.
"""

from __future__ import annotations

import math

import numpy as np

from rangeloc_mav.estimation.ekf import predict_state
from rangeloc_mav.estimation.range_model import Geometry, slant_ranges


class StartBatch:
    """The prior at t0 and the ranges accepted since; `solve` gives the MAP state at a time."""

    __slots__ = ("_data", "_info0", "_n", "p0", "t0", "x0", "xmap")

    MAX_ITERATIONS = 5
    # The solve from the prior mean replaces the warm-started one only when its cost (B3) is lower by
    # more than this: a likelihood ratio of 99:1, as decisive as the ring bank's collapse weight. With a
    # margin of 1 it also switched in 7 of paper.yaml's 100 orbit runs (close passes, min range 0.9 m;
    # RMSE at 5 s 1.218 -> 1.264 m); with this one in 1 of them, not at a checkpoint.
    COLD_START_MARGIN = 2.0 * math.log(99.0)

    def __init__(self, x0: np.ndarray, p0: np.ndarray, t0: float) -> None:
        self.x0 = np.asarray(x0, dtype=float).copy()
        self.p0 = np.asarray(p0, dtype=float).copy()
        self._info0 = np.linalg.inv(self.p0)  # P0^-1 of (B3)
        self.t0 = float(t0)
        self.xmap = self.x0.copy()  # the last solution, at t0: the next solve starts here
        # one row per range: t - t0, observer north, observer east, z, 1/sigma^2, height, and the
        # learned noise scale sigma was computed with (estimation/noise.py) (grown by doubling)
        self._data = np.empty((64, 7))
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def add(self, time_s: float, z: float, sigma: float, observer: Geometry, noise_scale: float = 1.0,
            ) -> None:
        if self._n == self._data.shape[0]:
            self._data = np.concatenate([self._data, np.empty_like(self._data)])
        self._data[self._n] = (time_s - self.t0, observer[0], observer[1], z, 1.0 / (sigma * sigma),
                               observer[2], noise_scale)
        self._n += 1

    def _residuals(self, x: np.ndarray, dt: np.ndarray, o: np.ndarray, z: np.ndarray,
                   w: np.ndarray, height: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        d = x[:2] + dt[:, None] * x[2:] - o  # (B1) p_k - o_k
        h = slant_ranges(d[:, 0], d[:, 1], height)  # (B2)
        res = z - h
        dx0 = x - self.x0
        cost = float(dx0 @ self._info0 @ dx0 + (w * res * res).sum())  # (B3)
        return cost, d, h, res

    def solve(
        self, q: float, time_s: float, noise_scale: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """(x, P) at time_s by (B4)-(B7), or None when the geometry is degenerate.

        Every range is weighted with the range noise learned by now (`noise_scale`, estimation/noise.py),
        not the one it was added with: a start's early ranges are re-weighted once the noise is known.

        (B8): Gauss-Newton from the last solution and, when that is not the prior mean, from the prior
        mean too; the second replaces the first only when its cost is lower by COLD_START_MARGIN.
        """
        data = self._data[: self._n]
        dt, o, z, w, height = data[:, 0], data[:, 1:3], data[:, 3], data[:, 4], data[:, 5]
        if noise_scale != 1.0 or (data[:, 6] != 1.0).any():
            w = w * (data[:, 6] / noise_scale) ** 2
        args = (dt, o, z, w, height)
        best = self._gauss_newton(self.xmap, *args)
        if not np.array_equal(self.xmap, self.x0):
            cold = self._gauss_newton(self.x0, *args)
            if cold is not None and (best is None or cold[1] < best[1] - self.COLD_START_MARGIN):
                best = cold
        if best is None:
            return None
        x, cost, d, h = best
        jac = _jacobian(d, h, dt)
        a = self._info0 + (jac.T * w) @ jac  # (B4) at the solution
        p = np.linalg.inv(a)  # (B7) P(t0)
        if not (np.isfinite(x).all() and np.isfinite(p).all()) or not math.isfinite(cost):
            return None
        self.xmap = x
        return predict_state(x, 0.5 * (p + p.T), q, max(0.0, time_s - self.t0))  # (B7)

    def _gauss_newton(
        self, x: np.ndarray, dt: np.ndarray, o: np.ndarray, z: np.ndarray, w: np.ndarray,
        height: np.ndarray,
    ) -> tuple[np.ndarray, float, np.ndarray, np.ndarray] | None:
        """(B4)-(B6) from x: (x, cost, p_k - o_k, h_k) at the solution, or None on top of an observer."""
        x = x.copy()
        cost, d, h, res = self._residuals(x, dt, o, z, w, height)
        for _ in range(self.MAX_ITERATIONS):
            if (h < 1e-9).any():
                return None
            jac = _jacobian(d, h, dt)  # (B2) J_k, one row per range
            jw = jac.T * w
            a = self._info0 + jw @ jac  # (B4)
            b = self._info0 @ (self.x0 - x) + jw @ res  # (B5)
            step = np.linalg.solve(a, b)  # (B6)
            for _halving in range(4):
                xn = x + step
                cn, dn, hn, rn = self._residuals(xn, dt, o, z, w, height)
                if cn <= cost:
                    break
                step = 0.5 * step
            else:
                break  # no descent along the Gauss-Newton direction: x is (numerically) the MAP
            x, cost, d, h, res = xn, cn, dn, hn, rn
            if abs(step[0]) + abs(step[1]) < 1e-4 and abs(step[2]) + abs(step[3]) < 1e-4:
                break
        if (h < 1e-9).any():
            return None
        return x, cost, d, h


def _jacobian(d: np.ndarray, h: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """(B2): rows [u_k^T, (t_k - t0) u_k^T], u_k = d_k / h_k."""
    jac = np.empty((d.shape[0], 4))
    u = jac[:, :2]
    np.divide(d, h[:, None], out=u)
    np.multiply(dt[:, None], u, out=jac[:, 2:])
    return jac
