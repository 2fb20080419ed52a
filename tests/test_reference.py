"""Reference solvers: feasible, never better than the law (it is the global optimum), PSO = law on a run."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rangeloc_mav.guidance import (
    brute_force_heading,
    decide_heading,
    information_gain,
    optimal_heading,
    pso_heading,
    wrap_angle,
)
from tests.test_guidance_law import BAD, bad_args, geometries

PI = math.pi
rates = st.one_of(st.just(0.0), st.floats(1e-6, 0.5), st.floats(0.5, 40.0), st.just(math.inf))


def _check_solver_result(g, h: float) -> float:
    rel, tstep, prev, speed, dt, rate = g
    assert type(h) is float
    assert -PI < h <= PI
    if rate * dt < PI:
        assert abs(math.remainder(h - prev, 2.0 * PI)) <= rate * dt + 1e-12
    j = information_gain(h, rel, tstep, speed, dt)
    # The law is the global optimum: no numerical search may beat it beyond rounding.
    assert j <= decide_heading(*g).gain + 1e-12
    return j


@settings(max_examples=150, deadline=None, derandomize=True)
@given(geometries(rates), st.integers(0, 2**32 - 1))
def test_pso_feasible_and_never_beats_law(g, seed) -> None:
    _check_solver_result(g, pso_heading(*g, rng=np.random.default_rng(seed)))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(geometries(rates))
def test_brute_force_feasible_and_close_to_law(g) -> None:
    j = _check_solver_result(g, brute_force_heading(*g, samples=20_001))
    assert decide_heading(*g).gain - j <= 1e-6  # a 20k grid + polish; loose: peaks can be narrow


def test_brute_force_default_grid_reaches_law() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        rel = tuple(rng.uniform(-200.0, 200.0, 2))
        tstep = tuple(rng.uniform(-1.0, 1.0, 2))
        g = (rel, tstep, float(rng.uniform(-PI, PI)), 20.0, 0.1, float(rng.choice([0.5, 1.0, math.inf])))
        j = information_gain(brute_force_heading(*g), *g[:2], 20.0, 0.1)
        assert decide_heading(*g).gain - j <= 1e-9


def test_pso_is_seeded() -> None:
    g = ((30.0, -40.0), (0.4, 0.2), 0.1, 10.0, 0.1, 1.0)
    a = pso_heading(*g, rng=np.random.default_rng(5))
    assert a == pso_heading(*g, rng=np.random.default_rng(5))


def test_zero_turn_rate_returns_prev() -> None:
    g = ((30.0, -40.0), (0.4, 0.2), -PI, 10.0, 0.1, 0.0)
    assert pso_heading(*g, rng=np.random.default_rng(0)) == PI
    assert brute_force_heading(*g) == PI


def test_pso_matches_law_on_every_step_of_the_paper_run() -> None:
    """Section 5's geometry with the true target state: the paper's claim that PSO and law coincide."""
    rng = np.random.default_rng(2019)
    obs = np.array([20.0, 50.0])
    tgt = np.array([0.0, 0.0])
    vt = 5.83 * np.array([math.cos(0.54), math.sin(0.54)])
    heading, speed, dt, rate = 0.0, 20.0, 0.1, 1.0
    worst = 0.0
    for _ in range(300):
        rel = tuple(obs - tgt)
        step = tuple(vt * dt)
        d = decide_heading(rel, step, heading, speed, dt, rate)
        hp = pso_heading(rel, step, heading, speed, dt, rate, rng=rng)
        jp = information_gain(hp, rel, step, speed, dt)
        assert jp <= d.gain + 1e-12
        worst = max(worst, d.gain - jp)
        assert abs(wrap_angle(d.heading - heading)) <= rate * dt + 1e-12
        heading = d.heading
        obs = obs + speed * dt * np.array([math.cos(heading), math.sin(heading)])
        tgt = tgt + vt * dt
    assert worst <= 1e-6


@pytest.mark.parametrize(("arg", "comp", "value", "message"), BAD)
def test_reference_solvers_raise_the_laws_errors(arg, comp, value, message) -> None:
    args = bad_args(arg, comp, value)
    with pytest.raises(ValueError, match=message):
        pso_heading(*args, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match=message):
        brute_force_heading(*args, samples=101)


def test_solvers_agree_with_law_heading_when_unique() -> None:
    g = ((300.0, -400.0), (0.5, 0.3), 2.0, 20.0, 0.1, math.inf)
    h = optimal_heading(*g)
    assert abs(wrap_angle(brute_force_heading(*g) - h)) < 1e-6
    assert abs(wrap_angle(pso_heading(*g, rng=np.random.default_rng(1)) - h)) < 1e-6
