"""`rangeloc-mav install-service`: system user, /etc config, the systemd unit, enable.

    sudo /opt/rangeloc-mav/venv/bin/rangeloc-mav install-service --config my-config.yaml

Steps (each one returned as a line, printed by the CLI; nothing is done with --dry-run):
  1. the `rangeloc` system user, in group `dialout` (serial ports), created if missing; a
     sysusers.d entry is also written so an image built with --root gets the user at first boot;
  2. the config at /etc/rangeloc-mav/config.yaml, root:rangeloc 0640 -- an existing one is kept
     unless --force; a tmpfiles.d entry sets that owner at every boot (an image built with --root
     has no rangeloc group to chown to yet);
  3. the unit at /etc/systemd/system/rangeloc-mav.service with ExecStart pointing at this
     installation's `rangeloc-mav` executable;
  4. `systemctl daemon-reload` and `systemctl enable rangeloc-mav.service`.
Users, ownership and systemctl are only touched when root is "/" (not for --root DIR).

The unit has ProtectHome=yes and PrivateTmp=yes, so an executable (or the Python interpreter in
its shebang) under /home, /root, /run/user or /tmp would be invisible to the service: that is
refused here rather than discovered as a failing service.
"""

from __future__ import annotations

import argparse
import contextlib
import grp
import os
import pwd
import re
import shlex
import shutil
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from rangeloc_mav.resources import config_file

SERVICE_NAME = "rangeloc-mav.service"
SERVICE_USER = "rangeloc"
SERIAL_GROUP = "dialout"
CONFIG_PATH = "/etc/rangeloc-mav/config.yaml"
UNIT_PATH = f"/etc/systemd/system/{SERVICE_NAME}"
SYSUSERS_PATH = "/etc/sysusers.d/rangeloc-mav.conf"
TMPFILES_PATH = "/etc/tmpfiles.d/rangeloc-mav.conf"
STATE_DIR = "/var/lib/rangeloc-mav"
EXECUTABLE_NAME = "rangeloc-mav"

# Hidden from the service by ProtectHome=yes / PrivateTmp=yes.
_HIDDEN_PREFIXES = ("/home/", "/root/", "/run/user/", "/tmp/", "/var/tmp/")

SYSUSERS_CONF = f"""\
# rangeloc-mav service account (systemd-sysusers(8)); serial ports belong to {SERIAL_GROUP}.
u {SERVICE_USER} - "rangeloc-mav service" {STATE_DIR} /usr/sbin/nologin
m {SERVICE_USER} {SERIAL_GROUP}
"""

# The config's owner and mode, set again at every boot (systemd-tmpfiles(8), after sysusers): an
# image built with --root has no rangeloc group when the file is written, so it cannot be chowned
# then, and a root:root 0640 config is one the service cannot read.
TMPFILES_CONF = f"""\
# rangeloc-mav: the service reads its config, other users do not (systemd-tmpfiles(8)).
z {CONFIG_PATH} 0640 root {SERVICE_USER} -
"""

Runner = Callable[[Sequence[str]], object]


class InstallError(RuntimeError):
    """Something the user must fix before the service can be installed."""


def default_unit_source() -> Path:
    """The package's unit template: config/rangeloc-mav.service, shipped in the wheel as package data."""
    return config_file(SERVICE_NAME)


def find_executable() -> Path:
    """The `rangeloc-mav` executable of the running installation, as an absolute path.

    Prefer the script that is running (sys.argv[0]): under sudo, PATH is reset and
    shutil.which could find a different installation. Then the one beside sys.executable
    (same venv), then PATH.
    """
    argv0 = Path(sys.argv[0]) if sys.argv and sys.argv[0] else None
    candidates: list[Path] = []
    if argv0 is not None and argv0.name == EXECUTABLE_NAME:
        candidates.append(argv0.absolute())
    candidates.append(Path(sys.executable).parent / EXECUTABLE_NAME)
    found = shutil.which(EXECUTABLE_NAME)
    if found:
        candidates.append(Path(found).absolute())
    for path in candidates:
        if path.is_file() and os.access(path, os.X_OK):
            return path
    raise InstallError(
        f"cannot find the {EXECUTABLE_NAME} executable; pass --executable /path/to/{EXECUTABLE_NAME}"
    )


