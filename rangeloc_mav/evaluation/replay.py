"""`rangeloc-mav replay FILE.tlog`: re-run the estimator on a tlog's ranges and positions.

The stream the service saw is rebuilt from the received records (links 0 and 1), in file
order: the MessageFilter picks the configured range source's DISTANCE_SENSOR (never the
vehicle's own downward rangefinder) and the autopilot's LOCAL_POSITION_NED; each range is
paired with the position interpolated to its own time_boot_ms by a PoseHistory holding what
had arrived by then, as the service does. A TargetTracker runs over that stream; each range goes
to it with the observer's full NED position (north, east, down), for the slant-range model.

The result is compared with the service's own logged estimates (RL_EST records, link 2) when
the tlog has them, and with a truth file when one is given:
- the fixtures' CSV: t, vn, ve, tn, te, mode, with t = seconds since the first ranging
  DISTANCE_SENSOR, which is how it is aligned to the tlog;
- the same with two more columns, tb = the vehicle's boot time of the row (s, the time_boot_ms of
  the LOCAL_POSITION_NED it came from) and vd = the vehicle's down position (m): aligned by tb,
  the tlog's boot clock, and t is then whatever the file counts from (the slant recordings: the
  moment the target set off, after ranges began);
- the SITL stub's `--truth` file (CSV or JSON lines: t, north, east, ..., target_north,
  target_east; t = the stub's vehicle time since its start, which is the autopilot boot clock of
  the tlog, time_boot_ms / 1000).
Errors vs truth are horizontal (the estimate's north, east vs tn, te).
"""

from __future__ import annotations

import argparse
import bisect
import csv
import itertools
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rangeloc_mav.config import (
    AppConfig,
    ConfigError,
    EstimatorConfig,
    apply_override,
    from_mapping,
    load_yaml,
)
from rangeloc_mav.estimation.estimate import Estimate
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.estimation.model_set import TargetModelSet
from rangeloc_mav.mavlink.messages import (
    MessageFilter,
    PositionEvent,
    RangeEvent,
    RangeSource,
    Rejected,
    decode_decision_record,
    decode_estimate_record,
)
from rangeloc_mav.mavlink.tlog import LINK_AUTOPILOT, LINK_RANGE, LINK_SENT, LINK_SERVICE, read_tlog
from rangeloc_mav.pose_history import PoseHistory

EXIT_USER = 2
NO_POSITION = "no observer position at the range's time"
# Truth errors are summarised over the last this-many seconds of the replay.
TAIL_S = 10.0


