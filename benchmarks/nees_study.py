"""Moving-target NEES study (issue 3): where the EKF is consistent and where it is not.

Prints, for 100-run seed sets, where the run-averaged NEES sits against the 95% chi-square band
after 5 s (inside / below = underconfident / above = overconfident) and the mean NEES after 5 s
(4 expected), for (simulations in rangeloc_mav/evaluation/nees.py):
- `law`: the tracker with the paper's law flying on its estimate, the paper's Section 5 scenario
  (tests/test_estimator.py `test_nees_consistency_moving` uses seed base 1000);
- `law-reference`: on those same paths and ranges, the linear KF linearised at the true position
  (it does not steer; the path depends on the tracker's estimate, so this is a reference, not the
  exact filter);
- `law-paper-prior`: `law` with the paper's prior, 10 m and 2 m/s;
- `circle`: the tracker with the observer circling the true target at 40 m, 0.25 rad/s (the strict
  xfail `test_nees_circle_geometry_moving`);
- `circle-reference`: the same draws through the linear KF linearised at the true position (the
  exact filter for that geometry, consistent by construction);
- `circle-plain`, `circle-iterated`: a bare RangeEKF, first order, and iterated (3 passes).
The target moves exactly as the filter models it (CWNA, q = 0.05) and the prior is drawn from
itself, so any excess over 4 is the filter's.
Run: python benchmarks/nees_study.py [--bases 1000,3000] [--runs 100] [--cases law,circle]
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np

from rangeloc_mav.evaluation.nees import (
    BareEKF,
    TruthLinearisedKF,
    band_fractions,
    circle_run,
    law_run,
)

Q, STEPS, JUDGED_FROM = 0.05, 300, 50  # m^2/s^3; 30 s; from 5 s

CASES: dict[str, Callable[[int], np.ndarray]] = {
    "law": lambda seed: law_run(seed, STEPS, q=Q)[0].nees,
    "law-reference": lambda seed: law_run(seed, STEPS, q=Q, reference=TruthLinearisedKF)[1].nees,  # type: ignore[union-attr]
    "law-paper-prior": lambda seed: law_run(seed, STEPS, q=Q, pos_sigma=10.0, vel_sigma=2.0)[0].nees,
    "circle": lambda seed: circle_run(seed, True, Q, Q, STEPS).nees,
    "circle-reference": lambda seed: circle_run(seed, True, Q, Q, STEPS, make_filter=TruthLinearisedKF).nees,
    "circle-plain": lambda seed: circle_run(seed, True, Q, Q, STEPS, make_filter=BareEKF).nees,
    "circle-iterated": lambda seed: circle_run(
        seed, True, Q, Q, STEPS, make_filter=lambda x0, p0, q: BareEKF(x0, p0, q, iterations=3)).nees,
}


def main(argv: list[str] | None = None, out: Callable[[str], None] = print) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--bases", default="1000,3000,5000,7000,9000", help="seed bases, comma-separated")
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated: " + ", ".join(CASES))
    args = ap.parse_args(argv)
    unknown = [c for c in args.cases.split(",") if c not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {unknown}; known: {', '.join(CASES)}")
    out("case              seeds       inside  below  above  mean NEES (4 expected)")
    for case in args.cases.split(","):
        for base in (int(b) for b in args.bases.split(",")):
            f = band_fractions(np.array([CASES[case](base + i) for i in range(args.runs)]), JUDGED_FROM)
            share = f"{f.inside:6.1%} {f.below:6.1%} {f.above:6.1%}"
            out(f"{case:17s} {base:5d}+{args.runs:<4d} {share}  {f.mean:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
