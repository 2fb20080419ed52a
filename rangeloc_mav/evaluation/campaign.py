"""A campaign: many random geometries of one vehicle, every strategy on each, the same seeds.

A campaign spec (YAML, example config/campaigns/multicopter.yaml, reference docs/campaign.md) gives
ranges to draw from: the vehicle's speed, turn rate, altitude and initial course; the target's
distance and bearing from the vehicle's start, whether it is parked, its speed and heading; the
range noise. It also names the sensor geometry, the estimator's start, the duration, and carries the
estimator/guidance sections through to every run.

Geometry g is drawn from SeedSequence([seed, g]) (the draw order is fixed, see `draw_geometry`) and
becomes a rangeloc_sim Scenario: observer at the origin flying at its drawn speed, which is also its
maximum speed and the guidance's commanded speed; the drawn turn rate is the vehicle's limit and the
guidance's max_turn_rate. Run r of geometry g seeds its World from SeedSequence([seed, g],
spawn_key=(r,)), for every strategy: each strategy sees the same geometries, targets and noise
(common random numbers), so differences between strategies are the strategies'.

`run_campaign` submits one task per (strategy, geometry, run) to any concurrent.futures.Executor
(a ProcessPoolExecutor, or a Dask or Ray one, docs/campaign.md) or runs them in this process; the
results are put in (strategy, geometry, run) order, whatever order they finish in, so they do not
depend on the executor or the number of workers. Only the `timing` of a result does.
"""

from __future__ import annotations

import concurrent.futures as cf
import copy
import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from rangeloc_sim.scenario import ObserverSpec, Scenario, ScenarioError, SensorSpec, TargetSpec

from rangeloc_mav.config import (
    ConfigError,
    EstimatorConfig,
    GuidanceConfig,
    from_mapping,
    load_yaml,
    require,
)
from rangeloc_mav.evaluation.closed_loop import (
    estimator_config,
    guidance_config,
    run_closed_loop,
    strategy_names,
)
from rangeloc_mav.guidance.strategies import make_strategy

ProgressFn = Callable[[int, int], None]
Interval = tuple[float, float]
# [low, high] in the YAML, or one number: that value, always. Checked by _interval (so that a bad item
# is named, e.g. target.speed[1]); a (low, high) tuple of floats after the check.
AnyInterval = Any
_ANY_ANGLE = (-math.pi, math.pi)
_EPS = 1e-9  # t = k * dt: a checkpoint at 30.0 s is the sample stamped 30.0


class CampaignError(ValueError):
    """A run that could not be built (one picklable message: it may come back from a worker process)."""


# --- the spec ---------------------------------------------------------------------------------


def _interval(obj: Any, name: str, low: float | None = None, strict: bool = False,
              high: float | None = None) -> None:
    """Check the field `name` of a spec section and store it as a (low, high) tuple of floats."""
    def number(x: Any) -> bool:
        return isinstance(x, (int, float)) and not isinstance(x, bool)

    value = getattr(obj, name)
    if number(value):
        value = (value, value)
    require(isinstance(value, (list, tuple)) and len(value) == 2, name,
            f"expected a number or [low, high], got {value!r}")
    for i, x in enumerate(value):
        require(number(x), f"{name}[{i}]", f"expected a number, got {x!r}")
    lo, hi = float(value[0]), float(value[1])
    require(math.isfinite(lo) and math.isfinite(hi), name, "must be finite")
    require(lo <= hi, name, f"expected [low, high] with low <= high, got [{lo:g}, {hi:g}]")
    if low is not None:
        require(lo > low if strict else lo >= low, name, f"must be {'>' if strict else '>='} {low:g}")
    if high is not None:
        require(hi <= high, name, f"must be <= {high:g}")
    object.__setattr__(obj, name, (lo, hi))


