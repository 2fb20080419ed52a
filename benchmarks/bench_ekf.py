"""Median us per estimator step (printed, not a timed test). Goal: <= 50 us per predict+gate+update.

Prints three figures on the same ranges (observer on a 40 m circle around the target, 10 Hz):
- the plain first-order RangeEKF, predict + gate + update (rangeloc_mav.evaluation.bench_ekf, the
  code `rangeloc-mav bench` uses), and filterpy's generic predict()/update() for comparison;
- what the tracker runs by default per step: the second-order (curvature) update and gate plus the
  health check (RangeEKF.health, asked twice per step, cached);
- TargetTracker.process end to end with the default EstimatorConfig and a prior start, after its
  batch window (steady state: check_range, predict, gate, update, health, the Estimate it returns),
  and the same for the first 5 s (the batch Gauss-Newton start runs on every range there);
- TargetModelSet (the service's estimator: two trackers, estimation/model_set.py) on the same
  ranges: process() on the hot path and catch_up() beside it;
- TargetTracker.process with a `ring` start while the ring bank runs (24 hypotheses from the first
  range, pruned as the weights separate, until the bank collapses to one EKF).
Run: python benchmarks/bench_ekf.py
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from rangeloc_mav.config import EstimatorConfig, InitConfig
from rangeloc_mav.estimation.ekf import RangeEKF, chi2_1_quantile
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.estimation.model_set import TargetModelSet
from rangeloc_mav.estimation.tracker import TargetTracker
from rangeloc_mav.evaluation.bench_ekf import DT as DT_S
from rangeloc_mav.evaluation.bench_ekf import (
    EKF_GOAL_US,
    REPEATS,
    SIGMA,
    STEPS,
    Q,
    _scenario,
    bench_filterpy,
    bench_range_ekf,
)


def bench_default_ekf(repeats: int = REPEATS, steps: int = STEPS) -> float:
    """us per step of what the tracker does with its one EKF: second-order predict + gate + update,
    then the health check twice (after the update and for the estimate; the second hits the cache)."""
    t, obs, z = _scenario(steps)
    gate = chi2_1_quantile(EstimatorConfig().gate_probability)
    observers = [(float(a), float(b), 0.0) for a, b in obs]
    zs = [float(v) for v in z]
    runs = []
    for _ in range(repeats):
        p0 = np.diag([25.0, 25.0, 1.0, 1.0])
        f = RangeEKF(np.array([3.0, -2.0, 0.0, 0.0]), p0, 0.0, Q, second_order=True)
        t0 = time.perf_counter()
        for i in range(1, steps):
            f.predict(float(t[i]))
            f.update(zs[i], SIGMA, observers[i], gate)
            f.health(1e4)
            f.health(1e4)
        runs.append((time.perf_counter() - t0) / (steps - 1) * 1e6)
    return statistics.median(runs)


def _prior_start_ranges(steps: int) -> tuple[EstimatorConfig, int, list[RangeMeasurement],
                                              list[tuple[float, float, float]]]:
    """The default config with a prior start, the batch window's length in steps, and the circle's
    ranges and observer positions."""
    t, obs, z = _scenario(steps)
    cfg = EstimatorConfig(q=Q, init=InitConfig(mode="prior", position=(3.0, -2.0), position_sigma=5.0,
                                               velocity_sigma=1.0))
    n_window = round(cfg.batch_window / (t[1] - t[0])) + 1
    ms = [RangeMeasurement(float(a), float(b)) for a, b in zip(t, z, strict=True)]
    observers = [(float(a), float(b), 0.0) for a, b in obs]
    return cfg, n_window, ms, observers


def bench_tracker(repeats: int = REPEATS, steps: int = STEPS, window: bool = False) -> float:
    """us per TargetTracker.process with the default config and a prior start; `window`: only the
    first batch_window seconds (batch start), else the steps after it."""
    cfg, n_window, ms, observers = _prior_start_ranges(steps)
    runs = []
    for _ in range(repeats):
        tr = TargetTracker(cfg)
        for i in range(n_window):
            if i == 1 and window:
                t0 = time.perf_counter()
            tr.process(ms[i], observers[i])
        if window:
            runs.append((time.perf_counter() - t0) / (n_window - 1) * 1e6)
            continue
        t0 = time.perf_counter()
        for i in range(n_window, steps):
            tr.process(ms[i], observers[i])
        runs.append((time.perf_counter() - t0) / (steps - n_window) * 1e6)
    return statistics.median(runs)


def bench_model_set(repeats: int = REPEATS, steps: int = STEPS) -> tuple[float, float]:
    """TargetModelSet (the service's estimator) on bench_tracker's ranges after the batch window:
    (us per process(), the leader alone on the hot path; us per catch_up(), the other model
    beside it), medians over repeats."""
    cfg, n_window, ms, observers = _prior_start_ranges(steps)
    hot, beside = [], []
    for _ in range(repeats):
        models = TargetModelSet(cfg)
        for i in range(n_window):
            models.process(ms[i], observers[i])
            models.catch_up()
        h = b = 0.0
        for i in range(n_window, steps):
            t0 = time.perf_counter()
            models.process(ms[i], observers[i])
            t1 = time.perf_counter()
            models.catch_up()
            h, b = h + t1 - t0, b + time.perf_counter() - t1
        hot.append(h / (steps - n_window) * 1e6)
        beside.append(b / (steps - n_window) * 1e6)
    return statistics.median(hot), statistics.median(beside)


def bench_ring_bank(repeats: int = REPEATS) -> tuple[float, float, float, int]:
    """TargetTracker.process with the default config and a `ring` start, timed per call while the
    ring bank runs (the observer flies straight for 3 s, so the bank keeps its mirror hypotheses,
    then the 40 m circle). Returns (median over repeats of the mean us per call, the median
    repeat's p99 us, mean hypotheses per call, calls in the bank phase)."""
    _t, obs, _z = _scenario(STEPS)
    straight = 30
    # 3 s straight at 10 m/s ending where the circle starts, then the circle
    pre = [(40.0, -10.0 * (straight - k) * DT_S, 0.0) for k in range(straight)]
    observers = pre + [(float(a), float(b), 0.0) for a, b in obs]
    noise = np.random.default_rng(2).normal(0.0, SIGMA, len(observers))
    ms = [RangeMeasurement(k * DT_S, float(np.hypot(o[0], o[1])) + float(e))  # target at the origin
          for k, (o, e) in enumerate(zip(observers, noise, strict=True))]
    cfg = EstimatorConfig(q=Q)
    means, p99s, sizes, calls = [], [], [], 0
    for _ in range(repeats):
        tr = TargetTracker(cfg)
        tr.process(ms[0], observers[0])
        times, n_hyp = [], []
        for m, o in zip(ms[1:], observers[1:], strict=True):
            if tr.mode != "ring":
                break
            n_hyp.append(len(tr.bank))
            t0 = time.perf_counter()
            tr.process(m, o)
            times.append(time.perf_counter() - t0)
        us = np.array(times) * 1e6
        means.append(float(us.mean()))
        p99s.append(float(np.percentile(us, 99)))
        sizes.append(float(np.mean(n_hyp)))
        calls = len(times)
    i = int(np.argsort(means)[len(means) // 2])
    return means[i], p99s[i], sizes[i], calls


def main() -> None:
    plain = bench_range_ekf()
    default = bench_default_ekf()
    tracker = bench_tracker()
    print(f"RangeEKF first-order predict+gate+update: {plain:.1f} us/step (median of {REPEATS} x {STEPS})")
    print(f"filterpy predict()+update() with the same gate: {bench_filterpy():.1f} us/step")
    print(f"RangeEKF as the tracker runs it (second-order update and gate + health): {default:.1f} us/step")
    print(f"TargetTracker.process, default config, after the batch window: {tracker:.1f} us/step "
          f"(goal <= {EKF_GOAL_US:.0f}: {'met' if tracker <= EKF_GOAL_US else 'MISSED'})")
    print(f"TargetTracker.process during the 5 s batch start: {bench_tracker(window=True):.1f} us/step")
    hot, beside = bench_model_set()
    print(f"TargetModelSet (the service's estimator), after the batch window: process {hot:.1f} us/step "
          f"on the hot path, catch_up {beside:.1f} us/step beside it")
    mean, p99, hyp, calls = bench_ring_bank()
    print(f"TargetTracker.process while the ring bank runs (ring start): {mean:.0f} us/step mean, "
          f"p99 {p99:.0f} us ({calls} ranges until the collapse, {hyp:.1f} hypotheses on average)")


if __name__ == "__main__":
    main()
