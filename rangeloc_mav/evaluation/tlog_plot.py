"""`rangeloc-mav plot FILE.tlog [--out DIR]`: a flight's figures from its tlog alone.

Four PNGs, named after the tlog:
  <stem>_trajectory.png  observer track (LOCAL_POSITION_NED), target estimate track with 2-sigma
                         covariance ellipses every --every s, commanded headings (arrows)
  <stem>_det_fim.png     det of the cumulative position FIM of the ranges (Eq. 4)
  <stem>_turn_rate.png   turn rate from consecutive commanded headings, with the limit if known
  <stem>_residuals.png   measured range minus |observer - estimate| at the range's time

The stream comes from `replay_tlog` (same range source selection and position pairing as the
service). The estimates are the service's own RL_EST records when the tlog has them; a tlog
without them (a recording of another app) gets the replayed estimates, and the figures say so.
Time axes: s since the first ranging DISTANCE_SENSOR (the truth files' t).
"""

from __future__ import annotations

import argparse
import bisect
import itertools
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rangeloc_mav.config import AppConfig, ConfigError
from rangeloc_mav.estimation.estimate import Estimate
from rangeloc_mav.evaluation.plots import _pyplot, _save
from rangeloc_mav.evaluation.replay import (
    EXIT_USER,
    ReplayReport,
    load_config,
    load_truth,
    replay_tlog,
)
from rangeloc_mav.guidance.information import FisherAccumulator
from rangeloc_mav.guidance.law import wrap_angle

CHI2_2_95 = 5.991  # chi-square(2) 95 %: the "2-sigma" ellipse of a 2-D Gaussian
TURN_WINDOW_S = 1.0  # the smoothed turn rate: heading change over this window


@dataclass(frozen=True, slots=True)
class _Track:
    """The estimates the figures show: logged (RL_EST) or replayed, in time order."""

    estimates: list[Estimate]
    logged: bool

    @property
    def label(self) -> str:
        return "logged estimate (RL_EST)" if self.logged else "replayed estimate (no RL_EST in tlog)"

    def before(self, t: float) -> Estimate | None:
        """The last estimate strictly before t (for a residual that the range did not shape)."""
        times = [e.time_s for e in self.estimates]
        i = bisect.bisect_left(times, t) - 1
        return self.estimates[i] if i >= 0 else None

    def at_or_before(self, t: float) -> Estimate | None:
        times = [e.time_s for e in self.estimates]
        i = bisect.bisect_right(times, t + 1e-6) - 1
        return self.estimates[i] if i >= 0 else None


def _predict(est: Estimate, t: float) -> tuple[float, float]:
    dt = t - est.time_s
    return (est.position[0] + est.velocity[0] * dt, est.position[1] + est.velocity[1] * dt)


def _track(report: ReplayReport) -> _Track:
    if report.logged:
        return _Track(sorted(report.logged, key=lambda e: e.time_s), True)
    seen: list[Estimate] = []
    for s in report.steps:
        if s.estimate is not None and (not seen or s.estimate.time_s > seen[-1].time_s):
            seen.append(s.estimate)
    return _Track(seen, False)


def ellipse_points(cov: np.ndarray, centre: tuple[float, float], n: int = 48) -> np.ndarray:
    """(n, 2) points (north, east) of the 2-sigma (95 %) ellipse of the position block of cov."""
    p = np.asarray(cov, dtype=float)[:2, :2]
    p = 0.5 * (p + p.T)
    w, v = np.linalg.eigh(p)
    w = np.sqrt(np.clip(w, 0.0, None) * CHI2_2_95)
    a = np.linspace(0.0, 2.0 * math.pi, n)
    circle = np.stack([np.cos(a) * w[0], np.sin(a) * w[1]])
    return (v @ circle).T + np.asarray(centre)


