"""The one localisation step that the offline simulator and the live service both run.

Per accepted range: estimator predict/update (TargetTracker), then the heading strategy on the
updated estimate, then a velocity + yaw command. Pure and synchronous: time comes in with the
data (the sender's clock), the caller supplies the observer state at the measurement's time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rangeloc_mav.config import EstimatorConfig, GuidanceConfig
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.estimation.tracker import TargetTracker, TrackerUpdate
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
    """Fly `heading` at `speed`: velocity (north, east) m/s and yaw rad (yaw = heading)."""

    time_s: float
    heading: float
    speed: float
    velocity: tuple[float, float]
    decision: HeadingDecision

    @property
    def yaw(self) -> float:
        return self.heading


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
    ) -> None:
        self.guidance = guidance
        self.tracker = TargetTracker(estimator)
        self.strategy = strategy if strategy is not None else make_strategy(guidance, rng)
        self.last_command: Command | None = None
        # only `plan` reads the ring bank's hypotheses: the others do not pay for building them
        self._wants_hypotheses = guidance.strategy == "plan"

    def _hypotheses(self, own: OwnState, range_sigma: float) -> Hypotheses | None:
        """The ring bank's hypotheses relative to the observer (None once one filter runs)."""
        bank = self.tracker.bank
        if bank is None:
            return None
        x = bank.x
        rel = np.column_stack([own.position[0] - x[:, 0], own.position[1] - x[:, 1]])
        cfg = self.tracker.config
        height = 0.0 if cfg.range_geometry == "horizontal" else -cfg.target_altitude - own.down
        sigma = range_sigma if math.isfinite(range_sigma) else cfg.sigma_r
        return Hypotheses(rel, x[:, 2:4].copy(), bank.weights, height, sigma)

    def reset(self) -> None:
        self.tracker.reset()
        self.last_command = None

    def step(self, measurement: RangeMeasurement, own: OwnState) -> StepResult:
        """Use one range taken at `own.time_s` from `own.position`; return the next command."""
        update = self.tracker.process(measurement, own.ned)
        est = update.estimate
        if est is None or not est.healthy:
            return StepResult(update, None)
        last = self.last_command
        prev = own.heading if last is None else last.heading
        # dt of this step: the time since the last command, never more than the nominal period,
        # so that the heading change per step stays within max_turn_rate * dt of real time.
        dt = self.guidance.period
        if last is not None:
            dt = min(max(measurement.time_s - last.time_s, _MIN_STEP_S), dt)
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
            hypotheses=self._hypotheses(own, est.range_sigma_m) if self._wants_hypotheses else None,
        )
        decision = self.strategy(problem)
        heading = wrap_angle(decision.heading)
        speed = self.guidance.speed
        command = Command(
            time_s=measurement.time_s,
            heading=heading,
            speed=speed,
            velocity=(speed * math.cos(heading), speed * math.sin(heading)),
            decision=decision,
        )
        self.last_command = command
        return StepResult(update, command)
