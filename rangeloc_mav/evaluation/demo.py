"""`rangeloc-mav demo`: the SITL stub and the service as two processes over UDP loopback, flown by a pilot.

    rangeloc-mav demo [--duration S] [--speedup K] [--autopilot px4|ardupilot] [--port P] [--out DIR]
                      [--json] [--scenario FILE]

The stub gets two links: one to the service (listening on udpin:127.0.0.1:P) and one to this
process, which acts as the ground station (system 255) and engages the way a pilot would:
PX4: DO_SET_MODE OFFBOARD (refused until the service streams its hold setpoints), then arm;
ArduPilot: GUIDED, arm and take off at once. The service itself runs its default
`engagement: wait_for_pilot`. The scenario (default: config/scenarios/ring-start.yaml, slant ranges
from 15 m) supplies the vehicle limits: its `guidance` section (speed, turn rate, period) and observer
altitude override the service config, so the law flies what the simulated vehicle can do.
The estimator starts from ranges alone (`init: ring`): the service has no prior on the target.

A tool, not part of the service: it lives beside the other tools (evaluation/) because it starts the
stub (rangeloc_sim) and plots (tlog_plot); service/ and mavlink/ import neither.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import csv
import itertools
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from rangeloc_sim.testing import free_udp_port, stop_process

from rangeloc_mav.resources import config_file

DEFAULT_SCENARIO = config_file("scenarios", "ring-start.yaml")  # slant ranges from 15 m
DEFAULT_CONFIG = config_file("rangeloc-mav.yaml")
GCS_SYSTEM, GCS_COMPONENT = 255, 190
STOP_TIMEOUT_S = 3.0  # SIGTERM -> exit before SIGKILL (the service's goal is 2 s)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=30.0, help="flight after engaging, s of vehicle time")
    p.add_argument("--speedup", type=float, default=5.0, help="vehicle time runs K x real time (default 5)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--port", type=int, default=14540, help="UDP port the service listens on (default 14540)")
    p.add_argument("--out", default="demo-out", help="directory for the tlog, plots, logs (default demo-out)")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last line")
    p.add_argument("--scenario", default=str(DEFAULT_SCENARIO),
                   help="stub scenario (default ring-start.yaml: slant ranges from 15 m)")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="service config to start from")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink",
                   help="the service's link implementation (default pymavlink; docs/mavsdk.md)")


# --- the pilot / ground station -------------------------------------------------------------------


class Pilot(asyncio.DatagramProtocol):
    """A ground station on its own stub link: heartbeats at 1 Hz, engages once, never again."""

    def __init__(self, flavour: str, speedup: float, takeoff_altitude: float, system_id: int = 1) -> None:
        from rangeloc_mav.mavlink.codec import MavCodec

        self.codec = MavCodec(GCS_SYSTEM, GCS_COMPONENT)
        self.flavour = flavour
        self.speedup = speedup
        self.takeoff_altitude = takeoff_altitude
        self.system_id = system_id
        self.transport: asyncio.DatagramTransport | None = None
        self.peer: Any = None
        self.mode_ours = False
        self.armed = False
        self.mode_name = ""
        self.engaged_at: float | None = None  # loop time
        self.altitude = 0.0
        self.position_seen = False
        self.texts: list[str] = []
        # Vehicle time as heard on this link (time_boot_ms), summed over reboots: what --duration counts
        self.vehicle_s: float | None = None
        self.engaged_vehicle_s: float | None = None
        self._last_boot_s: float | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: Any) -> None:
        from rangeloc_mav.mavlink import messages as mm

        self.peer = addr
        for msg in self.codec.decode(data):
            t = msg.get_type()
            boot_ms = getattr(msg, "time_boot_ms", None)
            if isinstance(boot_ms, int):
                self._vehicle_clock(boot_ms / 1000.0)
            if t == "HEARTBEAT":
                st = mm.vehicle_status_from_heartbeat(msg, self.system_id)
                if st is not None:
                    self.mode_ours, self.armed = mm.is_offboard_mode(st), st.armed
                    self.mode_name = st.mode_name
            elif t == "LOCAL_POSITION_NED":
                self.altitude = -float(msg.z)
                self.position_seen = True
            elif t == "STATUSTEXT":
                self.texts.append(str(msg.text))

    def _vehicle_clock(self, boot_s: float) -> None:
        last = self._last_boot_s
        if last is None:
            self.vehicle_s = boot_s
        elif boot_s >= last:
            self.vehicle_s = (self.vehicle_s or 0.0) + boot_s - last
        elif boot_s < last - 1.0:  # a reboot: a new boot clock from about zero
            self.vehicle_s = (self.vehicle_s or 0.0) + boot_s
        else:
            return  # a message stamped a little earlier than the last one: keep the clock monotonic
        self._last_boot_s = boot_s

    def flown_s(self) -> float | None:
        """Vehicle time since engaging, as heard on this link (None: no time_boot_ms heard)."""
        if self.vehicle_s is None or self.engaged_vehicle_s is None:
            return None
        return self.vehicle_s - self.engaged_vehicle_s

    def send(self, msg: Any) -> None:
        if self.transport is not None and self.peer is not None:
            self.transport.sendto(self.codec.encode(msg), self.peer)

    async def fly(self, airborne_altitude: float) -> None:
        """Engage like a pilot: once; returns when engaged, armed and airborne-ish."""
        from rangeloc_mav.mavlink import messages as mm

        period = 1.0 / self.speedup
        hb = _gcs_heartbeat()
        while True:
            self.send(hb)
            if not self.position_seen:  # ArduPilot sends a link nothing it did not ask for
                self.send(mm.message_interval_command(mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 5.0,
                                                      self.system_id))
            if not self.mode_ours:
                self.send(mm.offboard_mode_command(self.flavour, self.system_id))  # type: ignore[arg-type]
            elif not self.armed:
                self.send(mm.arm_command(self.system_id))
                if self.flavour == "ardupilot":  # it disarms on the ground unless it takes off at once
                    self._takeoff()
            elif self.flavour == "ardupilot" and self.altitude < 0.5:
                self._takeoff()
            elif self.engaged_at is None:
                self.engaged_at = asyncio.get_running_loop().time()
                self.engaged_vehicle_s = self.vehicle_s
                return
            await asyncio.sleep(period)

    def _takeoff(self) -> None:
        from rangeloc_mav.mavlink import messages as mm

        self.send(mm.takeoff_command("ardupilot", self.system_id, altitude_m=self.takeoff_altitude))

    async def heartbeats(self) -> None:
        hb = _gcs_heartbeat()
        while True:
            self.send(hb)
            await asyncio.sleep(1.0 / self.speedup)


# --- processes ------------------------------------------------------------------------------------


def _gcs_heartbeat() -> Any:
    gcs, invalid = mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID
    return mavlink2.MAVLink_heartbeat_message(gcs, invalid, 0, 0, 4, 3)


def service_config(
    base: Path, scenario: dict[str, Any], port: int, speedup: float, out: Path
) -> dict[str, Any]:
    """The demo's service config: the example config, the scenario's vehicle limits, loopback, the out dir."""
    cfg: dict[str, Any] = yaml.safe_load(base.read_text()) if base.exists() else {}
    cfg = cfg or {}
    cfg["link"] = {**cfg.get("link", {}), "url": f"udpin:127.0.0.1:{port}"}
    cfg["time_scale"] = speedup
    cfg["logging"] = {**cfg.get("logging", {}), "tlog_dir": str(out)}
    g = dict(cfg.get("guidance", {}))
    for key in ("speed", "max_turn_rate", "period"):
        if key in scenario.get("guidance", {}):
            g[key] = scenario["guidance"][key]
    alt = scenario.get("observer", {}).get("altitude")
    if alt is not None:
        g["altitude"] = max(float(alt), 5.0)
    cfg["guidance"] = g
    geometry = (scenario.get("sensor") or {}).get("geometry")
    if geometry is not None:  # the stub's radio: slant (the default), or the paper's plane
        cfg["estimator"] = {**cfg.get("estimator", {}), "range_geometry": geometry}
    # The paper's target drifts at 5.8 m/s and the observer follows it: a wider fence than the
    # example's 300 m, so that the demo shows tracking rather than the geofence hold.
    cfg["safety"] = {**cfg.get("safety", {}), "geofence_radius": 1000.0}
    return cfg


def _wait_ready(log_path: Path, p: subprocess.Popen[bytes], timeout: float = 30.0) -> None:
    """Until the service logs that its link is open (imports take seconds on a small computer)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and p.poll() is None:
        if b" ready: " in log_path.read_bytes():
            return
        time.sleep(0.05)


