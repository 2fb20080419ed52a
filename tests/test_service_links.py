"""Which link a message came on, and what comes before what: the service's receive rules that a
review of the shell found wrong (2026-12-25). Real pymavlink frames; the first test runs the real
Service over loopback UDP, the second feeds its receive handler directly (a serial or TCP link has
no peer lock, so there is no socket to set up that changes what it hears first).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from rangeloc_sim.testing import free_udp_port

from rangeloc_mav.config import AppConfig, from_mapping
from rangeloc_mav.mavlink.codec import MavCodec
from rangeloc_mav.service.app import Service
from rangeloc_mav.service.supervisor import State


class Peer(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.transport: Any = None
        self.setpoints: list[float] = []
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoints.append(time.monotonic())


@pytest.mark.slow
def test_heartbeats_on_the_range_link_do_not_keep_a_silent_autopilot_link_up() -> None:
    """The range link also carries the autopilot (docs/service-behaviour.md names the layout); the
    autopilot link, the only one setpoints leave on, goes silent at 8 s. Rule 3 must fire: link
    lost, failsafe, latched. Before, the range link's heartbeats kept the supervisor's link "up",
    the service stayed `tracking` and sent on (77 setpoints to the silent peer), and the stream
    would simply have been there again when the link came back."""
    link_port, range_port = free_udp_port(), free_udp_port()
    cfg = from_mapping(AppConfig, {
        "link": {"url": f"udpin:127.0.0.1:{link_port}"},
        "range_link": {"url": f"udpin:127.0.0.1:{range_port}"},
        "logging": {"tlog_dir": None},
        "safety": {"geofence_radius": 5000.0, "link_timeout": 1.5},
    })
    ap, radio = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 158)
    t0 = time.monotonic()
    target = (60.0, 40.0)
    pos = [0.0, 0.0]

    def frames(t: float, k: int) -> list[bytes]:
        ms = int(t * 1000)
        position = mavlink2.MAVLink_local_position_ned_message(ms, pos[0], pos[1], -15.0, 0, 0, 0)
        out = [bytes(position.pack(ap))]
        if k % 5 == 0:
            out.append(bytes(mavlink2.MAVLink_heartbeat_message(  # PX4, OFFBOARD, armed
                mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 129, 6 << 16, 4, 3).pack(ap)))
        if k % 2 == 0:
            r = math.sqrt((pos[0] - target[0]) ** 2 + (pos[1] - target[1]) ** 2 + 15.0 ** 2)
            out.append(bytes(mavlink2.MAVLink_distance_sensor_message(
                ms, 50, 60000, round(r * 100), 3, 7, 0, 255).pack(radio)))
        return out

    async def main() -> tuple[Service, list[tuple[float, str]], Peer, float]:
        svc = Service(cfg, install_signals=False)
        run = asyncio.create_task(svc.run())
        loop = asyncio.get_running_loop()
        ap_peer, rl_peer = Peer(), Peer()
        ap_tr, _ = await loop.create_datagram_endpoint(lambda: ap_peer, local_addr=("127.0.0.1", 0))
        rl_tr, _ = await loop.create_datagram_endpoint(lambda: rl_peer, local_addr=("127.0.0.1", 0))
        await asyncio.sleep(0.3)
        states: list[tuple[float, str]] = []
        silent_from = 8.0  # the autopilot link goes silent (cable, router); the range link carries on
        k = 0
        try:
            while (t := time.monotonic() - t0) < 14.0:
                for f in frames(t, k):
                    rl_tr.sendto(f, ("127.0.0.1", range_port))  # the second route: everything
                    if t < silent_from:
                        ap_tr.sendto(f, ("127.0.0.1", link_port))
                k += 1
                states.append((t, str(svc.supervisor.state)))
                await asyncio.sleep(0.05)
        finally:
            svc.request_stop("test over")
            with contextlib.suppress(Exception):
                await asyncio.wait_for(run, 5.0)
            ap_tr.close()
            rl_tr.close()
        return states, ap_peer, t0 + silent_from

    states, ap_peer, silent_at = asyncio.run(main())
    engaged = [s for t, s in states if s in ("initialising", "tracking")]
    assert engaged, f"never engaged: {states[-5:]}"
    assert any(t < silent_at for t in ap_peer.setpoints)
    late = [(round(t, 2), s) for t, s in states if t > 8.0 + 1.5 + 0.5]
    assert late and all(s == State.FAILSAFE for _, s in late), (
        f"autopilot link silent for > link_timeout, but the service kept {sorted({s for _, s in late})}")
    sent_late = [t for t in ap_peer.setpoints if t > silent_at + 1.5 + 0.5]
    assert sent_late == [], f"{len(sent_late)} setpoints sent to the silent autopilot link"


def test_rates_are_requested_even_if_positions_arrive_before_the_first_heartbeat() -> None:
    """ArduPilot already streams LOCAL_POSITION_NED (its SRx defaults) on a link without a peer lock
    (serial, TCP): positions arrive before the first heartbeat. The rates (the 4 Hz heartbeat that
    sees a takeover within 0.25 s, HOME_POSITION for the geofence's centre) must still be asked
    for. Before, they were asked for only at a heartbeat while no position had come for 2 s. They
    are asked for once per boot: again after the autopilot reboots (it forgot them), and not at
    every heartbeat while positions flow."""
    cfg = from_mapping(AppConfig, {"logging": {"tlog_dir": None}, "link": {"url": "tcp:127.0.0.1:5760"}})
    ap, dec = mavlink2.MAVLink(None, 1, 1), MavCodec(1, 191)

    heartbeat = mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 129, 5, 4, 3)

    def frame(msg: Any) -> Any:
        return dec.decode(bytes(msg.pack(ap)))[0]

    async def main() -> tuple[list[Any], list[Any]]:
        svc = Service(cfg, install_signals=False)
        out: list[Any] = []
        first_boot = 0
        svc._send = lambda msg: out.append(msg) or True  # type: ignore[method-assign]
        clock = [0.0]
        svc.now = lambda: clock[0]  # type: ignore[method-assign]
        for boot in range(2):  # 4 s each: positions at 20 Hz, heartbeats at 1 Hz (ArduPilot's default)
            for k in range(80):
                clock[0] = 4.0 * boot + k * 0.05
                svc._on_message(frame(mavlink2.MAVLink_local_position_ned_message(
                    k * 50, 0.0, 0.0, -15.0, 0, 0, 0)), None)  # time_boot_ms from 0 again: a reboot
                if k % 20 == 5:
                    svc._on_message(frame(heartbeat), None)
            if boot == 0:
                first_boot = len(out)
        svc.streamer.stop()
        return out[:first_boot], out[first_boot:]

    def heartbeat_rate_requests(sent: list[Any]) -> int:
        return sum(1 for m in sent if m.get_type() == "COMMAND_LONG"
                   and m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
                   and int(m.param1) == mavlink2.MAVLINK_MSG_ID_HEARTBEAT)

    before, after = asyncio.run(main())
    assert heartbeat_rate_requests(before) == 1, [m.get_type() for m in before]
    assert heartbeat_rate_requests(after) == 1, [m.get_type() for m in after]  # after the reboot
