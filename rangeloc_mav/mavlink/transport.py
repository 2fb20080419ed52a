"""asyncio transports for MAVLink links, built from a mavutil-style URL (parsed by link_url.py).

  udpin:HOST:PORT      listen (HOST defaults to 127.0.0.1: udpin::14540, udpin:14540)
  udpout:HOST:PORT     send to HOST:PORT, receive only from it
  tcp:HOST:PORT        connect as a client (reconnects)
  /dev/ttyX[,BAUD]     serial device (default 57600 baud); also serial:/dev/ttyX:BAUD

No extra dependencies: UDP/TCP use asyncio's own transports, serial is termios on a file
descriptor watched with loop.add_reader. Transports move bytes only; which UDP sender is
the autopilot is decided by the link, which can decode (see link.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import socket
import termios
from collections.abc import Callable
from typing import Any

# The URL grammar is pure (the configuration checks URLs with it): rangeloc_mav/link_url.py.
# Re-exported, so `from rangeloc_mav.mavlink.transport import parse_url` keeps working.
from rangeloc_mav.link_url import DEFAULT_BAUD as DEFAULT_BAUD
from rangeloc_mav.link_url import DEFAULT_LISTEN_HOST as DEFAULT_LISTEN_HOST
from rangeloc_mav.link_url import LinkUrl as LinkUrl
from rangeloc_mav.link_url import parse_url as parse_url

log = logging.getLogger("rangeloc_mav.mavlink")

RECONNECT_DELAY_S = 1.0
MAX_WRITE_BUFFER = 64 * 1024  # bytes waiting in a transport before sends are dropped
RCVBUF_BYTES = 1 << 20  # ask the kernel for a deep UDP receive buffer (capped by rmem_max)

OnData = Callable[[bytes, Any], None]
OnLost = Callable[[BaseException | None], None]


class LinkError(OSError):
    """A link that cannot be opened for a reason the user can fix (message names it)."""


class Transport:
    """Bytes in and out. on_data(data, addr) per datagram or read; on_lost(exc) when a stream dies."""

    stream = False

    def __init__(self, url: LinkUrl, on_data: OnData, on_lost: OnLost) -> None:
        self.url = url
        self.on_data = on_data
        self.on_lost = on_lost
        self.peer: Any = None  # where send() goes; None: nowhere yet (udpin before the lock)

    async def open(self) -> None:
        raise NotImplementedError

    def send(self, data: bytes) -> bool:
        """Hand data to the OS without blocking; False when it was dropped."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    @property
    def connected(self) -> bool:
        return True


