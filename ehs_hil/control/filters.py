"""Discrete linear filters used by the controller: reference prefilter and velocity observer.

Both are LTI systems discretised exactly (zero-order hold, matrix exponential computed
once with numpy); `update` runs on plain floats so a call costs a few microseconds.
"""

from __future__ import annotations

import math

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


RAMP_RATE_TOLERANCE = 0.25  # |step_k - step_k-1| <= this * |step_k|: a ramp


def ramp_increment(setpoint_m: float, previous_m: float, before_m: float) -> float:
    """The raw setpoint's increment of this period if it moved by the same amount (within
    RAMP_RATE_TOLERANCE) over the last two periods -- a ramp, as a setpoint stream sends it --
    else 0. One test for every ramp detector of the laws (the prefilter's rate feedforward,
    the slow-ramp design's schedule, the move/rest schedule)."""
    d1, d0 = setpoint_m - previous_m, previous_m - before_m
    return d1 if d1 != 0.0 and abs(d1 - d0) <= RAMP_RATE_TOLERANCE * abs(d1) else 0.0


class Prefilter:
    """Critically damped reference prefilter of order 3 or 4, all poles at -p (rad/s).

    Gives xd, dxd/dt, d2xd/dt2 (and the jerk) with bounded derivatives from any raw
    setpoint, a step included, as the compensator needs (docs/equations.md section 3). Unity DC
    gain, no overshoot. Order 4 (the default) also makes the jerk continuous: the force
    demand then starts from zero rate instead of jumping, so the valve command does not
    swing from sample to sample after a step.

    With `accel_limit_m_per_s2` > 0 the reference stays feasible for large moves: when the
    raw setpoint changes, the pole for the move is latched at
    p_move = min(p, sqrt(a_max / (c A))), A = |setpoint - xd| the distance still to go and
    c the peak acceleration of the unit-pole step response (0.131 for order 4), so the
    step's peak acceleration c p^2 A stays below a_max. Small steps and ramps keep p.
    With `jerk_limit_m_per_s3` the same for the jerk: p_move <= (j_max / (c_j A))^(1/3),
    c_j = 0.168 for order 4 (the force rate m * jerk the valve must deliver).

    With `rate_feedforward` the filter tracks a ramp without its steady lag n/p (n the
    order): when the raw setpoint moved by the same amount (within RAMP_RATE_TOLERANCE) over the
    last two periods -- a ramp of slope s, as a setpoint stream sends it -- the filter's input
    is the setpoint plus (n/p - T/2) s: xd is then on the sampled ramp at the samples (the
    held setpoint's half-period lead T s / 2 taken out too). A linear type-2 prefilter would
    have to overshoot every
    step (the area between a step response and its target is the velocity lag); this one
    keeps the step response of the plain filter, since a step is never two equal moves.
    """

    __slots__ = ("_ad", "_bd", "_a_last", "_gain", "_order", "_state", "xd", "vd", "ad", "jd",
                 "_p", "_dt", "_amax", "_c", "_cache", "_p_now", "_last_sp", "_rate_ff", "_sp1",
                 "_sp2", "_fresh", "_jmax", "_cj", "ramp", "ramp_rate")


    def __init__(self, pole_rad_per_s: float, dt_s: float, order: int = 4, accel_limit_m_per_s2: float = 0.0,
                 rate_feedforward: bool = False, jerk_limit_m_per_s3: float = 0.0) -> None:
        if order not in (3, 4):
            raise ValueError("prefilter order must be 3 or 4")
        self._order = order
        self._p = float(pole_rad_per_s)
        self._dt = float(dt_s)
        self._amax = float(accel_limit_m_per_s2)
        self._jmax = float(jerk_limit_m_per_s3)
        self._rate_ff = bool(rate_feedforward)
        self._cache: dict = {}
        self._set_pole(self._p)
        self._c = self._unit_peak_accel() if self._amax > 0.0 else 0.0
        self._cj = self._unit_peak_jerk() if self._jmax > 0.0 else 0.0
        self.reset(0.0)

    def _set_pole(self, p: float) -> None:
        m = self._cache.get(p)
        if m is None:
            order = self._order
            coeffs = np.poly([-p] * order)[1:]  # s^n + c1 s^(n-1) + ... + cn (companion form of p^n/(s+p)^n)
            a = np.zeros((order, order))
            a[:-1, 1:] = np.eye(order - 1)
            a[-1, :] = -coeffs[::-1]
            b = np.zeros((order, 1))
            b[-1, 0] = p**order
            ad, bd = zoh(a, b, self._dt)
            m = self._cache[p] = (
                tuple(tuple(float(v) for v in row) for row in ad),
                tuple(float(v) for v in bd[:, 0]),
                tuple(float(v) for v in a[-1, :]),
                p**order,
            )
        self._ad, self._bd, self._a_last, self._gain = m
        self._p_now = p

    def _unit_peak_accel(self) -> float:
        """Peak |d2xd/dt2| of the unit step response over p^2 (order 4: 0.131; order 3: 0.212)."""
        u = np.linspace(0.0, 12.0, 24001)
        if self._order == 4:  # d/dt of the impulse response p^4 t^3 e^{-pt} / 6, in units of p^2
            acc = np.exp(-u) * (3.0 * u**2 - u**3) / 6.0
        else:  # p^3 t^2 e^{-pt} / 2
            acc = np.exp(-u) * (2.0 * u - u**2) / 2.0
        return float(np.max(np.abs(acc)))

    def _unit_peak_jerk(self) -> float:
        """Peak |d3xd/dt3| of the unit step response over p^3 (order 4: 0.168; order 3: 1)."""
        u = np.linspace(0.0, 12.0, 24001)
        if self._order == 4:  # d2/dt2 of p^4 t^3 e^{-pt} / 6, in units of p^3
            jerk = np.exp(-u) * (6.0 * u - 6.0 * u**2 + u**3) / 6.0
        else:  # d/dt of p^3 (2 t - p t^2) e^{-pt} / 2
            jerk = np.exp(-u) * (2.0 - 4.0 * u + u**2) / 2.0
        return float(np.max(np.abs(jerk)))

    @property
    def pole_rad_per_s(self) -> float:
        """The pole in use (the latched move pole with an acceleration limit)."""
        return self._p_now

    def reset(self, position_m: float) -> None:
        self._state = [float(position_m)] + [0.0] * (self._order - 1)
        self.xd, self.vd, self.ad, self.jd = float(position_m), 0.0, 0.0, 0.0
        self._last_sp = float(position_m)
        self._sp1 = self._sp2 = float(position_m)
        self._fresh = 2  # periods before the setpoint history is the caller's
        self.ramp = False  # the last update's setpoint was a ramp (the rate feedforward applied)
        self.ramp_rate = 0.0  # ... and its slope (m/s), 0 when not a ramp
        if self._p_now != self._p:
            self._set_pole(self._p)

    def update(self, setpoint_m: float) -> tuple[float, float, float]:
        """Advance one period with the raw setpoint held; returns (xd, dxd, d2xd) after it.

        The jerk d3xd/dt3 at that instant (setpoint still held) is left in `jd`.
        """
        if (self._amax > 0.0 or self._jmax > 0.0) and setpoint_m != self._last_sp:
            self._last_sp = setpoint_m
            dist = abs(setpoint_m - self._state[0])
            p = self._p
            p_move = p
            den = self._c * dist
            if self._amax > 0.0 and den > 0.0:  # (a denormal distance underflows to 0 here)
                p_move = math.sqrt(self._amax / den)
            den = self._cj * dist
            if self._jmax > 0.0 and den > 0.0:
                p_move = min(p_move, (self._jmax / den) ** (1.0 / 3.0))
            if p_move < p:
                p = float(np.round(p_move, 0)) or 1.0  # whole rad/s: a small cache
            if p != self._p_now:
                self._set_pole(p)
        r = setpoint_m
        self.ramp = False
        self.ramp_rate = 0.0
        if self._rate_ff:
            if self._fresh > 0:
                self._fresh -= 1
            else:
                d1 = ramp_increment(setpoint_m, self._sp1, self._sp2)
                if d1 != 0.0:
                    # n/p - T/2: the continuous filter's lag less the held input's half-period
                    # lead, so xd is on the ramp at the samples (n/p alone left xd T s / 2
                    # ahead: 5 nm at 0.01 mm/s, which a tuned PID beat by lagging its xd).
                    r = setpoint_m + (self._order / self._p_now - 0.5 * self._dt) * d1 / self._dt
                    self.ramp = True
                    self.ramp_rate = d1 / self._dt
            self._sp2, self._sp1 = self._sp1, setpoint_m
        st = self._state
        new = [sum(a * x for a, x in zip(row, st)) + b * r for row, b in zip(self._ad, self._bd)]
        self._state = new
        self.xd, self.vd, self.ad = new[0], new[1], new[2]
        if self._order == 4:
            self.jd = new[3]
        else:  # jerk from the state equation: p^3 (r - x) - 3 p^2 v - 3 p a
            self.jd = sum(a * x for a, x in zip(self._a_last, new)) + self._gain * r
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


