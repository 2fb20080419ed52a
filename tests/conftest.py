"""Fixtures shared by several test modules."""

from __future__ import annotations

import pytest


@pytest.fixture
def single_ekf_prior(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every prior start as one EKF (the batch start), as a prior that initiator.prior_is_nonlinear
    (A0) calls linear gets: for the tests of the single EKF's own mechanisms on wide priors."""
    monkeypatch.setattr("rangeloc_mav.estimation.tracker.prior_is_nonlinear", lambda *_args: False)
