"""Helpers for the robustness and security tests (no tests here): the service as a real process,
scenario files for the stub, a UDP relay that injects traffic from the autopilot's own address, a
scripted autopilot peer (optionally signed), and tlog reading.

The stub (`StubProcess`, `free_udp_port`) comes from rangeloc_sim.testing and the service config from
the demo's `service_config`, so these tests fly what `rangeloc-mav demo` flies.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import itertools
import json
import math
import os
import selectors
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

import psutil
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from rangeloc_sim.testing import StubProcess, free_udp_port

from rangeloc_mav.evaluation.demo import DEFAULT_CONFIG, service_config
from rangeloc_mav.mavlink.tlog import LINK_SENT, TlogRecord, read_tlog
from rangeloc_mav.mavlink.transport import RCVBUF_BYTES

__all__ = ["REPO", "FakeAutopilot", "ServiceProcess", "StubProcess", "UdpRelay", "flight_config",
           "free_udp_port", "kernel_rcvbuf", "sent_setpoints", "tlog_records", "truth_rows",
           "truth_time", "udp_socket_counters", "wait_for", "wait_vehicle_time", "write_scenario"]

REPO = Path(__file__).resolve().parents[1]
SPEEDUP = 4.0

# A plain tracking flight for the stub: the paper's geometry (observer 20 m/s, 1 rad/s; target 5.83 m/s),
# started in the air so that the estimator and the law run within a second, ranges alone (ring init).
BASE_SCENARIO: dict[str, Any] = {
    "duration": 600, "dt": 0.1,
    "observer": {"position": [20, 50], "heading": 0.0, "altitude": 10, "max_speed": 20, "max_turn_rate": 1.0},
    "target": {"position": [0, 0], "speed": 5.83, "heading": 0.54, "motion": "constant_velocity"},
    "sensor": {"sigma": 1.0, "rate": 10, "min_range": 0.5, "max_range": 600},
    "home": {"latitude": 47.397742, "longitude": 8.545594, "altitude": 488.0},
    "vehicle": {"takeoff_altitude": 10, "start_in_air": True},
    "estimator": {"q": 0.01, "init": {"mode": "ring"}},
    "guidance": {"speed": 20, "max_turn_rate": 1.0, "period": 0.1},
}


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def write_scenario(path: Path, faults: list[dict[str, Any]] | None = None, **over: Any) -> Path:
    sc = _merge(BASE_SCENARIO, over)
    if faults:
        sc["faults"] = faults
    path.write_text(yaml.safe_dump(sc, sort_keys=False))
    return path


def flight_config(port: int, out: Path, *, speedup: float = SPEEDUP, scenario: Path | None = None,
                  **over: Any) -> dict[str, Any]:
    """The demo's service config (example config + scenario limits + loopback + out dir), engaging by
    itself (auto_engage: OFFBOARD, arm) so that no pilot process is needed, plus overrides."""
    sc = yaml.safe_load(scenario.read_text()) if scenario is not None else BASE_SCENARIO
    cfg = service_config(DEFAULT_CONFIG, sc, port, speedup, out)
    cfg = _merge(cfg, {"engagement": {"policy": "auto_engage", "arm": True}})
    return _merge(cfg, over)


def wait_for(pred: Any, timeout: float, what: str, period: float = 0.05) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(period)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def udp_socket_counters(port: int, host: str = "127.0.0.1") -> tuple[int, int] | None:
    """(rx_queue bytes, kernel drops) of the IPv4 UDP socket bound to host:port, from /proc/net/udp.

    rx_queue is what waits in the socket's receive buffer (skb truesize, the unit the kernel compares
    with SO_RCVBUF); drops counts the datagrams the kernel discarded unread because that buffer was
    full, since the socket was created. None when no such socket is open (or /proc is not Linux's).
    """
    want = f"{socket.htonl(int.from_bytes(socket.inet_aton(host), 'big')):08X}:{port:04X}"
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    for line in lines:
        f = line.split()
        if len(f) >= 13 and f[1] == want:
            return int(f[4].split(":")[1], 16), int(f[-1])
    return None


def kernel_rcvbuf(requested: int = RCVBUF_BYTES) -> int:
    """The receive buffer the kernel grants a UDP socket asking for `requested` bytes (the service asks
    for RCVBUF_BYTES; the kernel doubles the request, capped by net.core.rmem_max): the same syscalls on a
    socket of our own give the same answer."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, requested)
        return int(s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


class ServiceProcess:
    """`rangeloc-mav run --config FILE --summary-json FILE` as a subprocess; always ended on exit."""

    def __init__(self, config: dict[str, Any], workdir: Path, wait_ready: bool = True) -> None:
        self.workdir = workdir
        self.config_path = workdir / "service.yaml"
        self.config_path.write_text(yaml.safe_dump(config, sort_keys=False))
        self.summary_path = workdir / "summary.json"
        self.wait_ready = wait_ready
        self.proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> ServiceProcess:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env.pop("NOTIFY_SOCKET", None)
        self._stderr = tempfile.TemporaryFile("w+b")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rangeloc_mav.cli", "run", "--config", str(self.config_path),
             "--summary-json", str(self.summary_path)],
            stdout=self._stderr, stderr=subprocess.STDOUT, env=env, cwd=self.workdir)
        if self.wait_ready:
            try:
                wait_for(lambda: "ready:" in self.log() or self.proc.poll() is not None, 15, "service ready")
            except AssertionError:
                self.kill()
                raise
            if self.proc.poll() is not None:
                raise RuntimeError(f"the service exited: {self.log()}")
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def log(self) -> str:
        """Everything the service printed so far. Read with pread: the service writes through the same
        open file description, so a seek(0) here would move its write offset too, and a line it wrote
        meanwhile would overwrite the start of the log (seen with a service that logged an ERROR per
        tlog record: the first line, the one waited for, was gone)."""
        fd = self._stderr.fileno()
        return os.pread(fd, os.fstat(fd).st_size, 0).decode(errors="replace")

    def rss(self) -> int:
        return int(psutil.Process(self.pid).memory_info().rss)

    def stop(self, timeout: float = 5.0) -> int:
        """SIGTERM and wait (SIGKILL if it hangs); the exit code."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill()
        return int(self.proc.returncode)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def summary(self) -> dict[str, Any]:
        return json.loads(self.summary_path.read_text())

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.kill()


def tlog_records(directory: Path) -> list[TlogRecord]:
    """Every record of every tlog in directory, in file order."""
    out: list[TlogRecord] = []
    for p in sorted(directory.glob("*.tlog")):
        out.extend(read_tlog(p))
    return out


def sent_setpoints(records: list[TlogRecord]) -> list[TlogRecord]:
    return [r for r in records if r.link_number == LINK_SENT
            and r.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


def truth_time(path: Path) -> float:
    """The stub's vehicle time, s: `t` of the last complete row of its truth CSV (flushed once a vehicle
    second), or -1 before it has one. Waiting on this instead of sleeping K-scaled wall time keeps a
    test in vehicle time when a busy machine makes the stub fall behind its speed-up."""
    try:
        with path.open("rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 4096))
            lines = f.read().split(b"\n")
    except OSError:
        return -1.0
    for line in reversed(lines[:-1]):  # the last element is after the final newline (or a partial row)
        with contextlib.suppress(ValueError, IndexError):
            return float(line.split(b",")[0])
    return -1.0


def wait_vehicle_time(truth: Path, t: float, what: str, timeout: float = 60.0) -> None:
    """Until the stub's vehicle time (its truth file) reaches t s; bounded by a generous wall timeout."""
    wait_for(lambda: truth_time(truth) >= t, timeout, f"vehicle time {t:g} s ({what})")


