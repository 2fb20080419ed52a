"""Which campaign runs are beyond any strategy? The PCRLB along the best path found (printed, not a test).

Issue 17 asks, where a geometry is beyond any strategy within the vehicle's limits, to show it and
report the goal on the rest. For every run of the campaign (the same geometries and world seeds
as `rangeloc-mav campaign`) this flies each strategy and takes the Cramer-Rao bound (PCRLB,
evaluation/closed_loop.py pcrlb_m: linearised at the truth, with the nominal prior of the ring
start's init sigmas, so a floor that a ring start cannot beat) along each flown path; the best
path found is the one with the smallest bound. An efficient estimator with position RMSE b is
within 3 m with probability 1 - exp(-9 / b^2) (a circular Gaussian error), which is below 95%
when b > 3 / sqrt(ln 20) = 1.73 m: such a run cannot be expected within 3 m at 95% on any path
found. Prints, per checkpoint, how many runs are beyond, and each strategy's share within 3 m on
the others, for two bounds:
- q = 0, the truth's: the spec's targets are parked or drive straight, so this is the floor for
  an estimator told the target never accelerates;
- the estimator's q (the spec's `estimator.q`): the floor for the problem as the filter poses it,
  a target that may accelerate (a real target turns). A run beyond this bound cannot be expected
  within 3 m by any filter that allows that acceleration, on any path found.
Run: python benchmarks/campaign_bound.py [--spec FILE] [--geometries 100] [--runs 4] [--seed 0]
         [--strategies analytic,band,orbit,plan] [--workers 2]      (~5 min on 2 cores)
"""

from __future__ import annotations

import argparse
import math
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from rangeloc_mav.evaluation.campaign import (
    draw_geometry,
    geometry_scenario,
    load_campaign_spec,
    world_seed,
)
from rangeloc_mav.evaluation.closed_loop import pcrlb_m, run_closed_loop
from rangeloc_mav.resources import config_file

CHECKPOINTS = (20.0, 30.0)
WITHIN_M = 3.0
BEYOND_M = WITHIN_M / math.sqrt(math.log(20.0))  # RMSE above which P(error < 3 m) < 95%


def one(task: tuple[str, str, int, int, int]) -> tuple[str, int, int, list[float], list[float], list[float]]:
    spec_path, strategy, seed, g, r = task
    spec = load_campaign_spec(Path(spec_path))
    geom = draw_geometry(spec, seed, g)
    rec = run_closed_loop(geometry_scenario(spec, geom), strategy, world_seed(seed, g, r), hover_s=geom.hover)
    truth, nominal = pcrlb_m(rec), pcrlb_m(rec, q=float(rec.q))
    k = [int(np.searchsorted(rec.time_s, t - 1e-9)) for t in CHECKPOINTS]
    return (strategy, g, r, [float(rec.error_m[i]) for i in k], [float(truth[i]) for i in k],
            [float(nominal[i]) for i in k])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default=str(config_file("campaigns", "multicopter.yaml")))
    ap.add_argument("--geometries", type=int, default=100)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--strategies", default="analytic,band,orbit,plan")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    a = ap.parse_args()
    strategies = a.strategies.split(",")
    tasks = [(a.spec, s, a.seed, g, r)
             for g in range(a.geometries) for r in range(a.runs) for s in strategies]
    with ProcessPoolExecutor(a.workers) as ex:
        out = list(ex.map(one, tasks, chunksize=4))
    err = {(s, g, r): e for s, g, r, e, _, _ in out}
    keys = [(g, r) for g in range(a.geometries) for r in range(a.runs)]
    for column, label in ((4, "q = 0 (the truth's)"), (5, "the estimator's q")):
        bound = {(o[0], o[1], o[2]): o[column] for o in out}
        report(label, a, strategies, keys, err, bound)


Series = dict[tuple[str, int, int], list[float]]


def report(label: str, a: argparse.Namespace, strategies: list[str], keys: list[tuple[int, int]],
           err: Series, bound: Series) -> None:
    n = len(keys)
    print(f"{Path(a.spec).name}, {a.geometries} geometries x {a.runs} runs, seed {a.seed}; "
          f"bound with {label}; beyond = the smallest PCRLB over the paths of {', '.join(strategies)} "
          f"above {BEYOND_M:.2f} m")
    for i, t in enumerate(CHECKPOINTS):
        best = {k: min(bound[(s, *k)][i] for s in strategies) for k in keys}
        beyond = [k for k in keys if best[k] > BEYOND_M]
        rest = [k for k in keys if best[k] <= BEYOND_M]
        def share(s: str, ks: list[tuple[int, int]], i: int = i) -> float:
            return 100 * float(np.mean([err[(s, *k)][i] <= WITHIN_M for k in ks])) if ks else math.nan

        shares = ", ".join(f"{s} {share(s, keys):.2f}% of all / {share(s, rest):.2f}% of the rest"
                           for s in strategies)
        print(f"{t:g} s: {len(beyond)} of {n} runs beyond (best-path bound median "
              f"{np.median(list(best.values())):.2f} m, max {max(best.values()):.2f} m); "
              f"within {WITHIN_M:g} m: {shares}")
        for k in beyond:
            errs = ", ".join(f"{s} {err[(s, *k)][i]:.1f}" for s in strategies)
            print(f"  beyond: geometry {k[0]} run {k[1]}, bound {best[k]:.2f} m; error m: {errs}")


if __name__ == "__main__":
    main()