@dataclass(frozen=True, slots=True)
class ReplayStep:
    """One range of the rebuilt stream and the replayed estimate after it."""

    time_s: float  # the range's time_boot_ms, s
    range_m: float
    sigma_m: float  # the noise the tracker used for it, m
    observer: tuple[float, float] | None  # interpolated (north, east), None: no position then
    accepted: bool
    estimate: Estimate | None  # the replayed tracker's estimate after this range
    prior: Estimate | None  # its estimate predicted to time_s before this range (residuals)
    observer_down: float | None = None  # interpolated down (m, NED), None: no position then

    @property
    def observer_ned(self) -> tuple[float, float, float] | None:
        """The observer position the tracker was given: (north, east, down), m."""
        if self.observer is None or self.observer_down is None:
            return None
        return (self.observer[0], self.observer[1], self.observer_down)


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A SET_POSITION_TARGET_LOCAL_NED the service sent (link 3)."""

    wall_s: float  # the tlog record's time (Unix s): its time_boot_ms repeats, it is the sender's guess
    time_s: float  # wall_s mapped onto the autopilot's boot clock (ReplayReport.boot_time)
    yaw: float  # rad
    vn: float
    ve: float


@dataclass(frozen=True, slots=True)
class TruthSample:
    # the file's own t: s since the first ranging DISTANCE_SENSOR (the fixtures' CSV without tb),
    # the file's own origin (with tb), the autopilot's boot clock (boot_clock)
    t: float
    vehicle: tuple[float, float]
    target: tuple[float, float]
    mode: int
    boot_clock: bool = False  # t is time_boot_ms / 1000 (the SITL stub's truth file)
    boot_time: float | None = None  # tb: the row's vehicle boot time (s); aligns the row when given
    vehicle_down: float | None = None  # vd: the vehicle's down position (m, NED)


@dataclass
class TruthComparison:
    """Replayed estimate vs truth at each replayed range."""

    # the time axis of the summary: the truth file's t (the fixtures' CSV, with or without tb; without
    # tb that is s since the first ranging DISTANCE_SENSOR), s since the first ranging
    # DISTANCE_SENSOR for the stub's boot-clock truth
    times_s: list[float]
    errors_m: list[float]  # horizontal |estimate - truth target|, m
    # |interpolated observer - truth vehicle|: checks the time alignment; 3-D when the truth has vd
    observer_mismatch_max_m: float
    truth_times_s: list[float] = field(default_factory=list)  # the truth file's own t at each error

    @property
    def final_error_m(self) -> float:
        return self.errors_m[-1] if self.errors_m else math.nan

    def tail(self, seconds: float = TAIL_S) -> list[float]:
        if not self.times_s:
            return []
        start = self.times_s[-1] - seconds
        return [e for t, e in zip(self.times_s, self.errors_m, strict=True) if t >= start]

    @property
    def tail_max_error_m(self) -> float:
        tail = self.tail()
        return max(tail) if tail else math.nan

    @property
    def tail_mean_error_m(self) -> float:
        tail = self.tail()
        return sum(tail) / len(tail) if tail else math.nan

    def settled_below(self, bound_m: float) -> float | None:
        """The time after which the error stays below bound_m (None: it never settles)."""
        t = None
        for ti, e in zip(self.times_s, self.errors_m, strict=True):
            if not e < bound_m:
                t = None
            elif t is None:
                t = ti
        return t

    def at(self, t: float) -> float | None:
        """The error at the last replayed range at or before t."""
        i = bisect.bisect_right(self.times_s, t) - 1
        return self.errors_m[i] if i >= 0 else None


@dataclass
class ReplayReport:
    path: str
    range_source: str
    range_records: int = 0  # DISTANCE_SENSOR records from the range source
    ranges_valid: int = 0  # of those, readings the message filter took as measurements
    ranges_replayed: int = 0  # passed to the tracker (an observer position was known)
    ranges_accepted: int = 0  # used by the tracker
    rejections: dict[str, int] = field(default_factory=dict)  # filter, position and tracker reasons
    other_distance_sensors: int = 0  # DISTANCE_SENSOR from anything else (e.g. PX4's downward one)
    positions: int = 0  # LOCAL_POSITION_NED accepted by the filter
    reinitialisations: int = 0
    first_range_time_s: float | None = None  # time_boot_ms of the first ranging DISTANCE_SENSOR
    final_estimate: Estimate | None = None
    logged_estimates: int = 0  # RL_EST records
    logged_decisions: int = 0  # RL_CMD records
    compared_estimates: int = 0  # RL_EST records with a replayed estimate at or before their time
    max_diff_m: float | None = None  # max |replayed - logged| position, m
    final_diff_m: float | None = None  # at the last logged estimate, m
    truth: TruthComparison | None = None
    # boot_s = clock[0] + clock[1] * wall_s, fitted on the range records' (arrival, time_boot_ms)
    clock: tuple[float, float] = (0.0, 1.0)
    steps: list[ReplayStep] = field(default_factory=list, repr=False)
    logged: list[Estimate] = field(default_factory=list, repr=False)
    decisions: list[Any] = field(default_factory=list, repr=False)  # DecisionRecord
    positions_track: list[tuple[float, float, float]] = field(default_factory=list, repr=False)
    setpoints: list[Setpoint] = field(default_factory=list, repr=False)

    def to_json(self) -> dict[str, Any]:
        est = self.final_estimate
        out: dict[str, Any] = {
            "tlog": self.path,
            "range_source": self.range_source,
            "range_records": self.range_records,
            "ranges_valid": self.ranges_valid,
            "ranges_replayed": self.ranges_replayed,
            "ranges_accepted": self.ranges_accepted,
            "rejections": dict(self.rejections),
            "other_distance_sensors": self.other_distance_sensors,
            "positions": self.positions,
            "reinitialisations": self.reinitialisations,
            "final_estimate": None if est is None else {
                "time_s": est.time_s, "north": est.position[0], "east": est.position[1],
                "vn": est.velocity[0], "ve": est.velocity[1], "sigma_m": est.position_sigma_m},
            "logged_estimates": self.logged_estimates,
            "logged_decisions": self.logged_decisions,
            "compared_estimates": self.compared_estimates,
            "max_diff_m": self.max_diff_m,
            "final_diff_m": self.final_diff_m,
            "truth": None,
        }
        if self.truth is not None:
            tr = self.truth
            out["truth"] = {
                "samples": len(tr.errors_m),
                "final_error_m": _finite_or_none(tr.final_error_m),
                "tail_s": TAIL_S,
                "tail_mean_error_m": _finite_or_none(tr.tail_mean_error_m),
                "tail_max_error_m": _finite_or_none(tr.tail_max_error_m),
                "settled_below_5m_at_s": tr.settled_below(5.0),
                "observer_mismatch_max_m": _finite_or_none(tr.observer_mismatch_max_m),
                # per replayed estimate: the truth file's own t (s) and the horizontal error (m)
                "time_s": [_finite_or_none(t) for t in tr.truth_times_s],
                "error_m": [_finite_or_none(e) for e in tr.errors_m],
            }
        return out


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


# --- truth ------------------------------------------------------------------------------------


_STUB_TRUTH = frozenset({"t", "north", "east", "target_north", "target_east"})


def _stub_truth(rows: Any, path: str | os.PathLike[str], first_line: int) -> list[TruthSample]:
    """The SITL stub's --truth rows (dicts, CSV strings or JSON values); t on the boot clock."""
    out: list[TruthSample] = []
    for line, row in enumerate(rows, start=first_line):
        try:
            mode = row.get("custom_mode")
            out.append(TruthSample(
                float(row["t"]), (float(row["north"]), float(row["east"])),
                (float(row["target_north"]), float(row["target_east"])),
                int(float(mode)) if mode not in (None, "") else -1, boot_clock=True,
            ))
        except (TypeError, ValueError, KeyError, AttributeError):
            raise ValueError(f"{path}:{line}: not a truth row: {row}") from None
    out.sort(key=lambda r: r.t)
    return out


