"""`plan`: while the start is still a ring of hypotheses, fly what separates them; then track.

A one-step law flies at the best hypothesis; while the ring bank still holds several, that is a
guess, and flying at a wrong guess both fails to resolve it and may fly through the target. This
strategy plans over the turn-rate limited motion instead (receding horizon, cf. Hoffmann & Tomlin,
IEEE TAC 2010, mutual information over a particle set; here the mixture's spread of predicted
ranges, its first-order stand-in):

    (P1) primitives: TURN_RATES constant turn rates in [-w_max, w_max], held for HORIZON_S (with
         no turn limit, w_max = inf, in [-pi/dt, pi/dt]: any heading within one step)
    (P2) each hypothesis i moves at its own velocity; the observer along the primitive at speed V:
         r_i(t) = sqrt(|p_obs(t) - p_i(t)|^2 + h^2)      (the slant range, h the height above it)
    (P3) score = sum over the horizon's samples of Var_w(r_i(t)) / (Var_w(r_i(t)) + sigma^2)
         the weighted variance of the predicted ranges across hypotheses, against the range noise:
         a primitive whose ranges tell the hypotheses apart by more than the noise scores ~1 per
         sample, one they all agree on ~0 (the saturation keeps one huge separation from winning
         over steady information)
    (P4) primitives that bring the observer within `clearance_m` (3-D) of any hypothesis that still
         has weight are excluded: it may be the target
    (P5) while the mixture's mean slant range is beyond `range_max`, each primitive also scores
         CLOSING_WEIGHT x (mean range now - mean range at the horizon's end) / (V x HORIZON_S):
         far away, every primitive separates a wide ring about equally, and (P3) alone flies the
         one that separates best while the range grows. Slant, as (P2)'s ranges are (band's
         edges are horizontal): at 30 m up it closes down to 26 m horizontal, 14 m inside band's
         40 m edge, and a height above `range_max` keeps it on while planning; both only while
         planning, never once it is band
and commands the first step of the best primitive. Once one hypothesis holds DOMINANT_WEIGHT of
the mixture, or the hypotheses' weighted spread of positions,
    spread = sqrt(sum_i w_i |p_i - p_mean|^2),
falls below SPREAD_HANDOVER_M (or there is no bank: a one-EKF prior start, a collapsed bank), it tracks:

    (T1) outside [standoff_min, range_max] (with band's hysteresis): `band`'s close and open modes
         (docs/band.md);
    (T2) inside, while the estimate is slower than ORBIT_SPEED_RATIO x V: circle the estimate in the
         target's frame at R = orbit_radius (kept inside the band). The relative course is `orbit`'s,
         c = bearing(observer - target) + side (pi/2 + atan((r - R) / (R/2))), and the command the
         ground velocity v_t + a u(c) of speed V:
             a = -(v_t . u) + sqrt((v_t . u)^2 - |v_t|^2 + V^2)
         side is the tangent nearer the heading flown on entering, held while inside (no turn-around);
    (T3) inside, against a faster target: the paper's law (band's inside mode).
Why (T2): the law inside the band is greedy. It turns the line of sight fastest now and lets the
range grow (Corollary 1) until band closes again, flying nearly along the line of sight, which
turns it little; the circle turns it at a steady V/R. On the shipped scenarios (100 runs) `plan`'s
worst RMSE ratio to the best of analytic, band and orbit went from 1.23 to 1.05 on stationary and
from 1.14 to 1.00 on slow-observer, the campaign unchanged (docs/guidance.md "The tracking circle").
Pure, vectorised numpy: N hypotheses x TURN_RATES x samples, ~50 us for 24 hypotheses, 0.2-0.4 ms
for the 40-120 of a ring start. That is beside the hot path: after a command has left, the Localiser
asks `plan_ahead` for the next step's turn rate (the mixture and the observer predicted one interval on)
and hands it back in that step's problem, which then only checks the hand-over and turns.
"""

from __future__ import annotations

import math

import numpy as np

from rangeloc_mav.config import GuidanceConfig, SafetyConfig
from rangeloc_mav.guidance.band import BandStrategy
from rangeloc_mav.guidance.law import HeadingDecision, information_gain, wrap_angle
from rangeloc_mav.guidance.strategies import GuidanceProblem, Hypotheses, orbit_course, turn_limited

