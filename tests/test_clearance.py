"""The clearance rule (guidance/clearance.py, issue 17): no command closes on the target inside
safety.min_standoff, judged on the measured range as well as the estimate."""

from __future__ import annotations

import math
from concurrent.futures import Executor

import numpy as np
import pytest

from rangeloc_mav.config import EstimatorConfig, GuidanceConfig, InitConfig
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.evaluation.walk_in import fly_walk_in
from rangeloc_mav.guidance.clearance import FLEE_CLEAR_M, FLEE_MAX_S, RangeClearance, limit_standoff
from rangeloc_mav.guidance.law import HeadingDecision
from rangeloc_mav.localiser import Command, Localiser, OwnState


def test_standoff_removes_inward_velocity_only() -> None:
    # observer 6 m north of the target, flying south at 8 m/s: at most 1 m/s inward left
    v, limited = limit_standoff((-8.0, 0.0), (6.0, 0.0), (0.0, 0.0), 5.0, horizon_s=1.0)
    assert limited and v == pytest.approx((-1.0, 0.0))
    # inside the circle: no inward part at all, tangential kept
    v, limited = limit_standoff((-3.0, 4.0), (4.0, 0.0), (0.0, 0.0), 5.0)
    assert limited and v == pytest.approx((0.0, 4.0))
    # outward or far: untouched
    assert limit_standoff((8.0, 0.0), (6.0, 0.0), (0.0, 0.0), 5.0) == ((8.0, 0.0), False)
    assert limit_standoff((-8.0, 0.0), (60.0, 0.0), (0.0, 0.0), 5.0) == ((-8.0, 0.0), False)
    v, _ = limit_standoff((-8.0, 0.0), (math.nan, 0.0), (0.0, 0.0), 5.0)
    assert v == (-8.0, 0.0)
    # a measured distance shorter than the estimate's sets the limit: 6 m measured, estimate 60 m
    v, limited = limit_standoff((-8.0, 0.0), (60.0, 0.0), (0.0, 0.0), 5.0, distance=6.0)
    assert limited and v == pytest.approx((-1.0, 0.0))


def test_standoff_is_three_dimensional() -> None:
    # 15 m above the target a 5 m standoff never limits; 4 m above it limits at 3 m horizontally
    assert limit_standoff((-8.0, 0.0), (1.0, 0.0), (0.0, 0.0), 5.0, height=15.0) == ((-8.0, 0.0), False)
    v, limited = limit_standoff((-8.0, 0.0), (4.0, 0.0), (0.0, 0.0), 5.0, height=4.0)
    assert limited and v == pytest.approx((-1.0, 0.0))


