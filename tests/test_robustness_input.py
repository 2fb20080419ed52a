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
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.config import AppConfig, from_mapping
from rangeloc_mav.mavlink.codec import MavCodec
from rangeloc_mav.mavlink.tlog import LINK_AUTOPILOT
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


def strict_tlog_scan(path: Path) -> tuple[Counter[int], int]:
    """Walk a tlog record by record (8-byte timestamp + one MAVLink frame) without the reader's
    forgiveness (read_tlog skips a damaged frame and slides over garbage): (frames per link, malformed
    records). A malformed record is a frame that does not decode with a valid CRC, an unknown message
    id, or bytes that are not a record at all (the walk then resynchronises byte by byte, each
    skipped run counting once)."""
    data = path.read_bytes()
    mav = mavlink2.MAVLink(None)
    links: Counter[int] = Counter()
    malformed, i, n, sliding = 0, 0, len(data), False
    while i < n:
        j = i + 8
        if j + 3 > n or data[j] not in (mavlink2.PROTOCOL_MARKER_V2, mavlink2.PROTOCOL_MARKER_V1):
            malformed += not sliding
            sliding, i = True, i + 1
            continue
        if data[j] == mavlink2.PROTOCOL_MARKER_V2:
            flen = 12 + data[j + 1] + (13 if data[j + 2] & mavlink2.MAVLINK_IFLAG_SIGNED else 0)
        else:
            flen = 8 + data[j + 1]
        try:
            msg = mav.decode(bytearray(data[j : j + flen])) if j + flen <= n else None
        except Exception:
            msg = None
        if msg is None or msg.get_type().startswith("UNKNOWN_") or msg.get_type() == "BAD_DATA":
            malformed += not sliding
            sliding, i = True, i + 1
            continue
        sliding = False
        links[int.from_bytes(data[i:j], "big") & 3] += 1
        i = j + flen
    return links, malformed


def check_tlog_clean(path: Path, from_stub: int) -> None:
    """The bad-input row's "none is written to the tlog": every record of the file is a whole, valid,
    known frame, and no more frames are logged as received from the autopilot than the stub sent (the
    110,000 injected datagrams are all undecodable or strays: a single one logged would show)."""
    links, malformed = strict_tlog_scan(path)
    assert malformed == 0, f"{malformed} malformed record(s) in the tlog"
    assert links[LINK_AUTOPILOT] <= from_stub, (links, from_stub)


def check_flood_rate(during: list[float], t_start: float, t_end: float, rate_wall: float) -> None:
    """The vehicle kept getting setpoints at (at least) the configured rate throughout: 90 % of it over
    the whole flood, at least half of it in every 1 s window (one late wake-up of a busy core costs a
    setpoint or two, not half a second's worth), and never a gap of 10 periods (a stalled loop)."""
    flood_s = t_end - t_start
    assert len(during) >= 0.9 * rate_wall * flood_s, f"{len(during)} setpoints in {flood_s:.1f} s"
    for w in [t_start + 0.25 * k for k in range(int((flood_s - 1.0) / 0.25) + 1)]:
        n = sum(w <= t < w + 1.0 for t in during)
        assert n >= 0.5 * rate_wall, f"{n} setpoints in the 1 s from {w - t_start:.2f} s (rate {rate_wall:g})"
    gaps = [b - a for a, b in itertools.pairwise(during)]
    assert max(gaps) < 10.0 / rate_wall, f"setpoints {max(gaps):.3f} s apart"


