"""The cascade's linearised sampled-data model and the outer-loop gain search (pure numpy).

`design_cascade` (ehs_hil.control.controller) uses `stable_outer_gain` to pick the largest outer
gain k for which the closed loop -- the plant linearised at rest (mass, bristle spring and
damping or free sliding, chamber force dynamics, first-order spool, transport delay, hold)
and the controller exactly as discretised (extended-state velocity observer, outer law,
inner force loop by inversion, spool lead, integral action) -- is stable with a gain margin,
for every model variant in a robustness set (stuck and sliding bristles, sigma0 x2 and /2,
spool time constant +-20 %, modelled delay +- delay_error_s). docs/controller.md, "Design procedure".

The model is linear: it says nothing of stick-slip or saturation; it is what keeps the fast,
lightly damped presliding mode sqrt(sigma0/m) (220 Hz at sigma0 = 1e8 N/m) out of the loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .filters import SpoolLead, VelocityObserver, zoh


@dataclass(frozen=True)
class LinearPlant:
    """The plant linearised at rest, mid stroke."""

    mass_kg: float
    stiffness_n_per_m: float  # sigma0 with stuck bristles, 0 sliding
    damping_ns_per_m: float  # sigma1 + sigma2 stuck, sigma2 sliding
    force_rate_per_v: float  # Kq: dFg/dt per volt of spool opening (N/(s V))
    hydraulic_stiffness_n_per_m: float  # Kh = beta (Ap^2/V1 + Ah^2/V2)
    spool_tau_s: float
    delay_s: float  # transport delay (the previous command holds this long into a period)


@dataclass(frozen=True)
class LinearController:
    period_s: float
    mass_kg: float
    k_per_s: float
    kf_rad_per_s: float
    ki_n_per_m_s: float
    velocity_rad_per_s: float
    lead_tau_s: float
    lead_ratio: float
    force_rate_per_v: float
    hydraulic_stiffness_n_per_m: float
    delay_model_s: float = 0.0  # the transport delay the controller corrects for
    delay_compensation: float = 0.0  # gamma: fraction of the average-opening correction
    sliding_e2_gain_ratio: float = 0.0  # extra -c h e2 while sliding (the robust law's bounded z1 injection)
    # where the gain-margin test breaks the loop: "command" (the gain multiplies the command
    # inside the controller too: its modelled spool and previous-u states follow gain*u) or
    # "plant" (the classical break: only the plant's input is scaled)
    margin_break: str = "command"
    # the velocity observer's force input leaves out this fraction of the integral's force
    # (Fg - c Fi; the law's regime once the reference has stopped, linearised): the integral
    # ramps the force on a stuck axis, which the constant-disturbance model reads as velocity
    # (docs/controller.md, change 17)
    observer_integral_fraction: float = 0.0
    # ... and then this fraction of what is left of the force (change 19: (1 - c)(Fg - c_i Fi);
    # on a stuck axis the presliding spring takes that part of a force change)
    observer_stuck_fraction: float = 0.0


def force_constants(params) -> tuple[float, float]:
    """Kq (N/(s V)) and Kh (N/m) at the rest pressures: dFg/dt = Kq u - Kh v (17), linearised."""
    cyl, val = params.cylinder, params.valve
    p1, p2 = cyl.rest_pressures_pa()
    ap, ah = cyl.area_cap_m2, cyl.area_rod_m2
    v1, v2 = cyl.chamber1_dead_volume_m3, cyl.chamber2_dead_volume_m3
    nu = ap * math.sqrt(cyl.supply_pressure_pa - p1) / v1 + ah * math.sqrt(p2 - cyl.tank_pressure_pa) / v2
    kq = cyl.bulk_modulus_pa * val.orifice_coefficient(cyl) * nu
    kh = cyl.bulk_modulus_pa * (ap * ap / v1 + ah * ah / v2)
    return kq, kh


def _plant_model(plant: LinearPlant, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The linearised plant x' = A x + B u, x = (x, v, Fg, spool): one model for the
    cascade's and the PID's loop matrices."""
    m, tau = plant.mass_kg, plant.spool_tau_s
    a = np.zeros((4, 4))
    b = np.zeros((4, 1))
    a[0, 1] = 1.0
    a[1, 0] = -plant.stiffness_n_per_m / m
    a[1, 1] = -plant.damping_ns_per_m / m
    a[1, 2] = 1.0 / m
    a[2, 1] = -plant.hydraulic_stiffness_n_per_m
    if tau > 0.0:
        a[2, 3] = plant.force_rate_per_v
        a[3, 3] = -1.0 / tau
        b[3, 0] = 1.0 / tau
    else:
        b[2, 0] = plant.force_rate_per_v
        a[3, 3] = -1.0 / period_s  # unused state, decays
    return a, b


