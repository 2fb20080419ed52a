"""SetpointStreamer on a real asyncio loop: rate, re-send, immediate stop, never a NaN."""

from __future__ import annotations

import asyncio
import heapq
import itertools
import math
from collections.abc import Callable
from typing import Any

import pytest

from rangeloc_mav.config import AppConfig, EngagementConfig, SafetyConfig, from_mapping
from rangeloc_mav.service.app import Service
from rangeloc_mav.service.streamer import AltitudeHold, Setpoint, SetpointStreamer, make_setpoint
from rangeloc_mav.service.supervisor import State, Stream, Supervisor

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


def run_virtual(script: Callable[[SetpointStreamer], None], duration: float, rate: float = 50.0,
                scale: float = 1.0, loop: Any = None) -> list[tuple[float, Setpoint]]:
    """The streamer on FakeLoop's virtual clock (below): its timing is the streamer's own arithmetic,
    exact, whatever else the machine is doing."""
    loop = loop or FakeLoop()
    sent: list[tuple[float, Setpoint]] = []

    def send(sp: Setpoint) -> bool:
        sent.append((loop.time(), sp))
        return True

    s = SetpointStreamer(send, rate, ALT, time_scale=scale, loop=loop)
    script(s)
    loop.run_until(duration)
    s.stop()
    return sent


def test_rate_and_resend_of_last_command() -> None:
    def script(s: SetpointStreamer) -> None:
        s.update_own(down=-15.0, yaw=0.5)
        s.set_stream(Stream.GUIDANCE)
        s.set_command((3.0, 4.0), 0.9)

    sent = run_virtual(script, 0.51, rate=50.0)
    # first a hold (no command yet when the stream started), then the command, re-sent
    assert sent[0] == (0.0, Setpoint(0.0, 0.0, 0.0, 0.5))
    assert all(sp == Setpoint(3.0, 4.0, 0.0, 0.9) for _, sp in sent[1:])
    assert len(sent) == 2 + 25  # the hold and the command at 0, then one every 20 ms up to 0.5 s
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(sent[1:])]
    assert all(abs(g - 0.02) < 1e-9 for g in gaps), gaps


def test_a_new_command_restarts_the_period() -> None:
    """A command between re-sends goes out at once and the next re-send is a whole period after it."""
    loop = FakeLoop()
    streamers: list[SetpointStreamer] = []

    def script(s: SetpointStreamer) -> None:
        streamers.append(s)
        s.set_stream(Stream.GUIDANCE)
        s.set_command((1.0, 0.0), 0.0)
        loop.call_at(0.105, lambda: s.set_command((2.0, 0.0), 0.0))

    sent = run_virtual(script, 0.2, rate=10.0, loop=loop)
    times = [round(t, 9) for t, _ in sent]
    assert times == [0.0, 0.0, 0.1, 0.105, 0.205][: len(times)] and len(times) == 4, times


def test_time_scale_multiplies_the_wall_rate() -> None:
    sent = run_virtual(lambda s: s.set_stream(Stream.HOLD), 0.305, rate=10.0, scale=10.0)
    # 10 Hz of vehicle time at 10x = 100 Hz of wall time: at 0 and every 10 ms up to 0.3 s
    assert len(sent) == 31
    assert all(abs((b[0] - a[0]) - 0.01) < 1e-9 for a, b in itertools.pairwise(sent))


class LateLoop:
    """FakeLoop whose `late_at`-th timer callback runs `by` seconds after its due time (one late
    wake-up of a busy core)."""

    def __init__(self, late_at: int, by: float) -> None:
        self.inner = FakeLoop()
        self.late_at, self.by, self.calls = late_at, by, 0

    def time(self) -> float:
        return self.inner.time()

    def call_at(self, when: float, cb: Callable[[], None]) -> FakeHandle:
        self.calls += 1
        return self.inner.call_at(when + (self.by if self.calls == self.late_at else 0.0), cb)

    def run_until(self, t_end: float) -> None:
        self.inner.run_until(t_end)