def _optional(row: dict[str, str], column: str, present: bool) -> float | None:
    """A column the layout may have: its value as a float (ValueError if it is not one), or None."""
    return float(row[column]) if present else None


def load_truth(path: str | os.PathLike[str]) -> list[TruthSample]:
    """A truth file: the fixtures' CSV (t, vn, ve, tn, te, mode; t since the first range; optionally
    tb, the row's boot time, and vd, the vehicle's down position) or the SITL stub's `--truth` file
    (CSV or JSON lines, t on the autopilot boot clock); ValueError names the file and the line."""
    with open(path, newline="") as f:
        head = f.read(1 << 12).lstrip()
    if head.startswith("{"):  # the stub's JSON lines
        with open(path) as f:
            lines = [(n, ln) for n, ln in enumerate(f, start=1) if ln.strip()]
        values = []
        for n, ln in lines:
            try:
                values.append(json.loads(ln))
            except json.JSONDecodeError:
                raise ValueError(f"{path}:{n}: not JSON") from None
        return _stub_truth(values, path, 1)
    rows: list[TruthSample] = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if set(reader.fieldnames or ()) >= _STUB_TRUTH:
            return _stub_truth(reader, path, 2)
        columns = set(reader.fieldnames or ())
        missing = {"t", "tn", "te"} - columns
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
        has_tb, has_vd = "tb" in columns, "vd" in columns
        for line, row in enumerate(reader, start=2):
            try:
                rows.append(TruthSample(
                    float(row["t"]),
                    (float(row.get("vn") or "nan"), float(row.get("ve") or "nan")),
                    (float(row["tn"]), float(row["te"])),
                    int(float(row.get("mode") or -1)),
                    boot_time=_optional(row, "tb", has_tb),
                    vehicle_down=_optional(row, "vd", has_vd),
                ))
            except (TypeError, ValueError):
                raise ValueError(f"{path}:{line}: not a number in {row}") from None
    rows.sort(key=lambda r: r.t)
    if has_tb:
        for a, b in itertools.pairwise(rows):
            assert a.boot_time is not None and b.boot_time is not None
            if not (math.isfinite(b.boot_time) and b.boot_time >= a.boot_time):
                raise ValueError(f"{path}: tb does not increase with t (t={a.t:g} s tb={a.boot_time:g} s, "
                                 f"t={b.t:g} s tb={b.boot_time:g} s): the rows cannot be aligned by it")
    return rows


