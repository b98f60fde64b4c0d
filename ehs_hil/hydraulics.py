"""Orifice flow law shared by the plant and the controller's valve inversion."""

from __future__ import annotations

import math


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
