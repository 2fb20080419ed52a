"""Bad input: garbage floods while the service flies the stub, values that are not measurements, and
fuzzing of the message-handling core (codec -> MessageFilter -> the service's handler).

The flood test runs three processes over loopback: the stub, the service, and this test (a relay
between them that also injects from the autopilot's own address, plus a stray socket).
"""

from __future__ import annotations

import asyncio
import itertools
import math
import random
import re
import socket
import struct
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.config import AppConfig, from_mapping
from rangeloc_mav.mavlink.codec import MavCodec
from rangeloc_mav.service.app import Service
from rangeloc_mav.service.supervisor import Stream
from tests.test_robustness_common import (
    FakeAutopilot,
    ServiceProcess,
    StubProcess,
    UdpRelay,
    fake_config,
    flight_config,
    free_udp_port,
    kernel_rcvbuf,
    open_fake,
    pack,
    truth_rows,
    udp_socket_counters,
    wait_for,
    write_scenario,
)

SPEEDUP = 2.0
N_RANDOM = 100_000  # random datagrams: half from a stray socket, half from the autopilot's address
N_MALFORMED = 10_000  # malformed MAVLink frames from the autopilot's address, four kinds
RSS_MARGIN = 20 << 20  # the service's RSS may grow by at most 20 MiB over the flood
UNKNOWN_ID = 60_000  # not in the ardupilotmega dialect
assert UNKNOWN_ID not in mavlink2.mavlink_map


