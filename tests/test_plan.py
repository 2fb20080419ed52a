"""`plan` (guidance/plan.py): fly what separates the ring's hypotheses, keep clear of them, then track."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from rangeloc_sim.scenario import load_scenario

from rangeloc_mav.config import EstimatorConfig, GuidanceConfig, InitConfig, SafetyConfig
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.evaluation.closed_loop import run_closed_loop, run_seed
from rangeloc_mav.guidance.band import BandStrategy
from rangeloc_mav.guidance.law import HeadingDecision, wrap_angle
from rangeloc_mav.guidance.plan import ORBIT_SPEED_RATIO, ORBIT_SPEED_RATIO_EXIT, PlanStrategy
from rangeloc_mav.guidance.strategies import (
    GuidanceProblem,
    HeadingStrategy,
    Hypotheses,
    make_orbit,
    make_strategy,
    orbit_course,
)
from rangeloc_mav.localiser import Localiser, OwnState
from rangeloc_mav.resources import config_file

CFG = GuidanceConfig(strategy="plan", speed=8.0, max_turn_rate=0.5)


def _problem(hyp: Hypotheses | None, prev: float = 0.0) -> GuidanceProblem:
    rel = (float(hyp.rel_pos[0, 0]), float(hyp.rel_pos[0, 1])) if hyp is not None else (-30.0, -20.0)
    return GuidanceProblem(rel, (0.0, 0.0), prev, 8.0, 0.1, 0.5, hyp)


def test_mirror_pair_makes_it_turn() -> None:
    """Two hypotheses mirrored across the observer's track (north): flying straight on keeps their
    ranges equal forever; any turn tells them apart. The plan turns at the limit."""
    hyp = Hypotheses(np.array([[-30.0, -25.0], [-30.0, 25.0]]), np.zeros((2, 2)), np.array([0.5, 0.5]))
    d = PlanStrategy(CFG)(_problem(hyp))
    assert d.family == "plan"
    assert abs(wrap_angle(d.heading)) == pytest.approx(0.5 * 0.1)  # the turn limit over one step


def test_clearance_excludes_the_primitive_that_flies_into_a_hypothesis() -> None:
    """A hypothesis 20 m dead ahead (and one off to the side): the straight primitive would pass
    through it within 3 s at 8 m/s, the hardest turn (radius 16 m) passes 9.6 m from it; primitives
    within 5 m are excluded whatever they score."""
    hyp = Hypotheses(np.array([[-20.0, 0.0], [-40.0, 30.0]]), np.zeros((2, 2)), np.array([0.6, 0.4]))
    plan = PlanStrategy(CFG, clearance_m=5.0)
    d = plan(_problem(hyp))
    # follow the chosen constant turn rate for 3 s: never within 5 m of the hypothesis ahead
    rate = wrap_angle(d.heading) / 0.1
    h, pos, closest = 0.0, np.zeros(2), math.inf
    for _ in range(30):
        h += rate * 0.1
        pos = pos + 0.8 * np.array([math.cos(h), math.sin(h)])
        closest = min(closest, float(np.hypot(*(pos - np.array([20.0, 0.0])))))
    assert closest >= 5.0, closest


def test_the_clearance_is_safety_min_standoff() -> None:
    """The hypotheses' clearance (P4) is the configured safety.min_standoff, in the service's
    Localiser and in the offline loop, not a default of its own (it was 5 m whatever was set)."""
    loc = Localiser(EstimatorConfig(), CFG, min_standoff=12.0)
    assert isinstance(loc.strategy, PlanStrategy) and loc.strategy.clearance_m == 12.0
    assert make_strategy(CFG, None, 7.5).clearance_m == 7.5  # type: ignore[attr-defined]
    assert Localiser(EstimatorConfig(), CFG).strategy.clearance_m == SafetyConfig().min_standoff  # type: ignore[attr-defined]


def test_no_turn_limit_gives_a_finite_heading() -> None:
    """max_turn_rate = inf (the law's 'no limit', which the configuration accepts): the primitives
    span +-pi/dt and the chosen heading is finite (it was NaN: linspace over +-inf)."""
    hyp = Hypotheses(np.array([[-30.0, -25.0], [-30.0, 25.0]]), np.zeros((2, 2)), np.array([0.5, 0.5]))
    p = GuidanceProblem((-30.0, -25.0), (0.0, 0.0), 0.0, 8.0, 0.1, math.inf, hyp)
    plan = PlanStrategy(dataclasses.replace(CFG, max_turn_rate=math.inf))
    d = plan(p)
    assert d.family == "plan" and math.isfinite(d.heading) and math.isfinite(d.gain), d
    assert d.heading != 0.0  # it turns: straight on keeps the mirror pair's ranges equal
    ahead = plan.plan_ahead(p)
    assert ahead is not None and math.isfinite(ahead) and abs(ahead) <= math.pi / 0.1 + 1e-9


def test_resolved_outside_the_band_it_is_band() -> None:
    """(T1): no hypotheses, or one dominating, and the estimate 58 m off (beyond range_max, 40 m):
    band's close mode, decision for decision."""
    far = (-50.0, -30.0)
    p = GuidanceProblem(far, (0.0, 0.0), 0.0, 8.0, 0.1, 0.5)
    assert PlanStrategy(CFG)(p) == BandStrategy(CFG)(p)
    assert PlanStrategy(CFG)(p).family == "band_close"
    dominant = Hypotheses(np.array([far, [-50.0, 30.0]]), np.zeros((2, 2)), np.array([0.95, 0.05]))
    q = _problem(dominant)
    assert PlanStrategy(CFG)(q) == BandStrategy(CFG)(q)


def _fly(strategy: HeadingStrategy, target_velocity: tuple[float, float], seconds: float = 40.0,
         dt: float = 0.1) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Kinematic loop on the true target (no estimator): the observer 25 m north of a target at
    `target_velocity`, heading east at 8 m/s, turn rate <= 0.5 rad/s. Ranges, the line of sight's
    bearing (unwrapped) and the families, per step."""
    obs, tgt, heading = np.array([25.0, 0.0]), np.zeros(2), math.pi / 2
    vt = np.array(target_velocity)
    ranges, bearings, families = [], [], []
    for _ in range(round(seconds / dt)):
        rel = obs - tgt
        d = strategy(GuidanceProblem((float(rel[0]), float(rel[1])), tuple(vt * dt), heading, 8.0, dt, 0.5))
        heading = d.heading
        obs = obs + 8.0 * dt * np.array([math.cos(heading), math.sin(heading)])
        tgt = tgt + vt * dt
        rel = obs - tgt
        ranges.append(float(np.hypot(*rel)))
        bearings.append(math.atan2(rel[1], rel[0]))
        families.append(d.family)
    return np.array(ranges), np.unwrap(bearings), families


def test_resolved_inside_the_band_it_circles_in_the_targets_frame() -> None:
    """(T2): a target driving at 2.2 m/s (under half the vehicle's 8 m/s). From 15 s on, the circle
    flown in the target's frame holds the range at orbit_radius (30 m) within 0.5 m, and turns the
    line of sight one way (the side taken on entry, held). `orbit`, which circles the estimate on
    the ground, drifts 4 m either side of it on the same target: the target's velocity is what
    holds it."""
    r, b, fams = _fly(PlanStrategy(CFG), (2.0, 1.0))
    assert set(fams[150:]) == {"orbit"}
    assert np.all(np.abs(r[150:] - 30.0) < 0.5), (r[150:].min(), r[150:].max())
    turned = np.diff(b[150:])
    assert np.all(turned > 0) or np.all(turned < 0)
    assert abs(b[-1] - b[150]) > math.pi  # more than half a turn in 25 s: ~V/R
    r_ground, _, _ = _fly(make_orbit(30.0), (2.0, 1.0))
    assert np.ptp(r_ground[150:]) > 4.0


def test_the_circle_keeps_the_way_the_vehicle_is_turning() -> None:
    """(T2)'s side is the tangent nearer the heading flown on entry: heading along the anticlockwise
    tangent, it circles anticlockwise (no turn-around); along the clockwise one, clockwise."""
    rel = (-30.0, 0.0)  # the observer 30 m south of the estimate: tangents are east (ccw) and west
    for side in (1, -1):
        prev = wrap_angle(orbit_course(rel, 30.0, side))
        plan = PlanStrategy(CFG)
        d = plan(GuidanceProblem(rel, (0.0, 0.0), prev, 8.0, 0.1, 0.5))
        assert plan.orbit_side == side and d.family == "orbit" and not d.turn_limited
        assert d.heading == pytest.approx(prev)


def test_a_target_faster_than_half_the_vehicle_gets_the_law_not_the_circle() -> None:
    """(T3) and the speed gate's hysteresis: at 0.6 V inside the band the decision is band's (the
    paper's law); at 0.4 V it circles; once circling it keeps circling up to ORBIT_SPEED_RATIO_EXIT,
    and a fresh strategy at that speed takes the law."""
    rel = (-30.0, -10.0)

    def decide(plan: PlanStrategy, ratio: float) -> HeadingDecision:
        p = GuidanceProblem(rel, (0.0, ratio * 8.0 * 0.1), 0.0, 8.0, 0.1, 0.5)
        return plan(p)

    fast = GuidanceProblem(rel, (0.0, 0.6 * 8.0 * 0.1), 0.0, 8.0, 0.1, 0.5)
    assert PlanStrategy(CFG)(fast) == BandStrategy(CFG)(fast)
    between = 0.5 * (ORBIT_SPEED_RATIO + ORBIT_SPEED_RATIO_EXIT)
    circling = PlanStrategy(CFG)
    assert decide(circling, 0.4).family == "orbit"
    assert decide(circling, between).family == "orbit"
    assert decide(circling, ORBIT_SPEED_RATIO_EXIT + 0.01).family != "orbit"
    assert decide(PlanStrategy(CFG), between).family != "orbit"
    # and in a loop: against a target at 4 m/s (0.5 V) the law lets the range swing across the band
    r, _, fams = _fly(PlanStrategy(CFG), (4.0, 0.0))
    assert "orbit" not in fams and np.ptp(r[150:]) > 20.0


def test_closed_loop_ring_start_plans_then_tracks_within_the_turn_limit() -> None:
    sc = load_scenario(config_file("scenarios", "ring-start.yaml"))
    rec = run_closed_loop(sc, "plan", run_seed(0, 0), record_problems=True)
    families = [d.family for _, d in rec.problems]
    assert "plan" in families[:50] and "plan" not in families[-50:]  # planned at the start, not at the end
    assert np.max(np.abs(rec.turn_rate)) <= 1.0 + 1e-9
    assert rec.error_m[-1] < 3.0


def test_hypotheses_within_metres_of_each_other_are_left_to_tracking() -> None:
    """No hypothesis dominates, but two lying 4 m apart (weighted spread 2 m, under
    SPREAD_HANDOVER_M) are resolved by the range tracking keeps: 30 m off, inside the band, it
    circles; 20 m apart it plans."""
    near = Hypotheses(np.array([[-30.0, -2.0], [-30.0, 2.0]]), np.zeros((2, 2)), np.array([0.5, 0.5]))
    plan = PlanStrategy(CFG)
    assert plan(_problem(near)).family == "orbit" and plan.planned == 0
    apart = Hypotheses(np.array([[-30.0, -10.0], [-30.0, 10.0]]), np.zeros((2, 2)), np.array([0.5, 0.5]))
    assert plan(_problem(apart)).family == "plan" and plan.planned == 1


def test_a_far_arc_of_hypotheses_is_closed_on_not_flown_along() -> None:
    """(P5): an arc of hypotheses 100 m east (beyond range_max, 40 m), +-60 degrees wide, the observer
    heading north. Every primitive separates so wide an arc about equally; the closing term turns it
    towards them (east: a positive turn rate in NED), at the limit."""
    bearings = np.radians(np.linspace(30.0, 150.0, 9))  # from north, east = 90
    rel = -100.0 * np.column_stack([np.cos(bearings), np.sin(bearings)])  # observer - hypothesis
    hyp = Hypotheses(rel, np.zeros((9, 2)), np.full(9, 1 / 9), height=20.0)
    d = PlanStrategy(CFG)(_problem(hyp))
    assert d.family == "plan"
    assert wrap_angle(d.heading) == pytest.approx(0.5 * 0.1)  # the hardest right turn, towards them


def test_primitives_are_scored_beside_the_hot_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The closed loop calls Localiser.refresh() after each step, as the service does once the
    setpoint has left: every planned step but the first of a planning stretch flies the turn rate
    chosen ahead, and step() scores no primitive for them (the 0.2-0.4 ms stays off the hot path)."""
    scored = {"step": 0, "refresh": 0}
    phase = ["step"]
    best = PlanStrategy._best_turn_rate
    refresh = Localiser.refresh

    def counted(self: PlanStrategy, p: GuidanceProblem) -> float:
        scored[phase[0]] += 1
        return best(self, p)

    def refreshing(self: Localiser, plan_ahead: bool = True) -> None:
        phase[0] = "refresh"
        try:
            refresh(self, plan_ahead)
        finally:
            phase[0] = "step"

    monkeypatch.setattr(PlanStrategy, "_best_turn_rate", counted)
    monkeypatch.setattr(Localiser, "refresh", refreshing)
    sc = load_scenario(config_file("scenarios", "ring-start.yaml"))
    rec = run_closed_loop(sc, "plan", run_seed(0, 0), record_problems=True)
    fams = [d.family for _, d in rec.problems]
    planned = [p for p, d in rec.problems if d.family == "plan"]
    stretches = sum(f == "plan" and (k == 0 or fams[k - 1] != "plan") for k, f in enumerate(fams))
    assert len(planned) >= 20
    assert sum(p.planned_turn_rate is None for p in planned) == stretches == scored["step"]
    assert scored["refresh"] >= len(planned) - stretches
    # the turn flown is the one chosen ahead, over the step's own dt
    p, d = next((p, d) for p, d in rec.problems if d.family == "plan" and p.planned_turn_rate is not None)
    assert d.heading == pytest.approx(wrap_angle(p.prev_heading + p.planned_turn_rate * p.dt))


class _Seen:
    """`plan`, recording the problems posed to it and those it was asked to plan ahead for."""

    def __init__(self) -> None:
        self.plan = PlanStrategy(CFG)
        self.posed: list[GuidanceProblem] = []
        self.ahead_for: list[GuidanceProblem] = []

    def __call__(self, p: GuidanceProblem) -> HeadingDecision:
        self.posed.append(p)
        return self.plan(p)

    def plan_ahead(self, p: GuidanceProblem) -> float | None:
        self.ahead_for.append(p)
        return self.plan.plan_ahead(p)


def test_the_turn_chosen_ahead_is_predicted_right_and_used_only_when_due() -> None:
    """refresh() plans on the problem one interval on: the observer moved along the command (the
    flight below flies it exactly), each hypothesis along its own velocity, turning from the
    command's heading. The next step uses that turn only if it is due: not once the caller dropped
    the command, not after a lost range, not on the range that restarts the track."""
    est = EstimatorConfig(sigma_r=1.0, range_geometry="horizontal", init=InitConfig(mode="ring"))
    seen = _Seen()
    loc = Localiser(est, CFG, strategy=seen)
    pos, vel, target = np.array([0.0, 0.0]), np.array([8.0, 0.0]), np.array([60.0, 40.0])
    rng = np.random.default_rng(3)
    checked, used, t, t_last, restarted_posing = 0, 0, 0.0, None, False
    for k in range(90):
        t = round(t + (0.2 if k == 40 else 0.1), 9)  # k = 40: one range lost
        if k == 30:
            loc.last_command = None  # the service does this when it was not flying guidance
        restarts = loc.tracker.reinitialisations
        r = float(np.hypot(*(pos - target))) + (80.0 if 55 <= k < 76 else rng.standard_normal())
        n_posed = len(seen.posed)
        res = loc.step(RangeMeasurement(t, r), OwnState(t, tuple(pos), tuple(vel), 0.0))
        new = seen.posed[n_posed:]
        if new and new[0].planned_turn_rate is not None:
            used += 1
        if k in (30, 40, 41) or loc.tracker.reinitialisations != restarts:
            assert all(p.planned_turn_rate is None for p in new), k
        if res.command is not None:
            vel = np.array(res.command.velocity)
        interval = 0.1 if t_last is None or k == 30 else t - t_last  # since the last command
        bank = loc.tracker.bank
        n_ahead = len(seen.ahead_for)
        loc.refresh()
        if len(seen.ahead_for) > n_ahead and bank is not None:
            p, cmd = seen.ahead_for[-1], res.command
            assert cmd is not None and p.prev_heading == cmd.heading and p.dt == pytest.approx(0.1)
            # one interval on: the observer along the command, each hypothesis along its velocity
            ahead = (pos + interval * vel) - (bank.x[:, :2] + interval * bank.x[:, 2:4])
            assert p.hypotheses is not None
            np.testing.assert_allclose(p.hypotheses.rel_pos, ahead, atol=1e-9)
            checked += 1
        pos = pos + 0.1 * vel
        t_last = t if res.command is not None else t_last
        restarted_here = loc.tracker.reinitialisations != restarts
        restarted_posing = restarted_posing or (restarted_here and bool(new))
    assert restarted_posing  # the 20th outlier in a row restarted the track, and it was flown on
    assert checked >= 10 and used >= 10  # it did plan ahead, and fly what it planned
