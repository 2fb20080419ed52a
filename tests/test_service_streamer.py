"""SetpointStreamer on a real asyncio loop: rate, re-send, immediate stop, never a NaN."""

from __future__ import annotations

import asyncio
import itertools
import math

import pytest

from rangeloc_mav.service.streamer import AltitudeHold, Setpoint, SetpointStreamer, make_setpoint
from rangeloc_mav.service.supervisor import Stream

ALT = AltitudeHold(altitude=15.0, gain=0.5, max_vd=1.5)


def test_make_setpoint() -> None:
    assert make_setpoint(Stream.NONE, (1.0, 2.0), 0.3, 0.0, -15.0, ALT) is None
    sp = make_setpoint(Stream.GUIDANCE, (1.0, 2.0), 0.3, 0.0, -15.0, ALT)
    assert sp == Setpoint(1.0, 2.0, 0.0, 0.3)
    hold = make_setpoint(Stream.HOLD, (1.0, 2.0), 0.3, 1.2, -5.0, ALT)  # 10 m low: climb, clamped
    assert hold == Setpoint(0.0, 0.0, -1.5, 1.2)
    assert make_setpoint(Stream.GUIDANCE, None, None, 0.7, None, ALT) == Setpoint(0.0, 0.0, 0.0, 0.7)


def run_stream(
    script: object, duration: float, rate: float = 50.0, scale: float = 1.0
) -> list[tuple[float, Setpoint]]:
    sent: list[tuple[float, Setpoint]] = []

    async def main() -> None:
        loop = asyncio.get_running_loop()

        def send(sp: Setpoint) -> bool:
            sent.append((loop.time(), sp))
            return True

        s = SetpointStreamer(send, rate, ALT, time_scale=scale)
        await script(s)  # type: ignore[operator]
        await asyncio.sleep(duration)
        s.stop()

    asyncio.run(main())
    return sent


def test_rate_and_resend_of_last_command() -> None:
    async def script(s: SetpointStreamer) -> None:
        s.update_own(down=-15.0, yaw=0.5)
        s.set_stream(Stream.GUIDANCE)
        s.set_command((3.0, 4.0), 0.9)

    sent = run_stream(script, 0.5, rate=50.0)
    # first a hold (no command yet when the stream started), then the command, re-sent
    assert sent[0][1] == Setpoint(0.0, 0.0, 0.0, 0.5)
    assert all(sp == Setpoint(3.0, 4.0, 0.0, 0.9) for _, sp in sent[1:])
    assert 20 <= len(sent) <= 30  # 50 Hz for 0.5 s
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(sent[1:])]
    assert max(gaps) < 0.04


def test_time_scale_multiplies_the_wall_rate() -> None:
    async def script(s: SetpointStreamer) -> None:
        s.set_stream(Stream.HOLD)

    sent = run_stream(script, 0.3, rate=10.0, scale=10.0)  # 10 Hz of vehicle time at 10x = 100 Hz
    assert 22 <= len(sent) <= 34


def test_stop_is_immediate() -> None:
    sent: list[float] = []

    async def main() -> float:
        loop = asyncio.get_running_loop()
        s = SetpointStreamer(lambda sp: sent.append(loop.time()) or True, 50.0, ALT)
        s.set_stream(Stream.HOLD)
        await asyncio.sleep(0.2)
        s.set_stream(Stream.NONE)
        stopped = loop.time()
        await asyncio.sleep(0.2)
        return stopped

    stopped = asyncio.run(main())
    assert sent and max(sent) <= stopped


def test_nonfinite_command_becomes_a_counted_hold() -> None:
    streamers: list[SetpointStreamer] = []

    async def script(s: SetpointStreamer) -> None:
        streamers.append(s)
        s.update_own(down=-15.0, yaw=0.25)
        s.set_stream(Stream.GUIDANCE)
        s.set_command((math.nan, 1.0), 0.1)

    sent = run_stream(script, 0.1)
    assert sent and all(sp.finite for _, sp in sent)
    assert all(sp.vn == 0.0 and sp.ve == 0.0 for _, sp in sent[1:])
    assert streamers[0].nonfinite >= 1


def test_send_errors_do_not_kill_the_timer() -> None:
    calls: list[int] = []

    async def main() -> SetpointStreamer:
        def send(sp: Setpoint) -> bool:
            calls.append(1)
            raise OSError("boom")

        s = SetpointStreamer(send, 50.0, ALT)
        s.set_stream(Stream.HOLD)
        await asyncio.sleep(0.1)
        s.stop()
        return s

    s = asyncio.run(main())
    assert len(calls) >= 3 and s.send_failed == len(calls) and s.sent == 0


@pytest.mark.parametrize("stream", [Stream.HOLD, Stream.GUIDANCE])
def test_hold_yaw_is_captured_when_the_stream_starts(stream: Stream) -> None:
    async def script(s: SetpointStreamer) -> None:
        s.update_own(down=-15.0, yaw=1.0)
        s.set_stream(stream)
        s.update_own(yaw=2.0)  # the vehicle turns: the hold keeps the yaw it started with

    sent = run_stream(script, 0.1)
    assert all(sp.yaw == 1.0 for _, sp in sent)
