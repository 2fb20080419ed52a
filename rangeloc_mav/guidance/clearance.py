"""The clearance rule (issue 17): no command closes on the target while it may be inside the standoff.

A core rule, applied by the Localiser to every strategy's command, so the offline simulator, the
campaign and the service fly the same thing. Two distances bound the distance to the target:

- the estimate's (3-D: the observer `height` m above the target), which gives the direction;
- the measured range, the one distance this system measures for sure: the median of the last
  MEDIAN_SAMPLES ranges (one outlier cannot move it), less CLEARANCE_SIGMAS range sigmas.

The smaller of the two sets how fast the observer may close along the estimate's direction
(limit_standoff: (distance - standoff) / horizon, never across the circle). And since the estimate's
direction can be wrong (a ring start, a wrong collapse), the measured range also checks the result:
inside the slow-down zone, if the ranges of the last RATE_WINDOW_S close faster than allowed, the
whole velocity is scaled down by the ratio (the range rate is linear in the observer's velocity),
to a stop at the standoff, whatever the estimate says.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

MEDIAN_SAMPLES = 5  # ranges in the median (10 Hz: 0.5 s; two outliers in five cannot move it)
CLEARANCE_SIGMAS = 2.0  # the measured distance is taken this many range sigmas short
RATE_WINDOW_S = 1.0  # s of ranges in the closing-rate fit
RATE_MIN_SAMPLES = 4  # fewer ranges in the window: no rate, no scaling
RATE_SIGMAS = 2.0  # a fitted closing rate counts only beyond this many of its own sigmas
STILL_SPEED = 0.5  # m/s: an inward speed below this is no reason to stop before fleeing
STILL_RATE_SIGMAS = 3.0  # a still observer flees a range closing beyond this many sigmas
FLEE_MAX_THETA = 1.0  # rad: flee along the estimate's direction only if known this well (2 sigma)
TARGET_SPEED_MARGIN = 2.0  # m/s over the estimated target speed that a closing may be explained by
CONSISTENT_SIGMAS = 3.0  # the estimate's distance within this many sigmas of the measured range


def limit_standoff(
    velocity: tuple[float, float],
    observer: tuple[float, float],
    target: tuple[float, float],
    min_standoff: float,
    horizon_s: float = 1.0,
    height: float = 0.0,
    distance: float | None = None,
) -> tuple[tuple[float, float], bool]:
    """Remove the inward part of `velocity` that would bring the observer within min_standoff.

    min_standoff is the 3-D distance to the target, the observer `height` m above it (a drone 15 m
    over a target is 15 m away): the horizontal velocity is limited at the horizontal radius
    sqrt(min_standoff^2 - height^2), and not at all from min_standoff or more above. The inward
    (toward `target`) speed is capped at (distance - that radius) / horizon_s, so the observer
    slows its approach and never crosses the circle; the tangential part is kept. `distance`, the
    3-D distance when known better than |observer - target| (the measured range), replaces it.
    Returns (velocity, limited).
    """
    dn, de = observer[0] - target[0], observer[1] - target[1]
    dist = math.hypot(dn, de)
    if distance is not None and math.isfinite(distance):
        dist = min(dist, math.sqrt(max(distance * distance - height * height, 0.0)))
    if height != 0.0:
        min_standoff = math.sqrt(max(min_standoff * min_standoff - height * height, 0.0))
    if min_standoff <= 0 or not math.isfinite(dist) or (dn == 0.0 and de == 0.0):
        return velocity, False
    norm = math.hypot(dn, de)
    un, ue = dn / norm, de / norm  # outward unit vector
    radial = velocity[0] * un + velocity[1] * ue  # > 0 outward
    max_inward = max(0.0, dist - min_standoff) / horizon_s
    if -radial <= max_inward:
        return velocity, False
    excess = -radial - max_inward  # inward speed to remove
    return (velocity[0] + excess * un, velocity[1] + excess * ue), True


@dataclass(frozen=True, slots=True)
class Clearance:
    """A command after the clearance rule: `velocity` (north, east) m/s; `limited` by what."""

    velocity: tuple[float, float]
    limited: str | None = None  # None, "estimate" or "measured range"


class RangeClearance:
    """The clearance rule's state: the last second of measured ranges. Pure and synchronous."""

    def __init__(self, min_standoff: float, horizon_s: float = 1.0) -> None:
        self.min_standoff = min_standoff
        self.horizon_s = horizon_s
        self._ranges: deque[tuple[float, float]] = deque()

    def reset(self) -> None:
        self._ranges.clear()

    def observe(self, time_s: float, range_m: float) -> None:
        """Every range received, accepted by the estimator or not (a gate fooled by a wrong
        estimate rejects exactly the ranges that say the target is near)."""
        if not math.isfinite(range_m) or range_m < 0:
            return
        if self._ranges and time_s < self._ranges[-1][0]:
            self._ranges.clear()  # a new clock
        self._ranges.append((time_s, range_m))
        while self._ranges and self._ranges[0][0] < time_s - RATE_WINDOW_S:
            self._ranges.popleft()

    def measured_distance(self, sigma: float) -> float:
        """The median of the last ranges less CLEARANCE_SIGMAS sigmas (inf with no range)."""
        if not self._ranges:
            return math.inf
        last = [r for _, r in list(self._ranges)[-MEDIAN_SAMPLES:]]
        return max(float(np.median(last)) - CLEARANCE_SIGMAS * sigma, 0.0)

    def closing_rate(self, sigma: float) -> tuple[float, float]:
        """The range's closing speed over the window and its 1-sigma (m/s, > 0 closing); (0, inf)
        with too few ranges."""
        if len(self._ranges) < RATE_MIN_SAMPLES:
            return 0.0, math.inf
        t = np.array([p[0] for p in self._ranges])
        r = np.array([p[1] for p in self._ranges])
        tc = t - t.mean()
        stt = float(tc @ tc)
        if stt <= 0.0:
            return 0.0, math.inf
        return -float(tc @ (r - r.mean())) / stt, sigma / math.sqrt(stt)

    def apply(
        self,
        velocity: tuple[float, float],
        observer: tuple[float, float],
        target: tuple[float, float],
        height: float,
        sigma: float,
        position_sigma: float = 0.0,
        target_velocity: tuple[float, float] = (0.0, 0.0),
        own_velocity: tuple[float, float] = (0.0, 0.0),
    ) -> Clearance:
        """The command `velocity` with the rule applied, the observer `height` m above a target
        estimated at `target` with `position_sigma` (m, 1-sigma) moving at `target_velocity`
        (m/s); `sigma` the range noise (m); `own_velocity` the observer's now (m/s)."""
        standoff_h = math.sqrt(max(self.min_standoff ** 2 - height * height, 0.0))
        if standoff_h <= 0.0:  # high enough above the target that no horizontal motion can close in
            return Clearance(velocity)
        measured = self.measured_distance(sigma)
        command_speed = math.hypot(*velocity)
        dn, de = observer[0] - target[0], observer[1] - target[1]
        dh = math.hypot(dn, de)
        # The estimate gives a direction only while it agrees with the measured range.
        median = measured + CLEARANCE_SIGMAS * sigma
        consistent = (dh > 0.0 and math.isfinite(dh) and abs(median - math.hypot(dh, height))
                      <= CONSISTENT_SIGMAS * math.hypot(sigma, position_sigma))
        vt = target_velocity if consistent and all(map(math.isfinite, target_velocity)) else (0.0, 0.0)
        # (a) and (b) act on the observer's own velocity: a target velocity from a fresh or wrong
        # estimate would be followed into the target. A target closing on us is (c)'s.
        v = velocity
        limited = None
        if consistent:  # (a) no inward speed along the estimate's direction beyond the allowed
            v, by_estimate = limit_standoff(v, observer, target, self.min_standoff, self.horizon_s, height)
            v, by_range = limit_standoff(v, observer, target, self.min_standoff, self.horizon_s, height,
                                         distance=measured)
            limited = "estimate" if by_estimate else "measured range" if by_range else None
        # (b) the direction is only known to within theta (not at all if inconsistent): bound the
        #     closing speed over every direction within theta and scale the velocity down to it
        d = math.sqrt(max(measured * measured - height * height, 0.0))
        if consistent:
            d = min(d, dh)
        allowed = max(0.0, d - standoff_h) / self.horizon_s  # horizontal closing speed, m/s
        speed = math.hypot(*v)
        if speed > allowed:
            theta = min(CLEARANCE_SIGMAS * position_sigma / dh, math.pi) if consistent else math.pi
            phi = math.acos(max(-1.0, min(1.0, -(v[0] * dn + v[1] * de) / (speed * dh)))) if dh > 0 else 0.0
            closing = speed * math.cos(max(phi - theta, 0.0)) if phi - theta < math.pi / 2 else 0.0
            if closing > allowed:
                k = allowed / closing
                v, limited = (v[0] * k, v[1] * k), "estimate" if consistent and d == dh else "measured range"
        # (c) the ranges themselves: closing faster than allowed. Stop; but fly straight away from
        #     the estimate at the commanded speed if its direction is known (agrees with the range,
        #     within FLEE_MAX_THETA) and explains the closing (our motion along it plus the target's
        #     estimated speed), or if we are still and it closes anyway. Moving inward, stop first:
        #     a multicopter stops in a step, a turn at speed is an arc.
        allowed_3d = max(0.0, measured - self.min_standoff) / self.horizon_s
        closing_3d, rate_sigma = self.closing_rate(sigma)
        if closing_3d > allowed_3d + RATE_SIGMAS * rate_sigma:
            v, limited = (0.0, 0.0), "measured range"
            if consistent:
                un, ue = dn / dh, de / dh
                own_outward = own_velocity[0] * un + own_velocity[1] * ue
                explained = math.hypot(*vt) - own_outward + TARGET_SPEED_MARGIN + RATE_SIGMAS * rate_sigma
                known = CLEARANCE_SIGMAS * position_sigma < FLEE_MAX_THETA * dh
                # still, and the range closes anyway: the target comes at us; the estimate's
                # direction, however rough, is the only one we have
                still = (math.hypot(*own_velocity) < STILL_SPEED
                         and closing_3d > STILL_RATE_SIGMAS * rate_sigma)
                if still or (known and closing_3d <= explained and own_outward >= -STILL_SPEED):
                    v = (un * command_speed, ue * command_speed)
        if limited is None:
            return Clearance(velocity)
        speed = math.hypot(*v)
        if speed > command_speed:  # never faster than the strategy asked
            v = (v[0] * command_speed / speed, v[1] * command_speed / speed)
        return Clearance(v, limited)
