"""Noise-shaping (first-order sigma-delta) quantiser for an integer setpoint. Pure.

    y[k] = round(u[k] + e[k-1]),   e[k] = u[k] + e[k-1] - y[k]

The quantisation error E(z) = (1 - z^-1) Q(z): shaped to high frequencies, where the
valve-cylinder (an integrator) does not pass it, and the running sum of the error stays
within +-0.5 count, so the mean command follows the controller's to within 0.5 / N counts
over any N periods. Saturated at [lo, hi]; while saturated the error is not carried (no
wind-up). With `shaping=False` it is plain rounding (the comparison case).
"""
from __future__ import annotations

import math

__all__ = ["NoiseShaper"]


class NoiseShaper:
    def __init__(self, lo: int = -32768, hi: int = 32767, shaping: bool = True) -> None:
        self.lo, self.hi, self.shaping = int(lo), int(hi), bool(shaping)
        self._e = 0.0

    def reset(self) -> None:
        self._e = 0.0

    def __call__(self, u_counts: float) -> int:
        if not math.isfinite(u_counts):
            self._e = 0.0
            return 0
        w = u_counts + self._e if self.shaping else u_counts
        y = math.floor(w + 0.5)
        if y > self.hi:
            y, self._e = self.hi, 0.0
        elif y < self.lo:
            y, self._e = self.lo, 0.0
        elif self.shaping:
            self._e = w - y
        return int(y)
