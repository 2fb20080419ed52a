"""Median microseconds per predict + gate + update of one RangeEKF step.

Moved here from benchmarks/bench_ekf.py (the estimator's benchmark) so that `rangeloc-mav bench`
measures the EKF with the same code; the script is now a thin wrapper around `measure_ekf`.
Also times filterpy's own generic predict()/update() on the same problem for comparison.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from rangeloc_mav.estimation.ekf import RangeEKF, chi2_1_quantile, process_noise, transition

STEPS = 2000
REPEATS = 7
DT = 0.1
Q = 0.05
SIGMA = 1.0
EKF_GOAL_US = 50.0


def _scenario(steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observer on a 40 m circle around a stationary target at the origin; noisy ranges."""
    rng = np.random.default_rng(1)
    t = np.arange(steps) * DT
    obs = np.column_stack([40.0 * np.cos(0.25 * t), 40.0 * np.sin(0.25 * t)])
    z = np.hypot(obs[:, 0], obs[:, 1]) + rng.normal(0.0, SIGMA, steps)
    return t, obs, z


def bench_range_ekf(repeats: int = REPEATS, steps: int = STEPS) -> float:
    """Median over repeats of the mean us per RangeEKF predict + gate + update."""
    t, obs, z = _scenario(steps)
    gate = chi2_1_quantile(0.9999)
    observers = [(float(a), float(b), 0.0) for a, b in obs]
    zs = [float(v) for v in z]
    runs = []
    for _ in range(repeats):
        f = RangeEKF(np.array([3.0, -2.0, 0.0, 0.0]), np.diag([25.0, 25.0, 1.0, 1.0]), 0.0, Q)
        t0 = time.perf_counter()
        for i in range(1, steps):
            f.predict(float(t[i]))
            f.update(zs[i], SIGMA, observers[i], gate)
        runs.append((time.perf_counter() - t0) / (steps - 1) * 1e6)
    return statistics.median(runs)


def bench_filterpy(repeats: int = REPEATS, steps: int = STEPS) -> float:
    """The same problem through filterpy's generic ExtendedKalmanFilter, us per step."""
    _t, obs, z = _scenario(steps)
    gate = chi2_1_quantile(0.9999)
    runs = []
    for _ in range(repeats):
        kf = ExtendedKalmanFilter(dim_x=4, dim_z=1)
        kf.x = np.array([[3.0], [-2.0], [0.0], [0.0]])
        kf.P = np.diag([25.0, 25.0, 1.0, 1.0])
        kf.R = np.array([[SIGMA**2]])
        t0 = time.perf_counter()
        for i in range(1, steps):
            o = obs[i]

            def hx(x: np.ndarray, o: np.ndarray = o) -> np.ndarray:
                return np.array([[math.hypot(x[0, 0] - o[0], x[1, 0] - o[1])]])

            def jac(x: np.ndarray, o: np.ndarray = o) -> np.ndarray:
                d = math.hypot(x[0, 0] - o[0], x[1, 0] - o[1])
                return np.array([[(x[0, 0] - o[0]) / d, (x[1, 0] - o[1]) / d, 0.0, 0.0]])

            kf.F = transition(DT)
            kf.Q = process_noise(Q, DT)
            kf.predict()
            h = jac(kf.x)
            y = z[i] - hx(kf.x)[0, 0]
            s = float((h @ kf.P @ h.T)[0, 0]) + SIGMA**2
            if y * y / s <= gate:  # the same gate, computed outside filterpy
                kf.update(np.array([[z[i]]]), jac, hx)
        runs.append((time.perf_counter() - t0) / (steps - 1) * 1e6)
    return statistics.median(runs)


def measure_ekf(repeats: int = REPEATS, steps: int = STEPS, filterpy: bool = True) -> dict[str, float]:
    """ekf_us (RangeEKF) and, when asked, filterpy_us on the same ranges."""
    out = {"ekf_us": bench_range_ekf(repeats, steps)}
    if filterpy:
        out["filterpy_us"] = bench_filterpy(repeats, steps)
    return out
