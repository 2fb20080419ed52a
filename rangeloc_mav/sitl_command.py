"""`rangeloc-mav sitl`: the SITL stub lives in rangeloc_sim (the world); this only hands it argv."""

from __future__ import annotations


def main(argv: list[str]) -> int:
    from rangeloc_sim.stub import main as stub_main

    return int(stub_main(argv) or 0)
