"""The offline closed loop: the world (rangeloc_sim) and the same Localiser.step the service runs.

Per step k (t_k = k * dt, k = 0 .. steps, so the last sample is at t = duration):
  1. the World measures a range at t_k (None on dropout / out of sensor limits);
  2. Localiser.step consumes it with the observer's OwnState at t_k (position, velocity,
     heading = course) and returns the next command (None until an estimate exists);
  3. the command's velocity (the strategy's heading at its speed, after the clearance rule) and
     yaw become a rangeloc_sim Command and move the world one dt; with no command the previous
     one is kept.
The scenario's sensor and target faults (range_dropout, outlier_burst, target_manoeuvre) are
applied; link_drop and pilot_mode need a link and an autopilot and are left to the SITL stub.

Monte Carlo: run i uses World(scenario, seed_i) with seed_i drawn from SeedSequence([seed, i]), so
every strategy sees the same target, noise sequence and prior draw for the same (seed, i)
(common random numbers make the strategy comparison sharper).
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import time
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from rangeloc_sim.scenario import FaultSpec, Scenario
from rangeloc_sim.world import Command, World

from rangeloc_mav.config import ConfigError, EstimatorConfig, GuidanceConfig, SafetyConfig, from_mapping
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.guidance.law import HeadingDecision, wrap_angle
from rangeloc_mav.guidance.strategies import GuidanceProblem, HeadingStrategy, make_strategy
from rangeloc_mav.localiser import Localiser, OwnState

ProgressFn = Callable[[int, int], None]


# --- configuration from a scenario ------------------------------------------------------------


def strategy_names() -> tuple[str, ...]:
    """Every strategy name the configuration accepts (GuidanceConfig.strategy's Literal)."""
    return typing.get_args(typing.get_type_hints(GuidanceConfig)["strategy"])


def available_strategies() -> tuple[str, ...]:
    """The strategies `make_strategy` can build here (a strategy whose module is missing is left out)."""
    out = []
    for name in strategy_names():
        try:
            make_strategy(GuidanceConfig(strategy=name), np.random.default_rng(0))  # type: ignore[arg-type]
        except Exception:  # a strategy still being written (half a module) is not available
            continue
        out.append(name)
    return tuple(out)


def guidance_config(scenario: Scenario, strategy: str | None = None) -> GuidanceConfig:
    """The scenario's `guidance:` section, validated, with `strategy` overriding its strategy."""
    data = dict(scenario.guidance)
    if strategy is not None:
        data["strategy"] = strategy
    return from_mapping(GuidanceConfig, data, "guidance")


def estimator_config(scenario: Scenario, world: World | None = None) -> EstimatorConfig:
    """The scenario's `estimator:` section, validated.

    For `init.mode: prior` with a world, the prior is drawn per run from the world's seeded rng:
    position = truth + N(0, position_sigma) per axis, velocity = truth + N(0, velocity_sigma),
    so P0 (built by the tracker from the same sigmas) matches the draw.
    `range_geometry` is the simulated sensor's (the user knows which sensor they fly) unless the
    section sets it; the target's altitude only ever comes from the section.
    """
    data = {"range_geometry": scenario.sensor.geometry, **scenario.estimator}
    base = from_mapping(EstimatorConfig, data, "estimator", expert=True)  # validate before drawing
    if world is None or base.init.mode != "prior":
        return base
    init = dict(data.get("init") or {})
    if "position" in init or "velocity" in init:
        raise ConfigError("estimator.init.position",
                          "set by the simulator from the truth and the sigmas; leave it out of the scenario")
    d = world.rng.standard_normal(4)
    (pn, pe), (vn, ve) = world.target_position(), world.target_velocity()
    ps, vs = base.init.position_sigma, base.init.velocity_sigma
    init["position"] = [pn + ps * d[0], pe + ps * d[1]]
    init["velocity"] = [vn + vs * d[2], ve + vs * d[3]]
    data["init"] = init
    return from_mapping(EstimatorConfig, data, "estimator", expert=True)


def true_process_q(scenario: Scenario, cfg: EstimatorConfig) -> tuple[float, str]:
    """The q of the *true* target motion, for the PCRLB, and how far to trust the bound.

    A bound is a property of the system, not of the filter: for a truly constant-velocity target
    Q = 0 and the bound is exact ("exact"); the estimator's q is a tuning that only costs it
    accuracy. random_acceleration draws a ~ N(0, sigma_a) per axis per step, a velocity variance
    sigma_a^2 dt^2 per step, i.e. q = sigma_a^2 dt in the continuous model ("approximate": the
    discrete Q differs in the position terms). A turning or manoeuvring target is not a CV target
    at all: the bound then uses the estimator's q and is only "nominal".
    """
    tg = scenario.target
    if tg.manoeuvres or (tg.motion == "constant_turn" and tg.turn_rate != 0.0):
        return cfg.q, "nominal"
    if tg.motion == "random_acceleration":
        return tg.acceleration_sigma**2 * scenario.dt, "approximate"
    return 0.0, "exact"


def prior_covariance(cfg: EstimatorConfig) -> np.ndarray:
    """P0 of the PCRLB: diag(position_sigma^2 x2, velocity_sigma^2 x2) of the scenario's init.

    For `ring` starts this is a nominal prior (the ring bank has no single P0): the bound is then
    the bound for an estimator that had this prior, a floor the ring start cannot beat.
    """
    i = cfg.init
    return np.diag([i.position_sigma**2] * 2 + [i.velocity_sigma**2] * 2)


# --- one run ----------------------------------------------------------------------------------


@dataclass
class RunRecord:
    """Everything one closed-loop run did, one row per step (n = steps + 1).

    Arrays: time_s (n,), target (n, 4) true [north, east, vn, ve], estimate (n, 4) and
    covariance (n, 4, 4) after the step's update (NaN before the first estimate), observer (n, 2),
    observer_velocity (n, 2), heading (n,) the heading flown after step k (commanded or kept),
    commanded (n,) bool, decision_j (n,) the strategy's J (NaN without a command), range_m (n,)
    measured (NaN on dropout), true_range_m (n,), height_m (n,) the observer's true height above the
    target as the sensor sees it (0 for a horizontal range). `problems` holds (GuidanceProblem,
    HeadingDecision) per command when the run was asked to record them.
    """

    time_s: np.ndarray
    target: np.ndarray
    estimate: np.ndarray
    covariance: np.ndarray
    observer: np.ndarray
    observer_velocity: np.ndarray
    heading: np.ndarray
    commanded: np.ndarray
    decision_j: np.ndarray
    range_m: np.ndarray
    true_range_m: np.ndarray
    height_m: np.ndarray
    initial_heading: float
    dt: float
    sigma_r: float
    p0: np.ndarray
    q: float  # the estimator's q
    bound_q: float  # the true target's process noise, for the PCRLB (see true_process_q)
    bound_kind: str  # "exact", "approximate" or "nominal" (see true_process_q)
    reinitialisations: int = 0
    rejected: int = 0
    problems: list[tuple[GuidanceProblem, HeadingDecision]] = field(default_factory=list)

    @property
    def error_m(self) -> np.ndarray:
        """Position error |estimate - truth| per step (NaN before the first estimate)."""
        d = self.estimate[:, :2] - self.target[:, :2]
        return np.hypot(d[:, 0], d[:, 1])

    @property
    def turn_rate(self) -> np.ndarray:
        """Heading rate per step, rad/s: wrap(h_k - h_{k-1}) / dt with h_{-1} = the initial heading."""
        h = np.concatenate(([self.initial_heading], self.heading))
        dh = np.array([wrap_angle(float(a)) for a in np.diff(h)])
        return dh / self.dt

    @property
    def measured(self) -> np.ndarray:
        return np.isfinite(self.range_m)

    def line_of_sight(self) -> np.ndarray:
        """True observer-minus-target per step, (n, 2) for horizontal ranges, (n, 3) with the height
        for slant ones (what information.FisherAccumulator and pcrlb_series take)."""
        rel = self.observer - self.target[:, :2]
        if not self.height_m.any():
            return rel
        return np.column_stack([rel, self.height_m])


class _Recording:
    """A strategy that records each (problem, decision); it plans ahead if the strategy does."""

    def __init__(self, strategy: HeadingStrategy,
                 sink: list[tuple[GuidanceProblem, HeadingDecision]]) -> None:
        self.strategy, self.sink = strategy, sink
        if hasattr(strategy, "plan_ahead"):
            self.plan_ahead = strategy.plan_ahead

    def __call__(self, p: GuidanceProblem) -> HeadingDecision:
        d = self.strategy(p)
        self.sink.append((p, d))
        return d


def run_closed_loop(
    scenario: Scenario,
    strategy: str | None = None,
    seed: int = 0,
    record_problems: bool = False,
    estimator: EstimatorConfig | None = None,
    min_standoff: float = SafetyConfig.min_standoff,
    hover_s: float = 0.0,
) -> RunRecord:
    """One closed-loop run of `scenario` flying `strategy` (None: the scenario's `guidance.strategy`,
    else the default, as `simulate` flies it), world seeded with `seed`.

    `estimator` replaces the scenario's estimator section (used to try tunings); its prior, when
    `init.mode` is prior and no position is given, is drawn from the world as for the scenario.
    `min_standoff` is the clearance rule's (safety.min_standoff, guidance/clearance.py).
    For the first `hover_s` seconds the observer is held still (commanded to zero velocity) while
    the localiser steps on every range, as the service holds while it climbs: the estimator runs,
    the guidance's commands are dropped.
    """
    world = World(scenario, seed=seed)
    if estimator is None:
        ecfg = estimator_config(scenario, world)
    elif estimator.init.mode == "prior" and estimator.init.position is None:
        ecfg = _with_drawn_prior(estimator, world)
    else:
        ecfg = estimator
    gcfg = guidance_config(scenario, strategy)
    # after the prior draw: the PSO's particles come from the same per-run stream
    strat = make_strategy(gcfg, world.rng, min_standoff)
    problems: list[tuple[GuidanceProblem, HeadingDecision]] = []
    if record_problems:
        strat = _Recording(strat, problems)
    loc = Localiser(ecfg, gcfg, strategy=strat, min_standoff=min_standoff)

    n = scenario.steps + 1
    dt = scenario.dt
    bound_q, bound_kind = true_process_q(scenario, ecfg)
    nan4 = np.full((n, 4), np.nan)
    time_s = np.arange(n) * dt
    target, estimate = nan4.copy(), nan4.copy()
    covariance = np.full((n, 4, 4), np.nan)
    observer, observer_vel = np.empty((n, 2)), np.empty((n, 2))
    heading, decision_j = np.empty(n), np.full(n, np.nan)
    commanded = np.zeros(n, dtype=bool)
    range_m, true_range, height = np.full(n, np.nan), np.empty(n), np.zeros(n)
    slant = scenario.sensor.geometry == "slant"

    obs, tgt = world.observer, world.target
    initial_heading = obs.course
    flying = initial_heading
    velocity = Command(0.0, 0.0, flying) if hover_s > 0 else Command.from_heading(flying, gcfg.speed)
    faults = [f for f in scenario.faults if f.kind in _OFFLINE_FAULTS]
    manoeuvres_done: set[int] = set()
    for k in range(n):
        t = k * dt  # not world.t: summing dt drifts, and the tracker's dt comes from these stamps
        if faults:
            _apply_faults(world, faults, t, manoeuvres_done)
        target[k] = (tgt.north, tgt.east, tgt.vn, tgt.ve)
        observer[k] = (obs.north, obs.east)
        observer_vel[k] = (obs.vn, obs.ve)
        true_range[k] = world.true_range()
        if slant:
            height[k] = tgt.down - obs.down
        reading = world.measure(t)
        if reading is not None:
            range_m[k] = reading.range
            own = OwnState(t, (obs.north, obs.east), (obs.vn, obs.ve), obs.course, obs.down)
            holding = t < hover_s - 1e-9
            if holding:  # as the service does while it does not stream guidance: the first flown
                loc.last_command = None  # heading turns from the vehicle's, not from dropped ones
            res = loc.step(RangeMeasurement(t, reading.range), own)
            loc.refresh(plan_ahead=not holding)  # as the service does, once the command has left
            est = loc.tracker.estimate()  # as the service logs it: both target models have the range
            if est is not None:
                estimate[k] = (*est.position, *est.velocity)
                covariance[k] = est.covariance
            if holding:
                velocity = Command(0.0, 0.0, flying)
            elif res.command is not None:
                flying = res.command.heading
                velocity = Command(*res.command.velocity, flying)
                commanded[k] = True
                decision_j[k] = res.command.decision.gain
        else:  # dropout: record the tracker's prediction to t_k (the tracker itself is unchanged)
            est = loc.tracker.estimate_at(t)
            if est is not None:
                estimate[k] = (*est.position, *est.velocity)
                covariance[k] = est.covariance
        heading[k] = flying
        if k < n - 1:
            world.step(dt, velocity)

    return RunRecord(
        time_s=time_s, target=target, estimate=estimate, covariance=covariance, observer=observer,
        observer_velocity=observer_vel, heading=heading, commanded=commanded, decision_j=decision_j,
        range_m=range_m, true_range_m=true_range, height_m=height, initial_heading=initial_heading, dt=dt,
        sigma_r=ecfg.sigma_r, p0=prior_covariance(ecfg), q=ecfg.q, bound_q=bound_q, bound_kind=bound_kind,
        reinitialisations=loc.tracker.reinitialisations, rejected=loc.tracker.rejected,
        problems=problems,
    )


# Faults that mean something without a link: the sensor's and the target's. link_drop and
# pilot_mode act on the MAVLink link and the autopilot, which only the SITL stub has.
_OFFLINE_FAULTS = ("range_dropout", "outlier_burst", "target_manoeuvre")


def _apply_faults(world: World, faults: Sequence[FaultSpec], t: float, done: set[int]) -> None:
    eps = 1e-9  # t = k * dt: a fault at 40.0 s starts at the sample stamped 40.0
    active = [f for f in faults if f.duration > 0 and f.time - eps <= t < f.time + f.duration - eps]
    world.sensor.forced_dropout = any(f.kind == "range_dropout" for f in active)
    sizes = [f.size for f in active if f.kind == "outlier_burst"]
    world.sensor.forced_outlier_size = sizes[0] if sizes else None
    for i, f in enumerate(faults):
        if f.kind == "target_manoeuvre" and i not in done and t >= f.time - eps:
            world.target.manoeuvre(f.heading, f.speed)
            done.add(i)


def _with_drawn_prior(cfg: EstimatorConfig, world: World) -> EstimatorConfig:
    import dataclasses

    d = world.rng.standard_normal(4)
    (pn, pe), (vn, ve) = world.target_position(), world.target_velocity()
    ps, vs = cfg.init.position_sigma, cfg.init.velocity_sigma
    init = dataclasses.replace(cfg.init, position=(pn + ps * d[0], pe + ps * d[1]),
                               velocity=(vn + vs * d[2], ve + vs * d[3]))
    return dataclasses.replace(cfg, init=init)


# --- information on the true trajectory -------------------------------------------------------


def det_fim_series(rec: RunRecord) -> np.ndarray:
    """det of the cumulative position FIM (Fig. 5) after each step, true geometry, received ranges only."""
    from rangeloc_mav.guidance.information import FisherAccumulator

    acc = FisherAccumulator()
    out = np.empty(len(rec.time_s))
    rel = rec.line_of_sight()
    for k in range(len(rec.time_s)):
        if rec.measured[k]:
            acc.add(rel[k], rec.sigma_r)
        out[k] = acc.det
    return out


def pcrlb_m(rec: RunRecord, q: float | None = None) -> np.ndarray:
    """PCRLB position bound sqrt(trace(Jinf^-1)_pos) per step on this run's true trajectory.

    q: process noise of the recursion; None = the true target's (rec.bound_q), pass rec.q for the
    bound of the estimator's own model. P0 is the run's prior (the first range at t_0 updates it).
    Steps without a range carry the bound of the last range (a prediction would raise it
    slightly: a dropout costs a little).
    """
    from rangeloc_mav.guidance.information import pcrlb_series

    m = rec.measured
    out = np.full(len(rec.time_s), math.sqrt(rec.p0[0, 0] + rec.p0[1, 1]))
    if not m.any():
        return out
    idx = np.flatnonzero(m)
    t = rec.time_s[idx]
    dts = np.diff(t, prepend=0.0)  # P0 refers to t = 0
    rel = rec.line_of_sight()[idx]
    bound = pcrlb_series(rel, dts, rec.p0, rec.bound_q if q is None else q, rec.sigma_r)
    # forward fill: step k gets the bound after the last range at or before k
    pos = np.searchsorted(idx, np.arange(len(rec.time_s)), side="right") - 1
    have = pos >= 0
    out[have] = bound[pos[have]]
    return out


# --- Monte Carlo ------------------------------------------------------------------------------


def run_seed(seed: int, run: int) -> int:
    """The world seed of run `run` of a Monte Carlo seeded with `seed` (independent streams)."""
    return int(np.random.SeedSequence([seed, run]).generate_state(1)[0])


@dataclass
class MonteCarloResult:
    """A Monte Carlo of one strategy on one scenario.

    time_s (n,); rmse_m (n,): position RMSE over runs (a run whose estimate is NaN at a step is
    left out there); error_m (runs, n); pcrlb_m (n,): the PCRLB averaged over runs in the MSE sense,
    sqrt(mean_i bound_i^2), each run's bound on its own true trajectory (the trajectory depends on
    the estimate, so each run has its own floor; this is the floor under rmse_m), with the true
    target's process noise (pcrlb_kind says how exact, see true_process_q); pcrlb_run0_m: run 0's
    alone; pcrlb_model_m: the same average with the estimator's q (the bound for the filter's own
    model: a filter with that q cannot beat it on average); det_fim (n,): cumulative det FIM of
    run 0 (Fig. 5); max_abs_turn_rate_rad_s over all runs and steps, from consecutive flown
    headings; min_range_m: the smallest true range over all runs and steps; final_rmse_m =
    rmse_m[-1]; runtime_s: wall time of the whole call (runs and bounds); run0: run 0's record
    (for plots); reinitialisations: per run, the tracker's restarts.
    """

    scenario: str
    strategy: str
    runs: int
    seed: int
    time_s: np.ndarray
    rmse_m: np.ndarray
    error_m: np.ndarray
    pcrlb_m: np.ndarray
    pcrlb_run0_m: np.ndarray
    pcrlb_model_m: np.ndarray
    pcrlb_kind: str
    det_fim: np.ndarray
    max_abs_turn_rate_rad_s: float
    min_range_m: float
    final_rmse_m: float
    runtime_s: float
    run0: RunRecord
    reinitialisations: list[int]
    max_turn_rate_limit: float
    records: list[RunRecord] | None = None

    def index(self, t: float) -> int | None:
        """The step nearest time t, or None outside the run."""
        dt = self.time_s[1] - self.time_s[0] if len(self.time_s) > 1 else 1.0
        k = round(t / dt)
        return k if 0 <= k < len(self.time_s) else None

    def at(self, series: np.ndarray, t: float) -> float:
        """The value of a per-step series at time t (nearest step; NaN outside the run)."""
        k = self.index(t)
        return math.nan if k is None else float(series[k])

    def rmse_at(self, t: float) -> float:
        return self.at(self.rmse_m, t)

    def pcrlb_at(self, t: float) -> float:
        return self.at(self.pcrlb_m, t)

    def to_json(self) -> dict[str, Any]:
        def clean(a: np.ndarray) -> list[Any]:
            return [None if not math.isfinite(v) else float(v) for v in np.asarray(a, dtype=float).ravel()]

        return {
            "scenario": self.scenario,
            "strategy": self.strategy,
            "runs": self.runs,
            "seed": self.seed,
            "time_s": clean(self.time_s),
            "rmse_m": clean(self.rmse_m),
            "error_m": [clean(e) for e in self.error_m],
            "pcrlb_m": clean(self.pcrlb_m),
            "pcrlb_source": "RMS over runs of each run's PCRLB on its own true trajectory",
            "pcrlb_kind": self.pcrlb_kind,
            "pcrlb_run0_m": clean(self.pcrlb_run0_m),
            "pcrlb_model_m": clean(self.pcrlb_model_m),
            "det_fim": clean(self.det_fim),
            "max_abs_turn_rate_rad_s": self.max_abs_turn_rate_rad_s,
            "max_turn_rate_limit_rad_s": self.max_turn_rate_limit,
            "min_range_m": self.min_range_m,
            "final_rmse_m": self.final_rmse_m,
            "runtime_s": self.runtime_s,
            "reinitialisations": self.reinitialisations,
        }


def run_monte_carlo(
    scenario: Scenario,
    strategy: str | None = None,
    runs: int = 100,
    seed: int = 0,
    progress: ProgressFn | None = None,
    keep_records: bool = False,
    estimator: EstimatorConfig | None = None,
    executor: cf.Executor | None = None,
) -> MonteCarloResult:
    """`runs` closed-loop runs of `strategy` (None: the scenario's, as in run_closed_loop) on
    `scenario`; see MonteCarloResult for the fields.

    Run i's world is seeded with run_seed(seed, i). progress(done, runs) is called after each run.
    keep_records keeps every RunRecord (memory). `estimator` replaces the scenario's estimator
    section (to try a tuning; a prior without position is drawn per run as for the scenario).
    `executor` (e.g. a ProcessPoolExecutor) flies the runs in its workers; the result is the same
    to the bit as without one (each run is seeded by its index, and the runs are taken in order),
    only runtime_s differs. Raises ConfigError (naming the key) for a bad estimator/guidance
    section or strategy.
    """
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    gcfg = guidance_config(scenario, strategy)  # fail on a bad strategy before any work
    strategy = gcfg.strategy
    records: list[RunRecord] = []
    errors, bound_sq, model_sq = [], [], []
    max_rate, min_range = 0.0, math.inf
    reinit: list[int] = []
    run0: RunRecord | None = None
    pcrlb0 = np.empty(0)
    t0 = time.perf_counter()
    tasks = [(scenario, strategy, run_seed(seed, i), estimator) for i in range(runs)]
    flown = map(_fly_one, tasks) if executor is None else executor.map(_fly_one, tasks)
    for i, (rec, bound, model) in enumerate(flown):
        bound_sq.append(bound**2)
        model_sq.append(model**2)
        if i == 0:
            run0, pcrlb0 = rec, bound
        if keep_records:
            records.append(rec)
        errors.append(rec.error_m)
        max_rate = max(max_rate, float(np.max(np.abs(rec.turn_rate))))
        min_range = min(min_range, float(np.min(rec.true_range_m)))
        reinit.append(rec.reinitialisations)
        if progress is not None:
            progress(i + 1, runs)
    assert run0 is not None
    err = np.vstack(errors)
    rmse = _rmse(err)
    det_fim = det_fim_series(run0)
    runtime = time.perf_counter() - t0
    return MonteCarloResult(
        scenario=scenario.name, strategy=strategy, runs=runs, seed=seed, time_s=run0.time_s,
        rmse_m=rmse, error_m=err, pcrlb_m=np.sqrt(np.mean(bound_sq, axis=0)), pcrlb_run0_m=pcrlb0,
        pcrlb_model_m=np.sqrt(np.mean(model_sq, axis=0)), pcrlb_kind=run0.bound_kind, det_fim=det_fim,
        max_abs_turn_rate_rad_s=max_rate, min_range_m=min_range, final_rmse_m=float(rmse[-1]),
        runtime_s=runtime, run0=run0, reinitialisations=reinit,
        max_turn_rate_limit=gcfg.max_turn_rate, records=records if keep_records else None,
    )


def _fly_one(
    task: tuple[Scenario, str, int, EstimatorConfig | None],
) -> tuple[RunRecord, np.ndarray, np.ndarray]:
    """One Monte Carlo run and its PCRLB (on the run's bound q, and on its model's q): the unit of
    work run_monte_carlo hands an executor."""
    scenario, strategy, world_seed, estimator = task
    rec = run_closed_loop(scenario, strategy, world_seed, estimator=estimator)
    bound = pcrlb_m(rec)
    return rec, bound, bound if rec.bound_q == rec.q else pcrlb_m(rec, rec.q)


def _rmse(err: np.ndarray) -> np.ndarray:
    sq = err**2
    ok = np.isfinite(sq)
    cnt = ok.sum(axis=0)
    tot = np.where(ok, sq, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, np.sqrt(tot / np.maximum(cnt, 1)), np.nan)


def compare_strategies(
    scenario: Scenario,
    strategies: Sequence[str],
    runs: int = 100,
    seed: int = 0,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, MonteCarloResult]:
    """run_monte_carlo for each strategy, same seeds (common random numbers)."""
    out = {}
    for s in strategies:
        cb = None if progress is None else (lambda d, n, s=s: progress(s, d, n))
        out[s] = run_monte_carlo(scenario, s, runs, seed, progress=cb)
    return out