def check_flood_accounting(link: dict[str, Any], blind: int, *, arrived: int, sent_stray: int,
                           sent_bad: dict[str, int], sent_junk: int, log: str) -> None:
    """Every datagram that reached the service's port is accounted for: from the peer (decoded or not),
    stray, before the lock, dropped by the inbox, or dropped by the kernel (the summary is taken later
    than the relay's count: the stub's traffic since only adds). Per class: strays are counted as
    strays (and dropped undecoded), malformed frames by reason; the stray never took the link.

    The class-blind losses (the kernel's and the inbox's drops) are not allowed to cover a whole class:
    the inbox drops the oldest non-priority datagrams, and the classes arrive shuffled together, so
    each loses about the same fraction p = blind / arrived of its datagrams (a little more, as the
    priority ones are never dropped); each class's counter must hold all but 3 p of it. (The earlier
    rule, counter + blind >= sent, was vacuous: the inbox drops thousands, 6,446 in one run, more than
    any class's 2,500, so a class whose counter stayed at 0 passed.)"""
    counted = link["datagrams"] + link["stray"] + link["before_lock"]
    assert counted + blind >= arrived, (counted, blind, arrived, link)
    # The pacing watches the kernel's queue, which the drain empties into the inbox, so on a busy
    # machine the inbox's bound drops more (15,049 of 110,815 seen at a load average of 4.7 on 2
    # cores); the rule below still holds every class to most of its count up to a quarter.
    assert blind <= 0.25 * arrived, "the pacing failed: the per-class counts below mean little"
    p = blind / arrived

    def share(n: int) -> float:  # what a class of n must have counted, at least
        return n * (1.0 - 3.0 * p) - 20

    assert share(sent_stray) <= link["stray"] <= sent_stray, ("stray", link["stray"], sent_stray, blind)
    for reason, n in sent_bad.items():
        assert link["bad"].get(reason, 0) >= share(n), (reason, n, blind, link["bad"])
    assert link["bad"].get("bad_prefix", 0) + blind >= 0.5 * sent_junk  # most random datagrams
    assert log.count("peer is") == 1 and "silent for" not in log, "the stray sender took the link"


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
            stub_total = relay.forwarded_to_service  # everything the stub sent, up to the stop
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
    check_flood_rate(during, t_start, t_end, rate_wall)
    # The check can fail: the stream at half the rate is rejected (a garbage path that starves the loop,
    # run once as a mutant, 1 ms per junk datagram, failed with "730 setpoints in 77.1 s").
    with pytest.raises(AssertionError, match="setpoints"):
        check_flood_rate(during[::2], t_start, t_end, rate_wall)
    # Nothing malformed reached the tlog (and the check can fail: the same file with one of the
    # injected frames appended as a record is rejected).
    (tlog,) = tmp_path.glob("*.tlog")
    check_tlog_clean(tlog, stub_total)
    broken = tmp_path / "broken.tlog"
    broken.write_bytes(tlog.read_bytes() + (1 << 20).to_bytes(8, "big") + bad["bad_crc"][0])
    with pytest.raises(AssertionError, match="malformed"):
        check_tlog_clean(broken, 10**9)
    arrived = from_stub + relay.injected + sent_stray
    check_flood_accounting(link, blind, arrived=arrived, sent_stray=sent_stray, sent_bad=sent_bad,
                           sent_junk=sent_junk, log=log)
    # The check can fail: a codec that counts bad CRCs as decode errors (run once as a mutant: "bad_crc"
    # 0 < 2,455) is rejected, and so is a log in which the stray sender took the link.
    miscounted = dict(link["bad"])
    miscounted["decode_error"] = miscounted.get("decode_error", 0) + miscounted.pop("bad_crc", 0)
    with pytest.raises(AssertionError, match="bad_crc"):
        check_flood_accounting({**link, "bad": miscounted}, blind, arrived=arrived, sent_stray=sent_stray,
                               sent_bad=sent_bad, sent_junk=sent_junk, log=log)
    taken = log + "autopilot link: peer 1 silent for 0.1 s, now 2\n"
    with pytest.raises(AssertionError, match="stray"):
        check_flood_accounting(link, blind, arrived=arrived, sent_stray=sent_stray, sent_bad=sent_bad,
                               sent_junk=sent_junk, log=taken)
    assert rss1 - rss0 < RSS_MARGIN, (rss0, rss1)
    # Still tracking at the end (the state before SIGTERM), still in OFFBOARD in the stub's truth.
    assert re.search(r"(tracking|initialising) -> stopped", log), log[-3000:]
    rows = truth_rows(tmp_path / "truth.csv")
    flying = [r for r in rows if float(r["t"]) > float(rows[-1]["t"]) - 2.0 * SPEEDUP - 1.0]
    assert any(r["mode"] == "OFFBOARD" for r in flying)


BAD_RANGES = {"zero distance": 0, "below min_distance": 10, "above max_distance": 60001,
              "no reading (UINT16_MAX)": 65535}


