"""The engaged-flight record: a file that tells a restarted service its vehicle's flight was
engaged by an earlier run, so that it does not take it back (supervisor.py, `engaged_before`).

The supervisor's latches live in memory. A service that systemd restarts in the air (a crash)
would otherwise first hear the vehicle in the pilot's mode, or in the mode the autopilot's
failsafe chose when our setpoints stopped, and auto-engage it again; or, with either policy, offer
PX4 the hold stream, and PX4 returns to OFFBOARD by itself out of its offboard-loss failsafe once
setpoints resume. The record is written when
a flight is first engaged and removed when the vehicle disarms (or is first heard disarmed). A
record left by a flight the service never saw end (power cut in the air) only withholds the
stream and auto_engage from the next flight that is first heard armed in another mode, until it
is disarmed: it fails on the safe side.

Where: the systemd unit's StateDirectory ($STATE_DIRECTORY), else the tlog directory; with
neither, no record (a restart then acts as a first start would; `open_record` warns at start).
Writing it never stops
the service: an error is logged once and the record is tried again at the next change.
"""

from __future__ import annotations

import json
import logging
import os
from datetime import UTC, datetime
from pathlib import Path

log = logging.getLogger(__name__)

FILE_NAME = "engaged-flight.json"


def record_path(tlog_dir: str | None, environ: dict[str, str] | None = None) -> Path | None:
    """$STATE_DIRECTORY's first entry (systemd may list several, colon-separated), else tlog_dir."""
    env = os.environ if environ is None else environ
    state = env.get("STATE_DIRECTORY", "").split(":")[0]
    if state:
        return Path(state) / FILE_NAME
    return Path(tlog_dir) / FILE_NAME if tlog_dir else None


def open_record(tlog_dir: str | None, environ: dict[str, str] | None = None) -> FlightRecord:
    """The service's record; with no place for it, say so once, at start."""
    path = record_path(tlog_dir, environ)
    if path is None:
        log.warning("neither $STATE_DIRECTORY nor logging.tlog_dir: no engaged-flight record, so a "
                    "service restarted in the air may take its flight back (auto_engage, or PX4 "
                    "out of its offboard-loss failsafe) (docs/service-behaviour.md)")
    return FlightRecord(path)


class FlightRecord:
    """`recorded`: the file exists (read once at start); `sync(engaged)` makes the file say so."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.recorded = path is not None and path.is_file()
        self._warned = False

    def sync(self, engaged: bool) -> None:
        if self.path is None or engaged == self.recorded:
            return
        try:
            if engaged:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                tmp = self.path.with_suffix(".tmp")
                tmp.write_text(json.dumps({"engaged_at": datetime.now(UTC).isoformat(), "pid": os.getpid()}))
                os.replace(tmp, self.path)  # a crash mid-write leaves the old state, not half a file
            else:
                self.path.unlink(missing_ok=True)
        except OSError as exc:
            if not self._warned:
                self._warned = True
                log.error("engaged-flight record %s: %s (a restart in the air may take the flight back)",
                          self.path, exc)
            return
        self.recorded = engaged
