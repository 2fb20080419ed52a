"""The vehicle's own recent positions, to know where it was when a range was measured.

Pure and synchronous. Ranges and positions are stamped by their senders' clocks (time_boot_ms);
a range is paired with the position interpolated to its own timestamp, never with "the latest".
"""

from __future__ import annotations

import bisect
from collections import deque

from rangeloc_mav.mavlink.messages import PositionSample


class PoseHistory:
    """Bounded, time-ordered buffer of PositionSample with linear interpolation.

    at(t) interpolates between the samples around t. Outside the samples it holds the end
    sample for at most max_extrapolation_s (holding, not extrapolating with velocity:
    over 0.2 s the difference is centimetres and a stale velocity cannot run away);
    further away, or across a gap longer than max_gap_s, it returns None.
    A sample older than the newest (the autopilot rebooted and time_boot_ms restarted)
    clears the history first, and so does `add(s, reset=True)`: the autopilot moved its local
    origin (an EKF reset, MessageFilter's accepted position jump), so the samples before it are
    in another frame and must never be interpolated with the new ones. `resets` counts both.
    A sample with the same time as the newest replaces it.
    """

    def __init__(
        self, max_samples: int = 512, max_extrapolation_s: float = 0.2, max_gap_s: float = 1.0
    ) -> None:
        if max_samples < 2:
            raise ValueError("PoseHistory needs max_samples >= 2")
        self._samples: deque[PositionSample] = deque(maxlen=max_samples)
        self._times: deque[float] = deque(maxlen=max_samples)
        self.max_extrapolation_s = max_extrapolation_s
        self.max_gap_s = max_gap_s
        self.resets = 0

    def __len__(self) -> int:
        return len(self._samples)

    @property
    def latest(self) -> PositionSample | None:
        return self._samples[-1] if self._samples else None

    def clear(self) -> None:
        self._samples.clear()
        self._times.clear()

    def add(self, s: PositionSample, reset: bool = False) -> None:
        """Append s; reset (PositionEvent.reset): s starts a new frame, forget the samples before it."""
        if self._times:
            last = self._times[-1]
            if reset or s.time_s < last:
                self.resets += 1
                self.clear()
            elif s.time_s == last:
                self._samples.pop()
                self._times.pop()
        self._samples.append(s)
        self._times.append(s.time_s)

    def at(self, time_s: float) -> PositionSample | None:
        if not self._samples:
            return None
        times = self._times
        if time_s >= times[-1]:
            return self._samples[-1] if time_s - times[-1] <= self.max_extrapolation_s else None
        if time_s <= times[0]:
            return self._samples[0] if times[0] - time_s <= self.max_extrapolation_s else None
        i = bisect.bisect_right(times, time_s)  # times[i-1] <= time_s < times[i]
        a, b = self._samples[i - 1], self._samples[i]
        if b.time_s - a.time_s > self.max_gap_s:
            # Nearest end only when close to it: across a long gap the path is unknown.
            if time_s - a.time_s <= self.max_extrapolation_s:
                return a
            if b.time_s - time_s <= self.max_extrapolation_s:
                return b
            return None
        w = (time_s - a.time_s) / (b.time_s - a.time_s)
        return PositionSample(
            time_s,
            a.north + w * (b.north - a.north),
            a.east + w * (b.east - a.east),
            a.down + w * (b.down - a.down),
            a.vn + w * (b.vn - a.vn),
            a.ve + w * (b.ve - a.ve),
            a.vd + w * (b.vd - a.vd),
        )