def test_a_late_wake_up_restarts_the_grid_without_a_burst() -> None:
    """The 5th re-send wakes 35 ms late (1.75 periods at 50 Hz): it goes out then, the next one a whole
    period later; no catch-up burst of the missed ones, and never a gap below the period."""
    sent = run_virtual(lambda s: s.set_stream(Stream.HOLD), 0.3, rate=50.0, loop=LateLoop(5, 0.035))
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(sent)]
    assert min(gaps) >= 0.02 - 1e-9, gaps
    assert max(gaps) == pytest.approx(0.02 + 0.035) and sum(g > 0.021 for g in gaps) == 1, gaps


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

    loop = FakeLoop()

    def send(sp: Setpoint) -> bool:
        calls.append(1)
        raise OSError("boom")

    s = SetpointStreamer(send, 50.0, ALT, loop=loop)  # type: ignore[arg-type]
    s.set_stream(Stream.HOLD)
    loop.run_until(0.1)
    s.stop()
    assert len(calls) == 6 and s.send_failed == len(calls) and s.sent == 0  # 0, 20, ..., 100 ms


@pytest.mark.parametrize("stream", [Stream.HOLD, Stream.GUIDANCE])
def test_hold_yaw_is_captured_when_the_stream_starts(stream: Stream) -> None:
    async def script(s: SetpointStreamer) -> None:
        s.update_own(down=-15.0, yaw=1.0)
        s.set_stream(stream)
        s.update_own(yaw=2.0)  # the vehicle turns: the hold keeps the yaw it started with

    sent = run_stream(script, 0.1)
    assert all(sp.yaw == 1.0 for _, sp in sent)


# --- the send path's own data-age check --------------------------------------------------------


class FakeHandle:
    def __init__(self) -> None:
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class FakeLoop:
    """call_at/time on a virtual clock: timers run in time order (ties in scheduling order)."""

    def __init__(self) -> None:
        self.t = 0.0
        self._timers: list[tuple[float, int, FakeHandle, Callable[[], None]]] = []
        self._seq = itertools.count()

    def time(self) -> float:
        return self.t

    def call_at(self, when: float, cb: Callable[[], None]) -> FakeHandle:
        h = FakeHandle()
        heapq.heappush(self._timers, (when, next(self._seq), h, cb))
        return h

    def run_until(self, t_end: float) -> None:
        while self._timers and self._timers[0][0] <= t_end:
            when, _, h, cb = heapq.heappop(self._timers)
            if not h.cancelled:
                self.t = when
                cb()
        self.t = t_end

    def pending(self) -> int:
        return sum(not h.cancelled for _, _, h, _ in self._timers)


@pytest.mark.parametrize("stale", ["position", "range"])
def test_a_send_due_after_max_data_age_before_the_next_tick_sends_nothing(stale: str) -> None:
    """Supervisor ticks every 0.25 s, setpoints at 16 Hz (every 0.0625 s), max_data_age 0.5 s. The
    last `stale` data is at t = 0: the tick at 0.5 still sees it fresh (age == max), the send due at
    0.5625 must not leave, and the supervisor is in failsafe from 0.5625, not from the tick at 0.75."""
    loop = FakeLoop()
    safety = SafetyConfig(max_data_age=0.5, link_timeout=3.0)
    sup = Supervisor(EngagementConfig(), safety, altitude=ALT.altitude)
    sent: list[float] = []

    def send(sp: Setpoint) -> bool:
        sent.append(loop.time())
        return True

    def apply(actions: list[Any]) -> None:  # what Service._apply does with the stream
        streamer.set_stream(sup.stream)

    streamer = SetpointStreamer(send, 16.0, ALT, loop=loop, clock=loop.time,  # type: ignore[arg-type]
                                may_send=sup.may_stream, on_refused=lambda now: apply(sup.send_refused(now)))

    def tick() -> None:
        apply(sup.tick(loop.time()))
        if loop.time() < 1.0:
            loop.call_at(loop.time() + 0.25, tick)

    def fresh_other() -> None:  # the other data keeps flowing
        t = loop.time()
        apply(sup.range_received(t) if stale == "position" else sup.position(t, 0.0, 0.0, ALT.altitude))
        loop.call_at(t + 0.1, fresh_other)

    apply(sup.heartbeat(0.0, flavour="px4", mode_ours=True, armed=True, mode_name="OFFBOARD"))
    apply(sup.position(0.0, 0.0, 0.0, ALT.altitude))
    apply(sup.range_received(0.0))
    apply(sup.estimate(0.0, valid=True, converged=True))
    streamer.set_command((1.0, 0.0), 0.0)
    assert (sup.state, streamer.stream) == (State.TRACKING, Stream.GUIDANCE)
    loop.call_at(0.25, tick)
    loop.call_at(0.1, fresh_other)
    loop.run_until(1.2)

    assert sent and max(sent) == 0.5, sent  # the send at 0.5 (age == max) was the last one
    assert streamer.refused == 1 and streamer.stream == Stream.NONE
    fs = [c for c in sup.changes if c.new == State.FAILSAFE]
    assert len(fs) == 1 and fs[0].time == 0.5625 and stale in fs[0].reason, sup.changes
    assert sup.state == State.FAILSAFE


