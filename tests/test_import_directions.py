"""Which way the imports run, read from the source (ast), so a test fails when an arrow turns round.

- The shell (service/, mavlink/) imports neither the tools (evaluation/) nor the world (rangeloc_sim):
  the demo, which starts the stub and plots, is a tool and lives in evaluation/.
- The configuration (config.py) and the URL grammar it checks links with (link_url.py) import no I/O
  module: not mavlink/ (the transports), not service/, not asyncio or sockets.
- The functional core (guidance/, estimation/, localiser.py) imports nothing of the shell, the tools
  or the world either.
- The world (sim/, rangeloc_sim) never imports rangeloc_mav: it is an independent check of the app.

Every import counts, also one inside a function (a lazy import is still a dependency).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "rangeloc_mav"

SHELL_MUST_NOT = ("rangeloc_mav.evaluation", "rangeloc_sim")
IO_MODULES = ("rangeloc_mav.mavlink", "rangeloc_mav.service", "rangeloc_mav.evaluation", "rangeloc_sim",
              "pymavlink", "mavsdk", "asyncio", "socket", "selectors", "subprocess")
CORE_MUST_NOT = ("rangeloc_mav.mavlink", "rangeloc_mav.service", "rangeloc_mav.evaluation", "rangeloc_sim")


def module_name(path: Path) -> str:
    """rangeloc_mav/service/app.py -> rangeloc_mav.service.app; sim/x.py -> rangeloc_sim.x."""
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[0] == "sim":
        parts[0] = "rangeloc_sim"
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module `source` (the module `module`) imports, as absolute dotted names.

    `from a.b import c` yields a.b and a.b.c (c may be a module); relative imports are resolved.
    """
    out: set[str] = set()
    package = module.split(".") if is_package else module.split(".")[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{alias.name}" for alias in node.names if alias.name != "*")
    return out


def forbidden(imported: set[str], prefixes: tuple[str, ...]) -> list[str]:
    return sorted(m for m in imported for p in prefixes if m == p or m.startswith(p + "."))


def files(*rel: str) -> list[Path]:
    out: list[Path] = []
    for r in rel:
        p = ROOT / r
        out.extend(sorted(p.rglob("*.py")) if p.is_dir() else [p])
    return out


def violations(paths: list[Path], prefixes: tuple[str, ...]) -> dict[str, list[str]]:
    bad = {}
    for path in paths:
        imported = imports_of(path.read_text(), module_name(path), path.name == "__init__.py")
        hits = forbidden(imported, prefixes)
        if hits:
            bad[str(path.relative_to(ROOT))] = hits
    return bad


def test_the_checker_sees_lazy_relative_and_from_imports() -> None:
    src = (
        "import os\n"
        "def f():\n"
        "    from rangeloc_mav.evaluation.tlog_plot import plot_tlog\n"
        "    from ..evaluation import demo\n"
        "    import rangeloc_sim.testing\n"
        "from . import supervisor\n"
    )
    got = imports_of(src, "rangeloc_mav.service.app")
    assert {"rangeloc_mav.evaluation.tlog_plot", "rangeloc_mav.evaluation.demo", "rangeloc_sim.testing",
            "rangeloc_mav.service.supervisor", "os"} <= got
    assert forbidden(got, SHELL_MUST_NOT) == ["rangeloc_mav.evaluation", "rangeloc_mav.evaluation.demo",
                                              "rangeloc_mav.evaluation.tlog_plot",
                                              "rangeloc_mav.evaluation.tlog_plot.plot_tlog",
                                              "rangeloc_sim.testing"]
    assert forbidden({"rangeloc_mav.evaluations_x", "asyncio_extra"}, IO_MODULES) == []


@pytest.mark.parametrize(("where", "paths", "prefixes"), [
    ("service/ and mavlink/ (the shell)",
     files("rangeloc_mav/service", "rangeloc_mav/mavlink"), SHELL_MUST_NOT),
    ("config.py and link_url.py", files("rangeloc_mav/config.py", "rangeloc_mav/link_url.py"), IO_MODULES),
    ("guidance/, estimation/, localiser.py (the core)",
     files("rangeloc_mav/guidance", "rangeloc_mav/estimation", "rangeloc_mav/localiser.py"), CORE_MUST_NOT),
    ("sim/ (the world)", files("sim"), ("rangeloc_mav",)),
])  # fmt: skip
def test_imports_run_the_right_way(where: str, paths: list[Path], prefixes: tuple[str, ...]) -> None:
    assert paths, where
    assert violations(paths, prefixes) == {}, f"{where} must not import {', '.join(prefixes)}"


def test_the_demo_is_a_tool_and_the_url_grammar_is_pure() -> None:
    assert not (PKG / "service" / "demo.py").exists()
    assert (PKG / "evaluation" / "demo.py").is_file()
    transport = imports_of((PKG / "mavlink" / "transport.py").read_text(), "rangeloc_mav.mavlink.transport")
    assert "rangeloc_mav.link_url" in transport  # one grammar, re-exported by the transports
