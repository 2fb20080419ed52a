"""The tails of issue 16's ring-start and paper.yaml goals, printed for one seed (not a test).

1. ring-start.yaml, the scenario's strategy (else the default, plan), 200 runs: the share of runs
   with an error below 2 m at 15 s and at 30 s (goals >= 98% / >= 99%) and the runs above 10 m at
   any step after 20 s (goal 0), with the runs that miss.
2. --twin: ring-start.yaml's RMSE / PCRLB at 30 s with slant ranges against its 2-D twin (100 runs,
   analytic unless the scenario sets a strategy, as issue 15 measured it; benchmarks/slant_study.py
   prints it for every scenario at seed 0; goal <= 1.2).
3. --paper: paper.yaml with its prior, band and analytic, 1000 runs, seed 100 (the issue's seed,
   whatever --seed says): the runs above 5 m at any step after 10 s (goal 0).
Run: python benchmarks/ring_tail.py --seed 3 [--runs 200] [--strategy S] [--twin] [--paper]
     (~30 s per 200 runs)
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
from rangeloc_sim.scenario import Scenario, load_scenario

from rangeloc_mav.config import GuidanceConfig
from rangeloc_mav.evaluation.closed_loop import MonteCarloResult, run_monte_carlo

SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"


def worst_after(r: MonteCarloResult, t: float) -> np.ndarray:
    """Each run's largest error at the steps after t (s)."""
    return np.nanmax(r.error_m[:, r.time_s > t + 1e-9], axis=1)


def listed(values: np.ndarray, which: np.ndarray) -> str:
    return ", ".join(f"{int(i)}: {float(values[i]):.1f} m" for i in np.flatnonzero(which)) or "none"


def ring_figures(s: Scenario, runs: int, seed: int, strategy: str | None = None) -> MonteCarloResult:
    strategy = strategy or str(s.guidance.get("strategy", GuidanceConfig().strategy))
    r = run_monte_carlo(s, strategy=strategy, runs=runs, seed=seed)
    e15, e30, late = r.error_m[:, r.index(15.0)], r.error_m[:, r.index(30.0)], worst_after(r, 20.0)
    print(f"{s.name}, {strategy}, {runs} runs, seed {seed}: < 2 m at 15 s {100 * np.mean(e15 < 2):.1f}% "
          f"(goal >= 98), at 30 s {100 * np.mean(e30 < 2):.1f}% (goal >= 99); runs > 10 m after 20 s "
          f"{int(np.sum(late > 10))} (goal 0), worst after 20 s {np.nanmax(late):.2f} m; RMSE 15 / 30 s "
          f"{r.rmse_at(15):.3f} / {r.rmse_at(30):.3f} m; runs restarted "
          f"{sum(n > 0 for n in r.reinitialisations)}; {r.runtime_s:.0f} s", flush=True)
    print(f"  not < 2 m at 15 s: {listed(e15, ~(e15 < 2))}")
    print(f"  not < 2 m at 30 s: {listed(e30, ~(e30 < 2))}")
    print(f"  > 10 m after 20 s: {listed(late, late > 10)}", flush=True)
    return r


def twin_ratio(s: Scenario, seed: int) -> None:
    ratios = []
    horizontal = dataclasses.replace(s, sensor=dataclasses.replace(s.sensor, geometry="horizontal"))
    for label, sc in (("slant", s), ("2-D twin", horizontal)):
        r = run_monte_carlo(sc, strategy=str(s.guidance.get("strategy", "analytic")), runs=100, seed=seed)
        t = sc.duration
        ratios.append(r.rmse_at(t) / r.pcrlb_at(t))
        print(f"  {label}: RMSE {t:g} s {r.rmse_at(t):.3f} m, PCRLB {r.pcrlb_at(t):.3f} m, ratio "
              f"{ratios[-1]:.2f}; worst after 20 s {np.nanmax(worst_after(r, 20.0)):.1f} m", flush=True)
    print(f"{s.name} slant / twin ratio (100 runs, seed {seed}): {ratios[0] / ratios[1]:.2f} (goal <= 1.2)")


def paper_tails() -> None:
    paper = load_scenario(SCENARIOS / "paper.yaml")
    for strategy in ("band", "analytic"):
        r = run_monte_carlo(paper, strategy=strategy, runs=1000, seed=100)
        late = worst_after(r, 10.0)
        print(f"paper.yaml {strategy}, 1000 runs, seed 100: runs > 5 m after 10 s {int(np.sum(late > 5))} "
              f"(goal 0: {listed(late, late > 5)}), worst after 10 s {np.nanmax(late):.2f} m; RMSE 5 / 10 s "
              f"{r.rmse_at(5):.3f} / {r.rmse_at(10):.3f} m; runs restarted "
              f"{sum(n > 0 for n in r.reinitialisations)}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--strategy", default=None, help="for 1. (default: the scenario's, else plan)")
    ap.add_argument("--twin", action="store_true", help="the slant / 2-D twin ratio too (100 runs)")
    ap.add_argument("--paper", action="store_true", help="paper.yaml, band + analytic (1000 runs, seed 100)")
    a = ap.parse_args()
    ring = load_scenario(SCENARIOS / "ring-start.yaml")
    ring_figures(ring, a.runs, a.seed, a.strategy)
    if a.twin:
        twin_ratio(ring, a.seed)
    if a.paper:
        paper_tails()


if __name__ == "__main__":
    main()
