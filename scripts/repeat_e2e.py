"""Repeat the end-to-end localisation flights and print how many passed (issue 16: 50 in a row).

Each repetition runs the four flights that fly the guidance against the SITL stub and judge the
final error (pymavlink and MAVSDK backends, PX4 and ArduPilot flavours) in one pytest process:
    tests/test_service_e2e.py::test_target_localised_and_turn_limit_holds[px4|ardupilot]
    tests/test_mavsdk_backend.py::test_target_localised_turn_limit_and_tlog[px4|ardupilot]
CI runs them once, as part of the suite. Run: python scripts/repeat_e2e.py [--repeat N] [--keep DIR]
(about 35 s per repetition on 2 cores). With --keep, a failing repetition's pytest output and temp
dirs (the flights' tlogs, truth CSVs and service logs) stay in DIR/repetition-N.
"""

from __future__ import annotations

import argparse
import math
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FLIGHTS = [
    "tests/test_service_e2e.py::test_target_localised_and_turn_limit_holds",
    "tests/test_mavsdk_backend.py::test_target_localised_turn_limit_and_tlog",
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--keep", type=Path, default=None, help="keep failing repetitions' logs and tlogs here")
    args = ap.parse_args()
    n = args.repeat
    keep = None if args.keep is None else args.keep.resolve()  # pytest runs in REPO
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
    passed = failed = streak = best = 0
    failures: list[str] = []
    final_errors: dict[str, list[float]] = {}  # "backend autopilot" -> final errors (m), every flight
    t0 = time.monotonic()
    for i in range(1, n + 1):
        where = [] if keep is None else ["--basetemp", str(keep / f"repetition-{i}")]
        p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfP", *where,
                            *FLIGHTS], cwd=REPO, capture_output=True, text=True)
        out = p.stdout
        ok = sum(int(x) for x in re.findall(r"(\d+) passed", out[-400:]))
        bad = re.findall(r"^FAILED (\S+)", out, re.M)
        errors = sum(int(x) for x in re.findall(r"(\d+) error", out[-400:]))
        passed += ok
        for flight, err in re.findall(r"^E2E final error (\w+ \w+): (\S+) m", out, re.M):
            final_errors.setdefault(flight, []).append(math.inf if err == "None" else float(err))
        failed += len(bad) + errors
        failures += [f"repetition {i}: {b}" for b in bad]
        if keep is not None:
            if bad or errors or p.returncode != 0:
                (keep / f"repetition-{i}").mkdir(parents=True, exist_ok=True)  # none if nothing ran
                (keep / f"repetition-{i}" / "pytest.txt").write_text(out + p.stderr)
            else:
                shutil.rmtree(keep / f"repetition-{i}", ignore_errors=True)
        streak = streak + 1 if not bad and not errors and ok == 4 else 0
        best = max(best, streak)
        print(f"repetition {i}/{n}: {ok} passed, {len(bad) + errors} failed "
              f"({time.monotonic() - t0:.0f} s)", flush=True)
    print(f"flights passed {passed} of {passed + failed}; repetitions with all four passing in a row: "
          f"{best} (of {n})")
    for f in failures:
        print("  " + f)
    for flight, errs in sorted(final_errors.items()):
        srt = sorted(errs)
        print(f"final error {flight}: {len(errs)} flights, median {srt[len(srt) // 2]:.2f} m, "
              f"worst {max(errs):.2f} m, above 3 m: {sum(e > 3.0 for e in errs)}")
    return 0 if failed == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
