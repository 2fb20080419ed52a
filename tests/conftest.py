"""Fixtures shared by several test modules."""

from __future__ import annotations

import importlib
import multiprocessing
import os
import pkgutil
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor

import pytest
import rangeloc_sim

import rangeloc_mav


def _import_every_project_module() -> None:
    """Hypothesis also draws constants it finds in the loaded local modules, so its examples depend
    on which modules are loaded when it draws them: under pytest-xdist, on whichever tests ran on
    that worker before. Every collected test module is imported at collection; loading every module
    of the app and the stub too makes the examples depend only on which test files were collected,
    not on which tests ran first: the same in each worker and serially (tests/test_guidance_law.py
    counts its covered geometries)."""
    for package in (rangeloc_mav, rangeloc_sim):
        for module in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
            importlib.import_module(module.name)


_import_every_project_module()


@pytest.fixture
def single_ekf_prior(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every prior start as one EKF (the batch start), as a prior that initiator.prior_is_nonlinear
    (A0) calls linear gets: for the tests of the single EKF's own mechanisms on wide priors."""
    monkeypatch.setattr("rangeloc_mav.estimation.tracker.prior_is_nonlinear", lambda *_args: False)


@pytest.fixture(scope="session")
def process_pool() -> Iterator[ProcessPoolExecutor]:
    """One pool of every core for the Monte Carlo tests (run_monte_carlo(executor=...),
    run_campaign(executor=...), pool.map over seeds): the figures are the same as flown serially,
    in about half the time on two cores. Spawned workers, not forked: the test process may by then
    hold threads (MAVSDK's gRPC) whose locks a fork would copy. A monkeypatch does not reach them,
    so a test that patches the core flies in-process."""
    with ProcessPoolExecutor(os.cpu_count() or 2, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield pool
