"""Load: 5,000 msg/s of unrelated telemetry on the autopilot link while the service guides.

Measured with the bench's own code (rangeloc_mav.evaluation.bench: the service process, the loopback
PX4 peer that times DISTANCE_SENSOR -> SET_POSITION_TARGET_LOCAL_NED, and the blaster process that
sends the telemetry through the peer's own socket), so the test and `rangeloc-mav bench` measure the
same thing. Queues: the service has no receive queue (docs/mavlink.md, "Receive path and overload"):
the kernel's socket buffer is the only one, so "bounded" is asserted as bounded memory (RSS) and
as the load being consumed (dispatched) rather than piling up.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from rangeloc_mav.evaluation import bench

pytestmark = [pytest.mark.slow, pytest.mark.e2e, pytest.mark.timeout(120)]

P99_GOAL_MS = 5.0  # issue 10's e2e_p99_loaded_ms goal
RSS_MARGIN = 20 << 20  # bytes the service may grow by under the load
SAMPLES = 500  # timed ranges at 50 Hz under load (10 s)
RATE_S = 3.0  # s of 10 Hz ranges under load for the setpoint-rate check


def test_5000_msgs_of_telemetry_keeps_rate_latency_and_memory(tmp_path: Path) -> None:
    service = bench.ServiceProcess(tmp_path)
    peer = bench.AutopilotPeer(service.port)
    blaster = None
    try:
        peer.wait_for_service(service)
        warm = peer.drive(service, range_hz=50, pos_hz=50, seconds=30.0, until_guidance=50)
        assert len(warm["latencies_ms"]) >= 50, service.stderr_tail()
        rss0 = service.ps.memory_info().rss
        blaster = bench._blaster(peer.sock, bench.LOAD_MSG_PER_S, SAMPLES / 50.0 * 1.5 + RATE_S + 5.0)
        peer.drive(service, range_hz=50, pos_hz=50, seconds=0.5)  # let the load settle
        loaded = peer.drive(service, range_hz=50, pos_hz=50, samples=SAMPLES)
        n0, t0 = peer.setpoints, time.perf_counter()
        rate_run = peer.drive(service, range_hz=10, pos_hz=30, att_hz=50, seconds=RATE_S)
        measured_rate = (peer.setpoints - n0) / (time.perf_counter() - t0)
        rss1 = service.ps.memory_info().rss
        assert service.alive(), service.stderr_tail()
        blaster.send_signal(signal.SIGTERM)
        out, _ = blaster.communicate(timeout=10)
        blaster = None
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
    print(f"load {load_rate:.0f} msg/s; e2e p50 {bench._percentile(lat, 50):.2f} ms p99 {p99:.2f} ms "
          f"max {max(lat):.2f} ms over {len(lat)} (lost {loaded['lost']}); setpoints {measured_rate:.1f}/s "
          f"(rate {rate:g} Hz, ranges 10 Hz); RSS {rss0 >> 20} -> {rss1 >> 20} MiB")
    assert load_rate >= 0.9 * bench.LOAD_MSG_PER_S  # the load was really there
    assert summary["links"]["autopilot"]["messages"] >= 0.9 * blast["sent"]  # and consumed, not queued
    assert summary["handler_errors"] == 0
    # The guidance keeps its rate: never below the configured rate (-10%), no bursts beyond one
    # immediate send per range on top of it (+10%).
    assert 0.9 * rate <= measured_rate <= 1.1 * (rate + 10.0), measured_rate
    assert rate_run["lost"] <= 1
    # range in -> setpoint out
    assert len(lat) >= 0.98 * SAMPLES and loaded["lost"] <= 0.02 * SAMPLES
    assert p99 <= P99_GOAL_MS, f"p99 {p99:.2f} ms"
    assert rss1 - rss0 < RSS_MARGIN, (rss0, rss1)
