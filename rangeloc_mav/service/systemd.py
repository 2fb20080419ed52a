"""sd_notify for the service: readiness, status, stopping, and a health-gated watchdog.

Pure Python (no libsystemd): a notification is one datagram of ``KEY=value`` lines sent to the
unix socket named by ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace).
Without ``$NOTIFY_SOCKET`` (run by hand, in tests, under another supervisor) every call is a
no-op. Send errors are logged once and never raised: losing a notification must not take the
guidance loop down.

Watchdog policy (see docs/service.md):

* ``WATCHDOG=1`` is sent by :func:`run_watchdog`, an asyncio task. A blocked or hung event loop
  therefore sends nothing and systemd kills and restarts the service after ``WatchdogSec``.
* Each ping is also gated on ``is_healthy()``. :class:`WatchdogGate` is the standard health
  callback: the supervisor must be making progress (its loop calls :meth:`WatchdogGate.progress`)
  and the autopilot must have been heard from within ``link_stale_s`` -- unless the supervisor
  has said it is deliberately waiting for the vehicle (:meth:`WatchdogGate.set_waiting`). A
  service waiting for a vehicle that is not powered yet is healthy: restarting it cannot make a
  vehicle appear, it would only restart-loop. A supervisor that believes the link is up while
  nothing has been heard for ``link_stale_s`` has failed to notice the loss, and is restarted.
* systemd only arms the watchdog once ``READY=1`` has been sent. Before that, the same healthy
  ticks send ``EXTEND_TIMEOUT_USEC`` so that a service still waiting for its first heartbeat is
  not killed by ``TimeoutStartSec=``, while a start-up that hangs still is.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

log = logging.getLogger(__name__)

__all__ = [
    "HealthPolicy",
    "SystemdNotifier",
    "WatchdogGate",
    "run_watchdog",
    "supervisor_healthy",
]


def _parse_usec(value: str | None) -> int | None:
    if value is None:
        return None
    try:
        usec = int(value)
    except ValueError:
        return None
    return usec if usec > 0 else None


def _parse_address(value: str | None) -> str | None:
    """NOTIFY_SOCKET -> an AF_UNIX address for sendto, or None if absent/unsupported."""
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]  # abstract namespace
    if value.startswith("/"):
        return value
    # e.g. "vsock:CID:PORT" (systemd >= 253, VMs only): not needed on a companion computer.
    log.warning("NOTIFY_SOCKET=%r is not a unix socket path; systemd notifications disabled", value)
    return None


class SystemdNotifier:
    """Sends sd_notify messages; reads the environment once, at construction.

    Every method returns True if a datagram was sent, False otherwise (disabled or failed).
    """

    def __init__(self, environ: Mapping[str, str] | None = None, *, pid: int | None = None) -> None:
        env = os.environ if environ is None else environ
        self._socket_name = env.get("NOTIFY_SOCKET", "")
        self._address = _parse_address(self._socket_name)
        self._sock: socket.socket | None = None
        self._warned = False
        self._ready = False
        usec = _parse_usec(env.get("WATCHDOG_USEC"))
        watchdog_pid = env.get("WATCHDOG_PID")
        my_pid = os.getpid() if pid is None else pid
        # WATCHDOG_PID names the process systemd expects pings from; a child that inherited
        # the environment (or a wrapper's child) must not claim the watchdog.
        if usec is not None and watchdog_pid is not None and watchdog_pid.strip() != str(my_pid):
            usec = None
        self._watchdog_usec = usec

    @property
    def enabled(self) -> bool:
        """True when NOTIFY_SOCKET named a usable socket."""
        return self._address is not None

    @property
    def is_ready(self) -> bool:
        """True once ready() has been sent successfully (systemd arms the watchdog then)."""
        return self._ready

    @property
    def watchdog_usec(self) -> int | None:
        """WatchdogSec as systemd passed it, or None if no watchdog is expected from us."""
        return self._watchdog_usec

    @property
    def watchdog_interval_s(self) -> float | None:
        """Recommended ping interval: half of WATCHDOG_USEC (sd_watchdog_enabled(3))."""
        if self._watchdog_usec is None:
            return None
        return self._watchdog_usec / 2e6

    def notify(self, *assignments: str) -> bool:
        """Send one datagram of ``KEY=value`` assignments, newline-separated."""
        if self._address is None or not assignments:
            return False
        data = "\n".join(assignments).encode("utf-8", "replace")
        try:
            if self._sock is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # Never block the event loop on a full receive queue: drop the message instead.
                sock.setblocking(False)
                self._sock = sock
            self._sock.sendto(data, self._address)
        except OSError as exc:
            if not self._warned:
                self._warned = True
                log.warning(
                    "systemd notification to %r failed (%s); further failures are not logged",
                    self._socket_name,
                    exc,
                )
            else:
                log.debug("systemd notification failed: %s", exc)
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1: config loaded, link open, supervisor running."""
        fields = ["READY=1"]
        if status is not None:
            fields.append(_status_field(status))
        sent = self.notify(*fields)
        self._ready = self._ready or sent
        return sent

    def status(self, text: str) -> bool:
        """STATUS=<text>, shown by ``systemctl status`` (one line; newlines become spaces)."""
        return self.notify(_status_field(text))

    def watchdog(self) -> bool:
        """WATCHDOG=1 keep-alive. Normally sent only by run_watchdog."""
        return self.notify("WATCHDOG=1")

    def extend_timeout(self, seconds: float) -> bool:
        """EXTEND_TIMEOUT_USEC: keep a start (or stop) that is alive but not finished from timing out."""
        return self.notify(f"EXTEND_TIMEOUT_USEC={max(1, int(seconds * 1e6))}")

    def stopping(self, status: str | None = None) -> bool:
        """STOPPING=1: shutdown has begun (SIGTERM received)."""
        fields = ["STOPPING=1"]
        if status is not None:
            fields.append(_status_field(status))
        return self.notify(*fields)

    def reloading(self) -> bool:
        """RELOADING=1 with MONOTONIC_USEC (required by Type=notify-reload, systemd >= 253).

        After reloading, call ready() again.
        """
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={usec}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _status_field(text: str) -> str:
    return "STATUS=" + " ".join(str(text).splitlines())


