"""Issue 17's shipped-scenario rule, printed (not a test): docs/guidance.md "The shipped-scenario rule".

The rule: on every shipped scenario, `plan`'s RMSE is never more than 5% above the best of analytic,
band and orbit at any checkpoint from 10 s. It is stated on 100 runs. The errors are heavy-tailed
(one run 27 m off sets a 100-run RMSE), so this also splits the runs into blocks of 100 and prints
how the worst ratio moves from block to block, and the ratio of the RMSE over the whole flight from
10 s (the RMS over time of the RMSE), which does not hang on one checkpoint's phase.
Run: python benchmarks/scenario_rule.py [--runs 1000] [--seed 0] [--workers 2] [--json OUT]
(~8 CPU-minutes per 100 runs of the nine scenarios; `--workers` spreads them over processes)
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rangeloc_sim.scenario import load_scenario

from rangeloc_mav.evaluation.closed_loop import run_monte_carlo

SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"
CHECKPOINTS_S = (10.0, 15.0, 20.0, 30.0, 45.0, 60.0)
OTHERS = ("analytic", "band", "orbit")
BLOCK = 100  # the rule's run count
TOLERANCE = 1.05


@dataclass(frozen=True)
class Flown:
    """One strategy on one scenario: per-run errors at the checkpoints (runs, checkpoints) and the
    RMSE over the runs at every step from 10 s."""

    scenario: str
    strategy: str
    checkpoints: tuple[float, ...]
    errors: np.ndarray
    rmse_from_10s: np.ndarray


def fly(task: tuple[str, str, int, int]) -> Flown:
    name, strategy, runs, seed = task
    sc = load_scenario(SCENARIOS / f"{name}.yaml")
    res = run_monte_carlo(sc, strategy, runs, seed)
    cps = tuple(t for t in CHECKPOINTS_S if t <= sc.duration + 1e-9)
    idx = [int(np.argmin(np.abs(res.time_s - t))) for t in cps]
    late = res.time_s >= 10.0 - 1e-9
    return Flown(name, strategy, cps, res.error_m[:, idx], res.rmse_m[late])


def _rmse(err: np.ndarray) -> np.ndarray:
    return np.sqrt(np.nanmean(err**2, axis=0))


def worst_ratio(flown: dict[str, Flown], rows: slice) -> tuple[float, float, str]:
    """plan's worst RMSE ratio to the best of OTHERS over the checkpoints, on the runs `rows`:
    (ratio, checkpoint, the best one there)."""
    plan = _rmse(flown["plan"].errors[rows])
    others = np.vstack([_rmse(flown[k].errors[rows]) for k in OTHERS])
    ratio = plan / others.min(axis=0)
    i = int(np.argmax(ratio))
    return float(ratio[i]), flown["plan"].checkpoints[i], OTHERS[int(np.argmin(others[:, i]))]


def worst_ratio_of(flown: dict[str, Flown], strategy: str, rows: slice) -> float:
    """The rule turned on any one strategy: its worst RMSE ratio to the best of the other three."""
    own = _rmse(flown[strategy].errors[rows])
    rest = np.vstack([_rmse(flown[k].errors[rows]) for k in (*OTHERS, "plan") if k != strategy])
    return float(np.max(own / rest.min(axis=0)))


def window_ratio(flown: dict[str, Flown]) -> float:
    """RMS over time from 10 s of plan's RMSE, over the best of OTHERS' same figure."""
    def rms(k: str) -> float:
        return float(np.sqrt(np.nanmean(flown[k].rmse_from_10s ** 2)))
    return rms("plan") / min(rms(k) for k in OTHERS)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--scenarios", default=",".join(sorted(p.stem for p in SCENARIOS.glob("*.yaml"))))
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    names = a.scenarios.split(",")
    tasks = [(n, s, a.runs, a.seed) for n in names for s in (*OTHERS, "plan")]
    with ProcessPoolExecutor(a.workers) as pool:
        done = list(pool.map(fly, tasks))
    by = {n: {f.strategy: f for f in done if f.scenario == n} for n in names}
    blocks = [slice(b, b + BLOCK) for b in range(0, a.runs - BLOCK + 1, BLOCK)]
    cps = ", ".join(f"{t:g}" for t in CHECKPOINTS_S)
    print(f"plan's worst RMSE ratio to the best of {', '.join(OTHERS)} at {cps} s (within the flight), "
          f"seed {a.seed}; rule: <= {TOLERANCE:g} on {BLOCK} runs")
    print(f"| scenario | all {a.runs} runs | blocks of {BLOCK}: range | blocks within "
          "| RMSE over time from 10 s |")
    print("|---|--:|--:|--:|--:|")
    report: dict[str, dict[str, object]] = {}
    for n in names:
        f = by[n]
        r, t, k = worst_ratio(f, slice(None))
        per = [worst_ratio(f, b)[0] for b in blocks]
        w = window_ratio(f)
        spread = f"{min(per):.2f}-{max(per):.2f}" if per else "-"
        ok = sum(x <= TOLERANCE for x in per)
        print(f"| {n} | {r:.3f} at {t:g} s ({k}) | {spread} | {ok} of {len(per)} | {w:.3f} |", flush=True)
        report[n] = {"worst_ratio": r, "at_s": t, "best_there": k, "block_worst_ratios": per,
                     "window_ratio": w, "checkpoints_s": list(f["plan"].checkpoints),
                     "rmse": {s: _rmse(f[s].errors).tolist() for s in f}}
    # Could any one strategy meet the rule? Each against the best of the other three, on the same runs.
    everyone = (*OTHERS, "plan")
    print(f"\nthe rule turned on each strategy (its worst ratio to the best of the other three; "
          f"blocks of {BLOCK} within {TOLERANCE:g})")
    print(f"| scenario | {' | '.join(everyone)} |")
    print("|---|" + "--:|" * len(everyone))
    met = dict.fromkeys(everyone, 0)
    for n in names:
        cells, each = [], {}
        for k in everyone:
            whole = worst_ratio_of(by[n], k, slice(None))
            per = [worst_ratio_of(by[n], k, b) for b in blocks]
            ok = sum(x <= TOLERANCE for x in per)
            met[k] += whole <= TOLERANCE
            cells.append(f"{whole:.2f} ({ok} of {len(per)})")
            each[k] = {"worst_ratio": whole, "block_worst_ratios": per}
        report[n]["each_strategy"] = each
        print(f"| {n} | {' | '.join(cells)} |")
    print("scenarios met on all runs: " + ", ".join(f"{k} {met[k]} of {len(names)}" for k in everyone))
    if a.json is not None:
        a.json.write_text(json.dumps({"runs": a.runs, "seed": a.seed, "scenarios": report}, indent=1))


if __name__ == "__main__":
    main()
