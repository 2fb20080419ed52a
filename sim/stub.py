"""The SITL stub: a kinematic vehicle that speaks MAVLink like PX4 or ArduPilot Copter.

    python -m rangeloc_sim.stub --scenario config/scenarios/paper.yaml --autopilot px4

Runs in its own process on asyncio: the physics ticks at 50 Hz of vehicle time (`--speedup K` runs
that K times faster than real time; every timestamp on the link is vehicle time), datagrams arrive by
callback. SIGTERM/SIGINT stop it within a physics tick. See docs/sitl.md.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
from collections.abc import Sequence

from .mavserver import Endpoint, Link, TruthWriter, Vehicle
from .scenario import Scenario, ScenarioError, load_scenario

DEFAULT_CONNECT = "udpout:127.0.0.1:14540"
MAX_LAG = 0.5  # s of real time: further behind than this, vehicle time slows instead of bursting


def build_parser(prog: str = "rangeloc-sim") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="A MAVLink SITL stub: kinematic vehicle, simulated "
                                "target and ranging radio, PX4 or ArduPilot Copter behaviour.")
    p.add_argument("--scenario", required=True, help="scenario YAML (config/scenarios/*.yaml)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4", help="flavour (default px4)")
    p.add_argument("--connect", action="append", metavar="URL",
                   help=f"udpout:HOST:PORT or udpin:HOST:PORT; repeat for more links "
                   f"(default {DEFAULT_CONNECT})")
    p.add_argument("--range-connect", metavar="URL",
                   help="a separate link for the ranging radio's DISTANCE_SENSOR "
                   "(default: the autopilot links)")
    p.add_argument("--speedup", type=float, default=1.0, metavar="K", help="vehicle time runs K x real time")
    p.add_argument("--truth", metavar="FILE", help="ground truth per physics step, .csv or .jsonl")
    p.add_argument("--seed", type=int, default=0, help="seed of the target and sensor randomness")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S s of vehicle time (default: never)")
    p.add_argument("--quiet", action="store_true", help="no log but the start and the stop lines")
    p.add_argument("--verbose", action="store_true", help="log every command and mode change received")
    return p


async def run(args: argparse.Namespace, scenario: Scenario, endpoints: list[Endpoint],
              range_endpoint: Endpoint | None) -> int:
    truth = TruthWriter(args.truth) if args.truth else None

    def log(text: str) -> None:
        if not args.quiet:
            print(f"rangeloc-sim: {text}", file=sys.stderr, flush=True)

    vehicle = Vehicle(scenario, args.autopilot, args.seed, truth, log)
    vehicle.verbose = args.verbose
    for ep in endpoints:
        vehicle.links.append(Link(vehicle, ep, 1))
    if range_endpoint is not None:
        vehicle.range_links.append(Link(vehicle, range_endpoint, scenario.vehicle.range_component,
                                        range_only=True))
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    try:
        for link in vehicle.links + vehicle.range_links:
            await link.open()
        flavour = "PX4" if args.autopilot == "px4" else "ArduPilot Copter"
        ranges = (f"ranges from component {vehicle.range_component} on {range_endpoint}" if range_endpoint
                  else f"ranges from component {vehicle.range_component} on the same link")
        print(f"rangeloc-sim: {flavour} SITL stub, system {vehicle.system_id}, scenario {scenario.name}, "
              f"speedup {args.speedup:g}x, {', '.join(str(e) for e in endpoints)}; {ranges}", flush=True)
        period = vehicle.dt / args.speedup
        start = loop.time()
        while not stop.is_set():
            due = start + vehicle.tick * period
            delay = due - loop.time()
            if delay > 0:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), delay)
                continue
            if delay < -MAX_LAG:
                start -= delay  # overloaded: let vehicle time fall behind rather than burst
            vehicle.step()
            if args.duration is not None and vehicle.t >= args.duration:
                break
            if vehicle.tick % 8 == 0:
                await asyncio.sleep(0)  # let datagrams in even when behind schedule
    finally:
        for link in vehicle.links + vehicle.range_links:
            link.close()
        if truth is not None:
            truth.close()
        bad = sum(lk.bad for lk in vehicle.links)
        print(f"rangeloc-sim: stopped at t={vehicle.t:.2f} s; {vehicle.ranges_sent} ranges sent; "
              f"{bad} bad datagrams dropped", file=sys.stderr, flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.speedup <= 0:
        parser.error("--speedup must be > 0")
    try:
        endpoints = [Endpoint.parse(u) for u in (args.connect or [DEFAULT_CONNECT])]
        range_endpoint = Endpoint.parse(args.range_connect) if args.range_connect else None
    except ValueError as exc:
        parser.error(str(exc))
    try:
        scenario = load_scenario(args.scenario)  # fail in one line before opening sockets
        return asyncio.run(run(args, scenario, endpoints, range_endpoint))
    except ScenarioError as exc:
        print(f"rangeloc-sim: {args.scenario}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"rangeloc-sim: cannot open the link: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
