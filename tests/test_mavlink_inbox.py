"""The link's bounded, prioritised receive inbox: the pure rule, then a real UDP socket on 127.0.0.1."""

from __future__ import annotations

import asyncio
import dataclasses
import socket
import statistics
import threading
import time
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.mavlink import messages as m
from rangeloc_mav.mavlink.codec import MavCodec
from rangeloc_mav.mavlink.link import Inbox, MavlinkLink, is_priority

pytestmark = pytest.mark.timeout(60)

AP = MavCodec(1, 1)
RADIO = MavCodec(7, 158)  # ranges from another system: priority does not depend on the sender


def attitude(t: int = 0) -> bytes:
    return AP.encode(mavlink2.MAVLink_attitude_message(t, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))


def rng(cm: int) -> bytes:
    return RADIO.encode(mavlink2.MAVLink_distance_sensor_message(0, 20, 4000, cm, 10, 0, 25, 0))


def heartbeat() -> bytes:
    return AP.encode(mavlink2.MAVLink_heartbeat_message(2, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4, 3))


def ack() -> bytes:
    return AP.encode(mavlink2.MAVLink_command_ack_message(400, 0))


def text() -> bytes:
    return AP.encode(m.statustext("hello"))


# --- the priority peek ------------------------------------------------------------------------


def test_is_priority_reads_every_frame_header() -> None:
    assert is_priority(rng(100)) and is_priority(heartbeat()) and is_priority(ack()) and is_priority(text())
    assert not is_priority(attitude())
    assert not is_priority(attitude() + attitude())
    assert is_priority(attitude() + attitude() + rng(100))  # any frame in the datagram counts
    assert is_priority(b"\x00junk" + rng(100))  # resynchronises at the next start marker
    v1_range = bytes([0xFE, 14, 0, 1, 1, mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR]) + bytes(16)
    v1_att = bytes([0xFE, 28, 0, 1, 1, mavlink2.MAVLINK_MSG_ID_ATTITUDE]) + bytes(30)
    assert is_priority(v1_range) and not is_priority(v1_att) and is_priority(v1_att + v1_range)
    signed = bytearray(attitude())
    signed[2] |= 0x01
    signed += bytes(13)  # signature block: the next frame starts after it
    assert is_priority(bytes(signed) + ack()) and not is_priority(bytes(signed))
    assert not is_priority(b"") and not is_priority(rng(100)[:9])  # truncated header: not priority


# --- the pure rule ----------------------------------------------------------------------------


def backlog(labels: str) -> list[tuple[bytes, str]]:
    """T telemetry, R range, H heartbeat, A COMMAND_ACK, S STATUSTEXT, M ATTITUDE+range in one datagram."""
    make = {"T": attitude, "R": lambda: rng(100), "H": heartbeat, "A": ack, "S": text,
            "M": lambda: attitude() + rng(100)}
    return [(make[c](), f"{c}{i}") for i, c in enumerate(labels)]


def kept_after_trim(labels: str, **bounds: int) -> tuple[list[str], tuple[int, int]]:
    inbox = Inbox(**bounds)
    for data, tag in backlog(labels):
        inbox.push(data, tag)  # the tag stands in for the sender's address
    counts = inbox.trim()
    return [tag for _data, tag in inbox.take()], counts


def test_trim_drops_exactly_the_oldest_telemetry_and_never_priority() -> None:
    #              0123456789012
    kept, counts = kept_after_trim("TRTTHTTMATSTT", max_datagrams=6, hard_max_datagrams=20)
    # 13 waiting, bound 6: the 7 oldest telemetry datagrams go (T0 T2 T3 T5 T6 T9 T11), order kept.
    assert kept == ["R1", "H4", "M7", "A8", "S10", "T12"]
    assert counts == (7, 0)
    # Within the bound: nothing is dropped, nothing is even looked at.
    assert kept_after_trim("TTRT", max_datagrams=4)[1] == (0, 0)


