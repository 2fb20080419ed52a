"""`rangeloc-mav compare`: every strategy on one scenario, same seeds, one table and the goal lines."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from rangeloc_mav.config import ConfigError
from rangeloc_mav.evaluation.cli_common import EXIT_CONFIG, ProgressBar, UserError, add_common_arguments, load
from rangeloc_mav.evaluation.closed_loop import MonteCarloResult, available_strategies, run_monte_carlo

DEFAULT_CHECKPOINTS = (2.0, 5.0, 10.0, 20.0)
DEFAULT_RUNS = 100
GOAL_RATIO = 1.25  # issue 4: analytic RMSE at 10 s <= 1.25 x PCRLB
GOAL_RATIO_TIME = 10.0  # s
GOAL_RUNTIME = 10.0  # s for 100 runs on one core


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--checkpoints", default=",".join(f"{t:g}" for t in DEFAULT_CHECKPOINTS),
                        metavar="T1,T2,...", help="times (s) of the table's RMSE and PCRLB columns")
    parser.add_argument("--strategies", default=None, metavar="A,B,...",
                        help="strategies to compare (default: all available: "
                             f"{', '.join(available_strategies())})")


def parse_checkpoints(text: str) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UserError(f"--checkpoints {text}: expected numbers separated by commas, "
                        "e.g. 2,5,10,20") from None
    if not out or any(not math.isfinite(t) or t < 0 for t in out):
        raise UserError(f"--checkpoints {text}: expected times >= 0 s")
    return out


def parse_strategies(text: str | None) -> tuple[str, ...]:
    avail = available_strategies()
    if text is None:
        return avail
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in avail]
    if bad or not names:
        raise UserError(f"--strategies {text}: unknown or unavailable {', '.join(bad) or '(none given)'} "
                        f"(available: {', '.join(avail)})")
    return names


def _f(x: float, width: int, prec: int) -> str:
    return f"{'-':>{width}}" if not math.isfinite(x) else f"{x:{width}.{prec}f}"


def table(results: Mapping[str, MonteCarloResult], checkpoints: Sequence[float]) -> str:
    """A plain-text (and Markdown) table: one row per strategy."""
    head = ["strategy"] + [f"RMSE {t:g}s" for t in checkpoints] + [f"PCRLB {t:g}s" for t in checkpoints]
    head += ["min range m", "max turn rad/s", "runtime s"]
    rows = []
    for name, r in results.items():
        rows.append([name] + [_f(r.rmse_at(t), 7, 3) for t in checkpoints]
                    + [_f(r.pcrlb_at(t), 7, 3) for t in checkpoints]
                    + [_f(r.min_range_m, 6, 2), _f(r.max_abs_turn_rate_rad_s, 6, 3), _f(r.runtime_s, 6, 2)])
    widths = [max(len(h), *(len(row[i].strip()) for row in rows)) for i, h in enumerate(head)]

    def line(cells: Sequence[str]) -> str:
        # first column left-aligned (names), numbers right-aligned
        return "| " + " | ".join(c.strip().ljust(w) if i == 0 else c.strip().rjust(w)
                                 for i, (c, w) in enumerate(zip(cells, widths, strict=True))) + " |"

    rule = "|" + "|".join(("-" * (w + 1) + ":") if i else ("-" * (w + 2)) for i, w in enumerate(widths)) + "|"
    lines = [line(head), rule, *(line(row) for row in rows)]
    return "\n".join(lines)


def goal_lines(results: Mapping[str, MonteCarloResult]) -> list[str]:
    lines = []
    a = results.get("analytic")
    if a is None:
        return ["(no analytic run: goal lines need the analytic strategy)"]
    ratio = a.rmse_at(GOAL_RATIO_TIME) / a.pcrlb_at(GOAL_RATIO_TIME)
    ok = "met" if ratio <= GOAL_RATIO else "MISSED"
    lines.append(f"analytic RMSE at {GOAL_RATIO_TIME:g} s / PCRLB = {ratio:.3f} (goal <= {GOAL_RATIO}) {ok}"
                 f"  [PCRLB {a.pcrlb_kind}: true target process noise]")
    per100 = a.runtime_s * 100 / a.runs
    ok = "met" if per100 <= GOAL_RUNTIME else "MISSED"
    if a.runs == 100:
        lines.append(f"100 runs in {a.runtime_s:.2f} s (goal <= {GOAL_RUNTIME:g} s) {ok}")
    else:
        lines.append(f"{a.runs} runs in {a.runtime_s:.2f} s = {per100:.2f} s per 100 runs "
                     f"(goal <= {GOAL_RUNTIME:g} s) {ok}")
    return lines


def run(args: argparse.Namespace) -> int:
    try:
        scenario = load(args)
        checkpoints = parse_checkpoints(args.checkpoints)
        strategies = parse_strategies(args.strategies)
        runs = args.runs or DEFAULT_RUNS
        results: dict[str, MonteCarloResult] = {}
        for s in strategies:
            results[s] = run_monte_carlo(scenario, s, runs, args.seed,
                                         progress=ProgressBar(s, enabled=not args.quiet))
    except UserError as exc:
        print(f"rangeloc-mav compare: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except ConfigError as exc:
        print(f"rangeloc-mav compare: {args.scenario}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    print(f"{scenario.name}: {runs} runs per strategy, seed {args.seed}; "
          f"PCRLB = RMS over runs of each run's bound on its own true trajectory")
    print(table(results, checkpoints))
    goals = goal_lines(results)
    for line in goals:
        print(line)
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({
            "scenario": scenario.name, "runs": runs, "seed": args.seed, "checkpoints_s": list(checkpoints),
            "overrides": list(args.overrides), "goals": goals,
            "strategies": {k: v.to_json() for k, v in results.items()},
        }))
        print(f"wrote {out}")
    if args.plots:
        from rangeloc_mav.evaluation import plots

        main = results.get("analytic") or next(iter(results.values()))
        written = plots.write_run_figures(main, Path(args.plots), others=results)
        for name, r in results.items():
            if r is not main:
                path = Path(args.plots) / f"{r.scenario}_{name}_trajectories.png"
                written.append(plots.trajectories(r, path))
        for p in written:
            print(f"wrote {p}")
    return 0
