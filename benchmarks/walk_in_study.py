"""The clearance rule's hardest case over its parameters (printed, not a test).

A target walks straight at a hovering observer whose estimate gives no direction
(rangeloc_mav/evaluation/walk_in.py). For each velocity lag of the vehicle, the closest true range
over walker speeds 1-5 m/s, by the bearing the target comes from: 0 deg (from the south) is where
the rule's no-information flee (north) is right, 180 deg where it is straight at the target and
the flee's own ranges must turn it. Run: python benchmarks/walk_in_study.py   (a few seconds)
"""

from __future__ import annotations

import math

from rangeloc_mav.evaluation.walk_in import fly_walk_in

LAGS_S = (0.0, 0.3, 0.6)
SPEEDS = (1.0, 2.0, 3.0, 4.0, 5.0)
BEARINGS_DEG = (0, 45, 90, 135, 180)  # the others mirror these


def main() -> None:
    print("closest true range (m), worst over walker speeds " + ", ".join(f"{s:g}" for s in SPEEDS) + " m/s")
    print("lag s | " + " | ".join(f"from {b} deg" for b in BEARINGS_DEG) + " | worst speed at 180 deg")
    for lag in LAGS_S:
        cells, worst_speed = [], None
        for bearing in BEARINGS_DEG:
            flights = [(fly_walk_in(s, lag, math.radians(bearing)).closest_m, s) for s in SPEEDS]
            closest, speed = min(flights)
            cells.append(f"{closest:.1f}")
            if bearing == 180:
                worst_speed = speed
        print(f"{lag:g} | " + " | ".join(cells) + f" | {worst_speed:g} m/s")


if __name__ == "__main__":
    main()
