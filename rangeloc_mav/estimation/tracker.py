"""TargetTracker: the one estimator component the localiser uses.

A start is a ring bank (no prior, or a prior that is wide for its distance: initiator.py) or one
EKF (a prior over which the range is nearly linear), and one EKF once the bank collapses.

Per range: sanity check -> (start | re-start) -> predict -> NIS gate -> update -> health check.
Pure and synchronous: time comes in with the data, nothing here reads a clock or does I/O.

Re-initialisation rules (the new filter starts from the measurement being processed):
- time going backwards (m.time_s earlier than the filter's time): an autopilot reboot resets
  time_boot_ms to 0, and a negative dt cannot be predicted, so the filter restarts;
- a gap longer than `max_predict_gap` since the filter's time: the prediction would be
  meaningless, restart;
- `max_consecutive_rejections` gate rejections in a row: the filter, not the sensor, is wrong;
- an unhealthy filter after an update (NaN/inf, not SPD, collapsed or exploded covariance);
- the consistency monitor: the mean NIS of the single EKF's last `consistency_window` accepted
  ranges above `consistency_nis` (a filter that fits its ranges has mean NIS 1). A confidently
  wrong filter (a wrong mode of the start, sigma collapsing on a phantom) keeps accepting ranges
  it fits worse and worse long before a run of gate rejections says so. A filter that had been
  converged for `widen_min_track` s when the window began is widened instead (a target manoeuvre
  raises a constant-velocity filter's NIS legitimately; see _widen), once per `inflate_hold`.
A restart uses `init.reinit_mode` (default `ring`, around the current range); `prior` re-uses the
configured prior. The very first start uses `init.mode`. Wherever `prior` is asked for but
`init.position` is None, the tracker falls back to `ring`: there is nothing else to start from.

A bank that ran for RingBank.HOVER_RESTART_S or longer on a hovering observer (within
RingBank.HOVER_RADIUS_M of where it started) is dealt with on the first range after the observer
leaves (RingBank.left_hover): ranges from one point say nothing about the bearing, yet the
hypotheses gain spurious information from them. A ring bank is started again from that range (a
fresh ring: what the hover told it, the range, the fresh ring has too); a prior bank, whose
weights carry the prior, has its hypotheses' tangential and velocity covariance reopened
(RingBank.reopen). Neither is a re-initialisation. A bank whose observer set off at once has its
velocity prior split instead (RingBank.split_velocity).

Readings that are not measurements (check_range: NaN/inf time or range, range <= 0, outside
[min_range, max_range], bad sigma; or a non-finite observer position) are rejected before any
filter sees them and do not count toward the consecutive-rejection rule: a sensor sending
garbage says nothing about whether the filter is wrong.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from rangeloc_mav.config import EstimatorConfig
from rangeloc_mav.estimation.batch import StartBatch
from rangeloc_mav.estimation.ekf import RangeEKF, chi2_1_quantile, transition
from rangeloc_mav.estimation.estimate import Estimate
from rangeloc_mav.estimation.initiator import RingBank, prior_filter, prior_is_nonlinear
from rangeloc_mav.estimation.measurements import RangeMeasurement, Rejection, check_range
from rangeloc_mav.estimation.noise import RangeNoiseEstimator
from rangeloc_mav.estimation.range_model import Geometry, geometry, range_sigma, slant_range

log = logging.getLogger(__name__)

GATE_REASON = "innovation outside gate"


@dataclass(frozen=True, slots=True)
class TrackerUpdate:
    """What one call of TargetTracker.process did.

    accepted: the range was used (updated the filter or started it).
    rejection: why not, when not accepted.
    estimate: the estimate after this call (None only before any usable estimate exists).
    reinitialised: the filter was restarted on this call (not set for the very first start);
        from TargetModelSet also on the call after a switch onto a track restarted while it followed.
    loglik: ln p(range | the ranges before it) under the filter's (or bank's) prediction, with the
    NIS clipped at the gate, Eq. (12) of ekf.py; None when this range started a filter or was not a
    measurement (it is set on a range that inflated the filter, and NaN when the estimate sits on
    the observer). What the target model set (model_set.py) weighs the models by; it skips None and
    NaN.
    """

    accepted: bool
    rejection: Rejection | None
    estimate: Estimate | None
    reinitialised: bool
    loglik: float | None = None


class TargetTracker:
    """Range-only target tracker: a bank (ring or prior) or a prior EKF at the start, one EKF afterwards."""

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.gate = chi2_1_quantile(config.gate_probability)
        self.reset()

    def reset(self) -> None:
        """Forget the target (and the learned range noise) and zero the counters."""
        self.noise = RangeNoiseEstimator()
        self._ekf: RangeEKF | None = None
        self._bank: RingBank | None = None
        self._batch: StartBatch | None = None
        # the ranges the ring bank accepted in its last COLLAPSE_BATCH_S: (t, z, sigma, geometry,
        # the learned noise scale sigma was computed with)
        self._ring_ranges: deque[tuple[float, float, float, Geometry, float]] = deque()
        self._shadow: RangeEKF | None = None  # the state kept from before an inflation (see _inflate)
        self._shadow_run = 0  # ranges in a row the shadow accepted
        self._inflated_at = -math.inf
        self._widened_at = -math.inf  # when the consistency monitor last widened (see _widen)
        self._single_since = math.inf  # when the current single EKF started (prior start or collapse)
        self._converged_since = math.inf  # when the single EKF's estimate first was converged
        self._shadow_converged = (math.inf, False)  # _converged_since, _settled of the inflated track
        # the start is over: a single EKF, converged, the batch start done, not widened or inflated
        # since (noise_scale: the learned noise at face value, noise.py (N6))
        self._settled = False
        self._nominal_sigma = self.config.sigma_r  # the last range's nominal sigma (range_sigma_m)
        self._run_started = math.inf  # time of the first rejection of the current run
        self._consecutive_rejections = 0
        self._nis: deque[tuple[float, float]] = deque(maxlen=max(1, self.config.consistency_window))
        self._nis_t: deque[float] = deque(maxlen=max(1, self.config.consistency_window))
        self._window_cache: tuple[float, int, tuple[float, float], float] | None = None
        self.accepted = 0
        self.rejected = 0
        self.rejections_by_reason: dict[str, int] = {}
        self.reinitialisations = 0
        self.starts = 0  # every (re)start of a filter or bank, the hover's included: a new track
        self.last_reinit_reason: str | None = None
        self._loglik: float | None = None  # TrackerUpdate.loglik of the range being processed

    # --- state --------------------------------------------------------------------------------

    @property
    def mode(self) -> str:
        """'empty' before the first range, 'ring' while a bank (ring or prior) runs, 'ekf' afterwards."""
        if self._bank is not None:
            return "ring"
        return "ekf" if self._ekf is not None else "empty"

    @property
    def time_s(self) -> float | None:
        if self._bank is not None:
            return self._bank.time_s
        return None if self._ekf is None else self._ekf.time_s

    @property
    def filter(self) -> RangeEKF | None:
        """The single EKF (None while the ring bank runs); read-only use, for tests and logs."""
        return self._ekf

    @property
    def bank(self) -> RingBank | None:
        return self._bank

    def estimate(self) -> Estimate | None:
        """The current estimate at the filter's own time."""
        return self._estimate(None)

    def estimate_at(self, time_s: float) -> Estimate | None:
        """Prediction to time_s without an update and without changing the tracker.
        A time_s earlier than the filter's time returns the estimate at the filter's time."""
        if not math.isfinite(time_s):
            return self._estimate(None)
        return self._estimate(time_s)

    def state_at(self, time_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """estimate_at's state and covariance alone (no health checks, no Estimate): for
        TargetModelSet's (M3), on the hot path."""
        return self._state(time_s if math.isfinite(time_s) else None)  # as estimate_at

    def _state(self, time_s: float | None) -> tuple[np.ndarray, np.ndarray] | None:
        if self._bank is not None:
            return self._bank.estimate(time_s)
        if self._ekf is None:
            return None
        if time_s is None or time_s <= self._ekf.time_s:
            return self._ekf.x.copy(), self._ekf.P.copy()
        return self._ekf.predicted(time_s)

    def _estimate(self, time_s: float | None) -> Estimate | None:
        state = self._state(time_s)
        if state is None:
            return None
        x, p = state
        if self._bank is not None:
            t = self._bank.time_s
            healthy = self._bank.health(self.config.max_position_sigma) is None
        else:
            assert self._ekf is not None
            t = self._ekf.time_s
            healthy = self._ekf.health(self.config.max_position_sigma) is None
        if time_s is not None and time_s > t:
            t = time_s
        sigma2 = p[0, 0] + p[1, 1]
        healthy = healthy and bool(np.isfinite(x).all()) and sigma2 <= self.config.max_position_sigma**2
        # A bank is never converged: its mixture covariance is over the hypotheses it has kept, not
        # over the mirror its path has not yet ruled out, and it has no NIS window. Over seed 0 of
        # the campaign and five shipped scenarios, 6.5-25% of a bank's sub-radius estimates lay
        # outside their own 95% ellipse (a single EKF's: 0.1-3.6%); docs/estimator.md.
        converged = (healthy and self._bank is None
                     and math.sqrt(max(sigma2, 0.0)) < self.config.converged_radius and self._consistent())
        return Estimate(
            time_s=float(t),
            position=(float(x[0]), float(x[1])),
            velocity=(float(x[2]), float(x[3])),
            covariance=p,
            healthy=healthy,
            converged=converged,
            range_sigma_m=self.range_sigma_m,
            target_q=self.config.q,
        )

    @property
    def noise_scale(self) -> float:
        """The learned noise scale the filters use now: cautious (noise.py (N4')) during a start (a
        bank choosing among hypotheses, an EKF not yet converged or still in its batch start, and
        after a widening or an inflation until it converges again), at face value (N6) after it."""
        return self.noise.settled_scale if self._settled else self.noise.scale

    @property
    def range_sigma_m(self) -> float:
        """The last range's sigma as the filters take it: its nominal sigma (sigma_r, or the
        message's) times noise_scale (without the target altitude's share, (R3))."""
        return self._nominal_sigma * self.noise_scale

    def _range_sigma(self, m: RangeMeasurement, obs: Geometry) -> float:
        """Range m's 1-sigma for the filters: the learned scale on its nominal sigma, (R3) folded in."""
        return range_sigma(self._nominal_sigma * self.noise_scale, m.range_m, obs[2],
                           self.config.target_altitude_sigma)

    def mean_nis(self) -> float | None:
        """Mean NIS of the single EKF's last accepted ranges (at most `consistency_window`; None
        before any, while the ring bank runs or with the monitor off)."""
        if self.config.consistency_window <= 0 or not self._nis or self._bank is not None:
            return None
        return self._window_mean()

    def _window_mean(self) -> float:
        """Mean NIS of the window, each range's NIS scaled down to the range noise learned by now,
        at its upper 2-sigma bound (the window holds (NIS, scale^2) of each range's time): while
        the noise is being learned, a NIS against too small a noise says "more noise than I was
        told", not "wrong filter". Never scaled up: an early noise estimate that an outlier
        inflated must not turn old ranges into evidence against the filter."""
        scale_sq, window = self.noise.upper_scale_sq, self._nis
        c = self._window_cache  # asked twice per range (the monitor, then the estimate): once is enough
        if c is not None and c[0] == scale_sq and c[1] == len(window) and c[2] is window[-1]:
            return c[3]
        mean = sum(nis * min(1.0, s2 / scale_sq) for nis, s2 in window) / len(window)
        # holding the last entry keeps its identity unique: any append gives a new last object
        self._window_cache = (scale_sq, len(window), window[-1], mean)
        return mean

    def _consistent(self) -> bool:
        """False while the NIS window (at least half full) says the filter does not fit its ranges."""
        n = self.config.consistency_window
        if n <= 0 or len(self._nis) < max(1, n // 2) or self._bank is not None:
            return True
        return self._window_mean() <= self.config.consistency_nis

    # --- the step -----------------------------------------------------------------------------

    def process(self, m: RangeMeasurement, observer_position: tuple[float, float, float]) -> TrackerUpdate:
        """One range, with the observer's position at m.time_s (local NED north, east, down, m).

        The range is the slant distance to a target at `target_altitude` (range_model.py); its noise
        gets the target altitude's uncertainty folded in, (R3). With `range_geometry: horizontal`
        the observer's down is ignored: the range is the distance in the plane."""
        cfg = self.config
        self._loglik = None  # this range's, once a filter has predicted it
        reason = check_range(m, cfg.min_range, cfg.max_range)
        if reason is None and not all(math.isfinite(c) for c in observer_position):
            reason = "observer position not finite"
        if reason is not None:
            return self._reject(Rejection(m.time_s, reason, m.range_m), count_toward_reinit=False)
        obs = geometry(observer_position, -cfg.target_altitude)
        if cfg.range_geometry == "horizontal":  # ranges in the target's plane (the paper, a simulation)
            obs = (obs[0], obs[1], 0.0)
        self._nominal_sigma = cfg.sigma_r if m.sigma_m is None else m.sigma_m
        self.noise.add(m.time_s, m.range_m, self._nominal_sigma, from_message=m.sigma_m is not None)
        sigma = self._range_sigma(m, obs)

        t = self.time_s
        if t is None:
            return self._start(m, obs, cfg.init.mode, reinit_reason=None)
        if m.time_s < t:
            return self._start(m, obs, cfg.init.reinit_mode, "time went backwards")
        if m.time_s - t > cfg.max_predict_gap:
            return self._start(m, obs, cfg.init.reinit_mode, "gap longer than max_predict_gap")

        hover_exit = self._hover_transition(m.time_s, obs)
        if self._bank is None and self._shadow is not None and self._shadow_accepts(m, sigma, obs):
            return self._revert(m)
        ok, nis, health = self._update_filter(m, sigma, obs)
        if not ok:
            return self._not_accepted(m, obs, nis, hover_exit)
        if health is not None:
            return self._start(m, obs, cfg.init.reinit_mode, f"unhealthy: {health}")
        self._consecutive_rejections = 0
        if hover_exit:
            log.debug("ring bank started again at t=%.3f: the observer left its hover", m.time_s)
            up = self._start(m, obs, "ring", reinit_reason=None)
            assert self._bank is not None
            self._bank.after_hover = True  # a slow drift must not start it again and again
            return up
        if self._bank is not None:
            self._keep_ring_range(m.time_s, m.range_m, sigma, obs)
            self._collapse_if_resolved(m.time_s)
        elif cfg.consistency_window > 0:
            widened = self._check_consistency(m, obs, nis)
            if widened is not None:
                return widened
        self.accepted += 1
        est = self._estimate(None)
        if est is not None and est.converged and self._bank is None:
            if self._converged_since == math.inf:
                self._converged_since = m.time_s
            self._settled = self._batch is None
        return TrackerUpdate(True, None, est, False, self._loglik)

    def _hover_transition(self, time_s: float, obs: Geometry) -> bool:
        """A bank that has not moved yet: True when it ran on a hover that this range ends, and a ring
        bank is to start again from the range (once the old bank's gate has let it through: a fresh
        ring on an outlier would put every hypothesis off the target). Ranges from a hovering
        observer fix the range and its rate but not the bearing, and gave the hypotheses spurious
        information (RingBank.left_hover); a prior bank is reopened instead. A bank that set off at
        once has its velocity prior split (RingBank.split_velocity)."""
        bank = self._bank
        if bank is None or bank.moved:
            return False
        if bank.left_hover(obs):
            if not bank.around_prior:
                return True
            log.debug("prior bank reopened at t=%.3f: the observer left its hover", time_s)
            bank.reopen(obs)
        elif bank.moved:
            bank.split_velocity(obs)
        return False

    def _update_filter(
        self, m: RangeMeasurement, sigma: float, obs: Geometry
    ) -> tuple[bool, float, str | None]:
        """Predict and update the bank or the EKF with the range: (accepted, NIS, what is unhealthy
        after an accepted update or None); sets this range's log-likelihood."""
        cfg = self.config
        if self._bank is not None:
            ok, nis, self._loglik = self._bank.process(m.range_m, sigma, obs, m.time_s, self.gate)
            return ok, nis, self._bank.health(cfg.max_position_sigma) if ok else None
        assert self._ekf is not None
        self._ekf.predict(m.time_s)
        ok, nis, loglik = self._ekf.update(m.range_m, sigma, obs, self.gate)
        # (12) with the NIS clipped at the gate: an outlier costs every model about alike
        self._loglik = float(loglik + 0.5 * (nis - self.gate) if nis > self.gate else loglik)
        if ok and self._batch is not None:
            self._refine(m, sigma, obs)
        return ok, nis, self._ekf.health(cfg.max_position_sigma) if ok else None

    def _not_accepted(
        self, m: RangeMeasurement, obs: Geometry, nis: float, hover_exit: bool
    ) -> TrackerUpdate:
        """A range the filter did not take: NaN in the filter restarts it; an outlier is rejected,
        and a run of max_consecutive_rejections of them widens P once, then restarts the filter."""
        cfg = self.config
        if math.isnan(nis):  # NaN in the filter, not an outlier
            return self._start(m, obs, cfg.init.reinit_mode, "unhealthy: NIS is NaN")
        if hover_exit and self._bank is not None:
            self._bank.defer_hover_exit()  # the next range asks again
        if self._consecutive_rejections == 0:
            self._run_started = m.time_s
        if self._consecutive_rejections + 1 >= cfg.max_consecutive_rejections:
            if self._can_inflate(m.time_s):
                return self._inflate(m, obs)
            return self._start(m, obs, cfg.init.reinit_mode, "too many consecutive rejections")
        return self._reject(Rejection(m.time_s, GATE_REASON, m.range_m, nis), count_toward_reinit=True)

    def _collapse_if_resolved(self, time_s: float) -> None:
        """The bank to its one surviving filter once it is resolved (RingBank.collapsed)."""
        assert self._bank is not None
        single = self._bank.collapsed()
        if single is None:
            return
        log.debug("ring bank collapsed at t=%.3f with %d hypotheses left", time_s, len(self._bank))
        prior_started = self._bank.t0 if self._bank.around_prior else None
        self._ekf, self._bank = single, None
        self._relinearise_collapse(time_s, prior_started)
        self._single_since = time_s
        self._nis.clear()
        self._nis_t.clear()

    def _check_consistency(self, m: RangeMeasurement, obs: Geometry, nis: float) -> TrackerUpdate | None:
        """The consistency monitor on the single filter: a full window whose mean NIS is too high
        widens a filter that has earned it, else restarts it; None while consistent."""
        cfg = self.config
        self._nis.append((nis, self.noise_scale**2))
        self._nis_t.append(m.time_s)
        if len(self._nis) < cfg.consistency_window:
            return None
        mean = self._window_mean()
        if mean <= cfg.consistency_nis:
            return None
        why = f"inconsistent: mean NIS {mean:.1f} over the last {cfg.consistency_window} ranges"
        if not self._can_widen(m.time_s):
            return self._start(m, obs, cfg.init.reinit_mode, why)
        self._widen(m, why)
        self.accepted += 1
        return TrackerUpdate(True, None, self._estimate(None), True, self._loglik)

    def _can_inflate(self, time_s: float) -> bool:
        """Inflate only a filter that had earned it: one that tracked on its own (accepting the
        ranges) for `inflate_min_track` s before this run of rejections began. A run that starts
        soon after a collapse says the bank picked the wrong hypothesis, and the state is not worth
        keeping (ring-start run 81); a run after a long good track is an outlier burst or a
        manoeuvre (faults-demo), and the state is."""
        cfg = self.config
        return (cfg.rejection_recovery == "inflate" and self._ekf is not None
                and time_s - self._inflated_at > cfg.inflate_hold
                and self._run_started - self._single_since >= cfg.inflate_min_track
                and self._run_started - self._converged_since >= cfg.inflate_min_track)

    def _can_widen(self, time_s: float) -> bool:
        """The consistency monitor widens (keeps the state) instead of restarting a filter that had
        been converged for `widen_min_track` s when its NIS window began, and was not widened by
        the monitor within `inflate_hold` s. A target manoeuvre raises a constant-velocity
        filter's NIS legitimately (faults-demo at 50 s: mean NIS 3.0 four seconds later, 11 m
        behind; those filters had been converged for 32-44 s); a ring restart there throws a good
        track away. A wrong mode of the start or a collapse onto a phantom was converged for a few
        seconds only (slow-observer-crossing run 86: 5.4 s, 20 m off with sigma 1.5 m), and
        restarts: `widen_min_track` (10 s) is stricter than `inflate_min_track` (5 s)."""
        cfg = self.config
        if cfg.rejection_recovery != "inflate" or self._ekf is None or not self._nis_t:
            return False
        began = self._nis_t[0]
        return (time_s - self._widened_at > cfg.inflate_hold
                and began - self._single_since >= cfg.widen_min_track
                and began - self._converged_since >= cfg.widen_min_track)

    def _widen(self, m: RangeMeasurement, why: str) -> None:
        """The monitor's answer for an established filter: an unmodelled velocity change within the
        window, sized by `init.velocity_sigma` sv over the window's span T:
            P <- P + diag((sv T)^2, (sv T)^2, sv^2, sv^2)
        (the range has already updated the filter). Counts as a re-initialisation, reason
        "inconsistent: ... (covariance widened)". `converged_since` is kept: the track stays an
        established one, so an outlier burst right after the manoeuvre still inflates with the shadow.
        The learned noise is cautious again until the widened filter converges (noise_scale)."""
        ekf = self._ekf
        assert ekf is not None
        self.reinitialisations += 1
        self.last_reinit_reason = f"{why} (covariance widened)"
        log.debug("widening the covariance at t=%.3f: %s", m.time_s, why)
        span = max(self._nis_t[-1] - self._nis_t[0], 0.0)
        sv = self.config.init.velocity_sigma
        dp = sv * span
        ekf.kf.P = ekf.P + np.diag([dp * dp, dp * dp, sv * sv, sv * sv])
        self._widened_at = m.time_s
        self._settled = False
        self._nis.clear()
        self._nis_t.clear()
        self._batch = None

    def _inflate(self, m: RangeMeasurement, obs: Geometry) -> TrackerUpdate:
        """A run of rejections from a single EKF: the target manoeuvred, or the sensor sends a burst
        of outliers, or the filter is wrong. Keep the state (it was right a moment ago; a ring
        restart throws that away) and widen the covariance so that the current range fits:
            P <- P + diag(d^2, d^2, sv^2, sv^2),  d = |z - h(x-)|,  sv = init.velocity_sigma
        then update with this range. If the ranges still disagree within `inflate_hold` seconds, the
        next run of rejections restarts with `init.reinit_mode`.

        The state from before the inflation is kept as a shadow for `inflate_hold` s and runs on
        every range, gated: an outlier burst (+25 m for 2 s on faults-demo) is exactly a run that
        the inflated filter swallows and that the old state, once the burst is over, fits again.
        When the shadow accepts `inflate_revert` ranges in a row, the tracker goes back to it."""
        ekf = self._ekf
        assert ekf is not None
        self.reinitialisations += 1
        self.last_reinit_reason = "too many consecutive rejections (covariance inflated)"
        log.debug("inflating the covariance at t=%.3f after %d rejections", m.time_s,
                  self._consecutive_rejections + 1)
        self._inflated_at = m.time_s
        self._consecutive_rejections = 0
        # the shadow is the track of before: a revert gives it back its age and its settled noise
        self._shadow_converged = (self._converged_since, self._settled)
        self._converged_since = math.inf
        self._settled = False
        sigma = self._range_sigma(m, obs)  # the cautious noise from this range on
        self._nis.clear()
        self._nis_t.clear()
        self._batch = None
        self._shadow = ekf.copy() if self.config.inflate_revert > 0 else None
        self._shadow_run = 0
        x, p = ekf.x, ekf.P
        d = abs(m.range_m - slant_range(x[0] - obs[0], x[1] - obs[1], obs[2]))
        sv = self.config.init.velocity_sigma
        ekf.kf.P = p + np.diag([d * d, d * d, sv * sv, sv * sv])
        ok, _nis, _ = ekf.update(m.range_m, sigma, obs)  # ungated: the covariance was sized for it
        if not ok:
            return self._start(m, obs, self.config.init.reinit_mode, "too many consecutive rejections")
        self.accepted += 1
        return TrackerUpdate(True, None, self._estimate(None), True, self._loglik)

    def _shadow_accepts(self, m: RangeMeasurement, sigma: float, obs: Geometry) -> bool:
        """Run the pre-inflation state on this range (gated); True once it has accepted
        `inflate_revert` ranges in a row: the run of rejections was a transient (an outlier burst)
        and the old track is right again. Dropped `inflate_hold` s after the inflation."""
        shadow = self._shadow
        assert shadow is not None
        if m.time_s - self._inflated_at > self.config.inflate_hold:
            self._shadow = None
            return False
        shadow.predict(m.time_s)
        ok, _nis, _ = shadow.update(m.range_m, sigma, obs, self.gate)
        self._shadow_run = self._shadow_run + 1 if ok else 0
        return self._shadow_run >= self.config.inflate_revert and shadow.health(
            self.config.max_position_sigma) is None

    def _revert(self, m: RangeMeasurement) -> TrackerUpdate:
        """Back to the track kept before the inflation (already updated with this range)."""
        assert self._shadow is not None
        log.debug("back to the pre-inflation track at t=%.3f after %d ranges it accepted", m.time_s,
                  self._shadow_run)
        self._ekf, self._shadow = self._shadow, None
        self._converged_since, self._settled = self._shadow_converged  # its age: a later run inflates
        self._consecutive_rejections = 0
        self._nis.clear()
        self._nis_t.clear()
        self._inflated_at = -math.inf  # the inflation was spent on a transient: a later run may inflate
        self.last_reinit_reason = "outlier run over: back to the track kept before the inflation"
        self.accepted += 1
        return TrackerUpdate(True, None, self._estimate(None), True)

    def _refine(self, m: RangeMeasurement, sigma: float, obs: Geometry) -> None:
        """Within the start window: replace the EKF's (x, P) by the batch MAP over the prior and
        every accepted range (estimation/batch.py); after it, drop the batch for good."""
        batch, ekf = self._batch, self._ekf
        assert batch is not None and ekf is not None
        if m.time_s - batch.t0 > self.config.batch_window:
            self._batch = None
            return
        batch.add(m.time_s, m.range_m, sigma, obs, self.noise_scale)
        sol = batch.solve(self.config.q, m.time_s, self.noise_scale)
        if sol is None:  # degenerate geometry: keep the EKF's own update
            self._batch = None
            return
        ekf.kf.x, ekf.kf.P = sol

    # The batch fix at a collapse uses the ranges of this many seconds before it (s) ...
    COLLAPSE_BATCH_S = 10.0
    # ... with a prior about the collapsed hypothesis this wide (m, m/s): wide enough that the ranges,
    # not the hypothesis (which has already used them, linearised elsewhere), decide the state, narrow
    # enough that Gauss-Newton stays in the hypothesis' mode. Tried (20, 5), (10, 3), (5, 2) with
    # windows of 5 and 10 s on ring-start (100 runs) and the four real recordings: the 10 s window
    # is needed (5 s: 3-50 m late errors on the recordings); (5, 2) is the only prior that kept the
    # PX4 hover-start recording's late error under 4 m (21.9 m with (20, 5)); docs/estimator.md.
    COLLAPSE_PRIOR_SIGMA = (5.0, 2.0)

    def _keep_ring_range(self, t: float, z: float, sigma: float, obs: Geometry) -> None:
        rr = self._ring_ranges
        rr.append((t, z, sigma, obs, self.noise_scale))
        while t - rr[0][0] > self.COLLAPSE_BATCH_S:
            rr.popleft()

    def _relinearise_collapse(self, time_s: float, prior_started: float | None) -> None:
        """At a collapse, replace the chosen hypothesis' (x, P) by the batch MAP (estimation/batch.py)
        over the bank's ranges of the last COLLAPSE_BATCH_S, linearised at the hypothesis.

        Each hypothesis linearised every range at its own estimate of that moment, from a ring start
        with a 10 m/s velocity sigma: the survivor carries the errors of those early linearisations
        (the real PX4 slant flight: a velocity 0.4 m/s off with a sigma of 0.36 m/s, 2-3 m of
        position error for 15 s after the collapse). Re-linearising the same ranges at the survivor
        removes them; the prior is wide (COLLAPSE_PRIOR_SIGMA) so the hypothesis only chooses the mode.

        A prior bank that collapses within COLLAPSE_BATCH_S of its start has every range since then:
        the batch is the prior start's own (the configured prior, estimation/batch.py), started from
        the survivor, and it goes on refining until `batch_window` as after a single EKF's prior
        start. Each range is weighted with the range noise learned by now (the batch's own rule)."""
        ekf, rr = self._ekf, self._ring_ranges
        assert ekf is not None
        if len(rr) < 10:
            rr.clear()
            return
        t0 = rr[0][0]
        if prior_started is not None and time_s - prior_started <= self.COLLAPSE_BATCH_S:
            # a prior bank whose window holds every range since its start: the configured prior at
            # the start, with Gauss-Newton started from the survivor (the mode the bank chose)
            prior = prior_filter(self.config.init, prior_started, 0.0)
            batch = StartBatch(prior.x, prior.P, prior_started)
            batch.xmap = transition(prior_started - time_s) @ ekf.x
        else:
            x0 = transition(t0 - time_s) @ ekf.x  # the survivor's state at the window's start (CV)
            sp, sv = self.COLLAPSE_PRIOR_SIGMA
            batch = StartBatch(x0, np.diag([sp * sp, sp * sp, sv * sv, sv * sv]), t0)
        for t, z, sigma, obs, scale in rr:
            batch.add(t, z, sigma, obs, scale)
        rr.clear()
        sol = batch.solve(self.config.q, time_s, self.noise_scale)
        if sol is not None:
            ekf.kf.x, ekf.kf.P = sol
            if prior_started is not None and time_s - prior_started < self.config.batch_window:
                self._batch = batch  # as after a single EKF's prior start: _refine until batch_window

    def _reject(self, rejection: Rejection, count_toward_reinit: bool) -> TrackerUpdate:
        self.rejected += 1
        self.rejections_by_reason[rejection.reason] = self.rejections_by_reason.get(rejection.reason, 0) + 1
        if count_toward_reinit:
            self._consecutive_rejections += 1
        return TrackerUpdate(False, rejection, self._estimate(None), False, self._loglik)

    def _start(
        self, m: RangeMeasurement, obs: Geometry, mode: str, reinit_reason: str | None,
    ) -> TrackerUpdate:
        """(Re)start from measurement m: a ring bank around it, or the prior updated with it."""
        cfg = self.config
        self.starts += 1
        reinit = reinit_reason is not None
        if reinit:
            self.reinitialisations += 1
            self.last_reinit_reason = reinit_reason
            log.debug("re-initialising at t=%.3f: %s", m.time_s, reinit_reason)
        self._consecutive_rejections = 0
        self._nis.clear()
        self._nis_t.clear()
        self._batch = None
        self._ring_ranges.clear()
        self._shadow = None
        self._single_since = m.time_s
        self._converged_since = math.inf
        self._settled = False
        sigma = self._range_sigma(m, obs)  # a start takes the cautious noise (noise_scale)
        if mode == "prior" and cfg.init.position is not None:
            self._bank = None
            self._ekf = prior_filter(cfg.init, m.time_s, cfg.q, cfg.second_order, cfg.iterations)
            if cfg.batch_window > 0.0:
                self._batch = StartBatch(self._ekf.x, self._ekf.P, m.time_s)
            ok, nis, _ = self._ekf.update(m.range_m, sigma, obs, self.gate)
            if ok and prior_is_nonlinear(cfg.init, obs, sigma):
                # a range the prior allows, on a ring that curves over it: the prior bank. (A range
                # the prior's gate rejects starts no bank: its ring would put every hypothesis
                # where the prior says the target is not; the prior EKF rejects it, as before.)
                self._ekf, self._batch = None, None
                self._bank = RingBank(cfg, m.range_m, sigma, m.time_s, obs, around_prior=True)
                self._keep_ring_range(m.time_s, m.range_m, sigma, obs)  # the prior's batch starts with it
                self.accepted += 1
                return TrackerUpdate(True, None, self._estimate(None), reinit)
            if ok and self._batch is not None:
                self._refine(m, sigma, obs)
            if not ok:
                self._consecutive_rejections = 1
                self._run_started = m.time_s
                rej = Rejection(m.time_s, GATE_REASON, m.range_m, nis)
                self.rejected += 1
                self.rejections_by_reason[GATE_REASON] = self.rejections_by_reason.get(GATE_REASON, 0) + 1
                return TrackerUpdate(False, rej, self._estimate(None), reinit)
        else:
            self._ekf = None
            self._bank = RingBank(cfg, m.range_m, sigma, m.time_s, obs)
        self.accepted += 1
        return TrackerUpdate(True, None, self._estimate(None), reinit)