def check_executable_visible(executable: Path) -> None:
    """Refuse an executable (or its shebang interpreter) hidden by the unit's sandboxing."""
    paths = [executable.absolute(), executable.resolve()]
    try:
        with executable.open("rb") as f:
            first = f.readline(512)
    except OSError:
        first = b""
    if first.startswith(b"#!"):
        words = first[2:].decode(errors="replace").split()
        if words:
            paths += [Path(words[0]), Path(words[0]).resolve()]
    for path in paths:
        if str(path).startswith(_HIDDEN_PREFIXES):
            raise InstallError(
                f"{path} is under a directory the service cannot see (ProtectHome=yes, PrivateTmp=yes); "
                f"install into a system location, e.g. python3 -m venv /opt/rangeloc-mav/venv && "
                f"/opt/rangeloc-mav/venv/bin/pip install /path/to/rangeloc-mav (the source tree; "
                f"see docs/service.md)"
            )


def render_unit(unit_text: str, executable: str | Path, config_path: str = CONFIG_PATH) -> str:
    """The unit with ExecStart pointing at `executable` and `config_path`."""
    exec_start = f"ExecStart={shlex.quote(str(executable))} run --config {shlex.quote(config_path)}"
    rendered, count = re.subn(r"(?m)^ExecStart=.*$", lambda _m: exec_start, unit_text)
    if count != 1:
        raise InstallError(f"the unit template must have exactly one ExecStart= line, found {count}")
    return rendered


def _under(root: Path, absolute: str) -> Path:
    return root / absolute.lstrip("/")


def _user_exists(name: str) -> bool:
    try:
        pwd.getpwnam(name)
    except KeyError:
        return False
    return True


def _group_exists(name: str) -> bool:
    try:
        grp.getgrnam(name)
    except KeyError:
        return False
    return True


def _in_group(user: str, group: str) -> bool:
    try:
        g = grp.getgrnam(group)
    except KeyError:
        return False
    return user in g.gr_mem or pwd.getpwnam(user).pw_gid == g.gr_gid


def _run(cmd: Sequence[str]) -> None:
    subprocess.run(list(cmd), check=True)


def install_service(
    config_src: str | Path | None,
    unit_src: str | Path | None = None,
    *,
    root: str | Path = "/",
    dry_run: bool = False,
    enable: bool = True,
    force: bool = False,
    executable: str | Path | None = None,
    runner: Runner = _run,
    check_visible: bool = True,
) -> list[str]:
    """Install the service; return the steps taken (or, with dry_run, that would be taken).

    config_src None keeps an existing installed config (and fails if there is none).
    `runner` executes useradd/usermod/systemctl; it is never called unless root is "/" and
    not dry_run. check_visible=False skips the ProtectHome/PrivateTmp check (tests only).
    """
    root_path = Path(root)
    live = root_path.resolve() == Path("/")
    steps: list[str] = []

    exe = Path(executable) if executable is not None else find_executable()
    if not exe.is_absolute():
        raise InstallError(f"the executable path must be absolute: {exe}")
    if check_visible:
        check_executable_visible(exe)
    unit_path = Path(unit_src) if unit_src is not None else default_unit_source()
    try:
        unit_text = render_unit(unit_path.read_text(), exe)
    except OSError as exc:
        raise InstallError(
            f"cannot read the unit template {unit_path}: {exc.strerror}; pass --unit"
        ) from None

    config_dst = _under(root_path, CONFIG_PATH)
    config_text: bytes | None = None
    if config_src is not None:
        try:
            config_text = Path(config_src).read_bytes()
        except OSError as exc:
            raise InstallError(f"cannot read {config_src}: {exc.strerror}") from None
    elif not config_dst.exists():
        raise InstallError(f"no config installed at {config_dst}; pass --config FILE")

    def do(description: str, action: Callable[[], object] | None = None) -> None:
        steps.append(description)
        if action is not None and not dry_run:
            action()

    # 1. the service account
    sysusers_dst = _under(root_path, SYSUSERS_PATH)
    do(f"write {sysusers_dst}", lambda: _write(sysusers_dst, SYSUSERS_CONF.encode(), 0o644))
    if live:
        if not _user_exists(SERVICE_USER):
            # --user-group fails if a group of that name is left over: reuse it then.
            group = ["--gid", SERVICE_USER] if _group_exists(SERVICE_USER) else ["--user-group"]
            cmd = [
                "useradd", "--system", *group, "--groups", SERIAL_GROUP,
                "--home-dir", STATE_DIR, "--no-create-home", "--shell", "/usr/sbin/nologin",
                SERVICE_USER,
            ]  # fmt: skip
            do("run " + shlex.join(cmd), lambda: runner(cmd))
        elif not _in_group(SERVICE_USER, SERIAL_GROUP):
            cmd = ["usermod", "--append", "--groups", SERIAL_GROUP, SERVICE_USER]
            do("run " + shlex.join(cmd), lambda: runner(cmd))
        else:
            steps.append(f"user {SERVICE_USER} exists and is in {SERIAL_GROUP}")
    else:
        steps.append(
            f"skip creating user {SERVICE_USER} (root is {root_path}; sysusers.d creates it at boot)"
        )

    tmpfiles_dst = _under(root_path, TMPFILES_PATH)
    do(f"write {tmpfiles_dst}", lambda: _write(tmpfiles_dst, TMPFILES_CONF.encode(), 0o644))

    # 2. the config: never clobber a tuned config without --force
    if config_text is None:
        steps.append(f"keep existing {config_dst}")
    elif config_dst.exists() and not force:
        if config_dst.read_bytes() == config_text:
            steps.append(f"keep existing {config_dst} (identical)")
        else:
            steps.append(f"keep existing {config_dst} (differs from {config_src}; use --force to overwrite)")
    else:
        verb = "overwrite" if config_dst.exists() else "write"
        # root:rangeloc 0640 -- the service reads it, other users do not. Under --root the group
        # is made at boot: the tmpfiles.d line above sets the owner then.
        do(f"{verb} {config_dst} from {config_src}", lambda: _write(config_dst, config_text, 0o640, live))

    # 3. the unit
    unit_dst = _under(root_path, UNIT_PATH)
    do(f"write {unit_dst} (ExecStart={exe})", lambda: _write(unit_dst, unit_text.encode(), 0o644))

    # 4. systemd
    if live:
        do("run systemctl daemon-reload", lambda: runner(["systemctl", "daemon-reload"]))
        if enable:
            do(f"run systemctl enable {SERVICE_NAME}", lambda: runner(["systemctl", "enable", SERVICE_NAME]))
    else:
        steps.append(f"skip systemctl (root is {root_path})")
        if enable:
            # What `systemctl enable` would do for WantedBy=multi-user.target, done offline.
            link = _under(root_path, f"/etc/systemd/system/multi-user.target.wants/{SERVICE_NAME}")
            do(f"link {link} -> {UNIT_PATH}", lambda: _symlink(link, UNIT_PATH))
    return steps


