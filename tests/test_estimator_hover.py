"""The ring bank and a hovering observer (RingBank.left_hover: a ring bank is started again when
the hover ends, a prior bank reopened).

The fixture is the tlog of a failing `test_target_localised_turn_limit_and_tlog[ardupilot]` flight
(MAVSDK backend, paper geometry, seed 3, 8x): the vehicle hovers at (20, 50) for 7.3 s before the
pilot engages, the ring bank runs on those ranges, and its hypotheses come out with velocity sigmas
of 0.7 m/s and velocity errors of 5-10 m/s. The bank collapsed onto one of them at 8.4 s, the track
drifted off under the gate and was restarted at 13.3 s, 40 m off, with the observer chasing it
140 m away: 8.6 m final error against the test's 3 m. The truth is the stub's file kept every 0.1 s.
"""

from __future__ import annotations

import math
from concurrent.futures import Executor
from pathlib import Path

import numpy as np
import pytest

from rangeloc_mav.config import EstimatorConfig, InitConfig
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


def _fly(hover_s: float, until: float, creep: float = 10.0, cfg: EstimatorConfig | None = None,
         ) -> TargetTracker:
    """Exact ranges to a target moving 3 m/s east from (40, 0); the observer sits at the origin
    for hover_s, then flies north at `creep` m/s."""
    tr = TargetTracker(cfg or EstimatorConfig())
    for k in range(round(until / 0.1) + 1):
        t = 0.1 * k
        obs = (creep * max(t - hover_s, 0.0), 0.0)
        tgt = (40.0, 3.0 * t)
        tr.process(RangeMeasurement(t, math.hypot(tgt[0] - obs[0], tgt[1] - obs[1])), (*obs, 0.0))
    return tr


def test_ring_bank_is_started_again_when_the_observer_leaves_a_hover() -> None:
    hover = _fly(hover_s=3.0, until=3.0)
    assert hover.bank is not None and hover.bank.t0 == 0.0
    tr = _fly(hover_s=3.0, until=3.1)  # 3.1 s: the first range 1 m from the hover point
    bank = tr.bank
    assert bank is not None and bank.t0 == 3.1 and bank.after_hover and tr.reinitialisations == 0
    # a fresh ring about this range: every angle, each on the ring
    n = EstimatorConfig().init.ring_hypotheses
    assert len(bank) == n
    z = math.hypot(40.0 - 1.0, 3.0 * 3.1)
    assert np.abs(np.hypot(bank.x[:, 0] - 1.0, bank.x[:, 1]) - z).max() < 0.5


def test_an_outlier_leaving_the_hover_starts_no_ring() -> None:
    """The first range off the hover point 15 m long: the old bank's gate rejects it and the ring
    is started from the next range, which it lets through."""
    tr = TargetTracker(EstimatorConfig())
    starts = {}
    for k in range(33):
        t = 0.1 * k
        obs = (10.0 * max(t - 3.0, 0.0), 0.0)
        z = math.hypot(40.0 - obs[0], 3.0 * t) + (15.0 if k == 31 else 0.0)
        up = tr.process(RangeMeasurement(t, z), (*obs, 0.0))
        assert tr.bank is not None
        starts[k] = (tr.bank.t0, up.accepted)
    assert starts[31] == (0.0, False)  # rejected by the hover's bank, which goes on
    assert starts[32] == (pytest.approx(3.2), True) and tr.bank.after_hover and tr.reinitialisations == 0


def test_a_bank_started_after_a_hover_is_not_started_again_by_a_creep() -> None:
    """0.5 m/s after the hover: 1 m from the new bank's start only 2 s later, past HOVER_RESTART_S.
    That bank is not started again (it would be every 2 s); it is split, as a moving start is."""
    tr = _fly(hover_s=3.0, until=10.0, creep=0.5)
    bank = tr.bank
    assert bank is not None
    assert bank.t0 == pytest.approx(5.0) and tr.reinitialisations == 0  # the one start after the hover
    assert bank.moved and len(bank) > EstimatorConfig().init.ring_hypotheses  # split