def test_trim_by_bytes_and_when_only_priority_waits() -> None:
    size = len(attitude())
    kept, counts = kept_after_trim("TTTRTT", max_bytes=3 * size, hard_max_bytes=100 * size)
    assert kept == ["R3", "T4", "T5"] and counts == (3, 0)
    # More priority datagrams than the bound: all kept (telemetry still goes) ...
    kept, counts = kept_after_trim("RTRHRTR", max_datagrams=2, hard_max_datagrams=10)
    assert kept == ["R0", "R2", "H3", "R4", "R6"] and counts == (2, 0)
    # ... up to the hard maximum, beyond which the oldest of them go, counted apart.
    kept, counts = kept_after_trim("RTRHRTR", max_datagrams=2, hard_max_datagrams=3)
    assert kept == ["H3", "R4", "R6"] and counts == (2, 2)


def test_push_reports_the_hard_limit_and_bounds_are_checked() -> None:
    inbox = Inbox(max_datagrams=1, hard_max_datagrams=2)
    assert not inbox.push(attitude(), 0) and not inbox.push(attitude(), 1)
    assert inbox.over_bound and inbox.push(attitude(), 2)
    with pytest.raises(ValueError):
        Inbox(max_datagrams=10, hard_max_datagrams=5)


# --- a real socket ----------------------------------------------------------------------------


def run(coro: Awaitable[Any], timeout: float = 30.0) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout))


async def until(cond: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.005)


BOUND, HARD = 64, 256
N_RANGES = 20
KERNEL_BYTES_PER_DATAGRAM = 1000  # a ~50-byte datagram costs ~830 bytes of SO_RCVBUF on loopback