def _interp(rows: list[TruthSample], times: list[float], t: float, attr: str) -> tuple[float, ...] | None:
    """Linear interpolation of rows' attr (a tuple, or a float given as a 1-tuple) at t, with times
    the rows' time axis (sorted); None outside the rows."""
    if not rows or t < times[0] or t > times[-1]:
        return None

    def value(r: TruthSample) -> tuple[float, ...]:
        v = getattr(r, attr)
        return tuple(v) if isinstance(v, tuple) else (math.nan if v is None else float(v),)

    i = bisect.bisect_right(times, t)
    if i >= len(rows):
        return value(rows[-1])
    ta, tb = times[i - 1], times[i]
    pa, pb = value(rows[i - 1]), value(rows[i])
    w = 0.0 if tb == ta else (t - ta) / (tb - ta)
    return tuple(a + w * (b - a) for a, b in zip(pa, pb, strict=True))


def compare_truth(
    steps: list[ReplayStep], first_range_time_s: float, rows: list[TruthSample]
) -> TruthComparison:
    """Each replayed estimate vs the truth at its range's time.

    The rows' clock: with tb, the boot clock of each row (the tlog's); the stub's t is the boot
    clock; otherwise (the fixtures' CSV) t counts from the first ranging DISTANCE_SENSOR."""
    by_boot_time = bool(rows) and all(r.boot_time is not None for r in rows)
    stub = bool(rows) and rows[0].boot_clock
    if by_boot_time:
        times = [r.boot_time for r in rows if r.boot_time is not None]  # all rows have one
        origin = 0.0
    else:
        times = [r.t for r in rows]
        origin = 0.0 if stub else first_range_time_s
    has_down = bool(rows) and all(r.vehicle_down is not None for r in rows)
    ts: list[float] = []
    truth_ts: list[float] = []
    errs: list[float] = []
    mismatch = 0.0
    for s in steps:
        if s.estimate is None:
            continue
        at = s.time_s - origin
        target = _interp(rows, times, at, "target")
        if target is None:
            continue
        truth_t = _interp(rows, times, at, "t")
        assert truth_t is not None
        truth_ts.append(truth_t[0])
        ts.append(s.time_s - first_range_time_s if stub else truth_t[0])
        est = s.estimate.position
        errs.append(math.hypot(est[0] - target[0], est[1] - target[1]))
        vehicle = _interp(rows, times, at, "vehicle")
        if vehicle is None or s.observer is None or not all(map(math.isfinite, vehicle)):
            continue
        down = _interp(rows, times, at, "vehicle_down") if has_down else None
        if down is not None and s.observer_down is not None and math.isfinite(down[0]):
            gap = math.dist((*vehicle, down[0]), (*s.observer, s.observer_down))
        else:
            gap = math.dist(vehicle, s.observer)
        mismatch = max(mismatch, gap)
    return TruthComparison(ts, errs, mismatch, truth_ts)


# --- the replay -------------------------------------------------------------------------------


def _predict(est: Estimate, t: float) -> tuple[float, float]:
    """The estimate's position moved on with its velocity to t (the CV model's mean)."""
    dt = t - est.time_s
    return (est.position[0] + est.velocity[0] * dt, est.position[1] + est.velocity[1] * dt)


