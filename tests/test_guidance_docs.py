"""The example in docs/guidance.md runs and prints what the text says."""

from __future__ import annotations

import contextlib
import io
import math
import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "guidance.md"


def test_docs_example_runs() -> None:
    text = DOC.read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.DOTALL)
    assert blocks, "docs/guidance.md has no python example"
    code = blocks[0]
    assert len(code.strip().splitlines()) <= 5
    out = io.StringIO()
    ns: dict[str, object] = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(DOC), "exec"), ns)
    heading = ns["heading"]
    assert isinstance(heading, float) and -math.pi < heading <= math.pi
    assert abs(heading) <= 1.0 * 0.1 + 1e-12  # the example's turn limit
    assert out.getvalue().strip() == "fly yaw -0.1000 rad"