def truth_rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


# --- a relay: the stub talks to the service through it, and it injects from the stub's address ----------


class UdpRelay:
    """stub <-> relay <-> service. The service locks on the relay's service-side socket, so whatever
    `inject()` sends comes from the autopilot's own address (the codec and filter see it, not just the
    peer lock). A thread forwards both ways; inject() may be called from any thread."""

    def __init__(self, service_port: int) -> None:
        self.service_addr = ("127.0.0.1", service_port)
        self.stub_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.stub_side.bind(("127.0.0.1", 0))
        self.svc_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.svc_side.bind(("127.0.0.1", 0))
        for s in (self.stub_side, self.svc_side):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.setblocking(False)
        self.stub_addr: tuple[str, int] | None = None
        self.forwarded_to_service = 0
        self.forwarded_to_stub = 0
        self.injected = 0
        self.setpoint_times: list[float] = []  # arrival of SET_POSITION_TARGET_LOCAL_NED from the service
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @property
    def port(self) -> int:
        return int(self.stub_side.getsockname()[1])

    def __enter__(self) -> UdpRelay:
        self._thread.start()
        return self

    def inject(self, data: bytes) -> None:
        with contextlib.suppress(BlockingIOError):  # loopback buffer full: the datagram is lost, fine
            self.svc_side.sendto(data, self.service_addr)
            self.injected += 1

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.stub_side, selectors.EVENT_READ)
        sel.register(self.svc_side, selectors.EVENT_READ)
        while not self._stop.is_set():
            for key, _ in sel.select(0.05):
                sock = key.fileobj
                while True:
                    try:
                        data, addr = sock.recvfrom(65535)  # type: ignore[union-attr]
                    except (BlockingIOError, OSError):
                        break
                    if sock is self.stub_side:
                        self.stub_addr = addr
                        with contextlib.suppress(OSError):
                            self.svc_side.sendto(data, self.service_addr)
                            self.forwarded_to_service += 1
                    elif self.stub_addr is not None:
                        if len(data) > 10 and data[0] == 0xFD and data[7] == 84 and data[8] == data[9] == 0:
                            self.setpoint_times.append(time.monotonic())
                        with contextlib.suppress(OSError):
                            self.stub_side.sendto(data, self.stub_addr)
                            self.forwarded_to_stub += 1
        sel.close()

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.stub_side.close()
        self.svc_side.close()