def compare_logged(steps: list[ReplayStep], logged: list[Estimate]) -> tuple[int, float | None, float | None]:
    """(compared, max diff, final diff): each logged estimate vs the replayed estimate of the last
    range at or before its time, predicted to that time (the service may log between ranges)."""
    with_est = [s for s in steps if s.estimate is not None]
    times = [s.time_s for s in with_est]
    diffs: list[float] = []
    for est in logged:
        i = bisect.bisect_right(times, est.time_s + 1e-6) - 1  # RL_EST time is exact to 1 us
        if i < 0:
            continue
        rep = with_est[i].estimate
        assert rep is not None
        diffs.append(math.dist(_predict(rep, est.time_s), est.position))
    if not diffs:
        return 0, None, None
    return len(diffs), max(diffs), diffs[-1]


def replay_tlog(
    path: str | os.PathLike[str],
    estimator_config: EstimatorConfig | None = None,
    *,
    app_config: AppConfig | None = None,
    truth: str | os.PathLike[str] | list[TruthSample] | None = None,
    use_covariance: bool | None = None,
) -> ReplayReport:
    """Rebuild the accepted ranges and observer positions of a tlog and re-run the estimator.

    app_config (the service's config) gives the range source and autopilot ids and, unless
    estimator_config is given, the estimator; by default both are the service's defaults.
    use_covariance: take each DISTANCE_SENSOR's covariance as its noise; None: as the service
    does (the config's range_source.use_covariance when it has one, else MessageFilter's
    default, True). The shared recordings' radio fills the field with 100 or 1 cm^2 for a 1 m
    sigma: replay them with use_covariance=False.
    """
    app = app_config if app_config is not None else AppConfig()
    cfg = estimator_config if estimator_config is not None else app.estimator
    source = RangeSource(app.range_system_id, app.range_source.component_id, app.range_source.sensor_id)
    filt = MessageFilter(
        autopilot_system=app.autopilot.system_id,
        autopilot_component=app.autopilot.component_id,
        range_source=source,
        own_system=app.own_system_id,
        own_component=app.identity.component_id,
        use_covariance=_use_covariance(app) if use_covariance is None else use_covariance,
    )
    tracker = TargetModelSet(cfg)  # the service's estimator (Localiser.tracker)
    history = PoseHistory()  # as the service builds it: the same holding and gap rules
    report = ReplayReport(path=str(path), range_source=source.label)
    rejections: dict[str, int] = {}
    stamps: list[tuple[float, float]] = []  # (arrival Unix s, time_boot_ms s) of the range records
    sent: list[tuple[float, float, float, float]] = []

    def reject(reason: str) -> None:
        rejections[reason] = rejections.get(reason, 0) + 1

    for rec in read_tlog(path):
        msg = rec.msg
        mtype = msg.get_type()
        if rec.link_number == LINK_SERVICE:
            est = decode_estimate_record(msg)
            if est is not None:
                report.logged.append(est)
                continue
            dec = decode_decision_record(msg)
            if dec is not None:
                report.decisions.append(dec)
            continue
        if rec.link_number == LINK_SENT:
            if mtype == "SET_POSITION_TARGET_LOCAL_NED":
                sent.append((rec.time_us / 1e6, float(msg.yaw), float(msg.vx), float(msg.vy)))
            continue
        if rec.link_number not in (LINK_AUTOPILOT, LINK_RANGE):
            continue
        is_source_range = mtype == "DISTANCE_SENSOR" and (
            msg.get_srcSystem(), msg.get_srcComponent(), msg.id) == (
            source.system_id, source.component_id, source.sensor_id)
        if mtype == "DISTANCE_SENSOR":
            if is_source_range:
                report.range_records += 1
                stamps.append((rec.time_us / 1e6, msg.time_boot_ms / 1000.0))
                if report.first_range_time_s is None:
                    report.first_range_time_s = msg.time_boot_ms / 1000.0
            else:
                report.other_distance_sensors += 1
        ev = filt.classify(msg)
        if isinstance(ev, PositionEvent):
            # as the service: a reset (reboot or accepted origin jump) starts a new history
            history.add(ev.sample, reset=ev.reset)
            report.positions += 1
            report.positions_track.append((ev.sample.time_s, ev.sample.north, ev.sample.east))
        elif isinstance(ev, RangeEvent):
            report.ranges_valid += 1
            report.steps.append(_step(tracker, history, ev.measurement, reject))
        elif isinstance(ev, Rejected) and is_source_range:
            reject(ev.reason)

    report.clock = boot_clock(stamps)
    a, b = report.clock
    report.setpoints = [Setpoint(w, a + b * w, yaw, vn, ve) for w, yaw, vn, ve in sent]
    for reason, n in tracker.rejections_by_reason.items():
        rejections[reason] = rejections.get(reason, 0) + n
    report.rejections = rejections
    report.ranges_replayed = sum(1 for s in report.steps if s.observer is not None)
    report.ranges_accepted = tracker.accepted
    report.reinitialisations = tracker.reinitialisations
    report.final_estimate = tracker.estimate()
    report.logged_estimates = len(report.logged)
    report.logged_decisions = len(report.decisions)
    compared, report.max_diff_m, report.final_diff_m = compare_logged(report.steps, report.logged)
    report.compared_estimates = compared
    if truth is not None and report.first_range_time_s is not None:
        rows = truth if isinstance(truth, list) else load_truth(truth)
        report.truth = compare_truth(report.steps, report.first_range_time_s, rows)
    return report


