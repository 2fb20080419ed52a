"""The one localisation step that the offline simulator and the live service both run.

Per range (accepted or rejected): estimator predict/update (TargetModelSet), then the heading
strategy on the estimate, then a velocity + yaw command with the clearance rule applied (every
strategy's: guidance/clearance.py). Pure and synchronous: time comes in with the data (the
sender's clock), the caller supplies the observer state at the measurement's time.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rangeloc_mav.config import EstimatorConfig, GuidanceConfig, SafetyConfig
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.estimation.model_set import TargetModelSet
from rangeloc_mav.estimation.tracker import TrackerUpdate
from rangeloc_mav.guidance.clearance import RangeClearance
from rangeloc_mav.guidance.law import HeadingDecision, wrap_angle
from rangeloc_mav.guidance.strategies import GuidanceProblem, HeadingStrategy, Hypotheses, make_strategy

# Below this interval two ranges are treated as one step (duplicates, clock jitter).
_MIN_STEP_S = 1e-3


@dataclass(frozen=True, slots=True)
class OwnState:
    """The observer at one instant: local NED horizontal position (m) and down (m), velocity (m/s),
    heading (rad). The estimator uses the full 3-D position (a slant range); the guidance the
    horizontal part."""

    time_s: float
    position: tuple[float, float]
    velocity: tuple[float, float] = (0.0, 0.0)
    heading: float = 0.0
    down: float = 0.0

    @property
    def ned(self) -> tuple[float, float, float]:
        return (self.position[0], self.position[1], self.down)


@dataclass(frozen=True, slots=True)
class Command:
    """Fly `velocity` (north, east) m/s with yaw rad = `heading`: the strategy's `heading` at
    `speed`, less what the clearance rule removed (`limited`: None, "estimate" or "measured range")."""

    time_s: float
    heading: float
    speed: float
    velocity: tuple[float, float]
    decision: HeadingDecision
    limited: str | None = None


@dataclass(frozen=True, slots=True)
class _Flown:
    """The last step as refresh() needs it: its problem and command, the estimate's velocity (m/s),
    the time since the step before (s), and the estimator's track then (_track)."""

    problem: GuidanceProblem
    command: Command
    target_velocity: tuple[float, float]
    interval_s: float
    track: tuple[int, int]


@dataclass(frozen=True, slots=True)
class _TurnAhead:
    """A turn rate (rad/s) chosen by refresh() for one step: the one after `after`, due one interval
    (s) after it, on the estimator's `track` (_track)."""

    after: Command
    interval_s: float
    rate: float
    track: tuple[int, int]


@dataclass(frozen=True, slots=True)
class StepResult:
    update: TrackerUpdate
    command: Command | None


