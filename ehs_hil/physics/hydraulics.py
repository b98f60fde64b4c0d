"""Orifice flow law shared by the plant and the controller's valve inversion (scalar, and
elementwise over numpy arrays for the batch plant and batch controllers)."""

from __future__ import annotations

import math

import numpy as np


def regularised_sqrt(dp: float, dp_lam: float, inv_sqrt_lam: float) -> float:
    """sign(dp)*sqrt(|dp|), laminar (cubic, C1-continuous) for |dp| < dp_lam.

    Inside the laminar band f(dp) = dp/sqrt(dp_lam) * (1.25 - 0.25 (dp/dp_lam)^2): equal in
    value and slope to sqrt at the edge, odd, and finite-slope at zero (a plain sqrt has an
    infinite slope there, which no fixed-step integrator survives). A reversed pressure
    drop gives reversed flow, never NaN.
    """
    if dp >= dp_lam:
        return math.sqrt(dp)
    if dp <= -dp_lam:
        return -math.sqrt(-dp)
    r = dp / dp_lam
    return dp * inv_sqrt_lam * (1.25 - 0.25 * r * r)


_min_reduce = np.minimum.reduce


def regularised_sqrt_array(dp: np.ndarray, dp_lam, inv_sqrt_lam, dp_lam_max: float | None = None) -> np.ndarray:
    """ehs_hil.physics.hydraulics.regularised_sqrt elementwise (same branches, same rounding).

    sign(dp) sqrt|dp| outside the laminar band (copysign of sqrt|dp| is exactly the scalar
    `-sqrt(-dp)` for dp <= -dp_lam), the cubic inside it; `dp_lam`, `inv_sqrt_lam`
    broadcast against dp. With `dp_lam_max` (the largest dp_lam) given, the common case of
    every drop above every laminar band costs one reduction and one sqrt.
    """
    if dp_lam_max is not None and _min_reduce(dp, axis=None) >= dp_lam_max:
        return np.sqrt(dp)
    adp = np.abs(dp)
    out = np.copysign(np.sqrt(adp), dp)
    lam = adp < dp_lam
    if lam.any():
        r = dp / dp_lam
        out = np.where(lam, dp * inv_sqrt_lam * (1.25 - 0.25 * r * r), out)
    return out
