"""URL parsing and MavlinkLink over real transports on 127.0.0.1: udpin locking, udpout, tcp, a pty."""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.mavlink import messages as m
from rangeloc_mav.mavlink.codec import MavCodec
from rangeloc_mav.mavlink.link import MavlinkLink
from rangeloc_mav.mavlink.tlog import LINK_SENT, TlogWriter, read_tlog
from rangeloc_mav.mavlink.transport import LinkError, LinkUrl, parse_url

# --- URLs -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin:0.0.0.0:14540", LinkUrl("udpin", "0.0.0.0", 14540)),
        ("udpin::14540", LinkUrl("udpin", "127.0.0.1", 14540)),
        ("udpin:14540", LinkUrl("udpin", "127.0.0.1", 14540)),
        ("udpin://127.0.0.1:14540", LinkUrl("udpin", "127.0.0.1", 14540)),
        ("udpout:10.0.0.2:14550", LinkUrl("udpout", "10.0.0.2", 14550)),
        ("tcp:localhost:5760", LinkUrl("tcp", "localhost", 5760)),
        ("udpin:[::1]:14540", LinkUrl("udpin", "::1", 14540)),
        ("/dev/ttyUSB0", LinkUrl("serial", device="/dev/ttyUSB0", baud=57600)),
        ("/dev/ttyACM0,921600", LinkUrl("serial", device="/dev/ttyACM0", baud=921600)),
        ("serial:/dev/ttyS1:115200", LinkUrl("serial", device="/dev/ttyS1", baud=115200)),
    ],
)
def test_parse_url(url: str, expected: LinkUrl) -> None:
    assert parse_url(url) == expected


@pytest.mark.parametrize(
    ("url", "problem"),
    [
        ("", "empty"),
        ("udpin:127.0.0.1:abc", "port 'abc' is not a number"),
        ("udpin:127.0.0.1:70000", "outside 1-65535"),
        ("udpout::14550", "missing host"),
        ("tcp:5760", "missing host"),
        ("udpin:127.0.0.1:", "missing port"),
        ("/dev/ttyUSB0,12345", "baud rate 12345 is not supported"),
        ("/dev/ttyUSB0,fast", "baud rate 'fast' is not a number"),
        ("udp:14550", "udp: is not supported"),
        ("http://x:1", "unknown scheme 'http'"),
        ("localhost", "expected udpin:HOST:PORT"),
    ],
)
def test_parse_url_errors_are_one_line_and_name_the_problem(url: str, problem: str) -> None:
    with pytest.raises(ValueError) as exc:
        parse_url(url)
    assert problem in str(exc.value) and "\n" not in str(exc.value)


# --- helpers ----------------------------------------------------------------------------------


def run(coro: Awaitable[Any], timeout: float = 10.0) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout))


async def until(cond: Callable[[], bool], timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.005)


def ap_heartbeat(system: int = 1, autopilot: int = mavlink2.MAV_AUTOPILOT_PX4) -> Any:
    return mavlink2.MAVLink_heartbeat_message(2, autopilot, 0, 6 << 16, 4, 3)


def udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


async def recv(s: socket.socket, timeout: float = 2.0) -> bytes:
    return await asyncio.wait_for(asyncio.get_running_loop().sock_recv(s, 4096), timeout)


