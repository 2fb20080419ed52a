"""The band strategy (issue 11): the law inside, the exact constrained optimum outside, hysteresis."""

from __future__ import annotations

import itertools
import math
from concurrent.futures import Executor
from pathlib import Path

import numpy as np
import pytest
from rangeloc_sim.scenario import load_scenario

from rangeloc_mav.config import ConfigError, GuidanceConfig
from rangeloc_mav.evaluation.closed_loop import guidance_config, run_closed_loop, run_monte_carlo, run_seed
from rangeloc_mav.guidance.band import BandStrategy, make_band, range_constrained_heading
from rangeloc_mav.guidance.law import decide_heading, information_gain, wrap_angle
from rangeloc_mav.guidance.strategies import GuidanceProblem, make_strategy

SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"
SLOW = SCENARIOS / "slow-observer.yaml"
CFG = GuidanceConfig(strategy="band", speed=8.0, max_turn_rate=0.5, standoff_min=15.0, range_max=40.0,
                     band_hysteresis=2.0)


def _problem(rng: np.random.Generator, r: float) -> GuidanceProblem:
    a = rng.uniform(-math.pi, math.pi)
    v, th = rng.uniform(0.0, 5.0), rng.uniform(-math.pi, math.pi)
    dt = 0.1
    return GuidanceProblem((r * math.cos(a), r * math.sin(a)), (v * dt * math.cos(th), v * dt * math.sin(th)),
                           rng.uniform(-math.pi, math.pi), 8.0, dt, 0.5)


def test_make_strategy_builds_band() -> None:
    assert isinstance(make_strategy(CFG), BandStrategy)


def test_inside_the_band_it_is_exactly_the_paper_law() -> None:
    rng = np.random.default_rng(1)
    for _ in range(300):
        p = _problem(rng, rng.uniform(15.0, 40.0))
        band = make_band(CFG)  # fresh: the mode comes from this range alone
        got = band(p)
        want = decide_heading(p.rel_pos, p.target_step, p.prev_heading, p.speed, p.dt, p.max_turn_rate)
        assert band.mode == "inside"
        assert got == want


@pytest.mark.parametrize("closing", [True, False])
@pytest.mark.parametrize("side", [0, 1, -1])
def test_constrained_heading_is_the_global_optimum_of_the_feasible_set(closing: bool, side: int) -> None:
    """Against a dense grid of the turn arc: no feasible heading has a larger J."""
    rng = np.random.default_rng(7 + side)
    checked = 0
    for _ in range(400):
        p = _problem(rng, rng.uniform(5.0, 80.0) if closing else rng.uniform(2.0, 20.0))
        r = math.hypot(*p.rel_pos)
        goal = r - 0.4 if closing else r + 0.4
        d = range_constrained_heading(p.rel_pos, p.target_step, p.prev_heading, p.speed, p.dt,
                                      p.max_turn_rate, goal, closing, side)
        half = p.max_turn_rate * p.dt
        assert abs(wrap_angle(d.heading - p.prev_heading)) <= half + 1e-9  # the turn limit
        s = p.speed * p.dt
        bx, by = p.rel_pos[0] - p.target_step[0], p.rel_pos[1] - p.target_step[1]
        grid = p.prev_heading + np.linspace(-half, half, 4001)
        nx, ny = bx + s * np.cos(grid), by + s * np.sin(grid)
        n = np.hypot(nx, ny)
        ok = n <= goal if closing else n >= goal
        if side:
            ok &= side * (p.rel_pos[0] * ny - p.rel_pos[1] * nx) > 0
        if not ok.any():
            continue
        assert not d.turn_limited
        rn = math.hypot(bx + s * math.cos(d.heading), by + s * math.sin(d.heading))
        assert (rn <= goal + 1e-6) if closing else (rn >= goal - 1e-6)
        x, y = p.rel_pos
        j_grid = (x * ny - nx * y) ** 2 / ((x * x + y * y) * n * n)  # Eq. 15 on the grid
        best_grid = float(j_grid[ok].max())
        assert abs(d.gain - information_gain(d.heading, p.rel_pos, p.target_step, p.speed, p.dt)) < 1e-12
        assert d.gain >= best_grid - 1e-9
        assert d.family == ("band_close" if closing else "band_open")
        checked += 1
    assert checked > 60  # the test looked at real constrained cases


