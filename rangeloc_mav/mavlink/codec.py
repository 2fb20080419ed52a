"""MAVLink 2 codec: bytes <-> pymavlink messages, no I/O (sans-IO, like h11).

pymavlink's `MAVLink` object is used only to pack messages and to decode one frame whose
bounds this module has already found. Framing is done here because pymavlink's stream
parser keeps state between calls (a datagram's leftover bytes would corrupt the next one)
and raises on some inputs. `decode` never raises: every dropped frame is counted by reason
in `stats.bad` (reasons listed in docs/mavlink.md).

Signing: outgoing frames are signed by pymavlink (`signing.secret_key`, `sign_outgoing`,
`link_id`, `timestamp`, as `mavutil.setup_signing` sets them). Incoming signatures are
checked here, not by pymavlink, because pymavlink's `check_signature` stores a frame's
timestamp for its stream *before* checking the hash: one forged frame with a far-future
timestamp would make every genuine frame from that stream look like a replay (a denial of
service), and forged frames from random ids grow its timestamp table without bound.
Here the hash is checked first and only authentic frames move a stream's timestamp.

One MavCodec per link: the stream buffer (`feed`) and the signing state belong to a link.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

MAVLink_message = mavlink2.MAVLink_message

_V2 = mavlink2.PROTOCOL_MARKER_V2  # 0xFD
_V1 = mavlink2.PROTOCOL_MARKER_V1  # 0xFE
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_SIG_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN  # 13
_SIGNING_EPOCH = 1420070400  # 2015-01-01, the signing timestamp's origin (10 us units)
_NEW_STREAM_SLACK = 60 * 100_000  # a new stream may lag our timestamp by at most 1 minute


class SigningKeyError(ValueError):
    """The signing key file cannot be used; the message names the file and the fix."""


@dataclass(frozen=True)
class LinkSigning:
    """MAVLink 2 signing for one link (the service builds one per link from config.SigningConfig).

    key_file: 32 raw bytes or 64 hex digits; must not be accessible by group or others.
    link_id: written into our signatures (one per link).
    allow_unsigned: message names accepted unsigned (e.g. RADIO_STATUS from a radio that
    cannot sign); empty by default: every unsigned frame is dropped.
    """

    key_file: str
    link_id: int = 0
    sign_outgoing: bool = True
    allow_unsigned: tuple[str, ...] = ()


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """Read a 32-byte signing key, refusing files that group or others can access."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise SigningKeyError(f"signing key file {p}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SigningKeyError(f"signing key file {p} is not a regular file")
    if st.st_mode & 0o077:
        raise SigningKeyError(
            f"signing key file {p} is accessible by group/others (mode {stat.S_IMODE(st.st_mode):04o}): "
            f"run chmod 600 {p}"
        )
    data = p.read_bytes()
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningKeyError(
        f"signing key file {p} must hold 32 raw bytes or 64 hex digits, not {len(data)} bytes"
    )


# how much of the first input dropped for each reason is kept, to show what it was
SAMPLE_BYTES = 32


@dataclass
class CodecStats:
    """datagrams/bytes: what decode/feed were given; messages: decoded and accepted; bad: by reason;
    first_bad: for each reason, the first SAMPLE_BYTES of the first input dropped for it (the junk
    run, the frame, the cut-off tail), what a link's log and summary show."""

    datagrams: int = 0
    bytes: int = 0
    messages: int = 0
    sent: int = 0
    bad: Counter[str] = field(default_factory=Counter)
    first_bad: dict[str, bytes] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"datagrams": self.datagrams, "bytes": self.bytes, "messages": self.messages,
                "sent": self.sent, "bad": dict(self.bad),
                "first_bad": {k: v.hex() for k, v in self.first_bad.items()}}


def describe_sample(sample: bytes) -> str:
    """A dropped input's start for a log line: its hex, and its text when it reads as text (an
    autopilot's console output on a MAVLink port, a stray protocol)."""
    shown = sample.hex(" ")
    readable = sum(32 <= b < 127 or b in (9, 10, 13) for b in sample)
    if not sample or readable < 0.8 * len(sample):
        return shown
    return f"{shown} ({sample.decode('ascii', errors='replace')!r})"