def boot_clock(stamps: list[tuple[float, float]]) -> tuple[float, float]:
    """(a, b) with boot_s ~ a + b * wall_s, least squares over (wall, boot) pairs.

    The autopilot's boot clock may run at another rate than the wall clock (1.5 % slower in
    the PX4 recording), so an offset alone drifts by about a second a minute. With fewer than
    2 s of pairs the rate is taken as 1.
    """
    if not stamps:
        return (0.0, 1.0)
    w0, s0 = stamps[0]
    if stamps[-1][0] - w0 < 2.0:
        return (s0 - w0, 1.0)
    n = len(stamps)
    mw = sum(w - w0 for w, _ in stamps) / n
    ms = sum(s - s0 for _, s in stamps) / n
    cov = sum((w - w0 - mw) * (s - s0 - ms) for w, s in stamps)
    var = sum((w - w0 - mw) ** 2 for w, _ in stamps)
    b = cov / var
    # boot = s0 + ms + b * (wall - w0 - mw)
    return (s0 + ms - b * (w0 + mw), b)


def _use_covariance(app: AppConfig) -> bool:
    return bool(getattr(app.range_source, "use_covariance", MessageFilter.use_covariance))


def _step(tracker: TargetModelSet, history: PoseHistory, m: RangeMeasurement, reject: Any) -> ReplayStep:
    sigma = tracker.config.sigma_r if m.sigma_m is None else m.sigma_m
    pos = history.at(m.time_s)
    if pos is None:
        reject(NO_POSITION)
        return ReplayStep(m.time_s, m.range_m, sigma, None, False, tracker.estimate(), None)
    prior = tracker.estimate_at(m.time_s)  # both models have every range before this one (below)
    # the full NED position at the range's time: the tracker models the slant range
    upd = tracker.process(m, (pos.north, pos.east, pos.down))
    tracker.catch_up()  # as the service's refresh: it logs the estimate with the range in both models
    est = None if upd.estimate is None else tracker.estimate()
    return ReplayStep(m.time_s, m.range_m, sigma, (pos.north, pos.east), upd.accepted, est, prior,
                      observer_down=pos.down)


# --- the command ------------------------------------------------------------------------------


