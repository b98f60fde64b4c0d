"""Discrete linear filters used by the controller: reference prefilter and velocity observer.

Both are LTI systems discretised exactly (zero-order hold, matrix exponential computed
once with numpy); `update` runs on plain floats so a call costs a few microseconds.
"""

from __future__ import annotations

import numpy as np


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a Taylor series (small matrices)."""
    a = np.asarray(a, dtype=float)
    norm = np.linalg.norm(a, ord=np.inf)
    squarings = max(0, int(np.ceil(np.log2(norm))) + 1) if norm > 0.5 else 0
    scaled = a / (2.0**squarings)
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for i in range(1, 20):
        term = term @ scaled / i
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of dx/dt = A x + B u."""
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a
    big[:n, n:] = b
    e = expm(big * dt)
    return e[:n, :n], e[:n, n:]


class Prefilter:
    """Third-order critically damped reference prefilter, pole at -p (rad/s).

    Gives xd, dxd/dt, d2xd/dt2 with bounded derivatives from any raw setpoint (a step
    included), as the compensator needs (equations.md section 3). Unity DC gain.
    """

    __slots__ = ("_ad", "_bd", "_p", "xd", "vd", "ad", "jd")

    def __init__(self, pole_rad_per_s: float, dt_s: float) -> None:
        p = float(pole_rad_per_s)
        self._p = p
        a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-(p**3), -3.0 * p * p, -3.0 * p]])
        b = np.array([[0.0], [0.0], [p**3]])
        ad, bd = zoh(a, b, dt_s)
        self._ad = tuple(tuple(float(v) for v in row) for row in ad)
        self._bd = tuple(float(v) for v in bd[:, 0])
        self.reset(0.0)

    def reset(self, position_m: float) -> None:
        self.xd, self.vd, self.ad, self.jd = float(position_m), 0.0, 0.0, 0.0

    def update(self, setpoint_m: float) -> tuple[float, float, float]:
        """Advance one period with the raw setpoint held; returns (xd, dxd, d2xd) after it.

        The jerk d3xd/dt3 at that instant (setpoint still held) is left in `jd`.
        """
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = self._ad
        b0, b1, b2 = self._bd
        x, v, a = self.xd, self.vd, self.ad
        self.xd = a00 * x + a01 * v + a02 * a + b0 * setpoint_m
        self.vd = a10 * x + a11 * v + a12 * a + b1 * setpoint_m
        self.ad = a20 * x + a21 * v + a22 * a + b2 * setpoint_m
        p = self._p
        self.jd = p * p * p * (setpoint_m - self.xd) - 3.0 * p * p * self.vd - 3.0 * p * self.ad
        return self.xd, self.vd, self.ad


class VelocityObserver:
    """Extended-state observer of position, velocity and lumped disturbance acceleration.

    Model: dx/dt = v, dv/dt = F/m + d, dd/dt = 0, with F the measured hydraulic force
    (from the chamber pressures) and d everything else (friction, load) per unit mass.
    Only position is measured: a real encoder gives no velocity. With the known force as
    input, a constant friction force leaves no velocity bias (a kinematic alpha-beta
    filter would lag by 2a/w during acceleration). Poles: triple at -w (rad/s),
    discretised exactly for the control period; predictor-corrector form so the estimate
    uses the newest sample.
    """

    __slots__ = ("_phi", "_gam", "_gain", "x", "v", "d", "_inv_m")

    def __init__(self, bandwidth_rad_per_s: float, dt_s: float, mass_kg: float) -> None:
        w = float(bandwidth_rad_per_s)
        a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
        b = np.array([[0.0], [1.0], [0.0]])
        phi, gam = zoh(a, b, dt_s)
        # Discrete current-estimator gain placing the error poles at exp(-w dt) (triple):
        # error dynamics e+ = (I - L C) Phi e. Solve by Ackermann on (Phi^T, (C Phi)^T).
        lam = float(np.exp(-w * dt_s))
        c = np.array([[1.0, 0.0, 0.0]])
        desired = np.poly([lam, lam, lam])  # z^3 + c1 z^2 + c2 z + c3
        phi_t = phi.T
        obs = np.vstack([c @ phi, c @ phi @ phi, c @ phi @ phi @ phi])  # observability of (Phi, C Phi)
        char = (
            np.linalg.matrix_power(phi, 3)
            + desired[1] * np.linalg.matrix_power(phi, 2)
            + desired[2] * phi
            + desired[3] * np.eye(3)
        )
        # For the current estimator, L = char(Phi) * O^-1 * [0 0 1]^T with O = [C Phi; C Phi^2; C Phi^3].
        gain = char @ np.linalg.solve(obs, np.array([0.0, 0.0, 1.0]))
        del phi_t
        self._phi = tuple(tuple(float(v) for v in row) for row in phi)
        self._gam = tuple(float(v) for v in gam[:, 0])
        self._gain = tuple(float(v) for v in gain)
        self._inv_m = 1.0 / float(mass_kg)
        self.reset(0.0)

    def reset(self, position_m: float) -> None:
        self.x, self.v, self.d = float(position_m), 0.0, 0.0

    def update(self, position_m: float, force_n: float) -> float:
        """Correct with the new position sample, then predict one period ahead with force_n.

        Returns the velocity estimate at the sample instant (m/s).
        """
        l0, l1, l2 = self._gain
        # Correction of the prediction made last period.
        err = position_m - self.x
        self.x += l0 * err
        self.v += l1 * err
        self.d += l2 * err
        v_now = self.v
        # Prediction to the next sample with the force held.
        (p00, p01, p02), (p10, p11, p12), _ = self._phi
        g0, g1, _ = self._gam
        acc = force_n * self._inv_m
        x, v, d = self.x, self.v, self.d
        self.x = p00 * x + p01 * v + p02 * d + g0 * acc
        self.v = p10 * x + p11 * v + p12 * d + g1 * acc
        # d is constant in the model.
        return v_now
