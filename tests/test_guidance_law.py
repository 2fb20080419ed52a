"""The law (rangeloc_mav.guidance.law) against an independent dense search, and against the paper.

The oracle below shares no code with the law or with reference.py: J is computed from bearings
(atan2, Eq. 5's sin^2(eta_{k+1} - eta_k)) rather than the law's cross product (Eq. 15), the arc is
sampled densely, and the grid's best local maxima are polished by golden section, so the oracle's
J is accurate to ~1e-12. A peak narrower than the grid spacing can only make the oracle report
less than the true maximum, i.e. make the test weaker, never fail a correct law.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rangeloc_mav.guidance import HeadingDecision, decide_heading, information_gain, optimal_heading
from rangeloc_mav.guidance.law import wrap_angle

PI = math.pi
GRID = 4097
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


# ---------------------------------------------------------------- independent oracle
def _j_bearing(h: np.ndarray | float, rel, tstep, s: float) -> np.ndarray:
    """J = sin^2(eta_{k+1} - eta_k), Eqs. 5-6, from bearings; 0 where r_{k+1} = 0."""
    x, y = rel
    nx = x - tstep[0] + s * np.cos(h)
    ny = y - tstep[1] + s * np.sin(h)
    j = np.sin(np.arctan2(ny, nx) - math.atan2(y, x)) ** 2
    return np.where((nx != 0.0) | (ny != 0.0), j, 0.0)


def _golden_max(f, a: float, b: float, iterations: int = 60) -> float:
    c, d = b - GOLDEN * (b - a), a + GOLDEN * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(iterations):
        if fc >= fd:
            b, d, fd = d, c, fc
            c = b - GOLDEN * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + GOLDEN * (b - a)
            fd = f(d)
    return max(fc, fd)


def dense_max_j(rel, tstep, prev: float, speed: float, dt: float, rate: float, peaks: int = 3) -> float:
    """Best J over the feasible arc: GRID samples (ends included), top local maxima polished."""
    s = speed * dt
    half = rate * dt
    circle = half >= PI
    if not circle and half == 0.0:
        return float(_j_bearing(prev, rel, tstep, s))
    lo, hi = (-PI, PI) if circle else (-half, half)
    off = np.linspace(lo, hi, GRID)
    j = _j_bearing(prev + off, rel, tstep, s)
    left = np.roll(j, 1)
    right = np.roll(j, -1)
    if not circle:  # the arc's ends have one neighbour each
        left[0] = -1.0
        right[-1] = -1.0
    cand = np.flatnonzero((j >= left) & (j >= right))
    best = float(j.max())
    step = (hi - lo) / (GRID - 1)

    def f(o: float) -> float:
        return float(_j_bearing(prev + o, rel, tstep, s))

    for i in cand[np.argsort(-j[cand])][:peaks]:
        a, b = off[i] - step, off[i] + step
        if not circle:
            a, b = max(a, lo), min(b, hi)
        best = max(best, _golden_max(f, a, b))
    return best


# ---------------------------------------------------------------- geometry strategies
def _polar(r: float, a: float) -> tuple[float, float]:
    return (r * math.cos(a), r * math.sin(a))


ranges = st.floats(-1.0, 3.0).map(lambda e: 10.0**e)  # 0.1 m .. 1 km, log-uniform
angles = st.floats(-PI, PI)
speeds = st.floats(0.2, 30.0)
dts = st.floats(0.01, 1.0)
step_ratios = st.one_of(st.just(0.0), st.floats(0.0, 4.0))  # target step / observer step
near_pi = st.one_of(
    st.sampled_from([PI, -PI, math.nextafter(PI, 0.0), math.nextafter(-PI, 0.0), PI - 1e-9, -PI + 1e-9,
                     math.nextafter(PI, 4.0), 3.0 * PI, -3.0 * PI]),
    st.floats(PI - 1e-3, PI),
    st.floats(-PI, -PI + 1e-3),
)
prev_headings = st.one_of(near_pi, st.floats(-PI, PI), st.floats(-10.0, 10.0))


def log_uniform(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(math.log10(lo), math.log10(hi)).map(lambda e: 10.0**e)


@st.composite
def geometries(draw, rates, free_range: bool = False):
    """One guidance problem. The range is drawn relative to the observer's step s = V Ts, from 0.03 s
    to 30,000 s (log-uniform; offset so that hypothesis's favourite exponent 0 does not pile examples
    on |r| = V Ts exactly, a measure-zero case of its own below, test_degenerate_next_range_zero).
    free_range: 0.1 m .. 1 km whatever the step (r/s up to 5e5: J down to 1e-12, where no test can
    tell one heading from another; checked, not counted as coverage)."""
    speed, dt = draw(speeds), draw(dts)
    s = speed * dt
    r = draw(ranges) if free_range else s * 10.0 ** (draw(st.floats(-1.5, 4.5)) + 0.0123)
    step = draw(step_ratios) * s
    return (
        _polar(r, draw(angles)),
        _polar(step, draw(angles)),
        draw(prev_headings),
        speed,
        dt,
        draw(rates),
    )


# The J loss the law is held to: relative, 1e-9 of the best J, never finer than 1e-12 in absolute
# terms (1e-9 x 1e-3), which is the law's own tie tolerance (law._TIE_TOL: candidates closer than that
# are a tie, and the one nearer prev wins). An absolute 1e-9 would pass any heading wherever the best J
# is itself below 1e-9.
REL_LOSS = 1e-9
J_FLOOR = 1e-3


def tolerance(j_best: float) -> float:
    return REL_LOSS * max(j_best, J_FLOOR)


def _arc(g) -> tuple[float, float]:
    half = g[5] * g[4]
    return (-PI, PI) if half >= PI else (-half, half)


def _check_against_oracle(g) -> tuple[float, float]:
    """The law on one geometry against the dense oracle; (best J, worst J on the arc)."""
    rel, tstep, prev, speed, dt, rate = g
    h = optimal_heading(rel, tstep, prev, speed, dt, rate)
    assert type(h) is float
    assert -PI < h <= PI
    half = rate * dt
    if half < PI:  # independent wrap: math.remainder gives the difference in [-pi, pi]
        assert abs(math.remainder(h - prev, 2.0 * PI)) <= half + 1e-12
    j_law = float(_j_bearing(h, rel, tstep, speed * dt))
    j_ref = dense_max_j(rel, tstep, prev, speed, dt, rate)
    assert j_ref - j_law <= tolerance(j_ref), (j_ref, j_law, (j_ref - j_law) / max(j_ref, J_FLOOR))
    lo, hi = _arc(g)
    j_worst = float(_j_bearing(prev + np.linspace(lo, hi, GRID), rel, tstep, speed * dt).min())
    return j_ref, j_worst


# ---------------------------------------------------------------- mutants the property test must reject
def worst_heading(g) -> float:
    """Mutant: the heading of least J on the arc (the law's comparison turned round)."""
    rel, tstep, prev, speed, dt, _rate = g
    lo, hi = _arc(g)
    off = np.linspace(lo, hi, GRID)
    return float(prev + off[int(np.argmin(_j_bearing(prev + off, rel, tstep, speed * dt)))])


def coarse_heading(g, ends: bool = False) -> float:
    """Mutant: the best of 9 headings spread over the arc (cell centres; ends=True: np.linspace over the
    arc, ends included, which is right wherever the optimum is an arc end, i.e. on turn-limited steps)."""
    rel, tstep, prev, speed, dt, _rate = g
    lo, hi = _arc(g)
    off = np.linspace(lo, hi, 9) if ends else lo + (np.arange(9) + 0.5) * (hi - lo) / 9
    return float(prev + off[int(np.argmax(_j_bearing(prev + off, rel, tstep, speed * dt)))])


LOCAL = 1e-3  # rad: the neighbourhood in which a tie's heading must be a local maximum of J


def local_rise(g, heading: float) -> float:
    """How much J rises within LOCAL rad (at most 1 % of the arc) of `heading` on the arc (dense
    samples, the best polished): ~0 at a local maximum of J."""
    rel, tstep, prev, speed, dt, _rate = g
    s = speed * dt
    lo, hi = _arc(g)
    w = min(LOCAL, (hi - lo) / 100.0)
    o = math.remainder(heading - prev, 2.0 * PI)
    a, b = o - w, o + w
    if g[5] * g[4] < PI:
        a, b = max(a, lo), min(b, hi)
    off = np.linspace(a, b, 65)
    j = _j_bearing(prev + off, rel, tstep, s)
    i = int(np.argmax(j))
    best = max(float(j[i]), _golden_max(lambda x: float(_j_bearing(prev + x, rel, tstep, s)),
                                        off[max(i - 1, 0)], off[min(i + 1, len(off) - 1)]))
    return best - float(_j_bearing(heading, rel, tstep, s))


def fails(g, j_best: float, heading: float) -> bool:
    """The rule the law is held to on the counted geometries, and the mutants on the same ones. A J
    loss within 1e-9 of the best J (relative) passes. Below J = 1e-3 a loss up to tolerance() = 1e-12
    (absolute, the law's tie tolerance) passes only where it can be a tie in the law's sense, a choice
    between the law's candidates: prev itself, an arc end, or a local maximum of J inside the arc.
    A heading merely on the flat shoulder of a far peak, 5e-4 rad off it, also loses less than 1e-12
    (J ~ 1e-7): the absolute floor alone passed a 9-point search wherever one of its points fell that
    close, which hypothesis's aligned angles (0, +-pi for both the line of sight and prev) made happen
    on 4 % of the geometries."""
    j = float(_j_bearing(heading, g[0], g[1], g[3] * g[4]))
    loss = j_best - j
    if loss <= REL_LOSS * j_best:
        return False
    if loss > tolerance(j_best):
        return True
    off = abs(math.remainder(heading - g[2], 2.0 * PI))
    half = g[5] * g[4]
    if off <= 1e-12 or (half < PI and off >= half - 1e-12):
        return False
    return local_rise(g, heading) > REL_LOSS * j


def optimum_at_an_arc_end(g, j_best: float) -> bool:
    """An arc end is an optimum by the rule above (fails() passes it): the turn limit binds, or the
    optimum lies within the tolerance of an arc end (a flat peak J = 1 a few microradians inside it).
    A search whose points include the arc's ends then holds an optimum by construction: such a
    geometry cannot tell it from the law. Judged by the oracle and the rule, not by decide_heading's
    turn_limited (which compares J with an absolute 1e-9 and so calls an arc-end optimum with J below
    ~1e-9 interior)."""
    if g[5] * g[4] >= PI:
        return False
    lo, hi = _arc(g)
    return not fails(g, j_best, g[2] + lo) or not fails(g, j_best, g[2] + hi)


def run_regime(rates, examples: int, free_range: bool = False) -> list[tuple[tuple, float, float]]:
    """The law against the oracle on `examples` hypothesis geometries (deterministic; a failing one is
    shrunk and reported as usual); returns (geometry, best J, worst J) of each."""
    seen: list[tuple[tuple, float, float]] = []

    @settings(max_examples=examples, deadline=None, derandomize=True, database=None)
    @given(geometries(rates, free_range))
    def one(g) -> None:
        seen.append((g, *_check_against_oracle(g)))

    one()
    return seen


def counted(seen) -> list[tuple[tuple, float, float]]:
    """The examples that count as coverage: some heading on the arc loses more than 1,000 times the
    tolerance, so a law that is wrong by a thousandth of the arc's J range is caught there. A zero turn
    rate (one candidate), a sliver of arc, or J below the tie floor everywhere can tell no law from
    another: such examples are checked but not counted."""
    return [(g, jb, jw) for g, jb, jw in seen if jb - jw > 1e3 * tolerance(jb)]


# 10,000 counted geometries in all (at least 3,334 per turn-rate regime, each regime on its own). On
# the counted geometries the law passes fails()' rule everywhere, and the three mutants must fail it on
# at least 99 %: the worst heading and the 9-point search (cell centres) on all of them, the 9-point
# search with the arc's ends on all but those where an arc end is an optimum (counted, printed).
REGIMES = {
    "small": (log_uniform(1e-3, 0.5), 4_300),  # half-arc from 1e-5 rad: the turn limit binds
    "large": (log_uniform(0.5, 40.0), 3_500),
    "unlimited": (st.just(math.inf), 3_400),
}
PER_REGIME = 3_334
MUTANT_FAILS = 0.99


def mutant_failure_rates(cov) -> tuple[float, float, float, int]:
    """(worst, coarse, coarse with ends) failure fractions on the counted geometries, and how many
    geometries were left out of the last one's denominator (an arc end is the exact optimum)."""
    worst = sum(fails(g, jb, worst_heading(g)) for g, jb, _ in cov) / len(cov)
    coarse = sum(fails(g, jb, coarse_heading(g)) for g, jb, _ in cov) / len(cov)
    open_arc = [(g, jb) for g, jb, _ in cov if not optimum_at_an_arc_end(g, jb)]
    ends = sum(fails(g, jb, coarse_heading(g, ends=True)) for g, jb in open_arc) / max(len(open_arc), 1)
    return worst, coarse, ends, len(cov) - len(open_arc)


@pytest.mark.parametrize("regime", list(REGIMES))
def test_law_matches_dense_search_and_mutants_do_not(regime: str) -> None:
    rates, examples = REGIMES[regime]
    seen = run_regime(rates, examples)
    cov = counted(seen)
    law_misses = [(g, jb) for g, jb, _ in cov if fails(g, jb, optimal_heading(*g))]
    worst, coarse, ends, at_end = mutant_failure_rates(cov)
    print(f"{regime}: {len(seen)} geometries, {len(cov)} counted, the law fails on {len(law_misses)}; "
          f"the worst-heading mutant fails {worst:.2%}, the 9-point search {coarse:.2%}, with the arc "
          f"ends {ends:.2%} of the {len(cov) - at_end} where no arc end is an optimum ({at_end} left "
          f"out: there its points hold one)")
    assert len(cov) >= PER_REGIME, (len(seen), len(cov))
    assert law_misses == [], law_misses[:5]
    assert worst >= MUTANT_FAILS and coarse >= MUTANT_FAILS, (worst, coarse)
    # With the turn limit binding on nearly every small-rate geometry, the ends-included search is judged
    # there on a few dozen (32-67, depending on the examples), where one coincidence is 1.5-3 %: at most
    # 1 %, or one geometry.
    n_open = len(cov) - at_end
    assert (1.0 - ends) * n_open <= max((1.0 - MUTANT_FAILS) * n_open, 1.0) + 1e-9, (ends, n_open)
    if regime == "unlimited":
        assert at_end == 0  # no arc, no ends: nothing left out


def test_the_tie_rule_rejects_a_heading_on_a_far_peaks_shoulder() -> None:
    """2,000 steps out, prev along the line of sight: the 9-point search's point at 90 deg lies 5e-4 rad
    off the tangent optimum and loses 6e-14 of J = 2.5e-7 (2.5e-7 relative), within the absolute
    1e-12 floor. The old rule passed it; fails() rejects it (not a local maximum, not prev, not an arc
    end); the law still passes."""
    g = ((2000.0, 0.0), (0.0, 0.0), 0.0, 1.0, 1.0, math.inf)
    j_best, _ = _check_against_oracle(g)
    h = coarse_heading(g, ends=True)
    loss = j_best - float(_j_bearing(h, g[0], g[1], 1.0))
    assert REL_LOSS * j_best < loss <= tolerance(j_best)
    assert fails(g, j_best, h)
    assert not fails(g, j_best, optimal_heading(*g))


def test_chained_ties_keep_the_loss_within_the_tie_tolerance() -> None:
    """Found by the property test, [large], in an invocation whose loaded modules gave hypothesis other
    constants to draw from (pytest tests/test_guidance_law.py tests/test_security.py): a stationary
    target 103 m south, the heading 1 mrad off straight at it, 0.01 rad of turn. The arc's ends have
    J = 7.7e-13 and 1.14e-12, prev 8.8e-15. Each neighbouring pair lies within the law's 1e-12 tie
    tolerance, the best and prev do not; the law compares each candidate with the best so far, so the
    lower end ties with the upper one, prev then ties with the lower end and wins (nearest prev), and
    the law lost 1.13e-12 of J, more than its tie tolerance (README: "absolute 1e-12, the law's tie
    tolerance, below J = 1e-3"). The law now ties against the best J of all candidates."""
    g = ((102.87266719536797, 0.0), (0.0, 0.0), -3.140625, 1.0, 0.01, 1.0)
    _check_against_oracle(g)


def test_only_an_arc_end_optimum_is_left_out_of_the_ends_mutants_denominator() -> None:
    """The exclusion is the turn limit binding, nothing wider: an interior optimum is kept (and the
    ends-included search fails there), an arc-end one is left out, including one with J ~ 1e-8, which
    decide_heading's absolute 1e-9 calls not turn-limited."""
    free = ((300.0, -400.0), (0.5, 0.3), -1.5, 20.0, 0.1, 20.0)  # half-arc 2 rad, optimum -2.50
    j_free, _ = _check_against_oracle(free)
    assert not optimum_at_an_arc_end(free, j_free) and fails(free, j_free, coarse_heading(free, ends=True))
    away = wrap_angle(decide_heading(*free[:5], math.inf).heading + PI / 2)
    lim = ((300.0, -400.0), (0.5, 0.3), away, 20.0, 0.1, 0.1)
    j_lim, _ = _check_against_oracle(lim)
    assert optimum_at_an_arc_end(lim, j_lim) and not fails(lim, j_lim, coarse_heading(lim, ends=True))
    tiny = ((-7080.330867854701, -5460.442850139506), (0.9289989191564351, 0.0), -2.985453562843845,
            0.5599006986712509, 0.738848660878434, 1.0)  # found by the property test: J = 1.1e-8
    j_tiny, _ = _check_against_oracle(tiny)
    assert j_tiny < 1e-7 and optimum_at_an_arc_end(tiny, j_tiny) and not decide_heading(*tiny).turn_limited


@settings(max_examples=1_000, deadline=None, derandomize=True)
@given(geometries(st.just(0.0)))
def test_zero_turn_rate_keeps_heading(g) -> None:
    """One candidate: checked, not counted as coverage."""
    _check_against_oracle(g)
    assert optimal_heading(*g) == wrap_angle(g[2])


def test_far_geometries_hold_the_bound() -> None:
    """Ranges 0.1 m .. 1 km whatever the step (the distribution before the relative one), where J can be
    1e-12 and below: the bound holds; not counted as coverage."""
    for rates in (log_uniform(1e-6, 0.5), st.just(math.inf)):
        assert len(run_regime(rates, 300, free_range=True)) == 300


def test_the_mutants_fail_where_the_old_absolute_check_let_them_pass() -> None:
    """A geometry with J below 2e-10 everywhere (3 km away, 0.1 m steps): the old absolute 1e-9 check
    passed the worst heading here; the relative one rejects it, and the law still passes."""
    g = ((3000.0, 0.0), (0.0, 0.0), 0.3, 1.0, 0.1, 1.0)
    j_best, _ = _check_against_oracle(g)
    assert j_best < 1e-9
    assert fails(g, j_best, worst_heading(g)) and fails(g, j_best, coarse_heading(g))
    assert not fails(g, j_best, optimal_heading(*g))


def test_oracle_catches_a_wrong_heading() -> None:
    """The oracle must be able to fail: a heading 0.3 rad off the optimum loses J it detects."""
    g = ((30.0, -40.0), (0.4, 0.2), 0.1, 10.0, 0.1, math.inf)
    h = optimal_heading(*g)
    assert dense_max_j(*g) - float(_j_bearing(h + 0.3, g[0], g[1], 1.0)) > 1e-6


# ---------------------------------------------------------------- the paper's equations
def paper_eqs_25_26(rel, tstep, s: float) -> tuple[float, float]:
    """Eqs. 25-26 as printed: a = y - v_ty, b = x - v_tx, sin(theta) = b/sqrt, cos(theta) = a/sqrt."""
    a = rel[1] - tstep[1]
    b = rel[0] - tstep[0]
    theta = math.atan2(b / math.hypot(a, b), a / math.hypot(a, b))
    base = math.asin(-s / math.hypot(a, b))
    return base - theta, PI - base - theta


far_cases = [
    ((300.0, -400.0), (0.5, 0.3), 2.0),
    ((-50.0, 20.0), (0.0, 0.0), 1.5),
    ((12.0, 35.0), (-0.6, 0.1), 2.0),
    ((-800.0, -900.0), (3.0, -4.0), 2.5),
    ((0.0, 60.0), (0.5, 0.0), 0.5),
]


@pytest.mark.parametrize(("rel", "tstep", "s"), far_cases)
def test_far_unconstrained_heading_is_eq_25_or_26(rel, tstep, s) -> None:
    g1, g2 = paper_eqs_25_26(rel, tstep, s)
    j1, j2 = information_gain(g1, rel, tstep, s, 1.0), information_gain(g2, rel, tstep, s, 1.0)
    for prev in (0.0, 2.0, -3.0):
        d = decide_heading(rel, tstep, prev, s, 1.0, math.inf)
        if abs(j1 - j2) > 1e-12:  # a unique winner: Theorem 1
            expected = g1 if j1 > j2 else g2
            assert abs(wrap_angle(d.heading - expected)) < 1e-9
        else:  # equal J (stationary target, Remark 1): one of the two, the nearer to prev (Eq. 33)
            near = min((g1, g2), key=lambda g, p=prev: abs(wrap_angle(g - p)))
            assert abs(wrap_angle(d.heading - near)) < 1e-9
        assert d.family == "tangent"
        assert not d.turn_limited


@pytest.mark.parametrize(("rel", "tstep", "s"), far_cases)
def test_corollary_1_next_range(rel, tstep, s) -> None:
    """Eq. 27: |r_{k+1}| = sqrt(|rbar|^2 - (V Ts)^2) at the unconstrained optimum."""
    h = optimal_heading(rel, tstep, 0.3, s, 1.0, math.inf)
    bx, by = rel[0] - tstep[0], rel[1] - tstep[1]
    r1 = math.hypot(bx + s * math.cos(h), by + s * math.sin(h))
    assert r1 == pytest.approx(math.sqrt(bx * bx + by * by - s * s), rel=1e-12)


def test_dropped_family_beats_eqs_25_26_near_target() -> None:
    """Near the target the r_k . r_{k+1} = 0 family reaches J = 1; Eqs. 25-26 give 0.75 here."""
    rel, tstep, s = (1.0, 0.0), (1.0, -1.0), 0.5  # rbar = (0, 1), |rbar| = 2 s: Eqs. 25-26 exist
    g1, g2 = paper_eqs_25_26(rel, tstep, s)
    j_paper = max(information_gain(g, rel, tstep, s, 1.0) for g in (g1, g2))
    assert j_paper == pytest.approx(0.75, abs=1e-12)
    d = decide_heading(rel, tstep, 0.0, s, 1.0, math.inf)
    assert d.gain == pytest.approx(1.0, abs=1e-12)
    assert d.family == "orthogonal"
    assert dense_max_j(rel, tstep, 0.0, s, 1.0, math.inf) <= d.gain + 1e-12


def test_arcsin_out_of_range_still_optimal() -> None:
    """|rbar| < V Ts: Eqs. 25-26 have no real solution (docs/guidance.md, "No real arcsin"); the law
    still answers."""
    rel, tstep, s = (0.5, 0.2), (0.1, 0.0), 2.0
    with pytest.raises(ValueError):
        paper_eqs_25_26(rel, tstep, s)  # math domain error
    d = decide_heading(rel, tstep, 1.0, s, 1.0, math.inf)
    assert dense_max_j(rel, tstep, 1.0, s, 1.0, math.inf) - d.gain <= 1e-9


@pytest.mark.parametrize(
    "g",
    [
        # found by hypothesis: |r| = V Ts exactly, stationary target; the law returned J = 0.95
        ((0.5403023058681398, 0.8414709848078965), (0.0, 0.0), PI, 2.0, 0.5, math.inf),
        ((4.0, 6.0), (1.0, 2.0), 0.3, 50.0, 0.1, math.inf),  # rbar = (3, 4), |rbar| = V Ts = 5
        ((4.0, 6.0), (1.0, 2.0), 2.0, 50.0, 0.1, 2.0),
    ],
)
def test_degenerate_next_range_zero(g) -> None:
    """|rbar| = V Ts: a stationary point puts r_{k+1} at 0, J's supremum is only approached there."""
    d = decide_heading(*g)
    assert dense_max_j(*g) - d.gain <= 1e-9
    assert d.gain == pytest.approx(float(_j_bearing(d.heading, g[0], g[1], g[3] * g[4])), abs=1e-9)


# ---------------------------------------------------------------- wrapping, ties, decision
def _rotated(rel, tstep, a: float):
    c, s = math.cos(a), math.sin(a)
    return (c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]), (c * tstep[0] - s * tstep[1],
                                                               s * tstep[0] + c * tstep[1])


