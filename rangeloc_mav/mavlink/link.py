"""One MAVLink link: transport + codec + tlog + peer locking, dispatching to a callback.

Received messages go to on_message(msg, link) synchronously, inside the transport's read
callback: there is no receive queue in this process. The only buffer is the kernel's
socket (UDP: SO_RCVBUF, asked for 1 MiB) or tty buffer. If the consumer falls behind for
long, the kernel drops whole datagrams without looking at them, so a priority "drop old
telemetry first" cannot be done here; what protects ranges instead:
  - the ranging radio should be its own link (its own socket and buffer), so autopilot
    telemetry cannot crowd it out;
  - dispatch is cheap: decode + filter runs well above the 5,000 msg/s load target
    (see the throughput test); the consumer must stay cheap too (no awaits, no I/O).
Sends never block: a transport whose write buffer is over 64 KiB drops the frame (counted
in stats.send_dropped); that only happens when the link is wedged anyway.

udpin peer locking: the peer is the sender of the first datagram that holds a HEARTBEAT
from expect_system, component 1, autopilot != MAV_AUTOPILOT_INVALID. Until then nothing
is dispatched; afterwards datagrams from any other address are dropped undecoded
(stats.stray) and replies go only to the locked peer. A stray sender never takes over; if
relock_after_s is set, a new autopilot heartbeat from another address is accepted once
the locked peer has been silent that long (for autopilots that change port on reboot).
With expect_system=None (a ranging radio that sends no autopilot heartbeat) the lock
goes to the first sender whose datagram holds any valid message.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.mavlink.codec import MavCodec
from rangeloc_mav.mavlink.tlog import LINK_SENT, TlogWriter
from rangeloc_mav.mavlink.transport import LinkUrl, Transport, make_transport, parse_url

log = logging.getLogger("rangeloc_mav.mavlink")

OnMessage = Callable[[Any, "MavlinkLink"], None]


@dataclass
class LinkStats:
    datagrams: int = 0  # datagrams (or stream reads) from the peer
    messages: int = 0  # dispatched to on_message
    sent: int = 0
    send_dropped: int = 0  # not handed to the OS (no peer yet, buffer full, link down)
    stray: int = 0  # datagrams from other senders after the lock
    before_lock: int = 0  # datagrams before the peer was known (no autopilot heartbeat in them)
    callback_errors: int = 0
    bad: dict[str, int] = field(default_factory=dict)  # the codec's dropped frames by reason

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["bad"] = dict(self.bad)
        return d


class MavlinkLink:
    def __init__(
        self,
        url: str | LinkUrl,
        codec: MavCodec,
        on_message: OnMessage,
        tlog: TlogWriter | None = None,
        link_number: int = 0,
        expect_system: int | None = 1,
        name: str = "autopilot",
        relock_after_s: float | None = None,
    ) -> None:
        self.url = url if isinstance(url, LinkUrl) else parse_url(url)
        self.codec = codec
        self.on_message = on_message
        self.tlog = tlog
        self.link_number = link_number
        self.expect_system = expect_system
        self.name = name
        self.relock_after_s = relock_after_s
        self._stats = LinkStats(bad=codec.stats.bad)
        self.last_heartbeat_time: float | None = None  # monotonic, autopilot heartbeat
        self.last_receive_time: float | None = None  # monotonic, any valid message from the peer
        self._peer_time: float = 0.0
        self._transport: Transport = make_transport(self.url, self._on_data, self._on_lost)
        self._locks_peer = self.url.kind == "udpin"

    # --- public -------------------------------------------------------------------------------

    async def open(self) -> None:
        """Bind / connect. UDP bind errors raise LinkError naming the URL; streams retry."""
        await self._transport.open()
        log.info("%s link on %s", self.name, self.url)

    def close(self) -> None:
        self._transport.close()

    @property
    def peer(self) -> Any:
        return self._transport.peer

    @property
    def local_address(self) -> Any:
        return getattr(self._transport, "local_address", None)

    @property
    def stats(self) -> LinkStats:
        return self._stats

    @property
    def connected(self) -> bool:
        return self._transport.connected and self.peer is not None

    def send(self, msg: Any) -> bool:
        """Encode and send without blocking; the frame goes to the tlog as link 3 when sent."""
        frame = self.codec.encode(msg)
        return self.send_frame(frame)

    def send_frame(self, frame: bytes) -> bool:
        if not self._transport.send(frame):
            self._stats.send_dropped += 1
            return False
        self._stats.sent += 1
        if self.tlog is not None:
            self.tlog.write(frame, LINK_SENT)
        return True

    # --- receive ------------------------------------------------------------------------------

    def _on_data(self, data: bytes, addr: Any) -> None:
        tr = self._transport
        if self._locks_peer and tr.peer is not None and addr != tr.peer and not self._may_relock():
            self._stats.stray += 1
            return
        msgs = self.codec.feed(data) if tr.stream else self.codec.decode(data)
        if self._locks_peer and addr != tr.peer:
            if not self._locking(msgs):
                self._stats.before_lock += 1
                return
            if tr.peer is not None:
                log.warning("%s link: peer %s silent for %.1f s, now %s", self.name, tr.peer,
                            time.monotonic() - self._peer_time, addr)
            else:
                log.info("%s link: peer is %s", self.name, addr)
            tr.peer = addr
        self._stats.datagrams += 1
        if not msgs:
            return
        now = time.monotonic()
        self.last_receive_time = self._peer_time = now
        tlog = self.tlog
        for msg in msgs:
            if tlog is not None:
                tlog.write(msg.get_msgbuf(), self.link_number)
            if self._is_autopilot_heartbeat(msg):
                self.last_heartbeat_time = now
            self._stats.messages += 1
            try:
                self.on_message(msg, self)
            except Exception:  # one bad message handler must not kill the link
                self._stats.callback_errors += 1
                if self._stats.callback_errors == 1 or self._stats.callback_errors % 1000 == 0:
                    log.exception("%s link: on_message failed (%d so far)", self.name,
                                  self._stats.callback_errors)

    def _may_relock(self) -> bool:
        return self.relock_after_s is not None and time.monotonic() - self._peer_time > self.relock_after_s

    def _locking(self, msgs: list[Any]) -> bool:
        if self.expect_system is None:
            return bool(msgs)
        return any(self._is_autopilot_heartbeat(m) for m in msgs)

    def _is_autopilot_heartbeat(self, msg: Any) -> bool:
        if msg.get_type() != "HEARTBEAT":
            return False
        if self.expect_system is None:
            return msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID
        return (msg.get_srcSystem() == self.expect_system and msg.get_srcComponent() == 1
                and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID)

    def _on_lost(self, exc: BaseException | None) -> None:
        self.codec.reset_stream()