def det_fim_series(report: ReplayReport, track: _Track) -> tuple[np.ndarray, np.ndarray, str]:
    """(t, det) of the cumulative FIM, and where it came from.

    RL_CMD det_fim when the service logged it; else Eq. (4) summed over the replayed ranges with
    each range's line of sight from the observer to the estimate the figures show at that time
    (the geometry the service believed, since a tlog carries no truth).
    """
    t0 = report.first_range_time_s or 0.0
    logged = [(d.time_s, d.det_fim) for d in report.decisions if math.isfinite(d.det_fim)]
    if logged:
        t, d = zip(*logged, strict=True)
        return np.asarray(t) - t0, np.asarray(d), "logged (RL_CMD det_fim)"
    acc = FisherAccumulator()
    ts: list[float] = []
    ds: list[float] = []
    for s in report.steps:
        if s.observer is None or not s.accepted:
            continue
        est = track.at_or_before(s.time_s)
        if est is None:
            continue
        tn, te = _predict(est, s.time_s)
        rel = (s.observer[0] - tn, s.observer[1] - te)
        if rel == (0.0, 0.0) or not all(map(math.isfinite, rel)):
            continue
        acc.add(rel, s.sigma_m)
        if acc.count < 2:  # one range gives a rank-1 FIM: its det is rounding noise
            continue
        ts.append(s.time_s - t0)
        ds.append(acc.det)
    return np.asarray(ts), np.asarray(ds), "from the ranges and observer positions (LOS to the estimate)"


def turn_rates(report: ReplayReport) -> tuple[np.ndarray, np.ndarray, str]:
    """(t, rate rad/s) of the commanded heading, signed (positive = clockwise), and the source.

    RL_CMD headings when logged (one per guidance step, on the range clock); else the yaw of the
    setpoints sent (link 3), taken at each change of yaw: the stream re-sends the last command
    between steps, so the rate is the change over the time since the previous change.
    """
    t0 = report.first_range_time_s or 0.0
    cmds = [(d.time_s, d.heading) for d in report.decisions if math.isfinite(d.heading)]
    source = "RL_CMD heading"
    if not cmds:
        cmds = []
        for sp in report.setpoints:
            if not cmds or sp.yaw != cmds[-1][1]:
                cmds.append((sp.time_s, sp.yaw))
        source = "setpoint yaw (send times)"
    ts, rs = [], []
    for (ta, ha), (tb, hb) in itertools.pairwise(cmds):
        if tb > ta:
            ts.append(tb - t0)
            rs.append(wrap_angle(hb - ha) / (tb - ta))
    return np.asarray(ts), np.asarray(rs), source


def smoothed_rate(t: np.ndarray, rate: np.ndarray, window: float = TURN_WINDOW_S) -> np.ndarray:
    """Heading change over the last `window` s divided by the window: immune to send-time jitter."""
    if len(t) == 0:
        return rate
    dt = np.diff(np.concatenate([[t[0]], t]))
    dt[0] = 0.0
    change = np.cumsum(rate * dt)
    out = np.empty_like(rate)
    for i, ti in enumerate(t):
        j = int(np.searchsorted(t, ti - window, side="left"))
        span = max(ti - t[j], 1e-9) if j < i else window
        out[i] = (change[i] - change[j]) / max(span, window)
    return out


def residuals(report: ReplayReport, track: _Track) -> tuple[np.ndarray, np.ndarray, float]:
    """(t, residual m) per replayed range, with the estimate from before that range (an innovation),
    and the median range sigma."""
    t0 = report.first_range_time_s or 0.0
    ts, rs, sig = [], [], []
    for s in report.steps:
        if s.observer is None:
            continue
        if track.logged:
            est = track.before(s.time_s)
            pos = None if est is None else _predict(est, s.time_s)
        else:
            pos = None if s.prior is None else s.prior.position
        if pos is None:
            continue
        ts.append(s.time_s - t0)
        rs.append(s.range_m - math.dist(s.observer, pos))
        sig.append(s.sigma_m)
    return np.asarray(ts), np.asarray(rs), float(np.median(sig)) if sig else math.nan


# --- figures ----------------------------------------------------------------------------------