def malformed_frames(n: int, rng: random.Random) -> dict[str, list[bytes]]:
    """n frames, n/4 of each kind, built from valid autopilot frames (system 1, component 1)."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    valid = [
        bytes(mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(mav)),
        bytes(mavlink2.MAVLink_local_position_ned_message(1000, 500.0, 1.0, -10.0, 0, 0, 0).pack(mav)),
        bytes(mavlink2.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav)),
    ]
    radio = mavlink2.MAVLink(None, srcSystem=1, srcComponent=158)
    valid.append(bytes(mavlink2.MAVLink_distance_sensor_message(1000, 50, 60000, 1, 3, 7, 0, 0).pack(radio)))
    out: dict[str, list[bytes]] = {"bad_crc": [], "truncated": [], "unknown_id": [], "bad_length": []}
    k = n // 4
    for i in range(k):
        f = bytearray(rng.choice(valid))
        j = rng.randrange(10, len(f) - 2)  # a payload byte: the CRC no longer matches
        f[j] ^= 1 + rng.randrange(255)
        out["bad_crc"].append(bytes(f))
        out["truncated"].append(bytes(rng.choice(valid)[: rng.randrange(3, 11)]))  # cut in the header
        u = bytearray(rng.choice(valid))
        u[7:10] = (UNKNOWN_ID + i % 100).to_bytes(3, "little")
        out["unknown_id"].append(bytes(u))
        L = bytearray(rng.choice(valid))
        L[1] = 255  # longer than any of these messages' payloads; padded so the frame is "complete"
        out["bad_length"].append(bytes(L) + bytes(300))
    return out


# The flood is paced by what waits in the service's socket (rx_queue in /proc/net/udp): a burst goes
# out only once less than HIGH_WATER_DATAGRAMS' worth is queued, so neither the kernel (buffer full:
# dropped unread, uncountable by the app) nor the inbox's bound (256) needs to drop, however slowly a
# shared machine runs the service; and never faster than the original pace, 55,000 datagrams/s.
BURST = 50  # random datagrams per socket per burst (plus BURST // 5 malformed frames)
HIGH_WATER_DATAGRAMS = 100
MAX_RATE = 55_000  # datagrams/s offered at most
TRUESIZE = 1536  # kernel accounting (skb truesize) of one small loopback datagram, at most


@pytest.mark.slow
@pytest.mark.e2e
@pytest.mark.timeout(180)
def test_flood_of_garbage_while_tracking(tmp_path: Path) -> None:
    """100k random datagrams + 10k malformed frames while tracking: the vehicle keeps getting setpoints
    at the configured rate, every datagram is accounted for by reason in the service's summary, the
    stray sender never becomes the peer nor hears a reply, RSS stays within RSS_MARGIN.

    Accounting is exact, not hoped for: what the service never received (the kernel dropped it, socket
    buffer full) is read from the kernel's per-socket drop counter, and what the inbox dropped unparsed
    (its bound) from the summary; both are class-blind, so each class's count plus those losses must
    cover what was sent of it. The pacing above keeps those losses near zero; they are printed."""
    rng = random.Random(9)
    bad = malformed_frames(N_MALFORMED, rng)
    scenario = write_scenario(tmp_path / "scenario.yaml")
    port = free_udp_port()
    cfg = flight_config(port, tmp_path, speedup=SPEEDUP, scenario=scenario)
    rate_wall = cfg["guidance"]["setpoint_rate"] * SPEEDUP
    high_water = min(kernel_rcvbuf() // 4, HIGH_WATER_DATAGRAMS * TRUESIZE)
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stray.bind(("127.0.0.1", 0))
    stray.setblocking(False)
    # A stray "autopilot": valid heartbeat in OFFBOARD and a position, from another address.
    stray_mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    stray_hb = bytes(mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(stray_mav))
    sent_bad = dict.fromkeys(bad, 0)
    sent_stray = sent_junk = 0
    waited_s = 0.0
    try:
        with ServiceProcess(cfg, tmp_path) as svc, UdpRelay(port) as relay, StubProcess(
            ["--scenario", str(scenario), "--connect", f"udpout:127.0.0.1:{relay.port}", "--speedup",
             str(SPEEDUP), "--truth", str(tmp_path / "truth.csv"), "--quiet"]):
            wait_for(lambda: "setpoints: guidance" in svc.log(), 30, "guidance streaming")
            time.sleep(1.0)  # settle before the RSS baseline
            rss0 = svc.rss()
            junk = [rng.randbytes(rng.randrange(1, 280)) for _ in range(1000)]
            frames = [(kind, f) for kind, fs in bad.items() for f in fs]
            rng.shuffle(frames)

            def inject(data: bytes) -> bool:
                n = relay.injected
                relay.inject(data)
                return relay.injected > n

            def queued() -> int:
                c = udp_socket_counters(port)
                assert c is not None, "the service's socket is gone"
                return c[0]

            t_start = time.monotonic()
            deadline = t_start + 120.0
            i = 0
            while i < N_RANDOM // 2:
                t_wait = time.monotonic()
                while queued() > high_water:  # the service is behind: wait for it, bounded
                    assert time.monotonic() < deadline, "the service stopped reading its socket"
                    time.sleep(0.001)
                waited_s += time.monotonic() - t_wait
                for _ in range(BURST):
                    sent_junk += inject(junk[i % 1000])
                    try:
                        stray.sendto(junk[(i * 7) % 1000], ("127.0.0.1", port))
                        sent_stray += 1
                    except BlockingIOError:
                        pass
                    i += 1
                    if i % 5000 == 0:
                        stray.sendto(stray_hb, ("127.0.0.1", port))
                        sent_stray += 1
                for kind, f in frames[(i - BURST) // 5 : i // 5]:
                    sent_bad[kind] += inject(f)
                ahead = t_start + i * 2.2 / MAX_RATE - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
            t_end = time.monotonic()
            wait_for(lambda: queued() == 0, 30, "the service to read what is queued")
            time.sleep(0.2)  # what it read reaches the inbox's drain (microseconds; generous)
            kernel = udp_socket_counters(port)  # before the service closes its socket
            assert kernel is not None
            from_stub = relay.forwarded_to_service
            rss1 = svc.rss()
            assert svc.proc is not None and svc.proc.poll() is None, svc.log()[-2000:]
            during = [t for t in relay.setpoint_times if t_start <= t <= t_end]
            gaps = [b - a for a, b in itertools.pairwise(during)]
            code = svc.stop()
        with pytest.raises(BlockingIOError):
            stray.recvfrom(65535)  # the service never replied to the stray sender
    finally:
        stray.close()
    s = svc.summary()
    log = svc.log()
    flood_s = t_end - t_start
    link = s["links"]["autopilot"]
    kernel_drops = kernel[1]
    blind = kernel_drops + link["telemetry_dropped"] + link["priority_dropped"]  # class unknown
    print(f"flood {flood_s:.1f} s ({waited_s:.1f} s waiting for the service), "
          f"{len(during) / flood_s:.0f} setpoints/s (rate {rate_wall:g}), max gap {max(gaps) * 1e3:.0f} ms, "
          f"RSS {rss0 >> 20} -> {rss1 >> 20} MiB, bad {link['bad']}, stray {link['stray']} of {sent_stray}; "
          f"dropped unread by the kernel {kernel_drops}, by the inbox {link['telemetry_dropped']} "
          f"telemetry / {link['priority_dropped']} priority (peak {link['inbox_peak']})")
    assert code == 0 and s["handler_errors"] == 0
    assert sent_junk + sent_stray >= N_RANDOM and sum(sent_bad.values()) >= N_MALFORMED  # issue 9's load
    # The vehicle kept getting setpoints at (at least) the configured rate throughout.
    assert len(during) >= 0.9 * rate_wall * flood_s, (len(during), flood_s)
    assert max(gaps) < 4.0 / rate_wall, max(gaps)
    # Every datagram that reached the service's port is accounted for: from the peer (decoded or
    # not), stray, before the lock, dropped by the inbox, or dropped by the kernel. (The summary is
    # taken later than the relay's count: the stub's traffic since only adds.)
    counted = link["datagrams"] + link["stray"] + link["before_lock"]
    arrived = from_stub + relay.injected + sent_stray
    assert counted + blind >= arrived, (counted, blind, arrived, link)
    assert blind <= 0.1 * arrived, "the pacing failed: the per-class counts below mean little"
    # Per class: strays are counted as strays (and dropped undecoded), malformed frames by reason.
    assert sent_stray - blind <= link["stray"] <= sent_stray, (link["stray"], sent_stray, blind)
    for reason, n in sent_bad.items():
        assert link["bad"].get(reason, 0) + blind >= n, (reason, n, blind, link["bad"])
    assert link["bad"].get("bad_prefix", 0) + blind >= 0.5 * sent_junk  # most random datagrams
    assert log.count("peer is") == 1 and "silent for" not in log  # the stray never took the link
    assert rss1 - rss0 < RSS_MARGIN, (rss0, rss1)
    # Still tracking at the end (the state before SIGTERM), still in OFFBOARD in the stub's truth.
    assert re.search(r"(tracking|initialising) -> stopped", log), log[-3000:]
    rows = truth_rows(tmp_path / "truth.csv")
    flying = [r for r in rows if float(r["t"]) > float(rows[-1]["t"]) - 2.0 * SPEEDUP - 1.0]
    assert any(r["mode"] == "OFFBOARD" for r in flying)


def test_not_measurements_rejected_with_a_reason_by_the_running_service(tmp_path: Path) -> None:
    """DISTANCE_SENSOR 0 / below min / above max / UINT16_MAX and LOCAL_POSITION_NED with NaN, inf or a
    jump, sent by the autopilot peer to a real service process: none reaches the estimator, each is
    counted under its reason in the service's summary; covariance 255 is "unknown", not a sigma."""
    port = free_udp_port()
    cfg = fake_config(port, tmp_path)
    fake = FakeAutopilot(port)
    bad_ranges = {"zero distance": 0, "below min_distance": 10, "above max_distance": 60001,
                  "no reading (UINT16_MAX)": 65535}

    async def attack(ap: FakeAutopilot) -> None:
        await asyncio.sleep(1.5)
        for _ in range(5):
            for cm in bad_ranges.values():
                ap.send(ap.distance(cm))
            for x in (math.nan, math.inf, -math.inf):
                ap.send(pack(ap.ap, mavlink2.MAVLink_local_position_ned_message(
                    int(ap.t() * 1000), x, 0.0, -15.0, 0, 0, 0)))
            ap.send(pack(ap.ap, mavlink2.MAVLink_local_position_ned_message(
                int(ap.t() * 1000), ap.pos[0] + 5000.0, ap.pos[1], ap.pos[2], 0, 0, 0)))
            await asyncio.sleep(0.1)

    async def main() -> None:
        tr = await open_fake(fake)
        try:
            await fake.run(3.0, extra=attack)
        finally:
            tr.close()

    with ServiceProcess(cfg, tmp_path) as svc:
        asyncio.run(main())
        assert svc.stop() == 0
    s = svc.summary()
    assert s["handler_errors"] == 0
    for reason in bad_ranges:
        assert s["ranges_rejected_by_reason"].get(reason) == 5, s["ranges_rejected_by_reason"]
    assert s["messages_rejected"].get("position not finite") == 15
    assert s["messages_rejected"].get("position jump") == 5
    assert s["ranges_accepted"] >= 20  # the real ranges, all with covariance 255, were used
    assert s["setpoints_nonfinite"] == 0


