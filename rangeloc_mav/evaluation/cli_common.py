"""What `simulate` and `compare` share: scenario loading with one-line errors, overrides, progress."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from typing import IO, Any

from rangeloc_sim.scenario import Scenario, ScenarioError, load_scenario

from rangeloc_mav.config import ConfigError, apply_override

EXIT_CONFIG = 2  # the systemd unit and scripts treat 2 as "fix the configuration"


class UserError(Exception):
    """A mistake the user can fix: printed as one line, exit 2."""


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, metavar="FILE", help="scenario YAML (config/scenarios/)")
    parser.add_argument("--runs", type=int, default=None, metavar="N", help="Monte Carlo runs")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="base seed (run i: SeedSequence([S, i]))")
    parser.add_argument("--json", metavar="OUT", help="write the results as JSON to OUT")
    parser.add_argument("--plots", metavar="DIR", help="write PNG figures to DIR")
    parser.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE", dest="overrides",
        help="override a key of the scenario's estimator or guidance section, e.g. "
             "estimator.second_order=true (YAML value; repeatable)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def load(args: argparse.Namespace) -> Scenario:
    """The scenario with --set overrides applied; UserError names the file or the key."""
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise UserError(f"{args.scenario}: {exc}") from None
    sections: dict[str, Any] = {"estimator": dict(scenario.estimator), "guidance": dict(scenario.guidance)}
    for item in args.overrides:
        key, sep, _ = item.partition("=")
        parts = [p for p in key.strip().split(".") if p]
        if not sep or len(parts) < 2 or parts[0] not in sections:
            raise UserError(f"--set {item}: expected estimator.KEY=VALUE or guidance.KEY=VALUE")
        try:
            apply_override(sections, item)
        except ConfigError:  # the key was checked above: only the value can be wrong
            raise UserError(f"--set {item}: the value is not valid YAML") from None
    if args.runs is not None and args.runs < 1:
        raise UserError(f"--runs must be >= 1, got {args.runs}")
    return dataclasses.replace(scenario, **sections)


class ProgressBar:
    """A plain stderr bar: redrawn in place on a terminal, one summary line otherwise."""

    def __init__(self, label: str, stream: IO[str] | None = None, enabled: bool = True) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._last = 0.0

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 1:
            return
        now = time.perf_counter()
        if self.tty and (done == total or now - self._last > 0.1):
            self._last = now
            width = 30
            fill = round(width * done / total)
            self.stream.write(f"\r{self.label:>10} [{'#' * fill}{'.' * (width - fill)}] {done}/{total} "
                              f"{now - self.t0:5.1f} s")
            if done == total:
                self.stream.write("\n")
            self.stream.flush()
        elif not self.tty and done == total:
            self.stream.write(f"{self.label}: {total} runs in {now - self.t0:.1f} s\n")
            self.stream.flush()