class Localiser:
    """Estimator + guidance, one step per range measurement."""

    def __init__(
        self,
        estimator: EstimatorConfig,
        guidance: GuidanceConfig,
        strategy: HeadingStrategy | None = None,
        rng: np.random.Generator | None = None,
        min_standoff: float = SafetyConfig.min_standoff,
    ) -> None:
        """`min_standoff`: safety.min_standoff, m, the clearance rule's 3-D distance."""
        self.guidance = guidance
        self.tracker = TargetModelSet(estimator)
        self.clearance = RangeClearance(min_standoff)
        self.strategy = strategy if strategy is not None else make_strategy(guidance, rng, min_standoff)
        self.last_command: Command | None = None
        # only `plan` reads the ring bank's hypotheses: the others do not pay for building them
        self._wants_hypotheses = guidance.strategy == "plan"
        # a strategy that plans ahead (`plan`) makes the next step's choice in refresh(), after the
        # command has left, and gets it back in that step's problem (planned_turn_rate)
        self._plan_ahead: Callable[[GuidanceProblem], float | None] | None = getattr(
            self.strategy, "plan_ahead", None)
        self._flown: _Flown | None = None  # the last step, for refresh()
        self._ahead: _TurnAhead | None = None

    def _height(self, own: OwnState) -> float:
        """The observer's height above the target (m; 0 when the ranges are horizontal)."""
        cfg = self.tracker.config
        return 0.0 if cfg.range_geometry == "horizontal" else -cfg.target_altitude - own.down

    def _hypotheses(self, own: OwnState, sigma: float) -> Hypotheses | None:
        """The ring bank's hypotheses relative to the observer (None once one filter runs)."""
        bank = self.tracker.bank
        if bank is None:
            return None
        x = bank.x
        rel = np.column_stack([own.position[0] - x[:, 0], own.position[1] - x[:, 1]])
        return Hypotheses(rel, x[:, 2:4].copy(), bank.weights, self._height(own), sigma)

    def reset(self) -> None:
        self.tracker.reset()
        self.clearance.reset()
        self.last_command = None
        self._flown = self._ahead = None

    def _kept_command_cleared(self, own: OwnState) -> Command | None:
        """No estimate to fly on: the command being flown (the last one) under the clearance rule
        on the measured range alone (no direction), or None when the rule leaves it as it is.

        The rule gets the strategy's command (its speed along its heading), not the velocity the
        rule left of it: after a stop that would be zero, and a flee needs a speed to flee at."""
        last = self.last_command
        if last is None:
            return None
        asked = (last.speed * math.cos(last.heading), last.speed * math.sin(last.heading))
        clear = self.clearance.apply(asked, own.position, own.position, self._height(own),
                                     self.tracker.config.sigma_r, own_velocity=own.velocity)
        if clear.limited is None:
            return None
        return dataclasses.replace(last, time_s=own.time_s, velocity=clear.velocity, limited=clear.limited)

    def step(self, measurement: RangeMeasurement, own: OwnState) -> StepResult:
        """Use one range taken at `own.time_s` from `own.position`; return the next command."""
        # a turn chosen ahead is for this step or none: taken (or dropped) first, whatever follows
        ahead = self._ahead
        self._ahead = self._flown = None
        self.clearance.observe(measurement.time_s, measurement.range_m, own.velocity)
        update = self.tracker.process(measurement, own.ned)
        est = update.estimate
        if est is None or not est.healthy:
            return StepResult(update, self._kept_command_cleared(own))
        last = self.last_command
        prev = own.heading if last is None else last.heading
        # dt of this step: the time since the last command, never more than the nominal period,
        # so that the heading change per step stays within max_turn_rate * dt of real time.
        dt = interval = self.guidance.period
        if last is not None:
            interval = max(measurement.time_s - last.time_s, _MIN_STEP_S)
            dt = min(interval, dt)
        sigma = est.range_sigma_m if math.isfinite(est.range_sigma_m) else self.tracker.config.sigma_r
        rel = (own.position[0] - est.position[0], own.position[1] - est.position[1])
        if rel[0] == 0.0 and rel[1] == 0.0:  # estimate on top of us: keep the heading
            rel = (1e-6 * math.cos(prev), 1e-6 * math.sin(prev))
        problem = GuidanceProblem(
            rel_pos=rel,
            target_step=(est.velocity[0] * dt, est.velocity[1] * dt),
            prev_heading=prev,
            speed=self.guidance.speed,
            dt=dt,
            max_turn_rate=self.guidance.max_turn_rate,
            hypotheses=self._hypotheses(own, sigma) if self._wants_hypotheses else None,
            planned_turn_rate=ahead.rate if self._is_due(ahead, last, measurement.time_s) else None,
        )
        decision = self.strategy(problem)
        heading = wrap_angle(decision.heading)
        speed = self.guidance.speed
        clear = self.clearance.apply((speed * math.cos(heading), speed * math.sin(heading)),
                                     own.position, est.position, self._height(own), sigma,
                                     est.position_sigma_m, est.velocity, own.velocity)
        command = Command(
            time_s=measurement.time_s,
            heading=heading,
            speed=speed,
            velocity=clear.velocity,
            decision=decision,
            limited=clear.limited,
        )
        self.last_command = command
        self._flown = _Flown(problem, command, est.velocity, interval, self._track())
        return StepResult(update, command)

    def _is_due(self, ahead: _TurnAhead | None, last: Command | None, time_s: float) -> bool:
        """Was `ahead` chosen for this step: right after the command it followed (not one the caller
        dropped), about one interval later (not after a lost range, nor a burst), on the same track
        (no restart nor change of target model in between, nor on this range)?"""
        return (ahead is not None and last is ahead.after
                and abs(time_s - ahead.after.time_s - ahead.interval_s) < 0.5 * ahead.interval_s
                and self._track() == ahead.track)

    def _track(self) -> tuple[int, int]:
        """What the estimate is made on: the estimator's start count and its target model's (a
        turn planned on one model's bank is not flown on the other's)."""
        return self.tracker.starts, self.tracker.switches

    def refresh(self, plan_ahead: bool = True) -> None:
        """Beside the hot path, after the last step's command has left: the estimator's other target
        model takes the range (TargetModelSet.catch_up), and with `plan_ahead` a strategy that plans
        ahead chooses the next step's turn rate now, on the problem predicted one interval on (the
        observer along the command, each hypothesis and the estimate along their own velocities;
        the interval is the last one between ranges). Optional: without it, the next step() does
        both, on the hot path."""
        self.tracker.catch_up()
        flown, self._flown = self._flown, None
        if (not plan_ahead or self._plan_ahead is None or flown is None or flown.problem.hypotheses is None
                or self._track() != flown.track):  # a new track, or the other model's bank: not this one
            return  # nothing to plan over (no ring bank): the next step is band's, and cheap
        p, command, h = flown.problem, flown.command, flown.interval_s
        v_obs = np.array(command.velocity)
        v_tgt = np.array(flown.target_velocity)
        hyp = p.hypotheses
        assert hyp is not None  # returned above otherwise
        # rel_pos = observer - hypothesis, each moving at its own velocity
        hyp = dataclasses.replace(hyp, rel_pos=hyp.rel_pos + (v_obs - hyp.velocity) * h)
        rel = np.array(p.rel_pos) + (v_obs - v_tgt) * h
        dt = min(h, self.guidance.period)  # as step() will take it
        nxt = dataclasses.replace(
            p, rel_pos=(float(rel[0]), float(rel[1])),
            target_step=(float(v_tgt[0] * dt), float(v_tgt[1] * dt)),
            prev_heading=command.heading, dt=dt, hypotheses=hyp, planned_turn_rate=None)
        rate = self._plan_ahead(nxt)
        if rate is not None:
            self._ahead = _TurnAhead(command, h, rate, flown.track)
