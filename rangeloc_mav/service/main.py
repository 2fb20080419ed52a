"""`rangeloc-mav run --config FILE`: the long-running service.

Exit codes: 0 after SIGTERM/SIGINT (or --duration), 2 for a configuration error (one line naming
the key; the systemd unit does not restart on 2), 1 when the link cannot be opened.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import logging
import math
import os
import sys
from pathlib import Path

from rangeloc_mav.config import AppConfig, ConfigError, load_app_config

DEFAULT_CONFIG = "/etc/rangeloc-mav/config.yaml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=DEFAULT_CONFIG, help=f"YAML config (default {DEFAULT_CONFIG})")
    p.add_argument("--summary-json", metavar="FILE", help="write the final counters to FILE as JSON")
    p.add_argument("--duration", type=seconds, metavar="S", help="stop after S s of wall-clock time")


def seconds(text: str) -> float:
    """--duration: a finite number of seconds > 0 (argparse turns the ValueError into a usage error)."""
    value = float(text)
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(text)
    return value


def setup_logging(level: str) -> None:
    # journald adds its own timestamps; a terminal gets them from us.
    fmt = "%(levelname)s %(name)s: %(message)s"
    if "JOURNAL_STREAM" not in os.environ:
        fmt = "%(asctime)s " + fmt
    logging.basicConfig(stream=sys.stderr, level=getattr(logging, level), format=fmt, force=True)


def run(args: argparse.Namespace) -> int:
    try:
        config = load_app_config(args.config)
    except ConfigError as exc:
        print(f"rangeloc-mav: config {args.config}: {exc}", file=sys.stderr)
        return 2
    if args.summary_json is not None and not _writable(args.summary_json):
        print(f"rangeloc-mav: --summary-json {args.summary_json}: cannot write there", file=sys.stderr)
        return 2
    setup_logging(config.logging.level)
    return run_config(config, summary_json=args.summary_json, duration=args.duration)


def _writable(path: str) -> bool:
    """The summary is written at the end of a run: find out now that it could be, not after."""
    p = Path(path)
    if p.exists():  # a file, or /dev/stdout, /dev/null, a FIFO
        return not p.is_dir() and os.access(p, os.W_OK)
    parent = p.parent if str(p.parent) else Path(".")
    return parent.is_dir() and os.access(parent, os.W_OK | os.X_OK)


def run_config(config: AppConfig, *, summary_json: str | None = None, duration: float | None = None) -> int:
    from rangeloc_mav.mavlink.codec import SigningKeyError, load_signing_key
    from rangeloc_mav.mavlink.transport import LinkError
    from rangeloc_mav.service.app import Service

    if config.signing.key_file is not None:
        # Refuse before anything is opened or logged (no tlog, no sockets): one line, exit 2.
        try:
            load_signing_key(config.signing.key_file)
        except SigningKeyError as exc:
            print(f"rangeloc-mav: signing.key_file: {exc}", file=sys.stderr)
            return 2

    async def main() -> int:
        service = Service(config)
        # Everything loaded so far (modules, numpy, the pymavlink dialect: ~80k objects) lives for
        # the whole run; frozen, a full collection no longer walks it (15-40 ms pauses on the
        # range -> setpoint path, measured by `rangeloc-mav bench`).
        gc.collect()
        gc.freeze()
        if duration is not None:
            asyncio.get_running_loop().call_later(duration, service.request_stop, "duration reached")
        try:
            code = await service.run()
        finally:
            if summary_json:
                Path(summary_json).write_text(json.dumps(service.summary(), indent=1) + "\n")
        return code

    try:
        return asyncio.run(main())
    except SigningKeyError as exc:
        print(f"rangeloc-mav: signing.key_file: {exc}", file=sys.stderr)
        return 2
    except LinkError as exc:
        print(f"rangeloc-mav: link: {exc.strerror or exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
