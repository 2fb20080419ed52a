"""Moving-target NEES study (issue 3): where the EKF is consistent and where it is not.

Prints, for 100-run seed sets, the averaged NEES's fraction of steps inside the 95% chi-square
band after 5 s and the mean NEES after 5 s, for:
- `law`: the tracker with the paper's law flying on its estimate (tests/test_estimator.py
  `test_nees_consistency_moving` uses this on seed base 1000);
- `circle`: the tracker with the observer circling the true target at 40 m, 0.25 rad/s (the strict
  xfail `test_nees_circle_geometry_moving`);
- `circle-reference`: the same draws through a linear Kalman filter linearised at the *true*
  position (the exact filter for that geometry, consistent by construction);
- `circle-plain`, `circle-iterated`: a bare RangeEKF, first order, and iterated (3 passes).
The target moves exactly as the filter models it (CWNA, q = 0.05), and every prior is drawn from
itself (2 m, 0.5 m/s), so any excess over 4 is the filter's.
Run: python benchmarks/nees_study.py [--bases 1000,3000] [--runs 100] [--cases law,circle]
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

import numpy as np

from rangeloc_mav.config import EstimatorConfig, InitConfig
from rangeloc_mav.estimation.ekf import RangeEKF, chi2_interval, process_noise, transition
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.estimation.tracker import TargetTracker
from rangeloc_mav.guidance import optimal_heading

DT, Q, STEPS, JUDGED_FROM = 0.1, 0.05, 300, 50  # s, m^2/s^3, steps (30 s), step (5 s)
PRIOR_POS, PRIOR_VEL = 2.0, 0.5  # m, m/s


class _Filter:
    """One run's estimator behind a common step(t, z, observer) -> (x, P)."""

    def __init__(self, kind: str, x0: np.ndarray, p0: np.ndarray) -> None:
        self.kind = kind
        if kind in ("law", "circle"):
            init = InitConfig(mode="prior", position=(x0[0], x0[1]), position_sigma=PRIOR_POS,
                              velocity=(x0[2], x0[3]), velocity_sigma=PRIOR_VEL)
            self.tracker = TargetTracker(EstimatorConfig(init=init, q=Q))
        else:
            self.ekf = RangeEKF(x0, p0, 0.0, Q, iterations=3 if kind == "circle-iterated" else 1)

    def step(self, t: float, z: float, obs: tuple[float, float], truth: np.ndarray,
             ) -> tuple[np.ndarray, np.ndarray]:
        if self.kind in ("law", "circle"):
            e = self.tracker.process(RangeMeasurement(t, z), obs).estimate
            return np.array([*e.position, *e.velocity]), e.covariance
        ekf = self.ekf
        ekf.predict(t)
        if self.kind != "circle-reference":
            ekf.update(z, 1.0, obs)
            return ekf.x, ekf.P
        # linear KF about the true position: z - h(truth) = H (truth - x) + noise, exactly
        u = truth[:2] - np.asarray(obs)
        h = math.hypot(u[0], u[1])
        hrow = np.array([u[0] / h, u[1] / h, 0.0, 0.0])
        x, p = ekf.kf.x, ekf.kf.P
        s = hrow @ p @ hrow + 1.0
        k = p @ hrow / s
        ikh = np.eye(4) - np.outer(k, hrow)
        ekf.kf.x = x + k * (z - h - hrow @ (x - truth))
        ekf.kf.P = ikh @ p @ ikh.T + np.outer(k, k)
        return ekf.kf.x, ekf.kf.P


def run(kind: str, seed: int) -> np.ndarray:
    """NEES per step of one run."""
    rng = np.random.default_rng(seed)
    law = kind == "law"
    x = np.array([0.0, 0.0, 5.83 * math.cos(0.54), 5.83 * math.sin(0.54)]) if law else \
        np.array([0.0, 0.0, 2.0, -1.0])
    noise = None if law else rng.normal(0.0, 1.0, STEPS)  # the circle tests draw the noise first
    if not law:
        rng.random(STEPS)  # (and the outlier draws): the same draws as the tests
    p0 = np.diag([PRIOR_POS**2, PRIOR_POS**2, PRIOR_VEL**2, PRIOR_VEL**2])
    x0 = x + rng.multivariate_normal(np.zeros(4), p0)
    filt = _Filter(kind, x0, p0)
    qd, f = process_noise(Q, DT), transition(DT)
    obs, heading = np.array([20.0, 50.0]), 0.0
    nees = np.zeros(STEPS)
    for k in range(STEPS):
        t = k * DT
        if k > 0:
            x = f @ x + rng.multivariate_normal(np.zeros(4), qd)
        if not law:
            obs = np.array([x[0] + 40.0 * math.cos(0.25 * t), x[1] + 40.0 * math.sin(0.25 * t)])
        o = (float(obs[0]), float(obs[1]))
        z = math.hypot(o[0] - x[0], o[1] - x[1]) + (rng.normal(0.0, 1.0) if noise is None else noise[k])
        xe, p = filt.step(t, z, o, x)
        d = x - xe
        nees[k] = d @ np.linalg.solve(p, d)
        if law:
            rel = (o[0] - xe[0], o[1] - xe[1])
            heading = optimal_heading(rel, (xe[2] * DT, xe[3] * DT), heading, 20.0, DT, 1.0)
            obs = obs + 20.0 * DT * np.array([math.cos(heading), math.sin(heading)])
    return nees


def summarise(nees: np.ndarray) -> tuple[float, float]:
    """(fraction of steps after JUDGED_FROM whose run-averaged NEES is inside the band, mean NEES)."""
    runs = nees.shape[0]
    lo, hi = chi2_interval(4 * runs)
    mean = nees[:, JUDGED_FROM:].mean(axis=0)
    inside = float(np.mean((mean >= lo / runs) & (mean <= hi / runs)))
    return inside, float(mean.mean())


def main(argv: list[str] | None = None, out: Callable[[str], None] = print) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bases", default="1000,3000,5000,7000,9000", help="seed bases, comma-separated")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--cases", default="law,circle,circle-reference,circle-plain,circle-iterated")
    args = ap.parse_args(argv)
    out("case              seeds        inside  mean NEES (4 expected)")
    for kind in args.cases.split(","):
        for base in (int(b) for b in args.bases.split(",")):
            inside, mean = summarise(np.array([run(kind, base + i) for i in range(args.runs)]))
            out(f"{kind:17s} {base:5d}+{args.runs:<5d} {inside:6.1%}  {mean:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
