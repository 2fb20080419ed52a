"""Scenario files: typed, frozen, validated; built once from YAML.

The sections `estimator:` and `guidance:` belong to the app (rangeloc_mav validates them);
here they are only checked to be mappings and kept raw. Every other key is checked: an
unknown key or a wrong type raises ScenarioError naming the dotted key, e.g.
`target.sped: unknown key`.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml

from .world import SensorParams

T = TypeVar("T")


class ScenarioError(ValueError):
    """A scenario the user can fix; `key` is the dotted path of the offending key."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}" if key else message)
        self.key = key


def _check(condition: bool, key: str, message: str) -> None:
    if not condition:
        raise ScenarioError(key, message)


# --- sections ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObserverSpec:
    position: tuple[float, float] = (0.0, 0.0)  # m, north, east
    heading: float = 0.0  # rad, initial course and yaw
    speed: float = 0.0  # m/s, initial speed along `heading`
    altitude: float = 10.0  # m above home (the vehicle holds it)
    max_speed: float = 20.0  # m/s
    max_turn_rate: float = 1.0  # rad/s
    velocity_time_constant: float = 0.0  # s, 0 = ideal response
    yaw_time_constant: float = 0.0  # s
    max_yaw_rate: float = math.inf  # rad/s
    max_vertical_speed: float = 3.0  # m/s

    def __post_init__(self) -> None:
        _check(self.max_speed > 0, "max_speed", "must be > 0")
        _check(self.max_turn_rate > 0, "max_turn_rate", "must be > 0")
        _check(0 <= self.speed <= self.max_speed, "speed", "must be in [0, max_speed]")
        _check(self.velocity_time_constant >= 0, "velocity_time_constant", "must be >= 0")
        _check(self.yaw_time_constant >= 0, "yaw_time_constant", "must be >= 0")
        _check(self.max_yaw_rate > 0, "max_yaw_rate", "must be > 0")
        _check(self.max_vertical_speed > 0, "max_vertical_speed", "must be > 0")


@dataclass(frozen=True)
class ManoeuvreSpec:
    time: float  # s
    heading: float | None = None  # rad
    speed: float | None = None  # m/s
    turn_rate: float | None = None  # rad/s (constant_turn)

    def __post_init__(self) -> None:
        _check(self.time >= 0, "time", "must be >= 0")
        _check(self.speed is None or self.speed >= 0, "speed", "must be >= 0")


@dataclass(frozen=True)
class TargetSpec:
    position: tuple[float, float] = (0.0, 0.0)  # m, north, east
    speed: float = 0.0  # m/s
    heading: float = 0.0  # rad
    motion: Literal["constant_velocity", "constant_turn", "random_acceleration"] = "constant_velocity"
    turn_rate: float = 0.0  # rad/s, constant_turn
    acceleration_sigma: float = 0.0  # m/s^2 per axis, random_acceleration
    altitude: float = 0.0  # m above home
    manoeuvres: tuple[ManoeuvreSpec, ...] = ()

    def __post_init__(self) -> None:
        _check(self.speed >= 0, "speed", "must be >= 0")
        _check(self.acceleration_sigma >= 0, "acceleration_sigma", "must be >= 0")


@dataclass(frozen=True)
class SensorSpec:
    sigma: float = 1.0  # m
    rate: float = 10.0  # Hz, the stub's DISTANCE_SENSOR rate
    bias: float = 0.0  # m
    dropout_probability: float = 0.0
    outlier_probability: float = 0.0
    outlier_size: float = 0.0  # m, added to an outlier
    min_range: float = 0.2  # m
    max_range: float = 650.0  # m (DISTANCE_SENSOR carries cm in a uint16)
    geometry: Literal["horizontal", "slant"] = "slant"  # slant: 3-D distance (a radio); horizontal: paper
    # cm^2 the stub puts in DISTANCE_SENSOR's covariance; None: the true sigma^2 when it fits a uint8
    # (< 255), else 255 = unknown. Real drivers put anything there (../fixtures: 100 and 1 at 1 m)
    reported_covariance: int | None = None

    def __post_init__(self) -> None:
        _check(self.sigma >= 0, "sigma", "must be >= 0")
        _check(self.reported_covariance is None or 0 <= self.reported_covariance <= 255,
               "reported_covariance", "must be in 0..255")
        _check(self.rate > 0, "rate", "must be > 0")
        for name in ("dropout_probability", "outlier_probability"):
            _check(0 <= getattr(self, name) <= 1, name, "must be in [0, 1]")
        _check(0 <= self.min_range < self.max_range, "max_range", "must be > min_range >= 0")