# --- fuzzing the message-handling core -------------------------------------------------------------


def _valid_frames() -> list[bytes]:
    ap, radio = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 158)
    return [
        bytes(mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(ap)),
        bytes(mavlink2.MAVLink_local_position_ned_message(1000, 10.0, 1.0, -10.0, 1, 0, 0).pack(ap)),
        bytes(mavlink2.MAVLink_distance_sensor_message(1050, 50, 60000, 4000, 3, 7, 0, 255).pack(radio)),
        bytes(mavlink2.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0, 0, 0).pack(ap)),
        bytes(mavlink2.MAVLink_home_position_message(0, 0, 0, 0.0, 0.0, 0.0, [1, 0, 0, 0], 0, 0, 0).pack(ap)),
        bytes(mavlink2.MAVLink_command_ack_message(176, 0, 0, 0, 1, 191).pack(ap)),
    ]


VALID = _valid_frames()


@st.composite
def mutated_datagram(draw: st.DrawFn) -> bytes:
    """Structure-aware mutation of valid frames: byte flips, cuts, splices, length and id edits, and
    (half the time) a recomputed CRC so the mutated payload reaches the decoder and the filter."""
    frames = draw(st.lists(st.sampled_from(VALID), min_size=1, max_size=4))
    out = bytearray()
    for f in frames:
        b = bytearray(f)
        for _ in range(draw(st.integers(0, 4))):
            op = draw(st.sampled_from(["flip", "cut", "len", "id", "sys", "payload"]))
            if op == "flip":
                b[draw(st.integers(0, len(b) - 1))] ^= draw(st.integers(1, 255))
            elif op == "cut":
                b = b[: draw(st.integers(1, len(b)))]
            elif op == "len" and len(b) > 1:
                b[1] = draw(st.integers(0, 255))
            elif op == "id" and len(b) > 9:
                b[7:10] = draw(st.integers(0, (1 << 24) - 1)).to_bytes(3, "little")
            elif op == "sys" and len(b) > 6:
                b[5] = draw(st.sampled_from([0, 1, 2, 255]))
                b[6] = draw(st.sampled_from([0, 1, 158, 190, 191]))
            elif op == "payload" and len(b) > 12:
                i = draw(st.integers(10, len(b) - 3))
                special = draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e38, 0.0]))
                b[i : i + 4] = struct.pack("<f", special)
                b = b[: len(f)] if len(b) > len(f) else b
        if draw(st.booleans()) and len(b) >= 12 and b[0] == 0xFD:
            b = _recrc(b)
        out += b
    return bytes(out)


