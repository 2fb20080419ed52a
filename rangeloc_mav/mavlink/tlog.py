"""tlog writer and reader: MAVProxy-style records, size-capped, never stops the caller.

A record is 8 bytes big-endian unsigned microseconds since the Unix epoch, then one raw
MAVLink frame. As in MAVProxy the low 2 bits of the timestamp carry the link number:

  0 LINK_AUTOPILOT  received on the autopilot link
  1 LINK_RANGE      received on the ranging radio's own link
  2 LINK_SERVICE    the service's own records (RL_EST, RL_CMD, RL_STATE), never on a link
  3 LINK_SENT       sent by us (setpoints, commands, heartbeats, statustext)

`mavlogdump.py` and `mavutil.mavlink_connection(path)` read these files.

Writing never raises: on a full disk (free space below min_free_bytes, or any OSError such
as ENOSPC) writing stops with one error log line and later records are counted in
`dropped`; `rotate()` (SIGHUP) tries again.

Durability: each timed flush is followed by an os.fsync in the event loop's default executor
(fsync on an SD card can take tens of ms), so a power cut loses about the last flush interval,
not what sat in the page cache. close() and rotate() flush and fsync synchronously.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import re
import shutil
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

LINK_AUTOPILOT = 0
LINK_RANGE = 1
LINK_SERVICE = 2
LINK_SENT = 3

log = logging.getLogger("rangeloc_mav.tlog")

_NAME_RE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d-\d\d-\d\dZ(-\d+)?\.tlog$")
_TS = struct.Struct(">Q")
_FREE_CHECK_BYTES = 256 * 1024  # re-check free space after this much written


def _fsync_and_close(fd: int) -> None:
    """Executor worker: fsync a dup of a tlog's fd and close it, whatever the writer did meanwhile."""
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def tlog_name(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).strftime("%Y-%m-%dT%H-%M-%SZ") + ".tlog"


