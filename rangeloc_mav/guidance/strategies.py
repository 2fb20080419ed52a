"""Heading strategies behind one signature, so the simulator and the service fly any of them.

A strategy maps a GuidanceProblem (the law's inputs, from the estimate) to a HeadingDecision.
`analytic` is the paper's law (Algorithm 1, globally optimal); `pso` the numerical one-step
reference; `orbit` circles the estimate at a fixed radius (in the style of Cao 2015);
`straight` keeps the heading (the unobservable baseline); `band` regulates range (issue 11);
`plan` (the default) flies what separates a ring start's hypotheses, then tracks (guidance/plan.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rangeloc_mav.config import GuidanceConfig, SafetyConfig
from rangeloc_mav.guidance.law import Family, HeadingDecision, decide_heading, information_gain, wrap_angle


@dataclass(frozen=True, slots=True, eq=False)
class Hypotheses:
    """The estimator's hypotheses while the start is still a bank (for `plan`): rel_pos (N, 2) =
    observer - hypothesis (m), velocity (N, 2) m/s, weights (N,) summing to 1, height the observer's
    height above the target (m, 0 in the plane), range_sigma the range noise (m)."""

    rel_pos: np.ndarray
    velocity: np.ndarray
    weights: np.ndarray
    height: float = 0.0
    range_sigma: float = 1.0


@dataclass(frozen=True, slots=True)
class GuidanceProblem:
    """The one-step problem: rel_pos = observer - target estimate (m, NED), target_step = v_t*dt;
    `hypotheses` while the estimator still holds several (None otherwise); `planned_turn_rate` the
    turn rate a planning strategy chose for this step ahead of it (its `plan_ahead`), if any."""

    rel_pos: tuple[float, float]
    target_step: tuple[float, float]
    prev_heading: float
    speed: float
    dt: float
    max_turn_rate: float
    hypotheses: Hypotheses | None = None
    planned_turn_rate: float | None = None


HeadingStrategy = Callable[[GuidanceProblem], HeadingDecision]


def turn_limited(desired: float, prev: float, max_turn_rate: float, dt: float) -> float:
    """The heading nearest `desired` within |wrap(h - prev)| <= max_turn_rate * dt."""
    half = max_turn_rate * dt
    delta = wrap_angle(desired - prev)
    if abs(delta) <= half:
        return wrap_angle(desired)
    return wrap_angle(prev + math.copysign(half, delta))


def _decision(p: GuidanceProblem, heading: float, family: Family, desired: float) -> HeadingDecision:
    j = information_gain(heading, p.rel_pos, p.target_step, p.speed, p.dt)
    limited = abs(wrap_angle(desired - heading)) > 1e-12
    return HeadingDecision(heading, j, family, limited)


def analytic(p: GuidanceProblem) -> HeadingDecision:
    """The paper's law, globally optimal over the feasible arc."""
    return decide_heading(p.rel_pos, p.target_step, p.prev_heading, p.speed, p.dt, p.max_turn_rate)


def straight(p: GuidanceProblem) -> HeadingDecision:
    """Keep flying the previous heading."""
    return _decision(p, wrap_angle(p.prev_heading), "previous", p.prev_heading)


def orbit_course(rel_pos: tuple[float, float], radius: float, side: int = 1) -> float:
    """The course (rad) that circles the point `rel_pos` is taken from at `radius`, clockwise for
    side +1 (anticlockwise -1): the tangent, leaning in when outside the circle and out inside."""
    x, y = rel_pos
    r = math.hypot(x, y)
    if r == 0.0:
        raise ValueError("rel_pos is zero: the range to the target must be > 0")
    bearing = math.atan2(y, x)  # target -> observer
    correction = math.atan((r - radius) / max(radius * 0.5, 1e-6))
    if side > 0:  # this order of operations keeps `orbit`'s figures bit-identical
        return bearing + math.pi / 2 + correction
    return bearing - math.pi / 2 - correction


def make_orbit(radius: float) -> HeadingStrategy:
    """Circle the estimate clockwise at `radius` (on the ground: the target's motion is ignored)."""

    def orbit(p: GuidanceProblem) -> HeadingDecision:
        desired = orbit_course(p.rel_pos, radius)
        heading = turn_limited(desired, p.prev_heading, p.max_turn_rate, p.dt)
        return _decision(p, heading, "orbit", desired)

    return orbit


def make_pso(rng: np.random.Generator) -> HeadingStrategy:
    """The numerical one-step optimum (the paper's check), seeded."""
    from rangeloc_mav.guidance.reference import pso_heading

    def pso(p: GuidanceProblem) -> HeadingDecision:
        h = pso_heading(p.rel_pos, p.target_step, p.prev_heading, p.speed, p.dt, p.max_turn_rate, rng=rng)
        return _decision(p, h, "pso", h)

    return pso


def make_strategy(config: GuidanceConfig, rng: np.random.Generator | None = None,
                  min_standoff: float = SafetyConfig.min_standoff) -> HeadingStrategy:
    """The strategy named in the configuration; `min_standoff` (safety.min_standoff, m, 3-D) is
    the clearance `plan` keeps from every hypothesis it may still be near."""
    if config.strategy == "analytic":
        return analytic
    if config.strategy == "straight":
        return straight
    if config.strategy == "orbit":
        return make_orbit(config.orbit_radius)
    if config.strategy == "pso":
        return make_pso(rng if rng is not None else np.random.default_rng(0))
    if config.strategy == "band":
        from rangeloc_mav.guidance.band import make_band

        return make_band(config)
    if config.strategy == "plan":
        from rangeloc_mav.guidance.plan import make_plan

        return make_plan(config, min_standoff)
    raise ValueError(f"unknown strategy {config.strategy!r}")
