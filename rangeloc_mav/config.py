"""Typed, validated configuration, built once from YAML and passed down.

Every section is a frozen dataclass. `from_mapping` builds one from a YAML mapping and
raises ConfigError naming the dotted key on an unknown key, a wrong type or an
impossible value. Nothing else in the package reads YAML.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

import yaml

from rangeloc_mav.link_url import parse_url, with_baud  # pure: the config stays free of I/O modules

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration the user can fix. `key` is the dotted path of the offending key."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}" if key else message)
        self.key = key


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


# The keys where inf is a value with a meaning (YAML .inf); every other number must be finite.
INFINITE_MEANS = {
    "guidance.max_turn_rate": "no turn limit",
    "estimator.max_range": "no upper limit",
    "safety.geofence_radius": "none",
    "estimator.widen_min_track": "always restart, never widen",
    "estimator.max_predict_gap": "never restart for a gap",
}


def _coerce(value: Any, tp: Any, key: str, expert: bool = False) -> Any:
    """Check `value` against the annotation `tp`, converting ints to floats and lists to tuples."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key, expert)
            except ConfigError:
                pass  # try the next; none fits: the error below names them all
        raise ConfigError(key, f"expected {' or '.join(_type_name(a) for a in args)}, got {value!r}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(key, f"must be one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a mapping, got {value!r}")
        return from_mapping(tp, value, key, expert)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(key, f"expected {len(args)} items, got {len(value)}")
            pairs = enumerate(zip(value, args, strict=True))
            return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in pairs)
        item = args[0] if args else Any
        items = [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a mapping, got {value!r}")
        return dict(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:
            raise ConfigError(key, f"number too large: {value}") from None
        if math.isnan(value):
            raise ConfigError(key, "must not be NaN")
        if math.isinf(value) and ".".join(key.split(".")[-2:]) not in INFINITE_MEANS:
            raise ConfigError(key, "must be finite")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(key, f"expected {_type_name(tp)}, got {value!r}")
    return value


def from_mapping(cls: type[T], data: dict[str, Any] | None, prefix: str = "", expert: bool = False) -> T:
    """Build dataclass `cls` from a mapping; unknown keys and wrong types name the key.

    A class's EXPERT fields (estimator constants with a measured reason, docs/estimator.md) are not
    configuration: refused unless `expert` (the scenario files of offline studies)."""
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(prefix, f"expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    experts = getattr(cls, "EXPERT", frozenset())
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for k in data:
        key = f"{prefix}.{k}" if prefix else str(k)
        if k in experts and not expert:
            raise ConfigError(key, "an expert constant of the estimator, not a configuration key "
                                   "(its value and why: docs/estimator.md; a scenario file may set it)")
        if k not in names:
            known = sorted(names - experts) if not expert else sorted(names)
            raise ConfigError(key, f"unknown key (known: {', '.join(known)})")
    kwargs = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name in data:
            key = f"{prefix}.{f.name}" if prefix else f.name
            kwargs[f.name] = _coerce(data[f.name], hints[f.name], key, expert)
    try:
        obj = cls(**kwargs)
    except ConfigError as exc:
        if prefix and not exc.key.startswith(prefix):
            raise ConfigError(f"{prefix}.{exc.key}", str(exc).split(": ", 1)[-1]) from None
        raise
    except TypeError as exc:  # a required key is missing
        raise ConfigError(prefix, str(exc)) from None
    return obj


def require(condition: bool, key: str, message: str) -> None:
    """Raise ConfigError(key, message) unless condition holds (for __post_init__ checks)."""
    if not condition:
        raise ConfigError(key, message)


MAX_CONFIG_BYTES = 1 << 20  # a configuration, scenario or campaign file is a few KiB


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping, turning I/O and syntax errors into ConfigError."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError("", f"cannot read {path}: {exc.strerror}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError("", f"{path} is over {MAX_CONFIG_BYTES // 1024} KiB: not a configuration file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError("", f"{path} is not UTF-8 text (byte {exc.start})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError("", f"{path} is not valid YAML: {exc}") from None
    except RecursionError:
        raise ConfigError("", f"{path} is nested too deeply to be a configuration") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("", f"{path}: the top level must be a mapping")
    return data


def apply_override(data: dict[str, Any], item: str) -> None:
    """Set one `--set KEY.PATH=VALUE` (VALUE is YAML) in a mapping, making sub-mappings on the way.

    ConfigError(KEY, ...) names the item when it has no '=' or no key, or when VALUE is not YAML.
    """
    key, sep, raw = item.partition("=")
    parts = [p for p in key.strip().split(".") if p]
    if not sep or not parts:
        raise ConfigError(key, f"--set {item}: expected SECTION.KEY=VALUE")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        raise ConfigError(key, f"--set {item}: the value is not valid YAML") from None
    node = data
    for p in parts[:-1]:  # e.g. estimator.init.position_sigma
        child = node.get(p)
        node[p] = child = dict(child) if isinstance(child, dict) else {}
        node = child
    node[parts[-1]] = value


# --- the sections shared by the offline simulator and the live service -------------------------


@dataclass(frozen=True)
class InitConfig:
    """How the estimator starts. `prior`: from position +- position_sigma (one EKF, or a bank along the
    first range ring when the prior is wide for its distance: estimation/initiator.py); `ring`: from
    ranges alone."""

    mode: Literal["prior", "ring"] = "ring"  # prior: from position +- position_sigma; ring: ranges alone
    position: tuple[float, float] | None = None  # m, NED; required for prior (the scenario may supply it)
    position_sigma: float = 10.0  # m, 1-sigma per axis, 0.001..1e5
    velocity: tuple[float, float] = (0.0, 0.0)  # m/s
    velocity_sigma: float = 2.0  # m/s, 1-sigma per axis, 0.001..1000
    ring_hypotheses: int = 24  # angles around the first range ring (each x the velocity split)
    ring_prune_weight: float = 1e-4  # hypotheses below this normalised weight are dropped
    ring_collapse_weight: float = 0.99  # weight near the best hypothesis to collapse (and path, sigma rules)
    ring_velocity_sigma: float = 10.0  # m/s, 1-sigma per axis of the unknown velocity at a ring start (split)
    ring_spacing_sigma: float = 0.5  # tangential 1-sigma of a hypothesis, as a fraction of the arc spacing
    ring_min_path_deviation: float = 3.0  # m, RMS off-line distance of the observer path before collapse
    ring_min_turn: float = 1.0  # rad, spread of the observer's course before collapse
    reinit_mode: Literal["ring", "prior"] = "ring"  # how a failed filter restarts (prior needs position)

    # Not configuration (issue 16): the ring bank's constants, each with its measured reason in
    # docs/estimator.md; scenario files of offline studies may still set them.
    EXPERT: ClassVar[frozenset[str]] = frozenset({
        "ring_hypotheses", "ring_prune_weight", "ring_collapse_weight", "ring_velocity_sigma",
        "ring_spacing_sigma", "ring_min_path_deviation", "ring_min_turn", "reinit_mode"})

    def __post_init__(self) -> None:
        require(1e-3 <= self.position_sigma <= 1e5, "position_sigma", "must be in [0.001, 1e5] m")
        require(1e-3 <= self.velocity_sigma <= 1e3, "velocity_sigma", "must be in [0.001, 1000] m/s")
        require(self.ring_hypotheses >= 4, "ring_hypotheses", "must be >= 4")
        require(0 < self.ring_prune_weight < 0.5, "ring_prune_weight", "must be in (0, 0.5)")
        require(0.5 < self.ring_collapse_weight <= 1.0, "ring_collapse_weight", "must be in (0.5, 1]")
        require(self.ring_velocity_sigma > 0, "ring_velocity_sigma", "must be > 0")
        require(self.ring_spacing_sigma > 0, "ring_spacing_sigma", "must be > 0")
        require(self.ring_min_path_deviation >= 0, "ring_min_path_deviation", "must be >= 0")
        require(self.ring_min_turn >= 0, "ring_min_turn", "must be >= 0")


@dataclass(frozen=True)
class EstimatorConfig:
    """The range-only EKF (constant-velocity target, white-noise acceleration)."""

    q: float = 0.05  # m^2/s^3, target acceleration noise at its worst (a q/10 model runs too: model_set.py)
    sigma_r: float = 1.0  # m, range noise prior when the message carries none (learned online), 0.001..1000
    gate_probability: float = 0.9999  # chi-square(1) quantile for the NIS gate
    max_consecutive_rejections: int = 20  # then the filter, not the sensor, is wrong: re-initialise
    converged_radius: float = 3.0  # m, position 1-sigma below which tracking is trustworthy
    max_position_sigma: float = 1.0e4  # m, above this the covariance has exploded
    min_range: float = 0.0  # m, sensor limits (readings outside are not measurements)
    max_range: float = 1.0e4  # m
    max_predict_gap: float = 30.0  # s, a longer gap between ranges re-initialises
    second_order: bool = True  # range curvature terms in the update and gate (matter only while P is wide)
    iterations: int = 1  # Gauss-Newton passes of the range update (1 = EKF, > 1 = iterated EKF), 1..20
    batch_window: float = 5.0  # s after a prior start during which all ranges are re-linearised (0 = off)
    rejection_recovery: Literal["inflate", "restart"] = "inflate"  # first answer to a run of rejections
    inflate_hold: float = 10.0  # s: a second run of rejections this soon after an inflation restarts
    inflate_min_track: float = 5.0  # s a single EKF must track before a run of rejections may inflate it
    inflate_revert: int = 10  # ranges in a row the pre-inflation state accepts to go back to it (0 = never)
    consistency_window: int = 20  # accepted ranges whose mean NIS the consistency monitor watches (0 = off)
    consistency_nis: float = 3.0  # window mean NIS above this: the filter is wrong, restart with reinit_mode
    widen_min_track: float = 10.0  # s converged before the NIS window for the monitor to widen, not restart
    range_geometry: Literal["slant", "horizontal"] = "slant"  # slant: a radio's 3-D range; horizontal: plane
    target_altitude: float = 0.0  # m above the local origin (home) of the target; ranges are slant ranges
    target_altitude_sigma: float = 2.0  # m (<= 1000), 1-sigma of target_altitude (terrain, antenna); in R
    init: InitConfig = field(default_factory=InitConfig)

    # Not configuration (issue 16): what a user knows of the sensor and the target stays (the noise
    # prior, the target's acceleration, the range limits, the geometry and the target's altitude,
    # the start); the filter's mechanisms are constants, each with its measured reason in
    # docs/estimator.md. Scenario files of offline studies may still set them.
    EXPERT: ClassVar[frozenset[str]] = frozenset({
        "gate_probability", "max_consecutive_rejections", "converged_radius", "max_position_sigma",
        "max_predict_gap", "second_order", "iterations", "batch_window", "rejection_recovery",
        "inflate_hold", "inflate_min_track", "inflate_revert", "consistency_window",
        "consistency_nis", "widen_min_track"})

    def __post_init__(self) -> None:
        require(self.q >= 0 and math.isfinite(self.q), "q", "must be >= 0 and finite")
        require(1e-3 <= self.sigma_r <= 1e3, "sigma_r", "must be in [0.001, 1000] m")
        require(0.5 < self.gate_probability < 1.0, "gate_probability", "must be in (0.5, 1)")
        require(self.max_consecutive_rejections >= 1, "max_consecutive_rejections", "must be >= 1")
        require(self.converged_radius > 0, "converged_radius", "must be > 0")
        require(self.max_position_sigma > 0, "max_position_sigma", "must be > 0")
        require(0 <= self.min_range < self.max_range, "max_range", "must be > min_range >= 0")
        require(self.max_predict_gap > 0, "max_predict_gap", "must be > 0")
        require(1 <= self.iterations <= 20, "iterations", "must be in 1..20")
        require(self.rejection_recovery in ("inflate", "restart"), "rejection_recovery",
                "must be inflate or restart")
        require(self.inflate_hold >= 0 and math.isfinite(self.inflate_hold), "inflate_hold", "must be >= 0")
        require(self.inflate_min_track >= 0 and math.isfinite(self.inflate_min_track), "inflate_min_track",
                "must be >= 0")
        require(self.widen_min_track >= 0, "widen_min_track", "must be >= 0 (inf = always restart)")
        require(self.inflate_revert >= 0, "inflate_revert", "must be >= 0")
        require(self.consistency_window >= 0, "consistency_window", "must be >= 0")
        require(self.consistency_nis > 1.0 and math.isfinite(self.consistency_nis), "consistency_nis",
                "must be > 1 (the expected mean NIS) and finite")
        require(0 <= self.batch_window <= 30 and math.isfinite(self.batch_window), "batch_window",
                "must be in [0, 30] s")
        require(math.isfinite(self.target_altitude), "target_altitude", "must be finite")
        require(0 <= self.target_altitude_sigma <= 1e3, "target_altitude_sigma", "must be in [0, 1000] m")


# pso, orbit and straight are the comparison baselines of the evaluation, not for flight
StrategyName = Literal["analytic", "band", "plan", "pso", "orbit", "straight"]


@dataclass(frozen=True)
class GuidanceConfig:
    """Which heading law flies and its limits."""

    strategy: StrategyName = "plan"  # plan: docs/guidance.md; analytic: the paper's law; band: docs/band.md
    speed: float = 8.0  # m/s, commanded ground speed, <= 100 (the law wants V_max, Lemma 2)
    max_turn_rate: float = 0.5  # rad/s
    period: float = 0.1  # s, nominal guidance period (<= 10): target_step = v_target * min(interval, period)
    orbit_radius: float = 30.0  # m, strategy orbit, and the circle plan tracks on inside the band
    standoff_min: float = 15.0  # m, band strategy: inner edge of the range band
    range_max: float = 40.0  # m, band strategy: outer edge of the range band
    band_hysteresis: float = 2.0  # m, band strategy: no chattering at the edges
    band_reach_share: float = 0.8  # band strategy: share of the fastest possible range change it asks for

    def __post_init__(self) -> None:
        require(0 < self.speed <= 100.0, "speed", "must be in (0, 100] m/s")
        require(self.max_turn_rate >= 0, "max_turn_rate", "must be >= 0")
        require(0 < self.period <= 10.0, "period", "must be in (0, 10] s")
        require(self.orbit_radius > 0, "orbit_radius", "must be > 0")
        require(0 < self.standoff_min < self.range_max, "range_max", "must be > standoff_min > 0")
        require(self.band_hysteresis >= 0, "band_hysteresis", "must be >= 0")
        require(2 * self.band_hysteresis < self.range_max - self.standoff_min, "band_hysteresis",
                "must be < (range_max - standoff_min) / 2")
        require(0 < self.band_reach_share < 1, "band_reach_share", "must be in (0, 1)")


# --- the live service (rangeloc-mav run): the sections below belong to AppConfig ----------------

def check_link_url(url: str, key: str) -> None:
    """Raise ConfigError(key) unless url is a link URL the transports open (udpin:/udpout:/tcp:HOST:PORT,
    serial:/dev/ttyX:BAUD or /dev/ttyX[,BAUD])."""
    try:
        parse_url(url)
    except ValueError as exc:
        raise ConfigError(key, str(exc)) from None


def _check_id(value: int | None, key: str, low: int = 1) -> None:
    require(value is None or low <= value <= 255, key, f"must be in {low}..255")


@dataclass(frozen=True)
class LinkConfig:
    """The autopilot link."""

    url: str = "udpin:127.0.0.1:14540"  # mavutil-style: udpin:/udpout:/tcp:HOST:PORT or a serial device
    baud: int = 57600  # serial only, bit/s

    def __post_init__(self) -> None:
        check_link_url(self.url, "url")
        require(self.baud > 0, "baud", "must be > 0")
        check_link_url(with_baud(self.url, self.baud), "baud")


@dataclass(frozen=True)
class RangeLinkConfig:
    """An optional separate link for a ranging radio with its own MAVLink ids."""

    url: str | None = None  # None: ranges arrive on the autopilot link
    baud: int = 57600  # serial only, bit/s

    def __post_init__(self) -> None:
        if self.url is not None:
            check_link_url(self.url, "url")
        require(self.baud > 0, "baud", "must be > 0")
        if self.url is not None:
            check_link_url(with_baud(self.url, self.baud), "baud")


@dataclass(frozen=True)
class RangeSourceConfig:
    """Which DISTANCE_SENSOR stream carries the ranges to the target (not the downward rangefinder)."""

    system_id: int | None = None  # None: the autopilot's system id
    component_id: int = 158  # the ranging radio's component id
    sensor_id: int = 7  # DISTANCE_SENSOR.id
    # Real radios often fill DISTANCE_SENSOR.covariance with something that is not their noise
    # (the recorded radio: 100 or 1 cm^2 for a 1 m sigma).
    use_covariance: bool = True  # range noise from DISTANCE_SENSOR.covariance; false: estimator.sigma_r

    def __post_init__(self) -> None:
        _check_id(self.system_id, "system_id")
        _check_id(self.component_id, "component_id")
        _check_id(self.sensor_id, "sensor_id", low=0)


@dataclass(frozen=True)
class AutopilotConfig:
    """The vehicle: whose heartbeats count (a GCS heartbeat is not the vehicle's)."""

    system_id: int = 1  # the vehicle: only its component-1 heartbeats count
    component_id: int = 1  # MAV_COMP_ID_AUTOPILOT1, the only one (heartbeats, positions, commands)
    flavour: Literal["auto", "px4", "ardupilot"] = "auto"  # auto: from HEARTBEAT.autopilot

    def __post_init__(self) -> None:
        _check_id(self.system_id, "system_id")
        require(self.component_id == 1, "component_id",
                "must be 1 (MAV_COMP_ID_AUTOPILOT1): the service takes the vehicle's heartbeat, position "
                "and command acks from its autopilot component 1 only")


@dataclass(frozen=True)
class IdentityConfig:
    """The service's own MAVLink ids."""

    system_id: int | None = None  # None: the vehicle's system id (autopilot.system_id)
    component_id: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER

    def __post_init__(self) -> None:
        _check_id(self.system_id, "system_id")
        _check_id(self.component_id, "component_id")


@dataclass(frozen=True)
class ServiceGuidanceConfig(GuidanceConfig):
    """GuidanceConfig plus what the live setpoint stream needs."""

    setpoint_rate: float = 10.0  # Hz, 5..100, SET_POSITION_TARGET_LOCAL_NED stream rate (PX4 needs > 2)
    altitude: float = 15.0  # m above home (<= 1000), held with a P controller on vd
    altitude_gain: float = 0.8  # 1/s, vd = gain * altitude error
    max_vertical_speed: float = 2.0  # m/s, |vd| limit of the altitude controller

    def __post_init__(self) -> None:
        super().__post_init__()
        require(5.0 <= self.setpoint_rate <= 100.0, "setpoint_rate", "must be in [5, 100] Hz")
        require(0.0 < self.altitude <= 1000.0, "altitude", "must be in (0, 1000] m")
        require(self.altitude_gain > 0, "altitude_gain", "must be > 0")
        require(self.max_vertical_speed > 0, "max_vertical_speed", "must be > 0")

    def core(self) -> GuidanceConfig:
        """The plain GuidanceConfig the Localiser takes."""
        names = {f.name for f in dataclasses.fields(GuidanceConfig)}
        return GuidanceConfig(**{n: getattr(self, n) for n in names})


@dataclass(frozen=True)
class EngagementConfig:
    """When the service may take the vehicle. Default: only when the pilot/GCS selects the mode."""

    policy: Literal["wait_for_pilot", "auto_engage"] = "wait_for_pilot"  # who selects OFFBOARD/GUIDED
    arm: bool = False  # auto_engage only: arm the vehicle
    takeoff: bool = False  # auto_engage only: take off to takeoff_altitude (needs arm)
    takeoff_altitude: float = 15.0  # m above home (<= 1000)
    resume_after_failsafe: bool = False  # resume commanding by itself after stale data / link loss

    def __post_init__(self) -> None:
        auto = self.policy == "auto_engage"
        require(auto or not self.arm, "arm", "arm: true needs policy: auto_engage")
        require(auto or not self.takeoff, "takeoff", "takeoff: true needs policy: auto_engage")
        require(self.arm or not self.takeoff, "takeoff", "takeoff: true needs arm: true")
        require(0.0 < self.takeoff_altitude <= 1000.0, "takeoff_altitude", "must be in (0, 1000] m")


@dataclass(frozen=True)
class SafetyConfig:
    """Rules that stop commanding."""

    geofence_radius: float = 300.0  # m around home (horizontal); outside it the service holds
    min_standoff: float = 5.0  # m (3-D, <= 1000) from the target, by the estimate and the measured range
    max_data_age: float = 1.0  # s (<= 10), position or range data older than this stops commanding
    link_timeout: float = 3.0  # s (> 1) without an autopilot HEARTBEAT = link lost

    def __post_init__(self) -> None:
        require(self.geofence_radius > 0, "geofence_radius", "must be > 0")
        require(0 <= self.min_standoff <= 1000.0, "min_standoff", "must be in [0, 1000] m")
        require(0 < self.max_data_age <= 10.0, "max_data_age", "must be in (0, 10] s")
        require(self.link_timeout > 1.0, "link_timeout", "must be > 1 s (heartbeats come at 1 Hz)")


@dataclass(frozen=True)
class LoggingConfig:
    """tlog files (one per run, named by UTC start time) and the stderr log level."""

    tlog_dir: str | None = "tlogs"  # directory (created); None: no tlog
    tlog_max_file_bytes: int = 64 * 1024 * 1024  # a file above this is closed and a new one started
    tlog_max_total_bytes: int = 1024 * 1024 * 1024  # oldest tlogs are deleted above this
    tlog_min_free_bytes: int = 256 * 1024 * 1024  # below this free space tlog writing stops
    level: str = "INFO"  # DEBUG, INFO, WARNING or ERROR (any case)

    def __post_init__(self) -> None:
        level = self.level.upper()
        require(level in ("DEBUG", "INFO", "WARNING", "ERROR"), "level",
                f"must be one of DEBUG, INFO, WARNING, ERROR (any case), got {self.level!r}")
        object.__setattr__(self, "level", level)  # frozen: normalise once, here
        require(self.tlog_max_file_bytes >= 4096, "tlog_max_file_bytes", "must be >= 4096")
        require(
            self.tlog_max_total_bytes >= self.tlog_max_file_bytes,
            "tlog_max_total_bytes",
            "must be >= tlog_max_file_bytes",
        )
        require(self.tlog_min_free_bytes >= 0, "tlog_min_free_bytes", "must be >= 0")


@dataclass(frozen=True)
class SigningConfig:
    """MAVLink 2 signing (pymavlink backend only)."""

    key_file: str | None = None  # file holding the 32-byte key (raw, or 64 hex digits); None: unsigned

    def __post_init__(self) -> None:
        require(self.key_file is None or bool(self.key_file), "key_file", "must not be empty")


@dataclass(frozen=True)
class AppConfig:
    """Everything `rangeloc-mav run` needs; built once by load_app_config."""

    link: LinkConfig = field(default_factory=LinkConfig)
    range_link: RangeLinkConfig = field(default_factory=RangeLinkConfig)
    range_source: RangeSourceConfig = field(default_factory=RangeSourceConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    identity: IdentityConfig = field(default_factory=IdentityConfig)
    guidance: ServiceGuidanceConfig = field(default_factory=ServiceGuidanceConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    engagement: EngagementConfig = field(default_factory=EngagementConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    signing: SigningConfig = field(default_factory=SigningConfig)
    # one interface, two link implementations over the same transport
    backend: Literal["pymavlink", "mavsdk"] = "pymavlink"  # our pymavlink codec, or MAVSDK 4.x (mavsdk.md)
    # every service timer (setpoint rate, heartbeat, timeouts) runs on the vehicle's clock
    time_scale: float = 1.0  # SITL only: vehicle / wall clock (the stub's speed-up, 0.1..50); 1 on a vehicle

    def __post_init__(self) -> None:
        require(0.1 <= self.time_scale <= 50.0, "time_scale", "must be in [0.1, 50]")
        require(self.backend != "mavsdk" or self.signing.key_file is None, "signing.key_file",
                "MAVSDK has no MAVLink signing: use backend: pymavlink")
        if self.range_link.url is not None:
            require(self.range_link.url != self.link.url, "range_link.url", "must differ from link.url")

    @property
    def own_system_id(self) -> int:
        return self.autopilot.system_id if self.identity.system_id is None else self.identity.system_id

    @property
    def range_system_id(self) -> int:
        sid = self.range_source.system_id
        return self.autopilot.system_id if sid is None else sid


def load_app_config(path: str | Path) -> AppConfig:
    """Read and validate the service config; ConfigError names the dotted key."""
    return from_mapping(AppConfig, load_yaml(path))