def check_not_measurements(s: dict[str, Any], sigma_r: float) -> None:
    """Each kind sent 5 times (positions: NaN, inf and -inf 5 times each, 5 jumps) is counted exactly so
    under its reason: one that got through would make it 4. The real ranges, all with covariance 255,
    were used with the configured sigma_r: the range sigma the estimator learned from them (1 m noise,
    told sigma_r = 1 m) is about sigma_r. Had 255 been read as a variance (0.16 m), the learned scale on
    it would be ~5 and the reported sigma ~5 m (run once as a mutant: 4.86 m)."""
    assert s["handler_errors"] == 0
    for reason in BAD_RANGES:
        assert s["ranges_rejected_by_reason"].get(reason) == 5, (reason, s["ranges_rejected_by_reason"])
    assert s["messages_rejected"].get("position not finite") == 15, s["messages_rejected"]
    assert s["messages_rejected"].get("position jump") == 5, s["messages_rejected"]
    assert s["ranges_accepted"] >= 20  # the real ranges, all with covariance 255, were used
    sigma = s["estimator"]["range_sigma_m"]
    assert 0.5 * sigma_r <= sigma <= 2.0 * sigma_r, f"range sigma {sigma:.2f} m learned, sigma_r {sigma_r:g}"
    assert s["setpoints_nonfinite"] == 0


def test_not_measurements_rejected_with_a_reason_by_the_running_service(tmp_path: Path) -> None:
    """DISTANCE_SENSOR 0 / below min / above max / UINT16_MAX and LOCAL_POSITION_NED with NaN, inf or a
    jump, sent by the autopilot peer to a real service process: none reaches the estimator, each is
    counted under its reason in the service's summary; covariance 255 is "unknown", not a sigma (the
    real ranges carry 1 m of noise, the configured sigma_r, and the estimator learns about that)."""
    port = free_udp_port()
    cfg = fake_config(port, tmp_path)
    sigma_r = from_mapping(AppConfig, cfg).estimator.sigma_r
    noise = random.Random(11)
    fake = FakeAutopilot(port, range_fn=lambda _t, r: round(100.0 * (r + noise.gauss(0.0, sigma_r))))
    bad_ranges = BAD_RANGES

    async def attack(ap: FakeAutopilot) -> None:
        await asyncio.sleep(1.5)
        for _ in range(5):
            for cm in bad_ranges.values():
                ap.send(ap.distance(cm))
            for x in (math.nan, math.inf, -math.inf):
                ap.send(pack(ap.ap, mavlink2.MAVLink_local_position_ned_message(
                    int(ap.t() * 1000), x, 0.0, -15.0, 0, 0, 0)))
            # 1 ms after the peer's own position of this instant: the same stamp is a duplicate, which
            # the filter drops before it would judge the jump
            ap.send(pack(ap.ap, mavlink2.MAVLink_local_position_ned_message(
                int(ap.t() * 1000) + 1, ap.pos[0] + 5000.0, ap.pos[1], ap.pos[2], 0, 0, 0)))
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
    print(f"learned range sigma {s['estimator']['range_sigma_m']:.2f} m (sigma_r {sigma_r:g} m)")
    check_not_measurements(s, sigma_r)
    # The check can fail: one range that got through, one position inf that got through (run once as
    # mutants: "below min_distance" None != 5, "position not finite" 5 != 15), and the sigma a reading
    # of 255 as a variance leaves (run once: 4.86 m) are each rejected.
    one_through = {**s["ranges_rejected_by_reason"], "zero distance": 4}
    inf_through = {**s["messages_rejected"], "position not finite": 5}
    cov_used = {**s["estimator"], "range_sigma_m": 4.86 * sigma_r}
    for broken in ({"ranges_rejected_by_reason": one_through}, {"messages_rejected": inf_through},
                   {"estimator": cov_used}):
        with pytest.raises(AssertionError):
            check_not_measurements({**s, **broken}, sigma_r)


# --- fuzzing the message-handling core -------------------------------------------------------------


def _valid_frames() -> list[bytes]:
    ap, radio = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 158)
    return [
        bytes(mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(ap)),
        bytes(mavlink2.MAVLink_local_position_ned_message(1000, 10.0, 1.0, -15.0, 10, 0, 0).pack(ap)),
        bytes(mavlink2.MAVLink_distance_sensor_message(1050, 50, 60000, 4000, 3, 7, 0, 255).pack(radio)),
        bytes(mavlink2.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0, 0, 0).pack(ap)),
        bytes(mavlink2.MAVLink_home_position_message(0, 0, 0, 0.0, 0.0, 0.0, [1, 0, 0, 0], 0, 0, 0).pack(ap)),
        bytes(mavlink2.MAVLink_command_ack_message(176, 0, 0, 0, 1, 191).pack(ap)),
    ]


VALID = _valid_frames()
# The range (VALID[2]) four times as often as each other frame: the localiser and the streamer are
# reached through it, and they are what a mutated frame must not break.
WEIGHTED = [*VALID, VALID[2], VALID[2], VALID[2]]


