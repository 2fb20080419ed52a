"""Real autopilot recordings (trimmed copies in tests/fixtures, see mavlink-fixtures.md).

The filter must take exactly the radio's ranges (component 158, id 7) and not PX4's downward
rangefinder, ignore the ground station's heartbeats, and decode the flight's modes. Also: the
radio's time_boot_ms is on the autopilot's clock, so ranges can be paired with interpolated
positions by timestamp.
"""

from __future__ import annotations

import bisect
import statistics
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from pymavlink import mavutil

from rangeloc_mav.mavlink import messages as m
from rangeloc_mav.mavlink.tlog import LINK_AUTOPILOT, LINK_RANGE, LINK_SENT, read_tlog
from rangeloc_mav.pose_history import PoseHistory

FIXTURES = Path(__file__).parent / "fixtures"
ARDUPILOT = FIXTURES / "ardupilot-guided-trimmed.tlog"
PX4 = FIXTURES / "px4-offboard-trimmed.tlog"
RADIO = m.RangeSource(1, 158, 7)


def classify(path: Path) -> tuple[m.MessageFilter, list[m.Event], Counter[int]]:
    f = m.MessageFilter(range_source=RADIO)
    events = []
    links: Counter[int] = Counter()
    for rec in read_tlog(path, include_unknown=True):
        links[rec.link_number] += 1
        if rec.link_number != LINK_SENT:  # what we sent is not input
            events.append(f.classify(rec.msg))
    return f, events, links


def modes(events: list[m.Event]) -> list[str]:
    out: list[str] = []
    for ev in events:
        if isinstance(ev, m.StatusEvent) and (not out or out[-1] != ev.status.mode_name):
            out.append(ev.status.mode_name)
    return out


def test_ardupilot_flight() -> None:
    f, events, links = classify(ARDUPILOT)
    assert links == {LINK_AUTOPILOT: 2791, LINK_RANGE: 375, LINK_SENT: 734}
    ranges = [e.measurement for e in events if isinstance(e, m.RangeEvent)]
    assert len(ranges) == 375 == f.accepted["RangeEvent"]
    assert all(r.source == "sys1/comp158/id7" for r in ranges)
    assert ranges[0].range_m == pytest.approx(51.29) and ranges[0].time_s == pytest.approx(52.231)
    assert modes(events) == ["STABILIZE", "GUIDED", "LAND"]
    assert f.accepted["StatusEvent"] == 94  # only system 1 component 1
    assert f.rejections == {"wrong system": 90}  # the ground station's heartbeats and SET_MODE (system 255)
    assert f.accepted["CommandAckEvent"] == 6 and f.accepted["PositionEvent"] == 962
    guided = [e.status for e in events if isinstance(e, m.StatusEvent) and e.status.mode_name == "GUIDED"]
    assert all(m.is_offboard_mode(s) for s in guided) and guided[-1].armed


def test_px4_flight_downward_rangefinder_is_not_a_target_range() -> None:
    f, events, links = classify(PX4)
    assert links == {LINK_AUTOPILOT: 3092, LINK_RANGE: 68, LINK_SENT: 240}
    ranges = [e.measurement for e in events if isinstance(e, m.RangeEvent)]
    assert len(ranges) == 68
    assert f.rejections["other sensor"] == 117  # PX4's own rangefinder: component 1, id 0, PITCH_270
    assert f.rejections["wrong system"] == 10  # ground station heartbeats
    assert f.rejections["undecodable"] == 41  # ids 8, 380, 410, 411, 436 outside the dialect
    assert modes(events) == ["AUTO_LOITER", "OFFBOARD", "AUTO_LAND"]
    assert not any(r.range_m < 20 for r in ranges)  # altitudes (about 15 m) never leak in


@pytest.mark.parametrize("path", [ARDUPILOT, PX4], ids=["ardupilot", "px4"])
def test_radio_stamps_share_the_autopilot_clock(path: Path) -> None:
    """Arrival-corrected offset between the radio's and LOCAL_POSITION_NED's time_boot_ms: a few ms.

    If the radio had its own boot clock the offset would be seconds (it started at another
    time) and would drift; PX4 SIH's boot clock runs about 1.5 % slower than the wall clock and
    the radio follows it.
    """
    lpn: list[tuple[float, float]] = []
    radio: list[tuple[float, float]] = []
    for rec in read_tlog(path):
        t = rec.msg.get_type()
        if t == "LOCAL_POSITION_NED":
            lpn.append((rec.time_us / 1e6, rec.msg.time_boot_ms / 1e3))
        elif t == "DISTANCE_SENSOR" and rec.link_number == LINK_RANGE:
            radio.append((rec.time_us / 1e6, rec.msg.time_boot_ms / 1e3))
    arrivals = [a for a, _ in lpn]
    offsets = []
    for arrival, boot in radio:
        i = min(bisect.bisect_left(arrivals, arrival), len(lpn) - 1)
        offsets.append((boot - lpn[i][1]) - (arrival - lpn[i][0]))
    assert abs(statistics.median(offsets)) < 0.02
    # So interpolation by timestamp finds an own position for (almost) every range.
    h = PoseHistory(max_samples=4096)
    for _, boot in lpn:
        h.add(m.PositionSample(boot, 0, 0, 0, 0, 0, 0))
    assert sum(h.at(boot) is not None for _, boot in radio) >= 0.95 * len(radio)


def test_mavutil_and_mavlogdump_read_the_fixtures() -> None:
    conn = mavutil.mavlink_connection(str(ARDUPILOT), dialect="ardupilotmega")
    n = 0
    while conn.recv_match() is not None:
        n += 1
    assert n == 2791 + 375 + 734
    tool = Path(sys.executable).parent / "mavlogdump.py"
    if tool.exists():
        out = subprocess.run(
            [sys.executable, str(tool), "--types", "DISTANCE_SENSOR", str(PX4)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 0 and out.stdout.count("DISTANCE_SENSOR") == 68 + 117