def test_turn_limit_wraps_across_pi() -> None:
    """Optimum at -pi + 0.02, prev at pi - 0.05: 0.07 rad apart wrapped, 2 pi - 0.07 raw."""
    rel0, tstep0, s = (300.0, -400.0), (0.5, 0.3), 2.0
    h0 = optimal_heading(rel0, tstep0, 0.0, s, 1.0, math.inf)
    target = -PI + 0.02
    rel, tstep = _rotated(rel0, tstep0, target - h0)
    prev, rate, dt = PI - 0.05, 1.0, 0.1  # half-arc 0.1 rad
    free = optimal_heading(rel, tstep, prev, s / dt, dt, math.inf)
    assert abs(free - target) < 1e-9
    assert abs(free - prev) > rate * dt  # a raw difference would call the optimum infeasible
    d = decide_heading(rel, tstep, prev, s / dt, dt, rate)
    assert abs(d.heading - target) < 1e-9
    assert not d.turn_limited


def test_arc_end_just_past_pi_is_returned_as_pi() -> None:
    """Regression: wrap_angle(pi + 1 ulp) was -pi; here the winning arc end is pi + 1 ulp."""
    assert wrap_angle(math.nextafter(PI, 4.0)) == PI
    assert wrap_angle(-PI) == PI
    rel, tstep = (-16.800175304379195, 37.222846696579595), (4.2233382556455314, 1.5778800703120779)
    d = decide_heading(rel, tstep, 3.1115926535897938, 99.74327408039022, 0.1, 0.3)
    assert d.family == "arc_end"
    assert d.heading == PI


