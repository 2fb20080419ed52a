"""Issue 16 through the service: a radio whose DISTANCE_SENSOR covariance lies.

The stub's radio has a 1 m sigma but claims 1 cm^2 (sigma 1 cm) in every DISTANCE_SENSOR; the
service takes the covariance as the noise (`range_source.use_covariance: true`, the default). Without
learning the noise the filter would trust each range to a centimetre; with it (estimation/noise.py,
the message's covariance only a hint) the flight must still end within 3 m.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import yaml

from rangeloc_mav.evaluation import demo

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "config" / "scenarios" / "ring-start.yaml"


@pytest.mark.e2e
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_covariance_claiming_1_cm_while_the_noise_is_1_m(tmp_path: Path) -> None:
    data = yaml.safe_load(SCENARIO.read_text())
    data["sensor"] = {**data.get("sensor", {}), "sigma": 1.0, "reported_covariance": 1}
    scenario = tmp_path / "scenario.yaml"
    scenario.write_text(yaml.safe_dump(data))
    args = argparse.Namespace(
        duration=30.0, speedup=8.0, autopilot="px4", port=demo.free_udp_port(), out=str(tmp_path),
        json=True, scenario=str(scenario), config=str(demo.DEFAULT_CONFIG), seed=3, no_plots=True,
        config_overrides={"range_source": {"use_covariance": True}},
    )
    r = demo.fly(args)
    assert r["outcome"] == "flown", Path(r["service_log"]).read_text()[-3000:]
    summary = json.loads((Path(r["tlog"]).parent / "service-summary.json").read_text())
    learned = summary["estimator"]["range_noise_scale"]
    print(f"final error {r['final_error_m']:.2f} m; learned noise scale {learned:.1f} "
          f"(the truth is 100x the claim); restarts {summary['estimator']['reinitialisations']}")
    assert 60.0 < learned < 160.0  # 1 cm claimed, 1 m true
    assert r["final_error_m"] is not None and r["final_error_m"] <= 3.0
