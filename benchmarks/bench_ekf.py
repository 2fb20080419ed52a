"""Median us per predict + gate + update of one RangeEKF step (printed, not a timed test).

Also times filterpy's own generic predict()/update() on the same problem for comparison.
The measuring code is rangeloc_mav.evaluation.bench_ekf (also used by `rangeloc-mav bench`).
Run: /work/venv/bin/python benchmarks/bench_ekf.py
"""

from __future__ import annotations

from rangeloc_mav.evaluation.bench_ekf import REPEATS, STEPS, bench_filterpy, bench_range_ekf


def main() -> None:
    print(f"RangeEKF predict+gate+update: {bench_range_ekf():.1f} us/step (median of {REPEATS} x {STEPS})")
    print(f"filterpy predict()+update() with the same gate: {bench_filterpy():.1f} us/step")


if __name__ == "__main__":
    main()