def test_prior_bank_is_reopened_when_the_observer_leaves_a_hover() -> None:
    """A prior bank's weights carry the prior, so it is reopened (the same bank, its velocity
    covariance widened by the start's velocity sigma^2 per axis), not started again."""
    init = InitConfig(mode="prior", position=(40.0, 5.0), position_sigma=15.0, velocity_sigma=3.0)
    cfg = EstimatorConfig(init=init)
    hover = _fly(hover_s=3.0, until=3.0, cfg=cfg)
    assert hover.bank is not None and hover.bank.around_prior
    tr = _fly(hover_s=3.0, until=3.1, cfg=cfg)
    assert tr.bank is not None and tr.bank.t0 == 0.0 and not tr.bank.after_hover
    v_hover = hover.bank.P[:, 2, 2] + hover.bank.P[:, 3, 3]
    v_open = tr.bank.P[:, 2, 2] + tr.bank.P[:, 3, 3]  # += 2 velocity_sigma^2, then this range
    assert v_open.min() > v_hover.max() + init.velocity_sigma**2


def test_bank_of_a_moving_observer_is_not_started_again() -> None:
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


@pytest.mark.slow
def test_hover_start_campaign_keeps_its_late_tail_small(process_pool: Executor) -> None:
    """The packaged multicopter campaign held still for its first 10-16 s (`vehicle.hover`, the PX4
    wait on the ground and climb), `plan`, 100 geometries x 2 runs, seed 3 (not one of the seeds
    the rule was measured on). Measured on seeds 0-2, 400 runs each (docs/estimator.md "Hover
    starts"): within 3 m at 30 s 90-94% and 4-6 runs above 10 m after 30 s when the ring bank is
    started again, 84-86% and 26-33 runs when it was reopened. Here: 95% and 2 runs; reopened,
    84.5% and 11."""
    import yaml

    from rangeloc_mav.evaluation.campaign import campaign_from_mapping, run_campaign
    from rangeloc_mav.resources import config_file

    data = yaml.safe_load(config_file("campaigns", "multicopter.yaml").read_text())
    data["vehicle"]["hover"] = [10, 16]
    spec = campaign_from_mapping(data, name="multicopter-hover")
    s = run_campaign(spec, ["plan"], geometries=100, runs=2, seed=3, executor=process_pool).summary("plan")
    print(f"hover start, seed 3: within 3 m at 20 / 30 s {s.within_at[20.0]:.0%} / {s.within_at[30.0]:.0%}, "
          f"runs above 10 m after 30 s {s.late_runs}")
    assert s.within_at[30.0] >= 0.89
    assert s.late_runs is not None and s.late_runs <= 5


def test_no_turn_planned_on_the_hover_bank_is_flown_on_the_new_ring() -> None:
    """`plan` chooses the next step's turn beside the hot path (Localiser.refresh), on the bank of
    the moment. The step whose range starts the ring again after the hover must not fly a turn
    chosen on the bank it replaced (Localiser._is_due compares the tracker's `starts`)."""
    from rangeloc_mav.evaluation.campaign import (
        campaign_from_mapping,
        draw_geometry,
        geometry_scenario,
        world_seed,
    )
    from rangeloc_mav.evaluation.closed_loop import estimator_config, run_closed_loop

    spec = campaign_from_mapping({"vehicle": {"speed": 8, "max_turn_rate": 0.6, "hover": [2, 3]},
                                  "duration": 8.0})
    geom = draw_geometry(spec, 4, 0)
    scn = geometry_scenario(spec, geom)
    rec = run_closed_loop(scn, "plan", world_seed(4, 0, 0), record_problems=True, hover_s=geom.hover)
    assert len(rec.problems) == len(rec.time_s) == int(rec.measured.sum())  # one decision per range
    tr = TargetTracker(estimator_config(scn))  # the run's tracker again, on the run's ranges
    restart = None
    for k, t in enumerate(rec.time_s):
        obs = (float(rec.observer[k, 0]), float(rec.observer[k, 1]), -float(rec.height_m[k]))
        tr.process(RangeMeasurement(float(t), float(rec.range_m[k])), obs)
        if restart is None and tr.starts == 2:
            restart = k
    assert restart is not None and rec.time_s[restart] >= geom.hover and tr.bank is not None
    planned = [p.planned_turn_rate is not None for p, _ in rec.problems]
    assert planned[restart - 1] and not planned[restart]  # planned on the old bank; not flown
    assert any(planned[restart + 1:])  # planning goes on on the new ring