class TlogWriter:
    """One file per run (and per rotation), named by its UTC start time, e.g. 2026-12-14T01-23-45Z.tlog.

    Files are flushed and fsynced at most flush_interval s after a write: by a call_later timer
    when an asyncio loop runs (the fsync then runs in the loop's default executor, one at a
    time), else at the next write (fsync in the caller's thread). A file is rotated when it
    would exceed max_file_bytes; the oldest tlogs in the directory (only files named like ours)
    are deleted so that the directory stays within max_total_bytes.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        max_file_bytes: int = 64 << 20,
        max_total_bytes: int = 1 << 30,
        min_free_bytes: int = 200 << 20,
        *,
        flush_interval: float = 1.0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if not 0 < max_file_bytes <= max_total_bytes:
            raise ValueError("tlog: need 0 < max_file_bytes <= max_total_bytes")
        self.directory = Path(directory)
        self.max_file_bytes = max_file_bytes
        self.max_total_bytes = max_total_bytes
        self.min_free_bytes = min_free_bytes
        self.flush_interval = flush_interval
        self._clock = clock
        self._file: BinaryIO | None = None
        self.path: Path | None = None
        self.file_bytes = 0
        self.records = 0
        self.dropped = 0
        self.error: str | None = None  # set when writing stopped
        self._last_flush = 0.0
        self._since_free_check = 0
        self._timer: asyncio.TimerHandle | None = None
        self._sync_pending = False  # an fsync runs in the executor
        self._sync_again = False  # a flush came while it ran: fsync once more when it ends
        self._closed = False
        self._open_new()

    @property
    def stopped(self) -> bool:
        return self._file is None

    # --- writing ------------------------------------------------------------------------------

    def write(self, frame: bytes, link_number: int, time_us: int | None = None) -> bool:
        """Append one record; False when it was dropped (writer stopped or closed)."""
        if self._file is None:
            self.dropped += 1
            return False
        if time_us is None:
            time_us = int(self._clock() * 1e6)
        record = _TS.pack(((time_us & ~3) | (link_number & 3)) & 0xFFFFFFFFFFFFFFFF) + frame
        if self.file_bytes + len(record) > self.max_file_bytes and self.file_bytes > 0:
            self.rotate()
            if self._file is None:
                self.dropped += 1
                return False
        try:
            self._file.write(record)
        except (OSError, ValueError) as exc:
            self._stop(f"write failed: {exc}")
            self.dropped += 1
            return False
        self.file_bytes += len(record)
        self.records += 1
        self._since_free_check += len(record)
        if self._since_free_check >= _FREE_CHECK_BYTES:
            self._since_free_check = 0
            if not self._enough_space():
                return True
        self._schedule_flush()
        return True

    def write_message(self, msg: Any, link_number: int, time_us: int | None = None) -> bool:
        """Write a message that was packed or decoded (its raw frame is msg.get_msgbuf())."""
        return self.write(bytes(msg.get_msgbuf()), link_number, time_us)

    def flush(self) -> None:
        """Hand Python's buffer to the OS (no fsync: the timer and close()/rotate() add that)."""
        self._cancel_timer()
        if self._file is None:
            return
        try:
            self._file.flush()
        except OSError as exc:
            self._stop(f"flush failed: {exc}")
            return
        self._last_flush = time.monotonic()

    def _schedule_flush(self) -> None:
        if self._timer is not None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no loop: flush at a write when the interval has passed
            if time.monotonic() - self._last_flush >= self.flush_interval:
                self.flush()
                self._sync()
            return
        self._timer = loop.call_later(self.flush_interval, self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        self.flush()
        self._sync_in_executor()

    def _sync(self) -> None:
        """fsync in the caller's thread (no event loop to hand it to); a failure stops writing."""
        if self._file is None:
            return
        try:
            os.fsync(self._file.fileno())
        except (OSError, ValueError) as exc:
            self._stop(f"fsync failed: {exc}")

    def _sync_in_executor(self) -> None:
        """fsync off the event loop, at most one in flight (a slow card must not stall guidance)."""
        if self._file is None:
            return
        if self._sync_pending:
            self._sync_again = True  # the running fsync may predate this flush
            return
        f = self._file
        try:
            fd = os.dup(f.fileno())  # the worker's own fd: a rotate/close meanwhile cannot close it
        except (OSError, ValueError) as exc:
            self._stop(f"fsync failed: {exc}")
            return
        try:
            fut = asyncio.get_running_loop().run_in_executor(None, _fsync_and_close, fd)
        except RuntimeError:  # the loop is ending and its executor is shut down: fsync here
            os.close(fd)
            self._sync()
            return
        self._sync_pending = True
        fut.add_done_callback(lambda done: self._on_synced(f, done))

    def _on_synced(self, f: BinaryIO, done: asyncio.Future[None]) -> None:
        self._sync_pending = False
        exc = None if done.cancelled() else done.exception()
        if exc is not None:
            if f is self._file:
                self._stop(f"fsync failed: {exc}")  # like a failed flush
                return
            # rotated or closed meanwhile: the current file is not affected, but this one may
            # have lost data (and the error may be consumed, so the final fsync may not see it)
            log.error("tlog: fsync of a file closed meanwhile failed: %s", exc)
        if self._sync_again:
            self._sync_again = False
            self._sync_in_executor()

    def _cancel_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    # --- files --------------------------------------------------------------------------------

    def rotate(self) -> None:
        """Close the current file and start a new one (SIGHUP; also retries after a stop)."""
        if self._closed:
            return
        self._close_file()
        self._open_new()

    def close(self) -> None:
        self._closed = True
        self._close_file()

    def _close_file(self) -> None:
        self._cancel_timer()
        f, self._file = self._file, None
        if f is not None:
            try:  # a final, durable file; blocks the caller (shutdown, SIGHUP, a size rotation)
                f.flush()
                os.fsync(f.fileno())
            except (OSError, ValueError) as exc:
                self._report(f"flush/fsync at close failed: {exc}")
            try:
                f.close()
            except OSError as exc:
                self._report(f"close failed: {exc}")

    def _open_file(self, path: Path) -> BinaryIO:
        """Open a new tlog file (a seam for tests that simulate a failing disk)."""
        return open(path, "xb")  # kept open across calls, closed by _close_file

    def _open_new(self) -> None:
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._enforce_total(self.max_total_bytes - self.max_file_bytes)
            if not self._enough_space(opening=True):
                return
            path = self._new_path()
            self._file = self._open_file(path)
        except OSError as exc:
            self._file = None
            self._stop(f"cannot open a tlog in {self.directory}: {exc}")
            return
        self.path = path
        self.file_bytes = 0
        self._since_free_check = 0
        self._last_flush = time.monotonic()
        self.error = None

    def _new_path(self) -> Path:
        base = tlog_name(self._clock())
        path = self.directory / base
        n = 1
        while path.exists():
            path = self.directory / base.replace(".tlog", f"-{n}.tlog")
            n += 1
        return path

    def tlog_files(self) -> list[Path]:
        """Our tlogs in the directory, oldest first (names sort by start time)."""
        try:
            names = [p for p in self.directory.iterdir() if _NAME_RE.match(p.name)]
        except OSError:
            return []
        return sorted(names, key=lambda p: (p.name[:20], len(p.name), p.name))

    def _enforce_total(self, budget: int) -> None:
        files = [p for p in self.tlog_files() if p != self.path or self._file is None]
        sizes = {}
        for p in files:
            try:
                sizes[p] = p.stat().st_size
            except OSError:
                sizes[p] = 0
        total = sum(sizes.values())
        for p in files:
            if total <= budget:
                break
            try:
                p.unlink()
                log.info("tlog: deleted %s to stay within %d bytes", p.name, self.max_total_bytes)
            except OSError as exc:
                log.warning("tlog: cannot delete %s: %s", p, exc)
            total -= sizes[p]

    def _enough_space(self, opening: bool = False) -> bool:
        try:
            free = shutil.disk_usage(self.directory).free
        except OSError as exc:
            self._stop(f"cannot check free space in {self.directory}: {exc}")
            return False
        if free < self.min_free_bytes:
            self._stop(f"free space {free} bytes in {self.directory} is below "
                       f"min_free_bytes {self.min_free_bytes}")
            return False
        return True

    def _stop(self, reason: str) -> None:
        """Stop writing; log one error line per stop (not per dropped record)."""
        f, self._file = self._file, None
        self._cancel_timer()
        if f is not None:
            with contextlib.suppress(OSError):  # the buffered tail cannot be written either
                f.close()
        self._report(reason)

    def _report(self, reason: str) -> None:
        if self.error is None:
            self.error = reason
            log.error("tlog writing stopped (the service keeps running): %s", reason)


# --- reading ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TlogRecord:
    time_us: int  # with the link bits cleared
    link_number: int
    msg: Any


def read_tlog(path: str | os.PathLike[str], *, include_unknown: bool = False) -> Iterator[TlogRecord]:
    """Records of a tlog in file order. Bad frames are skipped; a cut-off tail ends the file.

    Signatures are not checked (a tlog is our own record). include_unknown also yields
    messages outside the ardupilotmega dialect as pymavlink's UNKNOWN_<id>.
    """
    data = Path(path).read_bytes()
    mav = mavlink2.MAVLink(None)
    n = len(data)
    i = 0
    while i + 8 + 3 <= n:
        ts = _TS.unpack_from(data, i)[0]
        j = i + 8
        magic = data[j]
        if magic == mavlink2.PROTOCOL_MARKER_V2:
            flen = 12 + data[j + 1] + (13 if data[j + 2] & mavlink2.MAVLINK_IFLAG_SIGNED else 0)
        elif magic == mavlink2.PROTOCOL_MARKER_V1:
            flen = 8 + data[j + 1]
        else:
            i += 1  # corrupt: slide until a record lines up again
            continue
        if j + flen > n:
            return
        try:
            msg = mav.decode(bytearray(data[j : j + flen]))
        except Exception:  # a damaged frame: skip the record
            i = j + flen
            continue
        i = j + flen
        if msg.get_type().startswith("UNKNOWN_") and not include_unknown:
            continue
        yield TlogRecord(ts & ~3, ts & 3, msg)
