"""`rangeloc-mav` and its subcommands. Thin: each subcommand lives in the module that does the work.

Each command module exposes `add_arguments(parser)` and `run(args) -> int`; modules are imported
only when their command runs, so `rangeloc-mav run` on a companion never imports matplotlib.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("rangeloc_mav.service.main", "run the guidance service against an autopilot"),
    "demo": ("rangeloc_mav.evaluation.demo", "fly the service against the SITL stub and summarise"),
    "sitl": ("rangeloc_mav.sitl_command", "run the SITL stub (a simulated PX4/ArduPilot vehicle)"),
    "simulate": ("rangeloc_mav.evaluation.simulate_command", "offline closed-loop Monte Carlo"),
    "compare": ("rangeloc_mav.evaluation.compare_command", "all strategies on one scenario, a table"),
    "campaign": ("rangeloc_mav.evaluation.campaign_command",
                 "strategies over many random geometries of your vehicle (a spec)"),
    "plot": ("rangeloc_mav.evaluation.tlog_plot", "plot a flight from its tlog"),
    "replay": ("rangeloc_mav.evaluation.replay", "re-run the estimator on a tlog's ranges"),
    "bench": ("rangeloc_mav.evaluation.bench", "performance figures, measured side by side"),
    "install-service": ("rangeloc_mav.service.install", "install the systemd unit and config"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rangeloc-mav", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:  # only the chosen command's module is imported
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    if command == "sitl":  # the stub parses its own flags
        from rangeloc_mav import sitl_command

        return sitl_command.main(argv[argv.index("sitl") + 1 :])
    parser = build_parser(command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return int(importlib.import_module(COMMANDS[args.command][0]).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