def drain(s: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(s.recv(4096))
        except BlockingIOError:
            return out


# --- udpin ------------------------------------------------------------------------------------


def test_udpin_locks_on_the_autopilot_heartbeat_and_ignores_strays(tmp_path: Path) -> None:
    async def main() -> None:
        got: list[Any] = []
        tlog = TlogWriter(tmp_path, 1 << 20, 1 << 22, 0)
        link = MavlinkLink("udpin:127.0.0.1:0", MavCodec(1, 191), lambda msg, _l: got.append(msg), tlog=tlog)
        await link.open()
        addr = link.local_address
        autopilot, stray = udp_socket(), udp_socket()
        ap, st_codec = MavCodec(1, 1), MavCodec(1, 1)
        try:
            # Before any heartbeat: nothing dispatched, nowhere to send.
            autopilot.sendto(ap.encode(mavlink2.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0)), addr)
            # A GCS heartbeat (autopilot INVALID) and a spoof from another system do not lock.
            stray.sendto(st_codec.encode(ap_heartbeat(autopilot=mavlink2.MAV_AUTOPILOT_INVALID)), addr)
            stray.sendto(MavCodec(2, 1).encode(ap_heartbeat()), addr)
            await until(lambda: link.stats.before_lock == 3)
            assert link.peer is None and got == []
            assert link.send(m.heartbeat()) is False
            assert (link.stats.send_no_peer, link.stats.send_dropped) == (1, 0)  # nowhere yet: no drop

            autopilot.sendto(ap.encode(ap_heartbeat()), addr)
            await until(lambda: len(got) == 1)
            assert link.peer == autopilot.getsockname()
            assert link.last_heartbeat_time is not None

            # Now the stray sends a perfectly valid autopilot heartbeat: ignored, undecoded.
            for _ in range(5):
                stray.sendto(st_codec.encode(ap_heartbeat()), addr)
            autopilot.sendto(ap.encode(m.statustext("still me")), addr)
            await until(lambda: len(got) == 2)
            await until(lambda: link.stats.stray == 5)
            assert link.peer == autopilot.getsockname()

            assert link.send(m.velocity_setpoint(1, 1, 1, 1.0, 2.0, 0.0, 0.5))
            data = await recv(autopilot)
            sp = MavCodec(1, 1).decode(data)[0]
            assert sp.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and sp.get_srcComponent() == 191
            await asyncio.sleep(0.05)
            assert drain(stray) == []  # nothing ever went to the stray
        finally:
            link.close()
            tlog.close()
            autopilot.close()
            stray.close()
        recs = list(read_tlog(tlog.path))
        assert [(r.link_number, r.msg.get_type()) for r in recs] == [
            (0, "HEARTBEAT"),
            (0, "STATUSTEXT"),
            (LINK_SENT, "SET_POSITION_TARGET_LOCAL_NED"),
        ]

    run(main())


def test_udpin_relock_only_after_silence() -> None:
    async def main() -> None:
        link = MavlinkLink("udpin:127.0.0.1:0", MavCodec(1, 191), lambda *_: None, relock_after_s=0.2)
        await link.open()
        a, b = udp_socket(), udp_socket()
        try:
            a.sendto(MavCodec(1, 1).encode(ap_heartbeat()), link.local_address)
            await until(lambda: link.peer == a.getsockname())
            b.sendto(MavCodec(1, 1).encode(ap_heartbeat()), link.local_address)
            await until(lambda: link.stats.stray == 1)
            await asyncio.sleep(0.3)  # the locked peer has been silent longer than relock_after_s
            b.sendto(MavCodec(1, 1).encode(ap_heartbeat()), link.local_address)
            await until(lambda: link.peer == b.getsockname())
        finally:
            link.close()
            a.close()
            b.close()

    run(main())


