"""The CLI dispatcher: every subcommand resolves to a module with add_arguments/run and --help works."""

import importlib
import subprocess
import sys

import pytest

from rangeloc_mav.cli import COMMANDS, main


@pytest.mark.parametrize("name", sorted(set(COMMANDS) - {"sitl"}))
def test_command_module_has_entry_points(name: str) -> None:
    module = importlib.import_module(COMMANDS[name][0])
    assert callable(module.add_arguments) and callable(module.run)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help_exits_zero(name: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "rangeloc_mav.cli", name, "--help"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "usage:" in proc.stdout


def test_no_command_prints_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out
