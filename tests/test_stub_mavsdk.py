"""MAVSDK 4.x (asyncio API) flies the stub: connect, arm, offboard set_velocity_ned, the stub moves."""

from __future__ import annotations

import asyncio
import csv
from pathlib import Path

import pytest

# mavsdk is a hard dependency (pyproject): imported, never skipped
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import VelocityNedYaw
from rangeloc_sim.testing import StubProcess, free_udp_port

ROOT = Path(__file__).resolve().parents[1]
PAPER = str(ROOT / "config/scenarios/paper.yaml")
SPEEDUP = 2.0  # MAVSDK streams setpoints at 20 Hz real time: 10 Hz of vehicle time


async def _fly(port: int, flavour: str) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None
        action, offboard, telemetry = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
        if flavour == "ardupilot":
            await telemetry.set_rate_position_velocity_ned(20.0)  # ArduPilot streams only on request
            await action.arm()
            await action.takeoff()  # GUIDED + NAV_TAKEOFF (MAVSDK's default 2 m)
            await asyncio.sleep(3.0)
            vd = 0.0
        else:
            await action.arm()
            vd = -1.0  # PX4 climbs out of offboard with a negative vz
        await offboard.set_velocity_ned(VelocityNedYaw(4.0, -2.0, vd, 90.0))
        await offboard.start()
        await asyncio.sleep(3.0)  # 6 s of vehicle time
        pv = await telemetry.position_velocity_ned()
        assert pv.velocity.north_m_s == pytest.approx(4.0, abs=0.05)
        assert pv.velocity.east_m_s == pytest.approx(-2.0, abs=0.05)
        assert await offboard.is_active()
        await offboard.stop()


@pytest.mark.slow
@pytest.mark.e2e
@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_mavsdk_offboard_velocity(flavour: str, tmp_path: Path) -> None:
    port = free_udp_port()
    truth = tmp_path / "truth.csv"
    with StubProcess(["--scenario", PAPER, "--autopilot", flavour, "--connect", f"udpout:127.0.0.1:{port}",
                      "--speedup", str(SPEEDUP), "--quiet", "--truth", str(truth)]):
        asyncio.run(asyncio.wait_for(_fly(port, flavour), 40.0))
    rows = list(csv.DictReader(truth.open()))
    flown = [r for r in rows if abs(float(r["vn"]) - 4.0) < 0.01 and abs(float(r["ve"]) + 2.0) < 0.01]
    assert len(flown) > 100  # > 2 s of vehicle time at the commanded velocity
    assert any(abs(float(r["yaw"]) - 1.5708) < 0.01 for r in flown)  # 90 deg, in radians on the wire
    modes = {r["mode"] for r in flown}
    assert modes == ({"OFFBOARD"} if flavour == "px4" else {"GUIDED"})
    assert float(rows[-1]["north"]) > 20.0 + 4.0  # it moved north from the start at (20, 50)