def test_ties_go_toward_previous_heading() -> None:
    """Stationary target ahead and slightly right: the two tangent headings have equal J (Remark 1)."""
    for beta in (0.0, 1e-3, -1e-3, 0.2):
        rel = (-100.0 * math.cos(beta), -100.0 * math.sin(beta))  # target at bearing beta from north
        g1, g2 = paper_eqs_25_26(rel, (0.0, 0.0), 2.0)
        j1 = information_gain(g1, rel, (0.0, 0.0), 2.0, 1.0)
        j2 = information_gain(g2, rel, (0.0, 0.0), 2.0, 1.0)
        assert j1 == pytest.approx(j2, abs=1e-15)
        h = optimal_heading(rel, (0.0, 0.0), 0.0, 2.0, 1.0, math.inf)
        o1, o2 = abs(wrap_angle(g1)), abs(wrap_angle(g2))
        if beta == 0.0:  # exactly symmetric about prev: either, deterministically
            assert min(abs(wrap_angle(h - g1)), abs(wrap_angle(h - g2))) < 1e-9
            assert h == optimal_heading(rel, (0.0, 0.0), 0.0, 2.0, 1.0, math.inf)
        else:
            nearer = g1 if o1 < o2 else g2
            assert abs(wrap_angle(h - nearer)) < 1e-9


