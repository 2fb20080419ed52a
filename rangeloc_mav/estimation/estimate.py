"""The target estimate handed from the estimator to guidance and logs."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Estimate:
    """Target state in local NED at `time_s` (the sender's clock).

    covariance is the 4x4 covariance of [north, east, v_north, v_east].
    healthy: the filter's numbers are sane; converged: one filter holds the estimate (not a bank of
    hypotheses), its position 1-sigma is below the configured radius and its ranges fit it.
    range_sigma_m: the range noise 1-sigma the estimator uses now (learned, estimation/noise.py), m.
    target_q: the target model's acceleration noise q the estimate is made with (estimation/
    model_set.py: the configured q or the steadier model's), m^2/s^3.
    """

    time_s: float
    position: tuple[float, float]
    velocity: tuple[float, float]
    covariance: np.ndarray
    healthy: bool = True
    converged: bool = False
    range_sigma_m: float = math.nan
    target_q: float = math.nan

    @property
    def position_sigma_m(self) -> float:
        """sqrt(trace of the position block): a 1-sigma radius, m."""
        return float(np.sqrt(max(self.covariance[0, 0] + self.covariance[1, 1], 0.0)))
