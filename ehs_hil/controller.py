"""Position controllers: the paper's dual-observer adaptive LuGre compensator and baselines.

Each controller is a plain object stepped once per control period:

    out = ctl.update(Measurement(position_m, p1_pa, p2_pa), setpoint_m)
    out.command_v  -> the valve command to hold until the next period

`update` is a pure function of the measurement, the setpoint and the controller's own
state (no clock, no bus, no plant truth), so the in-process simulation, the CAN process and
log replay drive the very same object. docs/controller.md derives the law and lists the
implementation choices (inner force loop, discretisation, projection).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .filters import Prefilter, VelocityObserver
from .friction import LuGre
from .hydraulics import regularised_sqrt
from .params import SystemParams

CONTROLLER_KINDS = ("compensated", "uncompensated", "pid")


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

    __slots__ = ("ideal", "_t", "_d", "_e1", "_e2", "_q1", "_q2", "_b", "u0", "sp0")

    def __init__(self, tau_s: float, delay_s: float, period_s: float) -> None:
        if not 0.0 <= delay_s < period_s:
            raise ValueError(f"controller.command_delay_s must be in [0, period), got {delay_s!r}")
        self.ideal = tau_s == 0.0 and delay_s == 0.0
        self._t, self._d = period_s, delay_s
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

    def sent(self, u: float) -> None:
        """Advance the model by one period with u sent now."""
        sp_d = self.u0 + (self.sp0 - self.u0) * self._e1
        self.sp0 = u + (sp_d - u) * self._e2
        self.u0 = u


class _Base:
    """Shared pieces: prefilter, velocity observer, valve inversion, saturation."""

    kind = "base"

    def __init__(self, params: SystemParams, period_s: float) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"control period must be > 0 s, got {period_s!r}")
        self.params = params
        self.period_s = float(period_s)
        cp, cyl, val = params.controller, params.cylinder, params.valve
        self.prefilter = Prefilter(cp.prefilter_rad_per_s, period_s, cp.prefilter_order)
        self.velocity = VelocityObserver(cp.velocity_observer_rad_per_s, period_s, cyl.mass_kg)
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

    def reset(self, position_m: float) -> None:
        """Start from rest at the measured position: no integrator carries old state.

        Called whenever the drive (re-)enters ACTIVE, so nothing winds up while the valve
        is not commanded.
        """
        self.prefilter.reset(position_m)
        self.velocity.reset(position_m)
        self._valve.reset()
        self.last_output = None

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
        lam, inv, floor = self._dp_lam, self._inv_sqrt_lam, self._sqrt_floor
        if num >= 0.0:
            s1, s2 = regularised_sqrt(ps - p1, lam, inv), regularised_sqrt(p2 - self._pt, lam, inv)
        else:
            s1, s2 = regularised_sqrt(p1 - self._pt, lam, inv), regularised_sqrt(ps - p2, lam, inv)
        nu = ap * max(s1, floor) / v1 + ah * max(s2, floor) / v2
        return num / (self._cv * nu)

    def _saturate(self, u: float) -> tuple[float, bool]:
        if u > self._usat:
            return self._usat, True
        if u < -self._usat:
            return -self._usat, True
        if u != u:  # NaN must never reach a valve
            return 0.0, True
        return u, False


class AdaptiveLuGreController(_Base):
    """Dual-observer adaptive LuGre friction compensator, equations (21)-(31).

    With `compensate=False` it is the same law with every friction term removed (no
    observers, no adaptation): the honest baseline for the benefit of compensation.
    """

    def __init__(self, params: SystemParams, period_s: float, compensate: bool = True) -> None:
        super().__init__(params, period_s)
        self.compensate = bool(compensate)
        self.kind = "compensated" if compensate else "uncompensated"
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


class PIDController(_Base):
    """Tuned PID baseline on position error, in volts; derivative on the velocity estimate.

    The valve makes the cylinder a velocity source (1 V moves it about 1.7 m/s), so P acts
    as a velocity loop gain; the lightly damped hydraulic resonance (about 45-57 rad/s)
    limits it. Integral with conditional anti-windup (frozen while saturated).
    """

    kind = "pid"

    def __init__(self, params: SystemParams, period_s: float) -> None:
        super().__init__(params, period_s)
        cp = params.controller
        self._kp, self._ki, self._kd = cp.pid_kp_v_per_m, cp.pid_ki_v_per_m_s, cp.pid_kd_v_s_per_m
        self.reset(0.0)

    def reset(self, position_m: float) -> None:
        super().reset(position_m)
        self._integral = 0.0

    def update(self, meas: Measurement, setpoint_m: float) -> ControlOutput:
        x = meas.position_m
        fg = self._ap * meas.p1_pa - self._ah * meas.p2_pa
        v = self.velocity.update(x, fg)
        xd, vd, _ = self.prefilter.update(setpoint_m)
        e = xd - x
        u_raw = self._kp * e + self._ki * self._integral + self._kd * (vd - v)
        u, sat = self._saturate(u_raw)
        if not sat:
            self._integral += e * self.period_s
        out = ControlOutput(
            command_v=u,
            reference_m=xd,
            tracking_error_m=-e,
            velocity_estimate_m_per_s=v,
            hydraulic_force_n=fg,
            force_demand_n=0.0,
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


def make_controller(kind: str, params: SystemParams, period_s: float) -> AdaptiveLuGreController | PIDController:
    """Build a controller by name: compensated, uncompensated or pid."""
    if kind == "compensated":
        return AdaptiveLuGreController(params, period_s, compensate=True)
    if kind == "uncompensated":
        return AdaptiveLuGreController(params, period_s, compensate=False)
    if kind == "pid":
        return PIDController(params, period_s)
    raise ValueError(f"unknown controller {kind!r}: choose one of {', '.join(CONTROLLER_KINDS)}")
