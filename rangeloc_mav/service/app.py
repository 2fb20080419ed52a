"""The guidance service: asyncio shell around the pure supervisor, localiser and streamer.

Data flow (README, "What is in it"): datagram -> MavlinkLink (codec, tlog) -> MessageFilter ->
  LOCAL_POSITION_NED -> PoseHistory, supervisor, streamer altitude
  HEARTBEAT (the autopilot's only) -> supervisor (mode, armed, link health)
  DISTANCE_SENSOR (the configured source) -> Localiser.step(range, pose at the range's time)
      -> standoff limit -> streamer command; estimate and decision records -> tlog
The supervisor's stream decision drives the streamer; its actions become log lines,
STATUSTEXT, and (auto_engage only) mode/arm/takeoff commands.

Time: the estimator sees the sender's clock only. Link supervision, data age and the setpoint
rate use the service clock: monotonic seconds times `time_scale` (1 on a real vehicle; the SITL
stub's speed-up K in simulation, so that every timer runs at the vehicle's rate).

Nothing a peer sends can crash the service: every handler is guarded, counted and logged.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import signal
import time
from collections import Counter
from typing import Any, Protocol, get_args

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.config import AppConfig
from rangeloc_mav.estimation.measurements import RangeMeasurement
from rangeloc_mav.guidance.information import FisherAccumulator
from rangeloc_mav.guidance.law import Family, wrap_angle
from rangeloc_mav.link_url import with_baud
from rangeloc_mav.localiser import Command, Localiser, OwnState
from rangeloc_mav.mavlink import messages as mm
from rangeloc_mav.mavlink.codec import LinkSigning, MavCodec
from rangeloc_mav.mavlink.link import LinkStats, MavlinkLink
from rangeloc_mav.mavlink.tlog import LINK_AUTOPILOT, LINK_RANGE, LINK_SERVICE, TlogWriter
from rangeloc_mav.mavlink.transport import LinkError
from rangeloc_mav.pose_history import PoseHistory
from rangeloc_mav.service.flight_record import open_record
from rangeloc_mav.service.streamer import AltitudeHold, Setpoint, SetpointStreamer
from rangeloc_mav.service.supervisor import (
    STATE_CODES,
    TRACKING_EXIT_FACTOR,
    Action,
    ArmCommand,
    EngageCommand,
    State,
    StateChange,
    Stream,
    Supervisor,
    TakeoffCommand,
)
from rangeloc_mav.service.systemd import HealthPolicy, SystemdNotifier, WatchdogGate, run_watchdog

log = logging.getLogger("rangeloc_mav.service")


class RateLimitedLog:
    """At most `burst` lines per `window_s` of vehicle time from what the vehicle says (STATUSTEXT,
    COMMAND_ACK): a vehicle, or a sender that is not one, cannot flood the journal. What is left out
    is counted, and said with the next line let through. Every message is in the tlog anyway."""

    def __init__(self, logger: logging.Logger, burst: int = 20, window_s: float = 1.0) -> None:
        self.logger, self.burst, self.window_s = logger, burst, window_s
        self._window_start = -math.inf
        self._in_window = 0
        self.suppressed = 0  # in all
        self._unsaid = 0  # since the last line let through

    def info(self, now: float, fmt: str, *args: object) -> None:
        if now - self._window_start >= self.window_s or now < self._window_start:
            self._window_start, self._in_window = now, 0
        if self._in_window >= self.burst:
            self.suppressed += 1
            self._unsaid += 1
            return
        self._in_window += 1
        if self._unsaid:
            fmt, args = fmt + " (%d vehicle lines left out before this one)", (*args, self._unsaid)
            self._unsaid = 0
        self.logger.info(fmt, *args)

# What the service asks for on its own link (Hz of vehicle time). ArduPilot sends nothing unasked;
# PX4's defaults are overridden for this link only. HEARTBEAT faster than 1 Hz lets a mode change
# be seen within 0.5 s where the autopilot honours it.
MESSAGE_RATES: dict[int, float] = {
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20.0,
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 4.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR: 10.0,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
}
HEARTBEAT_PERIOD_S = 1.0  # our own HEARTBEAT (vehicle clock)
REQUEST_RETRY_S = 5.0  # re-request rates while no position arrives
CLOCK_LEAD_MAX_S = 10.0  # s of vehicle time a SITL stamp may lead the service clock (_clock_jumps_ahead)
TICK_PERIOD_S = 0.05  # supervisor timeouts are checked this often (vehicle clock)
STATS_PERIOD_S = 30.0  # a counters log line this often (vehicle clock)
FAMILY_CODES = {family: code for code, family in enumerate(get_args(Family))}  # RL_CMD `family`
# Range rejections that are not about our sensor (another stream on the same component).
_NOT_OUR_RANGE = frozenset({"other sensor", "wrong system", "wrong component"})


class VehicleLink(Protocol):
    """What the service needs from its autopilot link; MavlinkLink (pymavlink) and MavsdkLink (MAVSDK).

    Events come in as decoded pymavlink messages through the on_message callback given at
    construction (the same MessageFilter classifies them for both backends); `send` takes the
    service's pymavlink messages (setpoints, mode/arm/takeoff commands, rate requests, STATUSTEXT,
    HEARTBEAT) and carries them its own way; `codec` encodes the service's tlog records.
    """

    name: str
    codec: MavCodec

    @property
    def stats(self) -> LinkStats: ...

    async def open(self) -> None: ...

    def close(self) -> None: ...

    def send(self, msg: Any) -> bool: ...


class Service:
    """One run of the service. `await run()`; `request_stop()` ends it (signals call it)."""

    def __init__(
        self, config: AppConfig, *, notifier: SystemdNotifier | None = None, install_signals: bool = True
    ) -> None:
        self.config = config
        self.notifier = notifier or SystemdNotifier()
        self.install_signals = install_signals
        self._t0 = time.monotonic()
        g = config.guidance
        self.localiser = Localiser(config.estimator, g.core(), min_standoff=config.safety.min_standoff)
        self.poses = PoseHistory()
        # either policy: a restarted run neither auto-engages an earlier run's flight again nor, on
        # PX4, offers the hold stream that would take it back out of PX4's offboard-loss failsafe
        self.flight_record = open_record(config.logging.tlog_dir)
        self.supervisor = Supervisor(config.engagement, config.safety, altitude=g.altitude,
                                     engaged_before=self.flight_record.recorded)
        self.filter = mm.MessageFilter(
            autopilot_system=config.autopilot.system_id,
            autopilot_component=config.autopilot.component_id,
            range_source=mm.RangeSource(config.range_system_id, config.range_source.component_id,
                                        config.range_source.sensor_id),
            own_system=config.own_system_id,
            own_component=config.identity.component_id,
            use_covariance=config.range_source.use_covariance,
        )
        self.streamer = SetpointStreamer(
            self._send_setpoint, g.setpoint_rate,
            AltitudeHold(g.altitude, g.altitude_gain, g.max_vertical_speed), time_scale=config.time_scale,
            clock=self.now, may_send=self.supervisor.may_stream, on_refused=self._on_send_refused,
        )
        self.gate = WatchdogGate(HealthPolicy(link_stale_s=max(15.0, 3 * config.safety.link_timeout)))
        self.tlog: TlogWriter | None = None
        self.link: VehicleLink | None = None
        self.range_link: MavlinkLink | None = None
        self.flavour: str | None = None if config.autopilot.flavour == "auto" else config.autopilot.flavour
        self._vehicle_log = RateLimitedLog(log)  # STATUSTEXT and COMMAND_ACK lines
        self.yaw: float | None = None
        self.ranges_accepted = 0
        self.ranges_rejected: Counter[str] = Counter()
        self.handler_errors = 0
        self.commands_sent: Counter[str] = Counter()
        self.max_abs_turn_rate = 0.0
        # det FIM of the accepted ranges (Eq. 4, LOS from the estimate to the observer at each
        # range), for the RL_CMD records: three floats per range, outside the law's hot path.
        self.fim = FisherAccumulator()
        self._ready_sent = False  # READY=1 goes out with the first autopilot heartbeat
        self._last_cmd: tuple[float, float] | None = None  # (time_s, heading) of the last command
        self._last_position_rx: float | None = None
        self._rates_requested_at: float | None = None
        self._stop = asyncio.Event()
        self._stop_reason = "stopped"
        self._tasks: list[asyncio.Task[None]] = []
        # (service s, monotonic) at the last time_boot_ms
        self._vehicle_time: tuple[float, float] | None = None
        self._boot_s: float | None = None  # the last time_boot_ms / 1000 heard
        self._boot_offset = 0.0  # service s - boot s: grows at each reboot, so the clock never goes back
        self._pending: list[Action] = []  # supervisor actions not carried out yet (_apply)
        self._applying = False
        # Position resets by cause (PositionEvent.reset: "origin moved" = an accepted position jump,
        # the autopilot's EKF moved its local origin; "time went backwards" = a reboot).
        self.position_resets: Counter[str] = Counter()
        # Estimator re-initialisations by reason: the tracker's own (time going backwards, runs of
        # rejections, health) and the service's restart on an origin shift. The tracker's counter
        # starts again at 0 on that restart, so the service keeps the totals.
        self.reinit_reasons: Counter[str] = Counter()
        self._reinits_seen = 0  # the tracker's reinitialisations already in reinit_reasons
        self._reinits_before = 0  # reinitialisations of trackers before the last origin restart
        self._switches_before = 0  # target model switches of trackers before it
        self._estimator_restarted = False  # an origin restart the supervisor has not heard of yet
        self._last_reinit_reason: str | None = None

    # --- clock --------------------------------------------------------------------------------

    def now(self) -> float:
        """The service clock, s. On a vehicle (time_scale 1): monotonic time since start. In SITL
        (time_scale K != 1): the autopilot's last time_boot_ms plus K x the wall time since it, so
        the clock follows a stub that falls behind its nominal speed-up under load (data would
        otherwise look stale) and still advances when the link is silent (link loss is noticed).
        An autopilot reboot (time_boot_ms back by more than mm.OUT_OF_ORDER_S) does not set it back:
        it goes on from where it was."""
        wall = time.monotonic()
        scale = self.config.time_scale
        if scale == 1.0 or self._vehicle_time is None:
            return (wall - self._t0) * scale
        vt, at = self._vehicle_time
        return vt + (wall - at) * scale

    def _wall(self, vehicle_s: float) -> float:
        return vehicle_s / self.config.time_scale

    # --- lifecycle ----------------------------------------------------------------------------

    async def run(self) -> int:
        """Open the links, serve until request_stop(), shut down cleanly. Returns the exit code."""
        cfg = self.config
        loop = asyncio.get_running_loop()
        if self.install_signals:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, self.request_stop, sig.name)
            loop.add_signal_handler(signal.SIGHUP, self.rotate_tlog)
        if cfg.logging.tlog_dir is not None:
            lg = cfg.logging
            self.tlog = TlogWriter(lg.tlog_dir, lg.tlog_max_file_bytes, lg.tlog_max_total_bytes,
                                   lg.tlog_min_free_bytes)
            log.info("tlog %s", self.tlog.path)
        signing = cfg.signing.key_file
        own = (cfg.own_system_id, cfg.identity.component_id)
        link_cls, extra = self._link_backend()
        self.link = link_cls(
            with_baud(cfg.link.url, cfg.link.baud),
            MavCodec(*own, LinkSigning(signing, link_id=0) if signing else None),
            self._on_message, self.tlog, LINK_AUTOPILOT, expect_system=cfg.autopilot.system_id, **extra,
        )
        if cfg.range_link.url is not None:
            self.range_link = MavlinkLink(
                with_baud(cfg.range_link.url, cfg.range_link.baud),
                MavCodec(*own, LinkSigning(signing, link_id=1) if signing else None),
                self._on_message, self.tlog, LINK_RANGE, expect_system=None, name="range",
                # the radio's own ranges lock it (not a stray heartbeat), and a radio that restarts
                # on another port takes it back once the old one has been silent for link_timeout
                lock_on=self.filter.range_source.sent,
                relock_after_s=cfg.safety.link_timeout / cfg.time_scale,
            )
        try:
            await self.link.open()
            if self.range_link is not None:
                await self.range_link.open()
            # READY=1 waits for the autopilot's first heartbeat (_on_status): until then the
            # watchdog task extends the start timeout (docs/service.md).
            log.info("ready: %s, own ids %d/%d, waiting for autopilot system %d (%s)", cfg.link.url,
                     *own, cfg.autopilot.system_id, cfg.autopilot.flavour)
            self._record_state(self.supervisor.state)
            self._tasks = [
                asyncio.create_task(self._periodic(HEARTBEAT_PERIOD_S, self._send_heartbeat)),
                asyncio.create_task(self._periodic(TICK_PERIOD_S, self._tick)),
                asyncio.create_task(self._periodic(STATS_PERIOD_S, self._log_stats)),
                asyncio.create_task(run_watchdog(self.notifier, self.gate, status=self._status_line)),
            ]
            await self._stop.wait()
        finally:
            await self._shutdown()
        return 0

    def _link_backend(self) -> tuple[Any, dict[str, Any]]:
        """The autopilot link class for config.backend and its extra arguments."""
        # A rebooted autopilot may come back from another UDP port (the stub, ArduPilot SITL,
        # mavlink-router): once the locked peer has been silent for link_timeout (the link is lost
        # by then anyway), a new autopilot heartbeat may take the link; a stray sender never can
        # while the autopilot talks. A property of the link, so both backends get it.
        relock = {"relock_after_s": self.config.safety.link_timeout / self.config.time_scale}
        if self.config.backend != "mavsdk":
            return MavlinkLink, relock
        try:  # lazy: only this backend needs the mavsdk package
            from rangeloc_mav.mavlink.mavsdk_link import MavsdkLink
        except ImportError as exc:
            raise LinkError(f"backend mavsdk needs the mavsdk package (pip install mavsdk): {exc}") from None
        # MAVSDK re-sends the last setpoint by itself: it must know when the supervisor says stop,
        # and a silent streamer (10 periods, at least 1 s) stops it too.
        return MavsdkLink, {"streaming": lambda: self.streamer.stream != Stream.NONE,
                            "setpoint_timeout_s": max(10 * self.streamer.period, 1.0), **relock}

    def request_stop(self, reason: str = "stop requested") -> None:
        """Stop commanding now (never disarm: the vehicle keeps its own hold/failsafe), then exit."""
        if self._stop.is_set():
            return
        self._stop_reason = reason
        log.info("%s: stopping", reason)
        self._apply(self.supervisor.shutdown(self.now(), reason))
        self.notifier.stopping(f"stopping ({reason})")
        self._stop.set()

    def rotate_tlog(self) -> None:
        if self.tlog is not None:
            self.tlog.rotate()
            log.info("tlog rotated: %s", self.tlog.path)

    async def _shutdown(self) -> None:
        if not self._stop.is_set():  # an exception got us here
            self._apply(self.supervisor.shutdown(self.now(), "error"))
        self.streamer.stop()
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        log.info("summary: %s", self.summary())
        for link in (self.link, self.range_link):
            if link is not None:
                link.close()
        if self.tlog is not None:
            self.tlog.close()
        self.notifier.close()

    async def _periodic(self, period_vehicle_s: float, fn: Any) -> None:
        period = self._wall(period_vehicle_s)
        loop = asyncio.get_running_loop()
        due = loop.time()
        while True:
            try:
                fn()
            except Exception:
                self.handler_errors += 1
                log.exception("periodic %s failed", getattr(fn, "__name__", fn))
            due += period
            now = loop.time()
            if due < now:
                due = now + period
            await asyncio.sleep(due - now)

    # --- counters -----------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        """Counters for logs, the demo and tests."""
        links = {lk.name: lk.stats.as_dict() for lk in (self.link, self.range_link) if lk is not None}
        tracker = self.localiser.tracker
        return {
            "state": str(self.supervisor.state),
            "reason": self.supervisor.reason,
            "ranges_accepted": self.ranges_accepted,
            "ranges_rejected": sum(self.ranges_rejected.values()),
            "ranges_rejected_by_reason": dict(self.ranges_rejected),
            "setpoints_sent": self.streamer.sent,
            "setpoints_nonfinite": self.streamer.nonfinite,
            "setpoint_send_failed": self.streamer.send_failed,
            "setpoints_refused": self.streamer.refused,
            "max_abs_turn_rate_rad_s": self.max_abs_turn_rate,
            "commands_sent": dict(self.commands_sent),
            "messages_rejected": dict(self.filter.rejections),
            "handler_errors": self.handler_errors,
            "vehicle_lines_suppressed": self._vehicle_log.suppressed,
            "dropped_frames": sum(s["send_dropped"] + sum(s["bad"].values()) for s in links.values()),
            "links": links,
            "tlog": str(self.tlog.path) if self.tlog is not None and self.tlog.path else None,
            "tlog_dropped": self.tlog.dropped if self.tlog is not None else 0,
            "state_changes": self.supervisor.change_count,
            "estimator": {"reinitialisations": self._reinits_before + tracker.reinitialisations,
                          "last_reinit_reason": self._last_reinit_reason,
                          "reinit_reasons": dict(self.reinit_reasons),
                          # the range noise the estimator has learned (estimation/noise.py): a
                          # scale on each range's nominal sigma (sigma_r or the message's)
                          "range_noise_scale": tracker.noise_scale,
                          "range_sigma_m": tracker.range_sigma_m,
                          # the target model the estimate is made with (estimation/model_set.py)
                          "target_q": tracker.q,
                          "target_model_switches": self._switches_before + tracker.switches},
            "position_resets": dict(self.position_resets),
        }

    def _log_stats(self) -> None:
        s = self.summary()
        log.info("%s (%s); ranges %d accepted, %d rejected %s; %d setpoints; dropped frames %d",
                 s["state"], s["reason"], s["ranges_accepted"], s["ranges_rejected"],
                 s["ranges_rejected_by_reason"], s["setpoints_sent"], s["dropped_frames"])

    # --- receive ------------------------------------------------------------------------------

    def _on_message(self, msg: Any, link: MavlinkLink) -> None:
        try:
            self._handle(msg, link)
        except Exception:  # input we did not write must never take the service down
            self.handler_errors += 1
            if self.handler_errors == 1 or self.handler_errors % 1000 == 0:
                log.exception("handler failed on %s (%d so far)", msg.get_type(), self.handler_errors)

    def _clock_jumps_ahead(self, boot_s: float) -> bool:
        """SITL: a time_boot_ms further ahead of the service clock than CLOCK_LEAD_MAX_S is not the
        stub's clock (it runs at most at its nominal speed-up) but a bad stamp: one such message
        set the clock 49 days on and latched a link-loss failsafe (found by fuzzing)."""
        return self._vehicle_time is not None and boot_s + self._boot_offset - self.now() > CLOCK_LEAD_MAX_S

    def _handle(self, msg: Any, link: MavlinkLink | None = None) -> None:
        if self.config.time_scale != 1.0 and msg.get_srcSystem() == self.config.autopilot.system_id \
                and msg.get_srcComponent() == self.config.autopilot.component_id:
            ms = getattr(msg, "time_boot_ms", None)
            if isinstance(ms, int) and not self._clock_jumps_ahead(ms / 1000.0):
                boot_s = ms / 1000.0
                if self._boot_s is not None and boot_s < self._boot_s - mm.OUT_OF_ORDER_S:
                    # the autopilot rebooted: its clock starts again near 0, the service clock goes on
                    # from now, so that what was stored before reads old (stale), not in the future
                    self._boot_offset = self.now() - boot_s
                self._boot_s = boot_s
                self._vehicle_time = (boot_s + self._boot_offset, time.monotonic())
        ev = self.filter.classify(msg)
        now = self.now()
        if isinstance(ev, mm.RangeEvent):
            self._on_range(ev.measurement, now)
        elif isinstance(ev, mm.PositionEvent):
            s = ev.sample
            if ev.reset:
                self._on_position_reset(s)
            self.poses.add(s, reset=ev.reset)  # never interpolate across a reset (another frame)
            self._last_position_rx = now
            self.streamer.update_own(down=s.down)
            self._apply(self.supervisor.position(now, s.north, s.east, -s.down))
        elif isinstance(ev, mm.StatusEvent):
            # the autopilot's heartbeat counts only on its own link, the one setpoints leave on: a
            # range_link that also carries the autopilot must not keep a silent link "up"
            if link is None or link is not self.range_link:
                self._on_status(ev.status, now)
        elif isinstance(ev, mm.CommandAckEvent):
            self._vehicle_log.info(now, "COMMAND_ACK %d result %d", ev.command, ev.result)
        elif isinstance(ev, mm.StatusTextEvent):
            self._vehicle_log.info(now, "vehicle: %s", ev.text)
        elif isinstance(ev, mm.Ignored):
            if ev.msg_type == "ATTITUDE" and math.isfinite(msg.yaw):
                self.yaw = float(msg.yaw)
                self.streamer.update_own(yaw=self.yaw)
            elif ev.msg_type == "HOME_POSITION":
                self._apply(self.supervisor.home(now, float(msg.x), float(msg.y)))
        elif isinstance(ev, mm.Rejected) and ev.msg_type == "DISTANCE_SENSOR" and (
            msg.get_srcSystem(), msg.get_srcComponent()
        ) == (self.filter.range_source.system_id, self.filter.range_source.component_id) \
                and ev.reason not in _NOT_OUR_RANGE:
            self.ranges_rejected[ev.reason] += 1

    def _on_position_reset(self, s: mm.PositionSample) -> None:
        """The positions before s are in another frame. A reboot restarts the vehicle's clock too,
        and the tracker re-initialises by itself on the range time going back. An origin shift
        keeps the clock: the target estimate is still in the old frame, so the estimator restarts
        here (from the next range), before any range is paired with a new-frame position."""
        latest = self.poses.latest
        if latest is not None and s.time_s < latest.time_s:
            self.position_resets["time went backwards"] += 1
            self._rates_requested_at = None  # a rebooted autopilot forgot them: ask at its next heartbeat
            return
        self.position_resets["origin moved"] += 1
        log.warning("position origin moved by %.1f m at t=%.3f s (EKF reset): pose history cleared, "
                    "estimator restarted", math.dist((s.north, s.east, s.down),
                                                     (latest.north, latest.east, latest.down))
                    if latest is not None else math.nan, s.time_s)
        self._count_reinits()
        self._reinits_before += self.localiser.tracker.reinitialisations + 1
        self._switches_before += self.localiser.tracker.switches
        self._reinits_seen = 0
        self.reinit_reasons["position origin moved"] += 1
        self._last_reinit_reason = "position origin moved"
        self.localiser.reset()
        self._estimator_restarted = True

    def _count_reinits(self) -> None:
        tracker = self.localiser.tracker
        if tracker.reinitialisations > self._reinits_seen:
            new = tracker.reinitialisations - self._reinits_seen
            self.reinit_reasons[tracker.last_reinit_reason or "?"] += new
            log.warning("estimator restarted (%s)", tracker.last_reinit_reason or "?")
            self._reinits_seen = tracker.reinitialisations
            self._last_reinit_reason = tracker.last_reinit_reason

    def _on_status(self, status: mm.VehicleStatus, now: float) -> None:
        if self.flavour is None:
            self.flavour = status.flavour
            log.info("autopilot: %s, system %d", status.flavour, self.config.autopilot.system_id)
        elif status.flavour != self.flavour:
            if not self.filter.rejections["heartbeat of another flavour"]:
                log.warning("a vehicle heartbeat says %s, but the service flies a %s (autopilot.flavour: "
                            "%s): ignored, each counted", status.flavour, self.flavour,
                            self.config.autopilot.flavour)
            self.filter.rejections["heartbeat of another flavour"] += 1
            return
        self.gate.heard()
        # at the first heartbeat (positions may come before it on serial or TCP, where the
        # autopilot streams its defaults: the 4 Hz heartbeat and HOME_POSITION would never be
        # asked for), and again while no position arrives
        if self._rates_requested_at is None or (
            self._position_missing(now) and now - self._rates_requested_at >= REQUEST_RETRY_S
        ):
            self._request_rates(now)
        self._apply(self.supervisor.heartbeat(
            now, flavour=status.flavour, mode_ours=mm.is_offboard_mode(status), armed=status.armed,
            mode_name=status.mode_name))
        if not self._ready_sent:  # config loaded, link open, the autopilot heard: the link is up
            self._ready_sent = True
            self.notifier.ready(self._status_line())
            log.info("autopilot link up: READY")
            if self.supervisor.taken_back:
                log.warning("this flight was engaged by an earlier run and is now in %s: latched as a "
                            "takeover, so no setpoint (not even PX4's hold offer) and no mode, arm or "
                            "takeoff command goes out until it is disarmed (on ArduPilot, or until the "
                            "pilot selects GUIDED again)", status.mode_name or "another mode")

    def _position_missing(self, now: float) -> bool:
        return self._last_position_rx is None or now - self._last_position_rx > 2.0

    def _request_rates(self, now: float) -> None:
        self._rates_requested_at = now
        sys_id, comp = self.config.autopilot.system_id, self.config.autopilot.component_id
        for mid, hz in MESSAGE_RATES.items():
            self._send(mm.message_interval_command(mid, hz, sys_id, comp))
        log.info("requested message rates on our link: %s",
                 ", ".join(f"{mavlink2.mavlink_map[m].msgname} {hz:g} Hz" for m, hz in MESSAGE_RATES.items()))

    def _on_range(self, m: RangeMeasurement, now: float) -> None:
        pose = self.poses.at(m.time_s)
        if pose is None:
            # Not fresh data: a range that cannot be placed never reaches the estimator, and while
            # they are all like this (positions late, or the radio's clock off the autopilot's) the
            # range data goes stale and commanding stops, rather than the last command flowing on.
            self.ranges_rejected["no position at range time"] += 1
            return
        self._apply(self.supervisor.range_received(now))
        heading = self.yaw if self.yaw is not None else (
            math.atan2(pose.ve, pose.vn) if math.hypot(pose.vn, pose.ve) > 0.5 else 0.0)
        own = OwnState(m.time_s, (pose.north, pose.east), (pose.vn, pose.ve), heading, pose.down)
        if self.supervisor.stream != Stream.GUIDANCE:
            # Not flying the law: the next flown heading must turn from the vehicle's real heading,
            # not from a chain of headings nobody flew.
            self.localiser.last_command = None
        result = self.localiser.step(m, own)
        up = result.update
        est = up.estimate
        cmd = result.command
        velocity: tuple[float, float] | None = None
        if cmd is not None and est is not None:
            velocity = cmd.velocity  # the clearance rule is the core's (guidance/clearance.py)
            self.commands_sent["standoff_limited"] += int(cmd.limited is not None)
            self.streamer.set_command(velocity, cmd.heading)
        # After the setpoint: counters, the FIM and the tlog record are not on the range -> setpoint path.
        self._count_reinits()
        if up.accepted:
            self.ranges_accepted += 1
            if est is not None:
                self._add_fim(own.position, est.position, m.sigma_m,
                              -self.config.estimator.target_altitude - pose.down)
        elif up.rejection is not None:
            self.ranges_rejected[up.rejection.reason] += 1
        valid = est is not None and est.healthy
        restarted, self._estimator_restarted = up.reinitialised or self._estimator_restarted, False
        exit_sigma = TRACKING_EXIT_FACTOR * self.config.estimator.converged_radius
        settled = valid and est.position_sigma_m < exit_sigma
        self._apply(self.supervisor.estimate(now, valid=valid, converged=valid and est.converged,
                                             restarted=restarted, settled=settled))
        if cmd is not None and velocity is not None and self.supervisor.stream == Stream.GUIDANCE:
            self._record_decision(cmd, velocity, m.range_m, pose)
        # beside the hot path: the estimator's other target model, and `plan`'s next turn while
        # guidance streams (else the next step drops the command anyway)
        self.localiser.refresh(plan_ahead=self.supervisor.stream == Stream.GUIDANCE)
        self._count_reinits()  # a switch onto a restarted target model is counted in refresh
        if est is not None:  # the estimate once both target models have the range (model_set.py)
            logged = self.localiser.tracker.estimate()
            self._record(mm.estimate_record(est if logged is None else logged))

    def _record_decision(self, cmd: Command, velocity: tuple[float, float], range_m: float,
                         pose: mm.PositionSample) -> None:
        """A flown guidance decision: RL_CMD in the tlog, and the turn-rate counter."""
        if self._last_cmd is not None and cmd.time_s > self._last_cmd[0]:
            dh = wrap_angle(cmd.heading - self._last_cmd[1])
            rate = abs(dh) / (cmd.time_s - self._last_cmd[0])
            self.max_abs_turn_rate = max(self.max_abs_turn_rate, rate)
        self._last_cmd = (cmd.time_s, cmd.heading)
        d = cmd.decision
        self._record(mm.decision_record(
            cmd.time_s, heading=cmd.heading, objective=d.gain, family=FAMILY_CODES.get(d.family, -1),
            turn_limited=d.turn_limited, range_m=range_m, vn=velocity[0], ve=velocity[1],
            yaw=cmd.heading, observer_north=pose.north, observer_east=pose.east, observer_down=pose.down,
            state_code=STATE_CODES[self.supervisor.state],
            det_fim=self.fim.det if self.fim.count >= 2 else math.nan,
        ))

    def _add_fim(self, observer: tuple[float, float], target: tuple[float, float], sigma_m: float | None,
                 height: float) -> None:
        rel = (observer[0] - float(target[0]), observer[1] - float(target[1]), height)
        sigma = self.config.estimator.sigma_r if sigma_m is None else sigma_m
        if rel != (0.0, 0.0, 0.0) and all(map(math.isfinite, rel)) and math.isfinite(sigma) and sigma > 0:
            self.fim.add(rel, sigma)

    # --- send ---------------------------------------------------------------------------------

    def _send(self, msg: Any) -> bool:
        return self.link is not None and self.link.send(msg)

    def _send_setpoint(self, sp: Setpoint) -> bool:
        ms = int(self.now() * 1000.0)
        ap = self.config.autopilot
        msg = mm.velocity_setpoint(ms, ap.system_id, ap.component_id, sp.vn, sp.ve, sp.vd, sp.yaw)
        return self._send(msg)

    def _on_send_refused(self, now: float) -> None:
        """A due setpoint found the data too old (or the link lost): the supervisor stops now."""
        self._apply(self.supervisor.send_refused(now))

    def _status_line(self) -> str:
        return f"{self.supervisor.state}: {self.supervisor.reason}"

    def _send_heartbeat(self) -> None:
        self._send(mm.heartbeat())

    def _record(self, msg: Any) -> None:
        if self.tlog is not None and self.link is not None:
            self.tlog.write(self.link.codec.encode_record(msg), LINK_SERVICE)

    def _record_state(self, state: State) -> None:
        self._record(mm.state_record(str(state)))

    def _tick(self) -> None:
        self.gate.progress()
        self._apply(self.supervisor.tick(self.now()))
        st = self.supervisor.state
        self.gate.set_waiting(st == State.WAITING_FOR_VEHICLE or (st == State.FAILSAFE and
                                                                  self.supervisor.reason == "link lost"))

    def _apply(self, actions: list[Any]) -> None:
        """Carry out the supervisor's decisions: the stream first (stopping is never delayed).

        set_stream may send, and a refused send calls back here (_on_send_refused): that inner
        call stops the stream at once and queues its actions behind the outer ones, so state
        changes are logged and recorded in the order they happened."""
        self._pending.extend(actions)
        self.streamer.set_stream(self.supervisor.stream)
        if self._applying:
            return
        self._applying = True
        try:
            while self._pending:
                self._carry_out(self._pending.pop(0))
        finally:
            self._applying = False
        self.flight_record.sync(self.supervisor.flight_engaged)

    def _carry_out(self, a: Action) -> None:
        sys_id, comp = self.config.autopilot.system_id, self.config.autopilot.component_id
        flavour = self.flavour or "px4"
        if isinstance(a, StateChange):
            level = logging.WARNING if a.severity <= 4 else logging.INFO
            log.log(level, "state %s -> %s (%s); setpoints: %s", a.old, a.new, a.reason, a.stream)
            self._send(mm.statustext(a.text, a.severity))
            self._record_state(a.new)
            self.notifier.status(f"{a.new}: {a.reason}")
        elif isinstance(a, EngageCommand):
            log.info("auto_engage: requesting %s", "OFFBOARD" if flavour == "px4" else "GUIDED")
            self.commands_sent["engage"] += 1
            self._send(mm.offboard_mode_command(flavour, sys_id, comp))  # type: ignore[arg-type]
        elif isinstance(a, ArmCommand):
            log.info("auto_engage: arming")
            self.commands_sent["arm"] += 1
            self._send(mm.arm_command(sys_id, comp))
        elif isinstance(a, TakeoffCommand):
            log.info("auto_engage: takeoff to %.1f m", a.altitude)
            self.commands_sent["takeoff"] += 1
            self._send(mm.takeoff_command(flavour, sys_id, comp, altitude_m=a.altitude))  # type: ignore[arg-type]


async def serve(config: AppConfig, notifier: SystemdNotifier | None = None) -> int:
    return await Service(config, notifier=notifier).run()