@dataclass(frozen=True)
class HomeSpec:
    latitude: float = 47.397742  # deg (PX4's default SITL home, Zurich)
    longitude: float = 8.545594  # deg
    altitude: float = 488.0  # m AMSL

    def __post_init__(self) -> None:
        _check(-90 <= self.latitude <= 90, "latitude", "must be in [-90, 90]")
        _check(-180 <= self.longitude <= 180, "longitude", "must be in [-180, 180]")


@dataclass(frozen=True)
class VehicleSpec:
    """Settings of the SITL stub's autopilot."""

    takeoff_altitude: float = 10.0  # m
    com_of_loss_t: float = 1.0  # s, PX4 offboard loss timeout
    guid_timeout: float = 3.0  # s, ArduPilot guided velocity timeout
    system_id: int = 1
    range_component: int = 158  # the ranging radio's component id
    range_sensor_id: int = 7
    start_in_air: bool = False  # True: start armed and hovering at the observer altitude
    # s of vehicle time before the autopilot's EKF has a position: until then no LOCAL_POSITION_NED,
    # GLOBAL_POSITION_INT or HOME_POSITION, and arming is refused (real ArduPilot SITL: about 40 s
    # from boot; PX4: a few s). The ranging radio ranges from the start.
    position_after: float = 0.0

    def __post_init__(self) -> None:
        _check(self.takeoff_altitude > 0, "takeoff_altitude", "must be > 0")
        _check(self.com_of_loss_t > 0, "com_of_loss_t", "must be > 0")
        _check(self.guid_timeout > 0, "guid_timeout", "must be > 0")
        _check(1 <= self.system_id <= 255, "system_id", "must be in 1..255")
        _check(1 <= self.range_component <= 255, "range_component", "must be in 1..255")
        _check(0 <= self.range_sensor_id <= 255, "range_sensor_id", "must be in 0..255")
        _check(self.position_after >= 0, "position_after", "must be >= 0")


FaultKind = Literal["link_drop", "range_dropout", "outlier_burst", "pilot_mode", "target_manoeuvre"]


@dataclass(frozen=True)
class FaultSpec:
    time: float  # s, vehicle time
    kind: FaultKind
    duration: float = 0.0  # s (link_drop, range_dropout, outlier_burst)
    size: float = 0.0  # m (outlier_burst)
    mode: str | None = None  # pilot_mode: a mode name of the flavour, e.g. POSCTL, LOITER
    heading: float | None = None  # target_manoeuvre
    speed: float | None = None

    def __post_init__(self) -> None:
        _check(self.time >= 0, "time", "must be >= 0")
        _check(self.duration >= 0, "duration", "must be >= 0")
        if self.kind in ("link_drop", "range_dropout", "outlier_burst"):
            _check(self.duration > 0, "duration", f"{self.kind} needs a duration > 0")
        if self.kind == "pilot_mode":
            _check(bool(self.mode), "mode", "pilot_mode needs a mode name")
        if self.kind == "target_manoeuvre":
            _check(self.heading is not None or self.speed is not None, "heading",
                   "target_manoeuvre needs a heading or a speed")

    def active(self, t: float) -> bool:
        return self.time <= t < self.time + self.duration


