"""TargetModelSet: the target's motion model learned from the ranges, as their noise is (noise.py).

`estimator.q` says how hard the target may accelerate. A user sets it for the worst case (a car
that may turn, a walker who may stop), and most of the time the target is parked or goes straight.
A constant-velocity filter told too large a q forgets its old ranges too soon: a tangential error
that the path has not yet removed stays open. On the multicopter campaign, with only q changed from
0.01 to 0.001, within 3 m at 30 s went from 98.5% to 99.5% on seed 2, and its one run above 10 m
after 30 s went away (docs/guidance.md, "The target model, measured"). A filter told too small a q
lags a target that does manoeuvre. Neither q is right for every target, and neither is known
beforehand.

So two trackers (tracker.py) run on every range. They are identical but for q: the configured q
(the target may accelerate as the user said) and LOW_Q_FACTOR times it (the target goes straight).
Each range's log-likelihood under each model's prediction (TrackerUpdate.loglik, the NIS clipped
at the gate, so an outlier costs both alike) goes into a score with a fading memory:

    (M1) L_j <- exp(-dt / MEMORY_S) L_j + ln p_j(z_k | z_1 .. z_k-1)
    (M2) leader = argmax_j (L_j + ln pi_j),   pi = (1, STEADY_PRIOR_ODDS)   (the leader keeps a tie)

L_j + ln pi_j is the log posterior of model j, up to a constant, in a static multiple-model
estimator (Magill 1965; Bar-Shalom, Li & Kirubarajan 2001, sec. 11.6) whose likelihoods fade, so
that a target that starts to manoeuvre after a long straight run takes over within a few seconds.
The prior odds do not fade: a target is taken to go straight unless its ranges say otherwise.
The steadier model leads from the first range. The leader is the estimator: its update, state
and bank are the ones returned, not a mixture of the two: the two may be in different phases (a
ring bank and a single EKF), and guidance plans over one bank's hypotheses. Its covariance is not:

    (M3) while the steadier model (1) leads:  x = x_1,  P = P_0 + (x_1 - x_0)(x_1 - x_0)^T

P_1 holds only if the target does not accelerate, and ranges tell that late: a tangential error
shows in them only once the path turns it radial. If the target does accelerate as configured, x_0
is the best estimate from the ranges, its error is orthogonal to any function of them, and so the
error of x_1 has covariance P_0 + E[(x_1 - x_0)(x_1 - x_0)^T]. If it does not, (M3) is
conservative. So the estimate keeps the accuracy the steadier model buys and claims only what
the user's q allows. Measured on issue 3's closed-loop NEES runs (evaluation/nees.py law_run, the
target accelerating at the configured q, after 5 s): with P_1, mean NEES 14.5 and no step inside
the 95% band (40 runs); with (M3), the estimate after catch_up(), 92.4% and 3.85 (100 runs; the
command-time estimate, the configured model predicted: 90%, 3.68 on 40). `converged` follows
(M3)'s sigma; `healthy` is the leader's, unless (M3) is not finite.

The leader runs in process(), on the hot path, with the configured model's prediction for (M3).
The other model's update runs in catch_up(), beside it: Localiser.refresh calls it after the
command has left, and process() calls it first if nobody did. A switch of leader takes effect
there. The results are the same either way.

Counters (accepted, rejected, rejections_by_reason, reinitialisations, starts) are the set's own,
counted from the leader's updates. A change of leader is neither a start nor a re-initialisation:
both models follow the same target on the same ranges, and while both still run a ring bank (where
the scores are closest and the leader changes most) their banks differ only in how fast the
hypotheses' covariances grow. Two exceptions make it one. A model that restarted on its own while
it followed (its ranges fitted it badly) leads a track nobody has seen start: a switch onto it
within MEMORY_S of that start counts as a re-initialisation, and the next update says so (later,
it has followed the same ranges for a whole memory, like any follower). When both models start on the same
range (a restart of the target, the clock going back), the scores start again too, and the
steadier model leads, as at the first range.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from rangeloc_mav.config import EstimatorConfig
from rangeloc_mav.estimation.ekf import RangeEKF
from rangeloc_mav.estimation.estimate import Estimate
from rangeloc_mav.estimation.initiator import RingBank
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.estimation.noise import RangeNoiseEstimator
from rangeloc_mav.estimation.tracker import TargetTracker, TrackerUpdate

# The steadier model's q, as a fraction of the configured one: an order of magnitude, the step
# measured on the campaign (q 0.01 -> 0.001). The larger q stays the user's: it is the worst case.
LOW_Q_FACTOR = 0.1
# (M1)'s memory, s: long enough that the two models' predictions have parted (a tangential error
# grows as q t^3), short enough that a manoeuvre after a long straight run is followed within a
# few seconds (a gated range costs the steady model gate/2 = 7.6 nats more each).
MEMORY_S = 10.0
# (M2)'s prior odds of the steadier model: a target goes straight (or is parked) far more often
# than it manoeuvres. Without them the two banks of a ring start, which predict the ranges almost
# alike, trade the lead on noise: seed 2 of the campaign then had a run above 10 m after 30 s
# (10.1 m), with the steadier model 0.6 m off and the leader 2-4.6 m off for 14 s. With odds of 10
# (2.3 nats) every seed 0-5 meets issue 17's goals; the price is the gentle turn of manoeuvring.yaml
# (docs/estimator.md, "The target model, learned").
STEADY_PRIOR_ODDS = 10.0
_LOG_PRIOR = (0.0, math.log(STEADY_PRIOR_ODDS))


class TargetModelSet:
    """Two TargetTrackers (q and LOW_Q_FACTOR q); the one whose ranges fit better is the estimator."""

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        steady = dataclasses.replace(config, q=config.q * LOW_Q_FACTOR)
        self.models: tuple[TargetTracker, TargetTracker] = (TargetTracker(config), TargetTracker(steady))
        self.reset()

    def reset(self) -> None:
        """Forget the target in both models and zero the counters."""
        for model in self.models:
            model.reset()
        self.scores = [0.0, 0.0]  # (M1)
        self.lead = 1  # the steadier model, until the ranges say otherwise
        self.switches = 0
        self._scored_at = math.nan
        self._leader_loglik: float | None = None
        self._leader_started = False  # the leader started a track on the pending range
        self._started_alone = [math.nan, math.nan]  # when a model's track started while it followed
        self._announce_restart = False  # the next update is a re-initialisation (a switch onto one)
        self._pending: tuple[RangeMeasurement, tuple[float, float, float]] | None = None
        self.accepted = 0
        self.rejected = 0
        self.rejections_by_reason: dict[str, int] = {}
        self.reinitialisations = 0
        self.starts = 0
        self.last_reinit_reason: str | None = None

    # --- the leader's state, as TargetTracker's --------------------------------------------------

    @property
    def leader(self) -> TargetTracker:
        return self.models[self.lead]

    @property
    def q(self) -> float:
        """The leader's q (m^2/s^3): the target model the estimate is made with."""
        return self.leader.config.q

    @property
    def noise(self) -> RangeNoiseEstimator:
        return self.leader.noise  # learned from the ranges alone: the same in both models

    @property
    def noise_scale(self) -> float:
        """The learned noise scale the leader's filters use now (TargetTracker.noise_scale)."""
        return self.leader.noise_scale

    @property
    def range_sigma_m(self) -> float:
        """The last range's sigma as the leader's filters take it (TargetTracker.range_sigma_m)."""
        return self.leader.range_sigma_m

    @property
    def mode(self) -> str:
        return self.leader.mode

    @property
    def time_s(self) -> float | None:
        return self.leader.time_s

    @property
    def filter(self) -> RangeEKF | None:
        return self.leader.filter

    @property
    def bank(self) -> RingBank | None:
        return self.leader.bank

    def estimate(self) -> Estimate | None:
        return self._widened(self.leader.estimate())

    def estimate_at(self, time_s: float) -> Estimate | None:
        return self._widened(self.leader.estimate_at(time_s))

    def _widened(self, estimate: Estimate | None) -> Estimate | None:
        """(M3): the steadier model's estimate with the configured model's covariance, widened by
        their difference (on the hot path the configured model is one range behind: predicted).
        While the configured model still runs a ring bank, its mixture covariance spans the
        hypotheses it has not ruled out, so the steadier model's single EKF is not `converged`
        until that bank collapses too: the larger q has not yet excluded them."""
        if estimate is None or self.lead == 0:
            return estimate
        configured = self.models[0].state_at(estimate.time_s)
        if configured is None:
            return estimate
        x0, p0 = configured
        d = np.array([*estimate.position, *estimate.velocity]) - x0
        p = p0 + np.outer(d, d)  # (M3)
        if not np.isfinite(p).all():
            return dataclasses.replace(estimate, healthy=False, converged=False)
        widened = dataclasses.replace(estimate, covariance=p)
        return dataclasses.replace(
            widened, converged=estimate.converged and widened.position_sigma_m < self.config.converged_radius)

    def mean_nis(self) -> float | None:
        return self.leader.mean_nis()

    # --- the step -------------------------------------------------------------------------------

    def process(self, m: RangeMeasurement, observer_position: tuple[float, float, float]) -> TrackerUpdate:
        """TargetTracker.process on the leader; the other model gets the range in catch_up()."""
        self.catch_up()
        leader = self.leader
        reinits, starts = leader.reinitialisations, leader.starts
        update = leader.process(m, observer_position)
        if update.estimate is not None:
            update = dataclasses.replace(update, estimate=self._widened(update.estimate))
        if self._announce_restart:
            self._announce_restart = False
            update = dataclasses.replace(update, reinitialised=True)
        if update.accepted:
            self.accepted += 1
        else:
            self.rejected += 1
            reason = update.rejection.reason if update.rejection is not None else "?"
            self.rejections_by_reason[reason] = self.rejections_by_reason.get(reason, 0) + 1
        if leader.reinitialisations != reinits:
            self.reinitialisations += leader.reinitialisations - reinits
            self.last_reinit_reason = leader.last_reinit_reason
        self.starts += leader.starts - starts
        self._leader_started = leader.starts != starts
        self._leader_loglik = update.loglik
        self._pending = (m, observer_position)
        return update

    def catch_up(self) -> None:
        """The other model's step on the last range, then (M1)-(M2). A no-op when it is done."""
        if self._pending is None:
            return
        m, observer_position = self._pending
        self._pending = None
        other = 1 - self.lead
        follower = self.models[other]
        starts = follower.starts
        mine, theirs = self._leader_loglik, follower.process(m, observer_position).loglik
        if follower.starts != starts:
            if self._leader_started:  # a new track for both: as at the first range
                self.scores, self._scored_at = [0.0, 0.0], math.nan
                self._started_alone = [math.nan, math.nan]
                self._switch(1, m.time_s)
                return
            self._started_alone[other] = m.time_s
        if mine is None or theirs is None or not math.isfinite(mine + theirs):
            return  # a range that (re)started a model, or was not a measurement: no evidence
        loglik = (mine, theirs) if self.lead == 0 else (theirs, mine)
        dt = 0.0 if math.isnan(self._scored_at) else max(m.time_s - self._scored_at, 0.0)
        fade = math.exp(-dt / MEMORY_S)
        self._scored_at = m.time_s
        self.scores = [fade * s + ll for s, ll in zip(self.scores, loglik, strict=True)]  # (M1)
        if self.scores[other] + _LOG_PRIOR[other] > self.scores[self.lead] + _LOG_PRIOR[self.lead]:  # (M2)
            self._switch(other, m.time_s)

    def _switch(self, lead: int, time_s: float) -> None:
        if lead == self.lead:
            return
        self.lead = lead
        self.switches += 1
        started, self._started_alone[lead] = self._started_alone[lead], math.nan
        # Its track is new to whoever reads the estimate if it started within the scores' memory:
        # older, it has followed the leader's ranges for a whole memory, like any other follower.
        if time_s - started < MEMORY_S:  # False for NaN: no solo start
            self.starts += 1
            self.reinitialisations += 1
            self.last_reinit_reason = ("target model switched to a track restarted while it followed: "
                                       f"{self.leader.last_reinit_reason}")
            self._announce_restart = True
