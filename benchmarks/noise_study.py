"""Issue 16's wrong-noise figures, printed (not a test): docs/estimator.md "Range noise, learned".

paper.yaml with its prior, `analytic`: the radio's true sigma 0.5, 2 and 3 m while the filter is
told `sigma_r: 1`, against the same runs (same seeds) with the filter told the truth. Goals: RMSE at
10 s and 20 s within 1.3x of the truthful filter's, no run ending above 5 m, and no restart the
truthful filter does not also make.
Run: python benchmarks/noise_study.py [--runs 200] [--seed 5] [--strategy analytic]   (~15 s per 200 runs)
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
from rangeloc_sim.scenario import Scenario, load_scenario

from rangeloc_mav.evaluation.closed_loop import MonteCarloResult, estimator_config, run_monte_carlo

SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"
TOLD_M = 1.0


def flown(s: Scenario, true_sigma: float, told: float, strategy: str, runs: int,
          seed: int) -> MonteCarloResult:
    world = dataclasses.replace(s, sensor=dataclasses.replace(s.sensor, sigma=true_sigma))
    cfg = dataclasses.replace(estimator_config(s), sigma_r=told)
    return run_monte_carlo(world, strategy=strategy, runs=runs, seed=seed, estimator=cfg)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--strategy", default="analytic")
    a = ap.parse_args()
    paper = load_scenario(SCENARIOS / "paper.yaml")
    print(f"paper.yaml, {a.strategy}, {a.runs} runs, seed {a.seed}; told sigma_r {TOLD_M:g} m")
    print("| true sigma | RMSE 10 s / 20 s told 1 m | truthful | ratio 10 s / 20 s | runs ending > 5 m "
          "| restarts (truthful) | runs restarted beyond the truthful |")
    print("|---|--:|--:|--:|--:|--:|--:|")
    for truth in (0.5, 2.0, 3.0):
        told = flown(paper, truth, TOLD_M, a.strategy, a.runs, a.seed)
        ref = flown(paper, truth, truth, a.strategy, a.runs, a.seed)
        r10, r20 = told.rmse_at(10.0), told.rmse_at(20.0)
        t10, t20 = ref.rmse_at(10.0), ref.rmse_at(20.0)
        end = int(np.sum(told.error_m[:, -1] > 5.0))
        extra = int(np.sum(np.asarray(told.reinitialisations) > np.asarray(ref.reinitialisations)))
        print(f"| {truth:g} m | {r10:.3f} / {r20:.3f} | {t10:.3f} / {t20:.3f} | {r10 / t10:.2f} / "
              f"{r20 / t20:.2f} | {end} | {sum(told.reinitialisations)} ({sum(ref.reinitialisations)}) | "
              f"{extra} |", flush=True)


if __name__ == "__main__":
    main()
