"""The SITL stub's MAVLink side: links (asyncio UDP), the vehicle's message handling and streams.

pymavlink's `MAVLink` object is only the codec (encode, pack, parse_buffer); asyncio's datagram
transports move the bytes. Nothing here blocks or polls: datagrams arrive by callback, and the
physics tick (driven by stub.py) sends the streams that are due.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .autopilot import ArduPilot, Autopilot, Px4, Result, make_autopilot
from .scenario import FaultSpec, Scenario
from .world import Command, RangeReading, World

EARTH_RADIUS = 6378137.0  # m, WGS-84 equatorial; flat-earth conversion around home
PHYSICS_RATE = 50.0  # Hz, vehicle time
PX4_FORCE_DISARM = 21196.0  # param2 magic of MAV_CMD_COMPONENT_ARM_DISARM

M = mavlink  # short alias for the enums

# What an autopilot sends only once its EKF has a position (vehicle.position_after).
POSITION_MESSAGES = frozenset({M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                               M.MAVLINK_MSG_ID_HOME_POSITION})

# PX4's offboard-API link streams these unasked (rates in Hz of vehicle time; from the fixture
# recording of a real PX4 SITL and docs/sitl.md).
PX4_DEFAULT_RATES: dict[int, float] = {
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_DISTANCE_SENSOR: 10.0,  # its own downward rangefinder (component 1, id 0)
}

# REQUEST_DATA_STREAM groups (MAVProxy uses them with ArduPilot)
DATA_STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),
    M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA3: (M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_HOME_POSITION),
}


@dataclass(frozen=True)
class Endpoint:
    """A mavutil-style address: `udpout:HOST:PORT` (we send there) or `udpin:HOST:PORT` (we listen)."""

    mode: str  # "udpout" | "udpin"
    host: str
    port: int

    @staticmethod
    def parse(url: str) -> Endpoint:
        text = url.strip()
        for sep in ("://", ":"):
            scheme, found, rest = text.partition(sep)
            if found:
                break
        else:
            raise ValueError(f"{url!r}: expected udpout:HOST:PORT or udpin:HOST:PORT")
        scheme = {"udp": "udpin"}.get(scheme.lower(), scheme.lower())
        host, _, port = rest.rpartition(":")
        if scheme not in ("udpout", "udpin") or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"{url!r}: expected udpout:HOST:PORT or udpin:HOST:PORT")
        return Endpoint(scheme, host or ("127.0.0.1" if scheme == "udpout" else "0.0.0.0"), int(port))

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


@dataclass
class Peer:
    """One remote address on a link: its own parser and (ArduPilot) its own stream rates."""

    addr: tuple[str, int]
    parser: mavlink.MAVLink
    intervals: dict[int, float] = field(default_factory=dict)  # msgid -> s
    next_due: dict[int, float] = field(default_factory=dict)  # msgid -> vehicle time


def _reset_parser(parser: mavlink.MAVLink) -> None:
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False


class Link(asyncio.DatagramProtocol):
    """One UDP socket. `component` is the sender id (1 = autopilot, 158 = the ranging radio)."""

    def __init__(self, vehicle: Vehicle, endpoint: Endpoint, component: int,
                 range_only: bool = False) -> None:
        self.vehicle = vehicle
        self.endpoint = endpoint
        self.range_only = range_only
        self.codec = self._codec(component)
        self.range_codec = self._codec(vehicle.range_component)  # ranges on the autopilot link
        self.peers: dict[tuple[str, int], Peer] = {}
        self.transport: asyncio.DatagramTransport | None = None
        self.received = 0
        self.bad = 0
        self.sent = 0
        self.send_errors = 0

    def _codec(self, component: int) -> mavlink.MAVLink:
        codec = mavlink.MAVLink(None, srcSystem=self.vehicle.system_id, srcComponent=component)
        codec.robust_parsing = True
        return codec

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        if self.endpoint.mode == "udpin":
            local = (self.endpoint.host, self.endpoint.port)
            await loop.create_datagram_endpoint(lambda: self, local_addr=local)
        else:
            # our own bound socket: send there, receive the replies on it (like PX4's 14540 link)
            await loop.create_datagram_endpoint(lambda: self, local_addr=("0.0.0.0", 0))
            remote = (self.endpoint.host, self.endpoint.port)
            with contextlib.suppress(OSError):
                import socket
                remote = (socket.gethostbyname(self.endpoint.host), self.endpoint.port)
            self.peer(remote)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def error_received(self, exc: Exception) -> None:
        self.send_errors += 1  # e.g. ICMP port unreachable: nobody listens yet

    def peer(self, addr: tuple[str, int]) -> Peer:
        p = self.peers.get(addr)
        if p is None:
            parser = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
            parser.robust_parsing = True
            intervals = {} if self.range_only else dict(self.vehicle.default_intervals())
            p = Peer(addr[:2], parser, intervals)
            self.peers[addr[:2]] = p
        return p

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:  # type: ignore[override]
        if self.vehicle.link_down and not self.range_only:
            return  # a dropped link hears nothing
        self.received += 1
        peer = self.peer(addr)
        if peer.parser.buf_index < len(peer.parser.buf):
            # UDP carries whole frames: what is left of the last datagram was truncated; drop it so it
            # cannot swallow this one
            self.bad += 1
            _reset_parser(peer.parser)
        try:
            msgs = peer.parser.parse_buffer(data) or []
        except Exception:  # a malformed datagram must never stop the vehicle: count and drop
            self.bad += 1
            _reset_parser(peer.parser)
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.bad += 1
                continue
            try:
                self.vehicle.handle(self, peer, msg)
            except Exception as exc:  # a message we cannot handle is dropped, not fatal
                self.bad += 1
                self.vehicle.log(f"dropped {msg.get_type()}: {exc!r}")

    def send(self, msg: Any, peer: Peer | None = None, codec: mavlink.MAVLink | None = None) -> None:
        """Pack with the link's codec (sequence numbers per component) and send to one or all peers."""
        if self.transport is None or (self.vehicle.link_down and not self.range_only):
            return
        codec = codec or self.codec
        buf = msg.pack(codec)
        codec.seq = (codec.seq + 1) % 256
        for p in [peer] if peer is not None else list(self.peers.values()):
            try:
                self.transport.sendto(buf, p.addr)
                self.sent += 1
            except OSError:
                self.send_errors += 1

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