def loop_matrix(plant: LinearPlant, ctl: LinearController, gain: float = 1.0) -> np.ndarray:
    """One control period of the linearised closed loop: X+ = M X.

    X = (x, v, Fg, spool, observer x, v, d predictions, integral, modelled spool, previous u).
    `gain` multiplies the command (gain margin): with ctl.margin_break "command" the command
    inside the controller too (its modelled spool and previous u follow gain*u), with "plant"
    only what the plant receives (the classical loop break). Built by pushing the identity's columns
    through the loop's (linear) arithmetic.
    """
    T, d = ctl.period_s, plant.delay_s
    a, b = _plant_model(plant, T)
    ar, br = zoh(a, b, T - d)
    if d > 0.0:
        ad, bd = zoh(a, b, d)
    obs = VelocityObserver(ctl.velocity_rad_per_s, T, ctl.mass_kg)
    phi, gam, lg = np.array(obs._phi), np.array(obs._gam), np.array(obs._gain)
    lead = SpoolLead(ctl.lead_tau_s, ctl.lead_ratio, T)
    n = 10
    X = np.eye(n)
    x, fg = X[0], X[2]
    s = X[0:4]
    est = X[4:7] + np.outer(lg, x - X[4])
    vnow = est[1]
    f_obs = fg - ctl.observer_integral_fraction * X[7] if ctl.observer_integral_fraction else fg
    if ctl.observer_stuck_fraction:
        f_obs = (1.0 - ctl.observer_stuck_fraction) * f_obs
    est_next = phi @ est + np.outer(gam, f_obs / ctl.mass_kg)
    k, mm = ctl.k_per_s, ctl.mass_kg
    h = mm * k
    e2_gain = h * (1.0 + (ctl.sliding_e2_gain_ratio if plant.stiffness_n_per_m == 0.0 else 0.0))
    fd = -e2_gain * (vnow + k * x) - mm * k * vnow + X[7]
    fdot = -ctl.kf_rad_per_s * (fg - fd)
    opening = fdot / ctl.force_rate_per_v + ctl.hydraulic_stiffness_n_per_m / ctl.force_rate_per_v * vnow
    ul = opening if lead.ideal else lead._ga * opening + lead._gs * X[8]
    dm = ctl.delay_model_s
    if dm > 0.0 and ctl.delay_compensation > 0.0:
        ul = ul + ctl.delay_compensation * min(1.0, dm / (T - dm)) * (ul - X[9])
    u = gain * ul
    uc = ul if ctl.margin_break == "plant" else u  # what the controller's own states see
    sp_next = np.zeros(n) if lead.ideal else uc + (X[8] - uc) * lead._e
    i_next = X[7] - ctl.ki_n_per_m_s * T * x
    if d > 0.0:
        # X[9] is the controller's previous command; the plant holds it scaled as it was sent
        s = ad @ s + np.outer(bd[:, 0], (gain if ctl.margin_break == "plant" else 1.0) * X[9])
    s = ar @ s + np.outer(br[:, 0], u)
    return np.vstack([s, est_next, i_next, sp_next, uc])


def command_recursion_radius(spool_tau_s: float, lead_ratio: float, period_s: float, delay_gain: float) -> float:
    """Spectral radius of the command's own recursion inside the controller: the spool lead
    u = g_a o + g_s sp^ (sp^ <- u + (sp^ - u) e) and the delay correction u <- u + a (u - u_prev),
    a = gamma min(1, d/(T - d)), with the requested opening o held at zero. It is a loop of
    the controller alone (no plant in it): a radius near 1 is a command that alternates sign
    from period to period and barely decays (tau = 2.5 ms, alpha = 0.2, a = 0.5: -0.976)."""
    lead = SpoolLead(spool_tau_s, lead_ratio, period_s)
    a = float(delay_gain)
    if lead.ideal:
        return abs(a)
    e, gs = lead._e, lead._gs
    # state (sp^, u_prev): u = (1 + a) gs sp^ - a u_prev; sp^+ = (1 - e) u + e sp^
    m = np.array([[e + (1.0 - e) * (1.0 + a) * gs, -(1.0 - e) * a], [(1.0 + a) * gs, -a]])
    return float(np.max(np.abs(np.linalg.eigvals(m))))


def spectral_radius(plant: LinearPlant, ctl: LinearController, gain: float = 1.0) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(loop_matrix(plant, ctl, gain)))))


