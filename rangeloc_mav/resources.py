"""Files of the repository's config/ directory, found the same way in a wheel and a source tree.

pyproject.toml installs config/ as the package `rangeloc_mav._config` (the unit template, the
example config and the scenarios are its package data), so importlib.resources resolves them
inside site-packages for a wheel install and to config/ itself for an editable install.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

CONFIG_PACKAGE = "rangeloc_mav._config"


def config_file(*parts: str) -> Path:
    """config/<parts...> as a file-system path, e.g. config_file("scenarios", "paper.yaml").

    pip installs wheels unpacked, so the resource is a real file and its path can be handed to
    subprocesses and argparse defaults.
    """
    return Path(str(files(CONFIG_PACKAGE).joinpath(*parts)))