_AP, _RADIO = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 158)
_F32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@st.composite
def edited_frame(draw: st.DrawFn) -> bytes:
    """A range or a position with arbitrary field values (times near the primed ones or anywhere,
    any distance, covariance and sensor id; NaN/inf/huge coordinates), correctly framed: it passes
    the CRC, so what it carries is tested by the filter, the pose history and the localiser."""
    ms = draw(st.one_of(st.integers(900, 1100), st.integers(900, 1100), st.integers(0, (1 << 32) - 1)))
    if draw(st.integers(0, 2)):  # two ranges for each position
        u16 = st.integers(0, 65535)
        msg = mavlink2.MAVLink_distance_sensor_message(
            ms, draw(st.one_of(st.just(50), u16)), draw(st.one_of(st.just(60000), u16)),
            draw(st.one_of(st.integers(100, 20000), u16)),
            draw(st.integers(0, 255)), draw(st.sampled_from([7, 7, 7, 0, 255])), draw(st.integers(0, 255)),
            draw(st.integers(0, 255)))
        return bytes(msg.pack(_RADIO))
    msg = mavlink2.MAVLink_local_position_ned_message(ms, *(draw(_F32) for _ in range(6)))
    return bytes(msg.pack(_AP))


@st.composite
def mutated_datagram(draw: st.DrawFn) -> bytes:
    """Structure-aware mutation of valid frames (or of field-edited ones, edited_frame): byte flips, cuts,
    splices, length and id edits, and (half the time) a recomputed CRC so the mutated payload reaches
    the decoder and the filter."""
    frames = draw(st.lists(st.one_of(edited_frame(), st.sampled_from(WEIGHTED)), min_size=1, max_size=4))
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


def _prime_frames() -> list[bytes]:
    """A PX4 vehicle in OFFBOARD, armed, flying north at 10 m/s around the mutated frames' times
    (0.9-1.1 s), with three good ranges: after these the supervisor streams guidance, so every range
    that reaches the localiser makes a command that the streamer sends at once."""
    ap, radio = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 158)
    out = [bytes(mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(ap))]
    for k in range(5):
        t = 0.9 + 0.05 * k
        out.append(bytes(mavlink2.MAVLink_local_position_ned_message(
            round(t * 1000), 10.0 * t, 1.0, -15.0, 10.0, 0, 0).pack(ap)))
    for ms in (950, 1000, 1040):
        ds = mavlink2.MAVLink_distance_sensor_message(ms, 50, 60000, 4000, 3, 7, 0, 255)
        out.append(bytes(ds.pack(radio)))
    return out


PRIME = _prime_frames()


