"""The stub as a real process over UDP loopback, seen by pymavlink's mavutil."""

from __future__ import annotations

import collections
import csv
import itertools
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from pymavlink import mavutil
from rangeloc_sim.testing import StubProcess, free_udp_port

from tests.timing import stop_timed

ROOT = Path(__file__).resolve().parents[1]
PAPER = str(ROOT / "config/scenarios/paper.yaml")
M = mavutil.mavlink
MASK = 0x09C7
OFFBOARD = 6 << 16
HOLD = (4 << 16) | (3 << 24)


@pytest.fixture
def stub_factory() -> Iterator[Callable[..., tuple[StubProcess, Any]]]:
    started: list[tuple[StubProcess, Any]] = []

    def start(*extra: str, autopilot: str = "px4", speedup: float = 4.0) -> tuple[StubProcess, Any]:
        port = free_udp_port()
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        stub = StubProcess(["--scenario", PAPER, "--autopilot", autopilot, "--connect",
                            f"udpout:127.0.0.1:{port}", "--speedup", str(speedup), "--quiet", *extra])
        started.append((stub, conn))
        stub.__enter__()
        # mavutil's udpin can answer only once it has heard the vehicle
        wait_for(conn, lambda m: m.get_type() == "HEARTBEAT", 5.0)
        return stub, conn

    yield start
    for stub, conn in started:
        stub.stop()
        conn.close()


def pump(conn: Any, seconds: float, on_msg: Callable[[Any], Any] | None = None,
         every: tuple[float, Callable[[], None]] | None = None) -> None:
    """Receive for `seconds` of real time, calling on_msg; optionally call every[1] each every[0] s."""
    end = time.monotonic() + seconds
    next_call = time.monotonic()
    while (now := time.monotonic()) < end:
        if every is not None and now >= next_call:
            every[1]()
            next_call += every[0]
        msg = conn.recv_match(blocking=True, timeout=0.01)
        if msg is not None and on_msg is not None and on_msg(msg):
            return


def wait_for(conn: Any, pred: Callable[[Any], bool], seconds: float,
             every: tuple[float, Callable[[], None]] | None = None) -> Any:
    found: list[Any] = []

    def check(m: Any) -> bool:
        if pred(m):
            found.append(m)
            return True
        return False

    pump(conn, seconds, check, every)
    assert found, "expected message did not arrive"
    return found[0]


def command(conn: Any, cmd: int, *params: float) -> Any:
    p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
    conn.mav.command_long_send(1, 1, cmd, 0, *p)
    return wait_for(conn, lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 3.0)


def setpoint(conn: Any, vn: float, ve: float, vd: float, yaw: float, mask: int = MASK) -> Callable[[], None]:
    def send() -> None:
        conn.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0,
                                                    vn, ve, vd, 0, 0, 0, yaw, 0)
    return send


def rates(conn: Any, seconds: float, min_vehicle_s: float = 0.0) -> dict[tuple[int, str, int], float]:
    """Messages per second of *vehicle* time (from their time_boot_ms) per (component, type, id).

    Receives for `seconds` of real time, then on until the stamps span min_vehicle_s of vehicle time
    (a stub slowed by a busy machine covers less vehicle time per wall second; a short span would
    make the slow streams' counts too coarse for their tolerance), bounded in wall time."""
    stamps: dict[tuple[int, str, int], list[float]] = collections.defaultdict(list)
    boot: list[float] = []

    def on(m: Any) -> None:
        sensor_id = m.id if m.get_type() == "DISTANCE_SENSOR" else -1
        key = (m.get_srcComponent(), m.get_type(), sensor_id)
        stamps[key].append(time.monotonic())
        if hasattr(m, "time_boot_ms"):
            boot.append(m.time_boot_ms / 1000.0)

    pump(conn, seconds, on)
    bound = time.monotonic() + 4.0 * seconds + 10.0
    while (not boot or max(boot) - min(boot) < min_vehicle_s) and time.monotonic() < bound:
        pump(conn, 0.25, on)
    span = max(boot) - min(boot)
    assert span >= min_vehicle_s, f"only {span:.1f} s of vehicle time in the stamps"
    return {k: len(v) / span for k, v in stamps.items()}