# 9 constant turn rates and 3 s ahead: the measured hint (longer horizons did not add)
TURN_RATES = 9
HORIZON_S = 3.0
SAMPLES = 12  # predicted ranges per primitive (every 0.25 s: 2-3 m apart, for the clearance)
# the mixture counts as resolved (hand over to band) when one hypothesis holds this much weight
DOMINANT_WEIGHT = 0.9
# ... or when the hypotheses left lie this close together: what still separates them is metres, and
# `band` keeps the range that resolves them, where planning on keeps flying what separates them and
# lets the range grow (the multicopter campaign, 100 x 4 runs, seeds 0 and 1, runs above 10 m after
# 30 s: without 2 + 5, with 7 m 0 + 2; within 3 m at 20 s 93.0% -> 94.3%; on seed 0, 3 / 5 / 10 m gave
# 92.3 / 95.3 / 94.0% at 20 s and 1 / 1 / 0 runs above; docs/guidance.md)
SPREAD_HANDOVER_M = 7.0
# (P5) in units of (P3)'s samples: 4 of 12 for flying straight at the mixture. Measured on the
# multicopter campaign (100 x 4 runs; tuned on seeds 0 and 1, then seeds 2 and 3 fresh): within 3 m
# at 20 s 94.3% -> 98.0 / 96.0 / 96.5 / 99.0% and at 30 s 98.3% -> 99.75 / 99.0 / 98.5 / 99.0%, runs
# above 10 m after 30 s 2 of 800 -> 0 / 0 / 1 / 1 of 400; at 10 s 67.9% -> 63.5-68%. Weights 1, 2, 3
# and 6 on seeds 0 and 1: 20 s 96.3 / 97.1 / 97.6 / 97.1%, 30 s 99.0 / 98.9 / 99.1 / 99.6%, runs
# above 10 m 2 / 2 / 0 / 0 (docs/guidance.md)
CLOSING_WEIGHT = 4.0
# hypotheses below this weight do not constrain the clearance (the bank prunes at 1e-4)
CLEARANCE_WEIGHT = 1e-3
# (T2) circles targets slower than this share of the vehicle's speed, and stops above the exit share
# (hysteresis on a noisy speed estimate). Along the circle the speed relative to the target runs
# from V - |v_t| to V + |v_t|, and the slow side takes most of the time: against a target at 5/8 of V
# (slow-observer-fleeing) the circle's RMSE at 30 s was 2.8x band's; at 1/4-3/8 of V it was as good
# as or better than band's (docs/guidance.md "The tracking circle")
ORBIT_SPEED_RATIO = 0.5
ORBIT_SPEED_RATIO_EXIT = 0.55