def fuzz_once(datagrams: list[bytes]) -> dict[str, int]:
    """The primed service's handler fed the mutated datagrams: nothing raises inside, nothing
    non-finite is streamed. Returns what the mutated part reached (localiser steps, setpoints)."""
    reached = {"localiser": 0, "setpoints": 0}

    async def main() -> None:
        svc = _service_for_fuzz()
        sent: list[Any] = []
        svc._send = lambda msg: sent.append(msg) or True  # type: ignore[method-assign]
        codec = MavCodec(1, 191)
        for d in PRIME:
            for msg in codec.decode(d):
                svc._on_message(msg, None)  # type: ignore[arg-type]
        assert svc.supervisor.stream == Stream.GUIDANCE, svc.supervisor.state  # primed
        step, n_sent = svc.localiser.step, len(sent)

        def counted(*a: Any) -> Any:
            reached["localiser"] += 1
            return step(*a)

        svc.localiser.step = counted  # type: ignore[method-assign]
        for d in datagrams:
            for msg in codec.decode(d):
                svc._on_message(msg, None)  # type: ignore[arg-type]
        svc.streamer.stop()
        assert svc.handler_errors == 0
        setpoints = [m for m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        for msg in setpoints:
            assert all(math.isfinite(v) for v in (msg.vx, msg.vy, msg.vz, msg.yaw))
        setpoints = [m for m in sent[n_sent:] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        # not even a command that the streamer had to replace by a hold, nor a send that raised
        assert svc.streamer.nonfinite == 0 and svc.streamer.send_failed == 0
        reached["setpoints"] = len(setpoints)
        assert codec.stats.datagrams == len(datagrams) + len(PRIME)

    asyncio.run(main())
    return reached


def run_fuzz(examples: int, shrink: bool = True) -> list[dict[str, int]]:
    """fuzz_once over `examples` hypothesis-generated lists of mutated datagrams (deterministic);
    shrink=False: fail on the first failing example as it is (the mutant checks: fast)."""
    stats: list[dict[str, int]] = []
    phases = tuple(Phase) if shrink else (Phase.explicit, Phase.generate)

    @settings(max_examples=examples, deadline=None, derandomize=True, database=None, phases=phases,
              suppress_health_check=[HealthCheck.too_slow])
    @given(st.lists(mutated_datagram(), min_size=2, max_size=12))
    def one(datagrams: list[bytes]) -> None:
        stats.append(fuzz_once(datagrams))

    one()
    return stats


# Hypothesis's examples, derandomized, still depend on what it ran before in the same process (the
# same property run earlier, as the mutant checks do): with 50 examples the raising pose history was
# caught in the full suite but not when this file ran alone. 150 catch both mutants either way.
MUTANT_EXAMPLES = 150
# The shares of examples whose mutations reach the localiser and the streamer move with that too:
# 0.32-0.36 and 0.48-0.51 measured (2026-12-22); 0.35 and 0.37 since the filter drops a position
# stamped up to 1 s before the last one (2026-12-25: it was taken for a reboot, whose reset made
# setpoints too). A fuzz that only exercised the framing and the filter would reach neither; the
# bounds keep a margin below what was measured.
REACH_LOCALISER, REACH_STREAMER = 0.25, 0.30


def test_fuzz_codec_filter_and_service_handler() -> None:
    """Mutated frames through the codec and the service's own handler (filter, pose history,
    supervisor, localiser, streamer): nothing raises inside, nothing non-finite is streamed; and the
    mutations do reach the far end: in a third of the examples a mutated range gets to the localiser,
    and in over a third a setpoint leaves the streamer (else the fuzz would only exercise the framing
    and the filter; REACH_LOCALISER, REACH_STREAMER)."""
    stats = run_fuzz(300)
    reach_localiser = sum(s["localiser"] > 0 for s in stats) / len(stats)
    reach_streamer = sum(s["setpoints"] > 0 for s in stats) / len(stats)
    steps, setpoints = sum(s["localiser"] for s in stats), sum(s["setpoints"] for s in stats)
    print(f"{len(stats)} examples: localiser reached in {reach_localiser:.0%} ({steps} steps), "
          f"streamer in {reach_streamer:.0%} ({setpoints} setpoints)")
    reach = (reach_localiser, reach_streamer)
    assert reach_localiser >= REACH_LOCALISER and reach_streamer >= REACH_STREAMER, reach


def test_fuzz_rejects_a_handler_that_raises_or_streams_nan(monkeypatch: pytest.MonkeyPatch) -> None:
    """The fuzz can fail, at both far ends: a pose history that raises on a time it holds no pose for,
    and a standoff limit that returns NaN (the streamer then has to replace the command by a hold,
    and the codec refuses to encode it), are both caught within MUTANT_EXAMPLES examples."""
    from hypothesis.errors import HypothesisException

    from rangeloc_mav.pose_history import PoseHistory

    at = PoseHistory.at

    def raising_at(self: PoseHistory, time_s: float) -> Any:
        if not 0.9 <= time_s <= 1.1:  # outside the primed positions
            raise RuntimeError("mutant: no pose")
        return at(self, time_s)

    with monkeypatch.context() as m:
        m.setattr(PoseHistory, "at", raising_at)
        with pytest.raises((AssertionError, HypothesisException)):
            run_fuzz(MUTANT_EXAMPLES, shrink=False)
    from rangeloc_mav.guidance import clearance

    def nan_standoff(*a: Any, **k: Any) -> Any:
        return clearance.Clearance((math.nan, 0.0), "mutant")

    with monkeypatch.context() as m:
        m.setattr(clearance.RangeClearance, "apply", nan_standoff)
        with pytest.raises((AssertionError, HypothesisException)):
            run_fuzz(MUTANT_EXAMPLES, shrink=False)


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


def _fed_nan() -> None:
    """The service's streamer given a command made of NaN: it is replaced by a finite hold and counted."""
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
        assert svc.streamer.nonfinite == 1, f"nonfinite {svc.streamer.nonfinite}"
        assert svc.streamer.send_failed == 0, f"send_failed {svc.streamer.send_failed}"
        assert sent and all(math.isfinite(m.vx) and math.isfinite(m.yaw) for m in sent)

    asyncio.run(main())


def test_streamer_never_sends_non_finite_when_the_service_is_fed_nan() -> None:
    """A command made of NaN (an estimator gone wrong) is replaced by a finite hold and counted."""
    _fed_nan()


def test_nan_check_rejects_a_streamer_that_lets_nan_through(monkeypatch: pytest.MonkeyPatch) -> None:
    """The mutant: the streamer's finiteness check always passing (the NaN command goes to the codec,
    which refuses it: no hold is sent, nothing is counted as non-finite). The check above fails on it."""
    from rangeloc_mav.service import streamer

    monkeypatch.setattr(streamer.Setpoint, "finite", property(lambda self: True))
    with pytest.raises(AssertionError, match="nonfinite 0"):
        _fed_nan()




# --- position origin shifts (an EKF reset): never interpolate across frames --------------------------

SHIFT_M = 300.0  # the origin moves this far north: far enough that a blend of frames is obvious


def _lpn(ap: mavlink2.MAVLink, t: float, north: float) -> Any:
    msg = mavlink2.MAVLink_local_position_ned_message(round(t * 1000), north, 0.0, -15.0, 8.0, 0.0, 0.0)
    return MavCodec(1, 191).decode(pack(ap, msg))[0]


def _range_msg(radio: mavlink2.MAVLink, t: float, metres: float) -> Any:
    msg = mavlink2.MAVLink_distance_sensor_message(round(t * 1000), 50, 60000, round(metres * 100), 3, 7,
                                                   0, 255)
    return MavCodec(1, 191).decode(pack(radio, msg))[0]


def _origin_shift_in_process() -> tuple[list[tuple[float, float]], Service]:
    """The service's handler fed a vehicle flying north at 8 m/s, positions at 20 Hz, ranges at 10 Hz
    arriving 0.15 s late (a radio on its own, slower path); at t = 3 s the autopilot's origin moves
    SHIFT_M north. The default filter rejects 9 jumps and accepts the 10th (t = 3.45 s) with reset.
    Returns (range time, the observer north the localiser was given) for every range, and the service."""
    svc = _service_for_fuzz()
    used: list[tuple[float, float]] = []
    step = svc.localiser.step

    def spy(m: Any, own: Any) -> Any:
        used.append((m.time_s, own.position[0]))
        return step(m, own)

    svc.localiser.step = spy  # type: ignore[method-assign]
    ap, radio = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 158)

    def truth_north(t: float) -> float:
        return 8.0 * t + (SHIFT_M if t >= 3.0 - 1e-9 else 0.0)

    async def main() -> None:
        for k in range(1, 101):  # 0.05 .. 5 s
            t = 0.05 * k
            svc._on_message(_lpn(ap, t, truth_north(t)), None)  # type: ignore[arg-type]
            tr = t - 0.15  # the range measured 0.15 s ago arrives now
            if k % 2 == 0 and tr > 0:
                svc._on_message(_range_msg(radio, tr, math.hypot(8.0 * tr - 60.0, 40.0)), None)  # type: ignore[arg-type]
        svc.streamer.stop()

    asyncio.run(main())
    return used, svc


def _check_frames(used: list[tuple[float, float]]) -> None:
    """Each range's observer is where the vehicle was in one frame or the other (the old frame's last
    position held, or the new frame's first), never a blend of the two."""
    assert len(used) >= 20
    for t, north in used:
        old, new = 8.0 * t, 8.0 * t + SHIFT_M
        off = min(abs(north - old), abs(north - new))
        assert off < 3.0, f"range at {t:.2f} s paired with north {north:.1f}"


def test_origin_shift_clears_the_pose_history_and_restarts_the_estimator() -> None:
    used, svc = _origin_shift_in_process()
    _check_frames(used)
    assert svc.filter.rejections["position jump"] == 9  # jump_reset_after = 10, the default
    assert svc.position_resets == {"origin moved": 1} and svc.poses.resets == 1
    assert svc.reinit_reasons["position origin moved"] == 1
    after = [north for t, north in used if t >= 3.45]
    assert after and all(abs(n - (8.0 * t + SHIFT_M)) < 3.0 for (t, _), n in zip(
        [u for u in used if u[0] >= 3.45], after, strict=True))
    s = svc.summary()
    assert s["position_resets"] == {"origin moved": 1}
    assert s["estimator"]["reinit_reasons"]["position origin moved"] == 1
    assert s["estimator"]["reinitialisations"] >= 1


def test_origin_shift_check_rejects_the_old_pose_history(monkeypatch: pytest.MonkeyPatch) -> None:
    """The mutant: PoseHistory.add ignoring the reset flag (the defect before the fix). A range stamped
    between the last old-frame and the first new-frame sample is interpolated across the two frames,
    and the check above fails on it."""
    from rangeloc_mav.pose_history import PoseHistory

    add = PoseHistory.add
    monkeypatch.setattr(PoseHistory, "add", lambda self, s, reset=False: add(self, s))
    used, _ = _origin_shift_in_process()
    with pytest.raises(AssertionError, match="paired with north"):
        _check_frames(used)


REBOOT_NORTH = 40.0  # where the vehicle is when the autopilot reboots (it flies on, north at 8 m/s)


def _reboot_in_process() -> tuple[list[tuple[int, float, float]], Service]:
    """The service's handler fed a vehicle flying north at 8 m/s (positions 20 Hz, ranges 10 Hz arriving
    0.15 s late); at boot time 5 s the autopilot reboots: time_boot_ms starts again at 0.05 s while the
    vehicle flies on from REBOOT_NORTH (same local origin). Returns (boot, range time, the observer north
    the localiser was given) for every range, and the service."""
    svc = _service_for_fuzz()
    used: list[tuple[int, float, float]] = []
    boot = [0]
    step = svc.localiser.step

    def spy(m: Any, own: Any) -> Any:
        used.append((boot[0], m.time_s, own.position[0]))
        return step(m, own)

    svc.localiser.step = spy  # type: ignore[method-assign]
    ap, radio = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 158)

    async def main() -> None:
        for b, start in ((0, 0.0), (1, REBOOT_NORTH)):
            boot[0] = b
            for k in range(1, 101):  # 0.05 .. 5 s of this boot's clock
                t = 0.05 * k
                svc._on_message(_lpn(ap, t, start + 8.0 * t), None)  # type: ignore[arg-type]
                tr = t - 0.15  # the range measured 0.15 s ago arrives now
                if k % 2 == 0 and tr > 0:
                    north = start + 8.0 * tr
                    svc._on_message(_range_msg(radio, tr, math.hypot(north - 60.0, 40.0)), None)  # type: ignore[arg-type]
        svc.streamer.stop()

    asyncio.run(main())
    return used, svc