class MavCodec:
    """Encode and decode MAVLink 2 for one link with our (system_id, component_id)."""

    def __init__(self, system_id: int, component_id: int, signing: LinkSigning | None = None) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.stats = CodecStats()
        # Sends: seq and signing state live here. Exposed as `mav` for pymavlink's *_encode helpers.
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        # Decodes: no signing set, so pymavlink never judges signatures (done here, see module doc).
        self._rx = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        # The service's own tlog records: never signed, never take a link sequence number.
        self._records = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._stream = bytearray()
        self._key: bytes | None = None
        self._allow_unsigned: frozenset[str] = frozenset()
        self._stream_ts: dict[tuple[int, int, int], int] = {}
        if signing is not None:
            self._key = load_signing_key(signing.key_file)
            self._allow_unsigned = frozenset(signing.allow_unsigned)
            self.mav.signing.secret_key = self._key
            self.mav.signing.sign_outgoing = signing.sign_outgoing
            self.mav.signing.link_id = signing.link_id
            self.mav.signing.timestamp = _signing_now()

    @property
    def signing(self) -> bool:
        return self._key is not None

    # --- encoding -----------------------------------------------------------------------------

    def encode(self, msg: Any) -> bytes:
        """Pack msg with our ids and the next sequence number (signed when configured)."""
        if self._key is not None:
            # Never reuse a timestamp after a restart: take the clock if it is ahead.
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, _signing_now())
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.stats.sent += 1
        return frame

    def encode_record(self, msg: Any) -> bytes:
        """Pack a service record for the tlog: our ids, unsigned, no link sequence used."""
        return msg.pack(self._records)

    # --- decoding -----------------------------------------------------------------------------

    def decode(self, datagram: bytes) -> list[Any]:
        """All valid messages in one datagram; nothing carries over to the next datagram."""
        self.stats.datagrams += 1
        self.stats.bytes += len(datagram)
        out, used = self._parse(datagram)
        if used < len(datagram):
            self._drop("truncated", datagram[used:])
        return out

    def feed(self, chunk: bytes) -> list[Any]:
        """Stream transports (TCP, serial): messages completed by chunk; a partial frame is kept."""
        self.stats.datagrams += 1
        self.stats.bytes += len(chunk)
        self._stream += chunk
        out, used = self._parse(self._stream)
        del self._stream[:used]
        return out

    def reset_stream(self) -> None:
        """Forget a partial frame (after a reconnect)."""
        if self._stream:
            self._drop("truncated", self._stream)
        self._stream.clear()

    def _drop(self, reason: str, data: bytes | bytearray) -> None:
        """Count a drop; keep the start of the first one for each reason."""
        self.stats.bad[reason] += 1
        if reason not in self.stats.first_bad:
            self.stats.first_bad[reason] = bytes(data[:SAMPLE_BYTES])

    def _parse(self, buf: bytes | bytearray) -> tuple[list[Any], int]:
        """Decode the complete frames in buf; return them and how many bytes were consumed."""
        out: list[Any] = []
        n = len(buf)
        i = 0
        while i < n:
            magic = buf[i]
            if magic != _V2 and magic != _V1:
                j2, j1 = buf.find(b"\xfd", i), buf.find(b"\xfe", i)
                j = min(j for j in (j2, j1, n) if j >= 0)
                self._drop("bad_prefix", buf[i : min(j, i + SAMPLE_BYTES)])  # one per run of junk
                i = j
                continue
            if n - i < 3:
                break
            plen = buf[i + 1]
            if magic == _V2:
                flags = buf[i + 2]
                if flags & ~_SIGNED:
                    self._drop("bad_incompat_flags", buf[i : i + SAMPLE_BYTES])
                    i += 1
                    continue
                flen = 12 + plen + (_SIG_LEN if flags & _SIGNED else 0)
            else:
                flen = 8 + plen
            if n - i < flen:
                break
            msg = self._frame(bytearray(buf[i : i + flen]))
            if msg is not None:
                out.append(msg)
                self.stats.messages += 1
            i += flen  # a bad frame is skipped whole, as pymavlink and the C library do
        return out, i

    def _frame(self, frame: bytearray) -> Any | None:
        plen = frame[1]
        msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16) if frame[0] == _V2 else frame[5]
        cls = mavlink2.mavlink_map.get(msgid)
        if cls is None:
            self._drop("unknown_id", frame)  # no CRC extra: cannot even tell it from noise
            return None
        if plen > cls.unpacker.size:  # shorter is legal (MAVLink 2 trims trailing zeros), longer is not
            self._drop("bad_length", frame)
            return None
        try:
            msg = self._rx.decode(frame)
        except mavlink2.MAVError as exc:
            self._drop("bad_crc" if "CRC" in exc.message else "decode_error", frame)
            return None
        except Exception:  # hostile input must never take the link down
            self._drop("decode_error", frame)
            return None
        if self._key is not None:
            reason = self._check_signature(frame, msg)
            if reason is not None:
                self._drop(reason, frame)
                return None
        return msg

    def _check_signature(self, frame: bytearray, msg: Any) -> str | None:
        assert self._key is not None
        if frame[0] != _V2 or not frame[2] & _SIGNED:
            return None if msg.get_type() in self._allow_unsigned else "unsigned"
        digest = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(frame[-6:])):
            return "bad_signature"
        link_id = frame[-13]
        ts = int.from_bytes(frame[-12:-6], "little")
        key = (link_id, msg.get_srcSystem(), msg.get_srcComponent())
        last = self._stream_ts.get(key)
        if last is not None and ts <= last:
            return "replayed"
        if last is None and ts + _NEW_STREAM_SLACK < self.mav.signing.timestamp:
            return "replayed"  # a new stream far older than our clock: a recording played back
        self._stream_ts[key] = ts
        self.mav.signing.timestamp = max(self.mav.signing.timestamp, ts)
        msg._signed = True
        msg._link_id = link_id
        return None


def _signing_now() -> int:
    return int((max(time.time(), _SIGNING_EPOCH) - _SIGNING_EPOCH) * 100_000)