def test_range_link_without_autopilot_heartbeat_locks_on_first_valid_sender(
        caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        got: list[Any] = []
        link = MavlinkLink(
            "udpin:127.0.0.1:0",
            MavCodec(1, 191),
            lambda msg, _l: got.append(msg),
            link_number=1,
            expect_system=None,
            name="range",
        )
        await link.open()
        radio, stray = udp_socket(), udp_socket()
        try:
            stray.sendto(b"garbage", link.local_address)
            ds = mavlink2.MAVLink_distance_sensor_message(1, 20, 20000, 5000, 3, 7, 0, 0)
            radio.sendto(MavCodec(1, 158).encode(ds), link.local_address)
            await until(lambda: len(got) == 1)
            stray.sendto(MavCodec(1, 158).encode(ds), link.local_address)
            await until(lambda: link.stats.stray == 1)
            assert link.peer == radio.getsockname() and len(got) == 1
            assert link.stats.bad["bad_prefix"] == 1
            radio.sendto(b"more garbage", link.local_address)
            await until(lambda: link.stats.bad["bad_prefix"] == 2)
            # said once, with what it was; every drop counted, the first one's start in the summary
            said = [r.getMessage() for r in caplog.records if "dropped input" in r.getMessage()]
            assert len(said) == 1 and "bad_prefix" in said[0] and "'garbage'" in said[0], said
            assert link.stats.as_dict()["first_bad"] == {"bad_prefix": b"garbage".hex()}
        finally:
            link.close()
            radio.close()
            stray.close()

    with caplog.at_level(logging.WARNING, logger="rangeloc_mav"):
        run(main())


def test_range_link_locks_on_the_radio_not_a_stray_heartbeat_and_relocks_after_silence(
        caplog: pytest.LogCaptureFixture) -> None:
    """Found by fuzzing (2026-12-25): one ground-station HEARTBEAT reaching the radio's port first
    took the range link for good (the radio's ranges then counted as stray: no range, no guidance),
    and a radio that restarted on another port never got it back. With the service's lock_on (the
    range source's DISTANCE_SENSOR) and relock_after_s, neither happens."""
    async def main() -> None:
        got: list[Any] = []
        source = m.RangeSource(1, 158, 7)
        link = MavlinkLink("udpin:127.0.0.1:0", MavCodec(1, 191), lambda msg, _l: got.append(msg),
                           link_number=1, expect_system=None, name="range", lock_on=source.sent,
                           relock_after_s=0.2)
        await link.open()
        gcs, radio, rebooted = udp_socket(), udp_socket(), udp_socket()
        ds = mavlink2.MAVLink_distance_sensor_message(1, 20, 20000, 5000, 3, 7, 0, 0)
        try:
            gcs.sendto(MavCodec(255, 190).encode(ap_heartbeat()), link.local_address)
            await until(lambda: link.stats.before_lock == 1)
            radio.sendto(MavCodec(1, 158).encode(ds), link.local_address)
            await until(lambda: len(got) == 1)
            assert link.peer == radio.getsockname()
            rebooted.sendto(MavCodec(1, 158).encode(ds), link.local_address)
            await until(lambda: link.stats.stray == 1)  # while the radio talks, nobody takes over
            await asyncio.sleep(0.3)  # silent longer than relock_after_s
            gcs.sendto(MavCodec(255, 190).encode(ap_heartbeat()), link.local_address)
            await until(lambda: link.stats.before_lock == 2)  # still not a heartbeat's
            rebooted.sendto(MavCodec(1, 158).encode(ds), link.local_address)
            await until(lambda: link.peer == rebooted.getsockname() and len(got) == 2)
        finally:
            link.close()
            for sock in (gcs, radio, rebooted):
                sock.close()

    with caplog.at_level(logging.WARNING, logger="rangeloc_mav"):
        run(main())
    # what did not lock it is said once, with its ids (a radio configured with the wrong ids would
    # otherwise leave no trace: its datagrams are neither dispatched nor in the tlog)
    said = [r.getMessage() for r in caplog.records if "is not the sender it waits for" in r.getMessage()]
    assert len(said) == 1 and "HEARTBEAT from 255/190" in said[0], said


def test_udpin_port_in_use_is_a_one_line_error() -> None:
    async def main() -> None:
        s = udp_socket()
        port = s.getsockname()[1]
        try:
            link = MavlinkLink(f"udpin:127.0.0.1:{port}", MavCodec(1, 191), lambda *_: None)
            with pytest.raises(LinkError, match=f"cannot listen on 127.0.0.1:{port}"):
                await link.open()
        finally:
            s.close()

    run(main())


def test_garbage_flood_on_udpin_is_counted_and_link_keeps_working() -> None:
    async def main() -> None:
        got: list[Any] = []
        link = MavlinkLink("udpin:127.0.0.1:0", MavCodec(1, 191), lambda msg, _l: got.append(msg))
        await link.open()
        ap = udp_socket()
        rng = __import__("random").Random(3)
        try:
            ap.sendto(MavCodec(1, 1).encode(ap_heartbeat()), link.local_address)
            await until(lambda: len(got) == 1)
            for i in range(300):  # from the peer itself: decoded, counted, dropped
                ap.sendto(rng.randbytes(rng.randint(1, 280)), link.local_address)
                if i % 50 == 0:
                    await asyncio.sleep(0.001)
            ap.sendto(MavCodec(1, 1).encode(m.statustext("alive")), link.local_address)
            await until(lambda: len(got) == 2)
            assert sum(link.stats.bad.values()) >= 300
        finally:
            link.close()
            ap.close()

    run(main())


# --- udpout -----------------------------------------------------------------------------------


def test_udpout_sends_first_and_receives_replies() -> None:
    async def main() -> None:
        vehicle = udp_socket()
        got: list[Any] = []
        url = f"udpout:127.0.0.1:{vehicle.getsockname()[1]}"
        link = MavlinkLink(url, MavCodec(1, 191), lambda msg, _l: got.append(msg))
        await link.open()
        try:
            assert link.send(m.heartbeat())
            data, addr = await asyncio.get_running_loop().sock_recvfrom(vehicle, 4096)
            assert MavCodec(1, 1).decode(data)[0].get_type() == "HEARTBEAT"
            vehicle.sendto(MavCodec(1, 1).encode(ap_heartbeat()), addr)
            await until(lambda: len(got) == 1)
            assert link.last_heartbeat_time is not None
        finally:
            link.close()
            vehicle.close()

    run(main())


# --- tcp --------------------------------------------------------------------------------------


def test_tcp_client_with_a_real_server_and_reconnect(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("rangeloc_mav.mavlink.transport.RECONNECT_DELAY_S", 0.05)

    async def main() -> None:
        writers: list[asyncio.StreamWriter] = []
        received = bytearray()

        async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            writers.append(writer)
            while data := await reader.read(4096):
                received.extend(data)

        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        got: list[Any] = []
        link = MavlinkLink(f"tcp:127.0.0.1:{port}", MavCodec(1, 191), lambda msg, _l: got.append(msg))
        await link.open()
        ap = MavCodec(1, 1)
        try:
            await until(lambda: len(writers) == 1)
            data = ap.encode(ap_heartbeat()) + ap.encode(m.statustext("split"))
            writers[0].write(data[:7])  # frames straddle TCP reads
            await writers[0].drain()
            await asyncio.sleep(0.02)
            writers[0].write(data[7:])
            await until(lambda: len(got) == 2)
            assert link.send(m.heartbeat())
            await until(lambda: len(received) > 0)
            assert MavCodec(1, 1).decode(bytes(received))[0].get_srcComponent() == 191

            writers[0].close()  # the server drops us: the link reconnects by itself
            await until(lambda: len(writers) == 2, timeout=3)
            writers[1].write(ap.encode(ap_heartbeat()))
            await until(lambda: len(got) == 3)
        finally:
            link.close()
            server.close()
            await server.wait_closed()

    run(main())


# --- serial over a pty ------------------------------------------------------------------------


def test_serial_on_a_pty() -> None:
    async def main() -> None:
        master, slave = os.openpty()
        path = os.ttyname(slave)
        got: list[Any] = []
        link = MavlinkLink(f"serial:{path}:115200", MavCodec(1, 191), lambda msg, _l: got.append(msg))
        await link.open()
        ap = MavCodec(1, 1)
        try:
            frames = ap.encode(ap_heartbeat()) + ap.encode(m.statustext("over serial"))
            os.write(master, frames[:5])
            await asyncio.sleep(0.02)
            os.write(master, frames[5:])
            await until(lambda: len(got) == 2)
            assert got[1].text == "over serial"
            assert link.send(m.heartbeat())
            os.set_blocking(master, False)
            await asyncio.sleep(0.05)
            out = os.read(master, 4096)
            msgs = MavCodec(1, 1).decode(out)
            assert [x.get_type() for x in msgs] == ["HEARTBEAT"]  # raw mode: no CR/LF mangling
        finally:
            link.close()
            os.close(master)
            os.close(slave)

    run(main())


def test_serial_missing_device_retries_without_raising(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("rangeloc_mav.mavlink.transport.RECONNECT_DELAY_S", 0.05)

    async def main() -> None:
        link = MavlinkLink("/dev/does-not-exist-rl,57600", MavCodec(1, 191), lambda *_: None)
        await link.open()
        assert not link.connected and link.send(m.heartbeat()) is False
        await asyncio.sleep(0.12)
        link.close()

    run(main())


def test_link_throughput_through_the_event_loop(capsys: pytest.CaptureFixture[str]) -> None:
    """Receive + decode + dispatch through the event loop (read callback -> bounded inbox -> one drain per
    loop iteration, which also empties the socket: docs/mavlink.md "Receive path and overload"): all
    10,000 messages arrive, none dropped by the inbox, and the rate is printed.

    The headroom over issue 10's 5,000 msg/s load is a speed figure (measured 40k-120k msg/s on the
    shared 2-core machine): `rangeloc-mav bench` and docs/mavlink.md report it. Asserted is only a
    defect bound, 1,000 msg/s: a timer or a sleep per datagram instead of the loop's own reads puts
    the rate at a few hundred msg/s; a busy machine does not."""

    async def main() -> float:
        got = 0

        def on_message(_msg: Any, _link: MavlinkLink) -> None:
            nonlocal got
            got += 1

        link = MavlinkLink("udpin:127.0.0.1:0", MavCodec(1, 191), on_message)
        await link.open()
        ap = udp_socket()
        c = MavCodec(1, 1)
        ap.sendto(c.encode(ap_heartbeat()), link.local_address)
        await until(lambda: got == 1)
        lpn = mavlink2.MAVLink_local_position_ned_message(1, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3)
        att = mavlink2.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
        datagram = c.encode(lpn) + c.encode(att) + c.encode(lpn) + c.encode(att)
        t0 = time.perf_counter()
        try:
            for _ in range(100):
                for _ in range(25):
                    ap.sendto(datagram, link.local_address)
                await asyncio.sleep(0)
            await until(lambda: got == 1 + 10_000, timeout=30)
            assert link.stats.telemetry_dropped == 0 and link.stats.priority_dropped == 0
        finally:
            link.close()
            ap.close()
        return 10_000 / (time.perf_counter() - t0)

    rate = run(main(), timeout=60)
    with capsys.disabled():
        print(f"\nlink receive + dispatch: {rate:,.0f} msg/s")
    assert rate > 1_000  # a defect bound, not the speed goal (see the docstring)
