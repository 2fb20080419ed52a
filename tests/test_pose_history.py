"""PoseHistory: interpolation at a measurement's time, bounded, no runaway extrapolation, reboots."""

from __future__ import annotations

import pytest

from rangeloc_mav.mavlink.messages import PositionSample
from rangeloc_mav.pose_history import PoseHistory


def sample(t: float, north: float, east: float = 0.0, down: float = -15.0) -> PositionSample:
    return PositionSample(t, north, east, down, 8.0, 0.0, 0.0)


def test_empty() -> None:
    h = PoseHistory()
    assert h.at(1.0) is None and h.latest is None and len(h) == 0


def test_linear_interpolation() -> None:
    h = PoseHistory()
    h.add(sample(1.0, 0.0, 10.0))
    h.add(sample(1.1, 0.8, 11.0, -16.0))
    p = h.at(1.025)
    assert p is not None
    assert (p.time_s, p.north, p.east, p.down) == pytest.approx((1.025, 0.2, 10.25, -15.25))
    assert h.at(1.0).north == 0.0 and h.at(1.1).north == pytest.approx(0.8)


def test_no_extrapolation_beyond_the_limit() -> None:
    h = PoseHistory(max_extrapolation_s=0.2)
    h.add(sample(1.0, 0.0))
    h.add(sample(1.1, 0.8))
    assert h.at(1.25).north == pytest.approx(0.8)  # 0.15 s after the last: hold it
    assert h.at(1.31) is None
    assert h.at(0.85).north == 0.0
    assert h.at(0.79) is None


def test_gap_is_not_interpolated_across() -> None:
    h = PoseHistory(max_gap_s=1.0, max_extrapolation_s=0.2)
    h.add(sample(1.0, 0.0))
    h.add(sample(5.0, 32.0))
    assert h.at(3.0) is None
    assert h.at(1.1).north == 0.0 and h.at(4.9).north == 32.0


def test_bounded() -> None:
    h = PoseHistory(max_samples=10)
    for i in range(100):
        h.add(sample(i * 0.1, float(i)))
    assert len(h) == 10
    assert h.at(0.5) is None  # forgotten
    assert h.at(9.45).north == pytest.approx(94.5)


def test_time_going_back_clears_the_history() -> None:
    h = PoseHistory()
    for i in range(10):
        h.add(sample(100.0 + i * 0.1, float(i)))
    h.add(sample(0.5, -3.0))  # autopilot rebooted: time_boot_ms restarted
    assert len(h) == 1 and h.resets == 1
    assert h.at(100.5) is None  # old positions must not pair with new-clock ranges
    assert h.at(0.5).north == -3.0


def test_same_time_replaces() -> None:
    h = PoseHistory()
    h.add(sample(1.0, 0.0))
    h.add(sample(1.0, 2.0))
    assert len(h) == 1 and h.latest.north == 2.0
