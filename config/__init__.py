"""Installed as the package `rangeloc_mav._config` (pyproject.toml, package-dir).

This file only makes config/ a regular package, so a wheel ships the unit template, the example
config and the scenarios, and importlib.resources finds them there and in an editable install
alike (rangeloc_mav/resources.py). The files here stay the only copies.
"""
