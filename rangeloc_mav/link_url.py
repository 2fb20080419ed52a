"""Link URLs (mavutil style), parsed without opening anything: pure, no I/O.

  udpin:HOST:PORT      listen (HOST defaults to 127.0.0.1: udpin::14540, udpin:14540)
  udpout:HOST:PORT     send to HOST:PORT, receive only from it
  tcp:HOST:PORT        connect as a client (reconnects)
  /dev/ttyX[,BAUD]     serial device (default 57600 baud); also serial:/dev/ttyX:BAUD

The configuration (config.py) checks its URLs with `parse_url` and the transports
(mavlink/transport.py) open what it returns; this module imports neither of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

DEFAULT_LISTEN_HOST = "127.0.0.1"
DEFAULT_BAUD = 57600


@dataclass(frozen=True, slots=True)
class LinkUrl:
    kind: Literal["udpin", "udpout", "tcp", "serial"]
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def stream(self) -> bool:
        """Byte stream (frames may straddle reads) rather than datagrams."""
        return self.kind in ("tcp", "serial")

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def _port(text: str, url: str, allow_zero: bool = False) -> int:
    try:
        port = int(text)
    except ValueError:
        raise ValueError(f"link URL {url!r}: port {text!r} is not a number") from None
    if not (0 if allow_zero else 1) <= port < 65536:
        raise ValueError(f"link URL {url!r}: port {port} is outside 1-65535")
    return port


def _baud(text: str, url: str) -> int:
    try:
        baud = int(text)
    except ValueError:
        raise ValueError(f"link URL {url!r}: baud rate {text!r} is not a number") from None
    import termios  # the platform's baud-rate constants only (a table lookup, no terminal is opened)

    if not hasattr(termios, f"B{baud}"):
        raise ValueError(f"link URL {url!r}: baud rate {baud} is not supported by termios")
    return baud


def _host_port(rest: str, url: str, default_host: str | None) -> tuple[str, int]:
    rest = rest.removeprefix("//")  # tolerate MAVSDK's udpin://HOST:PORT
    if rest.startswith("["):  # [v6addr]:port
        host, sep, port = rest[1:].partition("]:")
        if not sep:
            raise ValueError(f"link URL {url!r}: expected [ADDRESS]:PORT")
    elif ":" in rest:
        host, _, port = rest.rpartition(":")
    else:
        host, port = "", rest
    if not port:
        raise ValueError(f"link URL {url!r}: missing port")
    if not host:
        if default_host is None:
            raise ValueError(f"link URL {url!r}: missing host (expected HOST:PORT)")
        host = default_host
    # what the socket layer would refuse at open time (a NUL, an over-long DNS name or label)
    if "\0" in host or len(host) > 253 or any(len(label) > 63 for label in host.split(".")):
        raise ValueError(f"link URL {url!r}: {host!r} is not a host name or address")
    return host, _port(port, url, allow_zero=default_host is not None)  # udpin:HOST:0 = any free port


def with_baud(url: str, baud: int) -> str:
    """A serial device without its own baud rate (/dev/ttyX, serial:/dev/ttyX) gets the configured
    one (link.baud)."""
    if url.startswith("/") and "," not in url:
        return f"{url},{baud}"
    if url.startswith("serial:") and ":" not in url.removeprefix("serial:").removeprefix("//"):
        return f"{url}:{baud}"
    return url


def parse_url(url: str) -> LinkUrl:
    """Parse a link URL; errors are one-line ValueErrors that name the problem."""
    url = url.strip()
    if not url:
        raise ValueError("link URL is empty")
    if url.startswith("/"):  # /dev/ttyUSB0[,57600]
        device, _, baud = url.partition(",")
        return LinkUrl("serial", device=device, baud=_baud(baud, url) if baud else DEFAULT_BAUD)
    scheme, sep, rest = url.partition(":")
    if not sep:
        raise ValueError(f"link URL {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT "
                         f"or a serial device /dev/ttyX[,BAUD]")
    if scheme == "udpin":
        return LinkUrl("udpin", *_host_port(rest, url, DEFAULT_LISTEN_HOST))
    if scheme == "udpout":
        return LinkUrl("udpout", *_host_port(rest, url, None))
    if scheme == "tcp":
        return LinkUrl("tcp", *_host_port(rest, url, None))
    if scheme == "serial":
        device, sep, baud = rest.removeprefix("//").rpartition(":")
        if not sep:  # serial:/dev/ttyX
            device, baud = rest, ""
        if not device.startswith("/"):
            raise ValueError(f"link URL {url!r}: expected serial:/dev/ttyX:BAUD")
        return LinkUrl("serial", device=device, baud=_baud(baud, url) if baud else DEFAULT_BAUD)
    if scheme in ("udp", "tcpin", "udpbcast"):
        raise ValueError(f"link URL {url!r}: {scheme}: is not supported; use udpin:, udpout: or tcp:")
    raise ValueError(f"link URL {url!r}: unknown scheme {scheme!r} (udpin, udpout, tcp, serial)")
