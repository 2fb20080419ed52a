"""PNG figures of a Monte Carlo: the paper's Figs. 4-6 for run 0 and RMSE against the PCRLB.

matplotlib is imported lazily with the Agg backend: the service never needs it, and a headless
companion or CI has no display.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from rangeloc_mav.evaluation.campaign import CampaignResult
    from rangeloc_mav.evaluation.closed_loop import MonteCarloResult

DPI = 90  # small PNGs (< 150 KB) that still read well in a README


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    _pyplot().close(fig)
    return path


def trajectories(res: MonteCarloResult, path: Path) -> Path:
    """Fig. 4: observer and target tracks of run 0 (north up, east right), with the estimate."""
    plt = _pyplot()
    rec = res.run0
    fig, ax = plt.subplots(figsize=(6, 5))
    # x = east, y = north: the map view a pilot expects (the paper's axes are x = north)
    ax.plot(rec.observer[:, 1], rec.observer[:, 0], "-", color="tab:blue", label="observer")
    ax.plot(rec.target[:, 1], rec.target[:, 0], "-", color="tab:red", label="target (truth)")
    ok = np.isfinite(rec.estimate[:, 0])
    ax.plot(rec.estimate[ok, 1], rec.estimate[ok, 0], ".", ms=2.5, color="tab:orange", label="estimate")
    ax.plot(rec.observer[0, 1], rec.observer[0, 0], "o", color="tab:blue")
    ax.plot(rec.target[0, 1], rec.target[0, 0], "o", color="tab:red")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{res.scenario}, {res.strategy}: trajectories (run 0)")
    return _save(fig, path)


def det_fim(res: MonteCarloResult, path: Path) -> Path:
    """Fig. 5: det of the cumulative FIM of run 0 (true geometry)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    d = np.where(res.det_fim > 0, res.det_fim, np.nan)
    ax.semilogy(res.time_s, d, color="tab:green")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("det FIM (1/m$^4$)")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(f"{res.scenario}, {res.strategy}: det of the cumulative FIM (run 0)")
    return _save(fig, path)


def turn_rate(res: MonteCarloResult, path: Path) -> Path:
    """Fig. 6: heading rate of run 0 with the +-omega_max limit."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.step(res.time_s, res.run0.turn_rate, where="post", color="tab:purple", label="turn rate")
    lim = res.max_turn_rate_limit
    ax.axhline(lim, ls="--", color="k", lw=0.8, label=r"$\pm\omega_{max}$")
    ax.axhline(-lim, ls="--", color="k", lw=0.8)
    ax.set_ylim(-1.2 * lim, 1.2 * lim)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("turn rate (rad/s)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"{res.scenario}, {res.strategy}: turning rate (run 0)")
    return _save(fig, path)


def rmse(results: Mapping[str, MonteCarloResult], path: Path, highlight: str | None = None) -> Path:
    """Position RMSE against time for each strategy, each with its own PCRLB (dashed)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, res) in enumerate(results.items()):
        c = colours[i % len(colours)]
        lw = 2.0 if name == highlight else 1.2
        ax.semilogy(res.time_s, res.rmse_m, color=c, lw=lw, label=f"{name} RMSE")
        ax.semilogy(res.time_s, res.pcrlb_m, color=c, lw=0.9, ls="--", label=f"{name} PCRLB")
    first = next(iter(results.values()))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error (m)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    ax.set_title(f"{first.scenario}: RMSE over {first.runs} runs vs PCRLB")
    return _save(fig, path)


def write_run_figures(
    res: MonteCarloResult, directory: Path, others: Mapping[str, MonteCarloResult] | None = None
) -> list[Path]:
    """Figs. 4-6 for run 0 of `res` and the RMSE figure (with `others` when comparing)."""
    directory.mkdir(parents=True, exist_ok=True)
    stem = f"{res.scenario}_{res.strategy}"
    all_results = {res.strategy: res, **{k: v for k, v in (others or {}).items() if k != res.strategy}}
    rmse_name = f"{res.scenario}_rmse.png" if others else f"{stem}_rmse.png"
    return [
        trajectories(res, directory / f"{stem}_trajectories.png"),
        det_fim(res, directory / f"{stem}_det_fim.png"),
        turn_rate(res, directory / f"{stem}_turn_rate.png"),
        rmse(all_results, directory / rmse_name, highlight=res.strategy),
    ]


def campaign_within(res: CampaignResult, directory: Path) -> Path:
    """A campaign: the share of runs within `report.within` m against time, one line per strategy."""
    plt = _pyplot()
    spec, rep = res.spec, res.spec.report
    directory.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name in res.strategies:
        ax.plot(res.time_s, 100.0 * res.summary(name).within_series, lw=1.4, label=name)
    for t in spec.checkpoints:
        ax.axvline(t, color="0.6", lw=0.7, ls=":")
    ax.set_ylim(-2, 102)
    ax.set_xlim(0, spec.duration)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"runs within {rep.within:g} m (%)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    name = spec.name or "campaign"
    ax.set_title(f"{name}: {len(res.geometries)} geometries x {res.runs} runs, seed {res.seed}")
    return _save(fig, directory / f"{name}_within_{rep.within:g}m.png")
