"""Median us per call of optimal_heading, the PSO and the brute force, and their ratios.

Printed, not a timed test. Run: python benchmarks/bench_guidance.py [--json FILE] [--repeats N]
The measuring code is rangeloc_mav.evaluation.bench_guidance.measure_guidance.
"""

from __future__ import annotations

import argparse
import json

from rangeloc_mav.evaluation.bench_guidance import format_report, measure_guidance


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    ap.add_argument("--repeats", type=int, default=7, help="batches per figure (median taken)")
    args = ap.parse_args()
    m = measure_guidance(repeats=args.repeats)
    print(format_report(m))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(m, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
