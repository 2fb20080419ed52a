"""install-service into a temporary root: files land under tmp, systemctl is never run."""

from __future__ import annotations

import argparse
import re
import stat
from pathlib import Path

import pytest

from rangeloc_mav.service import install
from rangeloc_mav.service.install import (
    CONFIG_PATH,
    SERVICE_NAME,
    UNIT_PATH,
    InstallError,
    check_executable_visible,
    default_unit_source,
    install_service,
    render_unit,
)

CONFIG = b"link:\n  url: udpin:127.0.0.1:14540\n"


class Recorder:
    def __init__(self) -> None:
        self.calls: list[list[str]] = []

    def __call__(self, cmd) -> None:
        self.calls.append(list(cmd))


@pytest.fixture
def sources(tmp_path: Path) -> tuple[Path, Path]:
    config = tmp_path / "src" / "config.yaml"
    config.parent.mkdir()
    config.write_bytes(CONFIG)
    exe = tmp_path / "src" / "rangeloc-mav"
    exe.write_text("#!/usr/bin/python3\n")
    exe.chmod(0o755)
    return config, exe


def _install(root: Path, config: Path | None, exe: Path, **kw) -> tuple[list[str], Recorder]:
    runner = Recorder()
    steps = install_service(
        config, default_unit_source(), root=root, executable=exe, runner=runner, check_visible=False, **kw
    )
    return steps, runner


def test_installs_config_unit_and_wants_link_under_root(tmp_path: Path, sources: tuple[Path, Path]) -> None:
    config, exe = sources
    root = tmp_path / "root"
    steps, runner = _install(root, config, exe)
    assert runner.calls == []  # never useradd/systemctl outside the live root
    installed = root / CONFIG_PATH.lstrip("/")
    assert installed.read_bytes() == CONFIG
    assert stat.S_IMODE(installed.stat().st_mode) == 0o640  # holds link details: not world-readable
    unit = (root / UNIT_PATH.lstrip("/")).read_text()
    exec_lines = [line for line in unit.splitlines() if line.startswith("ExecStart=")]
    assert exec_lines == [f"ExecStart={exe} run --config {CONFIG_PATH}"]
    assert "Type=notify" in unit  # the rest of the template is intact
    wants = root / "etc/systemd/system/multi-user.target.wants" / SERVICE_NAME
    assert wants.is_symlink() and str(wants.readlink()) == UNIT_PATH
    sysusers = (root / "etc/sysusers.d/rangeloc-mav.conf").read_text()
    assert "u rangeloc " in sysusers and "m rangeloc dialout" in sysusers
    assert any("skip systemctl" in s for s in steps)
    assert not any(s.startswith("run ") for s in steps)


def test_no_enable_makes_no_wants_link(tmp_path: Path, sources: tuple[Path, Path]) -> None:
    config, exe = sources
    _install(tmp_path / "root", config, exe, enable=False)
    assert not (tmp_path / "root/etc/systemd/system/multi-user.target.wants").exists()


def test_existing_config_is_kept_unless_force(tmp_path: Path, sources: tuple[Path, Path]) -> None:
    config, exe = sources
    root = tmp_path / "root"
    installed = root / CONFIG_PATH.lstrip("/")
    installed.parent.mkdir(parents=True)
    installed.write_bytes(b"tuned: true\n")
    steps, _ = _install(root, config, exe)
    assert installed.read_bytes() == b"tuned: true\n"
    assert any("use --force" in s for s in steps)
    steps, _ = _install(root, config, exe, force=True)
    assert installed.read_bytes() == CONFIG
    assert any(s.startswith(f"overwrite {installed}") for s in steps)
    steps, _ = _install(root, config, exe)
    assert any("identical" in s for s in steps)


def test_without_config_keeps_installed_one_or_fails(tmp_path: Path, sources: tuple[Path, Path]) -> None:
    _, exe = sources
    with pytest.raises(InstallError, match="--config"):
        _install(tmp_path / "empty-root", None, exe)
    root = tmp_path / "root"
    (root / "etc/rangeloc-mav").mkdir(parents=True)
    (root / CONFIG_PATH.lstrip("/")).write_bytes(b"x: 1\n")
    steps, _ = _install(root, None, exe)
    assert any(s.startswith("keep existing") for s in steps)


def test_dry_run_lists_the_same_steps_and_changes_nothing(tmp_path: Path, sources: tuple[Path, Path]) -> None:
    config, exe = sources
    dry_steps, runner = _install(tmp_path / "dry", config, exe, dry_run=True)
    assert runner.calls == []
    assert not (tmp_path / "dry").exists()
    real_steps, _ = _install(tmp_path / "real", config, exe)
    real, dry = str(tmp_path / "real"), str(tmp_path / "dry")
    assert [s.replace(real, dry) for s in real_steps] == dry_steps


def test_dry_run_on_the_live_root_lists_useradd_and_systemctl_but_runs_nothing(
    sources: tuple[Path, Path],
) -> None:
    config, exe = sources
    steps, runner = _install(Path("/"), config, exe, dry_run=True)
    assert runner.calls == []
    assert "run systemctl daemon-reload" in steps
    assert f"run systemctl enable {SERVICE_NAME}" in steps
    user_steps = [s for s in steps if "useradd" in s or "usermod" in s or "exists and is in" in s]
    assert len(user_steps) == 1
    if "useradd" in user_steps[0]:
        assert "--system" in user_steps[0] and "--groups dialout" in user_steps[0]