def test_blocked_loop_delivers_every_range_and_drops_old_telemetry() -> None:
    """Loop blocked 200 ms while 2,000 ATTITUDE and 20 DISTANCE_SENSOR datagrams arrive.

    The kernel must hold all of them (the link asks for SO_RCVBUF 1 MiB; checked below, and the
    telemetry count is scaled down where rmem_max is small) so that the inbox's rule, with a
    bound far below what the kernel holds, is what decides. Without the rule every datagram is
    decoded in arrival order and nothing is counted as dropped; with the old synchronous path
    there is no inbox at all.
    """

    async def main() -> None:
        got: list[Any] = []
        link = MavlinkLink("udpin:127.0.0.1:0", MavCodec(1, 191), lambda msg, _l: got.append(msg),
                           inbox_max=BOUND, inbox_hard_max=HARD)
        await link.open()
        addr = link.local_address
        ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ap.bind(("127.0.0.1", 0))
        try:
            ap.sendto(heartbeat(), addr)
            await until(lambda: len(got) == 1)
            sock = link._transport.udp_socket  # type: ignore[attr-defined]
            rcvbuf = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)  # what the kernel holds
            n_tel = min(2000, rcvbuf // KERNEL_BYTES_PER_DATAGRAM - 2 * N_RANGES)
            assert n_tel >= 4 * BOUND, f"SO_RCVBUF {rcvbuf} too small for the test"
            every = n_tel // N_RANGES
            started, sent = threading.Event(), threading.Event()

            def peer() -> None:
                started.wait(5)
                r = 0
                for i in range(n_tel):
                    ap.sendto(attitude(i), addr)  # time_boot_ms = sequence number
                    if i % every == every - 1 and r < N_RANGES:
                        r += 1
                        ap.sendto(rng(r), addr)
                sent.set()

            def block() -> None:  # a handler that hogs the loop
                t0 = time.monotonic()
                started.set()
                sent.wait(5)
                time.sleep(max(0.0, 0.2 - (time.monotonic() - t0)))

            thread = threading.Thread(target=peer, daemon=True)
            thread.start()
            asyncio.get_running_loop().call_soon(block)
            await asyncio.sleep(0)
            thread.join(5)
            st = link.stats
            await until(lambda: st.messages + st.telemetry_dropped >= 1 + n_tel + N_RANGES)
            await asyncio.sleep(0.05)
        finally:
            link.close()
            ap.close()
        ranges = [msg.current_distance for msg in got if msg.get_type() == "DISTANCE_SENSOR"]
        tel = [msg.time_boot_ms for msg in got if msg.get_type() == "ATTITUDE"]
        print(f"\n{n_tel} telemetry + {N_RANGES} ranges: {len(tel)} telemetry delivered, "
              f"{st.telemetry_dropped} dropped, inbox peak {st.inbox_peak} (bound {BOUND}, hard {HARD})")
        check_blocked_loop(ranges, tel, st, n_tel)
        # The check can fail: the ranges a rule without priority delivered (run once as a mutant:
        # [2, 5, 10, 15, 20]), and drops that were not counted, are rejected.
        with pytest.raises(AssertionError, match="every range"):
            check_blocked_loop([2, 5, 10, 15, 20], tel, st, n_tel)
        with pytest.raises(AssertionError, match="delivered"):
            uncounted = dataclasses.replace(st, telemetry_dropped=st.telemetry_dropped - 1)
            check_blocked_loop(ranges, tel, uncounted, n_tel)

    run(main())


def check_blocked_loop(ranges: list[int], tel: list[int], st: Any, n_tel: int) -> None:
    assert ranges == list(range(1, N_RANGES + 1)), f"not every range, in order: {ranges}"
    assert st.priority_dropped == 0
    # Telemetry was dropped by the rule, counted, and the kernel dropped nothing.
    assert st.telemetry_dropped >= n_tel // 2
    assert len(tel) + st.telemetry_dropped == n_tel, \
        f"{len(tel)} delivered + {st.telemetry_dropped} dropped != {n_tel} sent"
    # Oldest first: #0 is handled alone before the backlog is seen (the drain reads the socket
    # after processing); #1 is then the oldest waiting and goes; the newest stays.
    assert tel == sorted(tel) and tel[-1] == n_tel - 1 and 1 not in tel
    assert st.inbox_peak <= HARD  # memory bounded: never more than the hard cap waiting


def test_a_lone_range_is_handled_in_the_next_loop_iteration() -> None:
    """Read callback -> on_message for a datagram arriving alone: one call_soon, i.e. handled in the
    very next loop iteration. Asserted by order, not by the clock: a marker call_soon'd right after the
    read callback must find the range already dispatched (a timer or a poll would run after it).
    The latency is printed (docs/mavlink.md: p50 ~34 us); its bound here is a defect bound only."""

    async def main() -> list[float]:
        t_in: list[float] = []
        lat: list[float] = []
        marks: list[tuple[int, int]] = []  # (datagrams read, ranges dispatched) at each marker
        loop = asyncio.get_running_loop()

        def on_message(msg: Any, _link: MavlinkLink) -> None:
            if msg.get_type() == "DISTANCE_SENSOR":
                lat.append(time.perf_counter() - t_in[-1])

        link = MavlinkLink("udpin:127.0.0.1:0", MavCodec(1, 191), on_message)
        await link.open()
        tr = link._transport
        inner = tr.on_data

        def timed(data: bytes, addr: Any) -> None:
            t_in.append(time.perf_counter())
            inner(data, addr)
            loop.call_soon(lambda: marks.append((len(t_in), len(lat))))

        tr.on_data = timed
        ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            ap.sendto(heartbeat(), link.local_address)
            await until(lambda: link.peer is not None)
            for i in range(200):
                ap.sendto(rng(100 + i), link.local_address)
                await until(lambda i=i: len(lat) == i + 1)
        finally:
            link.close()
            ap.close()
        # the heartbeat was read first; then range i is datagram i + 2 and must be dispatched by its marker
        assert len(marks) == len(t_in) == 201
        assert all(n_ranges == n_read - 1 for n_read, n_ranges in marks), marks
        return lat

    lat = run(main())
    p50 = statistics.median(lat) * 1e6
    print(f"\nread callback -> on_message, lone range: p50 {p50:.1f} us, max {max(lat) * 1e6:.1f} us")
    assert p50 < 2000.0  # a defect bound (a 1 ms+ timer or poll in the path), not the speed figure