# --- analysis -------------------------------------------------------------------------------------


def read_truth(path: Path) -> list[dict[str, float]]:
    rows: list[dict[str, float]] = []
    with path.open() as f:
        for r in csv.DictReader(f):
            with contextlib.suppress(ValueError, KeyError):
                rows.append({k: float(r[k]) for k in ("t", "north", "east", "target_north", "target_east")})
    return rows


def analyse_tlog(tlog: Path, truth: Path | None = None) -> dict[str, Any]:
    """What a tlog alone says about a flight (read with mavutil, as any tool would)."""
    from pymavlink import mavutil

    from rangeloc_mav.guidance.law import wrap_angle
    from rangeloc_mav.mavlink import messages as mm

    counts: dict[str, int] = {}
    estimates: list[Any] = []
    decisions: list[Any] = []
    states: list[str] = []
    setpoints: list[Any] = []
    conn = mavutil.mavlink_connection(str(tlog))
    try:
        while True:
            msg = conn.recv_match()
            if msg is None:
                break
            t = msg.get_type()
            counts[t] = counts.get(t, 0) + 1
            if t == "DEBUG_FLOAT_ARRAY":
                e = mm.decode_estimate_record(msg)
                if e is not None:
                    estimates.append(e)
                d = mm.decode_decision_record(msg)
                if d is not None:
                    decisions.append(d)
            elif t == "STATUSTEXT":
                s = mm.decode_state_record(msg)
                if s is not None:
                    states.append(s)
            elif t == "SET_POSITION_TARGET_LOCAL_NED":
                setpoints.append(msg)
    finally:
        conn.close()
    rate = 0.0
    for a, b in itertools.pairwise(decisions):
        dt = b.time_s - a.time_s
        if dt > 0 and math.isfinite(a.heading) and math.isfinite(b.heading):
            rate = max(rate, abs(wrap_angle(b.heading - a.heading)) / dt)
    out: dict[str, Any] = {
        "tlog": str(tlog),
        "message_counts": counts,
        "estimates": len(estimates),
        "decisions": len(decisions),
        "states": states,
        "setpoints_in_tlog": len(setpoints),
        "max_abs_turn_rate_rad_s": rate,
        "final_error_m": None,
        "final_sigma_m": estimates[-1].position_sigma_m if estimates else None,
    }
    if truth is not None and truth.exists() and estimates:
        rows = read_truth(truth)
        est = estimates[-1]
        if rows:
            row = min(rows, key=lambda r: abs(r["t"] - est.time_s))
            out["final_error_m"] = math.hypot(est.position[0] - row["target_north"],
                                              est.position[1] - row["target_east"])
            out["final_time_s"] = est.time_s
    return out