def _check_reboot_frames(used: list[tuple[int, float, float]]) -> None:
    """After the reboot each range's observer is where the vehicle was on the new boot's clock, never a
    position from the old boot's history at the same clock value (40 m behind)."""
    after = [(t, north) for b, t, north in used if b == 1]
    assert len(after) >= 20, len(after)
    for t, north in after:
        off = abs(north - (REBOOT_NORTH + 8.0 * t))
        assert off < 3.0, f"range at {t:.2f} s (new boot) paired with north {north:.1f}"


def test_reboot_clears_the_pose_history_and_restarts_the_estimator() -> None:
    """The reboot row's "the pose history restarts on the new clock", shown where the e2e test cannot see
    it (after a reboot nothing is guided, so no decision record carries the observer): the history is
    cleared, not only counted, and the tracker re-initialises for the time going back."""
    used, svc = _reboot_in_process()
    _check_reboot_frames(used)
    assert svc.position_resets == {"time went backwards": 1} and svc.poses.resets == 1
    assert svc.reinit_reasons["time went backwards"] == 1, svc.reinit_reasons


def test_reboot_check_rejects_a_pose_history_kept_across_the_reboot(monkeypatch: pytest.MonkeyPatch) -> None:
    """The mutant: PoseHistory.add keeping its samples when the time goes back (run once in the source as
    `if reset and s.time_s >= last`: test_autopilot_reboot passed, as the summary's position_resets is
    counted by the service before the history is touched). A late range is then looked up in a history
    that holds both boots and gets the old boot's position; the check above fails on it."""
    from rangeloc_mav.pose_history import PoseHistory

    add = PoseHistory.add

    def keeps_old_boot(self: PoseHistory, s: Any, reset: bool = False) -> None:
        if self.latest is not None and s.time_s < self.latest.time_s:
            self._samples.append(s)  # the mutant: no clear, the new clock appended to the old
            self._times.append(s.time_s)
            return
        add(self, s, reset=reset)

    monkeypatch.setattr(PoseHistory, "add", keeps_old_boot)
    used, _ = _reboot_in_process()
    with pytest.raises(AssertionError, match="paired with north"):
        _check_reboot_frames(used)