def min_damping(plant: LinearPlant, ctl: LinearController, gain: float = 1.0, min_rad_per_s: float = 20.0) -> float:
    """Smallest damping ratio -Re(s)/|s| of the closed-loop poles s = ln(z)/T faster than
    min_rad_per_s (the slow integral pole is left out)."""
    lam = np.linalg.eigvals(loop_matrix(plant, ctl, gain))
    lam = lam[np.abs(lam) > 1e-9].astype(complex)
    s = np.log(lam) / ctl.period_s
    fast = np.abs(s) > min_rad_per_s
    if not fast.any():
        return 1.0
    return float(np.min(-s.real[fast] / np.abs(s[fast])))


def stable_outer_gain(plants: list[LinearPlant], make_ctl, k_max: float, k_min: float, gain_margin: float,
                      sliding_damping: float = 0.0, margin_breaks: tuple[str, ...] = ("command",),
                      partial_plants: tuple[LinearPlant, ...] = (), partial_margin: float = 1.0) -> float:
    """Largest k on the grid k_max * 0.96^i (>= k_min) with every plant stable at loop gain 1
    and at gain_margin under each loop break of `margin_breaks` (LinearController.margin_break),
    and the sliding plants (stiffness 0) damped at least `sliding_damping`; 0 if none is. A grid, not a bisection: stability need not be monotonic
    in k. make_ctl(k) -> LinearController, or a tuple of them (a law with several regimes:
    every one must pass). `partial_plants` (partially stuck bristles, change 20) must be stable
    at loop gain `partial_margin` (1: at the nominal gain only)."""
    from dataclasses import replace

    def margin_ok(p: LinearPlant, c: LinearController) -> bool:
        return all(spectral_radius(p, replace(c, margin_break=b), gain_margin) < 1.0 for b in margin_breaks)

    def ok_one(c: LinearController) -> bool:
        if not all(spectral_radius(p, c, 1.0) < 1.0 for p in plants):
            return False
        if not all(margin_ok(p, c) for p in plants):
            return False
        if partial_plants and not all(spectral_radius(p, c, partial_margin) < 1.0 for p in partial_plants):
            return False
        return all(min_damping(p, c) >= sliding_damping for p in plants if p.stiffness_n_per_m == 0.0)

    def ok(k: float) -> bool:
        c = make_ctl(k)
        return all(ok_one(ci) for ci in (c if isinstance(c, tuple) else (c,)))

    k = k_max
    while k > k_min:
        if ok(k):
            return k
        k *= 0.96
    return 0.0  # none


# --- the PID baseline (PI + velocity feedforward + D + load-pressure feedback) -----------


@dataclass(frozen=True)
class LinearPID:
    """The PID baseline as discretised: u = -Kp x + Ki I - Kd v_hat - Kpf Fg^ (regulation,
    reference 0), I += -x T after the command, v_hat from the extended-state observer, Fg^
    the force observer's estimate (PIDController): last period's model prediction
    Fg^- + T (Kq o_avg - Kh v_hat), o_avg the modelled valve's average opening (spool lag
    spool_tau_model_s, transport delay delay_model_s), moved towards the measured force by
    force_gain (1: the measured force as it is, the observer off)."""

    period_s: float
    mass_kg: float
    kp_v_per_m: float
    ki_v_per_m_s: float
    kd_v_s_per_m: float
    kpf_v_per_n: float
    velocity_rad_per_s: float
    force_gain: float = 1.0
    force_rate_per_v: float = 0.0  # the observer's Kq and Kh (loop_design.force_constants)
    hydraulic_stiffness_n_per_m: float = 0.0
    spool_tau_model_s: float = 0.0
    delay_model_s: float = 0.0