# --- the demo -------------------------------------------------------------------------------------


async def _fly(args: argparse.Namespace, pilot: Pilot, gcs_port: int, service: subprocess.Popen[bytes],
               stub: subprocess.Popen[bytes], airborne: float) -> str:
    loop = asyncio.get_running_loop()
    await loop.create_datagram_endpoint(lambda: pilot, local_addr=("127.0.0.1", gcs_port))
    engage_timeout = 60.0 / args.speedup + 10.0
    try:
        await asyncio.wait_for(pilot.fly(airborne), engage_timeout)
    except TimeoutError:
        return f"not engaged within {engage_timeout:.0f} s (mode {pilot.mode_name or 'unknown'})"
    hb = asyncio.create_task(pilot.heartbeats())
    # --duration is vehicle time: counted on the stub's clock as heard, since a stub that cannot keep
    # up (a busy machine) lets vehicle time fall behind K x wall time. Bounded in wall time all the same.
    nominal = args.duration / args.speedup
    start = loop.time()
    bound = start + 4.0 * nominal + 30.0
    outcome = "flown"
    while True:
        if service.poll() is not None or stub.poll() is not None:
            break
        flown = pilot.flown_s()
        if flown is None and pilot.engaged_vehicle_s is None and loop.time() >= start + nominal:
            break  # no time_boot_ms on this link at all: wall time x speed-up is all there is
        if flown is not None and flown >= args.duration:
            break
        if loop.time() >= bound:
            outcome = (f"flew {flown or 0.0:.1f} of {args.duration:g} s of vehicle time in "
                       f"{loop.time() - start:.0f} s")
            break
        await asyncio.sleep(0.05)
    hb.cancel()
    if pilot.transport is not None:
        pilot.transport.close()
    return outcome


def run(args: argparse.Namespace) -> int:
    from rangeloc_sim.scenario import ScenarioError, load_scenario

    try:
        load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"rangeloc-mav demo: {exc}", file=sys.stderr)
        return 2
    result = fly(args)
    if not args.json:
        result.pop("message_counts", None)
    _print_human(result)
    if args.json:
        print(json.dumps(result, default=str))
    ok = result["outcome"] == "flown" and result["service_exit_code"] == 0 and result["tlog"] is not None
    return 0 if ok else 1


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out.get(k) or {}, v) if isinstance(v, dict) else v
    return out