def summary(r: ReplayReport) -> str:
    lines = [f"{r.path}: range source {r.range_source}"]
    lines.append(f"  ranges: {r.range_records} records, {r.ranges_valid} valid, "
                 f"{r.ranges_replayed} replayed, {r.ranges_accepted} accepted by the tracker; "
                 f"{r.reinitialisations} re-initialisation(s)")
    if r.rejections:
        lines.append("  not used: " + ", ".join(f"{k} {v}" for k, v in sorted(r.rejections.items())))
    if r.other_distance_sensors:
        lines.append(f"  ignored {r.other_distance_sensors} DISTANCE_SENSOR from other sources "
                     f"(e.g. the vehicle's own rangefinder)")
    lines.append(f"  positions: {r.positions} LOCAL_POSITION_NED")
    est = r.final_estimate
    if est is not None:
        lines.append(f"  final estimate at t={est.time_s:.2f} s: north {est.position[0]:.2f} m, "
                     f"east {est.position[1]:.2f} m, 1-sigma {est.position_sigma_m:.2f} m")
    if r.logged_estimates:
        lines.append(f"  vs the {r.logged_estimates} logged estimates (RL_EST, "
                     f"{r.compared_estimates} compared): max difference {_fmt(r.max_diff_m)} m, "
                     f"final {_fmt(r.final_diff_m)} m")
    else:
        lines.append("  no logged estimates (RL_EST) in this tlog: nothing to compare with")
    if r.truth is not None:
        tr = r.truth
        marks = [(t, tr.at(t)) for t in (5.0, 10.0, 20.0, 30.0, 45.0, 60.0) if t <= (tr.times_s or [0])[-1]]
        marks_text = ", ".join(f"t={t:.0f} s {e:.2f} m" for t, e in marks if e is not None)
        lines.append(f"  error vs truth: {marks_text}")
        settled = tr.settled_below(5.0)
        lines.append(f"  final {tr.final_error_m:.2f} m; last {TAIL_S:.0f} s mean "
                     f"{tr.tail_mean_error_m:.2f} m, max {tr.tail_max_error_m:.2f} m; below 5 m from "
                     f"{'never' if settled is None else f't={settled:.1f} s'}; "
                     f"observer vs truth vehicle max {tr.observer_mismatch_max_m:.2f} m")
    return "\n".join(lines)


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("tlog", metavar="FILE.tlog",
                        help="a tlog written by the service (or any MAVProxy tlog)")
    parser.add_argument("--config", metavar="FILE",
                        help="the service's YAML config (range source ids, estimator); default: defaults")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", dest="overrides",
                        help="override a config key, e.g. estimator.q=0.001 (YAML value; repeatable)")
    parser.add_argument("--truth", metavar="FILE",
                        help="truth to report the error against: the fixtures' CSV (t, vn, ve, tn, te, "
                             "mode, optionally tb = boot time s to align by, vd = vehicle down m) or "
                             "the SITL stub's --truth file (CSV or JSON lines)")
    parser.add_argument("--ignore-covariance", action="store_true",
                        help="ignore DISTANCE_SENSOR.covariance and use estimator.sigma_r (the shared "
                             "recordings' radio fills it with something that is not its noise)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")


def load_config(path: str | None, overrides: list[str] | tuple[str, ...] = ()) -> AppConfig:
    """The service config (or the defaults) with SECTION.KEY=VALUE overrides; ConfigError names the key."""
    data = {} if path is None else load_yaml(path)
    for item in overrides:
        apply_override(data, item)
    return from_mapping(AppConfig, data)


def run(args: argparse.Namespace) -> int:
    try:
        app = load_config(args.config, args.overrides)
    except ConfigError as exc:
        print(f"rangeloc-mav replay: {args.config or 'config'}: {exc}", file=sys.stderr)
        return EXIT_USER
    if not Path(args.tlog).is_file():
        print(f"rangeloc-mav replay: {args.tlog}: no such file", file=sys.stderr)
        return EXIT_USER
    try:
        truth = load_truth(args.truth) if args.truth else None
    except (OSError, ValueError) as exc:
        print(f"rangeloc-mav replay: {exc}", file=sys.stderr)
        return EXIT_USER
    report = replay_tlog(args.tlog, app_config=app, truth=truth,
                         use_covariance=False if args.ignore_covariance else None)
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        print(summary(report))
    return 0