def _write(path: Path, data: bytes, mode: int, chown_to_service: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.chmod(tmp, mode)
    if chown_to_service:
        # No such group (yet): leave it root-owned, still readable by root.
        with contextlib.suppress(KeyError):
            os.chown(tmp, 0, grp.getgrnam(SERVICE_USER).gr_gid)
    os.replace(tmp, path)  # atomic: never a half-written config or unit


def _symlink(link: Path, target: str) -> None:
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(target)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help=f"config to install as {CONFIG_PATH}")
    parser.add_argument("--unit", metavar="FILE", help="unit template (default: the package's own)")
    parser.add_argument("--executable", metavar="PATH", help="rangeloc-mav executable for ExecStart")
    parser.add_argument(
        "--root", metavar="DIR", default="/", help="install into DIR (an image); no systemctl"
    )
    parser.add_argument("--dry-run", action="store_true", help="print the steps, change nothing")
    parser.add_argument("--force", action="store_true", help="overwrite an existing, different config")
    parser.add_argument("--no-enable", dest="enable", action="store_false", help="do not enable at boot")


def run(args: argparse.Namespace) -> int:
    live = Path(args.root).resolve() == Path("/")
    if live and not args.dry_run and os.geteuid() != 0:
        print("install-service: run as root (sudo), or use --dry-run / --root DIR", file=sys.stderr)
        return 1
    if args.config is not None:
        from rangeloc_mav.config import ConfigError, load_app_config

        try:
            # the service's own check (YAML, every key, type and bound): an error here beats a
            # service that exits 2 at boot and stays down
            load_app_config(args.config)
        except ConfigError as exc:
            print(f"install-service: {exc}", file=sys.stderr)
            return 2
    try:
        steps = install_service(
            args.config,
            args.unit,
            root=args.root,
            dry_run=args.dry_run,
            enable=args.enable,
            force=args.force,
            executable=args.executable,
        )
    except InstallError as exc:
        print(f"install-service: {exc}", file=sys.stderr)
        return 1
    except subprocess.CalledProcessError as exc:
        print(f"install-service: {shlex.join(exc.cmd)} failed with status {exc.returncode}", file=sys.stderr)
        return 1
    prefix = "would: " if args.dry_run else ""
    for step in steps:
        print(prefix + step)
    if live and not args.dry_run:
        print(f"start it with: systemctl start {SERVICE_NAME}; logs: journalctl -u {SERVICE_NAME} -f")
    return 0