@dataclass(frozen=True)
class VehicleRanges:
    """What the vehicle can do, drawn per geometry (a number instead of [low, high]: fixed)."""

    speed: AnyInterval = (6.0, 12.0)  # m/s: initial = maximum = the guidance's commanded speed
    max_turn_rate: AnyInterval = (0.4, 0.8)  # rad/s: the vehicle's limit and guidance.max_turn_rate
    altitude: AnyInterval = (10.0, 30.0)  # m above home (the target is on the ground at home level)
    heading: AnyInterval = _ANY_ANGLE  # rad from north, the initial course
    velocity_time_constant: float = 0.0  # s, the vehicle's velocity response (0 = ideal)
    yaw_time_constant: float = 0.0  # s
    # s the vehicle holds still at its start, ranging, before guidance flies (as the service holds
    # while it climbs; on PX4 ranging began 12 s before take-off and the climb took 4 s more)
    hover: AnyInterval = 0.0

    def __post_init__(self) -> None:
        _interval(self, "speed", 0.0, strict=True)
        _interval(self, "max_turn_rate", 0.0, strict=True)
        _interval(self, "altitude", 0.0)
        _interval(self, "heading")
        _interval(self, "hover", 0.0)
        require(self.velocity_time_constant >= 0, "velocity_time_constant", "must be >= 0")
        require(self.yaw_time_constant >= 0, "yaw_time_constant", "must be >= 0")


@dataclass(frozen=True)
class TargetRanges:
    """Where the target starts (relative to the vehicle's start) and how it moves."""

    distance: AnyInterval = (30.0, 120.0)  # m, horizontal, from the vehicle's start
    bearing: AnyInterval = _ANY_ANGLE  # rad from north, of the target seen from the vehicle's start
    parked_probability: float = 0.5  # share of geometries whose target does not move
    speed: AnyInterval = (0.0, 3.0)  # m/s of a target that moves (constant velocity)
    heading: AnyInterval = _ANY_ANGLE  # rad from north

    def __post_init__(self) -> None:
        _interval(self, "distance", 0.0, strict=True)
        _interval(self, "bearing")
        require(0.0 <= self.parked_probability <= 1.0, "parked_probability", "must be in [0, 1]")
        _interval(self, "speed", 0.0)
        _interval(self, "heading")


@dataclass(frozen=True)
class SensorRanges:
    """The ranging radio."""

    geometry: Literal["slant", "horizontal"] = "slant"  # slant: the 3-D distance (a radio)
    sigma: AnyInterval = 1.0  # m, range noise 1-sigma; also estimator.sigma_r unless that is set
    rate: float = 10.0  # Hz
    dropout_probability: float = 0.0

    def __post_init__(self) -> None:
        _interval(self, "sigma", 0.0, strict=True)
        require(self.rate > 0, "rate", "must be > 0")
        require(0.0 <= self.dropout_probability < 1.0, "dropout_probability", "must be in [0, 1)")


@dataclass(frozen=True)
class ReportSpec:
    """What the summary counts."""

    checkpoints: tuple[float, ...] = (10.0, 20.0, 30.0, 60.0)  # s; those past the duration are left out
    within: float = 3.0  # m: a run is "within" at t when its position error is <= this
    late_after: float = 30.0  # s
    late_error: float = 10.0  # m: a run is "late" when its error exceeds this at any t >= late_after

    def __post_init__(self) -> None:
        require(len(self.checkpoints) > 0, "checkpoints", "needs at least one time")
        for i, t in enumerate(self.checkpoints):
            require(math.isfinite(t) and t >= 0, f"checkpoints[{i}]", "must be >= 0 and finite")
        require(self.within > 0, "within", "must be > 0")
        require(self.late_after >= 0, "late_after", "must be >= 0")
        require(self.late_error > 0, "late_error", "must be > 0")


