"""Cost of the guidance law against its numerical references, measured in one run.

`measure_guidance()` times, on the same seeded set of varied geometries (ranges 0.5 m - 1 km,
moving and stationary targets, limited and unlimited turn rates, headings near +-pi):
  - `optimal_heading` (the closed form), in batches over the whole set with perf_counter_ns;
  - `pso_heading` (30 particles x 60 iterations, plus its polish) and `brute_force_heading`
    (100,001 samples), one call each per geometry on a subset (they are 100-1000x slower).
Each figure is the median over `repeats` batches of the mean microseconds per call in a batch.
"""

from __future__ import annotations

import dataclasses
import math
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np

from rangeloc_mav.guidance.law import optimal_heading
from rangeloc_mav.guidance.reference import brute_force_heading, pso_heading

Geometry = tuple[tuple[float, float], tuple[float, float], float, float, float, float]

HEADING_GOAL_US = 8.0
PSO_RATIO_GOAL = 200.0


def geometries(n: int, seed: int = 0) -> list[Geometry]:
    """n seeded one-step problems covering the regimes the law distinguishes."""
    rng = np.random.default_rng(seed)
    out: list[Geometry] = []
    for i in range(n):
        r = 10.0 ** rng.uniform(math.log10(0.5), 3.0)
        a = rng.uniform(-math.pi, math.pi)
        speed = float(rng.uniform(2.0, 20.0))
        dt = float(rng.choice([0.05, 0.1, 0.2]))
        step = float(rng.uniform(0.0, 1.5)) * speed * dt if i % 4 else 0.0
        b = rng.uniform(-math.pi, math.pi)
        prev = float(rng.uniform(-math.pi, math.pi)) if i % 5 else math.pi - 1e-3
        rate = float(rng.choice([0.5, 1.0, 3.0, math.inf]))
        rel = (r * math.cos(a), r * math.sin(a))
        out.append((rel, (step * math.cos(b), step * math.sin(b)), prev, speed, dt, rate))
    return out


def _per_call_us(fn: Callable[[Geometry], object], geoms: Sequence[Geometry], repeats: int) -> float:
    """Median over repeats of (batch time / batch size), microseconds."""
    fn(geoms[0])  # warm caches and lazy imports outside the timing
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for g in geoms:
            fn(g)
        runs.append((time.perf_counter_ns() - t0) / len(geoms) / 1e3)
    return statistics.median(runs)


def measure_guidance(
    repeats: int = 7, n_geometries: int = 400, n_reference: int = 20
) -> dict[str, float | str]:
    """Median us per call of the law, the PSO and the brute force, and the speed ratios."""
    geoms = geometries(n_geometries)
    ref = geoms[:: max(1, n_geometries // n_reference)][:n_reference]
    rng = np.random.default_rng(1)

    def law(g: Geometry) -> float:
        return optimal_heading(*g)

    def pso(g: Geometry) -> float:
        return pso_heading(*g, rng=rng, particles=30, iterations=60)

    def brute(g: Geometry) -> float:
        return brute_force_heading(*g, samples=100_001)

    heading_us = _per_call_us(law, geoms, repeats)
    pso_us = _per_call_us(pso, ref, max(3, repeats // 2))
    brute_us = _per_call_us(brute, ref, max(3, repeats // 2))
    return {
        "heading_us": heading_us,
        "pso_us": pso_us,
        "brute_us": brute_us,
        "pso_ratio": pso_us / heading_us,
        "brute_ratio": brute_us / heading_us,
        "heading_goal_us": HEADING_GOAL_US,
        "pso_ratio_goal": PSO_RATIO_GOAL,
        "python": f"{platform.python_implementation()} {sys.version.split()[0]}",
        "machine": platform.machine(),
    }


def format_report(m: dict[str, float | str]) -> str:
    ok_h = "ok" if float(m["heading_us"]) <= HEADING_GOAL_US else "MISSED"
    ok_r = "ok" if float(m["pso_ratio"]) >= PSO_RATIO_GOAL else "MISSED"
    goal_h = f"(goal <= {HEADING_GOAL_US:g} us: {ok_h})"
    goal_r = f"(goal >= {PSO_RATIO_GOAL:g}x: {ok_r})"
    return "\n".join(
        [
            f"guidance benchmark ({m['python']}, {m['machine']})",
            f"  optimal_heading     {float(m['heading_us']):10.2f} us/call  {goal_h}",
            f"  pso_heading 30x60   {float(m['pso_us']):10.2f} us/call",
            f"  brute_force 100001  {float(m['brute_us']):10.2f} us/call",
            f"  pso / heading       {float(m['pso_ratio']):10.1f} x        {goal_r}",
            f"  brute / heading     {float(m['brute_ratio']):10.1f} x",
        ]
    )


def measure_plan(runs: int = 2) -> dict[str, float]:
    """p50 / p99 us of one `plan` decision, each timed alone, on the problems that closed-loop runs
    of paper.yaml (its prior bank's 9 hypotheses, then tracking) and ring-start.yaml (only the decisions
    while the ring bank's hypotheses are planned over, the expensive ones) posed; a fresh strategy replays
    each run's problems in order (tracking keeps state)."""
    from rangeloc_sim.scenario import load_scenario

    from rangeloc_mav.evaluation.closed_loop import guidance_config, run_closed_loop
    from rangeloc_mav.guidance.strategies import make_strategy
    from rangeloc_mav.resources import config_file

    out: dict[str, float] = {}
    for name, key in (("paper.yaml", "paper"), ("ring-start.yaml", "ring")):
        scenario = load_scenario(config_file("scenarios", name))
        gcfg = guidance_config(scenario, "plan")
        times: list[float] = []
        for seed in range(runs):
            rec = run_closed_loop(scenario, "plan", seed=seed, record_problems=True)
            # each decision whole, as if nothing had been chosen ahead: the choice is timed wherever
            # the service makes it (beside the hot path since plan_ahead)
            problems = [dataclasses.replace(p, planned_turn_rate=None) for p, _ in rec.problems
                        if key == "paper" or p.hypotheses is not None]
            strategy = make_strategy(gcfg, np.random.default_rng(0))
            strategy(problems[0])  # warm: lazy imports and caches
            strategy = make_strategy(gcfg, np.random.default_rng(0))
            for p in problems:
                t0 = time.perf_counter_ns()
                strategy(p)
                times.append((time.perf_counter_ns() - t0) / 1e3)
        out[f"plan_{key}_p50_us"] = float(np.percentile(times, 50))
        out[f"plan_{key}_p99_us"] = float(np.percentile(times, 99))
        out[f"plan_{key}_decisions"] = float(len(times))
    return out
