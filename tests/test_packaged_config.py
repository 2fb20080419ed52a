"""config/ as package data (`rangeloc_mav._config`): what install-service, demo, bench and campaign read.

pyproject.toml installs config/ as the package rangeloc_mav._config, so a wheel carries the unit
template, the example config, the scenarios and the campaigns. These tests check that the lookups go through
importlib.resources (not a path relative to the source tree), that the packaged unit is byte for
byte config/rangeloc-mav.service, and (slow) that a wheel built from this tree contains it and
that install-service works from the unpacked wheel, where no config/ directory exists.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from importlib.metadata import PackageNotFoundError, version
from importlib.resources import files
from importlib.util import find_spec
from pathlib import Path

import pytest

from rangeloc_mav.evaluation import bench, campaign_command, demo
from rangeloc_mav.resources import CONFIG_PACKAGE, config_file
from rangeloc_mav.service.install import SERVICE_NAME, default_unit_source

REPO = Path(__file__).resolve().parents[1]
CONFIG_DIR = REPO / "config"
UNIT = CONFIG_DIR / SERVICE_NAME
EXECUTABLE = "/opt/rangeloc-mav/venv/bin/rangeloc-mav"  # need not exist: only rendered into ExecStart

# Run where only the installed files are importable: print the unit the default lookup finds, then
# install into an image root. argv: config, root.
_INSTALL_SCRIPT = f"""
import sys
from rangeloc_mav.cli import main
from rangeloc_mav.service.install import default_unit_source
print(default_unit_source())
sys.exit(main(["install-service", "--config", sys.argv[1], "--root", sys.argv[2],
               "--executable", {EXECUTABLE!r}, "--no-enable"]))
"""


def test_packaged_unit_is_the_config_unit() -> None:
    packaged = files(CONFIG_PACKAGE).joinpath(SERVICE_NAME)
    assert packaged.read_bytes() == UNIT.read_bytes()
    assert default_unit_source().read_bytes() == UNIT.read_bytes()


def test_default_lookups_go_through_importlib_resources() -> None:
    root = files(CONFIG_PACKAGE)
    assert default_unit_source() == Path(str(root.joinpath(SERVICE_NAME)))
    # the demo flies the real geometry (slant ranges from 15 m); the bench's offline figure the paper's
    scenario, example = root.joinpath("scenarios", "ring-start.yaml"), root.joinpath("rangeloc-mav.yaml")
    assert (Path(str(scenario)), Path(str(example))) == (demo.DEFAULT_SCENARIO, demo.DEFAULT_CONFIG)
    assert Path(str(root.joinpath("scenarios", "paper.yaml"))) == bench.PAPER_SCENARIO
    assert Path(str(root.joinpath("campaigns", "multicopter.yaml"))) == campaign_command.DEFAULT_SPEC
    for path in (default_unit_source(), demo.DEFAULT_SCENARIO, demo.DEFAULT_CONFIG, bench.PAPER_SCENARIO,
                 campaign_command.DEFAULT_SPEC):
        assert path.is_file(), path


def test_every_config_file_is_reachable_as_a_resource() -> None:
    shipped = sorted(
        p.relative_to(CONFIG_DIR) for p in CONFIG_DIR.rglob("*") if p.suffix in (".service", ".yaml")
    )
    assert Path(SERVICE_NAME) in shipped and Path("scenarios", "paper.yaml") in shipped
    assert Path("campaigns", "multicopter.yaml") in shipped
    for rel in shipped:
        assert config_file(*rel.parts).read_bytes() == (CONFIG_DIR / rel).read_bytes(), rel


def _install_from(site: Path, tmp_path: Path) -> tuple[str, Path]:
    """Run install-service with only `site` providing rangeloc_mav; return (unit found, root)."""
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("link:\n  url: udpin:127.0.0.1:14540\n")
    root = tmp_path / "img"
    env = {**os.environ, "PYTHONPATH": str(site)}
    proc = subprocess.run(
        [sys.executable, "-c", _INSTALL_SCRIPT, str(cfg), str(root)],
        capture_output=True, text=True, timeout=60, cwd=tmp_path, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout.splitlines()[0], root


def _check_installed_unit(found: str, site: Path, root: Path) -> None:
    assert Path(found) == site / "rangeloc_mav" / "_config" / SERVICE_NAME
    assert not (site / "config").exists()  # no source tree beside the package
    unit = (root / "etc/systemd/system" / SERVICE_NAME).read_text()
    assert f"ExecStart={EXECUTABLE} run --config /etc/rangeloc-mav/config.yaml" in unit.splitlines()
    template = [line for line in UNIT.read_text().splitlines() if not line.startswith("ExecStart=")]
    assert [line for line in unit.splitlines() if not line.startswith("ExecStart=")] == template


def test_install_service_from_a_wheel_layout_without_source_tree(tmp_path: Path) -> None:
    # The layout pyproject.toml gives a wheel: config/ inside the package as rangeloc_mav/_config.
    site = tmp_path / "site"
    ignore = shutil.ignore_patterns("__pycache__")
    shutil.copytree(REPO / "rangeloc_mav", site / "rangeloc_mav", ignore=ignore)
    shutil.copytree(CONFIG_DIR, site / "rangeloc_mav" / "_config", ignore=ignore)
    found, root = _install_from(site, tmp_path)
    _check_installed_unit(found, site, root)


def _no_isolation_possible() -> bool:
    """The running environment satisfies [build-system] requires (setuptools>=68, wheel)."""
    try:
        major, minor = (int(x) for x in version("setuptools").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return False
    # setuptools 70.1 has bdist_wheel itself; before that it needs the wheel package.
    return (major, minor) >= (68, 0) and ((major, minor) >= (70, 1) or find_spec("wheel") is not None)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_built_wheel_ships_the_unit_and_install_service_finds_it(tmp_path: Path) -> None:
    # Build from a copy, so no build/ directory appears in the working tree.
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "build")
    for name in ("rangeloc_mav", "sim", "config"):
        shutil.copytree(REPO / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    # Without the build requirements here, pip fetches them from the package index (build isolation).
    isolation = ["--no-build-isolation"] if _no_isolation_possible() else []
    dist = tmp_path / "dist"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "-w", str(dist), str(src)],
        capture_output=True, text=True, timeout=170,
    )  # fmt: skip
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    (wheel,) = dist.glob("rangeloc_mav-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        assert z.read(f"rangeloc_mav/_config/{SERVICE_NAME}") == UNIT.read_bytes()
        for rel in ("rangeloc-mav.yaml", "scenarios/paper.yaml", "campaigns/multicopter.yaml"):
            assert z.read(f"rangeloc_mav/_config/{rel}") == (CONFIG_DIR / rel).read_bytes()
        assert not any(n.startswith("config/") for n in names)
        site = tmp_path / "site"
        z.extractall(site)  # what pip does with a pure-Python wheel
    found, root = _install_from(site, tmp_path)
    _check_installed_unit(found, site, root)