def _pid_loop(plant: LinearPlant, ctl: LinearPID, gain: float = 1.0):
    """One period of the PID's linearised loop with its two measurement noises as inputs:
    X+ = M X + N n, u = c X + g n, n = (position reading error, force reading error).
    X = (x, v, Fg, spool, observer x, v, d, integral, previous u, force prediction,
    modelled spool)."""
    from .controller import _ValveTiming

    T, d = ctl.period_s, plant.delay_s
    a, b = _plant_model(plant, T)
    ar, br = zoh(a, b, T - d)
    obs = VelocityObserver(ctl.velocity_rad_per_s, T, ctl.mass_kg)
    phi, gam, lg = np.array(obs._phi), np.array(obs._gam), np.array(obs._gain)
    n = 11
    X = np.eye(n + 2)
    x_meas, fg_meas = X[0] + X[n], X[2] + X[n + 1]
    s = X[0:4]
    est = X[4:7] + np.outer(lg, x_meas - X[4])
    vnow = est[1]
    g = float(ctl.force_gain)
    f_now = fg_meas if g >= 1.0 else X[9] + g * (fg_meas - X[9])
    est_next = phi @ est + np.outer(gam, f_now / ctl.mass_kg)  # the observer takes the force estimate too
    u = gain * (-ctl.kp_v_per_m * x_meas + ctl.ki_v_per_m_s * X[7] - ctl.kd_v_s_per_m * vnow
                - ctl.kpf_v_per_n * f_now)
    uc = u / gain if gain != 0.0 else u  # what the controller sent (its own valve model follows it)
    if g >= 1.0:
        f_pred, sp_next = np.zeros(n + 2), np.zeros(n + 2)
    else:
        vt = _ValveTiming(ctl.spool_tau_model_s, ctl.delay_model_s, T)
        # the valve model's average opening A + B u and its next spool (affine in u0, sp0, u)
        u0, sp0 = X[8], X[10]
        sp_d = u0 + (sp0 - u0) * vt._e1
        o_avg = (u0 * vt._d + (sp0 - u0) * vt._q1 + sp_d * vt._q2) / T + vt._b * uc
        sp_next = uc + (sp_d - uc) * vt._e2
        f_pred = f_now + T * (ctl.force_rate_per_v * o_avg - ctl.hydraulic_stiffness_n_per_m * vnow)
    if d > 0.0:
        ad, bd = zoh(a, b, d)
        s = ad @ s + np.outer(bd[:, 0], gain * X[8])
    s = ar @ s + np.outer(br[:, 0], u)
    full = np.vstack([s, est_next, X[7] - T * x_meas, uc, f_pred, sp_next])
    return full[:, :n], full[:, n:], u[:n], u[n:]


def pid_loop_matrix(plant: LinearPlant, ctl: LinearPID, gain: float = 1.0) -> np.ndarray:
    """One period of the PID's linearised closed loop: X+ = M X, X = (x, v, Fg, spool,
    observer x, v, d, integral, previous u, filtered force). `gain` multiplies the command
    (gain margin)."""
    return _pid_loop(plant, ctl, gain)[0]


def pid_noise_rms(plant: LinearPlant, ctl: LinearPID, position_noise_std_m: float,
                  force_noise_std_n: float) -> tuple[float, float]:
    """Stationary RMS of the true position and of the command that the sensors' reading
    errors cause in the stable linearised loop, the errors taken as white and independent
    (position: quantum q/sqrt(12) with noise; force: the pressure readings'): the discrete
    Lyapunov equation P = M P M^T + N S N^T. (inf, inf) if the loop is not stable."""
    from scipy.linalg import solve_discrete_lyapunov

    m, nn, cu, gu = _pid_loop(plant, ctl)
    if np.max(np.abs(np.linalg.eigvals(m))) >= 1.0:
        return math.inf, math.inf
    s = np.diag([float(position_noise_std_m) ** 2, float(force_noise_std_n) ** 2])
    p = solve_discrete_lyapunov(m, nn @ s @ nn.T)
    x_var = float(p[0, 0])
    u_var = float(cu @ p @ cu + gu @ s @ gu)
    return math.sqrt(max(0.0, x_var)), math.sqrt(max(0.0, u_var))


def pid_pole_placement(mass_kg: float, damping_ns_per_m: float, force_rate_per_v: float,
                       hydraulic_stiffness_n_per_m: float, w_rad_per_s: float) -> tuple[float, float, float, float]:
    """(Kp, Ki, Kd, Kpf) placing the four closed-loop poles of the sliding axis at -w.

    Model: x' = v, m v' = Fg - c v, Fg' = Kq u - Kh v, I' = -x; u = -Kp x - Kd v - Kpf Fg + Ki I.
    Characteristic polynomial, matched to (s + w)^4 = s^4 + 4w s^3 + 6w^2 s^2 + 4w^3 s + w^4:
      s^4 + (c/m + Kq Kpf) s^3 + ((Kh + Kq Kd + c Kq Kpf)/m) s^2 + (Kq Kp / m) s + Kq Ki / m.
    """
    m, c, kq, kh, w = mass_kg, damping_ns_per_m, force_rate_per_v, hydraulic_stiffness_n_per_m, w_rad_per_s
    kpf = (4.0 * w - c / m) / kq
    kd = (6.0 * w * w * m - kh - c * kq * kpf) / kq
    kp = 4.0 * w**3 * m / kq
    ki = w**4 * m / kq
    return kp, ki, kd, kpf
