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
from typing import Any, Literal, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration the user can fix. `key` is the dotted path of the offending key."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}" if key else message)
        self.key = key


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check `value` against the annotation `tp`, converting ints to floats and lists to tuples."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(key, f"expected {' or '.join(_type_name(a) for a in args)}, got {value!r}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(key, f"must be one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a mapping, got {value!r}")
        return from_mapping(tp, value, key)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(key, f"expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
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
        value = float(value)
        if math.isnan(value):
            raise ConfigError(key, "must not be NaN")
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


def from_mapping(cls: type[T], data: dict[str, Any] | None, prefix: str = "") -> T:
    """Build dataclass `cls` from a mapping; unknown keys and wrong types name the key."""
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(prefix, f"expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for k in data:
        if k not in names:
            key = f"{prefix}.{k}" if prefix else str(k)
            raise ConfigError(key, f"unknown key (known: {', '.join(sorted(names))})")
    kwargs = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name in data:
            key = f"{prefix}.{f.name}" if prefix else f.name
            kwargs[f.name] = _coerce(data[f.name], hints[f.name], key)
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


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping, turning I/O and syntax errors into ConfigError."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError("", f"cannot read {path}: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError("", f"{path} is not valid YAML: {exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("", f"{path}: the top level must be a mapping")
    return data


# --- the sections shared by the offline simulator and the live service -------------------------


@dataclass(frozen=True)
class InitConfig:
    """How the estimator starts. `prior`: from position +- position_sigma; `ring`: from ranges alone."""

    mode: Literal["prior", "ring"] = "ring"
    position: tuple[float, float] | None = None  # m, NED; required for prior (the scenario may supply it)
    position_sigma: float = 10.0  # m, 1-sigma per axis
    velocity: tuple[float, float] = (0.0, 0.0)  # m/s
    velocity_sigma: float = 2.0  # m/s, 1-sigma per axis
    ring_hypotheses: int = 24  # EKFs spread around the first range ring
    ring_prune_weight: float = 1e-4  # hypotheses below this normalised weight are dropped
    ring_collapse_weight: float = 0.99  # one hypothesis above this weight becomes the filter

    def __post_init__(self) -> None:
        require(self.position_sigma > 0, "position_sigma", "must be > 0")
        require(self.velocity_sigma > 0, "velocity_sigma", "must be > 0")
        require(self.ring_hypotheses >= 4, "ring_hypotheses", "must be >= 4")
        require(0 < self.ring_prune_weight < 0.5, "ring_prune_weight", "must be in (0, 0.5)")
        require(0.5 < self.ring_collapse_weight <= 1.0, "ring_collapse_weight", "must be in (0.5, 1]")


@dataclass(frozen=True)
class EstimatorConfig:
    """The range-only EKF (constant-velocity target, white-noise acceleration)."""

    q: float = 0.05  # m^2/s^3, white-noise acceleration spectral density
    sigma_r: float = 1.0  # m, range noise when the message carries none
    gate_probability: float = 0.9999  # chi-square(1) quantile for the NIS gate
    max_consecutive_rejections: int = 20  # then the filter, not the sensor, is wrong: re-initialise
    converged_radius: float = 3.0  # m, position 1-sigma below which tracking is trustworthy
    max_position_sigma: float = 1.0e4  # m, above this the covariance has exploded
    min_range: float = 0.0  # m, sensor limits (readings outside are not measurements)
    max_range: float = 1.0e4  # m
    max_predict_gap: float = 30.0  # s, a longer gap between ranges re-initialises
    init: InitConfig = field(default_factory=InitConfig)

    def __post_init__(self) -> None:
        require(self.q >= 0 and math.isfinite(self.q), "q", "must be >= 0 and finite")
        require(self.sigma_r > 0, "sigma_r", "must be > 0")
        require(0.5 < self.gate_probability < 1.0, "gate_probability", "must be in (0.5, 1)")
        require(self.max_consecutive_rejections >= 1, "max_consecutive_rejections", "must be >= 1")
        require(self.converged_radius > 0, "converged_radius", "must be > 0")
        require(self.max_position_sigma > 0, "max_position_sigma", "must be > 0")
        require(0 <= self.min_range < self.max_range, "max_range", "must be > min_range >= 0")
        require(self.max_predict_gap > 0, "max_predict_gap", "must be > 0")


@dataclass(frozen=True)
class GuidanceConfig:
    """Which heading law flies and its limits."""

    strategy: Literal["analytic", "band", "pso", "orbit", "straight"] = "analytic"
    speed: float = 8.0  # m/s, commanded ground speed (the law wants V_max, Lemma 2)
    max_turn_rate: float = 0.5  # rad/s
    period: float = 0.1  # s, nominal guidance period: target_step = v_target * period
    orbit_radius: float = 30.0  # m, for strategy orbit
    standoff_min: float = 15.0  # m, band strategy: inner edge of the range band
    range_max: float = 40.0  # m, band strategy: outer edge of the range band
    band_hysteresis: float = 2.0  # m, band strategy: no chattering at the edges

    def __post_init__(self) -> None:
        require(self.speed > 0 and math.isfinite(self.speed), "speed", "must be > 0")
        require(self.max_turn_rate >= 0, "max_turn_rate", "must be >= 0")
        require(self.period > 0, "period", "must be > 0")
        require(self.orbit_radius > 0, "orbit_radius", "must be > 0")
        require(0 < self.standoff_min < self.range_max, "range_max", "must be > standoff_min > 0")
        require(self.band_hysteresis >= 0, "band_hysteresis", "must be >= 0")
