"""The range noise, learned from the ranges themselves: nobody knows a radio's sigma to a factor of 2.

A filter told a sigma smaller than the truth over-trusts its first ranges, pulls its estimate away
and then reads its large residuals as "the filter is wrong" (restarts); one told a larger sigma is
merely slow. A filter's own residuals are a poor witness while the estimate is still wrong (at the
start, exactly when it matters). The range *sequence* is not: the target and the observer move
smoothly, so over three consecutive ranges the range is a straight line in time to well below the
noise (the curvature term r'' dt^2 is 0.02 m at 8 m/s 30 m out, 10 Hz), and what is left is noise:

    (N1) e_k = z_k - (a z_{k-1} + b z_{k+1}),  a = (t_{k+1} - t_k) / (t_{k+1} - t_{k-1}),  b = 1 - a
    (N2) var(e_k) = sigma^2 (1 + a^2 + b^2)      (1.5 sigma^2 at a uniform rate)
    (N3) u_k = |e_k| / sqrt(1 + a^2 + b^2),  c = 2.5 x 1.4826 median(u)    over the last WINDOW
         sigma_d^2 = mean(min(u_k, c)^2) / 0.9776
         (winsorised at 2.5 robust sigmas: an outlier, which spoils the three triplets it is part
         of, or a dropout's edge moves it little, and it keeps most of the efficiency of a plain
         mean square; 0.9776 = E[min(X^2, 2.5^2)] for a standard normal X)
    (N4) sigma^2 = (n0 sigma_0^2 + n sigma_d^2) / (n0 + n)
         sigma_0 the prior (the configured sigma_r, or the message's covariance), worth n0 triplets;
         n0 is asymmetric: small when the ranges say "noisier than told" (an over-trusting filter
         pulls its estimate away and restarts), large when they say "quieter" (a filter told too
         much noise is merely slow, and a few triplets that happen to be quiet must not make it
         over-trust)
    (N4') when sigma_d^2 < sigma_0^2: sigma_d^2 <- min(sigma_0^2, sigma_d^2 (1 + 2 sqrt(3 / n)))
         (its upper 2-sigma bound, as (N5)): a real radio's correlated errors read as less noise
         than there is
    (N5) sigma_hi^2 = sigma^2 (1 + 2 sqrt(3 / n))
         the estimate's upper 2-sigma bound (relative sd sqrt(2 / n_eff), n_eff ~ n / 1.5): the
         filters use sigma (sigma_settled after the start, (N6)); the consistency monitor judges a
         filter's NIS against sigma_hi, so a learned noise that happens to read low does not
         restart a good track (on a low reading
         (N4') has already raised sigma; the monitor is lenient twice there, on purpose: a filter
         told too much noise is never the one to restart)
    (N6) sigma_settled^2 = (N4) with n0 = PRIOR_WEIGHT_UP either way and without (N4') (a message's
         covariance: (N4) itself)
         what the filters use once the start is over (TargetTracker.noise_scale: a single EKF,
         converged, its batch start done). (N4')'s caution is for the start, where over-trusting
         ranges that read quiet picks a wrong hypothesis or linearisation and keeps it (the PX4
         offboard recording's ring bank, paper.yaml band run 839); after it, a track told too much
         noise would only stay underconfident (NEES 3.5 against 4, told 2x the truth). The monitor
         still judges NIS against (N5) of the cautious sigma, not of sigma_settled: a settled
         filter told too much noise is judged ~1.25x more leniently than its own noise says. Each
         target model (model_set.py) settles on its own; while one has and the other has not,
         their likelihoods differ by their noise too, in the settled one's favour

This is a difference-based variance estimator (Rice 1984; Gasser, Sroka & Jennen-Steinmetz 1986),
the model-free counterpart of the variational-Bayes adaptive filter's residual update (Sarkka &
Nummenmaa 2009): it needs no state, so it has learned the noise from the first few ranges, before
any filter commits to them (docs/estimator.md, "Range noise, learned"). It assumes noise that is
white from range to range at the radio's rate; a radio whose errors are correlated over several
samples (multipath that drifts) reads smaller than it is.

The estimate is of a *scale* on each range's nominal variance, so ranges that carry their own
sigma (DISTANCE_SENSOR covariance) and those that take sigma_r share one learned scale.
"""

from __future__ import annotations

import math
from collections import deque
from statistics import median

# the median runs over the last this-many triplets (20 s at 10 Hz): long enough to be steady
# (a MAD sigma over 200 samples is good to ~6%), short enough to follow a radio whose noise changes
WINDOW = 200
# past this many triplets the median is recomputed every REFRESH-th range only (it moves slowly;
# a median of 200 floats costs ~15 us, more than the EKF update)
STEADY = 50
REFRESH = 10
# triplets spanning more than this (s) are skipped: across a gap the range is not a line
MAX_SPAN_S = 0.6
# weight of the prior sigma, in triplets, when the ranges are noisier than it: the configured sigma_r
# is a user's guess good to a factor of 2 (5 triplets: half the say after 0.5 s at 10 Hz) ...
PRIOR_WEIGHT_UP = 5.0
# ... and when they are quieter (10: half the say after 1 s). Going down, (N4') as well: a
# difference estimate reads a real radio's correlated errors as less noise than there is (the PX4
# offboard recording, tests/test_tlog_tools.py: 0.88 of the configured 1 m; taken at face value its
# ring bank locked onto a cluster 130 m off), and with one weight of 5 and no bound a truthful filter
# whose noise read 0.89 in its first 5 s went to a wrong mode and restarted (paper.yaml band, seed
# 100, run 839). Both are starts: a converged track takes (N6) instead (told 2x the noise, the closed
# loop's NEES: 57% of steps inside with this reading, 91% with (N6); tests/test_estimator.py)
PRIOR_WEIGHT_DOWN = 10.0
# The message's covariance is a hint (it cannot even express more than 16 cm, docs/mavlink.md): 1 triplet
MESSAGE_PRIOR_WEIGHT = 1.0
_MAD_TO_SIGMA = 1.4826
# The learned scale stays within these bounds of the prior: a configured sigma_r is a guess good to
# a factor of 2, so 4x either way is room to spare, and a broken radio sending random numbers
# (tests/test_robustness_faults.py) must not teach the filter that anything goes; a message's
# covariance is only a hint (it cannot express more than 16 cm), so up to 1000x above it
SCALE_BOUNDS = (0.25, 4.0)
MESSAGE_SCALE_BOUNDS = (0.25, 1000.0)
_WINSOR = 2.5
# below this many triplets the winsorising bound is at most CAP nominal sigmas (a step in the ranges,
# an outlier burst's edge, on the third range must not read as 40x the noise)
MIN_MEDIAN = 5
CAP = 10.0
_WINSOR_MEAN_SQUARE = 0.9776  # E[min(X^2, 2.5^2)], X standard normal


