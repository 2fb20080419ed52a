"""The configuration reference, generated from the config dataclasses (type, default, unit, meaning).

    python -m rangeloc_mav.service.config_docs --write    # docs/configuration.md

The meaning and unit come from each field's trailing comment in rangeloc_mav/config.py, so the
reference cannot drift from the code (a test compares the file with this output).
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import typing
from typing import Any

from rangeloc_mav.config import INFINITE_MEANS, AppConfig


def _comments(cls: type) -> dict[str, str]:
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        for line in inspect.getsource(klass).splitlines():
            m = re.match(r"\s+(\w+): [^=]+=.*?#\s*(.*)$", line)
            if m:
                out[m.group(1)] = m.group(2).strip()
    return out


def _type(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return " \\| ".join(repr(a) for a in args)
    if args and type(None) in args:
        return " or ".join(_type(a) for a in args if a is not type(None)) + " or null"
    if origin is tuple:
        return "list[" + ", ".join(_type(a) for a in args if a is not Ellipsis) + "]"
    return getattr(tp, "__name__", str(tp))


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def rows(cls: type = AppConfig, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(dotted key, type, default, meaning) for every leaf field, depth first."""
    hints = typing.get_type_hints(cls)
    notes = _comments(cls)
    out: list[tuple[str, str, str, str]] = []
    experts = getattr(cls, "EXPERT", frozenset())
    for f in dataclasses.fields(cls):
        if f.name in experts:  # constants, not configuration (docs/estimator.md)
            continue
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out += rows(tp, key + ".")  # type: ignore[arg-type]
            continue
        d = _default(f)
        default = "null" if d is None else (str(d).lower() if isinstance(d, bool) else repr(d))
        note = notes.get(f.name, "")
        if key in INFINITE_MEANS:  # the one place that says what .inf means (config.py)
            note = f"{note} (.inf: {INFINITE_MEANS[key]})"
        out.append((key, _type(tp), default, note))
    return out


def render(heading: str = "#") -> str:
    """The reference as Markdown; `heading` is the top level's marker (sections get one more #)."""
    lines = [
        f"{heading} Configuration reference",
        "",
        "`rangeloc-mav run --config FILE` reads one YAML file (example: `config/rangeloc-mav.yaml`).",
        "Every key is optional. An unknown key, a wrong type or an impossible value stops the service",
        "with one line naming the dotted key and exit code 2 (the systemd unit does not restart on 2).",
        "Units are SI (m, s, m/s, rad, rad/s) unless the meaning says otherwise. Every number must be",
        "finite (YAML `.inf` is refused) except where the meaning says what `.inf` means; a file over",
        "1 MiB, not UTF-8 or nested too deeply is refused whole.",
        "",
        "Generated from the dataclasses in `rangeloc_mav/config.py` by",
        "`python -m rangeloc_mav.service.config_docs --write`; do not edit by hand.",
        "",
    ]
    section = None
    for key, tp, default, meaning in rows():
        top = key.split(".")[0] if "." in key else ""
        if top != section:
            section = top
            lines += ["", f"{heading}# `{top}`" if top else f"{heading}# top level", "",
                      "| key | type | default | meaning |", "|---|---|---|---|"]
        lines.append(f"| `{key}` | {tp} | `{default}` | {meaning.replace('|', '/')} |")
    return "\n".join(lines).replace("\n\n\n", "\n\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    import sys
    from pathlib import Path

    args = sys.argv[1:] if argv is None else argv
    if args != ["--write"]:
        print(render(), end="")
        return 0
    root = Path(__file__).resolve().parents[2]
    (root / "docs" / "configuration.md").write_text(render())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