class PlanStrategy:
    """The `plan` strategy: a stateful HeadingStrategy (band's modes, the circle's direction)."""

    def __init__(self, config: GuidanceConfig, clearance_m: float = SafetyConfig.min_standoff) -> None:
        self.band = BandStrategy(config)
        self.clearance_m = clearance_m
        inner, outer = config.standoff_min + config.band_hysteresis, config.range_max - config.band_hysteresis
        self.orbit_radius = min(max(config.orbit_radius, inner), outer)  # (T2)'s R, inside the band
        self.reset()

    def reset(self) -> None:
        self.band.reset()
        self.planned = 0  # decisions taken by the planner (not band), for tests and logs
        self.orbit_side = 0  # (T2)'s direction, +1 clockwise, -1 anticlockwise, 0 not circling
        self._slow_target = False  # (T2)'s speed gate, with hysteresis

    def _planning(self, hyp: Hypotheses | None) -> bool:
        """Still a mixture to resolve: no hypothesis dominates and they lie apart."""
        if hyp is None or len(hyp.weights) < 2 or float(np.max(hyp.weights)) >= DOMINANT_WEIGHT:
            return False
        w = hyp.weights / hyp.weights.sum()
        centre = w @ hyp.rel_pos
        return math.sqrt(float(w @ ((hyp.rel_pos - centre) ** 2).sum(axis=1))) >= SPREAD_HANDOVER_M

    def __call__(self, p: GuidanceProblem) -> HeadingDecision:
        if not self._planning(p.hypotheses):
            return self._track(p)
        self.orbit_side = 0
        self.planned += 1
        # the turn rate chosen ahead (plan_ahead, after the last command left), else chosen now
        rate = p.planned_turn_rate if p.planned_turn_rate is not None else self._best_turn_rate(p)
        heading = wrap_angle(p.prev_heading + rate * p.dt)
        j = information_gain(heading, p.rel_pos, p.target_step, p.speed, p.dt)
        limited = abs(rate) >= p.max_turn_rate - 1e-12 and p.max_turn_rate > 0
        return HeadingDecision(heading, j, "plan", limited)

    def _track(self, p: GuidanceProblem) -> HeadingDecision:
        """(T1)-(T3): the mixture is resolved."""
        mode = self.band.enter_mode(math.hypot(p.rel_pos[0], p.rel_pos[1]))
        vn, ve = p.target_step[0] / p.dt, p.target_step[1] / p.dt
        ratio = math.hypot(vn, ve) / p.speed if p.speed > 0 else math.inf
        self._slow_target = ratio < (ORBIT_SPEED_RATIO_EXIT if self._slow_target else ORBIT_SPEED_RATIO)
        if mode != "inside" or not self._slow_target:
            self.orbit_side = 0
            return self.band.heading(p, mode)  # (T1), (T3)
        if self.orbit_side == 0:  # (T2) entered: the tangent nearer the heading flown
            cw = abs(wrap_angle(orbit_course(p.rel_pos, self.orbit_radius, 1) - p.prev_heading))
            ccw = abs(wrap_angle(orbit_course(p.rel_pos, self.orbit_radius, -1) - p.prev_heading))
            self.orbit_side = 1 if cw <= ccw else -1
        c = orbit_course(p.rel_pos, self.orbit_radius, self.orbit_side)
        un, ue = math.cos(c), math.sin(c)
        along = vn * un + ve * ue
        # the gate keeps |v_t| < V / sqrt(2), where a > 0 always: a real circle at speed V
        a = -along + math.sqrt(max(along * along - (vn * vn + ve * ve) + p.speed * p.speed, 0.0))
        desired = math.atan2(ve + a * ue, vn + a * un)
        heading = turn_limited(desired, p.prev_heading, p.max_turn_rate, p.dt)
        j = information_gain(heading, p.rel_pos, p.target_step, p.speed, p.dt)
        return HeadingDecision(heading, j, "orbit", abs(wrap_angle(desired - heading)) > 1e-12)

    def plan_ahead(self, p: GuidanceProblem) -> float | None:
        """The turn rate for the step `p` describes (predicted from the step before), chosen beside
        the hot path: the Localiser hands it back in that step's problem (planned_turn_rate).
        None when that step will not plan."""
        return self._best_turn_rate(p) if self._planning(p.hypotheses) else None

    def _best_turn_rate(self, p: GuidanceProblem) -> float:
        """(P1)-(P5): the turn rate of the best-scoring primitive."""
        hyp = p.hypotheses
        assert hyp is not None
        w = hyp.weights / hyp.weights.sum()
        # (P1); with no turn limit (inf) the primitives span what one step can turn, +-pi / dt
        top = min(p.max_turn_rate, math.pi / p.dt) if p.dt > 0 else p.max_turn_rate
        rates = np.linspace(-top, top, TURN_RATES)
        tau = np.arange(1, SAMPLES + 1) * (HORIZON_S / SAMPLES)  # (S,)
        # heading along each primitive, integrated exactly for a constant turn rate
        h0 = p.prev_heading
        with np.errstate(divide="ignore", invalid="ignore"):
            wr = rates[:, None]
            straight = np.abs(wr) < 1e-9
            dn = np.where(straight, p.speed * tau * math.cos(h0),
                          p.speed / wr * (np.sin(h0 + wr * tau) - math.sin(h0)))
            de = np.where(straight, p.speed * tau * math.sin(h0),
                          p.speed / wr * (math.cos(h0) - np.cos(h0 + wr * tau)))
        # (P2) relative position of the observer to hypothesis i at each sample: (R, N, S)
        rn = hyp.rel_pos[None, :, 0, None] + dn[:, None, :] - hyp.velocity[None, :, 0, None] * tau
        re = hyp.rel_pos[None, :, 1, None] + de[:, None, :] - hyp.velocity[None, :, 1, None] * tau
        r = np.sqrt(rn * rn + re * re + hyp.height * hyp.height)
        mean = np.einsum("n,rns->rs", w, r)
        var = np.einsum("n,rns->rs", w, (r - mean[:, None, :]) ** 2)
        s2 = hyp.range_sigma**2
        score = (var / (var + s2)).sum(axis=1)  # (P3)
        r_now = float(w @ np.sqrt((hyp.rel_pos**2).sum(axis=1) + hyp.height * hyp.height))
        if r_now > self.band.range_max and p.speed > 0:  # (P5)
            score = score + CLOSING_WEIGHT * (r_now - mean[:, -1]) / (p.speed * HORIZON_S)
        live = w >= CLEARANCE_WEIGHT
        if live.any():
            too_close = (r[:, live, :] < self.clearance_m).any(axis=(1, 2))  # (P4)
            if not too_close.all():
                score = np.where(too_close, -np.inf, score)
        return float(rates[int(np.argmax(score))])


def make_plan(config: GuidanceConfig, clearance_m: float = SafetyConfig.min_standoff) -> PlanStrategy:
    return PlanStrategy(config, clearance_m)
