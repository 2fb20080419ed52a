"""Numerical reference solvers of the law's one-step problem: particle swarm and dense grid.

Same arguments as `optimal_heading` and the same objective, J = sin^2 of the bearing change
(Eq. 15), maximised over the feasible arc |wrap(h - prev)| <= max_turn_rate * dt (Eq. 2), or
the whole circle when that half-width is >= pi. They exist for tests, benchmarks and the paper's
comparison (Section 5 checks Algorithm 1 against a PSO), not for flight: they are 100-1000x
slower than the closed form and only approximately optimal.

Both search over the offset d = h - prev in [-half, half] and return wrap(prev + d).
"""

from __future__ import annotations

import math

import numpy as np

from rangeloc_mav.guidance.law import _check_inputs, wrap_angle

# Clerc-Kennedy constriction coefficients, the standard PSO setting (inertia, cognitive, social).
PSO_INERTIA = 0.7298
PSO_COGNITIVE = 1.49618
PSO_SOCIAL = 1.49618
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
# J within this (relative) of the best is a grid tie (Eq. 33's rule): keep the sample nearest prev.
_TIE_TOL = 1e-12
# How many distinct personal bests the PSO polishes with a local climb.
_POLISH_STARTS = 3


class _Problem:
    """The objective over offsets from prev, in numpy (vector) and math (scalar) forms."""

    __slots__ = ("bx", "by", "circle", "hi", "lo", "prev", "rr", "s", "x", "y")

    def __init__(
        self,
        rel_pos: tuple[float, float],
        target_step: tuple[float, float],
        prev_heading: float,
        speed: float,
        dt: float,
        max_turn_rate: float,
    ) -> None:
        _check_inputs(rel_pos, target_step, prev_heading, speed, dt, max_turn_rate)
        self.x, self.y = float(rel_pos[0]), float(rel_pos[1])
        self.bx = self.x - float(target_step[0])  # rbar = r_k - v_t
        self.by = self.y - float(target_step[1])
        self.rr = self.x * self.x + self.y * self.y
        self.s = speed * dt
        self.prev = wrap_angle(prev_heading)
        half = max_turn_rate * dt
        self.circle = half >= math.pi  # the whole circle: no limit
        self.lo, self.hi = (-math.pi, math.pi) if self.circle else (-half, half)

    def gains(self, offsets: np.ndarray) -> np.ndarray:
        h = self.prev + offsets
        nx = self.bx + self.s * np.cos(h)  # Eq. 13
        ny = self.by + self.s * np.sin(h)
        c = self.x * ny - nx * self.y
        d = self.rr * (nx * nx + ny * ny)
        with np.errstate(invalid="ignore", divide="ignore"):
            j = c * c / d  # Eq. 15
        return np.where(d > 0.0, j, 0.0)

    def gain(self, offset: float) -> float:
        h = self.prev + offset
        nx = self.bx + self.s * math.cos(h)
        ny = self.by + self.s * math.sin(h)
        d = self.rr * (nx * nx + ny * ny)
        if d == 0.0:
            return 0.0
        c = self.x * ny - nx * self.y
        return c * c / d

    def golden(self, a: float, b: float, iterations: int) -> tuple[float, float]:
        """Golden-section maximisation on [a, b]; exact only if J is unimodal there."""
        c = b - _GOLDEN * (b - a)
        d = a + _GOLDEN * (b - a)
        jc, jd = self.gain(c), self.gain(d)
        for _ in range(iterations):
            if jc >= jd:
                b, d, jd = d, c, jc
                c = b - _GOLDEN * (b - a)
                jc = self.gain(c)
            else:
                a, c, jc = c, d, jd
                d = a + _GOLDEN * (b - a)
                jd = self.gain(d)
        return (c, jc) if jc >= jd else (d, jd)

    def refine(self, offset: float, j: float, width: float, iterations: int = 48) -> tuple[float, float]:
        """Local polish of a grid's best: golden section on [offset +- width] within the arc."""
        if width <= 0.0:
            return offset, j
        a = offset - width
        b = offset + width
        if not self.circle:  # on the full circle the bracket may cross +-pi: J is periodic
            a, b = max(a, self.lo), min(b, self.hi)
        o, jo = self.golden(a, b, iterations)
        return (o, jo) if jo > j else (offset, j)

    def climb(self, offset: float, j: float, step: float, min_step: float = 1e-13) -> tuple[float, float]:
        """1-D pattern search from (offset, j): try +-step, move and grow on success, halve on failure.

        Ends at a local maximum (or an arc end) to ~min_step rad; never returns a worse J. Unlike a
        fixed golden bracket it follows the slope as far as it goes, so a swarm that stopped short
        of its basin's top (or of an arc end) still gets there.
        """
        for _ in range(400):  # bound: ~45 halvings plus moves are enough for any start
            if step <= min_step:
                break
            moved = False
            for cand in (offset + step, offset - step):
                if not self.circle:
                    cand = min(max(cand, self.lo), self.hi)
                jc = self.gain(cand)
                if jc > j:
                    offset, j, moved = cand, jc, True
                    break
            step = min(step * 2.0, self.hi - self.lo) if moved else step * 0.5
        return offset, j


