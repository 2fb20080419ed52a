"""Range measurements as the estimator sees them: SI units, the sender's clock."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class RangeMeasurement:
    """One range to the target.

    time_s: the sender's clock (time_boot_ms / 1000 for MAVLink), never arrival time.
    range_m: measured distance observer-target, m.
    sigma_m: 1-sigma noise of this reading, m, or None to use the configured default.
    source: where it came from (for logs), e.g. "sys1/comp158/id7".
    """

    time_s: float
    range_m: float
    sigma_m: float | None = None
    source: str = ""


@dataclass(frozen=True, slots=True)
class Rejection:
    """Why a measurement was not used. `nis` is set for gating rejections."""

    time_s: float
    reason: str
    value: float
    nis: float | None = None


def check_range(m: RangeMeasurement, min_range_m: float = 0.0, max_range_m: float = math.inf) -> str | None:
    """Return the reason a measurement is not a measurement, or None when it is usable."""
    if not math.isfinite(m.time_s):
        return "time not finite"
    if not math.isfinite(m.range_m):
        return "range not finite"
    if m.range_m <= 0.0:
        return "range not positive"
    if m.range_m < min_range_m:
        return "range below sensor minimum"
    if m.range_m > max_range_m:
        return "range above sensor maximum"
    if m.sigma_m is not None and not (math.isfinite(m.sigma_m) and m.sigma_m > 0.0):
        return "sigma not positive and finite"
    return None