def test_empty_feasible_set_closes_as_fast_as_the_turn_limit_allows() -> None:
    # Flying away from the target at 8 m/s: no heading within 0.05 rad closes the range.
    p = GuidanceProblem((60.0, 0.0), (0.0, 0.0), 0.0, 8.0, 0.1, 0.5)
    d = range_constrained_heading(p.rel_pos, p.target_step, p.prev_heading, p.speed, p.dt,
                                  p.max_turn_rate, 59.0, True)
    assert d.turn_limited and abs(abs(d.heading) - 0.05) < 1e-12


def _fly_ranges(cfg: GuidanceConfig, ranges: np.ndarray) -> BandStrategy:
    band = make_band(cfg)
    prev = 0.0
    for r in ranges:
        d = band(GuidanceProblem((float(r), 0.0), (0.1, 0.2), prev, 8.0, 0.1, 0.5))
        prev = d.heading
    return band


def test_no_chattering_at_the_edges() -> None:
    """A noisy range (the estimate's) that crosses range_max once: one switch in, one out."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 400)
    # inside -> outside -> inside, with 0.5 m noise on top of the slow crossing
    ranges = 30.0 + 20.0 * np.sin(math.pi * t) + rng.normal(0.0, 0.5, t.size)
    with_h = _fly_ranges(CFG, ranges)
    assert with_h.switches <= 2
    no_hysteresis = GuidanceConfig(strategy="band", standoff_min=15.0, range_max=40.0, band_hysteresis=0.0)
    without = _fly_ranges(no_hysteresis, ranges)
    assert without.switches >= 6  # the same input chatters without hysteresis: the test can fail


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="band_hysteresis"):
        GuidanceConfig(standoff_min=15.0, range_max=20.0, band_hysteresis=3.0)
    with pytest.raises(ConfigError, match="band_reach_share"):
        GuidanceConfig(band_reach_share=1.0)


def test_closed_loop_band_holds_turn_limit_and_few_switches() -> None:
    scn = load_scenario(SLOW)
    g = guidance_config(scn, "band")
    for i in range(2):
        rec = run_closed_loop(scn, "band", run_seed(0, i), record_problems=True)
        # the turn limit, every step
        assert np.max(np.abs(rec.turn_rate)) <= g.max_turn_rate + 1e-9
        # the band holds once settled (the true horizontal range: the band's edges are horizontal;
        # 6 m for the estimate's error and overshoot: run 1 reached 45.8 m at 15 m altitude with the
        # learned range noise, 40.9 m in the plane before)
        settled = rec.time_s >= 25.0
        rel = rec.observer[settled] - rec.target[settled, :2]
        r = np.hypot(rel[:, 0], rel[:, 1])
        assert r.min() >= g.standoff_min - 6.0 and r.max() <= g.range_max + 6.0
        # no chattering: each change of branch family is a few per band crossing, not per step
        fam = ["in" if d.family not in ("band_close", "band_open") else d.family for _, d in rec.problems]
        changes = sum(a != b for a, b in itertools.pairwise(fam))
        assert changes <= 30, changes  # 600 decisions; an edge that chatters switches hundreds of times


def test_slow_observer_band_beats_the_paper_law(process_pool: Executor) -> None:
    """The issue's failure: the paper's law is slow to find the target, the band is not. On these 20
    runs the law's RMSE at 10 / 20 / 30 s is 15.0 / 7.5 / 2.0 m against band's 4.4 / 3.1 / 0.35 m
    (with the target model set, estimation/model_set.py; before it the law had 13.7 m at 20 s).
    (Before the prior bank, initiator.prior_arc, the law also lost some runs for good: 18 m at
    60 s over 100 runs; now 0.49 m at 60 s on these 20.)"""
    scn = load_scenario(SLOW)
    band = run_monte_carlo(scn, "band", runs=20, seed=0, executor=process_pool)
    law = run_monte_carlo(scn, "analytic", runs=20, seed=0, executor=process_pool)
    assert band.rmse_at(30.0) < 5.0 and band.rmse_at(60.0) < 3.0
    assert all(law.rmse_at(t) > 2.0 * band.rmse_at(t) for t in (10.0, 20.0, 30.0))