def test_the_service_gates_its_streamer_on_its_supervisor_in_the_service_clock() -> None:
    """Service wiring: the streamer asks supervisor.may_stream(service.now()) and a refusal goes to
    the supervisor (failsafe, STATUSTEXT) with nothing sent, even from inside _apply."""
    cfg = from_mapping(AppConfig, {"logging": {"tlog_dir": None}, "link": {"url": "udpin:127.0.0.1:9"}})

    async def main() -> tuple[Service, list[Any]]:
        svc = Service(cfg, install_signals=False)
        out: list[Any] = []
        svc._send = lambda msg: out.append(msg) or True  # type: ignore[method-assign]
        sup, t = svc.supervisor, svc.now() - 10.0 * cfg.safety.max_data_age  # data long gone by now
        sup.heartbeat(svc.now(), flavour="px4", mode_ours=True, armed=True, mode_name="OFFBOARD")
        sup.position(t, 0.0, 0.0, cfg.guidance.altitude)
        sup.range_received(t)
        acts = sup.estimate(t, valid=True, converged=True)  # decided at t: tracking, guidance
        assert sup.stream == Stream.GUIDANCE
        svc._apply(acts)  # the stream starts, its first send is refused: stop at once
        await asyncio.sleep(0.05)
        return svc, out

    svc, out = asyncio.run(main())
    assert svc.streamer.sent == 0 and svc.streamer.refused == 1 and svc.streamer.stream == Stream.NONE
    assert (svc.supervisor.state, svc.supervisor.stream) == (State.FAILSAFE, Stream.NONE)
    assert not [m for m in out if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    texts = [m.text for m in out if m.get_type() == "STATUSTEXT"]
    assert texts[-1].startswith("rangeloc: failsafe"), texts  # recorded after the outer change
    assert svc.summary()["setpoints_refused"] == 1


def test_ranges_that_cannot_be_placed_go_stale_and_stop_the_last_command() -> None:
    """The service's handler, fed real pymavlink frames on a service clock it does not own: a PX4
    in OFFBOARD flies the law; then its LOCAL_POSITION_NED falls 0.4 s behind the radio (congested
    telemetry, or the radio's clock off the autopilot's). No range can be paired with a position
    ("no position at range time"), so none reaches the estimator; they must count as stale data and
    stop commanding within max_data_age, not leave the last velocity flowing (it did, for 50 s and
    300 m, until the geofence)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from rangeloc_mav.mavlink.codec import MavCodec

    cfg = from_mapping(AppConfig, {"logging": {"tlog_dir": None}, "link": {"url": "udpin:127.0.0.1:9"}})
    ap, radio, dec = mavlink2.MAVLink(None, 1, 1), mavlink2.MAVLink(None, 1, 158), MavCodec(1, 191)
    target = (60.0, 40.0)

    def frame(sender: Any, msg: Any) -> Any:
        return dec.decode(bytes(msg.pack(sender)))[0]

    async def main() -> tuple[float, list[tuple[float, Any]], Service]:
        svc = Service(cfg, install_signals=False)
        clock = [0.0]
        svc.now = lambda: clock[0]  # type: ignore[method-assign]
        svc.streamer._gate = (svc.now, svc.supervisor.may_stream)
        sent: list[tuple[float, Any]] = []
        svc.streamer._send = lambda sp: sent.append((clock[0], sp)) or True  # type: ignore[method-assign]
        pos, lag_ms, lag_from = [0.0, 0.0], 0, -1.0
        past: dict[int, tuple[float, float]] = {}
        dt = 0.05
        for k in range(1, int(40.0 / dt)):
            t = k * dt
            clock[0] = t
            if sent and svc.supervisor.stream != Stream.NONE:  # the vehicle flies the last setpoint
                pos[0] += sent[-1][1].vn * dt
                pos[1] += sent[-1][1].ve * dt
            past[round(t * 1000)] = (pos[0], pos[1])
            if k % 5 == 0:
                hb = mavlink2.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3)  # PX4, OFFBOARD, armed
                svc._on_message(frame(ap, hb), None)
            ms = round(t * 1000) - lag_ms
            n, e = past.get(ms, pos)
            lpn = mavlink2.MAVLink_local_position_ned_message(ms, n, e, -15.0, 0, 0, 0)
            svc._on_message(frame(ap, lpn), None)
            if k % 2 == 0:
                if lag_from < 0 and t > 15.0 and svc.supervisor.stream == Stream.GUIDANCE:
                    lag_from, lag_ms = t, 400
                r = math.sqrt((pos[0] - target[0]) ** 2 + (pos[1] - target[1]) ** 2 + 15.0**2)
                svc._on_message(frame(radio, mavlink2.MAVLink_distance_sensor_message(
                    round(t * 1000), 50, 60000, round(r * 100), 3, 7, 0, 255)), None)
                if svc.supervisor.stream != Stream.NONE:
                    svc.streamer._emit()  # the streamer's periodic re-send, on this clock
        svc.streamer.stop()
        return lag_from, sent, svc

    lag_from, sent, svc = asyncio.run(main())
    assert lag_from > 0, "never flew guidance before the lag"
    late = [t for t, sp in sent if t > lag_from + cfg.safety.max_data_age + 0.1]
    assert not late, f"{len(late)} setpoints after the ranges went unusable at {lag_from:.2f} s"
    assert svc.supervisor.state == State.FAILSAFE and "range data stale" in svc.supervisor.reason
    assert svc.ranges_rejected["no position at range time"] > 100


def test_an_autopilot_reboot_does_not_set_the_sitl_service_clock_back() -> None:
    """time_scale 8 (SITL): the service clock follows time_boot_ms. The autopilot reboots at 100 s
    (its clock starts again at 0.3 s): the service clock goes on from ~100 s, so a position stored
    before the reboot reads 0-1 s old and then stale, never as a fact from the future (a negative
    age, fresh). Before, the clock went back to 0.3 s and that position read 99.7 s *younger* than
    now for 100 s. Real pymavlink frames through the service's handler."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from rangeloc_mav.mavlink.codec import MavCodec

    cfg = from_mapping(AppConfig, {"logging": {"tlog_dir": None}, "link": {"url": "udpin:127.0.0.1:9"},
                                   "time_scale": 8.0})
    ap, dec = mavlink2.MAVLink(None, 1, 1), MavCodec(1, 191)

    def position(ms: int) -> Any:
        msg = mavlink2.MAVLink_local_position_ned_message(ms, 0.0, 0.0, -15.0, 0.0, 0.0, 0.0)
        return dec.decode(bytes(msg.pack(ap)))[0]

    async def main() -> list[float]:
        svc = Service(cfg, install_signals=False)
        clocks = []
        for ms in (99_000, 100_000, 300, 1_300, 2_300):
            svc._handle(position(ms))
            clocks.append(svc.now())
        return clocks

    clocks = asyncio.run(main())
    print("service clock at each frame:", [round(c, 2) for c in clocks])
    assert all(b >= a for a, b in itertools.pairwise(clocks)), clocks  # never back
    assert clocks[1] == pytest.approx(100.0, abs=0.5)
    assert clocks[2] == pytest.approx(clocks[1], abs=0.5)  # goes on from where it was
    assert clocks[4] - clocks[2] == pytest.approx(2.0, abs=0.5)  # then at the rebooted clock's rate


def test_a_stamp_far_ahead_does_not_move_the_sitl_service_clock() -> None:
    """Found by fuzzing (2026-12-25): with time_scale != 1 the service clock follows time_boot_ms, and
    one ATTITUDE stamped 2**32-1 ms set it 49 days on (link lost, a latched failsafe). A stamp more
    than CLOCK_LEAD_MAX_S ahead of the clock is left out of it; the next good stamps go on."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from rangeloc_mav.mavlink.codec import MavCodec

    cfg = from_mapping(AppConfig, {"logging": {"tlog_dir": None}, "link": {"url": "udpin:127.0.0.1:9"},
                                   "time_scale": 1.5})
    ap, dec = mavlink2.MAVLink(None, 1, 1), MavCodec(1, 191)

    def attitude(ms: int) -> Any:
        return dec.decode(bytes(mavlink2.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0, 0, 0).pack(ap)))[0]

    async def main() -> list[float]:
        svc = Service(cfg, install_signals=False)
        clocks = []
        for ms in (5_000, 5_100, (1 << 32) - 1, 5_200, 5_300):
            svc._handle(attitude(ms))
            clocks.append(svc.now())
        return clocks

    clocks = asyncio.run(main())
    assert all(c < 6.0 for c in clocks), clocks
    assert clocks[4] == pytest.approx(5.3, abs=0.2), clocks