class _DatagramProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.owner.on_data(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable and friends: the peer is not there (yet). Not fatal.
        self.owner.send_errors += 1
        if self.owner.send_errors == 1 or self.owner.send_errors % 1000 == 0:
            log.warning("%s: UDP error (%d so far): %s", self.owner.url, self.owner.send_errors, exc)


class UdpTransport(Transport):
    def __init__(self, url: LinkUrl, on_data: OnData, on_lost: OnLost) -> None:
        super().__init__(url, on_data, on_lost)
        self._transport: asyncio.DatagramTransport | None = None
        self.send_errors = 0
        self.local_address: Any = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            if self.url.kind == "udpin":
                tr, _ = await loop.create_datagram_endpoint(
                    lambda: _DatagramProtocol(self), local_addr=(self.url.host, self.url.port))
            else:
                tr, _ = await loop.create_datagram_endpoint(
                    lambda: _DatagramProtocol(self), remote_addr=(self.url.host, self.url.port))
                self.peer = (self.url.host, self.url.port)
        except (OSError, ValueError) as exc:  # ValueError (UnicodeError): a host the resolver refuses
            what = "listen on" if self.url.kind == "udpin" else "send to"
            raise LinkError(getattr(exc, "errno", None), f"{self.url}: cannot {what} {self.url.host}:"
                            f"{self.url.port}: {getattr(exc, 'strerror', None) or exc}") from None
        sock = tr.get_extra_info("socket")
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        self.local_address = sock.getsockname()
        self._transport = tr

    @property
    def udp_socket(self) -> socket.socket | None:
        """The bound UDP socket while open (the link empties it per wake, see link.py)."""
        tr = self._transport
        return None if tr is None else tr.get_extra_info("socket")

    def send(self, data: bytes) -> bool:
        tr = self._transport
        if tr is None or self.peer is None or tr.is_closing():
            return False
        if tr.get_write_buffer_size() > MAX_WRITE_BUFFER:
            return False
        try:
            if self.url.kind == "udpout":
                tr.sendto(data)
            else:
                tr.sendto(data, self.peer)
        except OSError:
            self.send_errors += 1
            return False
        return True

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class _StreamProtocol(asyncio.Protocol):
    def __init__(self, owner: TcpTransport) -> None:
        self.owner = owner

    def data_received(self, data: bytes) -> None:
        self.owner.on_data(data, self.owner.peer)

    def connection_lost(self, exc: Exception | None) -> None:
        self.owner._lost(exc)


class _ReconnectingTransport(Transport):
    """A stream that reconnects every RECONNECT_DELAY_S after a loss, until closed."""

    stream = True

    def __init__(self, url: LinkUrl, on_data: OnData, on_lost: OnLost) -> None:
        super().__init__(url, on_data, on_lost)
        self._closed = False
        self._retry: asyncio.Task[None] | None = None
        self.reconnects = 0

    async def open(self) -> None:
        try:
            await self._connect()
        except OSError as exc:
            log.error("%s: %s; retrying every %.0f s", self.url, exc.strerror or exc, RECONNECT_DELAY_S)
            self._schedule_retry()

    async def _connect(self) -> None:
        raise NotImplementedError

    def _lost(self, exc: BaseException | None) -> None:
        if self._closed:
            return
        log.warning("%s: connection lost (%s); reconnecting", self.url, exc or "closed by peer")
        self.on_lost(exc)
        self._schedule_retry()

    def _schedule_retry(self) -> None:
        if self._closed or (self._retry is not None and not self._retry.done()):
            return
        self._retry = asyncio.get_running_loop().create_task(self._retry_loop())

    async def _retry_loop(self) -> None:
        while not self._closed:
            await asyncio.sleep(RECONNECT_DELAY_S)
            if self._closed:
                return
            try:
                await self._connect()
            except OSError:
                continue
            self.reconnects += 1
            log.info("%s: connected", self.url)
            return

    def close(self) -> None:
        self._closed = True
        if self._retry is not None:
            self._retry.cancel()
            self._retry = None


class TcpTransport(_ReconnectingTransport):
    def __init__(self, url: LinkUrl, on_data: OnData, on_lost: OnLost) -> None:
        super().__init__(url, on_data, on_lost)
        self._transport: asyncio.Transport | None = None

    async def _connect(self) -> None:
        loop = asyncio.get_running_loop()
        tr, _ = await loop.create_connection(lambda: _StreamProtocol(self), self.url.host, self.url.port)
        with contextlib.suppress(OSError):
            tr.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._transport = tr
        self.peer = (self.url.host, self.url.port)

    def _lost(self, exc: BaseException | None) -> None:
        self._transport = None
        super()._lost(exc)

    @property
    def connected(self) -> bool:
        return self._transport is not None

    def send(self, data: bytes) -> bool:
        tr = self._transport
        if tr is None or tr.is_closing() or tr.get_write_buffer_size() > MAX_WRITE_BUFFER:
            return False
        tr.write(data)
        return True

    def close(self) -> None:
        super().close()
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class SerialTransport(_ReconnectingTransport):
    """A tty in raw mode: termios on the fd, loop.add_reader/add_writer, nothing else."""

    def __init__(self, url: LinkUrl, on_data: OnData, on_lost: OnLost) -> None:
        super().__init__(url, on_data, on_lost)
        self._fd: int | None = None
        self._out = bytearray()

    async def _connect(self) -> None:
        fd = os.open(self.url.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            configure_raw_tty(fd, self.url.baud)
        except (OSError, termios.error) as exc:
            os.close(fd)
            raise OSError(errno.ENOTTY, f"{self.url.device} is not a usable tty: {exc}") from None
        self._fd = fd
        self.peer = self.url.device
        asyncio.get_running_loop().add_reader(fd, self._read_ready)

    @property
    def connected(self) -> bool:
        return self._fd is not None

    def _read_ready(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:  # EIO: the device went away (USB unplugged, pty master closed)
            self._drop_fd()
            self._lost(exc)
            return
        if not data:
            self._drop_fd()
            self._lost(None)
            return
        self.on_data(data, self.url.device)

    def send(self, data: bytes) -> bool:
        fd = self._fd
        if fd is None or len(self._out) + len(data) > MAX_WRITE_BUFFER:
            return False
        if self._out:  # keep order behind what is already waiting
            self._out += data
            return True
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            n = 0
        except OSError:
            return False
        if n < len(data):
            self._out += data[n:]
            asyncio.get_running_loop().add_writer(fd, self._write_ready)
        return True

    def _write_ready(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            n = os.write(fd, self._out)
        except BlockingIOError:
            return
        except OSError:
            self._out.clear()
            n = 0
        del self._out[:n]
        if not self._out:
            asyncio.get_running_loop().remove_writer(fd)

    def _drop_fd(self) -> None:
        fd, self._fd = self._fd, None
        self._out.clear()
        if fd is not None:
            loop = asyncio.get_running_loop()
            loop.remove_reader(fd)
            loop.remove_writer(fd)
            with contextlib.suppress(OSError):
                os.close(fd)

    def close(self) -> None:
        super().close()
        self._drop_fd()


def configure_raw_tty(fd: int, baud: int) -> None:
    """8N1, raw, no flow control, non-blocking reads (VMIN = VTIME = 0), at baud."""
    speed = getattr(termios, f"B{baud}")
    iflag, oflag, cflag, lflag, _, _, cc = termios.tcgetattr(fd)
    iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR
               | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF | termios.IXANY)
    oflag &= ~termios.OPOST
    lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | getattr(termios, "CRTSCTS", 0))
    cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
    cc[termios.VMIN] = 0
    cc[termios.VTIME] = 0
    termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])


def make_transport(url: LinkUrl, on_data: OnData, on_lost: OnLost) -> Transport:
    if url.kind in ("udpin", "udpout"):
        return UdpTransport(url, on_data, on_lost)
    if url.kind == "tcp":
        return TcpTransport(url, on_data, on_lost)
    return SerialTransport(url, on_data, on_lost)