@dataclass(frozen=True)
class CampaignSpec:
    name: str = ""
    description: str = ""
    duration: float = 60.0  # s per run
    dt: float = 0.1  # s
    start: Literal["ring", "prior"] = "ring"  # the estimator's start (estimator.init.mode)
    geometries: int = 50  # default of --geometries
    runs: int = 4  # default of --runs: runs per geometry and strategy
    seed: int = 0  # default of --seed
    strategies: tuple[str, ...] = ("analytic", "band", "plan")  # default of --strategies
    vehicle: VehicleRanges = field(default_factory=VehicleRanges)
    target: TargetRanges = field(default_factory=TargetRanges)
    sensor: SensorRanges = field(default_factory=SensorRanges)
    report: ReportSpec = field(default_factory=ReportSpec)
    estimator: dict[str, Any] = field(default_factory=dict)  # passed through (EstimatorConfig's keys)
    guidance: dict[str, Any] = field(default_factory=dict)  # passed through, but speed/turn rate: drawn

    def __post_init__(self) -> None:
        require(self.duration > 0 and math.isfinite(self.duration), "duration", "must be > 0")
        require(0 < self.dt <= self.duration, "dt", "must be in (0, duration]")
        require(self.geometries >= 1, "geometries", "must be >= 1")
        require(self.runs >= 1, "runs", "must be >= 1")
        require(len(self.strategies) > 0, "strategies", "needs at least one strategy")
        known = strategy_names()
        for i, s in enumerate(self.strategies):
            require(s in known, f"strategies[{i}]", f"unknown strategy {s!r} (known: {', '.join(known)})")

    @property
    def checkpoints(self) -> tuple[float, ...]:
        """The report's checkpoints within the duration."""
        return tuple(t for t in self.report.checkpoints if t <= self.duration + _EPS)


# The guidance keys the campaign sets per geometry or per run (so a spec must not).
_DRAWN_GUIDANCE = {"speed": "vehicle.speed", "max_turn_rate": "vehicle.max_turn_rate",
                   "strategy": "strategies (or --strategies)"}


def estimator_section(spec: CampaignSpec, sigma: float) -> dict[str, Any]:
    """The estimator section of a geometry's scenario: the spec's, with `start` as init.mode and the
    drawn range noise as sigma_r unless the spec sets sigma_r (the estimator is told the sensor's noise)."""
    est = copy.deepcopy(spec.estimator)
    init = est.get("init")
    init = dict(init) if isinstance(init, dict) else {}
    init["mode"] = spec.start
    est["init"] = init
    est.setdefault("sigma_r", sigma)
    return est


def check_spec(spec: CampaignSpec) -> None:
    """The cross-section checks: ConfigError names the key."""
    for key, source in _DRAWN_GUIDANCE.items():
        require(key not in spec.guidance, f"guidance.{key}",
                f"set by the campaign from {source}; leave it out")
    init = spec.estimator.get("init")
    require(init is None or isinstance(init, dict), "estimator.init", f"expected a mapping, got {init!r}")
    if isinstance(init, dict):
        mode = init.get("mode")
        require(mode is None or mode == spec.start, "estimator.init.mode",
                f"conflicts with start: {spec.start} (set `start` only)")
        for key in ("position", "velocity"):
            require(key not in init, f"estimator.init.{key}",
                    "drawn by the simulator from the truth and the sigmas; leave it out")
    v = spec.vehicle
    for end in (0, 1):  # both ends of each drawn range: every draw must make a valid configuration
        drawn = {"guidance.speed": f"vehicle.speed[{end}]",
                 "guidance.max_turn_rate": f"vehicle.max_turn_rate[{end}]"}
        if "sigma_r" not in spec.estimator:  # else the spec's own estimator.sigma_r
            drawn["estimator.sigma_r"] = f"sensor.sigma[{end}]"
        g = {**spec.guidance, "speed": v.speed[end], "max_turn_rate": v.max_turn_rate[end]}  # type: ignore[index]
        try:
            from_mapping(EstimatorConfig, estimator_section(spec, spec.sensor.sigma[end]), "estimator",
                         expert=True)  # type: ignore[index]
            from_mapping(GuidanceConfig, g, "guidance")
        except ConfigError as exc:
            if exc.key not in drawn:
                raise
            raise ConfigError(drawn[exc.key], str(exc).split(": ", 1)[-1]) from None