def _trajectory(report: ReplayReport, track: _Track, path: Path, title: str, every_s: float,
                truth: list | None) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    t0 = report.first_range_time_s or 0.0
    if report.positions_track:
        obs = np.asarray(report.positions_track)
        ax.plot(obs[:, 2], obs[:, 1], "-", color="tab:blue", lw=1.0, label="observer (LOCAL_POSITION_NED)")
        ax.plot(obs[0, 2], obs[0, 1], "o", color="tab:blue", ms=4)
        # commanded headings: arrows from the observer at the setpoint's time, every `every_s` s
        if report.setpoints:
            times = obs[:, 0]
            last = -math.inf
            arrows = []
            for sp in report.setpoints:
                if sp.time_s - last < every_s or not times[0] <= sp.time_s <= times[-1]:
                    continue
                last = sp.time_s
                n = float(np.interp(sp.time_s, times, obs[:, 1]))
                e = float(np.interp(sp.time_s, times, obs[:, 2]))
                arrows.append((e, n, math.sin(sp.yaw), math.cos(sp.yaw)))
            if arrows:
                a = np.asarray(arrows)
                ax.quiver(a[:, 0], a[:, 1], a[:, 2], a[:, 3], color="tab:cyan", width=0.004,
                          scale=25, label="commanded heading")
    if truth:
        tt = np.asarray([[r.target[0], r.target[1]] for r in truth])
        ax.plot(tt[:, 1], tt[:, 0], "-", color="tab:red", lw=1.0, label="target (truth)")
    if track.estimates:
        est = np.asarray([e.position for e in track.estimates])
        ax.plot(est[:, 1], est[:, 0], ".", ms=2.0, color="tab:orange", label=track.label)
        last = -math.inf
        first = True
        for e in track.estimates:
            if e.time_s - last < every_s:
                continue
            last = e.time_s
            pts = ellipse_points(e.covariance, e.position)
            if not np.all(np.isfinite(pts)) or np.ptp(pts[:, 0]) > 500:  # the ring bank's first seconds
                continue
            ax.plot(pts[:, 1], pts[:, 0], "-", color="tab:orange", lw=0.7, alpha=0.8,
                    label=f"2-sigma every {every_s:g} s" if first else None)
            first = False
        fe = track.estimates[-1]
        ax.plot(fe.position[1], fe.position[0], "*", color="tab:orange", ms=9,
                label=f"final estimate (t={fe.time_s - t0:.0f} s)")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=7)
    ax.set_title(f"{title}: trajectory and estimate", fontsize=10)
    return _save(fig, path)


def _det_fim(report: ReplayReport, track: _Track, path: Path, title: str) -> Path:
    plt = _pyplot()
    t, d, source = det_fim_series(report, track)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ok = d > 0
    if ok.any():
        ax.semilogy(t[ok], d[ok], color="tab:green")
    else:
        ax.text(0.5, 0.5, "no ranges with an estimate", ha="center", transform=ax.transAxes)
    ax.set_xlabel("time since first range (s)")
    ax.set_ylabel("det FIM (1/m$^4$)")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(f"{title}: det of the cumulative FIM\n{source}", fontsize=9)
    return _save(fig, path)


