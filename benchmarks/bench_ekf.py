"""Median microseconds per predict + gate + update of one RangeEKF step (printed, not a timed test).

Also times filterpy's own generic predict()/update() on the same problem for comparison.
Run: /work/venv/bin/python benchmarks/bench_ekf.py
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


def _scenario() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observer on a 40 m circle around a stationary target at the origin; noisy ranges."""
    rng = np.random.default_rng(1)
    t = np.arange(STEPS) * DT
    obs = np.column_stack([40.0 * np.cos(0.25 * t), 40.0 * np.sin(0.25 * t)])
    z = np.hypot(obs[:, 0], obs[:, 1]) + rng.normal(0.0, SIGMA, STEPS)
    return t, obs, z


def bench_range_ekf() -> float:
    t, obs, z = _scenario()
    gate = chi2_1_quantile(0.9999)
    observers = [(float(a), float(b)) for a, b in obs]
    zs = [float(v) for v in z]
    runs = []
    for _ in range(REPEATS):
        f = RangeEKF(np.array([3.0, -2.0, 0.0, 0.0]), np.diag([25.0, 25.0, 1.0, 1.0]), 0.0, Q)
        t0 = time.perf_counter()
        for i in range(1, STEPS):
            f.predict(float(t[i]))
            f.update(zs[i], SIGMA, observers[i], gate)
        runs.append((time.perf_counter() - t0) / (STEPS - 1) * 1e6)
    return statistics.median(runs)


def bench_filterpy() -> float:
    _t, obs, z = _scenario()
    gate = chi2_1_quantile(0.9999)
    runs = []
    for _ in range(REPEATS):
        kf = ExtendedKalmanFilter(dim_x=4, dim_z=1)
        kf.x = np.array([[3.0], [-2.0], [0.0], [0.0]])
        kf.P = np.diag([25.0, 25.0, 1.0, 1.0])
        kf.R = np.array([[SIGMA**2]])
        t0 = time.perf_counter()
        for i in range(1, STEPS):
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
        runs.append((time.perf_counter() - t0) / (STEPS - 1) * 1e6)
    return statistics.median(runs)


def main() -> None:
    print(f"RangeEKF predict+gate+update: {bench_range_ekf():.1f} us/step (median of {REPEATS} x {STEPS})")
    print(f"filterpy predict()+update() with the same gate: {bench_filterpy():.1f} us/step")


if __name__ == "__main__":
    main()