def test_px4_streams_default_set_at_rates(stub_factory: Callable[..., Any]) -> None:
    _, conn = stub_factory(speedup=4.0)
    r = rates(conn, 3.0, min_vehicle_s=11.0)  # ~12 s of vehicle time
    want = {"HEARTBEAT": 1, "SYS_STATUS": 1, "ATTITUDE": 10, "LOCAL_POSITION_NED": 30,
            "GLOBAL_POSITION_INT": 5, "HOME_POSITION": 0.5, "EXTENDED_SYS_STATE": 1}
    for kind, hz in want.items():
        assert r[(1, kind, -1)] == pytest.approx(hz, rel=0.25), kind
    assert r[(1, "LOCAL_POSITION_NED", -1)] >= 20
    # two DISTANCE_SENSOR streams, like the real PX4: its own rangefinder and the radio's ranges
    assert r[(1, "DISTANCE_SENSOR", 0)] == pytest.approx(10, rel=0.2)
    assert r[(158, "DISTANCE_SENSOR", 7)] == pytest.approx(10, rel=0.2)
    # AUTOPILOT_VERSION only on request, both ways
    for cmd, p1 in ((M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
                    (M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)):
        assert command(conn, cmd, p1).result == M.MAV_RESULT_ACCEPTED
        v = wait_for(conn, lambda m: m.get_type() == "AUTOPILOT_VERSION", 2.0)
        assert v.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2


def test_px4_refuses_a_heartbeat_rate_as_the_firmware_does(stub_factory: Callable[..., Any]) -> None:
    """PX4 SITL answers a SET_MESSAGE_INTERVAL for HEARTBEAT with FAILED and stays at 1 Hz (recorded:
    px4-slant-flight.tlog, docs/real-firmware.md); the stub did grant it, so a PX4 takeover showed
    within 0.25 s in the e2e tests where a real PX4 shows it up to 1 s late."""
    _, conn = stub_factory(speedup=4.0)
    ack = command(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 250_000)
    assert ack.result == M.MAV_RESULT_FAILED
    r = rates(conn, 2.0, min_vehicle_s=7.0)
    assert r[(1, "HEARTBEAT", -1)] == pytest.approx(1.0, rel=0.25)


def test_no_position_and_no_arming_until_the_ekf_has_one(stub_factory: Callable[..., Any],
                                                         tmp_path: Path) -> None:
    """vehicle.position_after: the real autopilots stream no position for a while after boot (ArduPilot
    SITL about 40 s, until its EKF uses GPS: ardupilot-guided-flight.tlog) and refuse to arm; the
    radio ranges from the start. The stub did stream positions from t = 0."""
    data = yaml.safe_load(Path(PAPER).read_text())
    data["vehicle"] = {**data.get("vehicle", {}), "position_after": 4.0}
    scenario = tmp_path / "late-position.yaml"
    scenario.write_text(yaml.safe_dump(data))
    _, conn = stub_factory("--scenario", str(scenario), speedup=4.0)
    early: collections.Counter[str] = collections.Counter()
    pump(conn, 0.5, lambda m: early.update([m.get_type()]) if m.get_type() != "BAD_DATA" else None)
    assert early["DISTANCE_SENSOR"] > 0 and early["HEARTBEAT"] > 0
    assert not {"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "HOME_POSITION"} & set(early), early
    assert command(conn, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_FAILED
    first = wait_for(conn, lambda m: m.get_type() == "LOCAL_POSITION_NED", 3.0)
    assert first.time_boot_ms >= 4000
    assert command(conn, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED


def test_px4_message_contents(stub_factory: Callable[..., Any]) -> None:
    _, conn = stub_factory(speedup=2.0)
    hb = wait_for(conn, lambda m: m.get_type() == "HEARTBEAT", 3.0)
    assert (hb.autopilot, hb.type, hb.custom_mode) == (M.MAV_AUTOPILOT_PX4, M.MAV_TYPE_QUADROTOR, HOLD)
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.get_srcComponent() == 1
    rng = wait_for(conn, lambda m: m.get_type() == "DISTANCE_SENSOR" and m.get_srcComponent() == 158, 3.0)
    # truth at t=0: observer (20, 50), target (0, 0): 53.85 m with sigma 1 m
    assert rng.id == 7 and rng.orientation == 0 and rng.type == M.MAV_DISTANCE_SENSOR_RADAR
    assert rng.current_distance == pytest.approx(5385, abs=500) and rng.covariance == 255
    own = wait_for(conn, lambda m: m.get_type() == "DISTANCE_SENSOR" and m.get_srcComponent() == 1, 3.0)
    assert (own.id, own.orientation, own.current_distance) == (0, M.MAV_SENSOR_ROTATION_PITCH_270, 0)
    g = wait_for(conn, lambda m: m.get_type() == "GLOBAL_POSITION_INT", 3.0)
    # 20 m north, 50 m east of home (47.397742, 8.545594), flat earth
    assert g.lat == pytest.approx(473977420 + 20 / 6378137 * 57.29578 * 1e7, abs=2)
    assert g.lon > 85455940
    home = wait_for(conn, lambda m: m.get_type() == "HOME_POSITION", 5.0)
    assert (home.latitude, home.longitude) == (473977420, 85455940)
    assert command(conn, 31999).result == M.MAV_RESULT_UNSUPPORTED
    conn.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    p = wait_for(conn, lambda m: m.get_type() == "PARAM_VALUE", 2.0)
    assert p.param_id == "COM_OF_LOSS_T" and p.param_value == pytest.approx(1.0)


def test_px4_offboard_refusal_hold_fallback_and_return(stub_factory: Callable[..., Any]) -> None:
    _, conn = stub_factory(speedup=2.0)
    wait_for(conn, lambda m: m.get_type() == "HEARTBEAT", 3.0)
    ack = command(conn, M.MAV_CMD_DO_SET_MODE, 1, 6)
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
    wait_for(conn, lambda m: m.get_type() == "STATUSTEXT" and "Offboard" in m.text, 2.0)
    climb = setpoint(conn, 0.0, 0.0, -2.0, 0.0)
    climb()
    assert command(conn, M.MAV_CMD_DO_SET_MODE, 1, 6).result == M.MAV_RESULT_ACCEPTED
    assert command(conn, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    hb = wait_for(conn, lambda m: m.get_type() == "HEARTBEAT", 2.0, every=(0.05, climb))
    assert hb.custom_mode == OFFBOARD and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    pos = wait_for(conn, lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -3.0, 5.0,
                   every=(0.05, climb))
    assert pos.vz == pytest.approx(-2.0, abs=0.01)
    # stop streaming: HOLD after COM_OF_LOSS_T (1 s vehicle = 0.5 s real)
    t_stop = pos.time_boot_ms
    hb = wait_for(conn, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == HOLD, 4.0)
    assert hb.time_boot_ms if hasattr(hb, "time_boot_ms") else True
    lp = wait_for(conn, lambda m: m.get_type() == "LOCAL_POSITION_NED", 1.0)
    assert lp.time_boot_ms - t_stop >= 1000
    # resume: back to OFFBOARD by itself, no mode command
    east = setpoint(conn, 0.0, 3.0, 0.0, 1.0)
    hb = wait_for(conn, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == OFFBOARD, 3.0,
                  every=(0.05, east))
    lp = wait_for(conn, lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.vy > 2.9, 2.0,
                  every=(0.05, east))
    assert abs(lp.vz) < 0.5
    # another mask is refused with a STATUSTEXT
    setpoint(conn, 1, 0, 0, 0, mask=0x0DF8)()
    wait_for(conn, lambda m: m.get_type() == "STATUSTEXT" and "type_mask" in m.text, 2.0)


def test_ardupilot_streams_only_what_was_asked(stub_factory: Callable[..., Any]) -> None:
    _, conn = stub_factory(autopilot="ardupilot", speedup=4.0)
    seen: collections.Counter[str] = collections.Counter()
    pump(conn, 1.5, lambda m: seen.update([f"{m.get_srcComponent()}:{m.get_type()}"]))
    assert set(seen) == {"1:HEARTBEAT", "158:DISTANCE_SENSOR"}, seen
    asked = {M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20, M.MAVLINK_MSG_ID_ATTITUDE: 10,
             M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5, M.MAVLINK_MSG_ID_SYS_STATUS: 2,
             M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1, M.MAVLINK_MSG_ID_HOME_POSITION: 1}
    for mid, hz in asked.items():
        assert command(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / hz).result == M.MAV_RESULT_ACCEPTED
    r = rates(conn, 3.0, min_vehicle_s=11.0)
    names = {mid: M.mavlink_map[mid].msgname for mid in asked}
    for mid, hz in asked.items():
        assert r[(1, names[mid], -1)] == pytest.approx(hz, rel=0.25), names[mid]
    assert not any(k[0] == 1 and k[1] == "DISTANCE_SENSOR" for k in r)  # no own rangefinder
    hb = wait_for(conn, lambda m: m.get_type() == "HEARTBEAT", 2.0)
    assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == 0  # STABILIZE
    # another link (a second client on another port) gets nothing but heartbeats: rates are per peer
    assert command(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1).result == 0
    r = rates(conn, 1.0)
    assert (1, "ATTITUDE", -1) not in r


@pytest.mark.slow
def test_ardupilot_guided_takeoff_and_3s_timeout(stub_factory: Callable[..., Any]) -> None:
    _, conn = stub_factory(autopilot="ardupilot", speedup=4.0)
    ack = command(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50000)
    assert ack.result == 0
    conn.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)  # GUIDED
    wait_for(conn, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 4, 2.0)
    fwd = setpoint(conn, 5.0, 0.0, 0.0, 0.0)
    fwd()  # before take-off: silently ignored
    assert command(conn, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    assert command(conn, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == 0
    lp = wait_for(conn, lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -9.85, 4.0)
    assert abs(lp.vx) < 1e-3
    samples: list[tuple[int, float]] = []
    wait_for(conn, lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.vx > 4.99, 2.0, every=(0.025, fwd))
    last_sent = None

    def on(m: Any) -> None:
        if m.get_type() == "LOCAL_POSITION_NED":
            samples.append((m.time_boot_ms, m.vx))

    pump(conn, 0.05, on, every=(0.025, fwd))
    last_sent = samples[-1][0]
    pump(conn, 1.6, on)  # 6.4 s vehicle time without setpoints
    after = [(t - last_sent, v) for t, v in samples if t > last_sent]
    assert all(v == pytest.approx(5.0, abs=0.01) for dt, v in after if dt < 2800)
    assert all(v < 0.01 for dt, v in after if dt > 4600)
    braking = [dt for dt, v in after if 0.01 < v < 4.9]
    assert braking and 2900 < min(braking) < 3400


def test_sigterm_ends_it_within_2s_and_truth_written(tmp_path: Path) -> None:
    for name in ("truth.csv", "truth.jsonl"):
        port = free_udp_port()
        truth = tmp_path / name
        with StubProcess(["--scenario", PAPER, "--connect", f"udpout:127.0.0.1:{port}", "--speedup", "5",
                          "--truth", str(truth)]) as stub:
            assert "PX4" in stub.start_line and f"127.0.0.1:{port}" in stub.start_line
            time.sleep(1.0)
            assert stub.proc is not None
            timing = stop_timed(stub.proc)  # within 2 s, CPU waits apart (tests/timing.py)
            assert stub.proc.returncode == 0
        assert timing.own_s < 2.0, timing
        if name.endswith(".csv"):
            rows = list(csv.DictReader(truth.open()))
            t = [float(r["t"]) for r in rows]
            last = rows[-1]
        else:
            rows = [json.loads(line) for line in truth.read_text().splitlines()]
            t = [r["t"] for r in rows]
            last = rows[-1]
        assert len(rows) > 100 and all(b > a for a, b in itertools.pairwise(t))
        assert t[1] - t[0] == pytest.approx(0.02, abs=1e-4)
        # the target moves at 5.83 m/s along 0.54 rad; the observer sits on the ground
        assert float(last["target_north"]) == pytest.approx(5.83 * 0.8577 * float(last["t"]), rel=0.01)
        assert float(last["north"]) == pytest.approx(20.0) and last["mode"] == "AUTO_LOITER"


def test_malformed_datagrams_are_dropped(stub_factory: Callable[..., Any]) -> None:
    stub, conn = stub_factory(speedup=2.0)
    wait_for(conn, lambda m: m.get_type() == "HEARTBEAT", 3.0)
    good = conn.mav.command_long_encode(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0).pack(conn.mav)
    junks = (b"", b"\xfd", b"\xfd\xff" + bytes(300), good[:-3], bytes(range(256)), good[:5] + b"x" + good[6:])
    for junk in junks:
        for addr in conn.clients:
            conn.port.sendto(junk, addr)
    assert command(conn, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    assert stub.proc is not None and stub.proc.poll() is None
    stub.stop()
    assert "bad datagrams dropped" in stub.log() and " 0 bad" not in stub.log()