def _turn_rate(report: ReplayReport, path: Path, title: str, limit: float | None) -> Path:
    plt = _pyplot()
    t, r, source = turn_rates(report)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    if len(t):
        ax.plot(t, r, ".", ms=2.5, color="tab:purple", alpha=0.6, label="per heading change")
        ax.plot(t, smoothed_rate(t, r), "-", color="tab:purple", lw=1.0,
                label=f"over {TURN_WINDOW_S:g} s")
    else:
        ax.text(0.5, 0.5, "no commanded headings in this tlog", ha="center", transform=ax.transAxes)
    if limit is not None:
        ax.axhline(limit, ls="--", color="k", lw=0.8, label=rf"$\pm\omega_{{max}}$ = {limit:g} rad/s")
        ax.axhline(-limit, ls="--", color="k", lw=0.8)
        ax.set_ylim(-2.0 * limit, 2.0 * limit)
    ax.set_xlabel("time since first range (s)")
    ax.set_ylabel("turn rate (rad/s)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title(f"{title}: commanded turn rate\n{source}", fontsize=9)
    return _save(fig, path)


def _residuals(report: ReplayReport, track: _Track, path: Path, title: str) -> Path:
    plt = _pyplot()
    t, r, sigma = residuals(report, track)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    if len(t):
        ax.plot(t, r, ".", ms=2.5, color="tab:brown", label="range - |observer - estimate|")
        if math.isfinite(sigma):
            ax.axhline(2 * sigma, ls="--", color="k", lw=0.8, label=rf"$\pm 2\sigma_r$ ({sigma:g} m)")
            ax.axhline(-2 * sigma, ls="--", color="k", lw=0.8)
        # the ring bank's first seconds give residuals of tens of metres: keep the tail readable
        tail = r[len(r) // 4:]
        if len(tail):
            floor = 5.0 * sigma if math.isfinite(sigma) else 0.0
            lim = max(floor, float(np.percentile(np.abs(tail), 99)) * 1.3)
            ax.set_ylim(-lim, lim)
    else:
        ax.text(0.5, 0.5, "no ranges with an estimate", ha="center", transform=ax.transAxes)
    ax.set_xlabel("time since first range (s)")
    ax.set_ylabel("residual (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title(f"{title}: range residuals (estimate before each range)\n{track.label}", fontsize=9)
    return _save(fig, path)


def plot_tlog(
    path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    app_config: AppConfig | None = None,
    max_turn_rate: float | None = None,
    every_s: float = 5.0,
    truth: str | os.PathLike[str] | None = None,
    use_covariance: bool | None = None,
    notes: list[str] | None = None,
) -> list[Path]:
    """Write the flight's figures into out_dir (created); returns their paths.

    max_turn_rate: the limit line (rad/s); None: app_config's guidance.max_turn_rate when a
    config is given, else no line. notes (when given) collects what the figures could not show.
    """
    src = Path(path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = replay_tlog(src, app_config=app_config, use_covariance=use_covariance)
    rows = load_truth(truth) if truth is not None else None
    track = _track(report)
    said = notes if notes is not None else []
    if not report.logged:
        said.append("no RL_EST records: the estimate shown is the replayed one")
    if report.ranges_replayed == 0:
        said.append(f"no ranges from {report.range_source} with an observer position")
    if not report.setpoints and not report.decisions:
        said.append("no commanded headings (no SET_POSITION_TARGET_LOCAL_NED sent, no RL_CMD)")
    if max_turn_rate is None and app_config is not None:
        max_turn_rate = app_config.guidance.max_turn_rate
    if max_turn_rate is None:
        said.append("turn-rate limit unknown (give --max-turn-rate or --config): no limit line")
    stem = src.stem
    title = stem if len(stem) <= 40 else stem[:37] + "..."
    return [
        _trajectory(report, track, out / f"{stem}_trajectory.png", title, every_s, rows),
        _det_fim(report, track, out / f"{stem}_det_fim.png", title),
        _turn_rate(report, out / f"{stem}_turn_rate.png", title, max_turn_rate),
        _residuals(report, track, out / f"{stem}_residuals.png", title),
    ]


# --- the command ------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tlog", metavar="FILE.tlog",
                        help="a tlog written by the service (or any MAVProxy tlog)")
    parser.add_argument("--out", metavar="DIR", default=".", help="where the PNGs go (default: .)")
    parser.add_argument("--config", metavar="FILE",
                        help="the service's YAML config (range source ids, estimator, turn-rate limit)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", dest="overrides",
                        help="override a config key, e.g. estimator.q=0.001 (YAML value; repeatable)")
    parser.add_argument("--max-turn-rate", type=float, metavar="RAD_S",
                        help="draw this turn-rate limit (default: the config's guidance.max_turn_rate)")
    parser.add_argument("--every", type=float, default=5.0, metavar="S",
                        help="covariance ellipse and heading arrow spacing (default: 5 s)")
    parser.add_argument("--truth", metavar="FILE",
                        help="truth (the fixtures' CSV or the SITL stub's --truth file): draw the "
                             "target's true track")
    parser.add_argument("--ignore-covariance", action="store_true",
                        help="ignore DISTANCE_SENSOR.covariance when re-estimating (see replay --help)")


def run(args: argparse.Namespace) -> int:
    try:
        app = load_config(args.config, args.overrides) if args.config or args.overrides else None
    except ConfigError as exc:
        print(f"rangeloc-mav plot: {args.config or 'config'}: {exc}", file=sys.stderr)
        return EXIT_USER
    if not Path(args.tlog).is_file():
        print(f"rangeloc-mav plot: {args.tlog}: no such file", file=sys.stderr)
        return EXIT_USER
    if not args.every > 0:
        print(f"rangeloc-mav plot: --every must be > 0, got {args.every}", file=sys.stderr)
        return EXIT_USER
    notes: list[str] = []
    try:
        paths = plot_tlog(args.tlog, args.out, app_config=app, max_turn_rate=args.max_turn_rate,
                          every_s=args.every, truth=args.truth, notes=notes,
                          use_covariance=False if args.ignore_covariance else None)
    except (OSError, ValueError) as exc:
        print(f"rangeloc-mav plot: {exc}", file=sys.stderr)
        return EXIT_USER
    for n in notes:
        print(f"note: {n}")
    for p in paths:
        print(f"wrote {p}")
    return 0
