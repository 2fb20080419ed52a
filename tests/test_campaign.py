"""`rangeloc-mav campaign`: the spec's validation, the drawn geometries, workers-independent results,
the command end to end (JSON and the figure)."""

from __future__ import annotations

import dataclasses
import json
import math
from concurrent.futures import Executor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from rangeloc_mav.cli import main
from rangeloc_mav.config import ConfigError
from rangeloc_mav.evaluation.campaign import (
    campaign_from_mapping,
    draw_geometry,
    geometry_scenario,
    load_campaign_spec,
    run_campaign,
    world_seed,
)
from rangeloc_mav.evaluation.closed_loop import estimator_config, guidance_config, run_closed_loop
from rangeloc_mav.resources import config_file

EXAMPLE = config_file("campaigns", "multicopter.yaml")
# small and short: 2 geometries x 2 runs x 2 strategies of 10 s
TINY: dict[str, Any] = {"duration": 10, "geometries": 2, "runs": 2, "strategies": ["analytic", "band"],
                        "report": {"checkpoints": [5, 10, 30]}}


def _write(tmp_path: Path, data: dict[str, Any], name: str = "tiny.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_the_example_spec_is_packaged_and_valid() -> None:
    spec = load_campaign_spec(EXAMPLE)
    assert spec.name == "multicopter" and spec.start == "ring" and spec.sensor.geometry == "slant"
    v, t = spec.vehicle, spec.target
    assert (v.speed, v.max_turn_rate, v.altitude) == ((6.0, 12.0), (0.4, 0.8), (10.0, 30.0))
    assert t.distance == (30.0, 120.0) and t.speed[1] == 3.0 and spec.duration == 60.0
    assert spec.checkpoints == (10.0, 20.0, 30.0, 60.0)


@pytest.mark.parametrize(("data", "key"), [
    ({"vehicle": {"sped": [6, 12]}}, "vehicle.sped"),
    ({"vehicle": {"speed": "fast"}}, "vehicle.speed"),
    ({"vehicle": {"speed": [12, 6]}}, "vehicle.speed"),
    ({"vehicle": {"max_turn_rate": [0, 0.5]}}, "vehicle.max_turn_rate"),
    ({"target": {"distance": [30, 120, 200]}}, "target.distance"),
    ({"target": {"parked_probability": 1.5}}, "target.parked_probability"),
    ({"sensor": {"geometry": "conical"}}, "sensor.geometry"),
    ({"sensor": {"sigma": 0}}, "sensor.sigma"),
    ({"report": {"checkpoints": [10, -1]}}, "report.checkpoints[1]"),
    ({"start": "guess"}, "start"),
    ({"duration": "long"}, "duration"),
    ({"geometries": 2.5}, "geometries"),
    ({"strategies": ["analytic", "zigzag"]}, "strategies[1]"),
    ({"colour": "red"}, "colour"),
    ({"estimator": {"qq": 1}}, "estimator.qq"),
    ({"estimator": {"init": {"mode": "prior"}}}, "estimator.init.mode"),
    ({"estimator": {"init": 3}}, "estimator.init"),
    ({"guidance": {"speed": 8}}, "guidance.speed"),
    ({"guidance": {"period": -1}}, "guidance.period"),
    # both ends of a drawn range make a valid configuration (a review: only the low end was checked,
    # so a draw above 100 m/s failed later naming guidance.speed, a key the file does not have)
    ({"vehicle": {"speed": [20, 150]}}, "vehicle.speed[1]"),
    ({"sensor": {"sigma": [0.5, 2000]}}, "sensor.sigma[1]"),
])  # fmt: skip
def test_spec_errors_name_the_dotted_key(data: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as err:
        campaign_from_mapping(data)
    assert err.value.key == key
    assert str(err.value).startswith(f"{key}: ")


def test_a_bad_spec_exits_2_with_one_line_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    path = _write(tmp_path, {"target": {"speed": [3, "x"]}})
    assert main(["campaign", "--spec", str(path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "target.speed" in err and str(path) in err
    assert main(["campaign", "--spec", str(tmp_path / "missing.yaml"), "--quiet"]) == 2
    assert main(["campaign", "--spec", str(EXAMPLE), "--strategies", "analytic,zigzag", "--quiet"]) == 2
    assert main(["campaign", "--spec", str(EXAMPLE), "--workers", "0", "--quiet"]) == 2
    errs = capsys.readouterr().err.strip().splitlines()
    assert len(errs) == 3 and "cannot read" in errs[0] and "zigzag" in errs[1] and "--workers" in errs[2]


def test_drawn_geometries_respect_the_spec_ranges() -> None:
    spec = campaign_from_mapping({
        "vehicle": {"speed": [7, 9], "max_turn_rate": [0.5, 0.6], "altitude": [12, 14], "heading": [0, 1]},
        "target": {"distance": [40, 50], "bearing": [1, 2], "parked_probability": 0.3, "speed": [1, 2],
                   "heading": [-1, 0]},
        "sensor": {"sigma": [0.7, 0.9], "geometry": "slant"},
    })
    geoms = [draw_geometry(spec, 5, g) for g in range(300)]
    assert geoms[7] == draw_geometry(spec, 5, 7)  # deterministic: SeedSequence([seed, g])
    assert geoms[7] != draw_geometry(spec, 6, 7)
    for g in geoms:
        assert 7 <= g.speed <= 9 and 0.5 <= g.max_turn_rate <= 0.6 and 12 <= g.altitude <= 14
        assert 0 <= g.heading <= 1 and 40 <= g.target_distance <= 50 and 1 <= g.target_bearing <= 2
        assert -1 <= g.target_heading <= 0 and 0.7 <= g.sigma <= 0.9
        assert g.target_speed == 0.0 if g.target_parked else 1 <= g.target_speed <= 2
        scn = geometry_scenario(spec, g)
        ob, tg = scn.observer, scn.target
        assert ob.position == (0.0, 0.0) and ob.speed == ob.max_speed == g.speed
        assert ob.max_turn_rate == g.max_turn_rate and ob.altitude == g.altitude and ob.heading == g.heading
        assert math.hypot(*tg.position) == pytest.approx(g.target_distance, rel=1e-12)
        assert math.atan2(tg.position[1], tg.position[0]) == pytest.approx(g.target_bearing, rel=1e-12)
        assert scn.sensor.sigma == g.sigma and scn.sensor.geometry == "slant"
    parked = np.mean([g.target_parked for g in geoms])
    assert 0.2 < parked < 0.4
    # the configs each run gets: guidance speed = max speed, its turn rate = the vehicle's, ring start
    scn = geometry_scenario(spec, geoms[0])
    gcfg, ecfg = guidance_config(scn, "band"), estimator_config(scn)
    assert (gcfg.speed, gcfg.max_turn_rate, gcfg.strategy) == (geoms[0].speed, geoms[0].max_turn_rate, "band")
    assert ecfg.init.mode == "ring" and ecfg.sigma_r == geoms[0].sigma and ecfg.range_geometry == "slant"
    # run seeds: one per (geometry, run), shared by the strategies, and not the geometry's own stream
    seeds = {world_seed(5, g, r) for g in range(20) for r in range(5)}
    assert len(seeds) == 100


def test_fixed_values_and_the_whole_circle_by_default() -> None:
    spec = campaign_from_mapping({"vehicle": {"speed": 8, "altitude": 20},
                                  "target": {"parked_probability": 0}})
    geoms = [draw_geometry(spec, 0, g) for g in range(200)]
    assert {g.speed for g in geoms} == {8.0} and {g.altitude for g in geoms} == {20.0}
    bearings = np.array([g.target_bearing for g in geoms])
    assert bearings.min() < -2.5 and bearings.max() > 2.5  # any direction
    assert all(0 <= g.target_speed <= 3 and not g.target_parked for g in geoms)


def test_a_hover_is_drawn_last_and_holds_the_vehicle_still() -> None:
    """`vehicle.hover`: drawn after every other value (a spec without it keeps its geometries), the
    vehicle starts at rest and stays where it started for that long while the estimator runs,
    then flies guidance at its speed."""
    base = {"vehicle": {"speed": 8, "max_turn_rate": 0.6}, "duration": 8.0}
    plain, held = campaign_from_mapping(base), campaign_from_mapping(
        {**base, "vehicle": {**base["vehicle"], "hover": [2, 3]}})
    for g in range(20):
        a, b = draw_geometry(plain, 4, g), draw_geometry(held, 4, g)
        assert a.hover == 0.0 and 2.0 <= b.hover <= 3.0
        assert dataclasses.replace(b, hover=0.0) == a
    # and the draws of before the key existed (7c67c7f), to the bit
    for g, (alt, heading, dist, bearing, speed) in {
        0: (29.524874114154084, -2.6336849359581276, 84.66202487955266, -0.7760576782802868,
            0.5235834484320854),
        7: (14.09862105427271, -2.5207715538256394, 30.7113419658975, 0.7527275633558492,
            1.4385367230383863),
    }.items():
        b = draw_geometry(held, 4, g)
        assert (b.altitude, b.heading, b.target_distance, b.target_bearing, b.target_speed) == (
            alt, heading, dist, bearing, speed)
    geom = draw_geometry(held, 4, 0)
    scn = geometry_scenario(held, geom)
    assert scn.observer.speed == 0.0 and scn.observer.max_speed == 8.0
    rec = run_closed_loop(scn, "plan", world_seed(4, 0, 0), hover_s=geom.hover)
    still = rec.time_s <= geom.hover - 0.1 + 1e-9
    assert np.all(rec.observer[still] == 0.0) and not rec.commanded[still].any()
    assert np.isfinite(rec.estimate[still, 0]).all()  # the estimator ran on the hover's ranges
    flying = rec.time_s > geom.hover + 0.5
    assert rec.commanded[flying].all()
    assert np.allclose(np.hypot(*rec.observer_velocity[flying].T), 8.0, rtol=1e-6)


def test_results_do_not_depend_on_the_executor(process_pool: Executor) -> None:
    spec = campaign_from_mapping(dict(TINY))
    here = run_campaign(spec, seed=3)
    pooled = run_campaign(spec, seed=3, executor=process_pool)
    for s in ("analytic", "band"):
        a, b = here.outcomes[s], pooled.outcomes[s]
        assert [(o.geometry, o.run, o.seed) for o in a] == [(o.geometry, o.run, o.seed) for o in b]
        assert [(o.geometry, o.run) for o in a] == [(0, 0), (0, 1), (1, 0), (1, 1)]
        for x, y in zip(a, b, strict=True):
            assert np.array_equal(x.error_m, y.error_m, equal_nan=True)  # bit for bit
            assert (x.min_range_m, x.min_horizontal_m) == (y.min_range_m, y.min_horizontal_m)
    # common random numbers: both strategies fly run r of geometry g with the same world seed
    assert [o.seed for o in here.outcomes["analytic"]] == [o.seed for o in here.outcomes["band"]]


def _json_without_timing(path: Path) -> str:
    data = json.loads(path.read_text())
    assert set(data["timing"]) == {"wall_s", "workers", "strategies"}
    data.pop("timing")
    return json.dumps(data, sort_keys=True)


def test_cli_end_to_end_same_json_with_1_and_2_workers(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    spec = _write(tmp_path, TINY)
    args = ["campaign", "--spec", str(spec), "--seed", "1", "--quiet"]
    assert main([*args, "--workers", "1", "--json", str(tmp_path / "w1.json"),
                 "--plots", str(tmp_path / "plots")]) == 0
    out = capsys.readouterr().out
    assert main([*args, "--workers", "2", "--json", str(tmp_path / "w2.json")]) == 0
    assert _json_without_timing(tmp_path / "w1.json") == _json_without_timing(tmp_path / "w2.json")

    assert "| analytic |" in out and "| band" in out and "<=3m 5s" in out and "<=3m 10s" in out
    assert "<=3m 30s" not in out  # a checkpoint past the duration is left out
    figure = tmp_path / "plots" / "tiny_within_3m.png"
    assert figure.stat().st_size > 5000 and f"wrote {figure}" in out

    data = json.loads((tmp_path / "w1.json").read_text())
    assert (data["geometries"], data["runs"], data["seed"]) == (2, 2, 1)
    assert data["strategies_run"] == ["analytic", "band"]
    assert data["checkpoints_s"] == [5.0, 10.0] and len(data["geometry_draws"]) == 2
    assert data["timing"]["workers"] == 1
    for s in ("analytic", "band"):
        r = data["strategies"][s]
        assert set(r["within_fraction"]) == {"5", "10"} and r["runs"] == 4 and len(r["per_run"]) == 4
        assert r["runs_above_late_error"] is None  # 10 s runs: nothing after 30 s to count
        assert 0 < r["min_horizontal_m"] <= r["min_range_m"]  # slant: the height adds to the distance
        assert len(r["within_fraction_series"]) == len(data["time_s"]) == 101
        per_run_final = [x["final_error_m"] for x in r["per_run"]]
        assert r["worst_final_error_m"] == max(per_run_final)
        timing = data["timing"]["strategies"][s]
        assert timing["decision_us"] > 0 and timing["loop_us_per_step"] > 0
