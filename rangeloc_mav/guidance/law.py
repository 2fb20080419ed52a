"""The paper's one-step optimal heading (He, Shin, Tsourdos 2019, Algorithm 1), made globally optimal.

Frames (docs/guidance.md, "Signature, frames, units, signs"): paper x = north, paper y = east,
heading gamma = MAVLink yaw (rad, from north, clockwise seen from above). `rel_pos` r_k = observer
minus target; `target_step` = v_t * Ts.

The objective (Eqs. 6, 13, 15) is J(gamma) = sin^2(angle between r_k and r_{k+1}) with
r_{k+1} = rbar + s * u(gamma), rbar = r_k - target_step, s = V * Ts, u = [cos, sin].

dJ/dgamma = 0 factors (Eqs. 17-20) into three families:
  (18) r_k x r_{k+1} = 0      J = 0, minima, never candidates;
  (20a) r_{k+1} . u = 0       the paper's Eqs. 25-26 ("tangent"), needs |rbar| >= s;
  (20b) r_k . r_{k+1} = 0     J = 1, the family the paper drops ("orthogonal"), reachable near the
                              target, needs |r_k . rbar| <= s |r_k|.
With a turn limit the global maximiser lies among the stationary points inside the feasible arc and
the arc's two ends (docs/guidance.md, "What the law does beyond the paper"). We evaluate J on that
set and keep the best, ties broken toward the previous heading (Eq. 33).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

TWO_PI = 2.0 * math.pi
# Two candidates whose J differ by less than this are a tie (Eq. 33): keep the one nearer prev.
_TIE_TOL = 1e-12
# A stationary point this close outside the arc (rounding) still counts as inside.
_ARC_EPS = 1e-12
# Heading offset (rad) used beside a stationary point where r_{k+1} ~ 0: J there is rounding
# noise; 1e-6 keeps |r_{k+1}| ~ 1e-6 V Ts (J to ~1e-10) while losing <= ~5e-7 of the supremum.
_DEGENERATE_STEP = 1e-6

# the tlog codes a family as its index here (RL_CMD `family`): append, never reorder
Family = Literal[
    "tangent", "orthogonal", "arc_end", "previous", "band_close", "band_open", "plan", "orbit", "pso"
]


def wrap_angle(angle: float) -> float:
    """Wrap to (-pi, pi] (every heading difference is wrapped, so the turn limit holds across +-pi)."""
    w = math.pi - (math.pi - angle) % TWO_PI
    # For angle just above pi, (pi - angle) % 2pi rounds up to 2pi and w would be -pi.
    return math.pi if w == -math.pi else w


@dataclass(frozen=True, slots=True)
class HeadingDecision:
    """What the law chose and why, for logs.

    heading: rad in (-pi, pi]; gain: J at that heading; family: which candidate set won;
    turn_limited: the unconstrained optimum was outside the feasible arc.
    """

    heading: float
    gain: float
    family: Family
    turn_limited: bool


def _check_inputs(
    rel_pos: tuple[float, float],
    target_step: tuple[float, float],
    prev_heading: float,
    speed: float,
    dt: float,
    max_turn_rate: float,
) -> None:
    # One combined finite test keeps the fast path cheap; the slow path says which input is bad.
    x, y = rel_pos
    tx, ty = target_step
    if (
        math.isfinite(x + y + tx + ty + prev_heading + speed + dt)
        and (x != 0.0 or y != 0.0)
        and speed > 0.0
        and dt > 0.0
        and max_turn_rate >= 0.0
    ):
        return
    for name, value in (("rel_pos north", x), ("rel_pos east", y), ("target_step north", tx),
                        ("target_step east", ty), ("prev_heading", prev_heading), ("speed", speed),
                        ("dt", dt)):
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")
    if x == 0.0 and y == 0.0:
        raise ValueError("rel_pos is zero: the range to the target must be > 0")
    if speed <= 0.0:
        raise ValueError(f"speed must be > 0, got {speed!r}")
    if dt <= 0.0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    if math.isnan(max_turn_rate) or max_turn_rate < 0.0:
        raise ValueError(f"max_turn_rate must be >= 0 (math.inf for no limit), got {max_turn_rate!r}")


def information_gain(
    heading: float,
    rel_pos: tuple[float, float],
    target_step: tuple[float, float],
    speed: float,
    dt: float,
) -> float:
    """J(heading) = sin^2 of the bearing change over one step (Eq. 15). 0 if r_{k+1} = 0."""
    x, y = rel_pos
    return _gain(x, y, x - target_step[0], y - target_step[1], speed * dt, x * x + y * y, heading)


def _stationary_points(
    x: float, y: float, bx: float, by: float, s: float, rr: float
) -> list[tuple[float, Family]]:
    """The headings where dJ/dh = 0, as (heading, family), for r_k = (x, y), rbar = (bx, by), s = V Ts,
    rr = |r_k|^2. Both families reduce to |a| cos(gamma - phi) = c."""
    stationary: list[tuple[float, Family]] = []
    rho = math.hypot(bx, by)
    if rho >= s:  # (20a) rbar . u = -s; Eqs. 25-26 in the form gamma = phi +- acos(-s/|rbar|)
        phi = math.atan2(by, bx)
        w = math.acos(-s / rho)
        stationary.append((phi + w, "tangent"))
        stationary.append((phi - w, "tangent"))
    rnorm = math.sqrt(rr)
    k = -(x * bx + y * by) / (s * rnorm)  # (20b) r_k . u = -(r_k . rbar) / s
    if -1.0 <= k <= 1.0:
        theta = math.atan2(y, x)
        w = math.acos(k)
        stationary.append((theta + w, "orthogonal"))
        stationary.append((theta - w, "orthogonal"))
    return stationary


def _gain(x: float, y: float, bx: float, by: float, s: float, rr: float, h: float) -> float:
    """Eq. 15 at heading h: J = sin^2 of the angle between r_k = (x, y) and r_{k+1} = rbar + s u(h)
    (Eq. 13), rbar = (bx, by), rr = |r_k|^2; 0 where r_{k+1} = 0. (decide_heading's loops have it
    inlined: they are the law's hot path.)"""
    nx = bx + s * math.cos(h)  # Eq. 13
    ny = by + s * math.sin(h)
    d = rr * (nx * nx + ny * ny)
    if d == 0.0:
        return 0.0
    c = x * ny - nx * y  # Eq. 15
    return c * c / d


def decide_heading(
    rel_pos: tuple[float, float],
    target_step: tuple[float, float],
    prev_heading: float,
    speed: float,
    dt: float,
    max_turn_rate: float,
) -> HeadingDecision:
    """The global maximiser of J over the feasible arc, with the reason it won."""
    _check_inputs(rel_pos, target_step, prev_heading, speed, dt, max_turn_rate)
    x, y = rel_pos
    s = speed * dt
    bx = x - target_step[0]  # rbar = r_k - v_t (Sec. 3.1)
    by = y - target_step[1]
    rr = x * x + y * y
    half_arc = max_turn_rate * dt
    limited = half_arc < math.pi  # gamma_max >= pi: the whole circle, no limit
    prev = wrap_angle(prev_heading)

    stationary = _stationary_points(x, y, bx, by, s, rr)
    rho = math.hypot(bx, by)
    if abs(rho - s) < _DEGENERATE_STEP * s:
        # |rbar| ~ V Ts: a stationary point can put r_{k+1} at (numerically) 0, where J is rounding
        # noise and its supremum is only approached, from either side. Add both sides instead.
        for h, family in list(stationary):
            nx = bx + s * math.cos(h)
            ny = by + s * math.sin(h)
            if nx * nx + ny * ny < (_DEGENERATE_STEP * s) ** 2:
                stationary.append((h - _DEGENERATE_STEP, family))
                stationary.append((h + _DEGENERATE_STEP, family))

    # Candidates: stationary points inside the arc, the arc's ends, and prev itself (J may be flat).
    cands: list[tuple[float, Family]] = []
    best_j_outside_arc = -1.0
    for h, family in stationary:
        if not limited or abs(wrap_angle(h - prev)) <= half_arc + _ARC_EPS:
            cands.append((h, family))
        else:  # the best J the turn limit gave away, for `turn_limited` (_gain, inlined)
            nx = bx + s * math.cos(h)
            ny = by + s * math.sin(h)
            d = rr * (nx * nx + ny * ny)
            if d > 0.0:
                c = x * ny - nx * y
                best_j_outside_arc = max(best_j_outside_arc, c * c / d)
    if limited:
        cands.append((prev - half_arc, "arc_end"))
        cands.append((prev + half_arc, "arc_end"))
    cands.append((prev, "previous"))

    scored = []
    for h, family in cands:  # _gain, inlined
        nx = bx + s * math.cos(h)  # Eq. 13
        ny = by + s * math.sin(h)
        d = rr * (nx * nx + ny * ny)
        if d == 0.0:
            j = 0.0
        else:
            c = x * ny - nx * y  # Eq. 15
            j = c * c / d
        scored.append((j, abs(wrap_angle(h - prev)), h, family))
    # ties against the best J of all, not the best so far: pairwise ties would chain (a, b within
    # the tolerance, b, c within it, a and c not) and lose more than the tolerance
    top = max(sc[0] for sc in scored)
    best_j, _, best_h, best_family = min((sc for sc in scored if sc[0] >= top - _TIE_TOL),
                                         key=lambda sc: sc[1])

    turn_limited = limited and best_j_outside_arc > best_j + 1e-9
    return HeadingDecision(wrap_angle(best_h), best_j, best_family, turn_limited)


def optimal_heading(
    rel_pos: tuple[float, float],
    target_step: tuple[float, float],
    prev_heading: float,
    speed: float,
    dt: float,
    max_turn_rate: float,
) -> float:
    """Heading in (-pi, pi] maximising J within |wrap(h - prev_heading)| <= max_turn_rate * dt.

    rel_pos: (north, east) observer minus target, m. target_step: target velocity * dt, m.
    prev_heading: rad. speed: m/s > 0. dt: s > 0. max_turn_rate: rad/s >= 0, math.inf = no limit.
    Raises ValueError naming the bad input (NaN, inf, zero range, speed/dt <= 0, rate < 0).
    """
    return decide_heading(rel_pos, target_step, prev_heading, speed, dt, max_turn_rate).heading