class _ShiftingAutopilot(FakeAutopilot):
    """FakeAutopilot whose local origin moves SHIFT_M north at `shift_at` (its time_boot_ms, s), whose
    radio's ranges arrive `range_delay` s late (stamped when measured), and which remembers where it
    truly was (`track`: (t, north in the old frame, east))."""

    def __init__(self, port: int, shift_at: float, range_delay: float = 0.15) -> None:
        super().__init__(port)
        self.shift_at, self.range_delay = shift_at, range_delay
        self.track: list[tuple[float, float, float]] = []

    def position(self) -> bytes:
        t = self.t()
        self.track.append((t, self.pos[0], self.pos[1]))
        n, e, d = self.pos
        n += SHIFT_M if t >= self.shift_at else 0.0
        return pack(self.ap, mavlink2.MAVLink_local_position_ned_message(int(t * 1000), n, e, d, *self.vel))

    def distance(self, cm: int | None = None, **kw: Any) -> bytes:  # type: ignore[override]
        if cm is not None or not self.track:
            return super().distance(cm, **kw)
        t = self.t() - self.range_delay
        _, n, e = min(self.track, key=lambda p: abs(p[0] - t))
        r = math.hypot(n - self.target[0], e - self.target[1])
        return pack(self.radio, mavlink2.MAVLink_distance_sensor_message(
            int(t * 1000), 50, 60000, round(r * 100), mavlink2.MAV_DISTANCE_SENSOR_RADAR, 7, 0, 255))


