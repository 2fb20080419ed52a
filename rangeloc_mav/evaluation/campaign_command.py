"""`rangeloc-mav campaign`: judge strategies on your own vehicle, over many random geometries.

    rangeloc-mav campaign --spec FILE [--geometries N] [--runs R] [--seed S] [--strategies A,B]
                          [--json OUT] [--plots DIR] [--workers W] [--quiet]

The spec (default: the packaged config/campaigns/multicopter.yaml; a bare name such as
`multicopter` finds a packaged one) says what to draw; see rangeloc_mav/evaluation/campaign.py and
docs/campaign.md. --workers W runs W processes (default: every core); the results are the same for
any W, only the timing differs.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from rangeloc_mav.config import ConfigError
from rangeloc_mav.evaluation.campaign import (
    CampaignError,
    CampaignResult,
    CampaignSpec,
    load_campaign_spec,
    run_campaign,
)
from rangeloc_mav.evaluation.cli_common import EXIT_CONFIG, ProgressBar, UserError
from rangeloc_mav.evaluation.closed_loop import available_strategies
from rangeloc_mav.resources import config_file

DEFAULT_SPEC = config_file("campaigns", "multicopter.yaml")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--spec", default=str(DEFAULT_SPEC), metavar="FILE",
                        help="campaign YAML (default: the packaged multicopter.yaml; a bare name finds a "
                             "packaged config/campaigns/NAME.yaml)")
    parser.add_argument("--geometries", type=int, default=None, metavar="N",
                        help="random geometries (default: the spec's `geometries`)")
    parser.add_argument("--runs", type=int, default=None, metavar="R",
                        help="runs per geometry and strategy (default: the spec's `runs`)")
    parser.add_argument("--seed", type=int, default=None, metavar="S",
                        help="campaign seed: geometry g from SeedSequence([S, g]) (default: the spec's)")
    parser.add_argument("--strategies", default=None, metavar="A,B,...",
                        help="strategies to judge, same geometries and noise for each "
                             f"(default: the spec's; available: {', '.join(available_strategies())})")
    parser.add_argument("--json", metavar="OUT", help="write the results as JSON to OUT")
    parser.add_argument("--plots", metavar="DIR", help="write the PNG figure to DIR (needs matplotlib)")
    parser.add_argument("--workers", type=int, default=None, metavar="W",
                        help=f"worker processes (default: all cores, here {os.cpu_count() or 1}); "
                             "1 runs in this process")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def resolve_spec(text: str) -> Path:
    """A path, or the name of a packaged campaign (config/campaigns/NAME.yaml)."""
    p = Path(text)
    if not p.exists() and p.parent == Path(".") and "/" not in text:
        packaged = config_file("campaigns", text if text.endswith(".yaml") else f"{text}.yaml")
        if packaged.is_file():
            return packaged
    return p


def parse_strategies(text: str | None, spec: CampaignSpec) -> tuple[str, ...]:
    avail = available_strategies()
    names = spec.strategies if text is None else tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in avail]
    what = f"--strategies {text}" if text is not None else "strategies (the spec's)"
    if bad or not names:
        raise UserError(f"{what}: unknown or unavailable {', '.join(bad) or '(none given)'} "
                        f"(available: {', '.join(avail)})")
    if len(set(names)) != len(names):
        raise UserError(f"{what}: a strategy is named twice")
    return tuple(names)


def _f(x: float | None, prec: int) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{prec}f}"


def report(res: CampaignResult) -> str:
    """The per-strategy table (Markdown) and what its columns mean."""
    spec, rep = res.spec, res.spec.report
    late = f">{rep.late_error:g}m after {rep.late_after:g}s"
    head = ["strategy", *(f"<={rep.within:g}m {t:g}s" for t in spec.checkpoints), late,
            "closest range m", "closest horiz. m", "worst end m", "decision us", "loop us/step"]
    rows = []
    for name in res.strategies:
        s = res.summary(name)
        worst = _f(s.worst_final_error_m, 2) if math.isfinite(s.worst_final_error_m) else "no estimate"
        rows.append([name, *(f"{s.within_at[t]:.0%}" for t in spec.checkpoints),
                     "n/a" if s.late_runs is None else f"{s.late_runs}/{s.runs}",
                     _f(s.min_range_m, 2), _f(s.min_horizontal_m, 2), worst,
                     _f(s.decision_us, 1), _f(s.loop_us_per_step, 1)])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.ljust(w) if i == 0 else c.rjust(w)
                                 for i, (c, w) in enumerate(zip(cells, widths, strict=True))) + " |"

    rule = "|" + "|".join(("-" * (w + 1) + ":") if i else ("-" * (w + 2)) for i, w in enumerate(widths)) + "|"
    workers = f"{res.workers} worker(s)" if res.workers else "an executor"
    out = [f"{spec.name or 'campaign'}: {len(res.geometries)} geometries x {res.runs} runs per strategy, "
           f"seed {res.seed}, {spec.duration:g} s each, {spec.sensor.geometry} ranges, {spec.start} start; "
           f"same geometries and noise for every strategy; {workers}, {res.wall_s:.1f} s",
           line(head), rule, *(line(r) for r in rows),
           f"shares of all {len(res.geometries) * res.runs} runs per strategy; closest range: the true range "
           f"as the sensor measures it ({spec.sensor.geometry}); worst end: the largest error at "
           f"{spec.duration:g} s; decision us: the strategy alone, replayed on run 0's problems of each "
           f"geometry; loop us/step: run_closed_loop per commanded step (world, estimator and guidance)"]
    for name in res.strategies:
        s = res.summary(name)
        g, r = s.worst_run
        out.append(f"  {name}: worst run geometry {g} run {r}; re-initialisations {s.reinitialisations}")
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    try:
        path = resolve_spec(args.spec)
        try:
            spec = load_campaign_spec(path)
        except ConfigError as exc:
            raise UserError(f"{path}: {exc}") from None
        strategies = parse_strategies(args.strategies, spec)
        if args.plots and importlib.util.find_spec("matplotlib") is None:  # before the work, not after
            raise UserError("--plots needs matplotlib (pip install 'rangeloc-mav[plots]')")
        for flag in ("geometries", "runs"):
            value = getattr(args, flag)
            if value is not None and value < 1:
                raise UserError(f"--{flag} must be >= 1, got {value}")
        workers = (os.cpu_count() or 1) if args.workers is None else args.workers
        if workers < 1:
            raise UserError(f"--workers must be >= 1, got {workers}")
        geometries = spec.geometries if args.geometries is None else args.geometries
        runs = spec.runs if args.runs is None else args.runs
        total = len(strategies) * geometries * runs
        workers = min(workers, total)
        bar = ProgressBar("campaign", enabled=not args.quiet)
        kwargs = dict(strategies=strategies, geometries=geometries, runs=runs, seed=args.seed,
                      progress=bar, workers=workers)
        if workers == 1:
            res = run_campaign(spec, **kwargs)  # type: ignore[arg-type]
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                res = run_campaign(spec, executor=pool, **kwargs)  # type: ignore[arg-type]
    except UserError as exc:
        print(f"rangeloc-mav campaign: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except (ConfigError, CampaignError) as exc:
        print(f"rangeloc-mav campaign: {args.spec}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    print(report(res))
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        data = res.to_json()
        data["spec_file"] = str(path)
        out.write_text(json.dumps(data))
        print(f"wrote {out}")
    if args.plots:
        from rangeloc_mav.evaluation import plots

        print(f"wrote {plots.campaign_within(res, Path(args.plots))}")
    return 0