# --- a scripted autopilot peer ----------------------------------------------------------------------------


def signed_mav(key: bytes | None, system: int, component: int, link_id: int = 0) -> mavlink2.MAVLink:
    """A pymavlink encoder, signing with `key` the way mavutil's setup_signing does."""
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    return mav


def pack(mav: mavlink2.MAVLink, msg: Any) -> bytes:
    return bytes(msg.pack(mav))


class FakeAutopilot(asyncio.DatagramProtocol):
    """A PX4-like autopilot peer written for the test: it sends HEARTBEAT (OFFBOARD, armed, in the air),
    LOCAL_POSITION_NED and the radio's DISTANCE_SENSOR, integrates the velocity setpoints it receives,
    and records every message it receives with its arrival time. With `key`, everything is signed
    (pymavlink signing, as `setup_signing` does) and received signatures are checked by pymavlink."""

    def __init__(self, service_port: int, *, key: bytes | None = None,
                 target: tuple[float, float] = (60.0, 40.0), range_fn: Any = None) -> None:
        self.service_addr = ("127.0.0.1", service_port)
        self.key = key
        self.ap = signed_mav(key, 1, 1)
        self.radio = signed_mav(key, 1, 158)
        self.rx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        if key is not None:
            self.rx.signing.secret_key = key
            self.rx.signing.sign_outgoing = False
        self.rx.robust_parsing = True
        self.target = target
        self.range_fn = range_fn  # (t, true_range) -> cm or None (None: true range)
        self.transport: asyncio.DatagramTransport | None = None
        self.t0 = time.monotonic()
        self.pos = [0.0, 0.0, -15.0]
        self.vel = [0.0, 0.0, 0.0]
        self.received: list[tuple[float, Any]] = []
        self.bad_rx = 0
        self.custom_mode = 6 << 16  # PX4 OFFBOARD
        self.armed = True
        self.boot_offset = 0.0

    # time_boot_ms of this fake vehicle (s)
    def t(self) -> float:
        return time.monotonic() - self.t0 + self.boot_offset

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: Any) -> None:
        now = time.monotonic()
        try:
            msgs = self.rx.parse_buffer(data) or []
        except Exception:
            self.bad_rx += 1
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.bad_rx += 1
                continue
            self.received.append((now, msg))
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and all(
                    math.isfinite(v) for v in (msg.vx, msg.vy, msg.vz)):
                self.vel = [msg.vx, msg.vy, msg.vz]

    def send(self, frame: bytes) -> None:
        if self.transport is not None:
            self.transport.sendto(frame, self.service_addr)

    def heartbeat(self) -> bytes:
        armed = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | armed
        return pack(self.ap, mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base, self.custom_mode, 4, 3))

    def position(self) -> bytes:
        n, e, d = self.pos
        return pack(self.ap, mavlink2.MAVLink_local_position_ned_message(
            int(self.t() * 1000), n, e, d, *self.vel))

    def true_range(self) -> float:
        return math.hypot(self.pos[0] - self.target[0], self.pos[1] - self.target[1])

    def distance(self, cm: int | None = None, *, min_cm: int = 50, max_cm: int = 60000,
                 cov: int = 255) -> bytes:
        if cm is None:
            r = self.true_range()
            cm = self.range_fn(self.t(), r) if self.range_fn is not None else round(r * 100)
        return pack(self.radio, mavlink2.MAVLink_distance_sensor_message(
            int(self.t() * 1000), min_cm, max_cm, int(cm), mavlink2.MAV_DISTANCE_SENSOR_RADAR, 7, 0, cov))

    def step(self, dt: float) -> None:
        for i in range(3):
            self.pos[i] += self.vel[i] * dt

    async def run(self, duration: float, *, range_hz: float = 10.0, position_hz: float = 20.0,
                  extra: Any = None) -> None:
        """Fly for `duration` s: heartbeats 4 Hz, positions and ranges at their rates; `extra(self)` is
        awaited concurrently (an attack, a load)."""
        loop = asyncio.get_running_loop()
        tasks = [asyncio.create_task(self._every(0.25, lambda: self.send(self.heartbeat()))),
                 asyncio.create_task(self._every(1.0 / position_hz, self._pos_tick, position_hz)),
                 asyncio.create_task(self._every(1.0 / range_hz, lambda: self.send(self.distance())))]
        if extra is not None:
            tasks.append(asyncio.create_task(extra(self)))
        try:
            await asyncio.sleep(duration)
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await t
        del loop

    def _pos_tick(self, hz: float = 20.0) -> None:
        self.step(1.0 / hz)
        self.send(self.position())

    async def _every(self, period: float, fn: Any, *args: Any) -> None:
        loop = asyncio.get_running_loop()
        due = loop.time()
        while True:
            fn(*args)
            due += period
            await asyncio.sleep(max(0.0, due - loop.time()))

    def received_of(self, mtype: str) -> list[tuple[float, Any]]:
        return [(t, m) for t, m in self.received if m.get_type() == mtype]


async def open_fake(fake: FakeAutopilot) -> asyncio.DatagramTransport:
    loop = asyncio.get_running_loop()
    tr, _ = await loop.create_datagram_endpoint(lambda: fake, local_addr=("127.0.0.1", 0))
    return tr  # type: ignore[return-value]


def fake_config(port: int, out: Path | None, **over: Any) -> dict[str, Any]:
    """Service config for a FakeAutopilot peer: loopback, real time, the example config otherwise."""
    cfg: dict[str, Any] = yaml.safe_load(DEFAULT_CONFIG.read_text()) or {}
    cfg["link"] = {**cfg.get("link", {}), "url": f"udpin:127.0.0.1:{port}"}
    cfg["logging"] = {**cfg.get("logging", {}), "tlog_dir": str(out) if out is not None else None,
                      "tlog_min_free_bytes": 0}
    cfg["safety"] = {**cfg.get("safety", {}), "geofence_radius": 5000.0}
    return _merge(cfg, over)


def iter_pairs(xs: list[Any]) -> Iterator[tuple[Any, Any]]:
    return itertools.pairwise(xs)