def campaign_from_mapping(data: dict[str, Any], name: str = "") -> CampaignSpec:
    """Build and check a CampaignSpec from a parsed YAML mapping (raises ConfigError naming the key)."""
    if name and "name" not in data:
        data = {**data, "name": name}
    spec = from_mapping(CampaignSpec, data, "")
    check_spec(spec)
    return spec


def load_campaign_spec(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign YAML file; ConfigError names the dotted key."""
    return campaign_from_mapping(load_yaml(path), name=Path(path).stem)


# --- geometries -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Geometry:
    """One drawn geometry (SI units, rad from north)."""

    index: int
    speed: float
    max_turn_rate: float
    altitude: float
    heading: float
    target_distance: float
    target_bearing: float
    target_parked: bool
    target_speed: float
    target_heading: float
    sigma: float
    hover: float = 0.0  # s held still at the start, before guidance flies

    @property
    def target_position(self) -> tuple[float, float]:
        return (self.target_distance * math.cos(self.target_bearing),
                self.target_distance * math.sin(self.target_bearing))

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def draw_geometry(spec: CampaignSpec, seed: int, index: int) -> Geometry:
    """Geometry `index` of the campaign seeded `seed`: from SeedSequence([seed, index]), always drawn
    in this order (a fixed value still takes its draw, so fixing one range keeps the others' draws)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))

    def u(iv: Any) -> float:
        return float(rng.uniform(iv[0], iv[1]))

    v, tg = spec.vehicle, spec.target
    speed, rate, alt, heading = u(v.speed), u(v.max_turn_rate), u(v.altitude), u(v.heading)
    dist, bearing = u(tg.distance), u(tg.bearing)
    parked = bool(rng.random() < tg.parked_probability)
    t_speed, t_heading = u(tg.speed), u(tg.heading)
    sigma = u(spec.sensor.sigma)
    hover = u(v.hover)  # drawn last: a spec without a hover keeps every geometry it had before
    return Geometry(index=index, speed=speed, max_turn_rate=rate, altitude=alt, heading=heading,
                    target_distance=dist, target_bearing=bearing, target_parked=parked,
                    target_speed=0.0 if parked else t_speed, target_heading=t_heading, sigma=sigma,
                    hover=hover)


def geometry_scenario(spec: CampaignSpec, geom: Geometry) -> Scenario:
    """The sim Scenario of one geometry (observer at the origin, target by distance and bearing).
    A geometry with a hover starts at rest: fly it with run_closed_loop(..., hover_s=geom.hover)."""
    v, s = spec.vehicle, spec.sensor
    return Scenario(
        duration=spec.duration, dt=spec.dt,
        observer=ObserverSpec(position=(0.0, 0.0), heading=geom.heading,
                              speed=0.0 if geom.hover > 0 else geom.speed,
                              altitude=geom.altitude, max_speed=geom.speed, max_turn_rate=geom.max_turn_rate,
                              velocity_time_constant=v.velocity_time_constant,
                              yaw_time_constant=v.yaw_time_constant),
        target=TargetSpec(position=geom.target_position, speed=geom.target_speed,
                          heading=geom.target_heading),
        sensor=SensorSpec(sigma=geom.sigma, rate=s.rate, dropout_probability=s.dropout_probability,
                          geometry=s.geometry),
        estimator=estimator_section(spec, geom.sigma),
        guidance={**spec.guidance, "speed": geom.speed, "max_turn_rate": geom.max_turn_rate},
        name=f"{spec.name or 'campaign'}-g{geom.index}",
    )


def world_seed(seed: int, geometry: int, run: int) -> int:
    """The World seed of run `run` of geometry `geometry`: SeedSequence([seed, geometry], spawn_key=(run,)).

    (Not SeedSequence([seed, geometry, run]): that equals SeedSequence([seed, geometry]) for run 0.)
    """
    ss = np.random.SeedSequence([seed, geometry], spawn_key=(run,))
    return int(ss.generate_state(1)[0])


# --- one run (the unit of work an executor runs) ------------------------------------------------


@dataclass(frozen=True)
class RunTask:
    strategy: str
    geometry: int
    run: int
    seed: int  # the World's
    scenario: Scenario
    time_decisions: bool  # replay the run's guidance problems through a fresh strategy, timed
    hover_s: float = 0.0  # the geometry's hover: held still, ranging, before guidance flies


@dataclass(frozen=True)
class RunOutcome:
    """What a run gives the summary (small: it travels back from a worker).

    error_m (n,): position error per step (NaN before the first estimate); min_range_m: the closest
    true range, as the sensor measures it (slant for a slant sensor); min_horizontal_m: the closest
    horizontal distance. Timing (wall clock, differs run to run): loop_s, the run_closed_loop call;
    decision_ns over decisions_timed guidance calls (0 when not timed).
    """

    strategy: str
    geometry: int
    run: int
    seed: int
    error_m: np.ndarray
    min_range_m: float
    min_horizontal_m: float
    reinitialisations: int
    commanded: int
    loop_s: float
    decision_ns: int
    decisions_timed: int


def run_task(task: RunTask) -> RunOutcome:
    """One closed-loop run (a module-level function, so a process pool can pickle it)."""
    try:
        t0 = time.perf_counter()
        rec = run_closed_loop(task.scenario, task.strategy, task.seed, record_problems=task.time_decisions,
                              hover_s=task.hover_s)
        loop_s = time.perf_counter() - t0
        decision_ns = 0
        if task.time_decisions and rec.problems:
            gcfg = guidance_config(task.scenario, task.strategy)
            make_strategy(gcfg, np.random.default_rng(0))(rec.problems[0][0])  # warm: lazy imports, caches
            strat = make_strategy(gcfg, np.random.default_rng(0))  # fresh: band keeps state
            # the whole decision, as if nothing had been chosen ahead (plan_ahead's share included)
            problems = [dataclasses.replace(p, planned_turn_rate=None) for p, _ in rec.problems]
            t1 = time.perf_counter_ns()
            for problem in problems:
                strat(problem)
            decision_ns = time.perf_counter_ns() - t1
    except (ConfigError, ScenarioError) as exc:  # two-argument exceptions do not unpickle
        raise CampaignError(f"{task.scenario.name}: {exc}") from None
    rel = rec.observer - rec.target[:, :2]
    return RunOutcome(
        strategy=task.strategy, geometry=task.geometry, run=task.run, seed=task.seed,
        error_m=rec.error_m, min_range_m=float(np.min(rec.true_range_m)),
        min_horizontal_m=float(np.min(np.hypot(rel[:, 0], rel[:, 1]))),
        reinitialisations=rec.reinitialisations, commanded=int(rec.commanded.sum()), loop_s=loop_s,
        decision_ns=decision_ns, decisions_timed=len(rec.problems),
    )


# --- the campaign -----------------------------------------------------------------------------


def _clean(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class StrategySummary:
    """The summary of one strategy over every run of the campaign (see docs/campaign.md)."""

    strategy: str
    runs: int
    within_series: np.ndarray  # (n,) share of runs with error <= report.within at each step
    within_at: dict[float, float]  # checkpoint -> share
    late_runs: int | None  # runs above report.late_error at some t >= late_after (None: duration shorter)
    min_range_m: float
    min_horizontal_m: float
    worst_final_error_m: float  # inf when a run has no estimate at the end
    worst_run: tuple[int, int]  # (geometry, run)
    no_final_estimate: int
    reinitialisations: int
    decision_us: float  # guidance alone, per decision (replayed, timed)
    loop_us_per_step: float  # run_closed_loop wall time per commanded step (world + estimator + guidance)


@dataclass
class CampaignResult:
    spec: CampaignSpec
    strategies: tuple[str, ...]
    seed: int
    runs: int
    geometries: tuple[Geometry, ...]
    time_s: np.ndarray
    outcomes: dict[str, list[RunOutcome]]  # per strategy, in (geometry, run) order
    wall_s: float
    workers: int | None = None  # as reported (None: an executor passed in)

    def index(self, t: float) -> int:
        return min(round(t / self.spec.dt), len(self.time_s) - 1)

    def summary(self, strategy: str) -> StrategySummary:
        rep = self.spec.report
        outs = self.outcomes[strategy]
        err = np.vstack([o.error_m for o in outs])
        err_inf = np.where(np.isfinite(err), err, np.inf)  # no estimate: not within, above any bound
        within = np.mean(err_inf <= rep.within, axis=0)
        late: int | None = None
        if rep.late_after <= self.spec.duration + _EPS:
            k0 = int(np.searchsorted(self.time_s, rep.late_after - _EPS))
            late = int(np.sum(np.max(err_inf[:, k0:], axis=1) > rep.late_error))
        final = err_inf[:, -1]
        worst = int(np.argmax(final))
        timed = sum(o.decisions_timed for o in outs)
        steps = sum(o.commanded for o in outs)
        return StrategySummary(
            strategy=strategy, runs=len(outs), within_series=within,
            within_at={t: float(within[self.index(t)]) for t in self.spec.checkpoints},
            late_runs=late, min_range_m=min(o.min_range_m for o in outs),
            min_horizontal_m=min(o.min_horizontal_m for o in outs),
            worst_final_error_m=float(final[worst]), worst_run=(outs[worst].geometry, outs[worst].run),
            no_final_estimate=int(np.sum(~np.isfinite(final))),
            reinitialisations=sum(o.reinitialisations for o in outs),
            decision_us=sum(o.decision_ns for o in outs) / timed / 1e3 if timed else math.nan,
            loop_us_per_step=sum(o.loop_s for o in outs) / steps * 1e6 if steps else math.nan,
        )

    def to_json(self) -> dict[str, Any]:
        """Everything but `timing` depends only on the spec, the seed and the counts (not on workers)."""
        rep = self.spec.report
        strategies: dict[str, Any] = {}
        timing: dict[str, Any] = {"wall_s": self.wall_s, "workers": self.workers, "strategies": {}}
        for name in self.strategies:
            s = self.summary(name)
            runs = []
            for o in self.outcomes[name]:
                e = o.error_m
                late_e = e[int(np.searchsorted(self.time_s, rep.late_after - _EPS)):]
                runs.append({
                    "geometry": o.geometry, "run": o.run, "seed": o.seed,
                    "error_at_m": {f"{t:g}": _clean(float(e[self.index(t)])) for t in self.spec.checkpoints},
                    "final_error_m": _clean(float(e[-1])),
                    "max_error_after_late_m": (_clean(float(np.max(np.where(np.isfinite(late_e), late_e,
                                                                            np.inf))))
                                               if late_e.size else None),
                    "min_range_m": o.min_range_m, "min_horizontal_m": o.min_horizontal_m,
                    "reinitialisations": o.reinitialisations,
                })
            strategies[name] = {
                "runs": s.runs,
                "within_fraction": {f"{t:g}": v for t, v in s.within_at.items()},
                "within_fraction_series": [float(v) for v in s.within_series],
                "runs_above_late_error": s.late_runs,
                "min_range_m": s.min_range_m,
                "min_horizontal_m": s.min_horizontal_m,
                "worst_final_error_m": _clean(s.worst_final_error_m),
                "worst_run": {"geometry": s.worst_run[0], "run": s.worst_run[1]},
                "runs_without_final_estimate": s.no_final_estimate,
                "reinitialisations": s.reinitialisations,
                "per_run": runs,
            }
            timing["strategies"][name] = {"decision_us": _clean(s.decision_us),
                                          "loop_us_per_step": _clean(s.loop_us_per_step)}
        return {
            "campaign": self.spec.name,
            "seed": self.seed, "geometries": len(self.geometries), "runs": self.runs,
            "strategies_run": list(self.strategies),
            "duration_s": self.spec.duration, "dt_s": self.spec.dt,
            "checkpoints_s": list(self.spec.checkpoints),
            "report": dataclasses.asdict(rep),
            "spec": dataclasses.asdict(self.spec),
            "time_s": [float(t) for t in self.time_s],
            "geometry_draws": [g.to_json() for g in self.geometries],
            "strategies": strategies,
            "timing": timing,
        }


def plan(spec: CampaignSpec, strategies: Sequence[str], geometries: int, runs: int, seed: int,
         ) -> tuple[tuple[Geometry, ...], list[RunTask]]:
    """The geometries and every task in (strategy, geometry, run) order; checked before any work."""
    geoms = tuple(draw_geometry(spec, seed, g) for g in range(geometries))
    scenarios = [geometry_scenario(spec, g) for g in geoms]
    for scn in scenarios:  # fail in this process, naming the key, before any worker starts
        estimator_config(scn)
        for s in strategies:
            guidance_config(scn, s)
    tasks = [RunTask(strategy=s, geometry=g.index, run=r, seed=world_seed(seed, g.index, r), scenario=scn,
                     time_decisions=(r == 0), hover_s=g.hover)
             for s in strategies for g, scn in zip(geoms, scenarios, strict=True) for r in range(runs)]
    return geoms, tasks


def run_campaign(
    spec: CampaignSpec,
    strategies: Sequence[str] | None = None,
    geometries: int | None = None,
    runs: int | None = None,
    seed: int | None = None,
    executor: cf.Executor | None = None,
    progress: ProgressFn | None = None,
    workers: int | None = None,
) -> CampaignResult:
    """Run the campaign: strategies x geometries x runs closed-loop runs (None: the spec's values).

    executor: any concurrent.futures.Executor whose futures are concurrent.futures.Future objects
    (ProcessPoolExecutor, Dask's client.get_executor(), ...); None runs every task here, in order.
    The result does not depend on it. progress(done, total) after each finished run. `workers` is
    only recorded in the JSON's timing. Raises ConfigError (naming the key) or CampaignError.
    """
    strategies = tuple(spec.strategies if strategies is None else strategies)
    geometries = spec.geometries if geometries is None else geometries
    runs = spec.runs if runs is None else runs
    seed = spec.seed if seed is None else seed
    if geometries < 1 or runs < 1 or not strategies:
        raise ValueError(f"need >= 1 geometry, run and strategy, got {geometries}, {runs}, {strategies}")
    check_spec(spec)
    t0 = time.perf_counter()
    geoms, tasks = plan(spec, strategies, geometries, runs, seed)
    total = len(tasks)
    results: list[RunOutcome | None] = [None] * total
    if executor is None:
        for i, task in enumerate(tasks):
            results[i] = run_task(task)
            if progress is not None:
                progress(i + 1, total)
    else:
        futures = {executor.submit(run_task, task): i for i, task in enumerate(tasks)}
        try:
            for done, fut in enumerate(cf.as_completed(futures), start=1):
                results[futures[fut]] = fut.result()
                if progress is not None:
                    progress(done, total)
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
    outcomes: dict[str, list[RunOutcome]] = {s: [] for s in strategies}
    for out in results:
        assert out is not None
        outcomes[out.strategy].append(out)
    n = round(spec.duration / spec.dt) + 1
    return CampaignResult(spec=spec, strategies=strategies, seed=seed, runs=runs, geometries=geoms,
                          time_s=np.arange(n) * spec.dt, outcomes=outcomes,
                          wall_s=time.perf_counter() - t0, workers=workers)
