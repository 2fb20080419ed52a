"""The offline closed loop on paper.yaml: the paper's claims (Figs. 5-6, Remark 5, law = PSO) and accuracy."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from rangeloc_sim.scenario import load_scenario

from rangeloc_mav.config import ConfigError
from rangeloc_mav.evaluation.closed_loop import (
    available_strategies,
    det_fim_series,
    estimator_config,
    run_closed_loop,
    run_monte_carlo,
    run_seed,
    strategy_names,
    true_process_q,
)
from rangeloc_mav.guidance.law import information_gain
from rangeloc_mav.guidance.reference import pso_heading

SCENARIOS = Path(__file__).resolve().parents[1] / "config" / "scenarios"
PAPER = SCENARIOS / "paper.yaml"


@pytest.fixture(scope="module")
def paper():
    return load_scenario(PAPER)


@pytest.fixture(scope="module")
def analytic_mc(paper):
    # 20 runs, about 1 s: enough for the per-run properties below (the accuracy goal takes 100 runs)
    return run_monte_carlo(paper, "analytic", runs=20, seed=0, keep_records=True)


def test_det_fim_never_decreases(analytic_mc) -> None:
    """Fig. 5: det of the cumulative FIM is non-decreasing, in every run (to float rounding)."""
    for rec in analytic_mc.records:
        d = det_fim_series(rec)
        assert d[-1] > 1e3  # it really grows (sigma_r = 1 m, 200 ranges around the target)
        steps = np.diff(d)
        assert steps.min() >= -1e-12 * d.max(), f"det FIM fell by {-steps.min():.3g}"
    assert np.array_equal(analytic_mc.det_fim, det_fim_series(analytic_mc.run0))


def test_turn_rate_within_limit(analytic_mc, paper) -> None:
    """Fig. 6: |turn rate| <= omega_max on every step of every run; the law does use the limit."""
    omega = paper.guidance["max_turn_rate"]
    assert analytic_mc.max_abs_turn_rate_rad_s <= omega + 1e-9
    assert analytic_mc.max_abs_turn_rate_rad_s > 0.9 * omega  # it turns hard at the start
    for rec in analytic_mc.records:
        assert np.max(np.abs(rec.turn_rate)) <= omega + 1e-9


def test_no_collision(analytic_mc) -> None:
    """Remark 5: the observer never reaches the target (min true range > 0, in fact > 10 m here)."""
    assert analytic_mc.min_range_m > 0.0
    assert analytic_mc.min_range_m > 10.0


@pytest.fixture(scope="module")
def analytic_mc100(paper, process_pool):
    # the README's comparison: 100 runs, seed 0
    return run_monte_carlo(paper, "analytic", runs=100, seed=0, executor=process_pool)


GOAL_RATIO = 1.25  # the README's headline goal: analytic RMSE at 10 s <= 1.25 x PCRLB (100 runs, seed 0)


def test_rmse_at_10s_meets_the_goal(
    analytic_mc100, paper, process_pool, request: pytest.FixtureRequest
) -> None:
    """The README's goal, on the README's runs: analytic RMSE at 10 s <= 1.25 x PCRLB over 100 runs,
    seed 0 (`rangeloc-mav compare --runs 100 --seed 0` prints the same figure). 20 runs are not enough
    for it: on the 20 of the fixture above the ratio is about 1.3, seed-to-seed spread, not a defect.

    The ratio alone would let a bad strategy pass (straight flight has a huge PCRLB too), so the
    absolute figure is held to the analytic PCRLB as well, and straight flight must fail it; and the
    goal is the estimator's (README), so a plain first-order EKF started as one filter from the prior
    without the batch start (about 1.6x; paper.yaml's prior otherwise starts a prior bank) must fail
    it too."""
    rmse, bound = analytic_mc100.rmse_at(10.0), analytic_mc100.pcrlb_at(10.0)
    print(f"RMSE at 10 s {rmse:.3f} m, PCRLB {bound:.3f} m, ratio {rmse / bound:.3f} (goal <= {GOAL_RATIO})")
    assert analytic_mc100.pcrlb_kind == "exact"  # paper.yaml's target is truly constant-velocity
    assert 0.3 < bound < 0.8
    assert rmse >= 0.9 * bound  # a bound: an RMSE far below it means the bound is wrong
    assert rmse <= GOAL_RATIO * bound, f"RMSE {rmse:.3f} m > {GOAL_RATIO} x PCRLB {bound:.3f} m"
    straight = run_monte_carlo(paper, "straight", runs=5, seed=0, executor=process_pool)
    assert straight.rmse_at(10.0) > GOAL_RATIO * bound  # the test can tell a bad strategy
    plain_est = {**paper.estimator, "second_order": False, "batch_window": 0.0}
    request.getfixturevalue("single_ekf_prior")  # from here on: the prior as one EKF
    plain = run_monte_carlo(dataclasses.replace(paper, estimator=plain_est), "analytic", runs=100, seed=0)
    assert plain.rmse_at(10.0) > GOAL_RATIO * plain.pcrlb_at(10.0)  # ... and a worse estimator


def test_law_matches_pso_at_every_step(paper) -> None:
    """The paper's "coincides with the numerical solution": at every step of a closed-loop run, the
    law's J equals the PSO's best J on the same GuidanceProblem within 1e-6, and is never below it."""
    rec = run_closed_loop(paper, "analytic", seed=run_seed(0, 0), record_problems=True)
    assert len(rec.problems) == rec.commanded.sum() == len(rec.time_s)
    rng = np.random.default_rng(12345)
    worst = 0.0
    for p, decision in rec.problems:
        h = pso_heading(p.rel_pos, p.target_step, p.prev_heading, p.speed, p.dt, p.max_turn_rate, rng=rng)
        j_pso = information_gain(h, p.rel_pos, p.target_step, p.speed, p.dt)
        j_law = information_gain(decision.heading, p.rel_pos, p.target_step, p.speed, p.dt)
        assert math.isclose(j_law, decision.gain, abs_tol=1e-12)
        assert j_law >= j_pso - 1e-12, f"PSO beat the law at t={p!r}"
        worst = max(worst, j_law - j_pso)
    assert worst <= 1e-6


def test_monte_carlo_is_reproducible_and_runs_differ(paper) -> None:
    a = run_monte_carlo(paper, "analytic", runs=3, seed=7)
    b = run_monte_carlo(paper, "analytic", runs=3, seed=7)
    assert np.array_equal(a.error_m, b.error_m)
    assert not np.allclose(a.error_m[0], a.error_m[1])  # each run has its own prior draw and noise
    single = run_closed_loop(paper, "analytic", seed=run_seed(7, 0))
    assert np.array_equal(single.error_m, a.error_m[0])  # run 0 of a Monte Carlo is a plain run


def test_monte_carlo_on_an_executor_is_the_serial_one_to_the_bit(paper, process_pool) -> None:
    """The tests fly their Monte Carlos on a process pool: it must change nothing but runtime_s."""
    serial = run_monte_carlo(paper, "plan", runs=4, seed=5, keep_records=True)
    pooled = run_monte_carlo(paper, "plan", runs=4, seed=5, keep_records=True, executor=process_pool)
    for name in ("error_m", "rmse_m", "pcrlb_m", "pcrlb_model_m", "pcrlb_run0_m", "det_fim"):
        assert np.array_equal(getattr(serial, name), getattr(pooled, name), equal_nan=True), name
    assert (serial.min_range_m, serial.max_abs_turn_rate_rad_s, serial.reinitialisations) == (
        pooled.min_range_m, pooled.max_abs_turn_rate_rad_s, pooled.reinitialisations)
    assert serial.records is not None and pooled.records is not None
    pairs = zip(serial.records, pooled.records, strict=True)
    assert all(np.array_equal(s.turn_rate, p.turn_rate) for s, p in pairs)


def test_prior_draw_matches_sigmas(paper) -> None:
    """The prior is truth + N(0, position_sigma) / N(0, velocity_sigma): check the spread over draws."""
    from rangeloc_sim.world import World

    dp, dv = [], []
    for i in range(400):
        w = World(paper, seed=i)
        cfg = estimator_config(paper, w)
        dp.append(np.subtract(cfg.init.position, w.target_position()))
        dv.append(np.subtract(cfg.init.velocity, w.target_velocity()))
    assert np.std(dp) == pytest.approx(10.0, rel=0.1)
    assert np.std(dv) == pytest.approx(2.0, rel=0.1)
    assert abs(np.mean(dp)) < 1.0


def test_prior_position_in_scenario_is_an_error(paper) -> None:
    from rangeloc_sim.world import World

    est = {**paper.estimator, "init": {**paper.estimator["init"], "position": [1, 2]}}
    bad = dataclasses.replace(paper, estimator=est)
    with pytest.raises(ConfigError, match=r"estimator\.init\.position"):
        estimator_config(bad, World(bad, 0))


def test_bound_uses_the_true_process(paper) -> None:
    cfg = estimator_config(paper)
    assert true_process_q(paper, cfg) == (0.0, "exact")
    turning = load_scenario(SCENARIOS / "manoeuvring.yaml")
    assert true_process_q(turning, estimator_config(turning))[1] == "nominal"


def test_available_strategies_follow_make_strategy() -> None:
    avail = available_strategies()
    assert {"analytic", "pso", "orbit", "straight"} <= set(avail)
    assert set(avail) <= set(strategy_names())


@pytest.mark.parametrize("strategy", available_strategies())
def test_each_strategy_runs(paper, strategy) -> None:
    short = dataclasses.replace(paper, duration=3.0)
    res = run_monte_carlo(short, strategy, runs=2, seed=1)
    assert res.error_m.shape == (2, 31)
    assert np.isfinite(res.rmse_m).all()
    assert res.max_abs_turn_rate_rad_s <= res.max_turn_rate_limit + 1e-9


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.yaml")), ids=lambda p: p.stem)
def test_each_scenario_runs(path) -> None:
    sc = load_scenario(path)
    short = dataclasses.replace(sc, duration=min(sc.duration, 20.0))
    res = run_monte_carlo(short, "analytic", runs=1, seed=0)
    n = short.steps + 1
    assert res.rmse_m.shape == (n,)
    assert res.min_range_m > 0.0
    assert res.max_abs_turn_rate_rad_s <= res.max_turn_rate_limit + 1e-9
    assert np.isfinite(res.pcrlb_m).all()
    # an estimate exists from the first range on, prior or ring start
    assert np.isfinite(res.error_m[0, 1:]).mean() > 0.9


def test_faults_reach_the_sensor() -> None:
    """faults-demo's range_dropout (75-79 s) leaves no ranges in that window."""
    sc = load_scenario(SCENARIOS / "faults-demo.yaml")
    rec = run_closed_loop(sc, "analytic", seed=0)
    window = (rec.time_s >= 75.0 + 1e-6) & (rec.time_s < 79.0 - 1e-6)
    assert not rec.measured[window].any()
    assert rec.measured[rec.time_s < 39.0].mean() > 0.9
