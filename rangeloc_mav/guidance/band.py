"""Range-band guidance (issue 11): the paper's law inside [standoff_min, range_max], range control outside.

Why: the paper's law is greedy and never closes range (Corollary 1, Eq. 27:
|r_{k+1}|^2 = |rbar|^2 - (V Ts)^2). Against a target that is not much slower than the vehicle the
range grows, the line of sight stops turning and the estimate drifts. The band keeps the target
where ranging sees it move.

Modes (held in the strategy, with hysteresis so the branch does not chatter at the edges):
  inside  the paper's law, unchanged (`decide_heading`);
  close   entered when the range exceeds range_max, left at range_max - band_hysteresis;
  open    entered below standoff_min, left at standoff_min + band_hysteresis.
The range the strategy sees is |rel_pos|, from the estimate.

Close/open solve the law's problem with one more constraint, exactly (no search):
  maximise J(gamma) over the turn arc |wrap(gamma - prev)| <= max_turn_rate * dt
  subject to |r_{k+1}| <= |r_k| - d (close) or |r_{k+1}| >= |r_k| + d (open), d = band_reach_share x
  the most range the step can take off (put on), flying along -rbar (+rbar).
With r_{k+1} = rbar + s u(gamma) the constraint is |rbar| cos(gamma - phi) <= c (>= c for open),
c = (R^2 - |rbar|^2 - s^2) / (2 s), R the goal range, phi = atan2(rbar): an arc of headings whose
ends are where the circle of reachable r_{k+1} meets the circle of radius R. The maximiser lies among
the law's stationary points inside both arcs, the turn arc's ends inside the constraint arc, and the
constraint arc's ends inside the turn arc. If the two arcs do not meet, the heading that closes
(opens) fastest within the turn limit wins, flagged turn_limited.
"""

from __future__ import annotations

import math
from typing import Literal

from rangeloc_mav.config import GuidanceConfig
from rangeloc_mav.guidance.law import (
    _ARC_EPS,
    _TIE_TOL,
    Family,
    HeadingDecision,
    _check_inputs,
    _gain,
    _stationary_points,
    decide_heading,
    information_gain,
    wrap_angle,
)
from rangeloc_mav.guidance.strategies import GuidanceProblem, turn_limited

Mode = Literal["inside", "close", "open"]

_CONSTRAINT_EPS = 1e-9  # m^2 slack on the range constraint (boundary candidates sit exactly on it)


def _cross(x: float, y: float, bx: float, by: float, s: float, h: float) -> float:
    """r_k x r_{k+1}: > 0 when the line of sight turns clockwise (north toward east)."""
    return x * (by + s * math.sin(h)) - y * (bx + s * math.cos(h))


def range_constrained_heading(
    rel_pos: tuple[float, float],
    target_step: tuple[float, float],
    prev_heading: float,
    speed: float,
    dt: float,
    max_turn_rate: float,
    goal_range: float,
    closing: bool,
    side: int = 0,
) -> HeadingDecision:
    """argmax J over the turn arc with |r_{k+1}| <= goal_range (closing) or >= goal_range (opening).

    side: 0 any; +1 (-1) only headings that turn the line of sight clockwise (anticlockwise).
    Family "band_close" / "band_open"; turn_limited is True when no heading in the arc meets the
    constraint (on that side) and the heading that gets there fastest was returned instead.
    """
    _check_inputs(rel_pos, target_step, prev_heading, speed, dt, max_turn_rate)
    family: Family = "band_close" if closing else "band_open"
    x, y = rel_pos
    s = speed * dt
    bx = x - target_step[0]
    by = y - target_step[1]
    rr = x * x + y * y
    rho2 = bx * bx + by * by
    rho = math.sqrt(rho2)
    half_arc = max_turn_rate * dt
    limited = half_arc < math.pi
    prev = wrap_angle(prev_heading)
    phi = math.atan2(by, bx)  # rbar's direction: flying along it opens the range fastest
    goal2 = goal_range * goal_range

    def feasible(h: float) -> bool:
        nx = bx + s * math.cos(h)
        ny = by + s * math.sin(h)
        n2 = nx * nx + ny * ny
        ok = n2 <= goal2 + _CONSTRAINT_EPS if closing else n2 >= goal2 - _CONSTRAINT_EPS
        return ok and (side == 0 or side * _cross(x, y, bx, by, s, h) > 0.0)

    def in_arc(h: float) -> bool:
        return not limited or abs(wrap_angle(h - prev)) <= half_arc + _ARC_EPS

    cands: list[float] = [prev]
    if limited:
        cands += [prev - half_arc, prev + half_arc]
    # The constraint's boundary: rho cos(gamma - phi) = c (circle-circle intersection).
    boundary: list[float] = []
    if rho > 0.0:
        k = (goal2 - rho2 - s * s) / (2.0 * s * rho)
        if -1.0 <= k <= 1.0:
            w = math.acos(k)
            boundary = [phi + w, phi - w]
            cands += boundary
    # The law's stationary points (families 20a and 20b). The side's own edge is where the line of
    # sight does not turn (J = 0), never a maximiser, so it needs no candidate.
    cands += [h for h, _ in _stationary_points(x, y, bx, by, s, rr)]

    best_h = math.nan
    best_j = -1.0
    best_off = math.inf
    for h in cands:
        if not (in_arc(h) and feasible(h)):
            continue
        j = _gain(x, y, bx, by, s, rr, h)
        off = abs(wrap_angle(h - prev))
        if j > best_j + _TIE_TOL or (j >= best_j - _TIE_TOL and off < best_off):
            best_h, best_j, best_off = h, j, off
    if best_j >= 0.0:
        return HeadingDecision(wrap_angle(best_h), best_j, family, False)

    # Nothing in the arc: turn toward the side's constraint boundary, or, when the range cannot
    # change that much at all, close (open) as fast as the turn limit allows.
    on_side = [h for h in boundary if side == 0 or side * _cross(x, y, bx, by, s, h) > 0.0]
    if on_side:
        desired = min(on_side, key=lambda h: abs(wrap_angle(h - prev)))
    else:
        desired = phi + math.pi if closing else phi
    h = turn_limited(desired, prev, max_turn_rate, dt) if limited else wrap_angle(desired)
    return HeadingDecision(h, _gain(x, y, bx, by, s, rr, h), family, True)