class TruthWriter:
    """Ground truth per physics step to CSV or JSON lines (by extension); never on the link."""

    FIELDS = ("t", "north", "east", "down", "vn", "ve", "yaw", "target_north", "target_east",
              "target_vn", "target_ve", "mode", "custom_mode", "armed")

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.json = self.path.suffix.lower() in (".jsonl", ".json", ".ndjson")
        self.file: TextIO = self.path.open("w", newline="")
        self.csv = None if self.json else csv.writer(self.file)
        if self.csv is not None:
            self.csv.writerow(self.FIELDS)
        self.rows = 0

    def write(self, row: dict[str, Any]) -> None:
        if self.csv is not None:
            values = (row[k] for k in self.FIELDS)
            self.csv.writerow([f"{v:.4f}" if isinstance(v, float) else v for v in values])
        else:
            self.file.write(json.dumps({k: row[k] for k in self.FIELDS}) + "\n")
        self.rows += 1
        if self.rows % 50 == 0:  # once a vehicle second: a reader sees a recent file
            self.file.flush()

    def close(self) -> None:
        self.file.flush()
        self.file.close()


def _statustext(codec: mavlink.MAVLink, text: str, severity: int) -> Any:
    return codec.statustext_encode(severity, text.encode()[:50])


class Vehicle:
    """The simulated vehicle: world + autopilot + the MAVLink protocol it speaks."""

    def __init__(self, scenario: Scenario, flavour: str = "px4", seed: int = 0,
                 truth: TruthWriter | None = None, log: Callable[[str], None] | None = None) -> None:
        self.scenario = scenario
        v = scenario.vehicle
        self.system_id = v.system_id
        self.range_component = v.range_component
        self.range_sensor_id = v.range_sensor_id
        self.world = World(scenario, seed)
        self.ap: Autopilot = make_autopilot(flavour, v.takeoff_altitude, scenario.observer.max_speed,
                                            v.com_of_loss_t, v.guid_timeout)
        obs = self.world.observer
        obs.vn = obs.ve = 0.0  # a multicopter starts at rest, on the ground unless start_in_air
        obs.down = 0.0
        if v.start_in_air:
            obs.down = -scenario.observer.altitude
            self.ap.armed, self.ap.in_air = True, True
            self.ap.target_altitude = scenario.observer.altitude
            self.ap.mode = "GUIDED" if isinstance(self.ap, ArduPilot) else "AUTO_LOITER"
            if isinstance(self.ap, Px4):
                self.ap.intended = self.ap.mode
        self.truth = truth
        self.log = log or (lambda _s: None)
        self.links: list[Link] = []
        self.range_links: list[Link] = []  # separate links of the ranging radio (--range-connect)
        self.t = 0.0
        self.dt = 1.0 / PHYSICS_RATE
        self.tick = 0
        self.link_down = False
        self.next_heartbeat = 0.0
        self.next_range = 0.0
        self.range_period = 1.0 / scenario.sensor.rate
        self.done_faults: set[int] = set()
        self.last_yaw = obs.yaw
        self.yawspeed = 0.0
        self.ranges_sent = 0
        self.last_statustext: dict[str, float] = {}
        self.verbose = False
        lat0 = math.radians(scenario.home.latitude)
        self.deg_per_m_lat = math.degrees(1.0 / EARTH_RADIUS)
        self.deg_per_m_lon = math.degrees(1.0 / (EARTH_RADIUS * math.cos(lat0)))
        self.params = self._initial_params()
        self.builders: dict[int, Callable[[mavlink.MAVLink], Any]] = {
            M.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            M.MAVLINK_MSG_ID_SYSTEM_TIME: lambda c: c.system_time_encode(0, self.time_boot_ms),  # no RTC
            M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
                lambda c: c.extended_sys_state_encode(0, self.ap.landed_state),
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
        }
        if isinstance(self.ap, Px4):
            self.builders[M.MAVLINK_MSG_ID_DISTANCE_SENSOR] = self._own_rangefinder

    # --- identity, time ---------------------------------------------------------------------

    @property
    def flavour(self) -> str:
        return self.ap.flavour

    @property
    def time_boot_ms(self) -> int:
        return int(self.t * 1000.0) & 0xFFFFFFFF

    @property
    def time_usec(self) -> int:
        return int(self.t * 1e6)

    def default_intervals(self) -> dict[int, float]:
        if isinstance(self.ap, Px4):
            return {mid: 1.0 / hz for mid, hz in PX4_DEFAULT_RATES.items()}
        return {}  # ArduPilot: a link gets only what it asked for

    # --- the physics tick -------------------------------------------------------------------

    def step(self) -> None:
        """One physics step at vehicle time t -> t + dt, then the messages that are due."""
        self._faults()
        ap, obs = self.ap, self.world.observer
        ap.update(self.t)
        cmd: Command = ap.control(self.t, obs, self.dt)
        if not ap.in_air:  # on the ground it can climb, nothing else
            cmd = Command(0.0, 0.0, cmd.yaw if ap.armed else None, min(cmd.vd, 0.0))
            obs.vn = obs.ve = 0.0
        self.world.step(self.dt, cmd)
        ap.after_step(self.t + self.dt, obs)
        if not ap.in_air:
            obs.vn = obs.ve = 0.0
        self.yawspeed = ((obs.yaw - self.last_yaw + math.pi) % (2 * math.pi) - math.pi) / self.dt
        self.last_yaw = obs.yaw
        self.tick += 1
        self.t = self.tick * self.dt
        for text in ap.statustexts:
            self.statustext(text, M.MAV_SEVERITY_WARNING)
        ap.statustexts.clear()
        if self.truth is not None:
            self.truth.write({**self.world.truth(), "t": self.t, "mode": ap.mode,
                              "custom_mode": ap.custom_mode, "armed": int(ap.armed)})
        self._send_streams()

    def _faults(self) -> None:
        t = self.t
        sensor = self.world.sensor
        self.link_down = False
        sensor.forced_dropout = False
        sensor.forced_outlier_size = None
        for i, f in enumerate(self.scenario.faults):
            if f.kind == "link_drop" and f.active(t):
                self.link_down = True
            elif f.kind == "range_dropout" and f.active(t):
                sensor.forced_dropout = True
            elif f.kind == "outlier_burst" and f.active(t):
                sensor.forced_outlier_size = f.size
            elif f.time <= t and i not in self.done_faults and f.kind in ("pilot_mode", "target_manoeuvre"):
                self.done_faults.add(i)
                self._once(f)

    def _once(self, f: FaultSpec) -> None:
        if f.kind == "target_manoeuvre":
            self.world.target.manoeuvre(f.heading, f.speed)
            self.log(f"t={self.t:.1f}: target manoeuvre heading={f.heading} speed={f.speed}")
        elif f.kind == "pilot_mode" and f.mode:
            name = self.ap.resolve(f.mode)
            if name is None:
                self.log(f"t={self.t:.1f}: pilot_mode {f.mode!r} unknown to {self.flavour}")
                return
            # the pilot's switch is not refused like a companion's request
            if isinstance(self.ap, Px4):
                self.ap.intended = name
                self.ap.offboard_lost = False
                self.ap._switch(name)
            else:
                self.ap.set_mode(self.t, name, by_pilot=True)
            self.statustext(f"Pilot selected {name}", M.MAV_SEVERITY_NOTICE)
            self.log(f"t={self.t:.1f}: pilot selected {name}")

    def _send_streams(self) -> None:
        t = self.t
        if t + 1e-9 >= self.next_heartbeat:
            self.next_heartbeat += 1.0
            for link in self.links:
                link.send(self._heartbeat(link.codec))
        cache: dict[tuple[int, int], Any] = {}
        for link in self.links:
            for peer in list(link.peers.values()):
                for mid, interval in peer.intervals.items():
                    due = peer.next_due.get(mid, 0.0)
                    if interval <= 0 or t + 1e-9 < due:
                        continue
                    due += interval
                    peer.next_due[mid] = due if due > t else t + interval
                    if mid in POSITION_MESSAGES and not self._has_position():
                        continue  # the EKF has no position yet (vehicle.position_after)
                    key = (id(link), mid)
                    if key not in cache:
                        build = self.builders.get(mid)
                        cache[key] = build(link.codec) if build else None
                    if cache[key] is not None:
                        link.send(cache[key], peer)
        if t + 1e-9 >= self.next_range:
            self.next_range += self.range_period
            tg, obs = self.world.target, self.world.observer
            reading = self.world.sensor.measure(t, (obs.north, obs.east, obs.down),
                                                (tg.north, tg.east, tg.down))
            if reading is not None:
                self._send_range(reading)

    def _has_position(self) -> bool:
        return self.t + 1e-9 >= self.scenario.vehicle.position_after

    def _send_range(self, r: RangeReading) -> None:
        s = self.scenario.sensor
        cm = round(r.range * 100.0)
        lo, hi = round(s.min_range * 100.0), min(round(s.max_range * 100.0), 65534)
        if not lo <= cm <= hi:
            return  # the radio reports nothing it cannot measure
        # covariance is uint8 cm^2: 1 m sigma is 10000 cm^2 and does not fit, so anything
        # above 254 is sent as 255 = unknown rather than a value that would understate the noise
        cov = round((s.sigma * 100.0) ** 2)
        cov = cov if cov <= 254 else 255
        if s.reported_covariance is not None:
            cov = s.reported_covariance
        self.ranges_sent += 1
        if self.range_links:
            for link in self.range_links:
                link.send(link.codec.distance_sensor_encode(
                    self.time_boot_ms, lo, hi, cm, M.MAV_DISTANCE_SENSOR_RADAR, self.range_sensor_id,
                    M.MAV_SENSOR_ROTATION_NONE, cov))
            return
        for link in self.links:
            link.send(link.range_codec.distance_sensor_encode(
                self.time_boot_ms, lo, hi, cm, M.MAV_DISTANCE_SENSOR_RADAR, self.range_sensor_id,
                M.MAV_SENSOR_ROTATION_NONE, cov), codec=link.range_codec)

    # --- message builders -------------------------------------------------------------------

    def _heartbeat(self, c: mavlink.MAVLink) -> Any:
        return c.heartbeat_encode(M.MAV_TYPE_QUADROTOR, self.ap.mav_autopilot, self.ap.base_mode(),
                                  self.ap.custom_mode, self.ap.system_status())

    def _sys_status(self, c: mavlink.MAVLink) -> Any:
        sensors = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | M.MAV_SYS_STATUS_SENSOR_GPS)
        return c.sys_status_encode(sensors, sensors, sensors, 100, 16200, -1, 100, 0, 0, 0, 0, 0, 0)

    def _attitude(self, c: mavlink.MAVLink) -> Any:
        yaw = self.world.observer.yaw
        return c.attitude_encode(self.time_boot_ms, 0.0, 0.0, yaw, 0.0, 0.0, self.yawspeed)

    def _local_position(self, c: mavlink.MAVLink) -> Any:
        o = self.world.observer
        return c.local_position_ned_encode(self.time_boot_ms, o.north, o.east, o.down, o.vn, o.ve, o.vd)

    def latlon(self, north: float, east: float) -> tuple[int, int]:
        h = self.scenario.home
        return (round((h.latitude + north * self.deg_per_m_lat) * 1e7),
                round((h.longitude + east * self.deg_per_m_lon) * 1e7))

    def _global_position(self, c: mavlink.MAVLink) -> Any:
        o = self.world.observer
        lat, lon = self.latlon(o.north, o.east)
        alt_mm = round((self.scenario.home.altitude + o.altitude) * 1000)
        hdg = round(math.degrees(o.yaw) * 100) % 36000
        return c.global_position_int_encode(self.time_boot_ms, lat, lon, alt_mm, round(o.altitude * 1000),
                                            round(o.vn * 100), round(o.ve * 100), round(o.vd * 100), hdg)

    def _home_position(self, c: mavlink.MAVLink) -> Any:
        h = self.scenario.home
        return c.home_position_encode(round(h.latitude * 1e7), round(h.longitude * 1e7),
                                      round(h.altitude * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                      0.0, 0.0, 0.0, self.time_usec)

    def _own_rangefinder(self, c: mavlink.MAVLink) -> Any:
        # PX4's downward rangefinder: component 1, id 0, PITCH_270, the altitude (fixture: 0..100 m)
        cm = max(0, min(10000, round(self.world.observer.altitude * 100)))
        return c.distance_sensor_encode(self.time_boot_ms, 0, 10000, cm, M.MAV_DISTANCE_SENSOR_LASER, 0,
                                        M.MAV_SENSOR_ROTATION_PITCH_270, 0)

    def _autopilot_version(self, c: mavlink.MAVLink) -> Any:
        caps = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)
        if isinstance(self.ap, Px4):
            sw = (1 << 24) | (16 << 16) | (0 << 8) | 0xFF  # 1.16.0 release
            caps |= M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        else:
            sw = (4 << 24) | (8 << 16) | (0 << 8) | 0  # 4.8.0 dev
        return c.autopilot_version_encode(caps, sw, 0, 0, 0, b"rlocsim\0", [0] * 8, [0] * 8, 0, 0,
                                          0x524C4F4353494D00 + self.system_id)

    # --- parameters -------------------------------------------------------------------------

    def _initial_params(self) -> dict[str, tuple[float, int]]:
        v = self.scenario.vehicle
        if isinstance(self.ap, Px4):
            return {
                "COM_OF_LOSS_T": (v.com_of_loss_t, M.MAV_PARAM_TYPE_REAL32),
                "COM_OBL_RC_ACT": (5, M.MAV_PARAM_TYPE_INT32),  # 5 = hold, what the stub does
                "MIS_TAKEOFF_ALT": (v.takeoff_altitude, M.MAV_PARAM_TYPE_REAL32),
                "MPC_XY_VEL_MAX": (self.scenario.observer.max_speed, M.MAV_PARAM_TYPE_REAL32),
                "MAV_SYS_ID": (v.system_id, M.MAV_PARAM_TYPE_INT32),
            }
        return {
            "GUID_TIMEOUT": (v.guid_timeout, M.MAV_PARAM_TYPE_REAL32),
            "PILOT_TKOFF_ALT": (v.takeoff_altitude * 100, M.MAV_PARAM_TYPE_REAL32),  # cm
            "WPNAV_SPEED": (self.scenario.observer.max_speed * 100, M.MAV_PARAM_TYPE_REAL32),  # cm/s
            "SYSID_THISMAV": (v.system_id, M.MAV_PARAM_TYPE_INT8),
        }

    def _param_wire(self, value: float, ptype: int) -> float:
        """PX4 encodes integers bytewise (the int's bits in the float); ArduPilot casts."""
        if isinstance(self.ap, Px4) and ptype == M.MAV_PARAM_TYPE_INT32:
            return struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return float(value)

    def _param_from_wire(self, value: float, ptype: int) -> float:
        if isinstance(self.ap, Px4) and ptype == M.MAV_PARAM_TYPE_INT32:
            return float(struct.unpack("<i", struct.pack("<f", value))[0])
        return value

    def _send_param(self, link: Link, peer: Peer, name: str) -> None:
        names = list(self.params)
        value, ptype = self.params[name]
        link.send(link.codec.param_value_encode(name.encode(), self._param_wire(value, ptype), ptype,
                                                len(names), names.index(name)), peer)

    def _apply_param(self, name: str, value: float) -> None:
        ap = self.ap
        if name == "COM_OF_LOSS_T" and isinstance(ap, Px4) and value > 0:
            ap.com_of_loss_t = value
        elif name == "GUID_TIMEOUT" and isinstance(ap, ArduPilot) and value > 0:
            ap.guid_timeout = value
        elif name == "MIS_TAKEOFF_ALT" and value > 0:
            ap.takeoff_altitude = value
        elif name == "PILOT_TKOFF_ALT" and value > 0:
            ap.takeoff_altitude = value / 100.0

    # --- what comes in ----------------------------------------------------------------------

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_WARNING, link: Link | None = None,
                   peer: Peer | None = None) -> None:
        last = self.last_statustext.get(text)
        if last is not None and self.t - last < 1.0:
            return  # a 20 Hz stream of refused setpoints gives one text a second, not twenty
        self.last_statustext[text] = self.t
        for lk in [link] if link is not None else self.links:
            lk.send(_statustext(lk.codec, text, severity), peer)

    def _for_me(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.system_id) and tc in (0, M.MAV_COMP_ID_AUTOPILOT1)

    def handle(self, link: Link, peer: Peer, msg: Any) -> None:
        if link.range_only:
            return  # the ranging radio takes no commands
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            return
        if self.verbose and kind != "SET_POSITION_TARGET_LOCAL_NED":
            self.log(f"t={self.t:.2f} from {peer.addr}: {msg}")
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_me(msg):
                self._command(link, peer, msg)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(msg):
                r = self.ap.accept_setpoint(self.t, msg.type_mask, msg.coordinate_frame, msg.vx, msg.vy,
                                            msg.vz, msg.yaw)
                if r.text:
                    self.statustext(r.text, M.MAV_SEVERITY_WARNING, link, peer)
        elif kind == "SET_MODE":
            if msg.target_system in (0, self.system_id):
                r = self.ap.set_custom_mode(self.t, msg.custom_mode)
                self._refusal(link, peer, r)
                if isinstance(self.ap, ArduPilot):  # ArduPilot acknowledges SET_MODE as command 11
                    ack = link.codec.command_ack_encode(M.MAVLINK_MSG_ID_SET_MODE, r.result, 0, 0,
                                                        msg.get_srcSystem(), msg.get_srcComponent())
                    link.send(ack, peer)
        elif kind == "PARAM_REQUEST_LIST":
            if self._for_me(msg):
                for name in self.params:
                    self._send_param(link, peer, name)
        elif kind == "PARAM_REQUEST_READ":
            if self._for_me(msg):
                names = list(self.params)
                name = msg.param_id if msg.param_index < 0 else (
                    names[msg.param_index] if msg.param_index < len(names) else "")
                if name in self.params:
                    self._send_param(link, peer, name)
        elif kind == "PARAM_SET":
            if self._for_me(msg) and msg.param_id in self.params:  # unknown names: ignored, no reply
                _, ptype = self.params[msg.param_id]
                value = self._param_from_wire(msg.param_value, ptype)
                self.params[msg.param_id] = (value, ptype)
                self._apply_param(msg.param_id, value)
                self._send_param(link, peer, msg.param_id)
        elif kind == "REQUEST_DATA_STREAM":
            if msg.target_system in (0, self.system_id):
                groups = (list(DATA_STREAM_GROUPS) if msg.req_stream_id == M.MAV_DATA_STREAM_ALL
                          else [msg.req_stream_id])
                for g in groups:
                    for mid in DATA_STREAM_GROUPS.get(g, ()):
                        on = msg.start_stop and msg.req_message_rate > 0
                        self._set_interval(peer, mid, 1.0 / msg.req_message_rate if on else -1.0)
        elif kind == "TIMESYNC" and msg.tc1 == 0:  # a request: answer with our boot clock (ns)
            link.send(link.codec.timesync_encode(self.time_usec * 1000, msg.ts1), peer)

    def _refusal(self, link: Link, peer: Peer, r: Result) -> None:
        if not r.ok and r.text:
            self.statustext(r.text, M.MAV_SEVERITY_WARNING, link, peer)

    def _set_interval(self, peer: Peer, mid: int, interval: float) -> None:
        if interval <= 0:
            peer.intervals.pop(mid, None)
        else:
            peer.intervals[mid] = interval
            peer.next_due[mid] = self.t

    def _command(self, link: Link, peer: Peer, msg: Any) -> None:
        cmd = msg.command
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        p7 = msg.param7 if msg.get_type() == "COMMAND_LONG" else msg.z
        after: Callable[[], None] | None = None
        ap = self.ap
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM and p[0] >= 0.5 and not self._has_position():
            r = Result(M.MAV_RESULT_FAILED, "Arming denied: no position estimate yet")  # pre-arm check
        elif cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            r = ap.arm(self.t, p[0] >= 0.5, force=abs(p[1] - PX4_FORCE_DISARM) < 0.5)
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            alt: float | None = None
            if math.isfinite(p7) and p7 != 0:
                # PX4 takes an AMSL altitude, ArduPilot one relative to home
                alt = p7 - self.scenario.home.altitude if isinstance(ap, Px4) else p7
            r = ap.takeoff(self.t, alt)
        elif cmd == M.MAV_CMD_NAV_LAND:
            r = ap.land(self.t)
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            r = ap.set_mode(self.t, ap.resolve("RTL") or "RTL")
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                r = Result(M.MAV_RESULT_DENIED, "Only custom modes are supported")
            elif isinstance(ap, Px4):
                from .autopilot import px4_custom_mode
                r = ap.set_custom_mode(self.t, px4_custom_mode(int(p[1]), int(p[2])))
            else:
                r = ap.set_custom_mode(self.t, int(p[1]))
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, us = int(p[0]), p[1]
            # HEARTBEAT may be asked faster from ArduPilot (per link): a companion sees a mode change
            # sooner than the 1 Hz default shows it. PX4 refuses it (COMMAND_ACK FAILED, and 1 Hz
            # on: recorded on PX4 SITL, docs/real-firmware.md), so a takeover shows up to 1 s late.
            if mid == M.MAVLINK_MSG_ID_HEARTBEAT and isinstance(ap, Px4):
                r = Result(M.MAV_RESULT_FAILED)
            elif mid not in self.builders:
                r = Result(M.MAV_RESULT_DENIED)
            else:
                default = self.default_intervals().get(mid, 1.0)
                self._set_interval(peer, mid, default if us == 0 else (-1.0 if us < 0 else us / 1e6))
                r = Result(M.MAV_RESULT_ACCEPTED)
        elif cmd in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                     M.MAV_CMD_GET_HOME_POSITION):
            mid = {M.MAV_CMD_REQUEST_MESSAGE: int(p[0]),
                   M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                   M.MAV_CMD_GET_HOME_POSITION: M.MAVLINK_MSG_ID_HOME_POSITION}[cmd]
            build = self.builders.get(mid)
            if build is None:
                r = Result(M.MAV_RESULT_UNSUPPORTED)
            else:
                r = Result(M.MAV_RESULT_ACCEPTED)
                after = lambda: link.send(build(link.codec), peer)  # noqa: E731 - the answer follows the ACK
        else:
            r = Result(M.MAV_RESULT_UNSUPPORTED)
        link.send(link.codec.command_ack_encode(cmd, r.result, 0, 0, msg.get_srcSystem(),
                                                msg.get_srcComponent()), peer)
        self._refusal(link, peer, r)
        if after is not None:
            after()
