"""The 3-D range model, measured (printed, not a test): docs/estimator.md "Slant ranges".

1. Every shipped slant scenario against its 2-D twin (the same scenario with a horizontal range):
   RMSE / PCRLB at the last checkpoint, each against its own geometry's bound (100 runs, seed 0).
2. `analytic` on paper.yaml's geometry flown at 20 m with slant ranges, against the plane.
3. A wrong `estimator.target_altitude` (the target is on the ground; the filter is told +2, +5, +10 m)
   on ring-start.yaml (100 runs, seed 0).
Run: python benchmarks/slant_study.py [--runs N]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
from rangeloc_sim.scenario import Scenario, load_scenario

from rangeloc_mav.evaluation.closed_loop import estimator_config, run_monte_carlo

SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"


def twin(s: Scenario) -> Scenario:
    return dataclasses.replace(s, sensor=dataclasses.replace(s.sensor, geometry="horizontal"))


def at_altitude(s: Scenario, altitude: float) -> Scenario:
    return dataclasses.replace(s, observer=dataclasses.replace(s.observer, altitude=altitude),
                               sensor=dataclasses.replace(s.sensor, geometry="slant"))


def line(label: str, s: Scenario, strategy: str, runs: int, **kw: object) -> float:
    r = run_monte_carlo(s, strategy=strategy, runs=runs, seed=0, **kw)  # type: ignore[arg-type]
    t = s.duration
    ratio = r.rmse_at(t) / r.at(r.pcrlb_m, t)
    late = r.error_m[:, r.time_s >= min(20.0, t)]
    print(f"  {label:34s} RMSE 10s {r.rmse_at(10):6.2f} last {r.rmse_at(t):5.2f} m, PCRLB last "
          f"{r.at(r.pcrlb_m, t):5.2f} m, ratio {ratio:5.2f}; worst from 20 s {np.nanmax(late):6.1f} m, "
          f"min true range {r.min_range_m:5.1f} m", flush=True)
    return ratio


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=100)
    runs = ap.parse_args().runs
    print(f"1. slant scenario vs its 2-D twin ({runs} runs, seed 0; the scenario's strategy or analytic)")
    for path in sorted(SCENARIOS.glob("*.yaml")):
        s = load_scenario(path)
        if s.sensor.geometry != "slant":
            continue
        strategy = str(s.guidance.get("strategy", "analytic"))
        print(f"{path.stem} ({strategy}, {s.observer.altitude:g} m):")
        a = line("slant", s, strategy, runs)
        b = line("2-D twin", twin(s), strategy, runs)
        print(f"  ratio slant / twin {a / b:.2f} (goal <= 1.2)")
    paper = load_scenario(SCENARIOS / "paper.yaml")
    print("2. paper.yaml's geometry, analytic, at 20 m with slant ranges:")
    a = line("slant from 20 m", at_altitude(paper, 20.0), "analytic", runs)
    b = line("plane", paper, "analytic", runs)
    print("3. ring-start.yaml with a wrong target altitude (the target is on the ground):")
    ring = load_scenario(SCENARIOS / "ring-start.yaml")
    for off in (0.0, 2.0, 5.0, 10.0):
        cfg = dataclasses.replace(estimator_config(ring), target_altitude=off)
        line(f"told {off:+g} m", ring, "analytic", runs, estimator=cfg)


if __name__ == "__main__":
    main()