def closing_ranges(rule: RangeClearance, start: float, rate: float, n: int = 10,
                   sigma: float = 0.0, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for k in range(n):
        rule.observe(0.1 * k, start - rate * 0.1 * k + sigma * rng.standard_normal())


def test_far_and_consistent_leaves_the_command_alone() -> None:
    rule = RangeClearance(5.0)
    closing_ranges(rule, 60.0, 8.0)  # 60 -> 52.8 m
    out = rule.apply((-8.0, 0.0), (52.8, 0.0), (0.0, 0.0), 0.0, 1.0, 1.0)
    assert out.limited is None and out.velocity == (-8.0, 0.0)


def test_a_wrong_estimate_behind_us_does_not_hide_a_closing_range() -> None:
    """The estimate says the target is 20 m behind us and we fly away from it; the ranges say 7 m
    and closing at 6 m/s (band's 0.6 m pass in the horizontal campaign before the rule): stop."""
    rule = RangeClearance(5.0)
    closing_ranges(rule, 12.4, 6.0, sigma=0.5)  # ... 7.0 m at 0.9 s
    out = rule.apply((6.0, 0.0), (0.0, 0.0), (-20.0, 0.0), 0.0, 0.5, 2.0, own_velocity=(6.0, 0.0))
    assert out.limited == "measured range"
    assert math.hypot(*out.velocity) == pytest.approx(0.0, abs=1e-9)


def test_a_target_driving_at_a_still_observer_is_fled() -> None:
    """We are still, the target (estimated right, 7 m south) drives at us: fly away from it."""
    rule = RangeClearance(5.0)
    closing_ranges(rule, 12.4, 6.0)
    out = rule.apply((0.0, 8.0), (7.0, 0.0), (0.0, 0.0), 0.0, 0.5, 0.5, target_velocity=(6.0, 0.0))
    assert out.limited == "measured range"
    assert out.velocity == pytest.approx((8.0, 0.0))


def walk_in(rule: RangeClearance, start_t: float, start_r: float, rate: float, n: int,
            own: tuple[float, float] = (0.0, 0.0)) -> float:
    """n ranges every 0.1 s from start_r closing at `rate` m/s, the observer at velocity `own`."""
    for k in range(n):
        rule.observe(start_t + 0.1 * k, start_r - rate * 0.1 * k, own)
    return start_r - rate * 0.1 * (n - 1)


def test_a_target_walking_at_a_still_observer_with_no_direction_is_fled_and_judged() -> None:
    """We are still, the estimate is 20 m away while the range says 6 m and closing at 2.5 m/s
    (a wrong estimate; campaign seed 3 in the plane, geometry 88: stopped for, not fled, `plan`
    passed 1.3 m from a walking target). Standing is being run into: flee. The estimate does not
    agree with the range, so the direction is the best there is (against our last motion: none,
    so north); the flee's own ranges then judge it."""
    rule = RangeClearance(5.0)
    walk_in(rule, 0.0, 8.5, 2.5, 10)  # ... 6.25 m at 0.9 s, still
    out = rule.apply((0.0, 8.0), (0.0, 0.0), (-20.0, 0.0), 0.0, 0.5, 1.0)
    assert out.limited == "measured range"
    assert out.velocity == pytest.approx((8.0, 0.0))  # flee at the commanded speed
    # north was toward the target: the flee's ranges close at 2.5 + 8 m/s -> stop, then turn round
    r = walk_in(rule, 1.0, 6.0, 10.5, 4, own=(8.0, 0.0))  # ... 2.85 m at 1.3 s
    out = rule.apply((0.0, 8.0), (8.0, 0.0), (-20.0, 0.0), 0.0, 0.5, 1.0, own_velocity=(8.0, 0.0))
    assert out.limited == "measured range" and out.velocity == pytest.approx((0.0, 0.0))
    rule.observe(1.4, r - 0.25, (0.0, 0.0))  # stopped
    out = rule.apply((0.0, 8.0), (8.0, 0.0), (-20.0, 0.0), 0.0, 0.5, 1.0)
    assert out.limited == "measured range" and out.velocity == pytest.approx((-8.0, 0.0))
    # south opens the range: the flee goes on until it is FLEE_CLEAR_M clear of the standoff
    r = walk_in(rule, 1.5, r, -5.5, 5, own=(-8.0, 0.0))
    out = rule.apply((0.0, 8.0), (4.0, 0.0), (-20.0, 0.0), 0.0, 0.5, 1.0, own_velocity=(-8.0, 0.0))
    assert r - 1.0 < 5.0 + FLEE_CLEAR_M and out.velocity == pytest.approx((-8.0, 0.0))
    walk_in(rule, 2.0, 5.0 + FLEE_CLEAR_M + 2.0, -5.5, 5, own=(-8.0, 0.0))
    out = rule.apply((0.0, 8.0), (0.0, 0.0), (20.0, 0.0), 0.0, 0.5, 1.0, own_velocity=(-8.0, 0.0))
    assert out.velocity != pytest.approx((-8.0, 0.0))  # ended: the rule judges afresh


def test_a_flee_that_closes_every_way_turns_round_then_across_then_back() -> None:
    """Each direction the flee takes closes faster than the target did while we were still: stop,
    then turn by pi, pi/2, pi (north, south, west, east). Out of turns, the last one is flown."""
    rule = RangeClearance(5.0)
    sigma = 0.1
    r = walk_in(rule, 0.0, 12.5, 2.5, 10)  # still: 10.25 m at 0.9 s
    out = rule.apply((0.0, 8.0), (0.0, 0.0), (-20.0, 0.0), 0.0, sigma, 1.0)
    flown, t = [out.velocity], 1.0
    for _ in range(3):
        r = walk_in(rule, t, r - 0.25, 5.0, 4, own=flown[-1])  # this way closes too
        out = rule.apply((0.0, 8.0), (0.0, 0.0), (-20.0, 0.0), 0.0, sigma, 1.0, own_velocity=flown[-1])
        assert out.velocity == pytest.approx((0.0, 0.0))  # stop to turn
        r -= 0.5
        rule.observe(t + 0.4, r, (0.0, 0.0))
        flown.append(rule.apply((0.0, 8.0), (0.0, 0.0), (-20.0, 0.0), 0.0, sigma, 1.0).velocity)
        t += 0.5
    assert [tuple(np.round(v, 9) + 0.0) for v in flown] == [(8.0, 0.0), (-8.0, 0.0), (0.0, -8.0), (0.0, 8.0)]
    walk_in(rule, t, r - 0.25, 5.0, 4, own=flown[-1])
    out = rule.apply((0.0, 8.0), (0.0, 0.0), (-20.0, 0.0), 0.0, sigma, 1.0, own_velocity=flown[-1])
    assert out.velocity == pytest.approx((0.0, 8.0))


def test_a_flee_that_ran_into_nothing_ends_after_its_time() -> None:
    rule = RangeClearance(5.0)
    walk_in(rule, 0.0, 8.5, 2.5, 10)
    first = rule.apply((0.0, 8.0), (0.0, 0.0), (-20.0, 0.0), 0.0, 0.5, 1.0)
    assert first.velocity == pytest.approx((8.0, 0.0))
    for k in range(int(FLEE_MAX_S / 0.1) + 1):  # the range stays at 6 m (it walks beside us)
        rule.observe(1.0 + 0.1 * k, 6.0, (8.0, 0.0))
    out = rule.apply((0.0, 8.0), (0.0, 0.0), (-20.0, 0.0), 0.0, 0.5, 1.0, own_velocity=(8.0, 0.0))
    assert out.velocity != pytest.approx((8.0, 0.0))


@pytest.mark.parametrize("speed", [1.0, 3.0, 5.0])
@pytest.mark.parametrize("lag_s", [0.0, 0.3])
def test_a_fast_walker_is_fled_until_clear_of_where_the_flee_began(speed: float, lag_s: float) -> None:
    """A target closing faster than ~2 m/s starts the flee well outside the standoff. The flee used
    to end at FLEE_CLEAR_M beyond the standoff, i.e. at once; the stop and the next flee (against
    our last motion: back toward the target) followed, and it came within 2.3 / 1.9 m (3 m/s,
    ideal / 0.3 s lag) and 1.0 / 0.0 m (5 m/s). It now ends FLEE_CLEAR_M beyond where it began,
    in one flee; a still observer also judges the closing FLEE_HORIZON_S ahead (1 m/s: 6.5 m)."""
    flight = fly_walk_in(speed, lag_s)
    assert flight.flees == 1
    assert flight.closest_m >= 8.0, flight


def test_a_flee_the_wrong_way_is_turned_in_time_by_an_ideal_vehicle() -> None:
    """No direction at all, and the first guess (north) is straight at the target: the flee's own
    ranges say so within half a second and it turns round. From the side it is a glancing pass. The
    worst of these with a lagging vehicle is in docs/guidance.md (what the rule does not guarantee)."""
    for approach in (math.pi, 0.75 * math.pi, 0.5 * math.pi):
        flight = fly_walk_in(3.0, 0.0, approach)
        assert flight.closest_m >= 5.5, (approach, flight)


def test_a_flee_does_not_follow_an_estimate_the_ranges_just_contradicted() -> None:
    """A mirror estimate 10 m north (sharp, agreeing with the range); we fly south, away from it,
    and the range closes unforeseen: stop, and the estimate's direction is distrusted. Still, the
    target (south) walks in: the flee must not go south, away from the distrusted estimate (it did,
    and the range fell from 7.2 to 4.5 m before the flee turned), but against our last motion."""
    rule = RangeClearance(5.0)
    r = walk_in(rule, 0.0, 12.0, 9.0, 5, own=(-8.0, 0.0))  # flying south, closing at 8 + 1 m/s
    out = rule.apply((-8.0, 0.0), (0.0, 0.0), (r, 0.0), 0.0, 0.5, 1.0, own_velocity=(-8.0, 0.0))
    assert out.velocity == pytest.approx((0.0, 0.0))  # stopped: unforeseen
    r = walk_in(rule, 0.5, r - 0.5, 1.0, 6)  # still; the target walks in at 1 m/s
    out = rule.apply((-8.0, 0.0), (0.0, 0.0), (r, 0.0), 0.0, 0.5, 1.0)
    assert rule.flee_started is not None
    assert out.velocity[0] > 0.0, out.velocity  # north: away from where we were flying


def test_an_estimate_that_sent_a_flee_the_wrong_way_is_distrusted_after_it() -> None:
    """A still observer, a mirror estimate 10 m north (sharp, agreeing with the range), the target
    walking in from the south: the flee goes south, away from the estimate, the ranges close at our
    speed plus the target's and the flee turns. Once it ends, the same estimate must not be
    trusted again at once (it was, and a strategy flew straight back south at 8 m/s)."""
    rule = RangeClearance(5.0)
    r = walk_in(rule, 0.0, 11.0, 1.5, 20)  # still, closing at 1.5 m/s: ... 8.15 m at 1.9 s
    out = rule.apply((0.0, 8.0), (0.0, 0.0), (r, 0.0), 0.0, 0.5, 1.0)
    assert out.velocity == pytest.approx((-8.0, 0.0))  # away from the (mirror) estimate
    r = walk_in(rule, 2.0, r - 0.95, 9.5, 5, own=(-8.0, 0.0))  # south was toward the target
    out = rule.apply((0.0, 8.0), (0.0, 0.0), (r, 0.0), 0.0, 0.5, 1.0, own_velocity=(-8.0, 0.0))
    assert out.velocity == pytest.approx((0.0, 0.0))  # stop to turn
    rule.observe(2.5, r - 0.2, (0.0, 0.0))
    out = rule.apply((0.0, 8.0), (0.0, 0.0), (r, 0.0), 0.0, 0.5, 1.0)
    assert out.velocity == pytest.approx((8.0, 0.0))  # turned round: north
    r = walk_in(rule, 2.6, r - 0.2, -6.5, 15, own=(8.0, 0.0))  # opening, to 12.1 m
    out = rule.apply((-8.0, 0.0), (0.0, 0.0), (r, 0.0), 0.0, 0.5, 1.0, own_velocity=(8.0, 0.0))
    assert rule.flee_started is None  # ended clear
    # the strategy now flies south, away from the estimate: with the estimate trusted nothing would
    # limit that; distrusted, the speed is capped as for an unknown direction
    assert out.limited is not None and math.hypot(*out.velocity) < 8.0 - 1.0, out


def test_a_flee_that_ended_clear_is_where_the_next_one_goes() -> None:
    """No direction (the estimate disagrees with the range). The first flee (north) opened the
    range and ended clear; stopped again, the target comes again: flee north again. Against our
    mean velocity, the fallback, would be south: back along the flee, at the target."""
    rule = RangeClearance(5.0)
    r = walk_in(rule, 0.0, 8.5, 2.5, 10)
    first = rule.apply((0.0, 8.0), (0.0, 0.0), (-20.0, 0.0), 0.0, 0.5, 1.0)
    assert first.velocity == pytest.approx((8.0, 0.0))
    r = walk_in(rule, 1.0, r + 0.3, -5.5, 10, own=(8.0, 0.0))  # north opens: ... 11.5 m
    rule.apply((0.0, 8.0), (8.0, 0.0), (-20.0, 0.0), 0.0, 0.5, 1.0, own_velocity=(8.0, 0.0))
    assert rule.flee_started is None  # ended clear
    walk_in(rule, 2.0, r - 0.3, 3.0, 10)  # stopped; it walks in again at 3 m/s
    out = rule.apply((0.0, 8.0), (8.0, 0.0), (-20.0, 0.0), 0.0, 0.5, 1.0)
    assert rule.flee_started is not None and out.velocity == pytest.approx((8.0, 0.0))


def test_with_no_estimate_the_kept_command_flees_at_the_strategy_speed() -> None:
    """The estimate is gone (unhealthy) and the last command was the rule's stop: a target walking
    at the still observer is fled at the guidance speed, not at the stop's zero (it stood still)."""
    est = EstimatorConfig(sigma_r=0.5, range_geometry="horizontal")
    loc = Localiser(est, GuidanceConfig(strategy="analytic", speed=8.0, max_turn_rate=0.5), min_standoff=5.0)

    loc.last_command = Command(time_s=0.0, heading=0.0, speed=8.0, velocity=(0.0, 0.0),
                               decision=HeadingDecision(0.0, 0.0, "law", False), limited="measured range")
    walk_in(loc.clearance, 0.0, 8.5, 2.5, 10)
    kept = loc._kept_command_cleared(OwnState(0.9, (0.0, 0.0), (0.0, 0.0), 0.0))
    assert kept is not None and math.hypot(*kept.velocity) == pytest.approx(8.0)


def test_an_uncertain_direction_caps_the_speed_in_every_direction() -> None:
    """The estimate is 10 m from us with a 10 m sigma: its direction means nothing, so even a
    tangential command is slowed to (distance - standoff) / horizon."""
    rule = RangeClearance(5.0)
    for k in range(5):
        rule.observe(0.1 * k, 10.0)
    out = rule.apply((0.0, 8.0), (10.0, 0.0), (0.0, 0.0), 0.0, 1.0, 10.0)
    assert out.limited is not None
    assert math.hypot(*out.velocity) == pytest.approx(10.0 - 2.0 - 5.0, rel=1e-9)  # median - 2 sigma
    # the same with a sharp estimate keeps the tangential command
    sharp = rule.apply((0.0, 8.0), (10.0, 0.0), (0.0, 0.0), 0.0, 1.0, 0.1)
    assert sharp.velocity == pytest.approx((0.0, 8.0))


def test_one_short_outlier_does_not_trigger_the_rule() -> None:
    rule = RangeClearance(5.0)
    for k, r in enumerate([40.0, 40.1, 0.5, 39.9, 40.0]):
        rule.observe(0.1 * k, r)
    assert rule.measured_distance(1.0) == pytest.approx(38.0)
    out = rule.apply((-8.0, 0.0), (40.0, 0.0), (0.0, 0.0), 0.0, 1.0, 1.0)
    assert out.limited is None


def test_high_above_the_target_nothing_is_limited() -> None:
    rule = RangeClearance(5.0)
    closing_ranges(rule, 17.0, 2.0)
    out = rule.apply((-8.0, 0.0), (1.0, 0.0), (0.0, 0.0), 15.0, 1.0, 10.0)
    assert out.limited is None and out.velocity == (-8.0, 0.0)


def test_the_localiser_applies_the_rule_to_every_strategy() -> None:
    """Closed loop in the plane: an observer flying straight at a parked target 40 m ahead, with
    `straight` (which never turns away), stops short of min_standoff on the ranges alone."""
    for strategy in ("straight", "analytic"):
        est = EstimatorConfig(sigma_r=0.5, range_geometry="horizontal",
                              init=InitConfig(mode="prior", position=(40.0, 0.0), position_sigma=3.0))
        loc = Localiser(est, GuidanceConfig(strategy=strategy, speed=8.0, max_turn_rate=0.5),
                        min_standoff=5.0)
        rng = np.random.default_rng(1)
        pos, vel = np.array([0.0, 0.0]), np.array([8.0, 0.0])
        closest = math.inf
        for k in range(100):
            t = 0.1 * k
            r = float(np.hypot(*(pos - (40.0, 0.0)))) + 0.5 * rng.standard_normal()
            res = loc.step(RangeMeasurement(t, r), OwnState(t, tuple(pos), tuple(vel), 0.0))
            if res.command is not None:
                vel = np.array(res.command.velocity)
            pos = pos + 0.1 * vel
            closest = min(closest, float(np.hypot(*(pos - (40.0, 0.0)))))
        assert closest >= 5.0, (strategy, closest)


@pytest.mark.slow
def test_no_strategy_comes_inside_the_standoff_on_the_horizontal_campaign(process_pool: Executor) -> None:
    """The shipped multicopter campaign flown in the plane (where a pass can be a collision),
    every strategy: no true range below safety.min_standoff (5 m). Before the rule, band passed
    0.62 m from a parked target (geometry 2 run 2 of seed 0: a wrong collapse 19 m off) and
    analytic 4.05 m; 400 runs per strategy of seed 1 now keep >= 5.2 m (docs/guidance.md)."""
    import dataclasses

    from rangeloc_mav.config import SafetyConfig
    from rangeloc_mav.evaluation.campaign import load_campaign_spec, run_campaign
    from rangeloc_mav.resources import config_file

    spec = load_campaign_spec(config_file("campaigns", "multicopter.yaml"))
    spec = dataclasses.replace(spec, sensor=dataclasses.replace(spec.sensor, geometry="horizontal"))
    result = run_campaign(spec, ("analytic", "band", "orbit", "plan"), geometries=8, runs=3, seed=0,
                          executor=process_pool)
    closest = {s: result.summary(s).min_range_m for s in result.strategies}
    assert min(closest.values()) >= SafetyConfig().min_standoff, closest


def test_a_target_walking_through_a_stopped_plan_run_is_fled() -> None:
    """The run that found the gap: the campaign in the plane, seed 3, geometry 88, run 2 (an 8.7 m/s
    vehicle, a target walking at 2.6 m/s). Stopped for and not fled, `plan` passed 1.31 m from it."""
    import dataclasses

    from rangeloc_mav.evaluation.campaign import (
        draw_geometry,
        geometry_scenario,
        load_campaign_spec,
        world_seed,
    )
    from rangeloc_mav.evaluation.closed_loop import run_closed_loop
    from rangeloc_mav.resources import config_file

    spec = load_campaign_spec(config_file("campaigns", "multicopter.yaml"))
    spec = dataclasses.replace(spec, sensor=dataclasses.replace(spec.sensor, geometry="horizontal"))
    scenario = geometry_scenario(spec, draw_geometry(spec, 3, 88))
    rec = run_closed_loop(scenario, "plan", world_seed(3, 88, 2))
    assert float(np.min(rec.true_range_m)) >= 5.0


def test_the_agreement_test_reads_the_median_not_the_clipped_distance() -> None:
    """measured_distance is the median less 2 sigma, at least 0; the median itself is kept for the
    estimate's agreement test (it was rebuilt as measured + 2 sigma, 2 m for a 1.2 m median)."""
    rule = RangeClearance(5.0)
    for k in range(5):
        rule.observe(0.1 * k, 1.2)
    assert rule.median_range() == pytest.approx(1.2)
    assert rule.measured_distance(1.0) == 0.0 and rule.measured_distance(0.1) == pytest.approx(1.0)
    assert RangeClearance(5.0).median_range() == math.inf