def test_executable_hidden_by_the_sandbox_is_refused(tmp_path: Path) -> None:
    in_tmp = tmp_path / "rangeloc-mav"
    in_tmp.write_text("#!/usr/bin/python3\n")
    with pytest.raises(InstallError, match="ProtectHome"):
        check_executable_visible(in_tmp)
    with pytest.raises(InstallError, match="ProtectHome"):
        install_service(None, default_unit_source(), root=tmp_path / "r", executable=in_tmp)


def test_shebang_interpreter_under_home_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # tmp itself is hidden too; narrow the list so only the shebang can trip the check.
    monkeypatch.setattr(install, "_HIDDEN_PREFIXES", ("/home/",))
    exe = tmp_path / "rangeloc-mav"
    exe.write_text("#!/usr/bin/python3\n")
    check_executable_visible(exe)
    exe.write_text("#!/home/pi/.venv/bin/python\n")
    with pytest.raises(InstallError, match=re.escape("/home/pi/.venv/bin/python")):
        check_executable_visible(exe)


def test_render_unit_rewrites_exactly_one_exec_start() -> None:
    text = "[Service]\nExecStart=/old run\nUser=rangeloc\n"
    assert render_unit(text, "/opt/a b/rangeloc-mav").splitlines()[1] == (
        f"ExecStart='/opt/a b/rangeloc-mav' run --config {CONFIG_PATH}"
    )
    with pytest.raises(InstallError):
        render_unit("[Service]\nUser=x\n", "/x")
    with pytest.raises(InstallError):
        render_unit("[Service]\nExecStart=/a\nExecStart=/b\n", "/x")


def _args(**kw) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    install.add_arguments(parser)
    argv: list[str] = []
    for key, value in kw.items():
        flag = "--" + key.replace("_", "-")
        argv += [flag] if value is True else [flag, str(value)]
    return parser.parse_args(argv)


def test_run_prints_steps_and_returns_0(
    tmp_path: Path, sources: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    monkeypatch.setattr(install, "_HIDDEN_PREFIXES", ("/nonexistent/",))
    config, exe = sources
    root = tmp_path / "root"
    assert install.run(_args(config=config, executable=exe, root=root, dry_run=True)) == 0
    out = capsys.readouterr().out
    assert f"would: write {root / UNIT_PATH.lstrip('/')}" in out
    assert not root.exists()
    assert install.run(_args(config=config, executable=exe, root=root)) == 0
    assert (root / UNIT_PATH.lstrip("/")).exists()


@pytest.mark.parametrize(("text", "named"), [
    ("link: [unclosed\n", "not valid YAML"),
    # the service's own check, not only the YAML syntax: a file with a typo installed fine, and the
    # service then exited 2 at boot and stayed down (found by a fresh user's walk, 2026-12-25)
    ("guidance:\n  sped: 8\n", "guidance.sped"),
])
def test_run_rejects_a_bad_config_with_status_2(tmp_path: Path, sources: tuple[Path, Path], capsys,
                                               text: str, named: str) -> None:
    _, exe = sources
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    assert install.run(_args(config=bad, executable=exe, root=tmp_path / "root")) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "root").exists()


def test_run_reports_install_errors_with_status_1(tmp_path: Path, sources: tuple[Path, Path], capsys) -> None:
    config, exe = sources  # exe is under /tmp: hidden from the service
    assert install.run(_args(config=config, executable=exe, root=tmp_path / "root")) == 1
    assert "ProtectHome" in capsys.readouterr().err


def test_an_image_built_with_root_gets_a_config_the_service_can_read_at_boot(
        tmp_path: Path, sources: tuple[Path, Path]) -> None:
    """--root writes the config before the rangeloc group exists (sysusers.d makes it at boot), so it
    cannot chown it: root:root 0640 is a config the service, User=rangeloc, cannot read, and it would
    exit 2 at its first start (found by a fresh user's walk through the docs, 2026-12-25). The real
    systemd-sysusers and systemd-tmpfiles, run on the image as its first boot runs them, give it
    the group."""
    import shutil
    import subprocess

    if not (shutil.which("systemd-sysusers") and shutil.which("systemd-tmpfiles")):
        pytest.skip("systemd-sysusers / systemd-tmpfiles not installed")
    config, exe = sources
    root = tmp_path / "root"
    _install(root, config, exe)
    installed = root / CONFIG_PATH.lstrip("/")
    tmpfiles = root / install.TMPFILES_PATH.lstrip("/")
    assert f"z {CONFIG_PATH} 0640 root rangeloc -" in tmpfiles.read_text()
    (root / "etc/group").touch()
    (root / "etc/passwd").touch()
    subprocess.run(["systemd-sysusers", f"--root={root}"], check=True, capture_output=True)
    image_gid = next(int(line.split(":")[2]) for line in (root / "etc/group").read_text().splitlines()
                     if line.startswith("rangeloc:"))
    subprocess.run(["systemd-tmpfiles", f"--root={root}", "--create", str(tmpfiles)], check=True,
                   capture_output=True)
    st = installed.stat()
    assert (st.st_uid, st.st_gid, stat.S_IMODE(st.st_mode)) == (0, image_gid, 0o640)