@dataclass(frozen=True)
class HealthPolicy:
    """What the watchdog calls healthy.

    progress_timeout_s: the supervisor loop must have reported progress this recently.
    link_stale_s: while not waiting for the vehicle, the autopilot must have been heard this
        recently. It is a backstop and must exceed the supervisor's own link-lost timeout, so
        that an ordinary link loss is handled by the supervisor (which then waits for the
        vehicle) and only a supervisor that failed to notice gets restarted.
    """

    progress_timeout_s: float = 5.0
    link_stale_s: float = 15.0


def supervisor_healthy(
    now: float,
    policy: HealthPolicy,
    *,
    last_progress: float | None,
    last_heard: float | None,
    waiting_for_vehicle: bool,
) -> bool:
    """The pure health rule; times are monotonic seconds, None = never."""
    if last_progress is None or now - last_progress > policy.progress_timeout_s:
        return False
    if waiting_for_vehicle:
        return True
    return last_heard is not None and now - last_heard <= policy.link_stale_s


class WatchdogGate:
    """Health state the supervisor updates and run_watchdog reads (via ``gate.healthy``).

    Starts "waiting for the vehicle" with progress counted from construction, so a freshly
    started service is healthy until it has had ``progress_timeout_s`` to report.
    """

    def __init__(
        self, policy: HealthPolicy | None = None, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.policy = policy or HealthPolicy()
        self._clock = clock
        self._last_progress: float | None = clock()
        self._last_heard: float | None = None
        self._waiting = True

    def progress(self) -> None:
        """Call from each supervisor loop iteration."""
        self._last_progress = self._clock()

    def heard(self) -> None:
        """Call on each message from the autopilot (at least each HEARTBEAT)."""
        self._last_heard = self._clock()

    def set_waiting(self, waiting: bool) -> None:
        """True while deliberately waiting for the vehicle (not yet seen, or link lost)."""
        self._waiting = waiting

    def healthy(self) -> bool:
        return supervisor_healthy(
            self._clock(),
            self.policy,
            last_progress=self._last_progress,
            last_heard=self._last_heard,
            waiting_for_vehicle=self._waiting,
        )

    def reason(self) -> str:
        """Why healthy() is False, for a log line ("" when healthy)."""
        now = self._clock()
        if self._last_progress is None or now - self._last_progress > self.policy.progress_timeout_s:
            return "supervisor made no progress"
        if not self._waiting and (
            self._last_heard is None or now - self._last_heard > self.policy.link_stale_s
        ):
            return "autopilot silent but supervisor still considers the link up"
        return ""

    __call__ = healthy


def _unhealthy_reason(is_healthy: Callable[[], bool]) -> str:
    gate = is_healthy if isinstance(is_healthy, WatchdogGate) else getattr(is_healthy, "__self__", None)
    return (gate.reason() if isinstance(gate, WatchdogGate) else "") or "health check failed"


async def run_watchdog(
    notifier: SystemdNotifier,
    is_healthy: Callable[[], bool],
    *,
    status: Callable[[], str] | None = None,
    interval_s: float | None = None,
) -> None:
    """Keep-alive task: start it with ``asyncio.create_task`` and cancel it on shutdown.

    Every ``interval_s`` (default: notifier.watchdog_interval_s) it sends WATCHDOG=1 -- or,
    before READY=1, EXTEND_TIMEOUT_USEC -- if and only if ``is_healthy()`` returns True. An
    exception from ``is_healthy`` counts as unhealthy. If ``status`` is given, STATUS= is sent
    whenever its text changes. Returns at once when there is nothing to do.
    """
    interval = interval_s if interval_s is not None else notifier.watchdog_interval_s
    if not notifier.enabled or (interval is None and status is None):
        return
    ping = interval is not None
    period = interval if interval is not None else 1.0
    last_status: str | None = None
    was_healthy = True
    warned_exc = False
    while True:
        if status is not None:
            try:
                text = status()
            except Exception:
                log.exception("status callback failed")
                text = last_status
            if text is not None and text != last_status:
                notifier.status(text)
                last_status = text
        if ping:
            try:
                ok = bool(is_healthy())
            except Exception:
                if not warned_exc:
                    warned_exc = True
                    log.exception("watchdog health check raised; treating as unhealthy")
                ok = False
            if ok:
                if notifier.is_ready:
                    notifier.watchdog()
                else:
                    # The next tick must arrive within one full watchdog period.
                    notifier.extend_timeout(2 * period)
                if not was_healthy:
                    log.warning("watchdog: healthy again, keep-alive pings resumed")
            elif was_healthy:
                log.error(
                    "watchdog: withholding keep-alive (%s); systemd will restart the service",
                    _unhealthy_reason(is_healthy),
                )
            was_healthy = ok
        await asyncio.sleep(period)
