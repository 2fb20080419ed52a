"""Let no one in: MAVLink 2 signing end to end, key file permissions, foreign ids, the bound address,
and nothing on the link that can make the service arm, change mode or take a target estimate.

The autopilot peer is this test (FakeAutopilot, pymavlink signing as `setup_signing` does it): the
stub does not sign (docs/sitl.md). The service is a real `rangeloc-mav run` process.
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from rangeloc_mav.config import AppConfig, load_app_config
from rangeloc_mav.estimation.estimate import Estimate
from rangeloc_mav.mavlink import messages as mm
from rangeloc_mav.mavlink.tlog import LINK_SERVICE
from tests.test_robustness_common import (
    REPO,
    FakeAutopilot,
    ServiceProcess,
    fake_config,
    free_udp_port,
    open_fake,
    pack,
    signed_mav,
    tlog_records,
)

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(60)]

KEY = bytes(range(32))
OTHER_KEY = bytes(reversed(range(32)))
PX4_HOLD = mm.px4_custom_mode(4, 3)  # AUTO_LOITER


def _key_file(tmp: Path, mode: int) -> Path:
    p = tmp / "signing.key"
    p.write_bytes(KEY)
    p.chmod(mode)
    return p


def _fly(fake: FakeAutopilot, seconds: float, extra: Any = None, **kw: Any) -> None:
    async def main() -> None:
        tr = await open_fake(fake)
        try:
            await fake.run(seconds, extra=extra, **kw)
        finally:
            tr.close()

    asyncio.run(main())


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604])
def test_refuses_to_start_with_a_key_file_others_can_read(tmp_path: Path, mode: int) -> None:
    """Exit 2 with exactly one line that names the file and the fix; nothing else is printed."""
    key = _key_file(tmp_path, mode)
    cfg = fake_config(free_udp_port(), tmp_path / "tlogs", signing={"key_file": str(key)})
    cfg_path = tmp_path / "c.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    r = subprocess.run([sys.executable, "-m", "rangeloc_mav.cli", "run", "--config", str(cfg_path)],
                       capture_output=True, text=True, timeout=30, env=env, cwd=tmp_path)
    check_refused(r.returncode, r.stdout + r.stderr, key, tmp_path / "tlogs")
    # The check can fail: a service that started anyway (its ready line, an empty tlog) is rejected.
    (tmp_path / "tlogs").mkdir(exist_ok=True)
    (tmp_path / "tlogs" / "x.tlog").write_bytes(b"")
    with pytest.raises(AssertionError):
        check_refused(0, f"tlog {tmp_path}/tlogs/x.tlog\nready: udpin:127.0.0.1:1\n", key, tmp_path / "tlogs")


def check_refused(returncode: int, output: str, key: Path, tlog_dir: Path) -> None:
    """Exit 2, exactly one line naming the file and the fix, no tlog opened."""
    assert returncode == 2, (returncode, output)
    lines = output.strip().splitlines()
    assert len(lines) == 1, lines
    assert str(key) in lines[0] and "chmod 600" in lines[0]
    assert not list(tlog_dir.glob("*.tlog"))  # refused before anything was opened


def check_counted_by_reason(bad: dict[str, int], sent: dict[str, int]) -> None:
    for reason, n in sent.items():
        assert bad.get(reason, 0) >= n, (reason, bad, sent)


@pytest.mark.slow
def test_signed_link_end_to_end_drops_unsigned_wrong_key_and_replays(tmp_path: Path) -> None:
    """Signing on both ends: the service flies on the signed peer's data and signs what it sends (the
    peer's pymavlink verifies every setpoint); unsigned, wrongly signed and replayed frames from the
    autopilot's own address are dropped and counted by reason, and none of them has an effect (they
    carry a HOLD heartbeat that would stop guidance if believed)."""
    key = _key_file(tmp_path, 0o600)
    port = free_udp_port()
    cfg = fake_config(port, tmp_path, signing={"key_file": str(key)}, engagement={"policy": "auto_engage"})
    fake = FakeAutopilot(port, key=KEY)
    sent = {"unsigned": 0, "bad_signature": 0, "replayed": 0}
    captured: list[bytes] = []
    orig_send = fake.send

    def capture(frame: bytes) -> None:
        if len(captured) < 200:
            captured.append(frame)
        orig_send(frame)

    fake.send = capture  # type: ignore[method-assign]
    plain, wrong = signed_mav(None, 1, 1), signed_mav(OTHER_KEY, 1, 1)

    async def attack(ap: FakeAutopilot) -> None:
        await asyncio.sleep(2.0)
        hold = mavlink2.MAVLink_heartbeat_message(2, mavlink2.MAV_AUTOPILOT_PX4, 129, PX4_HOLD, 4, 3)
        far = mavlink2.MAVLink_local_position_ned_message(0, 900.0, 900.0, -15.0, 0, 0, 0)
        for i in range(100):
            for mav, kind in ((plain, "unsigned"), (wrong, "bad_signature")):
                far.time_boot_ms = int(ap.t() * 1000)
                for msg in (hold, far):
                    orig_send(pack(mav, msg))
                    sent[kind] += 1
            orig_send(captured[i % len(captured)])  # a genuine frame, seen before
            sent["replayed"] += 1
            await asyncio.sleep(0.02)

    with ServiceProcess(cfg, tmp_path) as svc:
        _fly(fake, 5.5, extra=attack)
        assert svc.stop() == 0
    s, log = svc.summary(), svc.log()
    bad = s["links"]["autopilot"]["bad"]
    check_counted_by_reason(bad, sent)
    # The check can fail: a codec without the replay check (replays accepted, none counted) is rejected.
    with pytest.raises(AssertionError, match="replayed"):
        check_counted_by_reason({k: v for k, v in bad.items() if k != "replayed"}, sent)
    assert "pilot took over" not in log and "peer is" in log
    assert s["ranges_accepted"] > 30
    sps = fake.received_of("SET_POSITION_TARGET_LOCAL_NED")
    assert len(sps) > 30 and fake.bad_rx == 0  # everything the service sent carried a valid signature
    assert all(getattr(m, "_signed", False) for _, m in fake.received)
    late = [m for t, m in sps if t > fake.t0 + 3.0]
    assert late and any(abs(m.vx) + abs(m.vy) > 1.0 for m in late)  # still flying guidance after it


def test_other_systems_and_components_are_ignored(tmp_path: Path) -> None:
    """From the autopilot's own address (no signing): a HOLD heartbeat from system 2 or from a
    companion component, positions and ranges from the wrong ids: counted as rejected, no effect."""
    port = free_udp_port()
    cfg = fake_config(port, tmp_path, engagement={"policy": "auto_engage"})
    fake = FakeAutopilot(port)
    foreign = [(2, 1), (255, 190), (1, 191), (1, 100)]
    n = 30

    async def attack(ap: FakeAutopilot) -> None:
        await asyncio.sleep(1.5)
        for _ in range(n):
            for sysid, comp in foreign:
                mav = signed_mav(None, sysid, comp)
                ap.send(pack(mav, mavlink2.MAVLink_heartbeat_message(
                    2, mavlink2.MAV_AUTOPILOT_PX4, 129, PX4_HOLD, 4, 3)))
                ap.send(pack(mav, mavlink2.MAVLink_local_position_ned_message(
                    int(ap.t() * 1000), 900.0, 900.0, -15.0, 0, 0, 0)))
                ap.send(pack(mav, mavlink2.MAVLink_distance_sensor_message(
                    int(ap.t() * 1000), 50, 60000, 59000, 3, 7, 0, 255)))
            await asyncio.sleep(0.05)

    with ServiceProcess(cfg, tmp_path) as svc:
        _fly(fake, 4.5, extra=attack)
        assert svc.stop() == 0
    s, log = svc.summary(), svc.log()
    ests = [e for r in tlog_records(tmp_path) if r.link_number == LINK_SERVICE
            and (e := mm.decode_estimate_record(r.msg)) is not None]
    check_foreign_ignored(s, log, ests, n)
    # The check can fail: a filter that let the companion components' positions and ranges through as
    # the autopilot's (measured: "wrong component" 60, "position jump" 60, "other sensor" 60) is rejected.
    rej = dict(s["messages_rejected"])
    rej.update({"wrong component": 2 * n, "position jump": 2 * n, "other sensor": 2 * n})
    with pytest.raises(AssertionError):
        check_foreign_ignored({**s, "messages_rejected": rej}, log, ests, n)


def check_foreign_ignored(s: dict[str, Any], log: str, ests: list[Estimate], n: int) -> None:
    """Every foreign heartbeat, position and range counted as wrong system / component (two foreign
    systems and two foreign components, three messages each, n times); no reaction; the estimate from
    the real ranges only."""
    rej = s["messages_rejected"]
    assert rej.get("wrong system", 0) >= 2 * 3 * n and rej.get("wrong component", 0) >= 2 * 3 * n, rej
    assert "pilot took over" not in log and "failsafe" not in log
    assert s["ranges_rejected"] == 0  # the foreign ranges are not "ours rejected": never considered
    assert len(ests) >= 20, len(ests)  # the real ranges were used (else the check below is empty)
    assert all(abs(e.position[0]) < 500 for e in ests)  # 590 m ranges never used


def test_listens_on_loopback_unless_configured(tmp_path: Path) -> None:
    """The built-in default and the example config listen on 127.0.0.1; the running service's socket
    is bound to 127.0.0.1 only."""
    assert AppConfig().link.url.startswith("udpin:127.0.0.1:")
    example = load_app_config(REPO / "config" / "rangeloc-mav.yaml")
    assert example.link.url.startswith("udpin:127.0.0.1:")
    port = free_udp_port()
    with ServiceProcess(fake_config(port, None), tmp_path) as svc:
        conns = psutil.Process(svc.pid).net_connections(kind="inet")
    bound = {(c.laddr.ip, c.laddr.port) for c in conns if c.type == socket.SOCK_DGRAM}
    check_loopback_only(bound, port)
    with pytest.raises(AssertionError):  # the check can fail: a socket bound to 0.0.0.0 (measured so)
        check_loopback_only({("0.0.0.0", port)}, port)


def check_loopback_only(bound: set[tuple[str, int]], port: int) -> None:
    assert bound == {("127.0.0.1", port)}, bound


def check_no_commands(commands: list[Any], commands_sent: dict[str, int], log: str) -> None:
    """Only the service's own SET_MESSAGE_INTERVAL requests went out, nothing counted as sent, and it
    never engaged."""
    assert all(m.get_type() == "COMMAND_LONG" and m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
               for m in commands), [(m.get_type(), getattr(m, "command", None)) for m in commands]
    assert not {k: v for k, v in commands_sent.items() if v and k != "standoff_limited"}
    assert "-> initialising" not in log and "-> tracking" not in log


def test_nothing_on_the_link_arms_changes_mode_or_sets_the_target(tmp_path: Path) -> None:
    """wait_for_pilot (the default), the vehicle in HOLD: COMMAND_LONG arm / DO_SET_MODE / takeoff,
    COMMAND_INT, SET_MODE and forged target estimates (RL_EST, LANDING_TARGET, FOLLOW_TARGET) sent to
    the service by the autopilot and by a ground station: it sends no command, stays in standby, and
    its estimate comes from ranges only."""
    port = free_udp_port()
    fake = FakeAutopilot(port, target=(60.0, 40.0))
    fake.custom_mode = PX4_HOLD
    fake.armed = False
    forged_target = (-700.0, 800.0)
    n = 20

    def bait(mav: Any, ap: FakeAutopilot) -> list[bytes]:
        t_ms = int(ap.t() * 1000)
        own = [(1, 191), (1, 1), (0, 0)]
        out = []
        for ts, tc in own:
            out.append(pack(mav, mm.arm_command(ts, tc)))
            out.append(pack(mav, mm.offboard_mode_command("px4", ts, tc)))
            out.append(pack(mav, mm.takeoff_command("px4", ts, tc)))
            out.append(pack(mav, mavlink2.MAVLink_command_int_message(
                ts, tc, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0)))
            out.append(pack(mav, mavlink2.MAVLink_set_mode_message(ts, 1, 6 << 16)))
        est = mm.estimate_record(Estimate(time_s=ap.t(), position=forged_target, velocity=(0.0, 0.0),
                                             covariance=np.eye(4),
                                             healthy=True, converged=True))
        out.append(pack(mav, est))
        out.append(pack(mav, mavlink2.MAVLink_landing_target_message(
            t_ms * 1000, 0, 1, 0.0, 0.0, 10.0, 0.0, 0.0, forged_target[0], forged_target[1], -15.0)))
        out.append(pack(mav, mavlink2.MAVLink_follow_target_message(
            t_ms, 0, 0, 0, 0.0, [0, 0, 0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0], [0, 0, 0], 0)))
        return out

    async def attack(ap: FakeAutopilot) -> None:
        await asyncio.sleep(1.0)
        for _ in range(n):
            for mav in (signed_mav(None, 1, 1), signed_mav(None, 255, 190)):
                for frame in bait(mav, ap):
                    ap.send(frame)
            await asyncio.sleep(0.1)

    with ServiceProcess(fake_config(port, tmp_path), tmp_path) as svc:
        _fly(fake, 4.0, extra=attack)
        assert svc.stop() == 0
    s, log = svc.summary(), svc.log()
    commands = [m for _, m in fake.received if m.get_type() in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE")]
    check_no_commands(commands, s["commands_sent"], log)
    # The check can fail: a service that forwarded the link's arm command to the autopilot is rejected.
    with pytest.raises(AssertionError):
        check_no_commands([*commands, mm.arm_command(1, 1)], {**s["commands_sent"], "arm": 1}, log)
    holds = fake.received_of("SET_POSITION_TARGET_LOCAL_NED")
    assert all(abs(m.vx) < 1e-6 and abs(m.vy) < 1e-6 for _, m in holds)  # at most PX4's offered hold
    ests = [mm.decode_estimate_record(r.msg) for r in tlog_records(tmp_path) if r.link_number == LINK_SERVICE]
    ests = [e for e in ests if e is not None]
    assert ests and all(abs(e.position[0] - forged_target[0]) > 300 for e in ests)
    assert s["ranges_accepted"] > 10
