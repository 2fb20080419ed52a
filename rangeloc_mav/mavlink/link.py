"""One MAVLink link: transport + codec + tlog + peer locking, dispatching to a callback.

Receive path: the transport's read callback only appends the datagram (bytes + address) to a
bounded inbox and schedules one drain with loop.call_soon (none if one is pending); the drain,
in the next loop iteration, decodes and dispatches everything waiting in one go. A datagram that
arrives alone is therefore handled one iteration later, a few microseconds.

Overload ("drop old telemetry first, never ranges or commands"): asyncio reads one datagram per
loop iteration, so an inbox fed only by it would never fill and the kernel, which drops whole
datagrams unread, would still decide. The drain therefore empties the UDP socket into the inbox
after processing (up to inbox_hard_max reads, then one more drain is scheduled). When more than
inbox_max datagrams (or inbox_max_bytes) wait, the oldest non-priority datagrams are dropped,
unparsed, until within the bound (stats.telemetry_dropped). Priority is read from the frame
headers only (msgid at bytes 7..9, MAVLink 1 byte 5; every frame of the datagram is looked at):
a datagram holding any DISTANCE_SENSOR (from any sender), HEARTBEAT, COMMAND_ACK or STATUSTEXT
is never dropped by that rule. Priority datagrams alone can exceed the bound up to
inbox_hard_max / inbox_hard_max_bytes; beyond that the oldest of them go
(stats.priority_dropped), so memory stays bounded under a flood of ranges too. Datagrams from a
stray address (see below) never count as priority.
Stream links (tcp, serial) go through the same inbox and drain but are never trimmed: a chunk
boundary can split a frame, so a chunk cannot be dropped without corrupting the next frame; TCP
is lossless and flow-controlled (the sender waits), a serial line is slower than decoding.
Sends never block: a transport whose write buffer is over 64 KiB drops the frame (counted
in stats.send_dropped); that only happens when the link is wedged anyway. A udpin link has
nowhere to send before the autopilot's first heartbeat: those sends count in stats.send_no_peer.

udpin peer locking: the peer is the sender of the first datagram that holds a HEARTBEAT
from expect_system, component 1, autopilot != MAV_AUTOPILOT_INVALID. Until then nothing
is dispatched; afterwards datagrams from any other address are dropped undecoded
(stats.stray) and replies go only to the locked peer. A stray sender never takes over; if
relock_after_s is set, a new autopilot heartbeat from another address is accepted once
the locked peer has been silent that long (for autopilots that change port on reboot).
A link given `lock_on` (a ranging radio's own link, which sends no autopilot heartbeat) locks on
the first datagram holding a message it accepts instead (the radio's DISTANCE_SENSOR: a ground
station's heartbeat reaching the port first must not take it); with neither, on any valid message.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.mavlink.codec import MavCodec, describe_sample
from rangeloc_mav.mavlink.tlog import LINK_SENT, TlogWriter
from rangeloc_mav.mavlink.transport import LinkUrl, Transport, UdpTransport, make_transport, parse_url

log = logging.getLogger("rangeloc_mav.mavlink")

OnMessage = Callable[[Any, "MavlinkLink"], None]

# Never dropped by the inbox's bound: ranges, and what the supervisor and operator rely on.
PRIORITY_MSG_IDS: frozenset[int] = frozenset({
    mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR,
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink2.MAVLINK_MSG_ID_COMMAND_ACK,
    mavlink2.MAVLINK_MSG_ID_STATUSTEXT,
})
INBOX_MAX = 256  # datagrams waiting before the oldest telemetry is dropped
INBOX_MAX_BYTES = 256 * 1024
INBOX_HARD_MAX = 1024  # absolute cap, priority datagrams included
INBOX_HARD_MAX_BYTES = 1024 * 1024
_RECV_SIZE = 65536  # larger than any UDP payload


def is_priority(data: bytes) -> bool:
    """True when any MAVLink frame in data is a priority message.

    Headers only (no CRC, no decode): this runs on every waiting datagram under overload. Junk
    between frames is skipped to the next start marker, as the codec does; a garbage datagram
    may thus look like priority, which only means it is decoded (and rejected) rather than dropped.
    """
    n = len(data)
    i = 0
    while i < n:
        magic = data[i]
        if magic == 0xFD:
            if i + 10 > n:
                return False
            if (data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16) in PRIORITY_MSG_IDS:
                return True
            i += 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        elif magic == 0xFE:
            if i + 6 > n:
                return False
            if data[i + 5] in PRIORITY_MSG_IDS:
                return True
            i += 8 + data[i + 1]
        else:
            j2, j1 = data.find(b"\xfd", i), data.find(b"\xfe", i)
            if j2 < 0 and j1 < 0:
                return False
            i = j1 if j2 < 0 else j2 if j1 < 0 else min(j1, j2)
    return False


class Inbox:
    """The receive backlog: (data, addr) in arrival order, trimmed by the priority rule. No I/O.

    trim(): while more than max_datagrams or max_bytes wait, the oldest datagrams that keep()
    says are not priority are dropped; priority ones stay, up to hard_max_datagrams /
    hard_max_bytes, beyond which the oldest priority ones go too.
    """

    def __init__(
        self,
        max_datagrams: int = INBOX_MAX,
        max_bytes: int = INBOX_MAX_BYTES,
        hard_max_datagrams: int = INBOX_HARD_MAX,
        hard_max_bytes: int = INBOX_HARD_MAX_BYTES,
        keep: Callable[[bytes, Any], bool] = lambda data, _addr: is_priority(data),
    ) -> None:
        if not 0 < max_datagrams <= hard_max_datagrams or not 0 < max_bytes <= hard_max_bytes:
            raise ValueError("inbox bounds: need 0 < max <= hard max (datagrams and bytes)")
        self.max_datagrams = max_datagrams
        self.max_bytes = max_bytes
        self.hard_max_datagrams = hard_max_datagrams
        self.hard_max_bytes = hard_max_bytes
        self.keep = keep
        self.bytes = 0
        self._q: deque[tuple[bytes, Any]] = deque()

    def __len__(self) -> int:
        return len(self._q)

    def push(self, data: bytes, addr: Any) -> bool:
        """Append; True when the hard limit is passed (the caller must trim now)."""
        self._q.append((data, addr))
        self.bytes += len(data)
        return len(self._q) > self.hard_max_datagrams or self.bytes > self.hard_max_bytes

    @property
    def over_bound(self) -> bool:
        return len(self._q) > self.max_datagrams or self.bytes > self.max_bytes

    def trim(self) -> tuple[int, int]:
        """Apply the rule; return (non-priority dropped, priority dropped)."""
        q = self._q
        excess_n = len(q) - self.max_datagrams
        excess_b = self.bytes - self.max_bytes
        if excess_n <= 0 and excess_b <= 0:
            return 0, 0
        keep = self.keep
        kept: deque[tuple[bytes, Any]] = deque()
        dropped = 0
        for item in q:  # oldest first; headers are only peeked while something must go
            if (excess_n > 0 or excess_b > 0) and not keep(*item):
                excess_n -= 1
                excess_b -= len(item[0])
                self.bytes -= len(item[0])
                dropped += 1
            else:
                kept.append(item)
        # Still over the hard limit: everything left is priority (bound <= hard limit).
        prio_dropped = 0
        while len(kept) > self.hard_max_datagrams or self.bytes > self.hard_max_bytes:
            self.bytes -= len(kept.popleft()[0])
            prio_dropped += 1
        self._q = kept
        return dropped, prio_dropped

    def take(self) -> deque[tuple[bytes, Any]]:
        """Everything waiting, oldest first; the inbox is empty afterwards."""
        q, self._q = self._q, deque()
        self.bytes = 0
        return q

    def clear(self) -> None:
        self._q.clear()
        self.bytes = 0


@dataclass
class LinkStats:
    datagrams: int = 0  # datagrams (or stream reads) from the peer
    messages: int = 0  # dispatched to on_message
    sent: int = 0
    send_dropped: int = 0  # not handed to the OS (buffer full, link down)
    send_no_peer: int = 0  # not sent: no peer yet (udpin before the autopilot's first heartbeat)
    stray: int = 0  # datagrams from other senders after the lock
    before_lock: int = 0  # datagrams before the peer was known (no autopilot heartbeat in them)
    callback_errors: int = 0
    telemetry_dropped: int = 0  # non-priority datagrams dropped unparsed by the inbox's bound
    priority_dropped: int = 0  # priority datagrams dropped at the inbox's hard limit
    inbox_peak: int = 0  # most datagrams seen waiting by a drain
    bad: dict[str, int] = field(default_factory=dict)  # the codec's dropped frames by reason
    first_bad: dict[str, bytes] = field(default_factory=dict)  # the codec's: how each reason's first began

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["bad"] = dict(self.bad)
        d["first_bad"] = {k: v.hex() for k, v in self.first_bad.items()}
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
        lock_on: Callable[[Any], bool] | None = None,
        inbox_max: int = INBOX_MAX,
        inbox_max_bytes: int = INBOX_MAX_BYTES,
        inbox_hard_max: int = INBOX_HARD_MAX,
        inbox_hard_max_bytes: int = INBOX_HARD_MAX_BYTES,
    ) -> None:
        self.url = url if isinstance(url, LinkUrl) else parse_url(url)
        self.codec = codec
        self.on_message = on_message
        self.tlog = tlog
        self.link_number = link_number
        self.expect_system = expect_system
        self.name = name
        self.relock_after_s = relock_after_s
        self.lock_on = lock_on
        self._lock_refusal_logged = False
        self._stats = LinkStats(bad=codec.stats.bad, first_bad=codec.stats.first_bad)
        self._drops_logged = 0  # reasons in codec.stats.first_bad already logged
        self.last_heartbeat_time: float | None = None  # monotonic, autopilot heartbeat
        self.last_receive_time: float | None = None  # monotonic, any valid message from the peer
        self._peer_time: float = 0.0
        self._inbox = Inbox(inbox_max, inbox_max_bytes, inbox_hard_max, inbox_hard_max_bytes, self._keeps)
        self._drain_handle: asyncio.Handle | None = None
        self._rx_loop: asyncio.AbstractEventLoop | None = None
        self._rx_sock: socket.socket | None = None  # a dup of the UDP socket, to empty it per wake
        self._rx_buf = bytearray(_RECV_SIZE)
        self._transport: Transport = make_transport(self.url, self._receive, self._on_lost)
        self._locks_peer = self.url.kind == "udpin"

    # --- public -------------------------------------------------------------------------------

    async def open(self) -> None:
        """Bind / connect. UDP bind errors raise LinkError naming the URL; streams retry."""
        self._rx_loop = asyncio.get_running_loop()
        await self._transport.open()
        tr = self._transport
        # asyncio reads one datagram per loop iteration; to let the inbox (not the kernel) decide
        # what is dropped, the drain empties the socket through this duplicate.
        sock = tr.udp_socket if isinstance(tr, UdpTransport) else None
        if sock is not None:
            self._rx_sock = socket.socket(sock.family, sock.type, fileno=os.dup(sock.fileno()))
            self._rx_sock.setblocking(False)
        log.info("%s link on %s", self.name, self.url)

    def close(self) -> None:
        self._transport.close()
        if self._drain_handle is not None:
            self._drain_handle.cancel()
            self._drain_handle = None
        self._inbox.clear()
        if self._rx_sock is not None:
            self._rx_sock.close()
            self._rx_sock = None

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
            # a heartbeat due before the autopilot spoke (udpin) had nowhere to go: not a drop
            if self._transport.peer is None:
                self._stats.send_no_peer += 1
            else:
                self._stats.send_dropped += 1
            return False
        self._stats.sent += 1
        if self.tlog is not None:
            self.tlog.write(frame, LINK_SENT)
        return True

    # --- receive ------------------------------------------------------------------------------

    @property
    def inbox(self) -> Inbox:
        return self._inbox

    def _receive(self, data: bytes, addr: Any) -> None:
        """The transport's read callback: queue only, decode later (one drain per iteration)."""
        if self._inbox.push(data, addr):
            self._trim()
        if self._drain_handle is None and self._rx_loop is not None:
            self._drain_handle = self._rx_loop.call_soon(self._drain)

    def _read_more(self, sock: socket.socket) -> None:
        """Move what the kernel holds into the inbox (bounded per drain so reads cannot starve the loop)."""
        inbox, buf = self._inbox, self._rx_buf
        view = memoryview(buf)
        for _ in range(inbox.hard_max_datagrams):
            try:
                n, addr = sock.recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable and friends, as asyncio's error_received counts
                tr = self._transport
                if isinstance(tr, UdpTransport):
                    tr.send_errors += 1
                return
            if inbox.push(bytes(view[:n]), addr):
                self._trim()

    def _trim(self) -> None:
        if self._transport.stream:  # chunks of a byte stream cannot be dropped (see module doc)
            return
        dropped, prio = self._inbox.trim()
        st = self._stats
        st.telemetry_dropped += dropped
        if prio:
            if st.priority_dropped == 0:
                log.warning("%s link: receive inbox full of priority datagrams; dropping the oldest",
                            self.name)
            st.priority_dropped += prio

    def _keeps(self, data: bytes, addr: Any) -> bool:
        """Priority for the inbox: never for a stray sender, whose datagrams are dropped anyway."""
        peer = self._transport.peer
        if self._locks_peer and peer is not None and addr != peer and not self._may_relock():
            return False
        return is_priority(data)

    def _drain(self) -> None:
        self._drain_handle = None
        inbox = self._inbox
        st = self._stats
        if len(inbox) > st.inbox_peak:
            st.inbox_peak = len(inbox)
        if inbox.over_bound:
            self._trim()
        for data, addr in inbox.take():
            try:
                self._on_data(data, addr)
            except Exception:  # never lose the rest of the batch (on_message errors are caught inside)
                st.callback_errors += 1
                log.exception("%s link: receive failed", self.name)
        # What arrived meanwhile is read after processing, not before: a lone range pays no
        # extra syscall, and a backlog still reaches the inbox (and its rule) before it is decoded.
        sock = self._rx_sock
        if sock is not None:
            self._read_more(sock)
            if len(inbox) and self._drain_handle is None and self._rx_loop is not None:
                self._drain_handle = self._rx_loop.call_soon(self._drain)

    def _log_new_drops(self) -> None:
        """Once per drop reason, what the first dropped input looked like (the counts are in the stats)."""
        first = self.codec.stats.first_bad
        for reason in list(first)[self._drops_logged:]:
            log.warning("%s link: dropped input (%s; every drop is counted in the link's stats), the first "
                        "began: %s", self.name, reason, describe_sample(first[reason]))
        self._drops_logged = len(first)

    def _on_data(self, data: bytes, addr: Any) -> None:
        """One datagram (or stream chunk) from the inbox: peer lock, decode, tlog, dispatch."""
        tr = self._transport
        if self._locks_peer and tr.peer is not None and addr != tr.peer and not self._may_relock():
            self._stats.stray += 1
            return
        msgs = self.codec.feed(data) if tr.stream else self.codec.decode(data)
        if len(self.codec.stats.first_bad) != self._drops_logged:
            self._log_new_drops()
        if self._locks_peer and addr != tr.peer:
            if not self._locking(msgs):
                self._stats.before_lock += 1
                if self.lock_on is not None and msgs and not self._lock_refusal_logged:
                    # a radio with other ids than configured would otherwise leave no trace
                    self._lock_refusal_logged = True
                    first = msgs[0]
                    log.warning("%s link: %s from %d/%d (%s) is not the sender it waits for; counted in "
                                "before_lock, not used", self.name, first.get_type(), first.get_srcSystem(),
                                first.get_srcComponent(), addr)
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
        if self.lock_on is not None:
            return any(self.lock_on(m) for m in msgs)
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
        # The old connection's chunks go through the codec before its partial frame is forgotten.
        if self._drain_handle is not None:
            self._drain_handle.cancel()
            self._drain()
        self.codec.reset_stream()
