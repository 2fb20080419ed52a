"""AppConfig: defaults, the example file, errors that name the dotted key, the generated reference."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from rangeloc_mav.config import AppConfig, ConfigError, EstimatorConfig, from_mapping, load_app_config
from rangeloc_mav.service import config_docs

REPO = Path(__file__).resolve().parents[1]


def test_defaults() -> None:
    c = AppConfig()
    assert c.link.url == "udpin:127.0.0.1:14540"
    assert (c.range_source.component_id, c.range_source.sensor_id) == (158, 7)
    assert (c.own_system_id, c.identity.component_id) == (1, 191)
    assert c.engagement.policy == "wait_for_pilot" and not c.engagement.arm and not c.engagement.takeoff
    assert c.guidance.setpoint_rate >= 5 and c.backend == "pymavlink"
    assert c.guidance.core().speed == c.guidance.speed


def test_example_config_loads() -> None:
    c = load_app_config(REPO / "config" / "rangeloc-mav.yaml")
    assert c.link.url == "udpin:127.0.0.1:14540"  # what `rangeloc-mav sitl` sends to by default
    assert c.estimator.init.mode == "ring"


def test_own_and_range_ids_follow_the_vehicle() -> None:
    c = from_mapping(AppConfig, {"autopilot": {"system_id": 7}})
    assert c.own_system_id == 7 and c.range_system_id == 7
    c = from_mapping(AppConfig, {"autopilot": {"system_id": 7}, "identity": {"system_id": 9},
                                 "range_source": {"system_id": 3}})
    assert c.own_system_id == 9 and c.range_system_id == 3


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"bogus": 1}, "bogus"),
        ({"safety": {"geofence": 1}}, "safety.geofence"),
        ({"safety": {"max_data_age": "1"}}, "safety.max_data_age"),
        ({"safety": {"max_data_age": 0}}, "safety.max_data_age"),
        ({"safety": {"link_timeout": 0.5}}, "safety.link_timeout"),
        ({"guidance": {"setpoint_rate": 4.9}}, "guidance.setpoint_rate"),
        ({"guidance": {"speed": -1}}, "guidance.speed"),
        ({"guidance": {"altitude": 0}}, "guidance.altitude"),
        ({"link": {"url": "udpin:localhost"}}, "link.url"),
        ({"link": {"baud": 0}}, "link.baud"),
        ({"range_link": {"url": "udpin:127.0.0.1:14540"}}, "range_link.url"),
        ({"range_source": {"component_id": 300}}, "range_source.component_id"),
        ({"autopilot": {"flavour": "inav"}}, "autopilot.flavour"),
        ({"identity": {"component_id": 0}}, "identity.component_id"),
        ({"engagement": {"arm": True}}, "engagement.arm"),
        ({"engagement": {"policy": "auto_engage", "takeoff": True}}, "engagement.takeoff"),
        ({"estimator": {"init": {"mode": "guess"}}}, "estimator.init.mode"),
        ({"logging": {"level": "LOUD"}}, "logging.level"),
        ({"logging": {"tlog_max_total_bytes": 10}}, "logging.tlog_max_total_bytes"),
        ({"signing": {"key_file": ""}}, "signing.key_file"),
        ({"backend": "serialport"}, "backend"),
        ({"time_scale": 0}, "time_scale"),
        ({"guidance": [1]}, "guidance"),
        # found by fuzzing the service (2026-12-25): each was accepted and broke a flight later
        ({"guidance": {"speed": 10**400}}, "guidance.speed"),  # OverflowError before
        ({"guidance": {"speed": 1e300}}, "guidance.speed"),
        ({"guidance": {"period": math.inf}}, "guidance.period"),  # every command NaN
        ({"estimator": {"sigma_r": math.inf}}, "estimator.sigma_r"),  # never tracked
        ({"estimator": {"target_altitude_sigma": 1e160}}, "estimator.target_altitude_sigma"),
        ({"estimator": {"init": {"position_sigma": 1e-300}}}, "estimator.init.position_sigma"),
        ({"estimator": {"init": {"velocity": [math.inf, 0.0]}}}, "estimator.init.velocity[0]"),
        ({"safety": {"min_standoff": 1e300}}, "safety.min_standoff"),
        ({"guidance": {"orbit_radius": math.inf}}, "guidance.orbit_radius"),
        ({"link": {"url": "/dev/ttyS0", "baud": 12345}}, "link.baud"),  # failed at start before
        ({"link": {"url": "serial:/dev/ttyS0", "baud": 12345}}, "link.baud"),  # was ignored there
        ({"range_link": {"url": "/dev/ttyS1", "baud": 10**30}}, "range_link.baud"),
        ({"link": {"url": "udpin:127.0.0.1\0:14590"}}, "link.url"),
        ({"link": {"url": "udpout:" + "a" * 64 + ".example:14590"}}, "link.url"),
        ({"autopilot": {"component_id": 2}}, "autopilot.component_id"),  # waited for the vehicle forever
    ],
)
def test_errors_name_the_dotted_key(data: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError) as exc:
        from_mapping(AppConfig, data)
    assert exc.value.key == key
    assert str(exc.value).startswith(key + ":")


def test_infinity_only_where_it_means_something() -> None:
    """inf is a value for the keys that document one (no turn limit, no geofence, ...), no other."""
    c = from_mapping(AppConfig, {"guidance": {"max_turn_rate": math.inf},
                                 "safety": {"geofence_radius": math.inf},
                                 "estimator": {"max_range": math.inf}})
    assert math.isinf(c.guidance.max_turn_rate) and math.isinf(c.safety.geofence_radius)
    with pytest.raises(ConfigError, match="must be finite"):
        from_mapping(AppConfig, {"guidance": {"altitude_gain": math.inf}})


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_app_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("link: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_app_config(bad)
    # found by fuzzing (2026-12-25): tracebacks before
    latin = tmp_path / "latin.yaml"
    latin.write_bytes(b"\xff\xfe guidance: {}\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_app_config(latin)
    deep = tmp_path / "deep.yaml"
    deep.write_text("guidance: " + "[" * 2000 + "]" * 2000 + "\n")
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_app_config(deep)
    huge = tmp_path / "huge.yaml"
    huge.write_text("#" * (2 << 20))
    with pytest.raises(ConfigError, match="not a configuration file"):
        load_app_config(huge)


def _leaf_keys(cls: type, prefix: str = "") -> list[str]:
    out = []
    for f in dataclasses.fields(cls):
        if f.name in getattr(cls, "EXPERT", frozenset()):  # constants, not configuration
            continue
        value = getattr(cls(), f.name)
        if dataclasses.is_dataclass(value):
            out += _leaf_keys(type(value), f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


def test_configuration_reference_lists_every_key_and_is_current() -> None:
    doc = (REPO / "docs" / "configuration.md").read_text()
    estimator = [k for k in _leaf_keys(AppConfig) if k.startswith("estimator.")]
    assert len(estimator) <= 12, estimator  # issue 16: what a user knows of the sensor and target
    for key in _leaf_keys(AppConfig):
        assert f"| `{key}` |" in doc, f"{key} missing from docs/configuration.md"
    assert doc == config_docs.render(), (
        "docs/configuration.md is stale: python -m rangeloc_mav.service.config_docs --write")
    blank = [key for key, _type, _default, meaning in config_docs.rows() if not meaning.strip()]
    assert blank == [], f"no trailing comment (the meaning column) in config.py for {blank}"


def test_an_expert_constant_in_the_service_config_is_refused_by_name() -> None:
    """The estimator's expert constants are not configuration: the service names the key and the
    page that explains it; a scenario (an offline study) may still set one."""
    for key, value in (("gate_probability", 0.99), ("init", {"ring_hypotheses": 8})):
        with pytest.raises(ConfigError) as err:
            from_mapping(AppConfig, {"estimator": {key: value}})
        assert "expert constant" in str(err.value) and "docs/estimator.md" in str(err.value)
        assert err.value.key.startswith("estimator.")
    study = from_mapping(EstimatorConfig, {"gate_probability": 0.99, "init": {"ring_hypotheses": 8}},
                         "estimator", expert=True)
    assert study.gate_probability == 0.99 and study.init.ring_hypotheses == 8
