"""Information metrics for range-only localisation: the paper's FIM (Eqs. 4-5) and the PCRLB.

Frames as in the law (docs/guidance.md): `rel_pos` = observer minus target, (north, east), m.
The target state, where one is used, is [north, east, v_north, v_east], the EKF's order.

Equations (paper numbers where the paper has them):
  (4)  FIM_k = sum_i u_i u_i^T / sigma_r^2, u_i = r_i / |r_i| (the range gradient w.r.t. the target
       position is -u_i; the sign drops out of the outer product). Summed over all steps, det(FIM)
       is what the paper's Fig. 5 plots.
  (5)  det of the two-measurement FIM = sin^2(eta_{k+1} - eta_k) / sigma_r^4.
  PCRLB (Tichavsky, Muravchik, Nehorai 1998), additive Gaussian process and measurement noise:
  (P1) Jinf_{k+1} = (Q + F Jinf_k^{-1} F^T)^{-1} + H_{k+1}^T R^{-1} H_{k+1},   Jinf_0 = P0^{-1}
  (P2) F = [[I, dt I], [0, I]],  Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]   (per axis)
  (P3) H = [u^T, 0, 0] (sign irrelevant), R = sigma_r^2, both on the *true* trajectory
  (P4) bound = sqrt(trace of the position block of Jinf^{-1})  (m; floor under any unbiased RMSE)
A slant range (estimation/range_model.py): `rel_pos` may carry a third component, the height
between observer and target; u_i is then the horizontal part of the 3-D unit line of sight,
(dn, de) / sqrt(dn^2 + de^2 + height^2), with |u_i|^2 = (r_h / r)^2 of the planar information.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from rangeloc_mav.estimation.ekf import process_noise, transition  # (P2): the filter's own model

Vec2 = tuple[float, float] | Sequence[float] | np.ndarray


def _unit_los(rel_pos: Vec2) -> tuple[float, float]:
    """The horizontal part of the unit line of sight (the 3-D one when rel_pos has a height)."""
    x, y = float(rel_pos[0]), float(rel_pos[1])
    r = math.hypot(x, y)
    if len(rel_pos) == 3:
        r = math.hypot(r, float(rel_pos[2]))
    if not math.isfinite(r):
        raise ValueError(f"rel_pos must be finite, got {tuple(rel_pos)!r}")
    if r == 0.0:
        raise ValueError("rel_pos is zero: the range to the target must be > 0")
    return x / r, y / r


def _check_sigma(sigma_r: float) -> float:
    sigma_r = float(sigma_r)
    if not (math.isfinite(sigma_r) and sigma_r > 0.0):
        raise ValueError(f"sigma_r must be finite and > 0, got {sigma_r!r}")
    return sigma_r


class FisherAccumulator:
    """Cumulative position FIM of range measurements, Eq. (4) summed over every step.

    Kept as three floats (the matrix is symmetric 2x2): add() is called once per measurement
    in the flight loop and numpy's per-call overhead would dominate.
    """

    __slots__ = ("_ee", "_ne", "_nn", "count")

    def __init__(self) -> None:
        self._nn = 0.0
        self._ne = 0.0
        self._ee = 0.0
        self.count = 0

    def add(self, rel_pos: Vec2, sigma_r: float) -> None:
        """Add one range measurement taken at relative position `rel_pos` with noise std `sigma_r`."""
        ux, uy = _unit_los(rel_pos)
        w = 1.0 / _check_sigma(sigma_r) ** 2
        self._nn += w * ux * ux  # Eq. (4): cos^2 eta / sigma^2
        self._ne += w * ux * uy  # sin(2 eta) / 2 / sigma^2
        self._ee += w * uy * uy  # sin^2 eta / sigma^2
        self.count += 1

    @property
    def matrix(self) -> np.ndarray:
        """The 2x2 FIM (1/m^2), a fresh array."""
        return np.array([[self._nn, self._ne], [self._ne, self._ee]])

    @property
    def det(self) -> float:
        """det(FIM) (1/m^4). Mathematically non-decreasing in add(); in floats to ~1e-16 * trace^2."""
        return self._nn * self._ee - self._ne * self._ne


def one_step_det(rel_pos_k: Vec2, rel_pos_k1: Vec2, sigma_r: float) -> float:
    """Eq. (5): det of the FIM of the two measurements at r_k and r_{k+1}, sin^2(eta_{k+1}-eta_k)/sigma^4."""
    ax, ay = _unit_los(rel_pos_k)
    bx, by = _unit_los(rel_pos_k1)
    s = ax * by - ay * bx  # sin(eta_{k+1} - eta_k) from the unit vectors, no atan2 needed
    return s * s / _check_sigma(sigma_r) ** 4


def _check_prior(p0: np.ndarray | Sequence[Sequence[float]], q: float, sigma_r: float) -> np.ndarray:
    p = np.asarray(p0, dtype=float)
    if p.shape != (4, 4):
        raise ValueError(f"P0 must be 4x4 (state [north, east, v_north, v_east]), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("P0 must be finite")
    if not (math.isfinite(q) and q >= 0.0):
        raise ValueError(f"q must be finite and >= 0, got {q!r}")
    _check_sigma(sigma_r)
    p = 0.5 * (p + p.T)
    try:
        np.linalg.cholesky(p)
    except np.linalg.LinAlgError:
        raise ValueError("P0 must be symmetric positive definite") from None
    return p


def _check_dt(dt: float) -> float:
    dt = float(dt)
    # dt = 0 is allowed: it adds a measurement at the prior's own time (the first range).
    if not (math.isfinite(dt) and dt >= 0.0):
        raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
    return dt


class PosteriorCRLB:
    """Tichavsky's PCRLB recursion (P1) for the CV target under range measurements.

    Information form, literally (P1). `step(dt, rel_pos_true)` predicts the information over dt
    and adds the measurement taken at the true relative position. Before any step the bound is
    the prior's.
    """

    __slots__ = ("info", "q", "sigma_r")

    def __init__(self, P0: np.ndarray | Sequence[Sequence[float]], q: float, sigma_r: float) -> None:
        p0 = _check_prior(P0, q, sigma_r)
        self.q = float(q)
        self.sigma_r = float(sigma_r)
        self.info = np.linalg.inv(p0)  # Jinf_0 = P0^{-1}

    def step(self, dt: float, rel_pos_true: Vec2) -> float:
        """One recursion step (P1); returns the new position RMSE bound (m)."""
        dt = _check_dt(dt)
        ux, uy = _unit_los(rel_pos_true)
        f = transition(dt)
        pred = process_noise(self.q, dt) + f @ np.linalg.inv(self.info) @ f.T  # Q + F J^-1 F^T
        info = np.linalg.inv(0.5 * (pred + pred.T))
        w = 1.0 / self.sigma_r**2  # (P3) H^T R^-1 H touches only the position block
        info[0, 0] += w * ux * ux
        info[0, 1] += w * ux * uy
        info[1, 0] += w * ux * uy
        info[1, 1] += w * uy * uy
        self.info = 0.5 * (info + info.T)
        return self.position_rmse_bound

    @property
    def position_rmse_bound(self) -> float:
        """(P4) sqrt(trace of the position block of Jinf^{-1}), m."""
        cov = np.linalg.inv(self.info)
        return math.sqrt(cov[0, 0] + cov[1, 1])


def pcrlb_series(
    rel_positions: np.ndarray | Sequence[Sequence[float]],
    dts: np.ndarray | Sequence[float] | float,
    P0: np.ndarray | Sequence[Sequence[float]],
    q: float,
    sigma_r: float,
) -> np.ndarray:
    """Position RMSE bound (m) after each of N measurements, shape (N,).

    rel_positions (N, 2): true observer-minus-target positions at the measurements; (N, 3) with
    the height between them as the third column for slant ranges.
    dts (N,) or scalar: time from the previous measurement (for the first one: from P0's time;
    0 adds the first range at P0's time). Same recursion as PosteriorCRLB, run in covariance
    form: by the matrix-inversion lemma (P1) is a Kalman update with the true H, so one scalar
    division per step replaces two 4x4 inversions, and the F, Q, H of all steps are built at once.
    """
    p = _check_prior(P0, q, sigma_r)
    r = np.asarray(rel_positions, dtype=float)
    if r.ndim != 2 or r.shape[1] not in (2, 3):
        raise ValueError(f"rel_positions must have shape (N, 2) or (N, 3), got {r.shape}")
    n = r.shape[0]
    d = np.broadcast_to(np.asarray(dts, dtype=float), (n,)).copy()
    if not np.all(np.isfinite(d)) or np.any(d < 0.0):
        raise ValueError("dts must be finite and >= 0")
    if not np.all(np.isfinite(r)):
        raise ValueError("rel_positions must be finite")
    rng = np.hypot(r[:, 0], r[:, 1])
    if r.shape[1] == 3:
        rng = np.hypot(rng, r[:, 2])
    if np.any(rng == 0.0):
        raise ValueError("rel_positions has a zero range: the range to the target must be > 0")
    h = np.zeros((n, 4))
    h[:, :2] = r[:, :2] / rng[:, None]  # (P3)
    f = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    f[:, 0, 2] = d
    f[:, 1, 3] = d
    qa, qb, qc = q * d**3 / 3.0, q * d**2 / 2.0, q * d  # (P2): process_noise, one per step
    qm = np.zeros((n, 4, 4))
    qm[:, 0, 0] = qm[:, 1, 1] = qa
    qm[:, 0, 2] = qm[:, 2, 0] = qm[:, 1, 3] = qm[:, 3, 1] = qb
    qm[:, 2, 2] = qm[:, 3, 3] = qc
    var = float(sigma_r) ** 2
    out = np.empty(n)
    for k in range(n):
        p = f[k] @ p @ f[k].T + qm[k]  # (Q + F Jinf^-1 F^T): the predicted bound
        ph = p @ h[k]
        gain = ph / (h[k] @ ph + var)  # (.)^-1 + H^T R^-1 H, inverted by the matrix-inversion lemma
        a = np.eye(4) - np.outer(gain, h[k])
        p = a @ p @ a.T + var * np.outer(gain, gain)  # Joseph form: stays SPD when P >> sigma^2
        out[k] = math.sqrt(p[0, 0] + p[1, 1])
    return out