def preferred_side(
    rel_pos: tuple[float, float], target_step: tuple[float, float], speed: float, dt: float,
    goal_range: float,
) -> int:
    """The way to turn the line of sight (+1 clockwise, -1 anticlockwise) while closing/opening.

    Chosen once per excursion from the turn-unlimited problem: of the two headings on the range
    constraint's boundary, the one with the larger J (target motion included). The turn-limited
    greedy choice takes whichever side is nearer the current heading, which in a tail chase is the
    side that follows the target and barely turns the line of sight.
    """
    x, y = rel_pos
    s = speed * dt
    bx = x - target_step[0]
    by = y - target_step[1]
    rho = math.hypot(bx, by)
    rr = x * x + y * y
    heads: list[float] = []
    if rho > 0.0:
        k = (goal_range * goal_range - rho * rho - s * s) / (2.0 * s * rho)
        if -1.0 <= k <= 1.0:
            phi = math.atan2(by, bx)
            w = math.acos(k)
            heads = [phi + w, phi - w]
    if not heads:  # no such boundary: the law's own unlimited optimum says which way
        heads = [decide_heading(rel_pos, target_step, 0.0, speed, dt, math.inf).heading]
    best = max(heads, key=lambda h: _gain(x, y, bx, by, s, rr, h))
    return 1 if _cross(x, y, bx, by, s, best) >= 0.0 else -1


class BandStrategy:
    """A HeadingStrategy with state: the band mode, held between calls for hysteresis.

    One instance per flight; `reset()` forgets the mode (a new run, a re-initialised estimate).
    `switches` counts mode changes, for tests and logs.
    """

    def __init__(self, config: GuidanceConfig) -> None:
        self.standoff_min = config.standoff_min
        self.range_max = config.range_max
        self.hysteresis = config.band_hysteresis
        self.reach_share = config.band_reach_share
        self.reset()

    def reset(self) -> None:
        self.mode: Mode | None = None
        self._entered = False
        self.switches = 0
        self.side = 0  # LOS turn direction held while closing/opening: +1 clockwise, -1 anti

    def _next_mode(self, r: float) -> Mode:
        mode = self.mode
        if mode == "close" and r > self.range_max - self.hysteresis:
            return "close"
        if mode == "open" and r < self.standoff_min + self.hysteresis:
            return "open"
        if r > self.range_max:
            return "close"
        if r < self.standoff_min:
            return "open"
        return "inside"

    def __call__(self, p: GuidanceProblem) -> HeadingDecision:
        return self.heading(p, self.enter_mode(math.hypot(p.rel_pos[0], p.rel_pos[1])))

    def enter_mode(self, r: float) -> Mode:
        """The mode for range `r` (hysteresis at the edges), held as this strategy's state."""
        mode = self._next_mode(r)
        self._entered = mode != self.mode
        if self.mode is not None and self._entered:
            self.switches += 1
        self.mode = mode
        return mode

    def heading(self, p: GuidanceProblem, mode: Mode) -> HeadingDecision:
        """The heading of `mode`, the one enter_mode returned for this problem."""
        entered = self._entered
        r = math.hypot(p.rel_pos[0], p.rel_pos[1])
        if mode == "inside":
            return decide_heading(p.rel_pos, p.target_step, p.prev_heading, p.speed, p.dt, p.max_turn_rate)
        closing = mode == "close"
        s = p.speed * p.dt
        rho = math.hypot(p.rel_pos[0] - p.target_step[0], p.rel_pos[1] - p.target_step[1])
        # The most range this step can take off (put on): flying along -rbar (+rbar). Asking for all
        # of it is pure pursuit, which stops the line of sight turning and lets the estimate run
        # away; ask for a share, so some of the speed still turns the line of sight.
        reach = (r - (rho - s)) if closing else (rho + s - r)
        share = self.reach_share
        d = share * reach if reach >= 0.0 else reach / share
        goal = max(r - d if closing else r + d, 0.0)
        if self.side == 0 or entered:  # held for the whole excursion, like an orbit's direction
            self.side = preferred_side(p.rel_pos, p.target_step, p.speed, p.dt, goal)
        if closing and math.hypot(p.target_step[0], p.target_step[1]) >= s:
            # An estimate at least as fast as the vehicle cannot be caught, and chasing it in a
            # straight line keeps a wrong one (a diverged EKF's runaway phantom) consistent with
            # the ranges forever. Circle at the turn limit instead: on a curved path a wrong
            # estimate stops fitting the ranges and the tracker rejects and restarts it.
            h = wrap_angle(p.prev_heading + self.side * min(p.max_turn_rate * p.dt, math.pi))
            j = information_gain(h, p.rel_pos, p.target_step, p.speed, p.dt)
            return HeadingDecision(h, j, "band_close", True)
        return range_constrained_heading(
            p.rel_pos, p.target_step, p.prev_heading, p.speed, p.dt, p.max_turn_rate, goal, closing, self.side
        )


def make_band(config: GuidanceConfig) -> BandStrategy:
    """The `band` strategy for this configuration (a fresh mode state)."""
    return BandStrategy(config)