@pytest.mark.slow
@pytest.mark.e2e
@pytest.mark.timeout(90)
def test_origin_shift_end_to_end_at_the_default_jump_reset_after(tmp_path: Path) -> None:
    """A running service (defaults: jump_reset_after 10) and a peer whose origin moves 300 m mid-flight,
    with its ranges 0.15 s late: 9 jumps rejected, the 10th accepted as an origin shift; the pose history
    starts again and the estimator restarts, so no range is ever paired with a blend of the two frames
    (each RL_CMD record's observer is where the vehicle was in one frame), and the service localises
    the target again in the new frame."""
    from rangeloc_mav.mavlink import messages as mm
    from rangeloc_mav.mavlink.tlog import LINK_SERVICE
    from tests.test_robustness_common import tlog_records

    port = free_udp_port()
    cfg = fake_config(port, tmp_path)
    fake = _ShiftingAutopilot(port, shift_at=0.0)
    # 10 s before the shift: on a loaded machine the service's first decision came at 4.6 s, and 6 s
    # left 15 decisions before it (scripts/loaded_suite.sh)
    fake.shift_at = fake.t() + 10.0

    async def main() -> None:
        tr = await open_fake(fake)
        try:
            await fake.run(18.0)
        finally:
            tr.close()

    with ServiceProcess(cfg, tmp_path) as svc:
        asyncio.run(main())
        assert svc.stop() == 0
    s = svc.summary()
    assert s["handler_errors"] == 0
    assert s["messages_rejected"].get("position jump") == 9, s["messages_rejected"]
    assert s["position_resets"] == {"origin moved": 1}, s["position_resets"]
    assert s["estimator"]["reinit_reasons"].get("position origin moved") == 1, s["estimator"]
    recs = tlog_records(tmp_path)
    cmds = [d for r in recs if r.link_number == LINK_SERVICE and (d := mm.decode_decision_record(r.msg))]
    track = fake.track

    def off_by(t: float, north: float, east: float) -> float:
        near = [p for p in track if abs(p[0] - t) <= 0.3]
        assert near, t
        return min(math.hypot(north - n - k, east - e) for _, n, e in near for k in (0.0, SHIFT_M))

    before = [d for d in cmds if d.time_s < fake.shift_at]
    after = [d for d in cmds if d.time_s >= fake.shift_at]
    assert len(before) > 20 and len(after) > 20, (len(before), len(after))  # guided in both frames
    bad = [(round(d.time_s, 2), round(off_by(d.time_s, d.observer_north, d.observer_east), 1)) for d in cmds
           if off_by(d.time_s, d.observer_north, d.observer_east) > 5.0]
    assert not bad, f"ranges paired with a blend of two frames (time, m off): {bad}"
    ests = [e for r in recs if r.link_number == LINK_SERVICE and (e := mm.decode_estimate_record(r.msg))]
    last = ests[-1]
    new_target = (fake.target[0] + SHIFT_M, fake.target[1])
    d_new = math.dist(last.position, new_target)
    assert d_new < 0.5 * math.dist(last.position, fake.target), (last.position, new_target)
