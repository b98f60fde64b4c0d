"""Position controllers: the robust dual-observer adaptive LuGre compensator and baselines.

Each controller is a plain object stepped once per control period:

    out = ctl.update(Measurement(position_m, p1_pa, p2_pa), setpoint_m)
    out.command_v  -> the valve command to hold until the next period

`update` is a pure function of the measurement, the setpoint and the controller's own
state (no clock, no bus, no plant truth), so the in-process simulation, the CAN process and
log replay drive the very same object. Controllers are registered by name in
`ehs_hil.control.registry` (this module registers the built-in ones). docs/controller.md
derives the laws, lists every design rule and gives the equations as implemented.

    compensated    robust dual-observer adaptive LuGre compensator (AdaptiveLuGreController)
    uncompensated  the same cascade with integral action, no friction compensation
    static_ff      the same cascade with static Coulomb+Stribeck+viscous feedforward
    pid            PID + velocity feedforward + load-pressure feedback, gains by pole placement
    paper          the paper's law as first implemented here (PaperAdaptiveLuGreController)
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

from .filters import Prefilter, SpoolLead, VelocityObserver, ramp_increment
from ..physics.friction import LuGre
from ..physics.hydraulics import regularised_sqrt, valve_command
from ..physics.params import FrictionParams, SystemParams

from .registry import controller_names, make_controller as _registry_make, register_controller

# The built-in controllers (registration order). Registered later ones: controller_names().
CONTROLLER_KINDS = ("compensated", "uncompensated", "static_ff", "pid", "paper")


@dataclass(frozen=True, slots=True)
class Measurement:
    """Sensor values of one sample. Position only: no velocity is measured."""

    position_m: float
    p1_pa: float
    p2_pa: float
    ps_pa: float | None = None  # supply pressure if measured; the nominal one otherwise


@dataclass(frozen=True, slots=True)
class ControlOutput:
    command_v: float
    reference_m: float  # prefiltered reference xd
    tracking_error_m: float  # e1 = x - xd
    velocity_estimate_m_per_s: float
    hydraulic_force_n: float  # Fg from the measured pressures
    force_demand_n: float  # Fd asked of the inner force loop (0 for the PID)
    friction_estimate_n: float
    z0_hat_m: float
    z1_hat_m: float
    sigma0_hat: float
    sigma1_hat: float
    beta_hat: float
    saturated: bool


def _signed_segment(start: float, target: float, length_s: float, tau_s: float) -> tuple[float, float]:
    """Integral over [0, L] of o(t) = c + (s - c) exp(-t/tau) (s = start, c = target; tau = 0:
    o = c), split into its positive and negative parts (V s). o is monotonic, so it crosses
    zero at most once, at t0 = tau ln((c - s)/c) when s and c have opposite signs; the part
    before t0 is s tau + c t0 (the sign of s)."""
    c = target
    if tau_s <= 0.0:
        i = c * length_s
        return (i, 0.0) if i >= 0.0 else (0.0, i)
    s = start
    e = math.exp(-length_s / tau_s)
    total = c * length_s + (s - c) * tau_s * (1.0 - e)
    if s * c >= 0.0:
        # one sign throughout (a zero start or target included)
        return (total, 0.0) if (s + c) >= 0.0 else (0.0, total)
    t0 = tau_s * math.log((c - s) / c)
    if t0 >= length_s:
        return (total, 0.0) if s > 0.0 else (0.0, total)
    first = s * tau_s + c * t0
    rest = total - first
    return (first, rest) if s > 0.0 else (rest, first)


class _ValveTiming:
    """What the valve opening does over the next period, given the command sent now.

    Two known lags between the command and the flow: the transport delay d (the drive
    applies a command when it arrives, so the previous command stays on for d) and a
    first-order spool of time constant tau. The average opening over the period is affine
    in the new command u, avg = A + B u, with A from the previous command u0 and the
    modelled spool position sp0:

        [0, d]:  input u0, sp(d) = u0 + (sp0 - u0) e1,       e1 = exp(-d/tau)
        [d, T]:  input u,  sp(T) = u + (sp(d) - u) e2,        e2 = exp(-(T-d)/tau)
        T*avg  = u0 d + (sp0 - u0) q1 + (T - d) u + (sp(d) - u) q2,  qi = tau (1 - ei)

    With tau = d = 0 it is the identity (the ideal valve of the paper).
    """

    __slots__ = ("ideal", "_t", "_d", "_tau", "_e1", "_e2", "_q1", "_q2", "_b", "u0", "sp0")

    def __init__(self, tau_s: float, delay_s: float, period_s: float) -> None:
        if not 0.0 <= delay_s < period_s:
            raise ValueError(f"controller.command_delay_s must be in [0, period), got {delay_s!r}")
        self.ideal = tau_s == 0.0 and delay_s == 0.0
        self._t, self._d, self._tau = period_s, delay_s, max(0.0, tau_s)
        rest = period_s - delay_s
        if tau_s > 0.0:
            self._e1, self._e2 = math.exp(-delay_s / tau_s), math.exp(-rest / tau_s)
            self._q1, self._q2 = tau_s * (1.0 - self._e1), tau_s * (1.0 - self._e2)
        else:
            self._e1 = self._e2 = 0.0
            self._q1 = self._q2 = 0.0
        self._b = (rest - self._q2) / period_s
        self.reset()

    def reset(self) -> None:
        self.u0 = 0.0
        self.sp0 = 0.0

    def affine(self) -> tuple[float, float]:
        u0, sp0 = self.u0, self.sp0
        sp_d = u0 + (sp0 - u0) * self._e1
        a = (u0 * self._d + (sp0 - u0) * self._q1 + sp_d * self._q2) / self._t
        return a, self._b

    def signed_average(self, u: float) -> tuple[float, float]:
        """The period's average opening A + B u with u sent now, split by the opening's sign:
        (positive part, negative part), their sum A + B u. Exact for the modelled valve: over
        [0, d] the spool runs from sp0 towards the held u0, over [d, T] from sp(d) towards u, and
        an exponential segment crosses zero at most once (_signed_segment). The force prediction
        gives each part the flow gain of its sign (change 18: behind a delay the held command
        often has the other sign than the new one)."""
        u0, sp0, tau = self.u0, self.sp0, self._tau
        pos = neg = 0.0
        if self._d > 0.0:
            p, n = _signed_segment(sp0, u0, self._d, tau)
            pos, neg = p, n
        sp_d = u0 + (sp0 - u0) * self._e1
        p, n = _signed_segment(sp_d, u, self._t - self._d, tau)
        t = self._t
        return (pos + p) / t, (neg + n) / t

    def sent(self, u: float) -> None:
        """Advance the model by one period with u sent now."""
        sp_d = self.u0 + (self.sp0 - self.u0) * self._e1
        self.sp0 = u + (sp_d - u) * self._e2
        self.u0 = u


class _Base:
    """Shared pieces: prefilter, velocity observer, valve inversion, saturation."""

    kind = "base"

    def __init__(self, params: SystemParams, period_s: float, velocity_rad_per_s: float | None = None,
                 feasible_reference: bool = False, prefilter_rad_per_s: float | None = None) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"control period must be > 0 s, got {period_s!r}")
        self.params = params
        self.period_s = float(period_s)
        cp, cyl, val = params.controller, params.cylinder, params.valve
        # The robust laws keep the reference within the axis' force: peak acceleration at most
        # reference_accel_fraction * Ap (ps - pt) / m (Prefilter, the move's pole latched).
        a_max = (cp.reference_accel_fraction * cyl.area_cap_m2 * (cyl.supply_pressure_pa - cyl.tank_pressure_pa)
                 / cyl.mass_kg) if feasible_reference else 0.0
        # ... and its force rate m * jerk within reference_jerk_fraction of the valve's
        # authority Kq * u_sat (Kq at the rest pressures: ehs_hil.control.loop_design.force_constants).
        j_max = 0.0
        if feasible_reference and cp.reference_jerk_fraction > 0.0:
            from .loop_design import force_constants

            j_max = cp.reference_jerk_fraction * force_constants(params)[0] * val.saturation_v / cyl.mass_kg
        p = cp.prefilter_rad_per_s if prefilter_rad_per_s is None else prefilter_rad_per_s
        self.prefilter = Prefilter(p, period_s, cp.prefilter_order, a_max,
                                   rate_feedforward=feasible_reference and cp.reference_rate_feedforward,
                                   jerk_limit_m_per_s3=j_max)
        wv = cp.velocity_observer_rad_per_s if velocity_rad_per_s is None else velocity_rad_per_s
        self.velocity = VelocityObserver(wv, period_s, cyl.mass_kg)
        self._wv = float(wv)
        self._m = cyl.mass_kg
        self._ap, self._ah = cyl.area_cap_m2, cyl.area_rod_m2
        self._v10, self._v20 = cyl.chamber1_dead_volume_m3, cyl.chamber2_dead_volume_m3
        self._beta_e = cyl.bulk_modulus_pa
        self._ps, self._pt = cyl.supply_pressure_pa, cyl.tank_pressure_pa
        self._cv = val.orifice_coefficient(cyl)
        self._usat = val.saturation_v
        self._dp_lam = val.laminar_dp_pa
        self._inv_sqrt_lam = 1.0 / math.sqrt(val.laminar_dp_pa)
        # Floor on the orifice terms so the inversion never divides by ~0 when a chamber
        # reaches supply or tank pressure (the flow there is laminar and tiny).
        self._sqrt_floor = 0.25 * math.sqrt(val.laminar_dp_pa)
        self._valve = _ValveTiming(val.spool_time_constant_s, cp.command_delay_s, period_s)
        self.last_output: ControlOutput | None = None
        if (val.null_offset_v != 0.0 or val.dead_band_v != 0.0) and hasattr(self, "update"):
            self.update = self._with_valve_lands(self.update, val.null_offset_v, val.dead_band_v)

    def _with_valve_lands(self, update, null_offset_v: float, dead_band_v: float):
        """The valve's null offset and dead band (ValveParams), compensated on the way out:
        every law computes the opening it wants (its spool and delay models stay in that
        domain) and the command sent is the one that opens the valve so much
        (ehs_hil.physics.hydraulics.valve_command: offset added, dead band inverted)."""
        usat = self._usat

        def compensated(meas: Measurement, setpoint_m: float) -> ControlOutput:
            out = update(meas, setpoint_m)
            u = valve_command(out.command_v, null_offset_v, dead_band_v)
            u = 0.0 if u != u else min(usat, max(-usat, u))
            out = dataclasses.replace(out, command_v=u, saturated=out.saturated or abs(u) >= usat)
            self.last_output = out
            return out

        return compensated

    def reset(self, position_m: float) -> None:
        """Start from rest at the measured position: no integrator carries old state.

        Called whenever the drive (re-)enters ACTIVE, so nothing winds up while the valve
        is not commanded.
        """
        self.prefilter.reset(position_m)
        self.velocity.reset(position_m)
        self._valve.reset()
        self.last_output = None

    def diagnostics(self) -> dict[str, Any]:
        """Internal state worth logging (plain floats, JSON-ready)."""
        return {"kind": self.kind, "velocity_observer_rad_per_s": self.velocity_rad_per_s}

    @property
    def velocity_rad_per_s(self) -> float:
        return self._wv

    def set_command_delay(self, delay_s: float) -> None:
        """Change the transport delay the valve command is corrected for (real time: the
        shell's running estimate). The modelled spool and last command carry over."""
        old = self._valve
        self._valve = _ValveTiming(self.params.valve.spool_time_constant_s, delay_s, self.period_s)
        self._valve.u0, self._valve.sp0 = old.u0, old.sp0

    @property
    def command_delay_s(self) -> float:
        return self._valve._d

    def _through_valve(self, opening_v: float) -> tuple[float, bool]:
        """Command that gives `opening_v` on average over the next period; saturated."""
        v = self._valve
        if v.ideal:
            return self._saturate(opening_v)
        a, b = v.affine()
        u, sat = self._saturate((opening_v - a) / b)
        v.sent(u)
        return u, sat

    def _force_to_command(self, fdot_n_per_s: float, x: float, v: float, p1: float, p2: float, ps: float) -> float:
        """Invert the nonlinear pressure dynamics (17): the u that gives dFg/dt = fdot.

        dFg/dt = -beta (Ap^2/V1 + Ah^2/V2) v + beta nu(p1, p2, sign u) u, with nu the
        orifice terms over the volumes. nu > 0 on both branches, so the sign of u is the
        sign of the numerator. The orifice terms are the plant's own (regularised sqrt),
        floored so nu stays away from zero when a chamber reaches supply or tank.
        """
        ap, ah, beta = self._ap, self._ah, self._beta_e
        v1 = self._v10 + ap * x
        v2 = self._v20 - ah * x
        num = fdot_n_per_s / beta + (ap * ap / v1 + ah * ah / v2) * v
        nu = self._orifice_nu(x, p1, p2, ps, num >= 0.0)
        self._kq_now = beta * self._cv * nu  # dFg/dt per volt of opening at this sample (N/s/V)
        return num / (self._cv * nu)

    def _force_rate(self, opening_v: float, x: float, v: float, p1: float, p2: float, ps: float) -> float:
        """dFg/dt of the pressure dynamics (17) for a valve opening: the forward model that
        _force_to_command inverts (the same orifice terms and floor)."""
        ap, ah, beta = self._ap, self._ah, self._beta_e
        v1 = self._v10 + ap * x
        v2 = self._v20 - ah * x
        nu = self._orifice_nu(x, p1, p2, ps, opening_v >= 0.0)
        return beta * (self._cv * nu * opening_v - (ap * ap / v1 + ah * ah / v2) * v)

    def _orifice_nu(self, x: float, p1: float, p2: float, ps: float, opening_positive: bool) -> float:
        """nu(p1, p2, sign) of (17): the orifice terms over the chamber volumes for an opening
        of that sign, with the plant's regularised sqrt, floored so nu stays away from zero
        when a chamber reaches supply or tank (the one place the controller writes it)."""
        ap, ah = self._ap, self._ah
        lam, inv, floor = self._dp_lam, self._inv_sqrt_lam, self._sqrt_floor
        if opening_positive:
            s1, s2 = regularised_sqrt(ps - p1, lam, inv), regularised_sqrt(p2 - self._pt, lam, inv)
        else:
            s1, s2 = regularised_sqrt(p1 - self._pt, lam, inv), regularised_sqrt(ps - p2, lam, inv)
        return ap * max(s1, floor) / (self._v10 + ap * x) + ah * max(s2, floor) / (self._v20 - ah * x)

    def _saturate(self, u: float) -> tuple[float, bool]:
        if u > self._usat:
            return self._usat, True
        if u < -self._usat:
            return -self._usat, True
        if u != u:  # NaN must never reach a valve
            return 0.0, True
        return u, False


class PaperAdaptiveLuGreController(_Base):
    """The paper's dual-observer adaptive LuGre compensator, equations (21)-(31), as first
    implemented here (exact valve-timing inversion, observers driven by the velocity
    estimate, unit injections, box projection). Kept as the "paper" controller: the
    reference the robust law (AdaptiveLuGreController) is measured against.

    With `compensate=False` it is the same law with every friction term removed (no
    observers, no adaptation): the honest baseline for the benefit of compensation.
    """

    def __init__(self, params: SystemParams, period_s: float, compensate: bool = True) -> None:
        super().__init__(params, period_s)
        self.compensate = bool(compensate)
        self.kind = "paper" if compensate else "paper_uncompensated"
        cp = params.controller
        self.friction = LuGre(params.friction)
        self._h, self._k, self._kf = cp.h_ns_per_m, cp.k_per_s, cp.force_loop_rad_per_s
        self._g0, self._g1, self._gb = cp.gamma0, cp.gamma1, cp.gamma_beta
        f = params.friction
        nominal = (f.sigma0_n_per_m, f.sigma1_ns_per_m, f.sigma1_ns_per_m + f.sigma2_ns_per_m)
        self._nominal = nominal
        self._lo = tuple(cp.param_lower_factor * n for n in nominal)
        self._hi = tuple(cp.param_upper_factor * n for n in nominal)
        self._z_max = cp.z_bound_factor * self.friction.z_bound()
        self.reset(0.0)

    def reset(self, position_m: float) -> None:
        super().reset(position_m)
        self.z0_hat = 0.0
        self.z1_hat = 0.0
        self.sigma0_hat, self.sigma1_hat, self.beta_hat = self._nominal

    def friction_estimate(self, v: float) -> float:
        """sigma0^ z0^ - sigma1^ (|v|/g) z1^ + beta^ v: the friction the law cancels."""
        r = self.friction.rate(v)
        return self.sigma0_hat * self.z0_hat - self.sigma1_hat * r * self.z1_hat + self.beta_hat * v

    def update(self, meas: Measurement, setpoint_m: float) -> ControlOutput:
        T = self.period_s
        x, p1, p2 = meas.position_m, meas.p1_pa, meas.p2_pa
        ps = self._ps if meas.ps_pa is None else meas.ps_pa
        fg = self._ap * p1 - self._ah * p2
        v = self.velocity.update(x, fg)
        xd, vd, ad = self.prefilter.update(setpoint_m)
        e1 = x - xd
        de1 = v - vd
        e2 = de1 + self._k * e1
        if self.compensate:
            ff_hat = self.friction_estimate(v)
        else:
            ff_hat = 0.0
        # Outer law (29) with the force a*u - b*v - c*dFg/dt written as the demand Fd.
        h, k, m = self._h, self._k, self._m
        fd = -h * e2 + ff_hat + m * (ad - k * de1)
        # dFd/dt for the inner loop. Differencing Fd would differentiate sensor noise (it
        # carries (h + m k) * v_hat), so only the reference part is differentiated, exactly,
        # from the prefilter's jerk; the feedback part is left to the force loop gain kf.
        jd = self.prefilter.jd
        fd_rate = h * ad + m * jd + m * k * ad - h * k * vd
        # Inner force loop: dFg/dt = dFd/dt - kf (Fg - Fd), realised by valve inversion.
        fdot = fd_rate - self._kf * (fg - fd)
        u, sat = self._through_valve(self._force_to_command(fdot, x, v, p1, p2, ps))
        if self.compensate:
            self.adapt(v, e2, T)
        out = ControlOutput(
            command_v=u,
            reference_m=xd,
            tracking_error_m=e1,
            velocity_estimate_m_per_s=v,
            hydraulic_force_n=fg,
            force_demand_n=fd,
            friction_estimate_n=ff_hat,
            z0_hat_m=self.z0_hat,
            z1_hat_m=self.z1_hat,
            sigma0_hat=self.sigma0_hat,
            sigma1_hat=self.sigma1_hat,
            beta_hat=self.beta_hat,
            saturated=sat,
        )
        self.last_output = out
        return out

    def adapt(self, v: float, e2: float, T: float) -> None:
        """Observers (25)-(26) and adaptive laws (31), one period, with projection.

        Observers: exact exponential update (stable for any |v|/g * T). Adaptive laws:
        Euler, then projection onto [lower, upper] * nominal, which keeps the Lyapunov
        argument (the projected update never increases V). Observer states are bounded
        to z_bound_factor * Fs/sigma0.
        """
        fr = self.friction
        r = fr.rate(v)
        z0, z1 = self.z0_hat, self.z1_hat
        s0 = self.sigma0_hat - self._g0 * z0 * e2 * T
        s1 = self.sigma1_hat + self._g1 * r * z1 * e2 * T
        bb = self.beta_hat - self._gb * v * e2 * T
        lo, hi = self._lo, self._hi
        self.sigma0_hat = min(hi[0], max(lo[0], s0))
        self.sigma1_hat = min(hi[1], max(lo[1], s1))
        self.beta_hat = min(hi[2], max(lo[2], bb))
        zmax = self._z_max
        self.z0_hat = min(zmax, max(-zmax, fr.step_z(v, z0, T, injection=-e2)))
        self.z1_hat = min(zmax, max(-zmax, fr.step_z(v, z1, T, injection=r * e2)))


# ---------------------------------------------------------------------------------------
# The robust cascade: design rules, spool lead, and the three laws built on it.
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CascadeDesign:
    """Gains of the robust cascade for one plant, computed by `design_cascade`."""

    period_s: float
    loop_delay_s: float  # T/2 (zero-order hold) + modelled transport delay
    spool_tau_s: float  # modelled spool time constant
    lead_ratio: float  # alpha: the spool lead leaves a lag of alpha*tau
    effective_delay_s: float  # what the partial delay correction leaves: T/2 + (1 - gamma) d
    kf_rad_per_s: float  # inner force loop crossover
    force_phase_margin_deg: float  # achieved on the linearised inner loop
    k_per_s: float
    h_ns_per_m: float
    ki_n_per_m_s: float  # integral gain on e1 (0: none)
    integral_limit_n: float
    velocity_rad_per_s: float
    position_quantum_m: float
    delay_compensation: float = 0.0  # gamma actually used (at most controller.delay_compensation)
    # True: k was found stable with the gain margin on the sampled-data robustness set; False: no
    # k was (the fallback fraction of the cap is used, unchecked); None: not searched (k_max given
    # or outer_gain_margin <= 0)
    outer_gain_verified: bool | None = None
    # change 19: the fraction of a force change that the velocity observer leaves out while a
    # coarse encoder's axis is stuck (0: none; stuck_observer_fraction)
    observer_stuck_fraction: float = 0.0


# The command's own recursion (spool lead x delay correction, loop_design.command_recursion_radius)
# must decay at least this fast per period: the delay correction's gamma is lowered until it does.
COMMAND_RECURSION_RADIUS_MAX = 0.5


def delay_correction_gain(params: SystemParams, period_s: float, delay_s: float) -> float:
    """gamma for the transport-delay correction: controller.delay_compensation, lowered
    (x 0.8 steps, then 0) until the command's recursion through the spool lead and the
    correction has radius <= COMMAND_RECURSION_RADIUS_MAX. With a spool lag and a delay near
    a period the configured 0.5 gave -0.976 at tau = 2.5 ms: a command alternating from
    period to period, and no stable outer gain on the sampled-data loop at all."""
    from .loop_design import command_recursion_radius

    cp, T, d = params.controller, float(period_s), float(delay_s)
    gamma = cp.delay_compensation
    if d <= 1e-12 or gamma <= 0.0:
        return max(0.0, gamma)
    tau = params.valve.spool_time_constant_s
    alpha = cp.spool_lead_ratio if tau > 0.0 else 1.0
    ratio = min(1.0, d / (T - d))
    for _ in range(20):
        if command_recursion_radius(tau, alpha, T, gamma * ratio) <= COMMAND_RECURSION_RADIUS_MAX:
            return gamma
        gamma *= 0.8
    return 0.0


def force_loop_phase_deg(w: float, loop_delay_s: float, lag_s: float) -> float:
    """Phase of kf/s * exp(-s d) / (lag s + 1) at w (deg): the linearised inner loop."""
    return -90.0 - math.degrees(w * loop_delay_s + math.atan(w * lag_s))


def design_cascade(params: SystemParams, period_s: float, command_delay_s: float | None = None,
                   sliding_e2_gain_ratio: float = 0.0, k_max: float | None = None,
                   margin_break: str = "command", gain_margin: float | None = None,
                   partial_stick: tuple[float, ...] | None = None, partial_margin: float | None = None,
                   partial_kf_steps: int = 6, kf_max: float | None = None) -> CascadeDesign:
    """The tuning procedure, run per plant from the parameter file (docs/controller.md).

    `sliding_e2_gain_ratio`: extra e2 feedback (units of h) put into the sliding design
    model (the z1 injection's); 0 by default (measured: it slowed the paper case).
    `k_max`: skip the search, k = min(cap, k_max) (the cheap real-time re-design).
    `margin_break`, `gain_margin`: where the gain-margin test breaks the loop ("command": the
    gain scales the command inside the controller too, the design; "plant": only the plant's
    input, the classical break; "both": both must hold) and its margin (default
    outer_gain_margin). Measured variants, not the design: docs/controller.md, "tried".

    1. Inner force loop, after the nonlinear valve inversion an integrator kf/s behind the
       hold (T/2), the modelled transport delay d and what the spool lead leaves of the spool
       lag (alpha tau): kf is the crossover with the asked phase margin (bisection), capped
       by force_loop_rad_per_s.
    2. Outer loop: k_cap = min(k_per_s, kf / ratio) (ratio outer_bandwidth_ratio, or
       outer_bandwidth_ratio_spool with a modelled spool lag), then the largest k <= k_cap
       for which the linearised sampled-data loop is stable with gain margin
       outer_gain_margin on every model of the robustness set (_stable_k); h = m k.
    3. Integral action on e1 with its zero at k / n, Ki = h k^2 / n, n = integral_ratio():
       slow on soft seals (overshoot), faster where stiff bristles hold the axis short.
    4. Velocity observer bandwidth reduced for coarse encoders (quantum q).
    """
    cp, val = params.controller, params.valve
    T = float(period_s)
    d = cp.command_delay_s if command_delay_s is None else float(command_delay_s)
    if not 0.0 <= d < T:
        raise ValueError(f"controller.command_delay_s must be in [0, period), got {d!r}")
    tau = val.spool_time_constant_s
    alpha = cp.spool_lead_ratio if tau > 0.0 else 1.0
    lag = alpha * tau
    delay = 0.5 * T + d
    gamma = delay_correction_gain(params, T, d)
    eff_delay = 0.5 * T + (1.0 - gamma) * d  # what the partial correction leaves
    target = -180.0 + cp.force_loop_phase_margin_deg
    lo, hi = 1.0, 1e6
    for _ in range(80):
        mid = math.sqrt(lo * hi)
        if force_loop_phase_deg(mid, eff_delay, lag) > target:
            lo = mid
        else:
            hi = mid
    kf = min(cp.force_loop_rad_per_s, lo)
    if kf_max is not None:
        kf = min(kf, kf_max)  # the real-time re-design keeps the searched inner loop's ceiling
    if partial_stick is None:
        partial_stick = ()
    if partial_margin is None:
        partial_margin = PARTIAL_STICK_GAIN_MARGIN
    pm = 180.0 + force_loop_phase_deg(kf, eff_delay, lag)
    ratio = cp.outer_bandwidth_ratio if tau <= 0.0 else cp.outer_bandwidth_ratio_spool
    k_cap = min(cp.k_per_s, kf / ratio)
    m = params.cylinder.mass_kg
    q = params.sensors.position_quantum_m
    wv = cp.velocity_observer_rad_per_s
    if q > cp.velocity_reference_quantum_m:
        wv *= math.sqrt(cp.velocity_reference_quantum_m / q)
    k = k_cap
    verified = None
    if k_max is not None:
        # cheap re-design (real time, a new delay estimate): no search, k never above the
        # searched one
        k = min(k_cap, k_max)
    elif cp.outer_gain_margin > 0.0:
        # the largest stable k; if none down to outer_gain_min_fraction of the cap, a slower
        # inner loop (kf x 0.85, up to 6 times) and again
        for _ in range(7):
            k = _stable_k(params, T, d, kf, min(k_cap, kf / ratio), wv, alpha, sliding_e2_gain_ratio, gamma,
                          margin_break, gain_margin)
            if k > 0.0:
                verified = True
                break
            kf *= 0.85
        else:
            k = cp.outer_gain_min_fraction * min(k_cap, kf / ratio)
            verified = False
        if verified and partial_stick:
            # change 20: the loop must also be stable with the bristles partly stuck (tangent
            # stiffness and damping s sigma0, s sigma1: presliding on the way to breakaway); a
            # slower inner loop is tried (kf x 0.85) and the pair with the largest k kept
            best_k, best_kf = 0.0, kf
            kf_i = kf
            for _ in range(partial_kf_steps + 1):
                cap_i = min(k_cap, kf_i / ratio)
                if cap_i <= best_k:
                    break  # a slower inner loop cannot give a larger k
                k_i = _stable_k(params, T, d, kf_i, cap_i, wv, alpha, sliding_e2_gain_ratio, gamma,
                                margin_break, gain_margin, tuple(partial_stick), partial_margin)
                if k_i > best_k:
                    best_k, best_kf = k_i, kf_i
                if k_i >= k * 0.999:
                    break  # the partial models do not bind here
                kf_i *= 0.85
            if best_k > 0.0:
                k, kf = best_k, best_kf
            else:
                verified = False
        pm = 180.0 + force_loop_phase_deg(kf, eff_delay, lag)
    h = m * k
    n_i = integral_ratio(params, k)
    ki = h * k * k / n_i if n_i > 0.0 else 0.0
    cs = 0.0
    if coarse_velocity_observer(params) and k_max is None and verified:
        cs = stuck_observer_fraction(params, T, d, kf, k, wv, alpha, gamma)
    return CascadeDesign(T, delay, tau, alpha, eff_delay, kf, pm, k, h, ki, cp.integral_limit_n, wv, q, gamma, verified,
                         cs)


# change 20: the partly stuck bristles the outer gain must also be stable on (tangent
# stiffness s sigma0 and damping s sigma1 + sigma2 for these s; LuGre in presliding, between
# stuck s = 1 and sliding s = 0), at loop gain PARTIAL_STICK_GAIN_MARGIN
PARTIAL_STICK_FRACTIONS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
PARTIAL_STICK_GAIN_MARGIN = 1.0
# change 20: a ramp is "slow" when it takes longer than this to cross the presliding range
# Fs / sigma0: the axis then spends the ramp partly stuck, where the slow-ramp design applies
SLOW_RAMP_PRESLIDING_S = 0.02
# periods the slow-ramp design is kept after the setpoint last moved as a slow ramp
SLOW_RAMP_HOLD_PERIODS = 20


def design_slow_ramp(params: SystemParams, period_s: float, command_delay_s: float | None = None,
                     k_max: float | None = None, kf_max: float | None = None) -> CascadeDesign:
    """The cascade's design for slow ramps (change 20): design_cascade's, then k (and, if that
    gives a larger k, a slower inner loop kf x 0.85^i) also stable on the partly stuck bristles
    of PARTIAL_STICK_FRACTIONS. Equal to design_cascade's where those do not bind."""
    return design_cascade(params, period_s, command_delay_s, k_max=k_max, kf_max=kf_max,
                          partial_stick=PARTIAL_STICK_FRACTIONS)


def slow_ramp_step_m(params: SystemParams, period_s: float) -> float:
    """The largest setpoint change per period that counts as a slow ramp (change 20): the
    presliding range Fs / sigma0 crossed in SLOW_RAMP_PRESLIDING_S or more."""
    f = params.friction
    return f.static_n / f.sigma0_n_per_m * period_s / SLOW_RAMP_PRESLIDING_S


# change 17: the fraction of the integral's force (added since the reference stopped) that
# the velocity observer leaves out with a coarse encoder. 1 (all of it) passed 5 of the 8
# at-rest 1 um cells but left one random plant off its setpoint; 0.5 passes 4 with no random
# plant worse (docs/controller.md, change 17).
OBSERVER_INTEGRAL_FRACTION = 0.5

# Change 21 (docs/controller.md): the ramp path. While the raw setpoint is a ramp
# (Prefilter.ramp, the detector of change 10):
# - the integral has no dead zone (RAMP_INTEGRAL_DEADZONE False; the three cascade laws and
#   the PID): the position crosses codes all the time, and with the dead zone the measured
#   error rested anywhere in +-q (-q/2 on average with 1 nm);
# - compensated, encoders up to velocity_reference_quantum_m: the bristle feedforward's cap
#   (static_feedforward_fraction, 0.99 Fs) is lifted to RAMP_FEEDFORWARD_FRACTION Fs, back to
#   the cap with time constant RAMP_CAP_RETURN_S after the ramp;
# - compensated, a slow ramp (slope |s| <= k max(RAMP_SLOW_QUANTA q, RAMP_SLOW_MIN_M): the setpoint
#   moves at most a quantum or 1 um in the loop's time constant 1/k): the bristle observer z0 is
#   driven by vd - RAMP_BRISTLE_GAIN k dz(e1, RAMP_BRISTLE_BAND_QUANTA max(q, 1 nm)), change 11's
#   correction on the ramp (0 = off).
RAMP_INTEGRAL_DEADZONE = False
RAMP_FEEDFORWARD_FRACTION = 1.0
RAMP_CAP_RETURN_S = 0.05
RAMP_SLOW_QUANTA = 1.0
RAMP_SLOW_MIN_M = 1e-6
RAMP_BRISTLE_GAIN = 0.3
RAMP_BRISTLE_BAND_QUANTA = 1.0


def observer_without_integral(params: SystemParams) -> bool:
    """The velocity observer's force input leaves out the integral's force on a coarse
    encoder (q above velocity_reference_quantum_m; docs/controller.md, change 17)."""
    return params.sensors.position_quantum_m > params.controller.velocity_reference_quantum_m


# change 19, for encoders whose velocity observer runs at most COARSE_OBSERVER_RATIO of its
# nominal bandwidth (q >= 25 velocity_reference_quantum_m: 0.25 um; measured: at 0.1 um, 474
# rad/s, the friction input slowed the 1e8 / 600-900 N 1 mm step 0.036 -> 0.065 s):
# - the observer's force input is Fg minus the law's friction feedforward;
# - the stuck regime holds while the reference has stopped and the readings moved at most
#   STUCK_QUANTA quanta over the last STUCK_WINDOW periods; the candidates of its fraction step
#   down by STUCK_FRACTION_STEP (stuck_observer_fraction).
COARSE_OBSERVER_RATIO = 0.2
STUCK_WINDOW = 10
STUCK_QUANTA = 1.0
STUCK_FRACTION_STEP = 0.8


def coarse_velocity_observer(params: SystemParams) -> bool:
    """Change 19 applies: the encoder is so coarse that the velocity observer runs at most
    COARSE_OBSERVER_RATIO of velocity_observer_rad_per_s (q >= 0.25 um with the defaults)."""
    cp = params.controller
    q = params.sensors.position_quantum_m
    return q > cp.velocity_reference_quantum_m and math.sqrt(cp.velocity_reference_quantum_m / q) <= COARSE_OBSERVER_RATIO


def stuck_presliding_fraction(params: SystemParams, velocity_rad_per_s: float) -> float:
    """sigma0 / (sigma0 + m w_v^2): the part of a force change that a stuck axis' presliding
    spring takes at the velocity observer's bandwidth (the free mass answers a force F at w_v
    with x = F / (m w_v^2), the stuck mass with F / (m w_v^2 + sigma0))."""
    s0 = params.friction.sigma0_n_per_m
    mw2 = params.cylinder.mass_kg * velocity_rad_per_s**2
    return s0 / (s0 + mw2) if s0 > 0.0 else 0.0


def _robustness_plants(params: SystemParams, T: float, d: float):
    """The robustness set of linearised plant models the designs check k on: bristles stuck
    (sigma0 x1, x2, /2) or sliding, x the modelled spool lag +-20 %, x the modelled delay
    +-delay_error_s (below 0.95 T). Returns (plants, spool lags, delays)."""
    from .loop_design import LinearPlant, force_constants

    cp, f = params.controller, params.friction
    m = params.cylinder.mass_kg
    kq, kh = force_constants(params)
    tau = params.valve.spool_time_constant_s
    taus = (tau,) if tau <= 0.0 else (0.8 * tau, 1.2 * tau)
    e = cp.delay_error_s
    delays = (d,) if d <= 0.0 else tuple(sorted({max(0.0, d - e), d, min(0.95 * T, d + e)}))
    frictions = [(s0, f.sigma1_ns_per_m + f.sigma2_ns_per_m) for s0 in (f.sigma0_n_per_m, 2.0 * f.sigma0_n_per_m,
                                                                        0.5 * f.sigma0_n_per_m)]
    frictions.append((0.0, f.sigma2_ns_per_m))
    plants = [LinearPlant(m, kk, c, kq, kh, t, dd) for kk, c in frictions for t in taus for dd in delays]
    return plants, taus, delays


@functools.lru_cache(maxsize=256)
def stuck_observer_fraction(params: SystemParams, T: float, d: float, kf: float, k: float, wv: float, alpha: float,
                            gamma: float) -> float:
    """Change 19: the largest c on `c0 * STUCK_FRACTION_STEP^i` (c0 = stuck_presliding_fraction,
    i < 12) for which the law's stuck regime (observer force input (1 - c)(Fg - c_i Fi),
    linearised) keeps the designed k stable with the design's gain margin on the robustness set
    of _stable_k (bristles stuck at sigma0 x1, x2, /2, sliding, modelled spool +-20 %, delay
    +-delay_error_s); 0 if none does."""
    from .loop_design import LinearController, force_constants, stable_outer_gain

    cp = params.controller
    if cp.outer_gain_margin <= 0.0:
        return 0.0
    m = params.cylinder.mass_kg
    kq, kh = force_constants(params)
    tau = params.valve.spool_time_constant_s
    plants, _, _ = _robustness_plants(params, T, d)
    n_i = integral_ratio(params, k)
    ki = m * k**3 / n_i if n_i > 0.0 else 0.0
    base = LinearController(T, m, k, kf, ki, wv, tau, alpha, kq, kh, d, gamma,
                            observer_integral_fraction=OBSERVER_INTEGRAL_FRACTION)
    c = stuck_presliding_fraction(params, wv)
    for _ in range(12):
        if c < 1e-3:
            break
        trial = dataclasses.replace(base, observer_stuck_fraction=c)
        if stable_outer_gain(plants, lambda kk: trial, k, 0.999 * k, cp.outer_gain_margin) > 0.0:
            return c
        c *= STUCK_FRACTION_STEP
    return 0.0


def integral_ratio(params: SystemParams, k: float) -> float:
    """n in Ki = h k^2 / n: integral_zero_ratio / (1 + sigma0 / (h k)), at least
    integral_zero_ratio_min. A soft seal (sigma0 << h k: the paper's, 0.026) keeps the slow
    integral its overshoot needs; stiff bristles (sigma0 > h k) hold the axis short of the
    target until the integral has built the breakaway force, so they get a faster one."""
    cp = params.controller
    if cp.integral_zero_ratio <= 0.0:
        return 0.0
    hk = params.cylinder.mass_kg * k * k
    # the floor rises with a coarse encoder (observer bandwidth w_v below w0): a quantised
    # error must not drive a fast integral into hunting (measured: 140 um p-p at rest at
    # sigma0 = 1e8 with 1 um and n = 15)
    q = params.sensors.position_quantum_m
    slow = math.sqrt(q / cp.velocity_reference_quantum_m) if q > cp.velocity_reference_quantum_m else 1.0
    floor = min(cp.integral_zero_ratio, cp.integral_zero_ratio_min * slow)
    return max(floor, cp.integral_zero_ratio / (1.0 + params.friction.sigma0_n_per_m / hk))


@functools.lru_cache(maxsize=256)
def _stable_k(params: SystemParams, T: float, d: float, kf: float, k_cap: float, wv: float, alpha: float,
              sliding_e2_gain_ratio: float = 0.0, gamma: float | None = None, margin_break: str = "command",
              gain_margin: float | None = None, partial_stick: tuple[float, ...] = (),
              partial_margin: float = 1.0) -> float:
    """The largest k <= k_cap stable on the linearised sampled-data loop (ehs_hil.control.loop_design)
    with gain margin outer_gain_margin, for the robustness set of plant models (_robustness_plants)."""
    from .loop_design import LinearController, LinearPlant, force_constants, stable_outer_gain

    cp, f = params.controller, params.friction
    m = params.cylinder.mass_kg
    kq, kh = force_constants(params)
    tau = params.valve.spool_time_constant_s
    plants, taus, delays = _robustness_plants(params, T, d)
    partial = tuple(LinearPlant(m, s * f.sigma0_n_per_m, s * f.sigma1_ns_per_m + f.sigma2_ns_per_m, kq, kh, t, dd)
                    for s in partial_stick for t in taus for dd in delays)

    def make(k: float) -> LinearController:
        n_i = integral_ratio(params, k)
        ki = m * k**3 / n_i if n_i > 0.0 else 0.0
        c = LinearController(T, m, k, kf, ki, wv, tau, alpha, kq, kh, d,
                             cp.delay_compensation if gamma is None else gamma, sliding_e2_gain_ratio)
        # with change 17 the law has two regimes (the observer with and without the integral's
        # force): k must hold in both
        return (c, dataclasses.replace(c, observer_integral_fraction=OBSERVER_INTEGRAL_FRACTION)) if owi else c

    owi = observer_without_integral(params)

    breaks = {"command": ("command",), "plant": ("plant",), "both": ("command", "plant")}.get(margin_break)
    if breaks is None:
        raise ValueError(f"margin_break must be 'command', 'plant' or 'both', got {margin_break!r}")
    gm = cp.outer_gain_margin if gain_margin is None else float(gain_margin)
    return stable_outer_gain(plants, make, k_cap, cp.outer_gain_min_fraction * k_cap, gm,
                             cp.sliding_damping_min, breaks, partial, partial_margin)




# change 23 (issue 8): an axis past the reference (not on a ramp), in the direction the held bristle force
# pushes, by more than OVERSHOOT_BRISTLE_Z times the model's breakaway deflection Fs/sigma0 and
# still moving away slower than OVERSHOOT_BRISTLE_VS vs (the Stribeck range, where the model's Fs
# is what it feeds forward), shows that force is more than the seal's: z0 is driven back by
# OVERSHOOT_BRISTLE_GAIN k dz(e1, w) (docs/controller.md, change 23)
OVERSHOOT_BRISTLE_Z = 0.5
OVERSHOOT_BRISTLE_GAIN = 1.0
OVERSHOOT_BRISTLE_VS = 2.0


def _deadzone(x: float, width: float) -> float:
    """Continuous dead zone: 0 inside +-width, x -+ width outside."""
    if x > width:
        return x - width
    if x < -width:
        return x + width
    return 0.0


class _Cascade(_Base):
    """The robust cascade shared by compensated, uncompensated and static_ff.

    Outer law Fd = -h e2 + m (d2xd - k de1) + Fi + Ff_ff, inner force loop
    dFg/dt = dFd_ref/dt - kf (Fg - Fd) by valve inversion, partial spool lead, explicit
    integral Fi (for the laws that have no other integral action) with anti-windup.
    Gains from design_cascade.
    """

    kind = "cascade"
    has_integral = True
    # change 19: the law's friction feedforward is a known force for the velocity observer (coarse
    # encoders); only a law with a dynamic friction model (compensated) -- static_ff's
    # sign-switching feedforward made its slow ramps worse (measured, docs/controller.md)
    friction_in_observer = False

    def __init__(self, params: SystemParams, period_s: float) -> None:
        self.design = dsg = design_cascade(params, period_s)
        # the reference no faster than the loop can follow: p <= prefilter_k_ratio * k
        cp = params.controller
        p = cp.prefilter_rad_per_s
        if cp.prefilter_k_ratio > 0.0 and dsg.spool_tau_s >= cp.prefilter_k_ratio_min_spool_s:
            p = min(p, cp.prefilter_k_ratio * dsg.k_per_s)
        super().__init__(params, period_s, velocity_rad_per_s=dsg.velocity_rad_per_s, feasible_reference=True,
                         prefilter_rad_per_s=p)
        self._apply_design(dsg)
        self._lead = SpoolLead(dsg.spool_tau_s, dsg.lead_ratio, period_s)
        self._delay_s = params.controller.command_delay_s
        self._k_searched = dsg.k_per_s
        self._kf_searched = dsg.kf_rad_per_s
        # change 20: a second design for slow ramps (stable on partly stuck bristles); None
        # where it equals the main one (the law is then the one before, bit for bit) and for
        # encoders coarser than velocity_reference_quantum_m (their slow observer: measured,
        # the 1 um 0.01 mm/s ramps on 1e8 went from 3 and 12 to 25 and 29 stop-go events)
        self._design_main = dsg
        self._design_slow = None
        if params.sensors.position_quantum_m <= cp.velocity_reference_quantum_m:
            slow = design_slow_ramp(params, period_s)
            if slow.k_per_s != dsg.k_per_s or slow.kf_rad_per_s != dsg.kf_rad_per_s:
                self._design_slow = slow
        self._slow_step = slow_ramp_step_m(params, period_s)
        self._slow_on = False
        self._slow_hold = 0
        self._sp1: float | None = None
        self._sp2: float | None = None
        self._q = dsg.position_quantum_m
        self._obs_wo_i = self.has_integral and observer_without_integral(params)
        self._i_latched = 0.0
        # change 19: the stuck regime (observer_stuck_fraction of the force change since the axis
        # stuck is left out of the observer's input); readings of the last STUCK_WINDOW periods
        coarse = self._obs_wo_i and coarse_velocity_observer(params)
        self._obs_ff = coarse and self.friction_in_observer
        self._stuck_c = dsg.observer_stuck_fraction if coarse else 0.0
        self._xs = [0.0] * (STUCK_WINDOW + 1)
        self._xi = 0
        self._stuck_f0: float | None = None
        self._stuck_left = 0.0
        self._ff_prev = 0.0
        self._still_band = (STUCK_QUANTA * self._q * (1.0 + 1e-9)
                            + 6.0 * params.sensors.position_noise_std_m)
        self._slow_ramp = False  # change 21 (set by update)
        self.integral_n = 0.0
        self._u_prev = 0.0
        # The force estimate of the inner loop (change 15): the band is the pressure sensors'
        # error bound on Fg; 0 (ideal pressures) or no observer: the measured Fg as it is.
        cp, sn = params.controller, params.sensors
        self._fband = (self._ap + self._ah) * (
            0.5 * sn.pressure_quantum_pa + cp.force_band_sigmas * sn.pressure_noise_std_pa)
        wf = cp.force_observer_rad_per_s
        self._fgain = 1.0 - math.exp(-wf * period_s) if wf > 0.0 else 1.0
        # with a force-rate bias state (force_observer_bias): the observer's error poles a double
        # exp(-w_f T); the bias takes a constant model error of the force rate (flow gain,
        # leakage, the command's rounding mean), integrated only while the estimate is not
        # clipped and bounded to kf times the band
        if cp.force_observer_bias and 0.0 < self._fgain < 1.0:
            lam = math.exp(-wf * period_s)
            self._fgain = 1.0 - lam * lam
            self._fbgain = (1.0 - lam) ** 2 / period_s
        else:
            self._fbgain = 0.0
        self._fbias = 0.0
        if self._fgain >= 1.0:
            self._fband = 0.0
        self._f_pred: float | None = None
        self._kq_now = 0.0

    def _apply_design(self, dsg: CascadeDesign) -> None:
        self.design = dsg
        self._h, self._k, self._kf = dsg.h_ns_per_m, dsg.k_per_s, dsg.kf_rad_per_s
        self._ki, self._ilim = dsg.ki_n_per_m_s, dsg.integral_limit_n
        d, T = dsg.loop_delay_s - 0.5 * dsg.period_s, dsg.period_s
        gamma = dsg.delay_compensation  # design_cascade's (delay_correction_gain)
        self._dgain = gamma * min(1.0, d / (T - d)) if d > 1e-12 else 0.0

    def reset(self, position_m: float) -> None:
        super().reset(position_m)
        self._lead.reset()
        self.integral_n = 0.0
        self._i_latched = 0.0
        self._xs = [float(position_m)] * (STUCK_WINDOW + 1)
        self._xi = 0
        self._stuck_f0 = None
        self._ff_prev = 0.0
        self._u_prev = 0.0
        self._f_pred = None
        self._fbias = 0.0
        if getattr(self, "_slow_on", False):
            self._apply_design(self._design_main)
        self._slow_on = False
        self._slow_hold = 0
        self._sp1 = self._sp2 = None

    def _schedule_slow_ramp(self, setpoint_m: float) -> None:
        """Change 20: the slow-ramp design while the raw setpoint moves as a slow ramp (the
        same change, within filters.RAMP_RATE_TOLERANCE, in each of the last two periods, at most
        _slow_step per period), and for SLOW_RAMP_HOLD_PERIODS after; the main design otherwise
        (steps, rest)."""
        sp1, sp2 = self._sp1, self._sp2
        if sp1 is not None and sp2 is not None:
            d1 = ramp_increment(setpoint_m, sp1, sp2)
            if d1 != 0.0 and abs(d1) <= self._slow_step:
                self._slow_hold = SLOW_RAMP_HOLD_PERIODS
            elif self._slow_hold > 0:
                self._slow_hold -= 1
        self._sp2, self._sp1 = sp1, setpoint_m
        want = self._slow_hold > 0
        if want != self._slow_on:
            self._slow_on = want
            self._apply_design(self._design_slow if want else self._design_main)

    def set_command_delay(self, delay_s: float) -> None:
        """Re-run the design for a new transport-delay estimate; states carry over."""
        if not 0.0 <= delay_s < self.period_s:
            raise ValueError(f"controller.command_delay_s must be in [0, period), got {delay_s!r}")
        self._delay_s = float(delay_s)
        # the force estimate's valve model follows the delay too (its spool and last command carry over)
        _Base.set_command_delay(self, delay_s)
        # No sampled-data search here: it takes tens of milliseconds and this runs inside the
        # real-time loop. kf follows the new delay (phase-margin rule); k stays at most the
        # value searched for the configured delay.
        main = design_cascade(self.params, self.period_s, delay_s, k_max=self._k_searched, kf_max=self._kf_searched)
        self._design_main = main
        if self._design_slow is not None:
            if not hasattr(self, "_k_slow_searched"):
                self._k_slow_searched = self._design_slow.k_per_s
                self._kf_slow_searched = self._design_slow.kf_rad_per_s
            self._design_slow = design_cascade(self.params, self.period_s, delay_s, k_max=self._k_slow_searched,
                                               kf_max=self._kf_slow_searched)
        self._apply_design(self._design_slow if self._slow_on else main)

    @property
    def command_delay_s(self) -> float:
        return self._delay_s

    def diagnostics(self) -> dict[str, Any]:
        d = super().diagnostics()
        dsg = self.design
        d.update(outer_gain_verified=dsg.outer_gain_verified, delay_compensation=dsg.delay_compensation,
                 kf_rad_per_s=dsg.kf_rad_per_s, force_phase_margin_deg=dsg.force_phase_margin_deg,
                 k_per_s=dsg.k_per_s, h_ns_per_m=dsg.h_ns_per_m, ki_n_per_m_s=dsg.ki_n_per_m_s,
                 spool_lead_gain=self._lead.gain, integral_n=self.integral_n,
                 slow_ramp_design=self._slow_on,
                 slow_ramp_k_per_s=None if self._design_slow is None else self._design_slow.k_per_s,
                 slow_ramp_kf_rad_per_s=None if self._design_slow is None else self._design_slow.kf_rad_per_s)
        return d

    # Friction feedforward and its per-period bookkeeping: overridden by the laws.
    def _friction(self, v: float, vd: float, e1: float, e2: float) -> float:
        return 0.0

    def _after(self, v: float, vd: float, e1: float, e2: float, saturated: bool) -> None:
        pass

    def force_estimate(self, fg_measured_n: float) -> float:
        """The force the inner loop and the velocity observer use (change 15): last period's
        prediction moved towards the measurement by the observer gain, then clipped to the
        sensors' error band around the measurement."""
        w = self._fband
        fp = self._f_pred
        if w <= 0.0 or fp is None:
            return fg_measured_n
        f = fp + self._fgain * (fg_measured_n - fp)
        lo, hi = fg_measured_n - w, fg_measured_n + w
        if f < lo:
            return lo
        if f > hi:
            return hi
        if self._fbgain > 0.0:
            b = self._fbias + self._fbgain * (fg_measured_n - fp)
            lim = self._kf * w
            self._fbias = lim if b > lim else (-lim if b < -lim else b)
        return f

    def _predict_force(self, fg: float, fdot: float, opening: float, u: float, x: float = 0.0,
                       p1: float = 0.0, p2: float = 0.0, ps: float = 0.0) -> None:
        """The force at the next sample as the model has it: the rate asked of the inversion,
        corrected for what the modelled valve (transport delay, spool lag) makes of the sent
        command. With a modelled transport delay: dFg/dt = fdot + K+ o_+ + K- o_- - Kq opening,
        o_+ + o_- the modelled average opening split by its sign (_ValveTiming.signed_average),
        each part at the flow gain of its sign (change 18: K+ and K- differ by a third on the
        paper's axis at rest, and behind a delay the held previous command often has the other
        sign than the new opening). Without one: dFg/dt = fdot + Kq (o_avg - opening), Kq the
        new opening's gain, o_avg the modelled average opening (_ValveTiming.affine)."""
        vt = self._valve
        if vt._d <= 0.0:
            # no delay modelled: the new opening's gain for the whole period, as before change 18
            # (the affine model; an ideal valve: u - opening). Measured with the split
            # there too: random plants (spool lags, no delay) one step fewer stable, one not
            # settling, stop-go events fewer (docs/controller.md, change 18)
            a, b = vt.affine()
            corr = self._kq_now * (a + b * u - opening)
        else:
            o_pos, o_neg = vt.signed_average(u)
            kp, kn = self._branch_gains(x, p1, p2, ps)
            corr = kp * o_pos + kn * o_neg - self._kq_now * opening
        vt.sent(u)
        f = fg + self.period_s * (fdot + corr + self._fbias)
        self._f_pred = f if math.isfinite(f) else None  # a NaN reading never sticks

    def _branch_gains(self, x: float, p1: float, p2: float, ps: float) -> tuple[float, float]:
        """dFg/dt per volt of opening (N/s/V) for a positive and a negative opening at this
        sample: _force_to_command's Kq on each branch of the orifice law."""
        g = self._beta_e * self._cv
        return g * self._orifice_nu(x, p1, p2, ps, True), g * self._orifice_nu(x, p1, p2, ps, False)

    def update(self, meas: Measurement, setpoint_m: float) -> ControlOutput:
        x, p1, p2 = meas.position_m, meas.p1_pa, meas.p2_pa
        ps = self._ps if meas.ps_pa is None else meas.ps_pa
        fg_meas = self._ap * p1 - self._ah * p2
        fg = self.force_estimate(fg_meas) if self._fband > 0.0 else fg_meas
        if self._design_slow is not None:
            self._schedule_slow_ramp(setpoint_m)
        if self._obs_wo_i:
            # change 17: once the reference has stopped (|vd| k <= q/10, last period's vd) the
            # observer leaves out OBSERVER_INTEGRAL_FRACTION of what the integral has added to
            # the force since
            stopped = abs(self.prefilter.vd) * self._k <= 0.1 * self._q
            if not stopped:
                self._i_latched = self.integral_n
            f_obs = fg - OBSERVER_INTEGRAL_FRACTION * (self.integral_n - self._i_latched)
            if self._obs_ff:
                # change 19: the friction the law feeds forward (last period's) is a known force
                f_obs -= self._ff_prev
            if self._stuck_c > 0.0:
                # change 19: less of the force change while the axis is stuck
                f_obs = self._stuck_input(x, f_obs, stopped)
            v = self.velocity.update(x, f_obs)
        else:
            v = self.velocity.update(x, fg)
        xd, vd, ad = self.prefilter.update(setpoint_m)
        e1 = x - xd
        # change 21: a ramp slow enough that the loop sees single codes
        self._slow_ramp = (self.prefilter.ramp and abs(self.prefilter.ramp_rate)
                           <= self._k * max(RAMP_SLOW_QUANTA * self._q, RAMP_SLOW_MIN_M))
        de1 = v - vd
        e2 = de1 + self._k * e1
        ff_hat = self._friction(v, vd, e1, e2)
        self._ff_prev = ff_hat
        h, k, m = self._h, self._k, self._m
        fd = -h * e2 + ff_hat + m * (ad - k * de1) + self.integral_n
        jd = self.prefilter.jd
        fd_rate = h * ad + m * jd + m * k * ad - h * k * vd
        fdot = fd_rate - self._kf * (fg - fd)
        opening = self._force_to_command(fdot, x, v, p1, p2, ps)
        ul = self._lead.command(opening)
        if self._dgain > 0.0:
            # transport delay: the previous command holds for d; part of the average-opening
            # correction (gamma d/(T-d)) (u - u_prev), gamma = delay_compensation < 1
            ul += self._dgain * (ul - self._u_prev)
        u, sat = self._saturate(ul)
        self._lead.sent(u)
        self._u_prev = u
        if self._fband > 0.0:
            self._predict_force(fg, fdot, opening, u, x, p1, p2, ps)
        if self.has_integral and not sat and self._ki > 0.0:
            # change 21: no dead zone on a ramp
            e1i = e1 if (self.prefilter.ramp and not RAMP_INTEGRAL_DEADZONE) else _deadzone(e1, self._q)
            fi = self.integral_n - self._ki * e1i * self.period_s
            lim = self._ilim
            self.integral_n = lim if fi > lim else (-lim if fi < -lim else fi)
        self._after(v, vd, e1, e2, sat)
        out = ControlOutput(
            command_v=u,
            reference_m=xd,
            tracking_error_m=e1,
            velocity_estimate_m_per_s=v,
            hydraulic_force_n=fg_meas,
            force_demand_n=fd,
            friction_estimate_n=ff_hat,
            z0_hat_m=self._z0(),
            z1_hat_m=self._z1(),
            sigma0_hat=self._s0(),
            sigma1_hat=self._s1(),
            beta_hat=self._b(),
            saturated=sat,
        )
        self.last_output = out
        return out

    def _stuck_input(self, x: float, f_obs: float, stopped: bool) -> float:
        """Change 19: the observer's force input in the stuck regime. While the reference has
        stopped and the readings moved at most STUCK_QUANTA quanta over STUCK_WINDOW periods,
        the input is `f - c (f - f0)`, f0 the input when the regime began, c the design's
        observer_stuck_fraction (the part of a force change a stuck axis' presliding spring
        takes). When the regime ends, the left-out force is handed to the observer's
        disturbance state (the same prediction, so the switch is bumpless) and the input is
        f again."""
        xs, i = self._xs, self._xi
        j = i + 1 if i < STUCK_WINDOW else 0
        xs[i] = x
        self._xi = j
        f0 = self._stuck_f0
        if stopped and abs(x - xs[j]) <= self._still_band:
            if f0 is None:
                self._stuck_f0 = f_obs
                self._stuck_left = 0.0
                return f_obs
            self._stuck_left = left = self._stuck_c * (f_obs - f0)
            return f_obs - left
        if f0 is not None:
            self._stuck_f0 = None
            # the observer predicted with f - left last period: the same prediction is f with
            # the disturbance moved by -left/m
            self.velocity.d -= self._stuck_left / self._m
        return f_obs

    def _z0(self) -> float:
        return 0.0

    _z1 = _s0 = _s1 = _b = _z0


class UncompensatedController(_Cascade):
    """Baseline (a): the robust cascade, integral action, no friction compensation."""

    kind = "uncompensated"


class StaticFrictionController(_Cascade):
    """Baseline (b): the cascade plus static friction feedforward from the parameter file.

    Ff_ff = (Fc + (Fs - Fc) exp(-(vd/vs)^2)) tanh(vd / v_eps) + sigma2 vd on the reference
    velocity vd (feedforward: it adds no loop gain), v_eps = static_ff_velocity_eps_m_per_s
    (1 um/s: a tenth of the slow ramp's speed; vd is smooth, so no chatter). What industry does
    first; the integral action takes what the static model misses.
    """

    kind = "static_ff"

    def __init__(self, params: SystemParams, period_s: float) -> None:
        super().__init__(params, period_s)
        f = params.friction
        self._fc, self._dfs, self._s2 = f.coulomb_n, f.static_n - f.coulomb_n, f.sigma2_ns_per_m
        self._inv_vs2 = 1.0 / (f.stribeck_velocity_m_per_s**2)
        self._inv_veps = 1.0 / params.controller.static_ff_velocity_eps_m_per_s
        self._last_ff = 0.0

    def _friction(self, v: float, vd: float, e1: float, e2: float) -> float:
        return (self._fc + self._dfs * math.exp(-vd * vd * self._inv_vs2)) * math.tanh(vd * self._inv_veps) + self._s2 * vd


_PAPER_FRICTION = FrictionParams()


class AdaptiveLuGreController(_Cascade):
    """Robust dual-observer adaptive LuGre compensator (docs/controller.md, "Equations").

    The paper's structure -- two LuGre observers z0, z1, adaptive sigma0, sigma1,
    beta = sigma1 + sigma2, the cascade with an inner force loop -- with the changes the
    analysis asks for: regressors on the reference (desired-compensation form: the
    friction estimate adds no loop gain), the z0 injection scaled so its integral gain is
    the designed Ki whatever sigma0, the z1 injection rate bounded by k and its term by
    |vd|, adaptation with dead zone, sigma-modification, freezing while saturated or
    clamped, and a tighter projection.

    With `compensate=False` it is the uncompensated baseline (kept for old callers).
    """

    kind = "compensated"
    has_integral = True  # the paper's z0 injection (integral gain sigma0 k) -> designed Ki
    friction_in_observer = True  # change 19

    def __new__(cls, params: SystemParams, period_s: float, compensate: bool = True):
        if not compensate and cls is AdaptiveLuGreController:
            return UncompensatedController(params, period_s)
        return super().__new__(cls)

    def __init__(self, params: SystemParams, period_s: float, compensate: bool = True) -> None:
        super().__init__(params, period_s)
        self.compensate = True
        cp = params.controller
        self.friction = LuGre(params.friction)
        f = params.friction
        nominal = (f.sigma0_n_per_m, f.sigma1_ns_per_m, f.sigma1_ns_per_m + f.sigma2_ns_per_m)
        self._nominal = nominal
        # Normalised adaptation: gamma_i (theta_i / theta_i,paper)^2, so the relative rate
        # theta_i'/theta_i does not depend on the seal (the gains were chosen on the
        # paper's sigma0 = 1.2e5; at 1e8 the raw gains would adapt 7e5 times slower).
        ref = _PAPER_FRICTION
        refs = (ref.sigma0_n_per_m, ref.sigma1_ns_per_m, ref.sigma1_ns_per_m + ref.sigma2_ns_per_m)
        scale = [(n / r) ** 2 if cp.normalised_adaptation else 1.0 for n, r in zip(nominal, refs)]
        self._g0, self._g1, self._gb = cp.gamma0 * scale[0], cp.gamma1 * scale[1], cp.gamma_beta * scale[2]
        self._lo = tuple(cp.robust_lower_factor * n for n in nominal)
        self._hi = tuple(cp.robust_upper_factor * n for n in nominal)
        self._z_max = cp.z_bound_factor * self.friction.z_bound()
        self._leak = cp.adaptation_leak_per_s
        self._dz2 = cp.adaptation_deadzone_quanta * self._k * self._q
        self._rho_max = self._z1_ratio() * self._h
        self._f_cap = cp.static_feedforward_fraction * f.static_n
        # change 21: on a ramp the cap is RAMP_FEEDFORWARD_FRACTION Fs (a sliding axis' friction
        # reaches Fs at v << vs, and 0.99 Fs left 1 % of it to the slow integral: a 0.27 um
        # dip on 1e8 / 300-450 N at 0.01 mm/s); after the ramp the extra decays to 0
        # (fine encoders only, q <= velocity_reference_quantum_m: with 0.1 um the 1 mm/s ramp on
        # 1e8 / 600-900 N went 0.037 -> 0.45 um, the jittering axis' friction below the model's)
        self._ramp_cap_max = 0.0 if observer_without_integral(params) else max(
            0.0, (RAMP_FEEDFORWARD_FRACTION - cp.static_feedforward_fraction) * f.static_n)
        self._ramp_cap_decay = math.exp(-self.period_s / RAMP_CAP_RETURN_S) if RAMP_CAP_RETURN_S > 0.0 else 0.0
        # The bristle observer z0 is driven by vr = vd - c k dz(e1, w) (docs/controller.md,
        # change 11): beyond w = band * q of error the estimate follows the motion the loop asks
        # for, so a held breakaway force flips when the axis must go back.
        self._vr_c = cp.bristle_correction_gain
        # (ideal sensors, q = 0: the wire's 1 nm, so the band and the |vd| gate never vanish)
        self._vr_band = cp.bristle_correction_band_quanta * max(self._q, 1e-9)
        self._vr_rearm = self._vr_band  # re-armed outside the band (for 20 ms: no dither does that)
        self._vr_settle = max(1, int(round(0.02 / self.period_s)))  # 20 ms in the band: settled
        self.reset(0.0)


    def _apply_design(self, dsg: CascadeDesign) -> None:
        super()._apply_design(dsg)
        if hasattr(self, "_q"):
            self._dz2 = self.params.controller.adaptation_deadzone_quanta * self._k * self._q
            self._rho_max = self._z1_ratio() * self._h

    def _z1_ratio(self) -> float:
        """z1_injection_gain_ratio, scaled with the velocity observer's bandwidth (the
        injection is a velocity-error feedback: coarse encoders get less of it)."""
        cp = self.params.controller
        return cp.z1_injection_gain_ratio * self.design.velocity_rad_per_s / cp.velocity_observer_rad_per_s

    def reset(self, position_m: float) -> None:
        super().reset(position_m)
        self.z0_hat = 0.0
        self.z1_hat = 0.0
        self.sigma0_hat, self.sigma1_hat, self.beta_hat = self._nominal
        self._vr_armed, self._vr_inside, self._vr_out = False, 0, 0
        self._ramp_cap_extra = 0.0
        self._slow_ramp = False
        self._v_seen = 0.0

    def _z0(self) -> float:
        return self.z0_hat

    def _z1(self) -> float:
        return self.z1_hat

    def _s0(self) -> float:
        return self.sigma0_hat

    def _s1(self) -> float:
        return self.sigma1_hat

    def _b(self) -> float:
        return self.beta_hat

    def bristle_rate_term(self, vd: float) -> float:
        """(|vd|/g(vd)) z1_hat bounded to +-|vd| (its physical range for |z1| <= g)."""
        rz = self.friction.rate(vd) * self.z1_hat
        a = abs(vd)
        return a if rz > a else (-a if rz < -a else rz)

    def bristle_force(self) -> float:
        """sigma0^ z0^, bounded to +-kappa Fs: at rest the law never feeds forward the whole
        breakaway force (which would hold a stiff axis on the edge of sliding)."""
        f = self.sigma0_hat * self.z0_hat
        c = self._f_cap + self._ramp_cap_extra
        return c if f > c else (-c if f < -c else f)

    def friction_estimate(self, vd: float) -> float:
        """sat(sigma0^ z0^) - sigma1^ sat(|vd|/g z1^) + beta^ vd: the friction fed forward."""
        return self.bristle_force() - self.sigma1_hat * self.bristle_rate_term(vd) + self.beta_hat * vd

    def _friction(self, v: float, vd: float, e1: float, e2: float) -> float:
        self._v_seen = v
        # change 21: the cap's extra follows the ramp flag (set by this period's prefilter update)
        self._ramp_cap_extra = self._ramp_cap_max if self.prefilter.ramp else self._ramp_cap_extra * self._ramp_cap_decay
        return self.friction_estimate(vd)

    def _after(self, v: float, vd: float, e1: float, e2: float, saturated: bool) -> None:
        self.adapt(vd, e1, e2, self.period_s, saturated)

    def adapt(self, vd: float, e1: float, e2: float, T: float, saturated: bool = False) -> None:
        """Observers and adaptive laws over one period (docs/controller.md, Equations)."""
        fr = self.friction
        r = fr.rate(vd)
        z0, z1 = self.z0_hat, self.z1_hat
        zmax = self._z_max
        if not saturated:
            e2a = _deadzone(e2, self._dz2)
            leak = self._leak
            nom = self._nominal
            lo, hi = self._lo, self._hi
            s0, s1, bb = self.sigma0_hat, self.sigma1_hat, self.beta_hat
            if -zmax < z0 < zmax:
                s0 = s0 - (self._g0 * z0 * e2a + leak * (s0 - nom[0])) * T
            rz = self.bristle_rate_term(vd)
            if -zmax < z1 < zmax:
                s1 = s1 + (self._g1 * rz * e2a - leak * (s1 - nom[1])) * T
            bb = bb - (self._gb * vd * e2a + leak * (bb - nom[2])) * T
            self.sigma0_hat = min(hi[0], max(lo[0], s0))
            self.sigma1_hat = min(hi[1], max(lo[1], s1))
            self.beta_hat = min(hi[2], max(lo[2], bb))
            inj1 = min(r, self._rho_max / self.sigma1_hat) * e2a
        else:
            inj1 = 0.0
        vr = vd
        if self._vr_c > 0.0:
            # Only once the reference has (nearly) stopped, |vd| <= c k w (a move's transient and
            # ramps keep the desired-compensation form), never while saturated, and once per
            # move: the first time the axis is inside the band it is disarmed until the
            # reference moves again (measured: left armed at rest, it dithered 4-37 nm).
            ck = self._vr_c * self._k
            if abs(vd) > ck * self._vr_band:
                self._vr_armed, self._vr_inside, self._vr_out = True, 0, 0
            elif self._vr_armed and not saturated:
                if -self._vr_band <= e1 <= self._vr_band:
                    # disarmed once the axis has stayed in the band for a settle time (an
                    # overshoot passes through it in a few periods)
                    self._vr_inside += 1
                    if self._vr_inside >= self._vr_settle:
                        self._vr_armed = False
                else:
                    self._vr_inside = 0
                    vr = vd - ck * _deadzone(e1, self._vr_band)
            elif not self._vr_armed:
                # re-armed when a disarmed axis has stayed outside twice the band for a settle
                # time: it crept through the band (20 ms inside while still moving, so disarmed) or
                # walked away after settling, and the held bristle force may point the wrong way
                # (measured: random plant 1 of seed 91 ended 243 um short, walking away, with
                # -0.99 Fs held). A dither around the band never stays out that long.
                if saturated or -self._vr_rearm <= e1 <= self._vr_rearm:
                    self._vr_out = 0
                else:
                    self._vr_out += 1
                    if self._vr_out >= self._vr_settle:
                        self._vr_armed, self._vr_inside, self._vr_out = True, 0, 0
        if OVERSHOOT_BRISTLE_Z > 0.0 and not saturated and not self._slow_ramp and self._vr_c > 0.0:
            # change 23: an axis past the reference in the direction the held bristle force pushes,
            # by more than w = OVERSHOOT_BRISTLE_Z Fs/sigma0 (presliding cannot explain it), still
            # moving away at |v| < OVERSHOOT_BRISTLE_VS vs, shows that force is more than the seal's
            w = max(self._vr_band, OVERSHOOT_BRISTLE_Z * self.friction.z_bound())
            if e1 * z0 > 0.0 and abs(e1) > w and not self.prefilter.ramp and self._v_seen * e1 > 0.0 \
                    and abs(self._v_seen) < OVERSHOOT_BRISTLE_VS * self.params.friction.stribeck_velocity_m_per_s:
                vr = vd - OVERSHOOT_BRISTLE_GAIN * self._k * _deadzone(e1, w)
        if RAMP_BRISTLE_GAIN > 0.0 and self._slow_ramp and not saturated:
            # change 21: on a ramp z0 is driven by the velocity the loop asks for beyond a band
            # of one quantum (c = RAMP_BRISTLE_GAIN); change 11's bookkeeping above runs as before
            vr = vd - RAMP_BRISTLE_GAIN * self._k * _deadzone(e1, RAMP_BRISTLE_BAND_QUANTA * max(self._q, 1e-9))
        self.z0_hat = min(zmax, max(-zmax, fr.step_z(vr, z0, T)))
        self.z1_hat = min(zmax, max(-zmax, fr.step_z(vd, z1, T, injection=inj1)))

    def diagnostics(self) -> dict[str, Any]:
        d = super().diagnostics()
        d.update(z0_hat_m=self.z0_hat, z1_hat_m=self.z1_hat, sigma0_hat=self.sigma0_hat,
                 sigma1_hat=self.sigma1_hat, beta_hat=self.beta_hat, bristle_force_n=self.bristle_force())
        return d


@dataclass(frozen=True)
class PIDDesign:
    kp_v_per_m: float
    ki_v_per_m_s: float
    kd_v_s_per_m: float
    kff_v_s_per_m: float  # velocity feedforward: 1 / (valve velocity gain)
    velocity_gain_m_per_s_v: float
    hydraulic_rad_per_s: float
    hydraulic_damping: float
    kpf_v_per_n: float = 0.0  # load-pressure (force) feedback
    bandwidth_rad_per_s: float = 0.0  # the placed quadruple pole (0: not placed)
    velocity_rad_per_s: float = 0.0  # velocity observer bandwidth
    force_observer_rad_per_s: float = 0.0  # the pressure feedback's force observer (0: raw force)
    noise_position_rms_m: float = math.nan  # the design's predicted rest dither from the sensors (pid_noise_rms)
    noise_command_rms_v: float = math.nan
    force_gain: float = 1.0  # the force observer's correction gain per period, 1 - exp(-w_f T) (1: off)


def _pid_velocity_bandwidth(params: SystemParams) -> float:
    """The velocity observer of the PID: the cascade's encoder rule (docs/controller.md)."""
    cp = params.controller
    wv = cp.velocity_observer_rad_per_s
    q = params.sensors.position_quantum_m
    if q > cp.velocity_reference_quantum_m:
        wv *= math.sqrt(cp.velocity_reference_quantum_m / q)
    return wv


def design_pid(params: SystemParams, period_s: float) -> PIDDesign:
    """PID + velocity feedforward + load-pressure feedback, tuned per plant (docs/controller.md).

    The valve makes the sliding axis a velocity source, Kv = Ksv Ka / Ap sqrt(2 (ps - p1_rest)/ps)
    (m/s per V), behind the hydraulic resonance wh = sqrt(Kh/m), Kh = beta (Ap^2/V1 + Ah^2/V2),
    damping zeta_h = Kce/Ap sqrt(beta m / Vt) (+ viscous): 7 Hz and 0.12 on the paper's axis.
    A PI on position alone cannot damp that mode: the classic gain-margin rule Kp = zeta_h wh / Kv
    gives a 5 rad/s loop that never settles a 1 mm step in 0.5 s, and the same sampled-data
    search as below, with Kd = Kpf = 0, finds no PI that decays faster than about 9 rad/s.
    So the baseline feeds back the load pressure as well (what industrial hydraulic axis
    controllers call pressure or damping feedback):

      u = Kff vd + Kp e + Ki int(e) + Kd (vd - v_hat) - Kpf (Fg - m ad - sigma2 vd)

    1. Pole placement on the linear sliding axis (loop_design.pid_pole_placement): all four
       poles at -w.
    2. w: the largest on the grid w_max 0.96^i for which the linearised sampled-data loop
       (loop_design.pid_loop_matrix: hold, observer, spool, delay) is stable with gain margin
       outer_gain_margin on the cascade's robustness set (bristles stuck with sigma0 x1, x2, /2,
       or sliding; spool +-20 %; modelled delay +- delay_error_s): the PID is held to the same
       robustness as the cascade.
    3. Velocity observer sized for the encoder (the cascade's rule), velocity feedforward 1/Kv.
    4. Quantised pressures (noise std at most the quantum): the pressure feedback and the velocity
       observer take a force estimate (PIDController.force_estimate) of bandwidth w_f from
       PID_FORCE_OBSERVER_RAD_PER_S, steps 1-2 rerun with it in the loop; of the candidates
       that keep the raw force's w (PID_FORCE_OBSERVER_MIN_BANDWIDTH_RATIO), the one with the
       smallest predicted rest dither (loop_design.pid_noise_rms). docs/controller.md,
       change 16.

    pid_auto_tune = false: the file's pid_* gains as they are (no pressure feedback).
    """
    cyl, val, cp = params.cylinder, params.valve, params.controller
    # Velocity per volt in steady unloaded motion: the orifice law's gain is matched at a
    # drop of ps/2 (ValveParams.orifice_coefficient), the cap side sees ps - p1_rest.
    p1_rest, _ = cyl.rest_pressures_pa()
    drop = cyl.supply_pressure_pa - cyl.tank_pressure_pa
    kv = val.flow_gain_m3_per_s_v / cyl.area_cap_m2 * math.sqrt(2.0 * (cyl.supply_pressure_pa - p1_rest) / drop)
    ap, ah = cyl.area_cap_m2, cyl.area_rod_m2
    kh = cyl.bulk_modulus_pa * (ap * ap / cyl.chamber1_dead_volume_m3 + ah * ah / cyl.chamber2_dead_volume_m3)
    wh = math.sqrt(kh / cyl.mass_kg)
    zeta = val.kce_m3_per_s_pa / ap * math.sqrt(cyl.bulk_modulus_pa * cyl.mass_kg / cyl.total_volume_m3)
    zeta += params.friction.sigma2_ns_per_m / (2.0 * math.sqrt(kh * cyl.mass_kg))
    wv = _pid_velocity_bandwidth(params)
    if not cp.pid_auto_tune:
        return PIDDesign(cp.pid_kp_v_per_m, cp.pid_ki_v_per_m_s, cp.pid_kd_v_s_per_m, 1.0 / kv, kv, wh, zeta,
                         0.0, 0.0, wv)
    T = float(period_s)
    best, w_raw = None, None
    # the force observer only where the pressure readings' error is their quantum (a wire's
    # 125 Pa): with 5 kPa of sensor noise its clip band is 7 N wide and the random plants
    # overshot more with it (docs/controller.md, change 16)
    sn = params.sensors
    # ... and not with a modelled transport delay: the matrix's delay cells of 0.5-1 ms on
    # 1e8 N/m turned into 0.1-0.4 mm limit cycles with it (change 16)
    quantised = (sn.pressure_quantum_pa > 0.0 and sn.pressure_noise_std_pa <= sn.pressure_quantum_pa
                 and cp.command_delay_s <= 0.0)
    for wf in (PID_FORCE_OBSERVER_RAD_PER_S if quantised else (0.0,)):
        kp, ki, kd, kpf, w = _pid_gains(params, T, wv, wf)
        if w_raw is None:
            w_raw = w
        elif w < PID_FORCE_OBSERVER_MIN_BANDWIDTH_RATIO * w_raw:
            continue
        sx, su = _pid_noise(params, T, wv, wf, kp, ki, kd, kpf)
        if best is None or sx < best[6]:
            best = (kp, ki, kd, kpf, w, wf, sx, su)
    kp, ki, kd, kpf, w, wf, sx, su = best
    return PIDDesign(kp, ki, kd, 1.0 / kv, kv, wh, zeta, kpf, w, wv, wf, sx, su, _gain_of(wf, T))


PID_BANDWIDTH_MAX_RAD_PER_S = 400.0
# the force observer's candidate bandwidths (rad/s; 0: the measured force as it is)
PID_FORCE_OBSERVER_RAD_PER_S = (0.0, 300.0, 100.0, 30.0)
# a candidate is taken only if it keeps the raw force's bandwidth w (0.8 was measured and left
# out: the stiff rows lost 12-15 % of w, docs/controller.md change 16)
PID_FORCE_OBSERVER_MIN_BANDWIDTH_RATIO = 0.999


def _gain_of(wf: float, T: float) -> float:
    return 1.0 - math.exp(-wf * T) if wf > 0.0 else 1.0


def _pid_sensor_noise(params: SystemParams) -> tuple[float, float]:
    """Standard deviations of the position and force reading errors: quantum / sqrt(12) and
    noise, the force's from both pressure readings (Ap p1 - Ah p2)."""
    s, cyl = params.sensors, params.cylinder
    sx = math.hypot(s.position_quantum_m / math.sqrt(12.0), s.position_noise_std_m)
    sp = math.hypot(s.pressure_quantum_pa / math.sqrt(12.0), s.pressure_noise_std_pa)
    return sx, math.hypot(cyl.area_cap_m2, cyl.area_rod_m2) * sp


def _linear_pid(params: SystemParams, T: float, wv: float, wf: float, kp, ki, kd, kpf):
    from .loop_design import LinearPID, force_constants

    kq, kh = force_constants(params)
    return LinearPID(T, params.cylinder.mass_kg, kp, ki, kd, kpf, wv, _gain_of(wf, T), kq, kh,
                     params.valve.spool_time_constant_s, params.controller.command_delay_s)


def _pid_noise(params: SystemParams, T: float, wv: float, wf: float, kp, ki, kd, kpf) -> tuple[float, float]:
    """RMS of the true position and command at rest from the sensors' reading errors, on the
    nominal stuck plant (loop_design.pid_noise_rms)."""
    from .loop_design import LinearPlant, force_constants, pid_noise_rms

    f = params.friction
    kq, kh = force_constants(params)
    plant = LinearPlant(params.cylinder.mass_kg, f.sigma0_n_per_m, f.sigma1_ns_per_m + f.sigma2_ns_per_m, kq, kh,
                        params.valve.spool_time_constant_s, params.controller.command_delay_s)
    sx, sf = _pid_sensor_noise(params)
    return pid_noise_rms(plant, _linear_pid(params, T, wv, wf, kp, ki, kd, kpf), sx, sf)


@functools.lru_cache(maxsize=256)
def _pid_gains(params: SystemParams, T: float, wv: float, wf: float = 0.0) -> tuple[float, float, float, float, float]:
    from .loop_design import LinearPlant, force_constants, pid_loop_matrix, pid_pole_placement

    import numpy as np

    cp, f = params.controller, params.friction
    m = params.cylinder.mass_kg
    kq, kh = force_constants(params)
    tau = params.valve.spool_time_constant_s
    taus = (tau,) if tau <= 0.0 else (0.8 * tau, 1.2 * tau)
    d, e = cp.command_delay_s, cp.delay_error_s
    delays = (d,) if d <= 0.0 else tuple(sorted({max(0.0, d - e), d, min(0.95 * T, d + e)}))
    frictions = [(s0, f.sigma1_ns_per_m + f.sigma2_ns_per_m)
                 for s0 in (f.sigma0_n_per_m, 2.0 * f.sigma0_n_per_m, 0.5 * f.sigma0_n_per_m)]
    frictions.append((0.0, f.sigma2_ns_per_m))
    plants = [LinearPlant(m, kk, c, kq, kh, t, dd) for kk, c in frictions for t in taus for dd in delays]
    gm = max(1.0, cp.outer_gain_margin)

    def stable(w: float) -> tuple[float, float, float, float] | None:
        kp, ki, kd, kpf = pid_pole_placement(m, f.sigma2_ns_per_m, kq, kh, w)
        kd, kpf = max(0.0, kd), max(0.0, kpf)
        ctl = _linear_pid(params, T, wv, wf, kp, ki, kd, kpf)
        for p in plants:
            for g in (1.0, gm):
                if np.max(np.abs(np.linalg.eigvals(pid_loop_matrix(p, ctl, g)))) >= 1.0:
                    return None
        return kp, ki, kd, kpf

    w = min(PID_BANDWIDTH_MAX_RAD_PER_S, 0.25 * wv)
    while w > 1.0:
        g = stable(w)
        if g is not None:
            return (*g, w)
        w *= 0.96
    kp, ki, kd, kpf = pid_pole_placement(m, f.sigma2_ns_per_m, kq, kh, 1.0)
    return kp, ki, max(0.0, kd), max(0.0, kpf), 1.0


class PIDController(_Base):
    """Baseline (c): PID on the position error (D on the velocity estimate) + velocity
    feedforward + load-pressure feedback, in volts. Gains by design_pid (pole placement per
    plant). Integral with conditional anti-windup (frozen while saturated) and clamped to the
    command range."""

    kind = "pid"

    def __init__(self, params: SystemParams, period_s: float) -> None:
        d = design_pid(params, period_s)
        super().__init__(params, period_s, velocity_rad_per_s=d.velocity_rad_per_s, feasible_reference=True)
        self.design = d
        self._kp, self._ki, self._kd, self._kff = d.kp_v_per_m, d.ki_v_per_m_s, d.kd_v_s_per_m, d.kff_v_s_per_m
        self._kpf = d.kpf_v_per_n
        self._c = params.friction.sigma2_ns_per_m
        self._q = params.sensors.position_quantum_m
        # the force observer of the pressure feedback (design_pid): its gain, and the
        # linearised force rate per volt and hydraulic stiffness its prediction uses
        self._fgain = d.force_gain
        self._fq = (self._ap + self._ah) * params.sensors.pressure_quantum_pa
        cp, sn = params.controller, params.sensors
        self._fband = (self._ap + self._ah) * (0.5 * sn.pressure_quantum_pa + cp.force_band_sigmas * sn.pressure_noise_std_pa)
        from .loop_design import force_constants

        self._kq, self._kh = force_constants(params)
        self.reset(0.0)

    def reset(self, position_m: float) -> None:
        super().reset(position_m)
        self._integral = 0.0
        self._f_pred: float | None = None

    def force_estimate(self, fg_measured_n: float) -> float:
        """The force the pressure feedback uses: last period's model prediction moved towards
        the measurement by the observer gain (1: the measurement as it is)."""
        fp = self._f_pred
        if self._fgain >= 1.0 or fp is None:
            return fg_measured_n
        f = fp + self._fgain * (fg_measured_n - fp)
        w = self._fband
        return min(fg_measured_n + w, max(fg_measured_n - w, f))

    def diagnostics(self) -> dict[str, Any]:
        d = super().diagnostics()
        d.update(kp_v_per_m=self._kp, ki_v_per_m_s=self._ki, kd_v_s_per_m=self._kd, kff_v_s_per_m=self._kff,
                 kpf_v_per_n=self._kpf, bandwidth_rad_per_s=self.design.bandwidth_rad_per_s,
                 integral_v=self._ki * self._integral)
        return d

    def update(self, meas: Measurement, setpoint_m: float) -> ControlOutput:
        x = meas.position_m
        fg = self._ap * meas.p1_pa - self._ah * meas.p2_pa
        # the pressure feedback on the force observer's estimate (design_pid sizes its gain
        # for the pressure sensors' quantum and noise: through Kpf the raw 125 Pa readings
        # dithered the paper's axis 4 nm p-p on their own)
        f_hat = self.force_estimate(fg)
        v = self.velocity.update(x, f_hat)
        xd, vd, ad = self.prefilter.update(setpoint_m)
        e = xd - x
        f_err = f_hat - self._m * ad - self._c * vd
        if self._fgain >= 1.0:
            # no observer: the dead zone of one pressure reading's flip, as before (it acts only
            # where the rest force is near 0)
            f_err = _deadzone(f_err, self._fq)
        u_raw = (self._kff * vd + self._kp * e + self._ki * self._integral + self._kd * (vd - v)
                 - self._kpf * f_err)
        u, sat = self._saturate(u_raw)
        if self._fgain < 1.0:
            vt = self._valve
            a, b = vt.affine()
            vt.sent(u)
            ps = self._ps if meas.ps_pa is None else meas.ps_pa
            fp = f_hat + self.period_s * self._force_rate(a + b * u, x, v, meas.p1_pa, meas.p2_pa, ps)
            self._f_pred = fp if math.isfinite(fp) else None
        if not sat and self._ki > 0.0:
            # change 21 (a), as in the cascade: no dead zone while the setpoint is a ramp
            ei = e if (self.prefilter.ramp and not RAMP_INTEGRAL_DEADZONE) else _deadzone(e, self._q)
            self._integral += ei * self.period_s
            lim = self._usat / self._ki
            self._integral = min(lim, max(-lim, self._integral))
        out = ControlOutput(
            command_v=u,
            reference_m=xd,
            tracking_error_m=-e,
            velocity_estimate_m_per_s=v,
            hydraulic_force_n=fg,
            force_demand_n=self._m * ad + self._c * vd,
            friction_estimate_n=0.0,
            z0_hat_m=0.0,
            z1_hat_m=0.0,
            sigma0_hat=0.0,
            sigma1_hat=0.0,
            beta_hat=0.0,
            saturated=sat,
        )
        self.last_output = out
        return out


# --- registry ---------------------------------------------------------------------------

def _make_compensated(params: SystemParams, period_s: float) -> Any:
    """The compensated law; for a coarse encoder (coarse_velocity_observer) its move/rest
    schedule of two designs (change 22, ehs_hil.control.move_rest)."""
    if coarse_velocity_observer(params) and MOVE_REST_SCHEDULE:
        from .move_rest import MoveRestController

        return MoveRestController(params, period_s)
    return AdaptiveLuGreController(params, period_s)


# change 22: the compensated law's move/rest schedule for coarse encoders
MOVE_REST_SCHEDULE = True

register_controller("compensated", "robust dual-observer adaptive LuGre compensator (the project's law)")(
    _make_compensated
)
register_controller("uncompensated", "baseline a: the same cascade with integral action, no friction compensation")(
    lambda params, period_s: UncompensatedController(params, period_s)
)
register_controller("static_ff", "baseline b: the same cascade plus static Coulomb+Stribeck+viscous feedforward")(
    lambda params, period_s: StaticFrictionController(params, period_s)
)
register_controller("pid", "baseline c: PID + velocity feedforward + load-pressure feedback, gains by pole placement per plant")(
    lambda params, period_s: PIDController(params, period_s)
)
register_controller("paper", "the paper's law as first implemented (exact valve inversion, unit injections)")(
    lambda params, period_s: PaperAdaptiveLuGreController(params, period_s)
)


def make_controller(kind: str, params: SystemParams, period_s: float) -> Any:
    """Build a registered controller by name (controller_names() lists them)."""
    return _registry_make(kind, params, period_s)


__all__ = [
    "CONTROLLER_KINDS", "Measurement", "ControlOutput", "AdaptiveLuGreController", "UncompensatedController",
    "StaticFrictionController", "PIDController", "PaperAdaptiveLuGreController", "CascadeDesign", "PIDDesign",
    "design_cascade", "design_pid", "make_controller", "controller_names",
]