def _blended_scale(n0: float, n: int, sd2: float, lo: float, hi: float) -> float:
    """(N4) as a scale on the prior sigma, within [lo, hi]."""
    return min(max(math.sqrt((n0 + n * sd2) / (n0 + n)), lo), hi)


def _upper_bound_factor(n: int) -> float:
    """(N5)'s 1 + 2 sqrt(3 / n): a variance from n triplets at its upper 2-sigma bound, over itself."""
    return 1.0 + 2.0 * math.sqrt(3.0 / n)


class RangeNoiseEstimator:
    """The learned scale on the nominal range sigma ((N4) over sigma_0; 1 before any triplet).

    `add(t, z, nominal_sigma)` takes every range that is a measurement (outliers included: the
    median copes), in time order; the filters use `nominal_sigma` times `scale` during a start,
    `settled_scale` after it (TargetTracker.noise_scale).
    """

    __slots__ = ("_added", "_message_sigma", "_ratios", "_recent", "_scale", "_settled_scale")

    def __init__(self) -> None:
        self._recent: deque[tuple[float, float, float]] = deque(maxlen=3)  # (t, z, nominal sigma)
        self._ratios: deque[float] = deque(maxlen=WINDOW)  # |e_k| / (sqrt(1 + a^2 + b^2) nominal)
        self._message_sigma = False
        self._scale = 1.0
        self._settled_scale = 1.0
        self._added = 0

    def reset(self) -> None:
        """Forget the learned noise (a new radio, a restarted clock)."""
        self._recent.clear()
        self._ratios.clear()
        self._scale = 1.0
        self._settled_scale = 1.0
        self._added = 0

    def add(self, time_s: float, z: float, nominal_sigma: float, from_message: bool = False) -> None:
        self._message_sigma = from_message
        recent = self._recent
        if recent and time_s <= recent[-1][0]:
            if time_s == recent[-1][0]:
                return  # a duplicate stamp
            recent.clear()  # the clock went back: a new sequence
        recent.append((time_s, z, nominal_sigma))
        if len(recent) < 3:
            return
        (t0, z0, _), (t1, z1, s1), (t2, z2, _) = recent
        span = t2 - t0
        if span > MAX_SPAN_S:
            return
        a = (t2 - t1) / span
        b = 1.0 - a
        e = z1 - (a * z0 + b * z2)  # (N1)
        self._ratios.append(abs(e) / (math.sqrt(1.0 + a * a + b * b) * s1))  # (N2)
        self._added += 1
        n = len(self._ratios)
        if n <= STEADY or self._added % REFRESH == 0:
            u = self._ratios
            c = _WINSOR * _MAD_TO_SIGMA * median(u)  # (N3), in units of the nominal sigma
            if n < MIN_MEDIAN:  # a median of a few is the outlier itself: cap it at CAP nominal sigmas
                c = min(c, CAP)
            sd2 = sum(min(v, c) ** 2 for v in u) / (n * _WINSOR_MEAN_SQUARE)
            lo, hi = MESSAGE_SCALE_BOUNDS if self._message_sigma else SCALE_BOUNDS
            if self._message_sigma or sd2 > 1.0:
                n0 = MESSAGE_PRIOR_WEIGHT if self._message_sigma else PRIOR_WEIGHT_UP
                self._scale = self._settled_scale = _blended_scale(n0, n, sd2, lo, hi)  # (N4)
            else:  # quieter than told
                bounded = min(1.0, sd2 * _upper_bound_factor(n))  # (N4'): its upper bound (N5)
                self._scale = _blended_scale(PRIOR_WEIGHT_DOWN, n, bounded, lo, hi)  # (N4)
                self._settled_scale = _blended_scale(PRIOR_WEIGHT_UP, n, sd2, lo, hi)  # (N6)

    @property
    def scale(self) -> float:
        """sigma / sigma_0 by (N3)-(N4'), bounded."""
        return self._scale

    @property
    def settled_scale(self) -> float:
        """(N6): the scale at face value, for a track that has converged (TargetTracker)."""
        return self._settled_scale

    @property
    def upper_scale_sq(self) -> float:
        """The learned scale^2 at its upper 2-sigma bound, (N5): a variance estimated from n triplets
        has a relative sd of sqrt(2 / n_eff), n_eff ~ n / 1.5 (overlapping triplets share ranges). The
        consistency monitor judges a filter's NIS against this, not the point estimate: a scale
        that happens to read low (1.44 from 49 triplets where the truth is 2, paper.yaml with 2x
        the noise, 1 run in 200) inflates every NIS and must not restart a good track."""
        return self._scale**2 * _upper_bound_factor(max(len(self._ratios), 3))  # (N5)