def _recrc(b: bytearray) -> bytearray:
    """Give a (possibly mutated) MAVLink 2 frame a correct CRC for its header's message id."""
    from pymavlink.generator.mavcrc import x25crc

    msgid = b[7] | (b[8] << 8) | (b[9] << 16)
    cls = mavlink2.mavlink_map.get(msgid)
    plen = b[1]
    if cls is None or len(b) < 10 + plen + 2:
        return b
    crc = x25crc(bytes(b[1 : 10 + plen]))
    crc.accumulate(struct.pack("B", cls.crc_extra))
    b[10 + plen : 12 + plen] = struct.pack("<H", crc.crc)
    return b[: 12 + plen]


def _service_for_fuzz() -> Service:
    cfg = from_mapping(AppConfig, {"logging": {"tlog_dir": None}, "link": {"url": "udpin:127.0.0.1:9"}})
    return Service(cfg, install_signals=False)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(mutated_datagram(), min_size=1, max_size=12))
def test_fuzz_codec_filter_and_service_handler(datagrams: list[bytes]) -> None:
    """Mutated frames through the codec and the service's own handler (filter, pose history,
    supervisor, localiser, streamer): nothing raises inside, nothing non-finite is streamed."""
    async def main() -> None:
        svc = _service_for_fuzz()
        sent: list[Any] = []
        svc._send = lambda msg: sent.append(msg) or True  # type: ignore[method-assign]
        codec = MavCodec(1, 191)
        for d in datagrams:
            for msg in codec.decode(d):
                svc._on_message(msg, None)  # type: ignore[arg-type]
        svc.streamer.stop()
        assert svc.handler_errors == 0
        for msg in sent:
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                assert all(math.isfinite(v) for v in (msg.vx, msg.vy, msg.vz, msg.yaw))
        assert codec.stats.datagrams == len(datagrams)

    asyncio.run(main())


def test_fuzz_reaches_the_handler() -> None:
    """The mutations are not all rejected by the CRC: re-CRC'd frames with edited payloads decode and
    reach the filter (else the fuzz above would only exercise the framing)."""
    rng = random.Random(3)
    codec = MavCodec(1, 191)
    decoded = 0
    for _ in range(2000):
        b = bytearray(rng.choice(VALID))
        i = rng.randrange(10, len(b) - 2)
        b[i] ^= 1 + rng.randrange(255)
        decoded += len(codec.decode(bytes(_recrc(b))))
    assert decoded > 1500


def test_streamer_never_sends_non_finite_when_the_service_is_fed_nan() -> None:
    """A command made of NaN (an estimator gone wrong) is replaced by a finite hold and counted."""
    async def main() -> None:
        svc = _service_for_fuzz()
        sent: list[Any] = []
        svc._send = lambda msg: sent.append(msg) or True  # type: ignore[method-assign]
        # fresh data, or the send path refuses to stream at all (safety.max_data_age)
        now = svc.now()
        svc.supervisor.heartbeat(now, flavour="px4", mode_ours=True, armed=True)
        svc.supervisor.position(now, 0.0, 0.0, 15.0)
        svc.supervisor.range_received(now)
        svc.streamer.set_stream(Stream.GUIDANCE)
        svc.streamer.set_command((math.nan, 1.0), math.inf)
        svc.streamer.stop()
        assert svc.streamer.nonfinite == 1
        assert sent and all(math.isfinite(m.vx) and math.isfinite(m.yaw) for m in sent)

    asyncio.run(main())


