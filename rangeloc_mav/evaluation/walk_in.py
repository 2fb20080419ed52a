"""A target walking at a hovering observer that knows nothing of where it is: the clearance rule's
hardest case (guidance/clearance.py, rule 4), flown without an estimator.

The observer hovers 14 m from a target that walks straight at it; the estimate is 42 m off, so it
disagrees with the range and gives no direction. The observer stays still until the rule flees,
then flies the rule's velocity through a first-order lag (a multicopter's velocity response; no
turn-rate limit, which a multicopter given a velocity setpoint does not have either). The closest
true range is the figure: tests/test_clearance.py holds it for an ideal and a lagging vehicle,
benchmarks/walk_in_study.py prints it over approach bearings, walker speeds and lags.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rangeloc_mav.config import SafetyConfig
from rangeloc_mav.guidance.clearance import RangeClearance

START_M = 14.0  # m between the target and the hovering observer at the start
ESTIMATE_OFFSET_M = (30.0, 30.0)  # where the (wrong) estimate is, from the observer
COMMAND = (0.0, 8.0)  # m/s: the strategy's command (8 m/s east), which the rule replaces by a flee
RANGE_SIGMA_M = 0.5
POSITION_SIGMA_M = 1.0
DT_S = 0.1


@dataclass(frozen=True)
class WalkIn:
    closest_m: float  # the closest true range
    flees: int  # flees started


def fly_walk_in(speed: float, lag_s: float, approach: float = 0.0, seconds: float = 8.0,
                min_standoff: float = SafetyConfig.min_standoff) -> WalkIn:
    """The target walks at `speed` m/s from bearing `approach` (rad from north; 0: from the south,
    so the rule's no-information flee, north, is right; pi: it is straight at the target); the
    observer's velocity follows the rule's command with time constant `lag_s` (0: at once)."""
    rule = RangeClearance(min_standoff)
    tn, te = -START_M * math.cos(approach), -START_M * math.sin(approach)
    tvn, tve = -tn / START_M * speed, -te / START_M * speed
    on = oe = vn = ve = 0.0
    closest, flees, started, fled = math.inf, 0, None, False
    gain = 1.0 if lag_s <= 0 else min(1.0, DT_S / lag_s)
    for k in range(round(seconds / DT_S)):
        r = math.hypot(on - tn, oe - te)
        closest = min(closest, r)
        rule.observe(k * DT_S, r, (vn, ve))
        out = rule.apply(COMMAND, (on, oe), (on + ESTIMATE_OFFSET_M[0], oe + ESTIMATE_OFFSET_M[1]), 0.0,
                         RANGE_SIGMA_M, POSITION_SIGMA_M, own_velocity=(vn, ve))
        flee = rule.flee_started
        if flee is not None and flee != started:
            flees, started = flees + 1, flee
        fled = fled or flee is not None
        cn, ce = out.velocity if fled else (0.0, 0.0)  # hovering until the rule flees
        vn, ve = vn + gain * (cn - vn), ve + gain * (ce - ve)
        on, oe = on + vn * DT_S, oe + ve * DT_S
        tn, te = tn + tvn * DT_S, te + tve * DT_S
    return WalkIn(closest, flees)
