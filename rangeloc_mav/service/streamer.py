"""The setpoint stream: SET_POSITION_TARGET_LOCAL_NED (velocity + yaw, type_mask 0x09C7) at a fixed rate.

PX4 leaves OFFBOARD and ArduPilot brakes when setpoints stop, so the last command is re-sent
from a loop timer (asyncio call_at, no polling) between guidance steps. A new command is sent
at once and restarts the period, so no guidance decision is skipped and the rate never drops
below the configured one. Altitude is held through vd (the mask ignores z) with a P controller.
`set_stream(Stream.NONE)` cancels the timer: nothing more leaves after the supervisor's word.
Before every send the streamer also asks `may_send(clock())` (the supervisor's `may_stream`:
link up, position and range data no older than safety.max_data_age, in the service clock); on a
no it sends nothing and calls `on_refused(now)`, so data going stale stops the stream at the first
send due after it, even when a starved loop runs that send before the supervisor's tick.

`make_setpoint` is the pure part; `SetpointStreamer` is the timer around it.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

from rangeloc_mav.mavlink.messages import altitude_hold_vd
from rangeloc_mav.service.supervisor import Stream

log = logging.getLogger("rangeloc_mav.service")


@dataclass(frozen=True, slots=True)
class Setpoint:
    """Velocity NED (m/s) and absolute yaw (rad, 0 = north, clockwise)."""

    vn: float
    ve: float
    vd: float
    yaw: float

    @property
    def finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.vn, self.ve, self.vd, self.yaw))


@dataclass(frozen=True, slots=True)
class AltitudeHold:
    altitude: float  # m above the local origin
    gain: float  # 1/s
    max_vd: float  # m/s


def make_setpoint(
    stream: Stream,
    velocity: tuple[float, float] | None,
    yaw: float | None,
    hold_yaw: float,
    down: float | None,
    alt: AltitudeHold,
) -> Setpoint | None:
    """The setpoint for this tick, None when nothing is to be sent.

    HOLD, or GUIDANCE without a command yet: zero horizontal velocity at hold_yaw.
    vd holds alt.altitude (0 when the altitude is unknown: neither climb nor sink blind).
    """
    if stream == Stream.NONE:
        return None
    vd = 0.0 if down is None else altitude_hold_vd(down, -alt.altitude, alt.gain, alt.max_vd)
    if stream == Stream.GUIDANCE and velocity is not None and yaw is not None:
        return Setpoint(velocity[0], velocity[1], vd, yaw)
    return Setpoint(0.0, 0.0, vd, hold_yaw)


class SetpointStreamer:
    """Sends make_setpoint(...) every period of the vehicle's clock while the stream is not NONE.

    send(setpoint) -> bool puts it on the link. time_scale: the vehicle's clock runs this many
    times faster than the wall clock (SITL speed-up), so the wall period is 1 / (rate * scale).
    """

    def __init__(
        self,
        send: Callable[[Setpoint], bool],
        rate_hz: float,
        altitude: AltitudeHold,
        *,
        time_scale: float = 1.0,
        loop: asyncio.AbstractEventLoop | None = None,
        clock: Callable[[], float] | None = None,
        may_send: Callable[[float], bool] | None = None,
        on_refused: Callable[[float], None] | None = None,
    ) -> None:
        if may_send is not None and clock is None:
            raise ValueError("may_send needs the clock it is asked in")
        self._send = send
        # (service clock, may a setpoint leave at this time) or None: no gate
        self._gate = (clock, may_send) if clock is not None and may_send is not None else None
        self._on_refused = on_refused  # (service time) -> tell the supervisor; it stops the stream
        self.period = 1.0 / (rate_hz * time_scale)  # s of wall clock
        self.altitude = altitude
        self._loop = loop
        self.stream = Stream.NONE
        self._velocity: tuple[float, float] | None = None
        self._yaw: float | None = None
        self._hold_yaw = 0.0
        self._own_down: float | None = None
        self._own_yaw: float | None = None
        self._handle: asyncio.TimerHandle | None = None
        self._next_due = 0.0
        self.sent = 0
        self.send_failed = 0
        self.nonfinite = 0  # commands that were not finite: a hold was sent instead
        self.refused = 0  # sends may_send refused (stale data / link lost): nothing left
        self.last: Setpoint | None = None

    # --- inputs -------------------------------------------------------------------------------

    def update_own(self, down: float | None = None, yaw: float | None = None) -> None:
        """The vehicle's latest altitude (down, m) and yaw (rad), for altitude hold and hold yaw."""
        if down is not None and math.isfinite(down):
            self._own_down = down
        if yaw is not None and math.isfinite(yaw):
            self._own_yaw = yaw

    def set_command(self, velocity: tuple[float, float], yaw: float) -> None:
        """A new guidance command: sent at once when streaming guidance, then re-sent each period."""
        self._velocity, self._yaw = velocity, yaw
        if self.stream == Stream.GUIDANCE:
            self._send_now()

    def set_stream(self, stream: Stream) -> None:
        """The supervisor's word. NONE stops at once; HOLD captures the current yaw."""
        if stream == self.stream:
            return
        old, self.stream = self.stream, stream
        if stream == Stream.HOLD or old == Stream.NONE:
            self._hold_yaw = self._current_yaw()
        if stream == Stream.NONE:
            self._cancel()
            return
        self._send_now()

    def stop(self) -> None:
        self.set_stream(Stream.NONE)

    # --- the timer ----------------------------------------------------------------------------

    def _current_yaw(self) -> float:
        if self._own_yaw is not None:
            return self._own_yaw
        if self.last is not None and math.isfinite(self.last.yaw):
            return self.last.yaw
        return 0.0

    def _send_now(self) -> None:
        self._cancel()
        self._emit()
        if self.stream == Stream.NONE or self._handle is not None:
            return  # a refusal stopped the stream (or restarted it) from inside _emit
        loop = self._loop or asyncio.get_running_loop()
        self._next_due = loop.time() + self.period
        self._handle = loop.call_at(self._next_due, self._tick)

    def _tick(self) -> None:
        self._handle = None
        if self.stream == Stream.NONE:
            return
        self._emit()
        if self.stream == Stream.NONE or self._handle is not None:
            return
        loop = self._loop or asyncio.get_running_loop()
        now = loop.time()
        self._next_due += self.period
        if self._next_due < now:  # fell behind (loop busy): restart the grid, do not burst
            self._next_due = now + self.period
        self._handle = loop.call_at(self._next_due, self._tick)

    def _emit(self) -> None:
        try:
            if self._gate is not None:
                clock, may_send = self._gate
                now = clock()
                if not may_send(now):  # data too old (or link lost): this one never leaves
                    self.refused += 1
                    if self._on_refused is not None:
                        self._on_refused(now)
                    return
            sp = make_setpoint(self.stream, self._velocity, self._yaw, self._hold_yaw, self._own_down,
                               self.altitude)
            if sp is None:
                return
            if not sp.finite:  # never a NaN/inf setpoint: hold instead, and count
                self.nonfinite += 1
                if self.nonfinite == 1 or self.nonfinite % 100 == 0:
                    log.error("non-finite setpoint %s replaced by a hold (%d so far)", sp, self.nonfinite)
                sp = Setpoint(0.0, 0.0, 0.0, self._current_yaw())
            assert sp.finite
            if self._send(sp):
                self.sent += 1
                self.last = sp
            else:
                self.send_failed += 1
        except Exception:  # the timer must survive anything a send does (a failing gate sends nothing)
            self.send_failed += 1
            log.exception("setpoint send failed")

    def _cancel(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None
