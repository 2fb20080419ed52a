"""External tools a README promise depends on (helpers, no tests here).

Where a tool is missing, a check that needs it cannot run. On a developer's machine that is a skip
(with the reason); in CI (`CI=true`, set by .ci/run, which installs what is needed) it is a failure:
a promise must not turn into a skip there without anyone noticing.
"""

from __future__ import annotations

import os

import pytest

__all__ = ["in_ci", "require_tool"]


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def require_tool(available: bool, what: str, install: str) -> None:
    """Skip (fail in CI) unless `available`; `what` names the tool and its promise, `install` how."""
    if available:
        return
    message = f"{what} is not available ({install})"
    if in_ci():
        pytest.fail(f"CI: {message}: the check it backs would not run", pytrace=False)
    pytest.skip(message)
