"""docs/failure-behaviour.md's tables of faults name real tests, and its "Each row's test can fail"
says for each one what broken input or mutant it rejects (or that none was run)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = (ROOT / "docs" / "failure-behaviour.md").read_text()


def _section(title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## )", DOC, re.S | re.M)
    assert m, f"docs/failure-behaviour.md has no '## {title}' section"
    return m.group(1)


def _named_tests(text: str) -> set[str]:
    rows = [ln for ln in text.splitlines() if ln.startswith("|") and "test_" in ln]
    names = set()
    for row in rows:
        for code in re.findall(r"`([^`]*test_[^`]*)`", row.split("|")[-2]):  # the row's test column
            name = code.split("::")[-1].split("[")[0]
            if name.startswith("test_"):
                names.add(name)
    return names


def test_every_failure_row_names_a_defined_test_with_its_mutant_listed() -> None:
    named = _named_tests(_section("What the service does"))
    assert len(named) >= 20, named
    defined = {m for f in (ROOT / "tests").glob("test_*.py")
               for m in re.findall(r"^(?:async )?def (test_\w+)", f.read_text(), re.M)}
    assert named <= defined, sorted(named - defined)
    mutants = _section("Each row's test can fail")
    assert {n for n in named if n not in mutants} == set(), "no mutant listed for them"


def test_the_check_can_fail() -> None:
    assert _named_tests("| fault | does | `test_no_such_test_anywhere` |") == {"test_no_such_test_anywhere"}
