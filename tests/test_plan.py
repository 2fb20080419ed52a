"""`plan` (guidance/plan.py): fly what separates the ring's hypotheses, keep clear of them, then band."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rangeloc_sim.scenario import load_scenario

from rangeloc_mav.config import EstimatorConfig, GuidanceConfig, InitConfig
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.evaluation.closed_loop import run_closed_loop, run_seed
from rangeloc_mav.guidance.band import BandStrategy
from rangeloc_mav.guidance.law import HeadingDecision, wrap_angle
from rangeloc_mav.guidance.plan import PlanStrategy
from rangeloc_mav.guidance.strategies import GuidanceProblem, Hypotheses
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


def test_without_hypotheses_it_is_band() -> None:
    p = _problem(None)
    assert PlanStrategy(CFG)(p) == BandStrategy(CFG)(p)
    dominant = Hypotheses(np.array([[-30.0, -20.0], [-30.0, 20.0]]), np.zeros((2, 2)), np.array([0.95, 0.05]))
    assert PlanStrategy(CFG)(_problem(dominant)) == BandStrategy(CFG)(_problem(dominant))


def test_closed_loop_ring_start_plans_then_bands_within_the_turn_limit() -> None:
    sc = load_scenario(config_file("scenarios", "ring-start.yaml"))
    rec = run_closed_loop(sc, "plan", run_seed(0, 0), record_problems=True)
    families = [d.family for _, d in rec.problems]
    assert "plan" in families[:50] and "plan" not in families[-50:]  # planned at the start, not at the end
    assert np.max(np.abs(rec.turn_rate)) <= 1.0 + 1e-9
    assert rec.error_m[-1] < 3.0


def test_hypotheses_within_metres_of_each_other_are_left_to_band() -> None:
    """No hypothesis dominates, but two lying 4 m apart (weighted spread 2 m, under
    SPREAD_HANDOVER_M) are resolved by the range band keeps: it is band; 20 m apart it plans."""
    near = Hypotheses(np.array([[-30.0, -2.0], [-30.0, 2.0]]), np.zeros((2, 2)), np.array([0.5, 0.5]))
    plan = PlanStrategy(CFG)
    assert plan(_problem(near)) == BandStrategy(CFG)(_problem(near)) and plan.planned == 0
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
