"""Load: 5,000 msg/s of unrelated telemetry on the autopilot link while the service guides.

Measured with the bench's own code (rangeloc_mav.evaluation.bench: the service process, the loopback
PX4 peer that times DISTANCE_SENSOR -> SET_POSITION_TARGET_LOCAL_NED, and the blaster process that
sends the telemetry through the peer's own socket), so the test and `rangeloc-mav bench` measure the
same thing. Queues: the link has a bounded, prioritised receive inbox (rangeloc_mav/mavlink/link.py,
docs/mavlink.md "Receive path and overload") in front of the decoder, and the kernel's socket buffer
in front of that; "bounded" is asserted as bounded memory (RSS) and as the load being consumed:
every blasted datagram dispatched or dropped by the inbox's rule (counted), none piling up.

Speed is not asserted here: the latency goal (issue 10's e2e_p99_loaded_ms <= 5 ms) belongs to
`rangeloc-mav bench` (docs/bench.md), which prints it measured in one run. This test prints the
figures and asserts only a bound that a real defect would break (a blocked loop, a queue that grows),
not one that a busy shared machine does.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path
from typing import Any

import pytest

from rangeloc_mav.evaluation import bench
from tests.test_robustness_common import udp_socket_counters

pytestmark = [pytest.mark.slow, pytest.mark.e2e, pytest.mark.timeout(120)]

# Not the goal (issue 10's e2e_p99_loaded_ms <= 5 ms is the bench's: rangeloc-mav bench prints it):
# a defect bound, 10x the goal. A loop blocked for tens of ms or a receive queue that grows under
# the load puts the p99 far above it; CPU contention on a shared machine (6 ms seen) does not.
P99_DEFECT_MS = 50.0
RSS_MARGIN = 20 << 20  # bytes the service may grow by under the load
SAMPLES = 500  # timed ranges at 50 Hz under load (10 s)
RATE_S = 6.0  # s under load for the setpoint-rate check (60 setpoints: a late wake-up costs one)
RATE_RANGE_HZ = 2.0  # ranges for that check: each new command restarts the stream's period, so with
# ranges at a whole fraction of the setpoint rate the stream's own timer sets the rate (10 Hz, not
# 10 Hz of re-sends plus one immediate send per range)


def check_accounted(link: dict[str, Any], *, sent: int, kernel_drops: int, peer_before: int) -> None:
    """Every datagram sent since the service was known to be bound is read or dropped by the kernel
    (no slack: `sent` excludes what went before that, at most `peer_before` heartbeats of the wait,
    which may or may not have been read), and every one read is dispatched, dropped by the inbox or
    counted bad."""
    read = link["datagrams"] + link["before_lock"] + link["stray"]
    missing = sent - (read + kernel_drops)
    assert missing <= 0, f"{missing} datagrams unaccounted for"
    assert read + kernel_drops <= sent + peer_before, (read, kernel_drops, sent)
    handled = (link["messages"] + link["telemetry_dropped"] + link["priority_dropped"]
               + sum(link["bad"].values()))
    assert handled >= link["datagrams"], f"{link['datagrams'] - handled} read datagrams unaccounted for"


def test_5000_msgs_of_telemetry_keeps_rate_latency_and_memory(tmp_path: Path) -> None:
    service = bench.ServiceProcess(tmp_path)
    peer = bench.AutopilotPeer(service.port)
    blaster = None
    try:
        peer.wait_for_service(service)
        peer.sent_datagrams = 0  # from here on every datagram is accounted for (the service is bound)
        warm = peer.drive(service, range_hz=50, pos_hz=50, seconds=30.0, until_guidance=50)
        assert len(warm["latencies_ms"]) >= 50, service.stderr_tail()
        rss0 = service.ps.memory_info().rss
        blaster = bench._blaster(peer.sock, bench.LOAD_MSG_PER_S, SAMPLES / 50.0 * 1.5 + RATE_S + 5.0)
        peer.drive(service, range_hz=50, pos_hz=50, seconds=0.5)  # let the load settle
        loaded = peer.drive(service, range_hz=50, pos_hz=50, samples=SAMPLES)
        n0, t0 = peer.setpoints, time.perf_counter()
        rate_run = peer.drive(service, range_hz=RATE_RANGE_HZ, pos_hz=30, att_hz=50, seconds=RATE_S)
        measured_rate = (peer.setpoints - n0) / (time.perf_counter() - t0)
        rss1 = service.ps.memory_info().rss
        kernel = udp_socket_counters(service.port)  # before the service closes its socket
        assert service.alive(), service.stderr_tail()
        blaster.send_signal(signal.SIGTERM)
        out, _ = blaster.communicate(timeout=10)
        blaster = None
        # what is still on its way reaches the service before its counters are final
        time.sleep(0.5)
        kernel = udp_socket_counters(service.port) or kernel
        peer_sent = peer.sent_datagrams
    finally:
        if blaster is not None:
            blaster.kill()
            blaster.wait(timeout=5)
        peer.close()
        summary = service.stop()
    import json

    blast = json.loads(out.decode())
    load_rate = blast["sent"] / blast["seconds"]
    lat = loaded["latencies_ms"]
    p99 = bench._percentile(lat, 99)
    rate = float(bench.service_config(0, tmp_path)["guidance"]["setpoint_rate"])
    link = summary["links"]["autopilot"]
    kernel_drops = kernel[1] if kernel is not None else 0
    print(f"load {load_rate:.0f} msg/s; e2e p50 {bench._percentile(lat, 50):.2f} ms p99 {p99:.2f} ms "
          f"(goal {bench.GOALS['e2e_p99_loaded_ms'][1]:g} ms: the bench's) "
          f"max {max(lat):.2f} ms over {len(lat)} (lost {loaded['lost']}); setpoints {measured_rate:.1f}/s "
          f"(rate {rate:g} Hz, ranges {RATE_RANGE_HZ:g} Hz); RSS {rss0 >> 20} -> {rss1 >> 20} MiB; "
          f"inbox dropped "
          f"{link['telemetry_dropped']} telemetry / {link['priority_dropped']} priority, peak "
          f"{link['inbox_peak']}; kernel dropped {kernel_drops if kernel is not None else 'n/a'}")
    assert load_rate >= 0.9 * bench.LOAD_MSG_PER_S  # the load was really there
    # and consumed, not queued, and every datagram accounted for, none vanishing: each one handed to
    # the kernel (by the peer, or by the blaster through the peer's socket) was read by the service or
    # dropped unread by the kernel (CPU starved for longer than the socket buffer lasts: counted in
    # /proc/net/udp); each one read was dispatched, dropped unparsed by the inbox's bound (counted:
    # the app's decision under overload) or counted bad by the codec (one frame per datagram here).
    sent = peer_sent + blast["sent"] - blast.get("failed", 0)
    read = link["datagrams"] + link["before_lock"] + link["stray"]
    print(f"accounted: {sent} sent = {read} read + {kernel_drops} dropped by the kernel; read = "
          f"{link['messages']} dispatched + {link['telemetry_dropped']} dropped by the inbox")
    check_accounted(link, sent=sent, kernel_drops=kernel_drops, peer_before=200)
    assert link["priority_dropped"] == 0  # the ranges are never what overload costs
    assert summary["handler_errors"] == 0
    # The guidance keeps its rate: the configured one, within 10 %, over RATE_S of load.
    assert 0.9 * rate <= measured_rate <= 1.1 * rate, measured_rate
    assert rate_run["lost"] <= 1
    # The accounting can fail: 1 % of the load vanishing uncounted is rejected.
    with pytest.raises(AssertionError, match="unaccounted"):
        check_accounted({**link, "datagrams": link["datagrams"] - blast["sent"] // 100}, sent=sent,
                        kernel_drops=kernel_drops, peer_before=200)
    # range in -> setpoint out
    assert len(lat) >= 0.98 * SAMPLES and loaded["lost"] <= 0.02 * SAMPLES
    assert p99 <= P99_DEFECT_MS, f"p99 {p99:.2f} ms: a blocked loop or a growing queue"
    assert rss1 - rss0 < RSS_MARGIN, (rss0, rss1)