def test_decision_fields() -> None:
    rel, tstep = (300.0, -400.0), (0.5, 0.3)
    free = decide_heading(rel, tstep, 0.0, 20.0, 0.1, math.inf)
    assert isinstance(free, HeadingDecision)
    assert free.gain == information_gain(free.heading, rel, tstep, 20.0, 0.1)
    assert (free.family, free.turn_limited) == ("tangent", False)
    # Prev pointing away from both tangent headings, 0.01 rad of turn: the limit binds.
    away = wrap_angle(free.heading + PI / 2)
    lim = decide_heading(rel, tstep, away, 20.0, 0.1, 0.1)
    assert (lim.family, lim.turn_limited) == ("arc_end", True)
    assert abs(abs(wrap_angle(lim.heading - away)) - 0.01) < 1e-12
    assert lim.gain < free.gain
    near = decide_heading((1.0, 0.0), (1.0, -1.0), 0.0, 5.0, 0.1, math.inf)
    assert (near.family, near.turn_limited) == ("orthogonal", False)
    zero = decide_heading(rel, tstep, 0.5, 20.0, 0.1, 0.0)
    assert zero.heading == 0.5 and zero.family in ("arc_end", "previous") and zero.turn_limited


# ---------------------------------------------------------------- invalid input
GOOD = ((30.0, 40.0), (0.5, 0.3), 0.2, 20.0, 0.1, 1.0)
BAD = [
    (0, 0, math.nan, "rel_pos north must be finite"),
    (0, 1, math.inf, "rel_pos east must be finite"),
    (1, 0, -math.inf, "target_step north must be finite"),
    (1, 1, math.nan, "target_step east must be finite"),
    (2, None, math.nan, "prev_heading must be finite"),
    (2, None, math.inf, "prev_heading must be finite"),
    (3, None, math.inf, "speed must be finite"),
    (3, None, math.nan, "speed must be finite"),
    (4, None, math.inf, "dt must be finite"),
    (4, None, math.nan, "dt must be finite"),
    (0, None, (0.0, 0.0), "rel_pos is zero"),
    (3, None, 0.0, "speed must be > 0"),
    (3, None, -1.0, "speed must be > 0"),
    (4, None, 0.0, "dt must be > 0"),
    (4, None, -0.1, "dt must be > 0"),
    (5, None, -0.1, "max_turn_rate must be >= 0"),
    (5, None, -math.inf, "max_turn_rate must be >= 0"),
    (5, None, math.nan, "max_turn_rate must be >= 0"),
]


def bad_args(arg: int, comp: int | None, value) -> list:
    args = list(GOOD)
    if comp is None:
        args[arg] = value
    else:
        vec = list(args[arg])
        vec[comp] = value
        args[arg] = tuple(vec)
    return args


@pytest.mark.parametrize(("arg", "comp", "value", "message"), BAD)
def test_invalid_input_raises(arg, comp, value, message) -> None:
    args = bad_args(arg, comp, value)
    with pytest.raises(ValueError, match=message):
        optimal_heading(*args)
    with pytest.raises(ValueError, match=message):
        decide_heading(*args)


def test_infinite_turn_rate_is_valid() -> None:
    args = list(GOOD)
    args[5] = math.inf
    assert -PI < optimal_heading(*args) <= PI