def _wrap_array(a: np.ndarray) -> np.ndarray:
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def pso_heading(
    rel_pos: tuple[float, float],
    target_step: tuple[float, float],
    prev_heading: float,
    speed: float,
    dt: float,
    max_turn_rate: float,
    *,
    rng: np.random.Generator,
    particles: int = 30,
    iterations: int = 60,
) -> float:
    """Particle-swarm maximiser of J over the feasible arc (the paper's numerical check).

    PSO with constriction coefficients and an lbest ring topology, vectorised over particles.
    On the limited arc the particles are clipped to it; on the full circle positions and
    differences are wrapped. The swarm's result is then polished: a 1-D pattern-search climb from
    the best personal bests in three distinct places, so a swarm that found the right basin
    reaches its top to ~1e-12 in J. Returns a float in
    (-pi, pi]. Raises the law's ValueErrors.
    """
    p = _Problem(rel_pos, target_step, prev_heading, speed, dt, max_turn_rate)
    if particles < 1 or iterations < 0:
        raise ValueError(f"need particles >= 1 and iterations >= 0, got {particles}, {iterations}")
    width = p.hi - p.lo
    if width == 0.0:  # max_turn_rate = 0: the arc is one point
        return p.prev
    x = rng.uniform(p.lo, p.hi, particles)
    v = rng.uniform(-0.1 * width, 0.1 * width, particles)
    vmax = 0.5 * width
    pbest = x.copy()
    pbest_j = p.gains(x)
    # lbest ring topology (each particle follows the best of itself and its two index neighbours):
    # on this multimodal J it falls into the wrong basin about 4x less often than gbest.
    idx = np.arange(particles)
    left, right = np.roll(idx, 1), np.roll(idx, -1)
    for _ in range(iterations):
        nb = np.stack((pbest_j[left], pbest_j, pbest_j[right]))
        lbest = pbest[np.choose(np.argmax(nb, axis=0), (left, idx, right))]
        r1 = rng.random(particles)
        r2 = rng.random(particles)
        to_p = pbest - x
        to_l = lbest - x
        if p.circle:  # the shortest way round, not across the +-pi seam
            to_p = _wrap_array(to_p)
            to_l = _wrap_array(to_l)
        v = PSO_INERTIA * v + PSO_COGNITIVE * r1 * to_p + PSO_SOCIAL * r2 * to_l
        np.clip(v, -vmax, vmax, out=v)
        x = _wrap_array(x + v) if p.circle else np.clip(x + v, p.lo, p.hi)
        j = p.gains(x)
        better = j > pbest_j
        pbest[better] = x[better]
        pbest_j[better] = j[better]
    g = int(np.argmax(pbest_j))
    gbest, gbest_j = float(pbest[g]), float(pbest_j[g])
    # Polish: climb from the best personal bests in distinct places (the swarm may have collapsed
    # onto one basin while a particle's memory holds a better one), keep the best.
    best_o, best_j = gbest, gbest_j
    chosen: list[float] = []
    for i in np.argsort(-pbest_j):
        o = float(pbest[i])
        if any(abs(o - c) < 1e-2 * width for c in chosen):
            continue
        chosen.append(o)
        o, jo = p.climb(o, float(pbest_j[i]), 1e-3 * width)
        if jo > best_j:
            best_o, best_j = o, jo
        if len(chosen) == _POLISH_STARTS:
            break
    return wrap_angle(p.prev + best_o)


def brute_force_heading(
    rel_pos: tuple[float, float],
    target_step: tuple[float, float],
    prev_heading: float,
    speed: float,
    dt: float,
    max_turn_rate: float,
    *,
    samples: int = 100_001,
) -> float:
    """Dense-grid maximiser of J over the feasible arc (ends included), then a golden-section polish.

    Grid ties (within 1e-12 of the best J, relative) go to the sample nearest prev, as in the law
    (Eq. 33); the polish searches between the winner's two grid neighbours and is kept only if it
    improves J. Returns a
    float in (-pi, pi]. Raises the law's ValueErrors.
    """
    p = _Problem(rel_pos, target_step, prev_heading, speed, dt, max_turn_rate)
    if samples < 2:
        raise ValueError(f"need samples >= 2, got {samples}")
    if p.hi - p.lo == 0.0:
        return p.prev
    offsets = np.linspace(p.lo, p.hi, samples)
    j = p.gains(offsets)
    jmax = float(j.max())
    # Relative tolerance: at long range J ~ (V Ts / r)^2 is tiny and an absolute 1e-12 would call
    # the whole flat top a tie and drift the answer toward prev.
    near = np.flatnonzero(j >= jmax - _TIE_TOL * max(jmax, 1e-300))
    i = int(near[np.argmin(np.abs(offsets[near]))])
    step = (p.hi - p.lo) / (samples - 1)
    o, _ = p.refine(float(offsets[i]), float(j[i]), step)
    return wrap_angle(p.prev + o)
