"""LuGre friction (Canudas de Wit et al., IEEE TAC 40(3), 1995): the one implementation.

Used by the plant (sim_target) and by the controller's observers alike. Scalar functions
take and return plain floats (hot loops); `*_array` variants accept numpy arrays.

    dz/dt = v - (|v| / g(v)) z
    Ff    = sigma0 z + sigma1 dz/dt + sigma2 v
    sigma0 g(v) = Fc + (Fs - Fc) exp(-(v/vs)^2)     (times k_neg for v < 0:
                                                     friction.negative_direction_factor)
"""

from __future__ import annotations

import math

import numpy as np

from .params import FrictionParams


class LuGre:
    """LuGre model with fixed parameters. Pure: state z is passed in, never stored."""

    __slots__ = ("sigma0", "sigma1", "sigma2", "fc", "fs", "vs", "k_neg", "_inv_vs2")

    def __init__(self, p: FrictionParams) -> None:
        self.sigma0 = p.sigma0_n_per_m
        self.sigma1 = p.sigma1_ns_per_m
        self.sigma2 = p.sigma2_ns_per_m
        self.fc = p.coulomb_n
        self.fs = p.static_n
        self.vs = p.stribeck_velocity_m_per_s
        self.k_neg = p.negative_direction_factor
        self._inv_vs2 = 1.0 / (self.vs * self.vs)

    def g(self, v: float) -> float:
        """g(v) in metres: the steady-state bristle deflection at velocity v."""
        g = (self.fc + (self.fs - self.fc) * math.exp(-v * v * self._inv_vs2)) / self.sigma0
        return g * self.k_neg if v < 0.0 else g

    def rate(self, v: float) -> float:
        """|v| / g(v), 1/s: the bristle relaxation rate."""
        return abs(v) / self.g(v)

    def z_dot(self, v: float, z: float) -> float:
        return v - abs(v) / self.g(v) * z

    def force(self, v: float, z: float) -> float:
        """Ff, N, for velocity v (m/s) and bristle state z (m)."""
        return self.sigma0 * z + self.sigma1 * self.z_dot(v, z) + self.sigma2 * v

    def steady_state_force(self, v: float) -> float:
        """Stribeck curve: Ff in steady sliding, z = g(v) sign(v)."""
        s = 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)
        return self.sigma0 * self.g(v) * s + self.sigma2 * v

    def z_bound(self) -> float:
        """|z| <= Fs/sigma0 (times the larger direction factor) holds for all time when it
        holds initially."""
        return self.fs * max(1.0, self.k_neg) / self.sigma0

    def step_z(self, v: float, z: float, dt: float, injection: float = 0.0) -> float:
        """Exact update of dz/dt = v - r z + injection over dt with v, r held constant.

        Exponential integration stays stable however large r = |v|/g(v) is (explicit
        Euler does not once r*dt > 2), which matters in the controller's observers.
        """
        r = abs(v) / self.g(v)
        drive = v + injection
        rdt = r * dt
        if rdt < 1e-9:
            return z + drive * dt
        decay = math.exp(-rdt)
        return z * decay + drive / r * (1.0 - decay)

    # --- vectorised ---
    def g_array(self, v: np.ndarray) -> np.ndarray:
        g = (self.fc + (self.fs - self.fc) * np.exp(-v * v * self._inv_vs2)) / self.sigma0
        return np.where(v < 0.0, g * self.k_neg, g)

    def steady_state_force_array(self, v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        return self.sigma0 * self.g_array(v) * np.sign(v) + self.sigma2 * v


def g_array(v: np.ndarray, sigma0: np.ndarray, fc: np.ndarray, fs: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """g(v) for arrays of parameters (batch simulation of many parameter sets)."""
    return (fc + (fs - fc) * np.exp(-(v / vs) ** 2)) / sigma0
