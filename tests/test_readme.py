"""The README's promises that a test can check: two Quickstart commands, a runnable example,
a configuration section that names real keys and links the generated reference."""

import contextlib
import io
import re
from pathlib import Path

from rangeloc_mav.service import config_docs

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def _section(title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## )", README, re.S | re.M)
    assert m, f"README has no '## {title}' section"
    return m.group(1)


def test_quickstart_has_exactly_two_commands_demo_then_tests() -> None:
    blocks = re.findall(r"```bash\n(.*?)```", _section("Quickstart"), re.S)
    commands = [line for line in blocks[0].splitlines() if line.strip()]
    assert len(blocks) == 1 and len(commands) == 2, commands
    assert "rangeloc-mav demo" in commands[0] and "pip install" in commands[0]
    assert "pytest" in commands[1] and "pip install -e '.[test]'" in commands[1]


def test_ci_runs_the_readme_test_command() -> None:
    ci = (Path(__file__).resolve().parents[1] / ".ci" / "run").read_text()
    assert "pip install -q -e '.[test]'" in ci and "python -m pytest -q" in ci


def test_optimal_heading_example_runs_and_prints_what_it_says() -> None:
    section = _section("The guidance law: calling `optimal_heading`")
    code = re.findall(r"```python\n(.*?)```", section, re.S)[0]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README example", "exec"), {})
    assert out.getvalue().strip() == "fly yaw -0.1000 rad"


def test_readme_configuration_names_real_keys_and_links_the_reference() -> None:
    """The README's short configuration table names keys that exist (docs/configuration.md, which
    test_app_config keeps current, has them all) and links the full reference."""
    text = _section("Configuration")
    assert "docs/configuration.md" in text
    keys = {k for k, _, _, _ in config_docs.rows()}
    named = set(re.findall(r"`([a-z_]+(?:\.[a-z_]+)+)`", text))
    assert len(named) >= 10 and named <= keys, named - keys
