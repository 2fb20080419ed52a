"""`rangeloc-mav bench [--json FILE] [--quick]`: the performance figures, measured side by side in one run.

In this process, one after another:
  - guidance: `measure_guidance` (optimal_heading vs PSO vs brute force, us per decision);
  - plan: `measure_plan` (one `plan` decision, timed alone, p50/p99 over the decisions closed-loop
    runs of ring-start.yaml pose while the ring bank's hypotheses are planned over; paper.yaml's in
    the details);
  - EKF: `measure_ekf` (RangeEKF predict + gate + update, us per step);
  - offline loop: `run_monte_carlo` on config/scenarios/paper.yaml, steps per second of wall time
    with this process pinned to one CPU (the time includes the PCRLB the Monte Carlo computes).
Then the service runs as its own process (`python -m rangeloc_mav.cli run --config <temp config>`,
a udpin link on a free 127.0.0.1 port, tlog into a temp dir, auto_engage, flying `plan`) and this process is
its PX4 autopilot peer on a blocking UDP socket: HEARTBEAT (OFFBOARD, armed) at 1 Hz,
LOCAL_POSITION_NED and DISTANCE_SENSOR (the range source's ids) of an observer circling a target.
  - e2e: each DISTANCE_SENSOR send (50 Hz, LOCAL_POSITION_NED of the same instant just before it)
    is timed to the arrival of the SET_POSITION_TARGET_LOCAL_NED it causes. The streamer sends a
    setpoint at once on each new guidance command and re-sends the last one only after a whole
    stream period (100 ms) without one, so the match is the first setpoint after the send that
    differs from the one before or is stamped (time_boot_ms, the service's clock) less than 90 ms
    after it. Content alone is not enough: consecutive commands can be equal in float32.
    The next range waits for the answer (up to 0.5 s, then it counts as lost, well inside the
    service's 1 s max_data_age), so a slow answer is a slow sample, not a fast match of the next range.
  - e2e loaded: the same while a helper process blasts 5,000 msg/s of ATTITUDE/VFR_HUD from the
    autopilot's ids through the same socket (the service drops other senders undecoded, so the
    load must come from the locked peer's address to cost the service what real telemetry costs).
  - cpu_percent_10hz: the service's CPU time (user + system, psutil) over wall time, percent of one
    core, with ranges at 10 Hz, LOCAL_POSITION_NED 30 Hz, ATTITUDE 50 Hz, HEARTBEAT 1 Hz.
  - rss_mb: the service's peak resident set (VmHWM from /proc, else the largest sample).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import math
import os
import platform
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from rangeloc_sim.testing import free_udp_port, stop_process

from rangeloc_mav.resources import config_file

PAPER_SCENARIO = config_file("scenarios", "paper.yaml")

# key -> (comparison, limit); goals from issue 10, "on this machine".
GOALS: dict[str, tuple[str, float]] = {
    "heading_us": ("<=", 8.0),
    "plan_p99_us": ("<=", 2000.0),  # issue 17
    "pso_ratio": (">=", 200.0),
    "ekf_us": ("<=", 50.0),
    "e2e_p99_ms": ("<=", 2.0),
    "e2e_p99_loaded_ms": ("<=", 5.0),
    "cpu_percent_10hz": ("<=", 10.0),  # flying `plan` (issue 17; issue 10's 5% was analytic's)
    "rss_mb": ("<=", 150.0),
}
# key -> (label, unit) in table order; every one is a finite number in the JSON.
KEYS: dict[str, tuple[str, str]] = {
    "heading_us": ("optimal_heading per decision (median)", "us"),
    "pso_us": ("PSO 30x60 per decision (median)", "us"),
    "brute_us": ("brute force 100,001 per decision (median)", "us"),
    "plan_p50_us": ("plan per decision during a ring start, p50", "us"),
    "plan_p99_us": ("plan per decision during a ring start, p99", "us"),
    "pso_ratio": ("PSO / optimal_heading", "x"),
    "ekf_us": ("EKF predict + gate + update (median)", "us"),
    "sim_steps_per_s": ("offline closed loop, one core", "steps/s"),
    "e2e_p50_ms": ("DISTANCE_SENSOR -> setpoint, p50", "ms"),
    "e2e_p99_ms": ("DISTANCE_SENSOR -> setpoint, p99", "ms"),
    "e2e_max_ms": ("DISTANCE_SENSOR -> setpoint, max", "ms"),
    "e2e_p99_loaded_ms": ("same, p99 with 5,000 msg/s telemetry", "ms"),
    "cpu_percent_10hz": ("service CPU at 10 Hz ranges, flying plan (% of a core)", "%"),
    "rss_mb": ("service peak resident memory", "MB"),
}

AUTOPILOT = (1, 1)  # PX4 system / component
RADIO = (1, 158)  # the range source (config range_source defaults: component 158, sensor 7)
SENSOR_ID = 7
ALTITUDE_M = 15.0  # the guidance altitude: the peer flies at it so that the service never "climbs"
ORBIT_R_M, ORBIT_V_M_S = 40.0, 8.0
TARGET = (12.0, -6.0)  # m NED, off the orbit's centre so that the range varies
RANGE_SIGMA_M = 1.0
LOST_AFTER_S = 0.5  # a range whose setpoint has not come back by then is lost
RESEND_MS = 90  # a setpoint stamped this long after the previous one may be the streamer's re-send
LOAD_MSG_PER_S = 5000
SERVICE_STRATEGY = "plan"  # the costliest strategy: the e2e goals must hold with it (issue 17)


@dataclass(frozen=True)
class Plan:
    """How much of everything one run measures (`--quick` for the test)."""

    guidance_repeats: int
    guidance_geometries: int
    guidance_reference: int
    ekf_repeats: int
    ekf_steps: int
    sim_runs: int
    plan_runs: int
    e2e_samples: int
    e2e_loaded_samples: int
    cpu_seconds: float


FULL = Plan(7, 400, 20, 7, 2000, 20, 4, 2000, 2000, 10.0)
QUICK = Plan(3, 100, 4, 3, 300, 2, 1, 150, 150, 2.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE",
                        help="also write every figure, the goals and the machine as JSON")
    parser.add_argument("--quick", action="store_true", help="small counts (a smoke run, figures are rough)")


def run(args: argparse.Namespace) -> int:
    try:
        import psutil  # noqa: F401  (the service's memory and CPU figures)
    except ImportError:
        print("rangeloc-mav bench: needs psutil, which a plain install leaves out: "
              "pip install 'rangeloc-mav[bench]' (or pip install psutil)", file=sys.stderr)
        return 2
    plan = QUICK if args.quick else FULL
    started = datetime.datetime.now(datetime.UTC)
    try:
        results, extra = measure_all(plan, progress=_say)
    except BenchError as exc:
        print(f"rangeloc-mav bench: {exc}", file=sys.stderr)
        return 1
    report: dict[str, Any] = {k: results[k] for k in KEYS}
    report["goals"] = goals_report(results)
    report["machine"] = machine_info()
    report["date"] = started.isoformat(timespec="seconds")
    report["command"] = "rangeloc-mav bench" + (" --quick" if args.quick else "") + (
        f" --json {args.json}" if args.json else "")
    report["plan"] = plan.__dict__
    report["details"] = extra
    print(format_table(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return 0


def _say(text: str) -> None:
    print(f"bench: {text}", file=sys.stderr, flush=True)


class BenchError(RuntimeError):
    """A measurement could not be made (the service did not start, did not answer, ...)."""


# --- the in-process figures ---------------------------------------------------------------------


def measure_sim(runs: int) -> dict[str, float]:
    """Offline closed-loop steps per second of wall time on one CPU (paper.yaml, analytic law)."""
    from rangeloc_sim.scenario import load_scenario

    from rangeloc_mav.evaluation.closed_loop import run_monte_carlo

    scenario = load_scenario(PAPER_SCENARIO)
    with _one_cpu():
        run_monte_carlo(scenario, "analytic", runs=1, seed=99)  # imports and caches outside the timing
        t0 = time.perf_counter()
        run_monte_carlo(scenario, "analytic", runs=runs, seed=0)
        wall = time.perf_counter() - t0
    steps = runs * scenario.steps
    return {"sim_steps_per_s": steps / wall, "sim_steps": float(steps), "sim_wall_s": wall}


@contextlib.contextmanager
def _one_cpu() -> Iterator[None]:
    """Pin this process to the CPU it is on (Linux), so that 'one core' is what is measured."""
    if not hasattr(os, "sched_setaffinity"):
        yield
        return
    before = os.sched_getaffinity(0)
    try:
        cpu = os.sched_getcpu() if hasattr(os, "sched_getcpu") else min(before)
        os.sched_setaffinity(0, {cpu})
    except OSError:
        pass
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, before)


# --- the service as its own process ---------------------------------------------------------------


def service_config(port: int, tlog_dir: Path) -> dict[str, Any]:
    """A config for the measured service: loopback udpin link, PX4, auto_engage, tlog on."""
    return {
        "link": {"url": f"udpin:127.0.0.1:{port}"},
        "range_source": {"component_id": RADIO[1], "sensor_id": SENSOR_ID},
        "autopilot": {"system_id": AUTOPILOT[0], "flavour": "px4"},
        "guidance": {"strategy": SERVICE_STRATEGY, "speed": ORBIT_V_M_S, "setpoint_rate": 10.0,
                     "altitude": ALTITUDE_M},
        "estimator": {"q": 0.05, "sigma_r": RANGE_SIGMA_M, "init": {"mode": "ring"}},
        "engagement": {"policy": "auto_engage"},  # streams without a pilot (the peer says OFFBOARD)
        "safety": {"geofence_radius": 300.0},
        "logging": {"tlog_dir": str(tlog_dir), "level": "INFO"},
    }


class ServiceProcess:
    """`rangeloc-mav run` in its own process; stop() sends SIGTERM and collects the summary."""

    def __init__(self, workdir: Path) -> None:
        self.port = free_udp_port()
        self.workdir = workdir
        self.config_path = workdir / "bench-service.yaml"
        self.config_path.write_text(yaml.safe_dump(service_config(self.port, workdir / "tlogs")))
        self.summary_path = workdir / "summary.json"
        self.stderr_path = workdir / "service.stderr"
        self.command = [sys.executable, "-m", "rangeloc_mav.cli", "run", "--config", str(self.config_path),
                        "--summary-json", str(self.summary_path)]
        self._stderr = self.stderr_path.open("wb")
        self.proc = subprocess.Popen(self.command, stdin=subprocess.DEVNULL, stdout=self._stderr,
                                     stderr=self._stderr, cwd=workdir)
        import psutil

        self.ps = psutil.Process(self.proc.pid)
        self.rss_max = 0

    def sample_rss(self) -> None:
        with contextlib.suppress(Exception):
            self.rss_max = max(self.rss_max, self.ps.memory_info().rss)

    def cpu_seconds(self) -> float:
        t = self.ps.cpu_times()
        return float(t.user + t.system)

    def peak_rss_bytes(self) -> int:
        """VmHWM (the kernel's high-water mark over the whole life) when readable, else the samples."""
        with contextlib.suppress(OSError, ValueError):
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    return max(self.rss_max, int(line.split()[1]) * 1024)
        return self.rss_max

    def alive(self) -> bool:
        return self.proc.poll() is None

    def exited(self) -> BenchError:
        return BenchError(f"the service exited with {self.proc.returncode}:\n{self.stderr_tail()}")

    def stderr_tail(self, lines: int = 15) -> str:
        self._stderr.flush()
        text = self.stderr_path.read_text(errors="replace").splitlines()
        return "\n".join(text[-lines:])

    def stop(self) -> dict[str, Any]:
        stop_process(self.proc, timeout=10)
        self._stderr.close()
        try:
            return dict(json.loads(self.summary_path.read_text()))
        except (OSError, ValueError):
            return {}


# --- the autopilot peer -----------------------------------------------------------------------------


class AutopilotPeer:
    """A PX4 vehicle in OFFBOARD, armed, circling at the guidance altitude, with a ranging radio.

    Blocking UDP socket connected to the service; every wait has a timeout.
    """

    def __init__(self, port: int, seed: int = 0) -> None:
        from rangeloc_mav.mavlink.codec import MavCodec

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.connect(("127.0.0.1", port))
        self.ap = MavCodec(*AUTOPILOT)
        self.radio = MavCodec(*RADIO)
        self.rx = MavCodec(255, 190)
        self.rng = random.Random(seed)
        self._t0 = time.monotonic()
        self.last_setpoint: tuple[float, float, float, float] | None = None
        self.last_setpoint_ms = -(10**9)  # its time_boot_ms (the service's clock)
        self.setpoints = 0
        self.guidance_setpoints = 0
        self.received = 0
        self.sent_datagrams = 0  # handed to the kernel (the test of the load accounts for each one)

    def close(self) -> None:
        self.sock.close()

    # --- what the vehicle says ---------------------------------------------------------------

    def boot_s(self) -> float:
        return time.monotonic() - self._t0 + 1.0

    def _orbit(self, t: float) -> tuple[float, float, float, float]:
        w = ORBIT_V_M_S / ORBIT_R_M
        n, e = ORBIT_R_M * math.cos(w * t), ORBIT_R_M * math.sin(w * t)
        return n, e, -ORBIT_V_M_S * math.sin(w * t), ORBIT_V_M_S * math.cos(w * t)

    def _send(self, frame: bytes) -> None:
        with contextlib.suppress(ConnectionRefusedError):  # ICMP from before the service bound
            self.sock.send(frame)
            self.sent_datagrams += 1

    def send_heartbeat(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as m

        from rangeloc_mav.mavlink.messages import PX4_MAIN_OFFBOARD, px4_custom_mode

        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_SAFETY_ARMED
        msg = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, base,
                                          px4_custom_mode(PX4_MAIN_OFFBOARD), m.MAV_STATE_ACTIVE, 3)
        self._send(self.ap.encode(msg))

    def send_position(self, t: float) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as m

        n, e, vn, ve = self._orbit(t)
        msg = m.MAVLink_local_position_ned_message(int(t * 1000), n, e, -ALTITUDE_M, vn, ve, 0.0)
        self._send(self.ap.encode(msg))

    def send_attitude(self, t: float) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as m

        _n, _e, vn, ve = self._orbit(t)
        msg = m.MAVLink_attitude_message(int(t * 1000), 0.0, 0.0, math.atan2(ve, vn), 0.0, 0.0, 0.2)
        self._send(self.ap.encode(msg))

    def range_frame(self, t: float) -> bytes:
        from pymavlink.dialects.v20 import ardupilotmega as m

        n, e, _vn, _ve = self._orbit(t)
        r = math.hypot(n - TARGET[0], e - TARGET[1]) + self.rng.gauss(0.0, RANGE_SIGMA_M)
        cm = max(1, min(60000, round(r * 100)))
        msg = m.MAVLink_distance_sensor_message(int(t * 1000), 10, 60000, cm, m.MAV_DISTANCE_SENSOR_UNKNOWN,
                                                SENSOR_ID, m.MAV_SENSOR_ROTATION_NONE, 0)
        return self.radio.encode(msg)

    # --- what comes back ---------------------------------------------------------------------

    def receive(self, timeout: float) -> tuple[int, list[tuple[int, tuple[float, float, float, float]]]]:
        """Wait up to timeout for one datagram: (arrival perf_counter_ns, [(time_boot_ms, setpoint)]).

        (0, []) when nothing came."""
        self.sock.settimeout(max(timeout, 1e-4))
        try:
            data = self.sock.recv(65536)
        except (TimeoutError, ConnectionRefusedError):
            return 0, []
        arrived = time.perf_counter_ns()
        self.received += 1
        out = []
        for msg in self.rx.decode(data):
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                sp = (float(msg.vx), float(msg.vy), float(msg.vz), float(msg.yaw))
                out.append((int(msg.time_boot_ms), sp))
        return arrived, out

    def wait_for_service(self, service: ServiceProcess, timeout_s: float = 30.0) -> None:
        """Heartbeats until the service answers anything (it locks on our heartbeat first)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not service.alive():
                raise service.exited()
            self.send_heartbeat()
            end = time.monotonic() + 0.2
            while time.monotonic() < end:
                if self.receive(end - time.monotonic())[0]:
                    return
        raise BenchError(f"no answer from the service within {timeout_s:g} s:\n{service.stderr_tail()}")

    def drive(
        self,
        service: ServiceProcess,
        *,
        range_hz: float,
        pos_hz: float,
        att_hz: float = 0.0,
        samples: int | None = None,
        seconds: float | None = None,
        until_guidance: int | None = None,
    ) -> dict[str, Any]:
        """Stream the vehicle's messages; stop after `samples` timed ranges, `seconds`, or once
        `until_guidance` ranges in a row were answered by a guidance setpoint (warm-up).

        With pos_hz == range_hz the position of the same instant goes out just before each range.
        Returns latencies_ms (one per answered range) and counts.
        """
        hb_period, range_period = 1.0, 1.0 / range_hz
        pos_period = 1.0 / pos_hz
        att_period = 1.0 / att_hz if att_hz > 0 else math.inf
        paired = pos_hz == range_hz
        now = time.perf_counter()
        t_end = now + seconds if seconds is not None else math.inf
        # bounded whatever happens
        hard_end = now + (seconds or 0.0) + (samples or 0) * range_period * 3 + 30.0
        next_hb, next_range, next_pos, next_att = now, now, now, now
        pending: int | None = None  # perf_counter_ns of the range whose setpoint is awaited
        pending_since = 0.0
        latencies: list[float] = []
        lost = in_a_row = ranges = 0
        while True:
            now = time.perf_counter()
            if now >= t_end or now >= hard_end:
                break
            if samples is not None and len(latencies) + lost >= samples:
                break
            if until_guidance is not None and in_a_row >= until_guidance:
                break
            if pending is not None and now - pending_since > LOST_AFTER_S:
                pending, in_a_row = None, 0
                lost += 1
            if now >= next_hb:
                self.send_heartbeat()
                next_hb += hb_period
                service.sample_rss()
                if not service.alive():
                    raise service.exited()
            if not paired and now >= next_pos:
                self.send_position(self.boot_s())
                next_pos = max(next_pos + pos_period, now - pos_period)
            if now >= next_att:
                self.send_attitude(self.boot_s())
                next_att = max(next_att + att_period, now - att_period)
            if pending is None and now >= next_range:
                t = self.boot_s()
                if paired:
                    self.send_position(t)
                frame = self.range_frame(t)
                sent = time.perf_counter_ns()
                self._send(frame)
                pending, pending_since = sent, time.perf_counter()
                ranges += 1
                # keep the grid; after a stall start again from now rather than bursting
                next_range = max(next_range + range_period, time.perf_counter() - range_period)
            due = min(next_hb, next_att, next_pos if not paired else math.inf,
                      next_range if pending is None else pending_since + LOST_AFTER_S, t_end)
            arrived, sps = self.receive(due - time.perf_counter())
            for ms, sp in sps:
                self.setpoints += 1
                new = sp != self.last_setpoint or ms - self.last_setpoint_ms < RESEND_MS
                self.last_setpoint, self.last_setpoint_ms = sp, ms
                guidance = math.hypot(sp[0], sp[1]) > 0.5 * ORBIT_V_M_S
                self.guidance_setpoints += guidance
                if pending is not None and new:
                    latencies.append((arrived - pending) / 1e6)
                    pending = None
                    in_a_row = in_a_row + 1 if guidance else 0
        if pending is not None:
            lost += 1
        return {"latencies_ms": latencies, "lost": lost, "ranges": ranges}


def _blaster(sock: socket.socket, rate: int, seconds: float) -> subprocess.Popen[bytes]:
    """A helper process sending `rate` msg/s of telemetry through the peer's own socket."""
    code = "import sys; from rangeloc_mav.evaluation.bench import blast_main; blast_main(sys.argv[1:])"
    return subprocess.Popen([sys.executable, "-c", code, str(sock.fileno()), str(rate), str(seconds)],
                            pass_fds=(sock.fileno(),), stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)


def blast_main(argv: list[str]) -> None:
    """(helper process) ATTITUDE and VFR_HUD from the autopilot's ids, paced in 1 ms slots, bounded."""
    from pymavlink.dialects.v20 import ardupilotmega as m

    from rangeloc_mav.mavlink.codec import MavCodec

    fd, rate, seconds = int(argv[0]), int(argv[1]), float(argv[2])
    sock = socket.socket(fileno=fd)
    codec = MavCodec(*AUTOPILOT)
    frames = []
    for i in range(500):  # encoded once: the sender's own cost must not limit the rate
        if i % 2:
            frames.append(codec.encode(m.MAVLink_vfr_hud_message(8.0, 8.0, i % 360, 50, 15.0, 0.0)))
        else:
            frames.append(codec.encode(m.MAVLink_attitude_message(i, 0.01, 0.02, 0.5, 0.0, 0.0, 0.0)))
    stop = False

    def on_term(_sig: int, _frame: Any) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    t0 = time.perf_counter()
    sent = failed = 0
    while not stop:
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds:
            break
        due = int(elapsed * rate) + 1
        while sent < due:  # behind after a stall: catch up, it is still bounded by rate * elapsed
            try:
                sock.send(frames[sent % len(frames)])
            except OSError:  # not handed to the kernel (ENOBUFS, ICMP): never on the wire
                failed += 1
            sent += 1
        time.sleep(0.001)
    elapsed = time.perf_counter() - t0
    print(json.dumps({"sent": sent, "failed": failed, "seconds": elapsed}), flush=True)


def _percentile(values: list[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(values), q)) if values else math.nan


def measure_service(plan: Plan, progress: Any = None) -> tuple[dict[str, float], dict[str, Any]]:
    """e2e latency (idle and loaded), CPU at 10 Hz and peak RSS of one service process."""
    say = progress or (lambda _s: None)
    with tempfile.TemporaryDirectory(prefix="rangeloc-bench-") as tmp:
        service = ServiceProcess(Path(tmp))
        peer = AutopilotPeer(service.port)
        blaster: subprocess.Popen[bytes] | None = None
        try:
            say(f"service pid {service.proc.pid} on udp 127.0.0.1:{service.port}")
            t0 = time.monotonic()
            peer.wait_for_service(service)
            startup_s = time.monotonic() - t0
            say("warm-up: until 50 ranges in a row are answered by guidance setpoints")
            warm = peer.drive(service, range_hz=50, pos_hz=50, seconds=30.0, until_guidance=50)
            if len(warm["latencies_ms"]) < 50:
                raise BenchError(f"no guidance setpoints after 30 s ({peer.setpoints} setpoints):\n"
                                 f"{service.stderr_tail()}")
            say(f"e2e: {plan.e2e_samples} ranges at 50 Hz")
            idle = peer.drive(service, range_hz=50, pos_hz=50, samples=plan.e2e_samples)
            say(f"e2e loaded: {plan.e2e_loaded_samples} ranges at 50 Hz + {LOAD_MSG_PER_S} msg/s telemetry")
            load_s = plan.e2e_loaded_samples / 50.0 * 1.5 + 5.0
            blaster = _blaster(peer.sock, LOAD_MSG_PER_S, load_s)
            peer.drive(service, range_hz=50, pos_hz=50, seconds=0.5)  # let the load settle
            loaded = peer.drive(service, range_hz=50, pos_hz=50, samples=plan.e2e_loaded_samples)
            blaster.send_signal(signal.SIGTERM)
            out, _ = blaster.communicate(timeout=10)
            blast = json.loads(out.decode() or "{}")
            blaster = None
            say(f"cpu: {plan.cpu_seconds:g} s at 10 Hz ranges, 30 Hz position, 50 Hz attitude")
            peer.drive(service, range_hz=10, pos_hz=30, att_hz=50, seconds=1.0)  # settle at the new rates
            c0, w0 = service.cpu_seconds(), time.perf_counter()
            cpu_run = peer.drive(service, range_hz=10, pos_hz=30, att_hz=50, seconds=plan.cpu_seconds)
            c1, w1 = service.cpu_seconds(), time.perf_counter()
            service.sample_rss()
            rss = service.peak_rss_bytes()
        finally:
            if blaster is not None:
                blaster.kill()
                blaster.wait(timeout=5)
            peer.close()
            summary = service.stop()
    lat, lat_l = idle["latencies_ms"], loaded["latencies_ms"]
    if not lat or not lat_l:
        raise BenchError("no e2e samples")
    results = {
        "e2e_p50_ms": _percentile(lat, 50),
        "e2e_p99_ms": _percentile(lat, 99),
        "e2e_max_ms": max(lat),
        "e2e_p99_loaded_ms": _percentile(lat_l, 99),
        "cpu_percent_10hz": 100.0 * (c1 - c0) / (w1 - w0),
        "rss_mb": rss / 1e6,
    }
    details = {
        "service_command": " ".join(service.command),
        "service_startup_s": startup_s,
        "e2e_samples": len(lat),
        "e2e_lost": idle["lost"],
        "e2e_loaded_samples": len(lat_l),
        "e2e_loaded_lost": loaded["lost"],
        # the tracker's ring bank (24 angles x 5 velocities) runs until it collapses, some 10-15 s in:
        # the first 15 s of the idle window (750 samples after a ~1 s warm-up) hold that phase
        "e2e_p99_first_15s_ms": _percentile(lat[:750], 99),
        "e2e_p99_after_15s_ms": _percentile(lat[750:], 99) if len(lat) > 750 else math.nan,
        "e2e_p50_loaded_ms": _percentile(lat_l, 50),
        "e2e_max_loaded_ms": max(lat_l),
        "load_msg_per_s": blast.get("sent", 0) / blast["seconds"] if blast.get("seconds") else math.nan,
        "cpu_phase_ranges": cpu_run["ranges"],
        "service_summary": {k: summary.get(k) for k in (
            "state", "reason", "ranges_accepted", "ranges_rejected", "setpoints_sent", "handler_errors",
            "dropped_frames", "tlog_dropped", "state_changes")},
    }
    return results, details


# --- all of it ------------------------------------------------------------------------------------


def measure_all(plan: Plan, progress: Any = None) -> tuple[dict[str, float], dict[str, Any]]:
    from rangeloc_mav.evaluation.bench_ekf import measure_ekf
    from rangeloc_mav.evaluation.bench_guidance import measure_guidance, measure_plan

    say = progress or (lambda _s: None)
    say("guidance law vs PSO vs brute force")
    g = measure_guidance(plan.guidance_repeats, plan.guidance_geometries, plan.guidance_reference)
    say(f"plan decisions: {plan.plan_runs} runs each of paper.yaml and ring-start.yaml")
    p = measure_plan(plan.plan_runs)
    say("EKF")
    e = measure_ekf(plan.ekf_repeats, plan.ekf_steps)
    say(f"offline closed loop: {plan.sim_runs} runs of paper.yaml")
    s = measure_sim(plan.sim_runs)
    svc, details = measure_service(plan, say)
    results: dict[str, float] = {k: float(g[k]) for k in ("heading_us", "pso_us", "brute_us", "pso_ratio")}
    results["plan_p50_us"], results["plan_p99_us"] = p["plan_ring_p50_us"], p["plan_ring_p99_us"]
    results["ekf_us"] = e["ekf_us"]
    results["sim_steps_per_s"] = s["sim_steps_per_s"]
    results.update(svc)
    details = {"brute_ratio": float(g["brute_ratio"]), "filterpy_us": e.get("filterpy_us"),
               "sim_steps": s["sim_steps"], "sim_wall_s": s["sim_wall_s"], **p, **details}
    return results, details


def goals_report(results: dict[str, float]) -> dict[str, dict[str, Any]]:
    out = {}
    for key, (op, limit) in GOALS.items():
        v = results[key]
        met = bool(v <= limit) if op == "<=" else bool(v >= limit)
        out[key] = {"goal": f"{op} {limit:g}", "met": met and math.isfinite(v)}
    return out


def machine_info() -> dict[str, Any]:
    model = ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_model": model,
        "cpu_count": os.cpu_count(),
        "python": f"{platform.python_implementation()} {platform.python_version()}",
    }
    with contextlib.suppress(OSError):
        info["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    return info


def format_table(report: dict[str, Any]) -> str:
    m = report["machine"]
    lines = [f"rangeloc-mav bench, {report['date']}, {m['machine']} {m['cpu_model']} x{m['cpu_count']}, "
             f"{m['python']}", "",
             f"  {'key':<20} {'value':>10} {'unit':<8} {'goal':<8} {'':<6} what",
             f"  {'-' * 20} {'-' * 10} {'-' * 8} {'-' * 8} {'-' * 6} {'-' * 40}"]
    for key, (label, unit) in KEYS.items():
        v = report[key]
        goal = report["goals"].get(key)
        gtxt, met = (goal["goal"], "ok" if goal["met"] else "MISSED") if goal else ("", "")
        lines.append(f"  {key:<20} {_fmt(v):>10} {unit:<8} {gtxt:<8} {met:<6} {label}")
    d = report["details"]
    lines += ["", f"  e2e samples {d['e2e_samples']} (lost {d['e2e_lost']}), "
                  f"loaded {d['e2e_loaded_samples']} "
                  f"(lost {d['e2e_loaded_lost']}) at {_fmt(d['load_msg_per_s'])} msg/s; loaded p50 "
                  f"{_fmt(d['e2e_p50_loaded_ms'])} ms, max {_fmt(d['e2e_max_loaded_ms'])} ms",
              f"  idle p99 over the first 15 s (ring bank) {_fmt(d['e2e_p99_first_15s_ms'])} ms, "
              + (f"after {_fmt(d['e2e_p99_after_15s_ms'])} ms" if math.isfinite(d["e2e_p99_after_15s_ms"])
                 else "no samples after it (--quick)")
              + f"; the service flies {SERVICE_STRATEGY}",
              f"  plan on paper.yaml (band there: a prior) p50 {_fmt(d['plan_paper_p50_us'])} us, "
              f"p99 {_fmt(d['plan_paper_p99_us'])} us; {d['plan_ring_decisions']:.0f} ring-start "
              "decisions timed"]
    return "\n".join(lines)


def _fmt(v: float) -> str:
    if not isinstance(v, (int, float)) or not math.isfinite(v):
        return str(v)
    a = abs(v)
    return f"{v:.0f}" if a >= 1000 else f"{v:.1f}" if a >= 100 else f"{v:.2f}" if a >= 1 else f"{v:.3f}"
