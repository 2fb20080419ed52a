"""Smoke test of the guidance benchmark's measuring function (the figures are not asserted)."""

from __future__ import annotations

from rangeloc_mav.evaluation.bench_guidance import format_report, measure_guidance


def test_measure_guidance_keys_and_consistency() -> None:
    m = measure_guidance(repeats=1, n_geometries=20, n_reference=2)
    for key in ("heading_us", "pso_us", "brute_us", "pso_ratio", "brute_ratio"):
        assert float(m[key]) > 0.0
    assert m["pso_ratio"] == m["pso_us"] / m["heading_us"]
    assert "optimal_heading" in format_report(m)
