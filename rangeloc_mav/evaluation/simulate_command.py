"""`rangeloc-mav simulate`: the offline closed-loop Monte Carlo of one strategy on one scenario."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rangeloc_mav.config import ConfigError, GuidanceConfig
from rangeloc_mav.evaluation.cli_common import EXIT_CONFIG, ProgressBar, UserError, add_common_arguments, load
from rangeloc_mav.evaluation.closed_loop import MonteCarloResult, available_strategies, run_monte_carlo


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--strategy", default=None, metavar="NAME",
                        help=f"heading strategy ({', '.join(available_strategies())}); "
                             "default: the scenario's guidance.strategy, else the default, plan")


def summary(res: MonteCarloResult) -> str:
    lines = [f"{res.scenario}: {res.strategy}, {res.runs} run(s), seed {res.seed}, {res.runtime_s:.2f} s"]
    for t in (2.0, 5.0, 10.0, 20.0, 30.0, 45.0, 60.0):
        if res.index(t) is None:
            continue
        lines.append(f"  t = {t:4.0f} s  RMSE {res.rmse_at(t):8.3f} m   PCRLB {res.pcrlb_at(t):7.3f} m")
    lines.append(f"  final RMSE {res.final_rmse_m:.3f} m; "
                 f"max |turn rate| {res.max_abs_turn_rate_rad_s:.4f} rad/s "
                 f"(limit {res.max_turn_rate_limit:g}); min range {res.min_range_m:.2f} m; "
                 f"re-initialisations {sum(res.reinitialisations)}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    try:
        scenario = load(args)
        strategy = args.strategy or scenario.guidance.get("strategy") or GuidanceConfig().strategy
        if strategy not in available_strategies():
            raise UserError(f"--strategy {strategy}: unknown or unavailable "
                            f"(available: {', '.join(available_strategies())})")
        runs = args.runs or 1
        bar = ProgressBar(strategy, enabled=not args.quiet)
        res = run_monte_carlo(scenario, strategy, runs, args.seed, progress=bar)
    except UserError as exc:
        print(f"rangeloc-mav simulate: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except ConfigError as exc:  # the scenario's estimator/guidance sections
        print(f"rangeloc-mav simulate: {args.scenario}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    print(summary(res))
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res.to_json()))
        print(f"wrote {out}")
    if args.plots:
        from rangeloc_mav.evaluation import plots

        for p in plots.write_run_figures(res, Path(args.plots)):
            print(f"wrote {p}")
    return 0