def fly(args: argparse.Namespace) -> dict[str, Any]:
    """One demo flight; returns the summary (tests call this with extra `config_overrides`)."""
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    scenario = yaml.safe_load(Path(args.scenario).read_text()) or {}
    cfg = service_config(Path(args.config), scenario, args.port, args.speedup, out)
    cfg["backend"] = getattr(args, "backend", None) or cfg.get("backend", "pymavlink")
    cfg = _merge(cfg, getattr(args, "config_overrides", None) or {})
    cfg_path = out / "service.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    for old in out.glob("*.tlog"):
        old.unlink()
    gcs_port = free_udp_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("NOTIFY_SOCKET", None)
    summary_json = out / "service-summary.json"
    truth = out / "truth.csv"
    with (out / "service.log").open("wb") as slog, (out / "stub.log").open("wb") as stlog:
        service = subprocess.Popen(
            [sys.executable, "-m", "rangeloc_mav.cli", "run", "--config", str(cfg_path),
             "--summary-json", str(summary_json)], stdout=slog, stderr=subprocess.STDOUT, env=env)
        _wait_ready(out / "service.log", service)  # the stub's first datagrams must find it listening
        stub = subprocess.Popen(
            [sys.executable, "-m", "rangeloc_sim.stub", "--scenario", str(args.scenario), "--autopilot",
             args.autopilot, "--connect", f"udpout:127.0.0.1:{args.port}", "--connect",
             f"udpout:127.0.0.1:{gcs_port}", "--speedup", str(args.speedup), "--truth", str(truth),
             "--seed", str(args.seed)], stdout=stlog, stderr=subprocess.STDOUT, env=env)
        pilot = Pilot(args.autopilot, args.speedup, float(cfg["guidance"].get("altitude", 15.0)))
        try:
            outcome = asyncio.run(_fly(args, pilot, gcs_port, service, stub, 1.0))
        finally:
            service_exit_s = stop_process(service, STOP_TIMEOUT_S)
            stop_process(stub, STOP_TIMEOUT_S)
    service_code = service.returncode
    tlogs = sorted(out.glob("*.tlog"))
    result: dict[str, Any] = {"outcome": outcome, "autopilot": args.autopilot, "scenario": str(args.scenario),
                              "speedup": args.speedup, "service_exit_code": service_code,
                              "service_exit_s": round(service_exit_s, 3)}
    counters: dict[str, Any] = {}
    if summary_json.exists():
        counters = json.loads(summary_json.read_text())
    if tlogs:
        result.update(analyse_tlog(tlogs[-1], truth))
        result["tlog"] = str(tlogs[-1])
    else:
        result["tlog"] = None
    result["setpoints_sent"] = counters.get("setpoints_sent")
    result["ranges_accepted"] = counters.get("ranges_accepted")
    result["ranges_rejected"] = counters.get("ranges_rejected")
    result["ranges_rejected_by_reason"] = counters.get("ranges_rejected_by_reason")
    result["dropped_frames"] = counters.get("dropped_frames")
    states = [s for s in result.get("states", []) if s != "stopped"]
    result["state"] = states[-1] if states else counters.get("state")
    result["plots"] = [] if args.no_plots else _plots(result.get("tlog"), out, cfg_path, truth)
    result["truth"] = str(truth)
    result["service_log"] = str(out / "service.log")
    return result


def _plots(tlog: str | None, out: Path, config: Path | None = None, truth: Path | None = None) -> list[str]:
    """The flight's figures: the service config gives the turn-rate limit line and the range source ids;
    the stub's truth file (when written) the target's true track."""
    if tlog is None:
        return []
    try:
        from rangeloc_mav.config import load_app_config
        from rangeloc_mav.evaluation.tlog_plot import plot_tlog  # written by another engineer
    except ImportError:
        return []
    try:
        app = load_app_config(config) if config is not None else None
        has_truth = truth is not None and truth.exists() and truth.stat().st_size > 0
        return [str(p) for p in plot_tlog(Path(tlog), out, app_config=app,
                                          truth=truth if has_truth else None)]
    except Exception as exc:  # a plot must not fail the flight's summary
        print(f"rangeloc-mav demo: plotting failed: {exc}", file=sys.stderr)
        return []


def _print_human(r: dict[str, Any]) -> None:
    err = r.get("final_error_m")
    lines = [
        f"rangeloc-mav demo: {r['autopilot']} stub, scenario {Path(r['scenario']).stem}, {r['speedup']:g}x: "
        f"{r['outcome']}",
        f"  final state        {r.get('state')}",
        f"  final error        {'n/a' if err is None else f'{err:.2f} m'} (estimate vs truth)",
        f"  ranges             {r.get('ranges_accepted')} accepted, {r.get('ranges_rejected')} rejected",
        f"  setpoints sent     {r.get('setpoints_sent')}",
        f"  max turn rate      {r.get('max_abs_turn_rate_rad_s', 0.0):.3f} rad/s (commanded headings)",
        f"  service exit       code {r.get('service_exit_code')} in {r.get('service_exit_s')} s",
        f"  tlog               {r.get('tlog')}",
    ]
    if r.get("plots"):
        lines.append(f"  plots              {', '.join(r['plots'])}")
    print("\n".join(lines), flush=True)