@dataclass(frozen=True)
class Scenario:
    duration: float = 20.0  # s
    dt: float = 0.1  # s
    observer: ObserverSpec = field(default_factory=ObserverSpec)
    target: TargetSpec = field(default_factory=TargetSpec)
    sensor: SensorSpec = field(default_factory=SensorSpec)
    home: HomeSpec = field(default_factory=HomeSpec)
    vehicle: VehicleSpec = field(default_factory=VehicleSpec)
    faults: tuple[FaultSpec, ...] = ()
    estimator: dict[str, Any] = field(default_factory=dict)  # raw: rangeloc_mav validates it
    guidance: dict[str, Any] = field(default_factory=dict)  # raw: rangeloc_mav validates it
    name: str = ""
    description: str = ""

    def __post_init__(self) -> None:
        _check(self.duration > 0, "duration", "must be > 0")
        _check(0 < self.dt <= self.duration, "dt", "must be in (0, duration]")

    @property
    def steps(self) -> int:
        return round(self.duration / self.dt)

    def sensor_params(self) -> SensorParams:
        fields = dataclasses.asdict(self.sensor)
        del fields["reported_covariance"]  # what the radio says about itself, not how it measures
        return SensorParams(**fields)


# --- the validator ----------------------------------------------------------------------------


def _join(prefix: str, key: object) -> str:
    return f"{prefix}.{key}" if prefix else str(key)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check `value` against annotation `tp`; ints become floats, lists tuples."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _coerce(value, inner[0], key)
        for a in inner:
            try:
                return _coerce(value, a, key)
            except ScenarioError:
                pass
        raise ScenarioError(key, f"wrong type: {value!r}")
    if origin is Literal:
        _check(value in args, key, f"must be one of {', '.join(map(str, args))}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, key)  # type: ignore[arg-type]
    if origin is tuple:
        _check(isinstance(value, (list, tuple)), key, f"expected a list, got {value!r}")
        if args and args[-1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        _check(len(value) == len(args), key, f"expected {len(args)} items, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if origin is dict:
        _check(isinstance(value, dict), key, f"expected a mapping, got {value!r}")
        return dict(value)
    if tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        _check(ok, key, f"expected a number, got {value!r}")
        _check(not math.isnan(value), key, "must not be NaN")
        return float(value)
    if tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
        _check(ok, key, f"expected an integer, got {value!r}")
        return value
    if tp is bool:
        _check(isinstance(value, bool), key, f"expected true or false, got {value!r}")
        return value
    if tp is str:
        _check(isinstance(value, str), key, f"expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported annotation {tp!r} at {key}")  # a bug here, not in the file


def _build(cls: type[T], data: Any, prefix: str) -> T:
    if data is None:
        data = {}
    _check(isinstance(data, dict), prefix, f"expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for k in data:
        _check(k in fields, _join(prefix, k), f"unknown key (known: {', '.join(sorted(fields))})")
    kwargs = {k: _coerce(v, hints[k], _join(prefix, k)) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ScenarioError as exc:  # a __post_init__ check: prefix the section
        raise ScenarioError(_join(prefix, exc.key), str(exc).split(": ", 1)[-1]) from None
    except TypeError as exc:  # a required key is missing
        missing = [n for n, f in fields.items()
                   if n not in kwargs and f.default is dataclasses.MISSING
                   and f.default_factory is dataclasses.MISSING]
        raise ScenarioError(_join(prefix, missing[0]) if missing else prefix, "required key missing") from exc


def scenario_from_mapping(data: dict[str, Any], name: str = "") -> Scenario:
    """Build a Scenario from a parsed YAML mapping (raises ScenarioError)."""
    _check(isinstance(data, dict), "", "the top level must be a mapping")
    if name and "name" not in data:
        data = {**data, "name": name}
    return _build(Scenario, data, "")


MAX_SCENARIO_BYTES = 1 << 20  # a scenario is a few KiB (as rangeloc_mav's config files; sim stays apart)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file; errors name the file and the dotted key."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            raw = f.read(MAX_SCENARIO_BYTES + 1)
    except OSError as exc:
        raise ScenarioError("", f"cannot read scenario {p}: {exc.strerror}") from None
    if len(raw) > MAX_SCENARIO_BYTES:
        raise ScenarioError("", f"{p} is over {MAX_SCENARIO_BYTES // 1024} KiB: not a scenario file")
    try:
        data = yaml.safe_load(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ScenarioError("", f"{p} is not UTF-8 text (byte {exc.start})") from None
    except yaml.YAMLError as exc:
        raise ScenarioError("", f"{p} is not valid YAML: {exc}") from None
    except RecursionError:
        raise ScenarioError("", f"{p} is nested too deeply to be a scenario") from None
    return scenario_from_mapping({} if data is None else data, name=p.stem)