class SpoolLead:
    """Partial compensation of a first-order spool lag: (tau s + 1) / (alpha tau s + 1).

    The command is chosen so the modelled spool ends the period where a spool of time
    constant alpha*tau would: sp(T) = o + (sp0 - o) e_a with e_a = exp(-T/(alpha tau)),
    which gives u = (o (1 - e_a) + sp0 (e_a - e)) / (1 - e), e = exp(-T/tau). Its gain on
    the new opening is (1 - e_a)/(1 - e) <= about 1/alpha, where the exact inversion
    (alpha -> 0) multiplies it by 1/(1 - e) (3.5x at tau = 3 ms, T = 1 ms) and amplifies
    every error of the modelled tau. alpha = 1 or tau = 0: identity.
    """

    __slots__ = ("ideal", "_e", "_ga", "_gs", "sp0", "_tau", "_t", "_alpha")

    def __init__(self, tau_s: float, alpha: float, period_s: float) -> None:
        self._tau, self._t, self._alpha = tau_s, period_s, alpha
        self.ideal = tau_s <= 0.0 or alpha >= 1.0
        if self.ideal:
            self._e = self._ga = self._gs = 0.0
        else:
            e = math.exp(-period_s / tau_s)
            ea = math.exp(-period_s / (alpha * tau_s))
            self._e = e
            self._ga = (1.0 - ea) / (1.0 - e)
            self._gs = (ea - e) / (1.0 - e)
        self.sp0 = 0.0

    @property
    def gain(self) -> float:
        """High-frequency gain on the requested opening (1 = no lead)."""
        return 1.0 if self.ideal else self._ga

    def reset(self) -> None:
        self.sp0 = 0.0

    def command(self, opening_v: float) -> float:
        if self.ideal:
            return opening_v
        return self._ga * opening_v + self._gs * self.sp0

    def sent(self, u: float) -> None:
        if not self.ideal:
            self.sp0 = u + (self.sp0 - u) * self._e

