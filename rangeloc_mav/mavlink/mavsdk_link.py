"""The MAVSDK backend's link: our transport carries the bytes, MAVSDK 4.x (asyncio API) speaks the protocol.

MAVSDK is attached through its `raw://` connection: every datagram (or stream chunk) our transport
accepts from the locked peer is passed to `pass_received_raw_bytes`, and every frame MAVSDK wants to
send arrives by `subscribe_raw_bytes_to_be_sent` (on MAVSDK's thread, handed to the loop) and leaves
through the same transport. So:
  - one port, with the pymavlink link's URL forms (udpin with peer locking, udpout, tcp, serial);
  - the tlog holds the raw frames both ways, MAVSDK's own heartbeats and command retries included;
    nothing is re-encoded except the service's RL_* records (as with the pymavlink backend);
  - the service's events come from the same frames, decoded by our codec and classified by the
    same MessageFilter. MAVSDK's telemetry types carry no sender timestamp and no sender ids
    (measured with 4.1: `PositionVelocityNed` has no time, `DistanceSensor` has no time_boot_ms,
    component or sensor id and reported PX4's downward rangefinder), while the estimator needs
    the sender's clock and the range source's ids, and the safety rules time heartbeats.

What goes out goes through MAVSDK (`send` maps the service's messages):
  SET_POSITION_TARGET_LOCAL_NED  -> offboard.set_velocity_ned(VelocityNedYaw, yaw in degrees)
  DO_SET_MODE to OFFBOARD/GUIDED -> offboard.start() (PX4 OFFBOARD, ArduPilot GUIDED)
  ARM_DISARM / NAV_TAKEOFF       -> action.arm() / action.disarm() / action.takeoff()
  other COMMAND_LONG             -> mavlink_direct.send_command (MAVSDK's ACK wait and retries)
  STATUSTEXT and other messages  -> mavlink_direct.send_message
  HEARTBEAT                      -> dropped: MAVSDK sends the companion's heartbeat itself

MAVSDK re-sends the last setpoint at 20 Hz (wall clock) until offboard.stop(), which would keep a
vehicle flying after the supervisor said stop. Measured with 4.1 against the stub: after a pilot's
mode change it kept re-sending for as long as the service ran. offboard.stop() is no way out: it
always commands HOLD, which overrides a pilot who has just selected another mode. Since the bytes
pass through us, the link gates them instead: a SET_POSITION_TARGET_LOCAL_NED frame from MAVSDK
leaves only while `streaming()` (the supervisor's word) is true and the service's own streamer has
sent a setpoint within `setpoint_timeout_s` (a dead-man); others are dropped and counted
(`setpoints_gated`). Stopping is therefore silence, exactly as with the pymavlink backend: the
vehicle's own offboard-loss failsafe (PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT) takes over, no
mode command is sent, and `resume_after_failsafe` means the same for both backends. close()
destroys MAVSDK, which ends its stream for good.

MAVSDK's blocking calls (commands, messages, offboard.start) run on one worker thread of our own,
not through the plugins' async wrappers (which use the loop's default executor): cancelling an
awaited call does not stop its thread, and destroying MAVSDK under a call still inside it
crashed the process (SIGSEGV at SIGTERM, 1 MAVSDK flight in 200 of scripts/repeat_e2e.py: a
STATUSTEXT was still being sent). close() waits up to CLOSE_WAIT_S for the call in flight and,
if it is still running, leaves MAVSDK to the interpreter's exit (which joins the thread first).

Errors (OffboardError, ActionError, MavlinkDirectError, timeouts, no system yet) are logged and
counted in `stats.mavsdk_errors`, never raised into the service and never retried here: the
supervisor decides again from what the vehicle's heartbeats say.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import logging
import math
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from mavsdk.asyncio import Configuration, Mavsdk, MavsdkError
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.plugins.mavlink_direct import MavlinkMessage
from mavsdk.plugins.offboard import VelocityNedYaw
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.mavlink import messages as mm
from rangeloc_mav.mavlink.codec import MavCodec
from rangeloc_mav.mavlink.link import LinkStats, MavlinkLink, OnMessage
from rangeloc_mav.mavlink.tlog import TlogWriter
from rangeloc_mav.mavlink.transport import LinkUrl

log = logging.getLogger("rangeloc_mav.mavsdk")

COMMAND_TIMEOUT_S = 5.0  # wall clock; MAVSDK gives up on an unanswered command after about 2 s itself
COMMAND_QUEUE = 32  # commands waiting for the worker; more are dropped and counted
CLOSE_WAIT_S = 3.0  # wall clock close() waits for a MAVSDK call in flight (an unanswered command's retries)
# A mode, arm or takeoff command that waited longer than this behind another (an unanswered one
# holds the worker up to COMMAND_TIMEOUT_S) is dropped and counted, not run: the supervisor decided
# it then, and re-sends it every COMMAND_RETRY_S (2 s) while it still wants it. Run late, it could
# follow the pilot's takeover (found by the review of 2026-12-25). Wall clock.
ENGAGE_MAX_AGE_S = 1.0
ENGAGE_LABELS = frozenset({"offboard.start", "action.arm", "action.takeoff"})


@dataclass
class MavsdkLinkStats(LinkStats):
    mavsdk_errors: Counter[str] = field(default_factory=Counter)  # "origin: RESULT" -> count
    mavsdk_commands: Counter[str] = field(default_factory=Counter)  # what went out through MAVSDK
    mavsdk_frames_out: int = 0  # frames MAVSDK handed us to send
    setpoints_gated: int = 0  # MAVSDK's re-sent setpoints dropped because the stream is stopped
    connected: bool = False  # MAVSDK's view of the autopilot connection

    def as_dict(self) -> dict[str, Any]:
        d = super().as_dict()
        d["mavsdk_errors"] = dict(self.mavsdk_errors)
        d["mavsdk_commands"] = dict(self.mavsdk_commands)
        return d


class MavsdkLink(MavlinkLink):
    """A MavlinkLink whose outgoing side is MAVSDK. Same constructor, plus:

    streaming: the supervisor's word, True while setpoints may flow (None: only the quiet timer).
    setpoint_timeout_s: wall seconds without a setpoint from the service after which MAVSDK's own
    re-sending is stopped (a dead-man: the service's streamer is the only source of setpoints).
    """

    def __init__(
        self,
        url: str | LinkUrl,
        codec: MavCodec,
        on_message: OnMessage,
        tlog: TlogWriter | None = None,
        link_number: int = 0,
        expect_system: int | None = 1,
        name: str = "autopilot",
        *,
        streaming: Callable[[], bool] | None = None,
        setpoint_timeout_s: float = 0.5,
        **link_options: Any,
    ) -> None:
        # link_options: MavlinkLink's own (relock_after_s, inbox bounds), passed through unchanged
        super().__init__(url, codec, self._tap, tlog, link_number, expect_system, name, **link_options)
        self._service_on_message = on_message
        self._stats: MavsdkLinkStats = MavsdkLinkStats(bad=codec.stats.bad, first_bad=codec.stats.first_bad)
        self.streaming = streaming
        self.setpoint_timeout_s = setpoint_timeout_s
        self._sdk: Mavsdk | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False
        self._offboard: OffboardAsync | None = None
        self._action: ActionAsync | None = None
        self._direct: MavlinkDirectAsync | None = None
        # (label, call, when queued: time.monotonic())
        self._commands: asyncio.Queue[tuple[str, Callable[[], Awaitable[Any]], float]] = asyncio.Queue(
            COMMAND_QUEUE)
        self._tasks: list[asyncio.Task[None]] = []
        self._found = asyncio.Event()  # MAVSDK has found the autopilot, the plugins exist
        # MAVSDK's blocking calls, one at a time, on a thread close() can wait for (module doc)
        self._calls = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="mavsdk-call")
        self._in_flight: set[concurrent.futures.Future[Any]] = set()  # submitted, not yet done
        # what the vehicle's heartbeats say (decoded here too: the stop rule needs it)
        self._flavour: str | None = None
        self._mode_ours = False
        self._yaw_deg = 0.0
        self._mavsdk_streaming = False  # MAVSDK has a setpoint and may be re-sending it
        self._last_setpoint = 0.0  # monotonic

    @property
    def stats(self) -> MavsdkLinkStats:
        return self._stats

    @property
    def ready(self) -> bool:
        """MAVSDK has found the autopilot: commands and setpoints can go out."""
        return self._offboard is not None

    # --- lifecycle ----------------------------------------------------------------------------

    async def open(self) -> None:
        await super().open()  # the transport: bind errors raise LinkError as for pymavlink
        self._loop = asyncio.get_running_loop()
        # Our ids (the vehicle's system id, component 191); MAVSDK sends the companion heartbeat.
        cfg = Configuration.create_manual(self.codec.system_id, self.codec.component_id, True)
        self._sdk = Mavsdk(cfg)
        await self._sdk.add_any_connection("raw://")
        self._sdk._mavsdk.subscribe_raw_bytes_to_be_sent(self._from_mavsdk)  # sync API: no wrapper in 4.1
        self._tasks = [asyncio.create_task(self._discover()), asyncio.create_task(self._command_worker())]
        log.info("MAVSDK %s attached to the %s link (raw bytes)", await self._sdk.version(), self.name)

    def close(self) -> None:
        self._closed = True
        for task in self._tasks:
            task.cancel()
        self._calls.shutdown(wait=False, cancel_futures=True)  # the queued ones never start
        # the running one (a call that timed out may still be in MAVSDK, the next behind it)
        running = [c for c in list(self._in_flight) if not c.done()]
        if running:
            concurrent.futures.wait(running, timeout=CLOSE_WAIT_S)
        if self._sdk is not None:
            if not all(c.done() for c in running):
                # destroying MAVSDK under it would crash the process; our gate (_closed) already
                # keeps every frame MAVSDK hands us from leaving
                log.warning("a MAVSDK call is still running after %.0f s: MAVSDK is left to the exit",
                            CLOSE_WAIT_S)
            else:
                # Destroying MAVSDK ends its setpoint re-sending; no mode command on the way out.
                with contextlib.suppress(Exception):
                    self._sdk.destroy()
            self._sdk = None
        super().close()

    async def _blocking(self, fn: Callable[[], Any]) -> Any:
        """Run one of MAVSDK's blocking plugin calls on our call thread (module doc)."""
        call = self._calls.submit(fn)
        self._in_flight.add(call)
        call.add_done_callback(self._in_flight.discard)
        return await asyncio.wrap_future(call)

    async def _discover(self) -> None:
        assert self._sdk is not None
        while not self._closed:
            system = await self._sdk.first_autopilot(timeout_s=5.0)
            if system is None:
                continue
            self._offboard, self._action = OffboardAsync(system), ActionAsync(system)
            self._direct = MavlinkDirectAsync(system)
            self._found.set()
            self._stats.connected = await system.is_connected()
            log.info("MAVSDK found autopilot system %d", await system.get_system_id())
            async for connected in system.is_connected_state():
                self._stats.connected = connected
                if connected:
                    log.info("MAVSDK: autopilot connected")
                else:  # the supervisor notices the missing heartbeats and stops commanding
                    self._stats.mavsdk_errors["connection lost"] += 1
                    log.warning("MAVSDK: autopilot connection lost")
            return

    # --- bytes in and out ---------------------------------------------------------------------

    def _on_data(self, data: bytes, addr: Any) -> None:
        st = self._stats
        dropped = st.stray + st.before_lock
        super()._on_data(data, addr)
        if self._sdk is not None and st.stray + st.before_lock == dropped:  # only the locked peer's
            try:
                self._sdk._mavsdk.pass_received_raw_bytes(data)
            except Exception:
                st.callback_errors += 1

    def _from_mavsdk(self, frame: bytes) -> None:
        """MAVSDK's thread (or ours, from a sync call): the frame leaves from the loop."""
        loop = self._loop
        if self._closed or loop is None:
            return
        with contextlib.suppress(RuntimeError):  # loop already closed at exit
            loop.call_soon_threadsafe(self._send_mavsdk_frame, frame)

    def _send_mavsdk_frame(self, frame: bytes) -> None:
        if self._closed:
            return
        self._stats.mavsdk_frames_out += 1
        if _msg_id(frame) == mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED and not self._may_stream():
            self._stats.setpoints_gated += 1  # MAVSDK re-sending after the supervisor said stop
            return
        self.send_frame(frame)  # counted, tlogged as LINK_SENT, raw

    def _may_stream(self) -> bool:
        """The stop rule, judged on each setpoint frame MAVSDK hands us (it re-sends at 20 Hz): no timer."""
        if not self._mavsdk_streaming:
            return False
        if self.streaming is not None and not self.streaming():
            self._stop_stream("the supervisor stopped the stream")
        elif time.monotonic() - self._last_setpoint > self.setpoint_timeout_s:
            self._stop_stream("no setpoint from the service")
        return self._mavsdk_streaming

    def _tap(self, msg: Any, link: MavlinkLink) -> None:
        """Keep what the stop rule and the hold setpoint need, then hand the message to the service."""
        self._note(msg)
        self._service_on_message(msg, link)

    def _note(self, msg: Any) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT" and self.expect_system is not None:
            st = mm.vehicle_status_from_heartbeat(msg, self.expect_system)
            if st is not None:
                self._flavour, self._mode_ours = st.flavour, mm.is_offboard_mode(st)
        elif t == "ATTITUDE" and msg.get_srcComponent() == 1 and math.isfinite(msg.yaw):
            self._yaw_deg = math.degrees(msg.yaw)

    # --- out: the service's messages, through MAVSDK ------------------------------------------

    def send(self, msg: Any) -> bool:
        """Carry a service message the MAVSDK way. False when it could not be handed over."""
        t = msg.get_type()
        if t == "HEARTBEAT":
            return True  # MAVSDK's own heartbeat (always_send_heartbeats) stands for ours
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            if not self.ready:
                self._stats.send_dropped += 1
                self._stats.mavsdk_errors["setpoint before MAVSDK found the autopilot"] += 1
                return False
            return self._setpoint(msg)
        if t == "COMMAND_LONG":
            return self._command(msg)
        return self._queue(f"send_message {t}", lambda: self._direct_send(msg))

    def _setpoint(self, msg: Any) -> bool:
        if msg.type_mask != mm.VELOCITY_YAW_TYPE_MASK or msg.coordinate_frame != mavlink2.MAV_FRAME_LOCAL_NED:
            self._stats.mavsdk_errors["setpoint not velocity+yaw LOCAL_NED"] += 1
            return False
        assert self._offboard is not None
        # MAVSDK takes yaw in degrees and puts radians on the wire (docs/mavsdk.md, measured).
        sp = VelocityNedYaw(float(msg.vx), float(msg.vy), float(msg.vz), math.degrees(msg.yaw))
        try:
            # The plugin's sync call: it only stores and sends the setpoint (no ACK), so it runs in
            # the loop without an executor hop and the streamer gets a real result.
            self._offboard._plugin.set_velocity_ned(sp)
        except MavsdkError as exc:
            self._error("set_velocity_ned", exc)
            return False
        self._mavsdk_streaming = True
        self._last_setpoint = time.monotonic()
        self._stats.mavsdk_commands["set_velocity_ned"] += 1
        return True

    def _command(self, msg: Any) -> bool:
        """Queued (commands sent before MAVSDK has found the autopilot wait for it in the worker;
        a mode, arm or takeoff command that waited over ENGAGE_MAX_AGE_S is dropped there)."""
        cmd = int(msg.command)
        if cmd == mavlink2.MAV_CMD_DO_SET_MODE and self._is_engage(msg):
            return self._queue("offboard.start", self._start_offboard)
        if cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and msg.param2 == 0:
            arm = msg.param1 > 0.5
            return self._queue("action.arm" if arm else "action.disarm", lambda: self._arm(arm))
        if cmd == mavlink2.MAV_CMD_NAV_TAKEOFF:
            return self._queue("action.takeoff", lambda: self._takeoff(float(msg.param7)))
        return self._queue(f"send_command {cmd}", lambda: self._direct_command(msg))

    def _is_engage(self, msg: Any) -> bool:
        if self._flavour == "ardupilot":
            return int(msg.param2) == mm.ARDUCOPTER_GUIDED
        return int(msg.param2) == mm.PX4_MAIN_OFFBOARD

    async def _start_offboard(self) -> None:
        assert self._offboard is not None
        plugin = self._offboard._plugin
        if not self._mavsdk_streaming:  # MAVSDK refuses start() without a setpoint: a hold one
            hold = VelocityNedYaw(0.0, 0.0, 0.0, self._yaw_deg)
            await self._blocking(lambda: plugin.set_velocity_ned(hold))
            self._mavsdk_streaming, self._last_setpoint = True, time.monotonic()
        await self._blocking(plugin.start)

    async def _arm(self, arm: bool) -> None:
        assert self._action is not None
        plugin = self._action._plugin
        await self._blocking(plugin.arm if arm else plugin.disarm)

    async def _takeoff(self, param7: float) -> None:
        assert self._action is not None
        plugin = self._action._plugin
        if self._flavour == "ardupilot" and math.isfinite(param7) and param7 > 0:
            # ArduPilot: above home, as our encoder
            await self._blocking(lambda: plugin.set_takeoff_altitude(param7))
        await self._blocking(plugin.takeoff)

    async def _direct_command(self, msg: Any) -> None:
        assert self._direct is not None
        plugin, command = self._direct._plugin, self._direct_message(msg)
        ack = await self._blocking(lambda: plugin.send_command(command))
        result = json.loads(ack.fields_json or "{}").get("result")
        if result not in (None, mavlink2.MAV_RESULT_ACCEPTED):
            self._stats.mavsdk_errors[f"command {int(msg.command)}: result {result}"] += 1
            log.info("MAVSDK: command %d answered with result %s", int(msg.command), result)

    async def _direct_send(self, msg: Any) -> None:
        assert self._direct is not None
        plugin, message = self._direct._plugin, self._direct_message(msg)
        await self._blocking(lambda: plugin.send_message(message))

    def _direct_message(self, msg: Any) -> MavlinkMessage:
        fields = {}
        for name in msg.get_fieldnames():
            v = getattr(msg, name)
            if isinstance(v, bytes):
                v = v.decode("ascii", errors="replace").rstrip("\x00")
            elif isinstance(v, float) and not math.isfinite(v):
                v = None if math.isnan(v) else v
            fields[name] = v
        return MavlinkMessage(msg.get_type(), self.codec.system_id, self.codec.component_id,
                              int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0)),
                              json.dumps(fields, allow_nan=False))

    def _queue(self, label: str, call: Callable[[], Awaitable[Any]]) -> bool:
        try:
            self._commands.put_nowait((label, call, time.monotonic()))
        except asyncio.QueueFull:
            self._stats.mavsdk_errors[f"{label}: queue full"] += 1
            return False
        self._stats.mavsdk_commands[label] += 1
        self._stats.sent += 1
        return True

    async def _command_worker(self) -> None:
        """One command at a time: MAVSDK answers BUSY to overlapping ones; each gets one try."""
        await self._found.wait()
        while True:
            label, call, queued_at = await self._commands.get()
            if label in ENGAGE_LABELS and time.monotonic() - queued_at > ENGAGE_MAX_AGE_S:
                self._stats.mavsdk_errors[f"{label}: stale, dropped"] += 1
                log.info("MAVSDK %s dropped: queued %.1f s ago", label, time.monotonic() - queued_at)
                continue
            try:
                await asyncio.wait_for(call(), COMMAND_TIMEOUT_S)
                log.info("MAVSDK %s done", label)
            except asyncio.CancelledError:
                raise
            except TimeoutError:
                self._stats.mavsdk_errors[f"{label}: no answer"] += 1
                log.warning("MAVSDK %s: no answer within %.0f s", label, COMMAND_TIMEOUT_S)
            except Exception as exc:  # OffboardError, ActionError, MavlinkDirectError, ValueError
                self._error(label, exc)

    def _error(self, label: str, exc: BaseException) -> None:
        result = getattr(getattr(exc, "result", None), "name", type(exc).__name__)
        key = f"{label}: {result}"
        self._stats.mavsdk_errors[key] += 1
        n = self._stats.mavsdk_errors[key]
        if n == 1 or n % 100 == 0:
            log.warning("MAVSDK %s failed: %s (%d so far)", label, exc, n)

    # --- the stop rule ------------------------------------------------------------------------

    def _stop_stream(self, why: str) -> None:
        """From now on MAVSDK's re-sent setpoints are dropped; no mode command (see the module doc)."""
        self._mavsdk_streaming = False
        log.info("setpoint stream ends (%s; vehicle %sin OFFBOARD/GUIDED): MAVSDK's re-sends are dropped",
                 why, "" if self._mode_ours else "not ")


def _msg_id(frame: bytes) -> int:
    """The message id of one MAVLink 1 or 2 frame (-1 when it is neither)."""
    if len(frame) >= 10 and frame[0] == 0xFD:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if len(frame) >= 6 and frame[0] == 0xFE:
        return frame[5]
    return -1
