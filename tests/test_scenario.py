"""Scenario loader: every file loads; unknown keys and wrong types name the key."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from rangeloc_sim.scenario import ScenarioError, load_scenario, scenario_from_mapping

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted((ROOT / "config/scenarios").glob("*.yaml"))
NAMES = {"paper", "stationary", "fast-target", "manoeuvring", "ring-start", "faults-demo"}


def test_expected_files_exist() -> None:
    assert {f.stem for f in FILES} >= NAMES


@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_every_scenario_loads(path: Path) -> None:
    sc = load_scenario(path)
    assert sc.name == path.stem
    assert sc.duration > 0 and sc.steps >= 100
    assert path.read_text().startswith("# "), "each file starts with a comment header"
    assert isinstance(sc.estimator, dict) and "init" in sc.estimator
    assert 0 < sc.observer.altitude <= 50


def test_paper_values() -> None:
    sc = load_scenario(ROOT / "config/scenarios/paper.yaml")
    assert (sc.duration, sc.dt) == (20.0, 0.1)
    assert sc.observer.position == (20.0, 50.0) and sc.observer.heading == 0.0
    assert (sc.observer.max_speed, sc.observer.max_turn_rate) == (20.0, 1.0)
    assert sc.target.position == (0.0, 0.0)
    assert (sc.target.speed, sc.target.heading, sc.target.motion) == (5.83, 0.54, "constant_velocity")
    assert sc.sensor.sigma == 1.0
    assert sc.estimator["init"] == {"mode": "prior", "position_sigma": 10.0, "velocity_sigma": 2.0}
    assert sc.estimator["q"] > 0


def test_specific_scenarios() -> None:
    load = lambda n: load_scenario(ROOT / f"config/scenarios/{n}.yaml")  # noqa: E731
    assert load("stationary").target.speed == 0.0
    assert load("fast-target").target.speed == 12.0
    m = load("manoeuvring").target
    assert m.motion != "constant_velocity" or m.manoeuvres
    assert load("ring-start").estimator["init"]["mode"] == "ring"
    kinds = {f.kind for f in load("faults-demo").faults}
    assert {"link_drop", "outlier_burst", "pilot_mode"} <= kinds


def test_app_sections_validate_with_the_app() -> None:
    # the app owns estimator:/guidance:; check our files against its schema (the project's own module:
    # imported, never skipped, so that an import error in it fails here too)
    from rangeloc_mav import config
    for f in FILES:
        sc = load_scenario(f)
        config.from_mapping(config.EstimatorConfig, sc.estimator, "estimator", expert=True)  # a study may
        config.from_mapping(config.GuidanceConfig, sc.guidance, "guidance")


BASE = yaml.safe_load((ROOT / "config/scenarios/paper.yaml").read_text())


@pytest.mark.parametrize(
    ("patch", "key"),
    [
        ({"target": {"sped": 5}}, "target.sped"),
        ({"bogus": 1}, "bogus"),
        ({"duration": "long"}, "duration"),
        ({"observer": {"position": [1]}}, "observer.position"),
        ({"observer": {"position": [1, "a"]}}, "observer.position[1]"),
        ({"sensor": {"dropout_probability": 1.5}}, "sensor.dropout_probability"),
        ({"sensor": {"rate": True}}, "sensor.rate"),
        ({"target": {"motion": "teleport"}}, "target.motion"),
        ({"estimator": [1, 2]}, "estimator"),
        ({"guidance": "fast"}, "guidance"),
        ({"faults": [{"time": 1, "kind": "link_drop"}]}, "faults[0].duration"),
        ({"faults": [{"time": 1, "kind": "meteor"}]}, "faults[0].kind"),
        ({"faults": [{"kind": "link_drop", "duration": 1}]}, "faults[0].time"),
        ({"vehicle": {"system_id": 1.5}}, "vehicle.system_id"),
        ({"home": {"latitude": 91}}, "home.latitude"),
        ({"target": {"manoeuvres": [{"time": 1, "headng": 0}]}}, "target.manoeuvres[0].headng"),
    ],
)
def test_errors_name_the_key(patch: dict, key: str) -> None:
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in BASE.items()}
    for k, v in patch.items():
        if isinstance(v, dict) and isinstance(data.get(k), dict):
            data[k] = {**data[k], **v}
        else:
            data[k] = v
    with pytest.raises(ScenarioError) as exc:
        scenario_from_mapping(data)
    assert exc.value.key == key
    assert str(exc.value).startswith(f"{key}: ")


def test_unknown_key_message(tmp_path: Path) -> None:
    p = tmp_path / "s.yaml"
    p.write_text("target: {sped: 5}\n")
    with pytest.raises(ScenarioError, match=r"^target\.sped: unknown key"):
        load_scenario(p)
    p.write_text("target: [\n")
    with pytest.raises(ScenarioError, match="not valid YAML"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.yaml")
    assert isinstance(ScenarioError("a", "b"), ValueError)
    # a review (2026-12-25): tracebacks before, as the service's config loader had
    p.write_bytes(b"\xff\xfe target: {}\n")
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(p)
    p.write_text("target: " + "[" * 3000 + "]" * 3000 + "\n")
    with pytest.raises(ScenarioError, match="nested too deeply"):
        load_scenario(p)
    p.write_text("#" * (2 << 20))
    with pytest.raises(ScenarioError, match="not a scenario file"):
        load_scenario(p)
