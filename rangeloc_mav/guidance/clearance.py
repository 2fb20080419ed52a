"""The clearance rule (issue 17): no command closes on the target while it may be inside the standoff.

A core rule, applied by the Localiser to every strategy's command, so the offline simulator, the
campaign and the service fly the same thing. Two distances bound the distance to the target:

- the estimate's (3-D: the observer `height` m above the target), which gives the direction;
- the measured range, the one distance this system measures for sure: the median of the last
  MEDIAN_SAMPLES ranges (one outlier cannot move it), less CLEARANCE_SIGMAS range sigmas.

The smaller of the two sets how fast the observer may close along the estimate's direction
(limit_standoff: (distance - standoff) / horizon, never across the circle). And since the estimate's
direction can be wrong (a ring start, a wrong collapse), the measured range also checks the result:
inside the slow-down zone, if the ranges of the last RATE_WINDOWS_S close faster than allowed, the
whole velocity is scaled down by the ratio (the range rate is linear in the observer's velocity),
to a stop at the standoff, whatever the estimate says.

A still observer that the ranges close on beyond doubt, the standoff less than FLEE_HORIZON_S
away at that rate, is being run into: it flees, at the strategy's speed, along the estimate's
direction when that is known, else along the best guess there is; and the flee's own ranges judge
it. Closing faster than while still means the direction has a part toward the target: it turns
(FLEE_TURNS), and the estimate's direction is distrusted. It ends FLEE_CLEAR_M beyond where it
began (and beyond the standoff), or after FLEE_MAX_S, when the rule judges afresh; a flee that
ended clear is where the next one goes.

In `RangeClearance.apply` the rules are numbered as in docs/guidance.md "The clearance rule": (1)
distance, (2) direction, (3) the ranges themselves, (4) a still observer flees.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from rangeloc_mav.estimation.range_model import horizontal_distance

MEDIAN_SAMPLES = 5  # ranges in the median (10 Hz: 0.5 s; two outliers in five cannot move it)
CLEARANCE_SIGMAS = 2.0  # the measured distance is taken this many range sigmas short
RATE_WINDOWS_S = (1.0, 3.0)  # s of ranges in the closing-rate fits: a fast pass, a slow walk-in
RATE_MIN_SAMPLES = 4  # fewer ranges in the window: no rate, no scaling
RATE_SIGMAS = 2.0  # a fitted closing rate counts only beyond this many of its own sigmas
FLEE_MAX_THETA = math.pi / 2  # rad: the estimate's direction is used only if known this well (2 sigma)
DISTRUST_S = 1.0  # s after a stop for an unexplained closing during which the direction is unknown
STILL_SPEED = 0.5  # m/s: below this the observer is still (moving inward slower: no stop first)
STILL_RATE_SIGMAS = 3.0  # a still observer flees a range closing beyond this many sigmas
TARGET_SPEED_MARGIN = 2.0  # m/s over the estimated target speed that a closing may be explained by
CONSISTENT_SIGMAS = 3.0  # the estimate's distance within this many sigmas of the measured range
FLEE_MAX_S = 3.0  # s a flee lasts at most before the rule judges afresh
# s ahead that a still observer judges a closing range (it flees when the standoff is nearer than
# that): a wrong first direction costs our speed plus the target's for the half second the flee's
# ranges take to say so, and a stop; judged 1 s ahead, a 1 m/s walker was fled from 7 m and a
# wrong flee with a 0.3 s velocity lag came within 2.3 m
FLEE_HORIZON_S = 3.0
# m beyond both min_standoff and the flee's start (measured, less its sigmas) at which a flee ends:
# beyond the start, as a fast target starts a flee well outside the standoff (ended at the standoff
# alone, it lasted one step, and the next flee went back along it)
FLEE_CLEAR_M = 2.0
# s a flee stops before it turns, at most: a lagging vehicle (a real one) decelerates as fast toward
# the new direction as toward zero, and each tenth of a second of waiting is a metre closer. A
# wrong flee straight at a 5 m/s walker came within 0.4 m with 1 s of waiting and a 0.3 s velocity
# lag, 2.1 m with 0.3 s (an ideal vehicle stops in a step and never waits)
FLEE_STOP_MAX_S = 0.3
FLEE_MEMORY_S = 5.0  # s a flee that ended clear is the direction of the next one
# A flee whose own ranges close faster than they did while still turned toward the target: the
# next direction is the flee's turned by these (rad) in turn. One of four at right angles always
# opens on a target slower than cos(45 deg) of our speed.
FLEE_TURNS = (math.pi, math.pi / 2, math.pi)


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
        dist = min(dist, horizontal_distance(distance, height))
    if height != 0.0:
        min_standoff = horizontal_distance(min_standoff, height)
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
    """The clearance rule's state: the last seconds of measured ranges (with the observer's
    velocity at each), and whether the estimate's direction was lately contradicted by them.
    Pure and synchronous."""

    def __init__(self, min_standoff: float, horizon_s: float = 1.0) -> None:
        self.min_standoff = min_standoff
        self.horizon_s = horizon_s
        self._ranges: deque[tuple[float, float, float, float]] = deque()  # t, range, own vn, ve
        self._distrust_until = -math.inf  # the estimate's direction was contradicted: ignore it
        self._flee: _Flee | None = None  # a flee from a still observer, in progress
        self._cleared: tuple[tuple[float, float], float] | None = None  # last flee that ended clear, when

    @property
    def flee_started(self) -> float | None:
        """When the flee in progress began (s, on the ranges' clock); None when there is none."""
        return None if self._flee is None else self._flee.started

    def reset(self) -> None:
        self._ranges.clear()
        self._distrust_until = -math.inf
        self._flee = None
        self._cleared = None

    def observe(self, time_s: float, range_m: float, own_velocity: tuple[float, float] = (0.0, 0.0)) -> None:
        """Every range received, accepted by the estimator or not (a gate fooled by a wrong
        estimate rejects exactly the ranges that say the target is near), with the observer's
        velocity then."""
        if not math.isfinite(range_m) or range_m < 0 or not all(map(math.isfinite, own_velocity)):
            return
        if self._ranges and time_s < self._ranges[-1][0]:
            self.reset()  # a new clock
        self._ranges.append((time_s, range_m, own_velocity[0], own_velocity[1]))
        while self._ranges and self._ranges[0][0] < time_s - RATE_WINDOWS_S[-1]:
            self._ranges.popleft()

    def median_range(self) -> float:
        """The median of the last MEDIAN_SAMPLES ranges (inf with no range)."""
        if not self._ranges:
            return math.inf
        return float(np.median([p[1] for p in list(self._ranges)[-MEDIAN_SAMPLES:]]))

    def measured_distance(self, sigma: float) -> float:
        """The median of the last ranges less CLEARANCE_SIGMAS sigmas, at least 0 (inf with no range)."""
        return max(self.median_range() - CLEARANCE_SIGMAS * sigma, 0.0)

    def closing_rate(
        self, sigma: float, since: float = -math.inf
    ) -> tuple[float, float, tuple[float, float]]:
        """The range's closing speed and its 1-sigma (m/s, > 0 closing), of the fits over each of
        RATE_WINDOWS_S (of the ranges from `since` on) the most significant, and the observer's mean
        velocity over that window; (0, inf, (0, 0)) with too few ranges."""
        best: tuple[float, float, tuple[float, float]] = (0.0, math.inf, (0.0, 0.0))
        if not self._ranges:
            return best
        sigma = max(sigma, 1e-6)  # a zero sigma would make every fit infinitely significant
        now = self._ranges[-1][0]
        for window in RATE_WINDOWS_S:
            pts = np.array([p for p in self._ranges if p[0] >= max(now - window, since)])
            if len(pts) < RATE_MIN_SAMPLES:
                continue
            tc = pts[:, 0] - pts[:, 0].mean()
            stt = float(tc @ tc)
            if stt <= 0.0:
                continue
            rate, rate_sigma = -float(tc @ (pts[:, 1] - pts[:, 1].mean())) / stt, sigma / math.sqrt(stt)
            if rate / rate_sigma > best[0] / best[1]:
                best = (rate, rate_sigma, (float(pts[:, 2].mean()), float(pts[:, 3].mean())))
        return best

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
        standoff_h = horizontal_distance(self.min_standoff, height)
        if standoff_h <= 0.0:  # high enough above the target that no horizontal motion can close in
            self._flee = None
            return Clearance(velocity)
        measured = self.measured_distance(sigma)
        command_speed = math.hypot(*velocity)
        dn, de = observer[0] - target[0], observer[1] - target[1]
        dh = math.hypot(dn, de)
        now = self._ranges[-1][0] if self._ranges else -math.inf
        flee = self._fleeing(now, measured, sigma, own_velocity)
        if flee is not None:  # (4) a flee in progress goes on, judged by its own ranges
            return Clearance((flee[0] * command_speed, flee[1] * command_speed), "measured range")
        # The estimate gives a direction while it agrees with the measured range, is sharp enough
        # (2 sigma of position within FLEE_MAX_THETA of bearing) and was not lately contradicted.
        median = self.median_range()  # not measured + 2 sigma: that is clipped at 0
        agrees = abs(median - math.hypot(dh, height)) <= CONSISTENT_SIGMAS * math.hypot(sigma, position_sigma)
        known = (dh > 0.0 and math.isfinite(dh) and agrees
                 and CLEARANCE_SIGMAS * position_sigma < FLEE_MAX_THETA * dh)
        trusted = known and now >= self._distrust_until
        # a still observer that the target closes on flees along any direction known to 1 sigma
        rough = agrees and dh > 0.0 and position_sigma < FLEE_MAX_THETA * dh and now >= self._distrust_until
        # (1) and (2) act on the velocity relative to the target when the direction is trusted
        # (the observer backs away from a target walking at it), on its own velocity otherwise: a
        # target velocity from a fresh or wrong estimate would be followed into the target.
        vt = target_velocity if trusted and all(map(math.isfinite, target_velocity)) else (0.0, 0.0)
        v = (velocity[0] - vt[0], velocity[1] - vt[1])
        limited = None
        d = horizontal_distance(measured, height)  # horizontal, measured
        if trusted:  # (1) no inward speed along the estimate's direction beyond the allowed
            v, bound = limit_standoff(v, observer, target, self.min_standoff, self.horizon_s, height,
                                      distance=measured)
            d = min(d, dh)
            limited = ("estimate" if d == dh else "measured range") if bound else None
        # (2) the direction is only known to within theta (not at all if not trusted): bound the
        #     closing speed over every direction within theta and scale the velocity down to it
        allowed = max(0.0, d - standoff_h) / self.horizon_s  # horizontal closing speed, m/s
        speed = math.hypot(*v)
        if speed > allowed:
            theta = CLEARANCE_SIGMAS * position_sigma / dh if trusted else math.pi
            phi = math.acos(max(-1.0, min(1.0, -(v[0] * dn + v[1] * de) / (speed * dh)))) if dh > 0 else 0.0
            closing = speed * math.cos(max(phi - theta, 0.0)) if phi - theta < math.pi / 2 else 0.0
            if closing > allowed:
                k = allowed / closing
                v, limited = (v[0] * k, v[1] * k), "estimate" if trusted and d == dh else "measured range"
        v = (v[0] + vt[0], v[1] + vt[1])
        # (3) the ranges themselves close faster than allowed. If the estimate foresaw it (our mean
        #     velocity over the fit's window toward it, plus its speed, up to TARGET_SPEED_MARGIN),
        #     fly straight away from it (moving inward, stop first: a multicopter stops in a step,
        #     a turn at speed is an arc). If not, its direction is wrong: stop, and distrust it.
        allowed_3d = max(0.0, measured - self.min_standoff) / self.horizon_s
        closing_3d, rate_sigma, mean_own = self.closing_rate(sigma)
        # still, and it closes beyond doubt: the target comes at us, whatever the window of the
        # fit held before we stopped. Judged FLEE_HORIZON_S ahead, not horizon_s: a flee may have
        # to find its direction, and a wrong first one closes at our speed plus the target's.
        still = math.hypot(*own_velocity) < STILL_SPEED
        run_into = (still and closing_3d > STILL_RATE_SIGMAS * rate_sigma
                    and closing_3d > max(0.0, measured - self.min_standoff) / FLEE_HORIZON_S)
        if closing_3d > allowed_3d + RATE_SIGMAS * rate_sigma or run_into:
            v, limited = (0.0, 0.0), "measured range"
            explained = False
            if rough:
                un, ue = dn / dh, de / dh
                tv = target_velocity if all(map(math.isfinite, target_velocity)) else (0.0, 0.0)
                rel = (mean_own[0] - tv[0], mean_own[1] - tv[1])
                foreseen = -(rel[0] * un + rel[1] * ue) * dh / math.hypot(dh, height)
                explained = closing_3d <= foreseen + TARGET_SPEED_MARGIN + RATE_SIGMAS * rate_sigma
                outward = own_velocity[0] * un + own_velocity[1] * ue
                if run_into or (trusted and explained and outward >= -STILL_SPEED):
                    v = (un * command_speed, ue * command_speed)
            if run_into and command_speed > 0.0:
                # Standing still is being run into: flee, along the estimate's direction if it is
                # known to 1 sigma (above), else along the best one there is (_flee_direction),
                # and from now on let the flee's own ranges judge it (_fleeing).
                if v == (0.0, 0.0):
                    un, ue = self._flee_direction(now, dn, de, dh,
                                                  agrees and now >= self._distrust_until, mean_own)
                    v = (un * command_speed, ue * command_speed)
                direction = (v[0] / command_speed, v[1] / command_speed)
                self._flee = _Flee(direction, now, self._still_closing(sigma), started=now,
                                   start_measured=measured)
            if not explained and not still:
                self._distrust_until = now + DISTRUST_S  # we moved, and it closed unforeseen
        if limited is None:
            return Clearance(velocity)
        speed = math.hypot(*v)
        if speed > command_speed:  # never faster than the strategy asked
            v = (v[0] * command_speed / speed, v[1] * command_speed / speed)
        return Clearance(v, limited)

    def _flee_direction(self, now: float, dn: float, de: float, dh: float, usable: bool,
                        mean_own: tuple[float, float]) -> tuple[float, float]:
        """A unit direction to flee along with no sharp estimate: away from the estimate while it
        agrees with the range and is not distrusted (a blurred direction is still better than
        none), else the last flee that ended clear (it opened the range), else against our mean
        velocity of the fit's window (we came from there, and it was not closing then), else
        north; the flee's ranges correct a wrong one."""
        if usable and dh > 0.0:
            return dn / dh, de / dh
        if self._cleared is not None and now - self._cleared[1] <= FLEE_MEMORY_S:
            return self._cleared[0]
        speed = math.hypot(*mean_own)
        if speed >= STILL_SPEED / 2:  # below that, the mean of a hover is noise
            return -mean_own[0] / speed, -mean_own[1] / speed
        return 1.0, 0.0

    def _still_closing(self, sigma: float) -> float:
        """The closing rate over the last ranges taken while still (the target's own approach, not
        ours just before we stopped), 0 with too few of them to fit."""
        since = math.inf
        for t, _, vn, ve in reversed(self._ranges):
            if math.hypot(vn, ve) >= STILL_SPEED:
                break
            since = t
        closing, _, _ = self.closing_rate(sigma, since=since) if math.isfinite(since) else (0.0, 0.0, None)
        return max(closing, 0.0)

    def _fleeing(self, now: float, measured: float, sigma: float,
                 own_velocity: tuple[float, float]) -> tuple[float, float] | None:
        """The unit velocity of the flee in progress ((0, 0) while it stops to turn), or None when
        there is none or it ended (FLEE_CLEAR_M beyond its start and the standoff, or FLEE_MAX_S on).

        The ranges since the flee took its current direction are fitted; closing faster than the
        target closed on us while we were still (_still_closing) means the direction has a part
        toward it: stop, then fly the next direction (FLEE_TURNS), judged afresh from then on. A
        multicopter stops in a step, while a turn at speed is an arc through where it was going."""
        f = self._flee
        if f is None:
            return None
        if measured >= max(self.min_standoff, f.start_measured) + FLEE_CLEAR_M:
            self._flee = None
            self._cleared = (f.direction, now)
            return None
        if now - f.started >= FLEE_MAX_S:
            self._flee = None
            return None
        if f.stopping:
            if math.hypot(*own_velocity) >= STILL_SPEED and now - f.since < FLEE_STOP_MAX_S:
                return 0.0, 0.0
            self._flee = f = dataclasses.replace(f, since=now, stopping=False)  # judged from here
            return f.direction
        closing, rate_sigma, _ = self.closing_rate(sigma, since=f.since)
        if closing > f.closing_still + RATE_SIGMAS * rate_sigma and f.turns < len(FLEE_TURNS):
            a = FLEE_TURNS[f.turns]
            c, s = math.cos(a), math.sin(a)
            d = (f.direction[0] * c - f.direction[1] * s, f.direction[0] * s + f.direction[1] * c)
            self._flee = dataclasses.replace(f, direction=d, since=now, turns=f.turns + 1, stopping=True)
            # if the direction was the estimate's, the estimate is wrong: not after the flee either
            self._distrust_until = max(self._distrust_until, f.started + FLEE_MAX_S + DISTRUST_S)
            return 0.0, 0.0
        return f.direction


@dataclass(frozen=True, slots=True)
class _Flee:
    """A flee from a still observer: its unit direction, since when it is flown (the ranges that
    judge it; while stopping, since when it stops), the target's closing rate while we were still,
    when the flee began and the measured distance then, the turns made so far, and whether it is
    stopping to turn."""

    direction: tuple[float, float]
    since: float
    closing_still: float
    started: float
    start_measured: float
    turns: int = 0
    stopping: bool = False
