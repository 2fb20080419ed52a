"""The ring bank and a hovering observer (RingBank.left_hover).

The fixture is the tlog of a failing `test_target_localised_turn_limit_and_tlog[ardupilot]` flight
(MAVSDK backend, paper geometry, seed 3, 8x): the vehicle hovers at (20, 50) for 7.3 s before the
pilot engages, the ring bank runs on those ranges, and its hypotheses come out with velocity sigmas
of 0.7 m/s and velocity errors of 5-10 m/s. The bank collapsed onto one of them at 8.4 s, the track
drifted off under the gate and was restarted at 13.3 s, 40 m off, with the observer chasing it
140 m away: 8.6 m final error against the test's 3 m. The truth is the stub's file kept every 0.1 s.
"""

from __future__ import annotations

import math
from pathlib import Path

from rangeloc_mav.config import EstimatorConfig
from rangeloc_mav.estimation.initiator import RingBank
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.estimation.tracker import TargetTracker
from rangeloc_mav.evaluation.replay import load_config, replay_tlog

FIXTURES = Path(__file__).resolve().parent / "fixtures"
TLOG = FIXTURES / "e2e-ardupilot-hover-start.tlog"
TRUTH = FIXTURES / "e2e-ardupilot-hover-start-truth.csv"


# The flight was recorded when the stub sent horizontal ranges
HORIZONTAL = ("estimator.range_geometry=horizontal",)


def test_live_hover_start_keeps_its_track() -> None:
    # the service's estimator defaults, as the flight ran, with the geometry the recording had
    rep = replay_tlog(TLOG, app_config=load_config(None, HORIZONTAL), truth=TRUTH)
    assert rep.truth is not None
    tc = rep.truth
    print(f"restarts {rep.reinitialisations}; final {tc.final_error_m:.2f} m; "
          f"last 10 s max {tc.tail_max_error_m:.2f} m; below 5 m from {tc.settled_below(5.0)} s")
    assert rep.reinitialisations == 0  # before: 1 ("too many consecutive rejections", 13.3 s)
    assert rep.truth.final_error_m < 3.0  # before: 8.63 m
    assert rep.truth.tail_max_error_m < 5.0  # before: 12.4 m


def _fly(hover_s: float, until: float) -> TargetTracker:
    """Exact ranges to a target moving 3 m/s east from (40, 0); the observer sits at the origin
    for hover_s, then flies north at 10 m/s."""
    tr = TargetTracker(EstimatorConfig())
    for k in range(round(until / 0.1) + 1):
        t = 0.1 * k
        obs = (10.0 * max(t - hover_s, 0.0), 0.0)
        tgt = (40.0, 3.0 * t)
        tr.process(RangeMeasurement(t, math.hypot(tgt[0] - obs[0], tgt[1] - obs[1])), (*obs, 0.0))
    return tr


def test_bank_is_reopened_when_the_observer_leaves_a_hover() -> None:
    hover = _fly(hover_s=3.0, until=3.0)
    assert hover.bank is not None
    tr = _fly(hover_s=3.0, until=3.1)  # 3.1 s: the first range 1 m from the hover point
    assert tr.bank is not None and tr.bank.t0 == 0.0 and tr.reinitialisations == 0  # same bank
    v_hover = hover.bank.P[:, 2, 2] + hover.bank.P[:, 3, 3]
    v_open = tr.bank.P[:, 2, 2] + tr.bank.P[:, 3, 3]  # += 2 ring_velocity_sigma^2, then this range
    assert v_open.min() > v_hover.max() + EstimatorConfig().init.ring_velocity_sigma**2


def test_bank_of_a_moving_observer_is_not_reopened() -> None:
    cfg = EstimatorConfig()
    for hover_s in (0.0, RingBank.HOVER_RESTART_S - 0.3):  # moving at once; hovered < HOVER_RESTART_S
        bank = RingBank(cfg, 40.0, 1.0, 0.0, (0.0, 0.0, 0.0))
        asked = []
        for k in range(1, 21):
            t = 0.1 * k
            obs = (10.0 * max(t - hover_s, 0.0), 0.0, 0.0)
            bank.time_s = t
            asked.append(bank.left_hover(obs))
        assert not any(asked)
