"""The range model, in one place: a radio measures the slant (3-D) distance; the state is horizontal.

The target's state is [north, east, v_north, v_east]; its down coordinate d_t is not estimated but
configured (`estimator.target_altitude`, +- `estimator.target_altitude_sigma`). The filters see the
observer as a `Geometry` (north, east, height), height = d_t - d_o the observer's height above the
target (0 is the paper's plane, where the range is the horizontal distance):

    (R1) h(x) = sqrt((n - n_o)^2 + (e - e_o)^2 + height^2)
    (R2) H = dh/dx = [(n - n_o) / h, (e - e_o) / h, 0, 0]
         |H| = r_h / h: a slant range carries (r_h / h)^2 of the horizontal information
    (R3) R = sigma_r^2 + (height / z)^2 sigma_alt^2
         the target's altitude error moves the range by (height / h) per metre (dh/dd_t); folded
         into the noise (with the measured z for h, so every hypothesis of a bank sees one R)
    (R4) d2h/dp2 = (I - g g^T) / h,  g = H[:2]  (the Hessian of (R1) in the horizontal position):
         curvature 1/h across the line of sight (tangent t), (height / h)^2 / h along it (radial u)
    (R5) ring radius of a range z: r_h = sqrt(max(z^2 - height^2, 0))

In the plane (height 0) every function here returns, to the last bit, what the 2-D model did:
hypot(r_h, 0.0) is r_h exactly, and every height term is multiplied by an exact 0.
"""

from __future__ import annotations

import math

import numpy as np

# (north, east, height): the observer's horizontal position (m, local NED) and its height above the
# target (m, d_target - d_observer; positive when the observer is above the target)
Geometry = tuple[float, float, float]


def geometry(observer_ned: tuple[float, float, float], target_down: float) -> Geometry:
    """The filters' view of an observer at NED (north, east, down) over a target at `target_down`."""
    return (float(observer_ned[0]), float(observer_ned[1]), float(target_down) - float(observer_ned[2]))


def slant_range(dn: float, de: float, height: float) -> float:
    """(R1) for a target dn, de (m) from the observer horizontally."""
    return math.hypot(math.hypot(dn, de), height)


def slant_ranges(dn: np.ndarray, de: np.ndarray, height: float | np.ndarray) -> np.ndarray:
    """(R1), vectorised."""
    return np.hypot(np.hypot(dn, de), height)


def range_sigma(sigma_r: float, z: float, height: float, sigma_alt: float) -> float:
    """(R3) as a 1-sigma (m): the range noise with the target altitude's uncertainty folded in."""
    if height == 0.0 or sigma_alt == 0.0:
        return sigma_r
    c = min(abs(height) / max(z, 1e-9), 1.0)  # dh/dd_t = height / h <= 1
    return math.sqrt(sigma_r * sigma_r + (c * sigma_alt) ** 2)


def horizontal_distance(z: float, height: float) -> float:
    """(R5): the horizontal distance at which a 3-D distance z is reached from `height` above (0 when
    z <= height: anywhere below is within z)."""
    return math.sqrt(max(z * z - height * height, 0.0))


def ring_radius(z: float, sigma: float, height: float) -> tuple[float, float]:
    """(R5) horizontal radius and its 1-sigma for a range z +- sigma from `height` above the target.

    The +-2 sigma range interval maps to a horizontal interval [lo, hi]; its centre and a quarter of
    its width are returned (in the plane: z and sigma exactly). A range shorter than the height (the
    target right below, or a noisy reading) gives lo = 0 and a ring of radius ~ sqrt(z sigma), never
    a NaN; a radius or a sigma below `sigma` is raised to it.
    """
    if height == 0.0:
        return z, sigma
    h2 = height * height
    lo = math.sqrt(max(max(z - 2.0 * sigma, 0.0) ** 2 - h2, 0.0))
    hi = math.sqrt(max((z + 2.0 * sigma) ** 2 - h2, 0.0))
    return max(0.5 * (lo + hi), sigma), max(0.25 * (hi - lo), sigma)


def second_order_terms(dn: float, de: float, height: float, p: np.ndarray) -> tuple[float, float]:
    """(R4): (bias, variance) of the range's second-order terms at a target dn, de from the observer
    with horizontal position covariance p[:2, :2]: 1/2 tr(Hess P) and 1/2 tr(Hess P Hess P)
    (Gaussian second-order filter, Bar-Shalom et al. sec. 10.3.3).

    With t the horizontal unit tangent, u the unit radial and c = (height / h)^2:
        Hess = (t t^T + c u u^T) / h
        tr(Hess P) = (vt + c vr) / h,   tr((Hess P)^2) = (vt^2 + 2 c x^2 + c^2 vr^2) / h^2
    vt = t^T P t, vr = u^T P u, x = t^T P u. Right above or below (r_h = 0) Hess = I / h for any u.
    """
    rh = math.hypot(dn, de)
    h = math.hypot(rh, height)
    if rh < 1e-12:
        un, ue = 1.0, 0.0
    else:
        un, ue = dn / rh, de / rh
    p00, p01, p11 = float(p[0, 0]), float(p[0, 1]), float(p[1, 1])
    vt = ue * ue * p00 - 2.0 * un * ue * p01 + un * un * p11  # t^T P t, t = (-ue, un)
    if height == 0.0:  # the plane: the 2-D filter's terms, bit for bit
        return 0.5 * vt / h, 0.5 * (vt / h) ** 2
    c = (height / h) ** 2
    vr = un * un * p00 + 2.0 * un * ue * p01 + ue * ue * p11  # u^T P u
    x = -ue * un * p00 + (un * un - ue * ue) * p01 + ue * un * p11  # t^T P u
    return 0.5 * (vt + c * vr) / h, 0.5 * ((vt / h) ** 2 + (2.0 * c * x * x + c * c * vr * vr) / (h * h))
