"""config/rangeloc-mav.service: `systemd-analyze verify` and the directives the service relies on.

`systemd-analyze verify` checks that ExecStart's binary exists and is executable, and the
template's /usr/local/bin/rangeloc-mav does not exist here. So we verify what install-service
would install: the template rendered by install.render_unit with ExecStart pointing at the
rangeloc-mav executable of this very environment. Unknown keys and unparsable values are only
warnings for verify (exit status 0), so its output must also be free of lines about our unit.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from rangeloc_mav.service.install import InstallError, default_unit_source, find_executable, render_unit
from tests.tools import require_tool

UNIT = Path(__file__).resolve().parents[1] / "config" / "rangeloc-mav.service"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")


@pytest.fixture
def systemd_analyze() -> str:
    """The systemd-analyze binary; a skip where it is missing, a failure in CI (tests/tools.py)."""
    require_tool(SYSTEMD_ANALYZE is not None, "systemd-analyze (the unit-file checks)",
                 ".ci/run installs the systemd package")
    assert SYSTEMD_ANALYZE is not None
    return SYSTEMD_ANALYZE


needs_systemd_analyze = pytest.mark.usefixtures("systemd_analyze")


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """section -> key -> values in order (keys may repeat)."""
    sections: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    section = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, _, value = line.partition("=")
        sections[section][key.strip()].append(value.strip())
    return sections


def _executable() -> Path:
    try:
        return find_executable()
    except InstallError:  # not installed with its console script: any real executable will do
        return Path(sys.executable)


def verify(unit_file: Path) -> tuple[int, list[str]]:
    """Run systemd-analyze verify; return its status and the output lines about unit_file."""
    env = {**os.environ, "SYSTEMD_LOG_COLOR": "0", "SYSTEMD_PAGER": "cat"}
    proc = subprocess.run(
        [SYSTEMD_ANALYZE, "verify", "--man=no", str(unit_file)],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    output = (proc.stdout + proc.stderr).splitlines()
    # Lines about host units (multi-user.target and friends) are not ours to judge.
    ours = [line for line in output if unit_file.name in line or str(unit_file.parent) in line]
    return proc.returncode, ours


def _rendered(tmp_path: Path, text: str | None = None) -> Path:
    path = tmp_path / "rangeloc-mav.service"
    path.write_text(render_unit(text if text is not None else UNIT.read_text(), _executable()))
    return path


def test_template_is_the_one_install_service_uses() -> None:
    assert default_unit_source() == UNIT


@needs_systemd_analyze
def test_systemd_analyze_verify_is_clean(tmp_path: Path) -> None:
    rc, ours = verify(_rendered(tmp_path))
    assert rc == 0, ours
    assert ours == []


@needs_systemd_analyze
def test_verify_check_catches_a_broken_unit(tmp_path: Path) -> None:
    # The check above must be able to fail: a misspelt key and a bad value are reported.
    broken = UNIT.read_text().replace("Restart=on-failure", "Restart=sometimes\nWatchdogSecs=5s")
    _, ours = verify(_rendered(tmp_path, broken))
    assert any("WatchdogSecs" in line for line in ours), ours
    assert any("sometimes" in line for line in ours), ours
    # And a missing ExecStart binary is an error (why the template is rendered first).
    missing = tmp_path / "missing" / "rangeloc-mav.service"
    missing.parent.mkdir()
    missing.write_text(render_unit(UNIT.read_text(), tmp_path / "no-such-binary"))
    rc, ours = verify(missing)
    assert rc != 0


@needs_systemd_analyze
def test_sandboxing_exposure_stays_low(tmp_path: Path) -> None:
    unit = _rendered(tmp_path)
    proc = subprocess.run(
        [SYSTEMD_ANALYZE, "security", "--offline=yes", "--threshold=25", "--no-pager", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    no_offline = "--offline" in proc.stderr and ("unrecognized" in proc.stderr or "Unknown" in proc.stderr)
    require_tool(not no_offline, "systemd-analyze security --offline (the sandboxing exposure check)",
                 "systemd >= 250")
    summary = [line for line in proc.stdout.splitlines() if "Overall exposure" in line]
    assert proc.returncode == 0, summary or proc.stderr  # exposure 2.5 or less out of 10


def test_required_directives() -> None:
    unit = parse_unit(UNIT.read_text())
    u, s, i = unit["Unit"], unit["Service"], unit["Install"]
    assert "network-online.target" in u["After"][0].split()
    assert "network-online.target" in u["Wants"][0].split()
    expected = {
        "Type": "notify",
        "NotifyAccess": "main",
        "Restart": "on-failure",
        "RestartPreventExitStatus": "2",
        "User": "rangeloc",
        "Group": "rangeloc",
        "SupplementaryGroups": "dialout",
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "StateDirectory": "rangeloc-mav",
        "LogsDirectory": "rangeloc-mav",
        "KillSignal": "SIGTERM",
        "TimeoutStopSec": "5",
        "DevicePolicy": "closed",
    }
    for key, value in expected.items():
        assert s[key] == [value], key
    assert s["WatchdogSec"] and s["RestartSec"]
    # Writable: only the state and log directories.
    assert sorted(" ".join(s["ReadWritePaths"]).split()) == ["/var/lib/rangeloc-mav", "/var/log/rangeloc-mav"]
    assert s["ExecStart"] == ["/usr/local/bin/rangeloc-mav run --config /etc/rangeloc-mav/config.yaml"]
    serial = {v.split()[0] for v in s["DeviceAllow"]}
    assert {"char-ttyS", "char-ttyAMA", "char-ttyUSB", "char-ttyACM"} <= serial
    assert all(v.split()[1] == "rw" for v in s["DeviceAllow"])
    # PrivateUsers would unmap dialout, PrivateDevices would hide the serial ports,
    # PrivateNetwork would cut the UDP link: none of them may creep in.
    for key in ("PrivateUsers", "PrivateDevices", "PrivateNetwork"):
        assert key not in s, key
    assert i["WantedBy"] == ["multi-user.target"]
