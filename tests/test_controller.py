"""Properties of the compensator, its observers and filters (docs/controller.md, docs/equations.md section 3)."""

import math

import numpy as np
import pytest

from ehs_hil.control.controller import AdaptiveLuGreController, Measurement, PaperAdaptiveLuGreController, make_controller
from ehs_hil.control.filters import Prefilter, VelocityObserver, zoh
from ehs_hil.physics.friction import LuGre
from ehs_hil.physics.params import FrictionParams, SystemParams
from ehs_hil.physics.plant import CylinderPlant

P = SystemParams()


def _rigid_body_lyapunov_run(flip_tau0=False, t_end=1.0, dt=2e-5):
    """The paper's law (PaperAdaptiveLuGreController: observers on the velocity, unit
    injections, no dead zone or leak) on a rigid-body model (force applied instantly), true
    LuGre differs from the nominal.

    g(v) stays identical (Fc, Fs scaled with sigma0), as the paper's proof assumes.
    Returns V(t) and the integral of the dissipation h e2^2 + sigma0 r z0~^2 + sigma1 r z1~^2.
    """
    scale = 1.3
    true_f = FrictionParams(
        sigma0_n_per_m=scale * P.friction.sigma0_n_per_m,
        sigma1_ns_per_m=0.7 * P.friction.sigma1_ns_per_m,
        sigma2_ns_per_m=2.0 * P.friction.sigma2_ns_per_m,
        coulomb_n=scale * P.friction.coulomb_n,
        static_n=scale * P.friction.static_n,
        stribeck_velocity_m_per_s=P.friction.stribeck_velocity_m_per_s,
    )
    plant_f = LuGre(true_f)
    params = P.replace(controller__gamma0=2e9, controller__gamma1=2e5, controller__gamma_beta=2e5)
    ctl = PaperAdaptiveLuGreController(params, period_s=dt)
    assert plant_f.g(0.01) == pytest.approx(ctl.friction.g(0.01), rel=1e-12)
    m, h, k = P.cylinder.mass_kg, params.controller.h_ns_per_m, params.controller.k_per_s
    s0, s1, beta = true_f.sigma0_n_per_m, true_f.sigma1_ns_per_m, true_f.sigma1_ns_per_m + true_f.sigma2_ns_per_m
    g0, g1, gb = params.controller.gamma0, params.controller.gamma1, params.controller.gamma_beta
    amp, w = 0.02, 2 * math.pi * 1.5

    def ref(t):
        return amp * math.sin(w * t), amp * w * math.cos(w * t), -amp * w * w * math.sin(w * t)

    x, v, z = 2e-4, 0.0, 0.0  # small initial error: large e2 would saturate the observers (projection)
    vs_, dissipation = [], 0.0

    def lyap(t, x, v, z):
        xd, vd, _ = ref(t)
        e2 = (v - vd) + k * (x - xd)
        return (
            0.5 * m * e2 * e2
            + 0.5 * s0 * (z - ctl.z0_hat) ** 2
            + 0.5 * s1 * (z - ctl.z1_hat) ** 2
            + (s0 - ctl.sigma0_hat) ** 2 / (2 * g0)
            + (s1 - ctl.sigma1_hat) ** 2 / (2 * g1)
            + (beta - ctl.beta_hat) ** 2 / (2 * gb)
        )

    def rhs(t, x, v, z):
        xd, vd, ad = ref(t)
        e1, de1 = x - xd, v - vd
        e2 = de1 + k * e1
        force = -h * e2 + ctl.friction_estimate(v) + m * (ad - k * de1)
        return v, (force - plant_f.force(v, z)) / m, plant_f.z_dot(v, z)

    n = int(t_end / dt)
    for i in range(n):
        t = i * dt
        vs_.append(lyap(t, x, v, z))
        xd, vd, _ = ref(t)
        e2 = (v - vd) + k * (x - xd)
        r = plant_f.rate(v)
        dissipation += dt * (h * e2 * e2 + s0 * r * (z - ctl.z0_hat) ** 2 + s1 * r * (z - ctl.z1_hat) ** 2)
        k1 = rhs(t, x, v, z)
        k2 = rhs(t + dt / 2, x + dt / 2 * k1[0], v + dt / 2 * k1[1], z + dt / 2 * k1[2])
        k3 = rhs(t + dt / 2, x + dt / 2 * k2[0], v + dt / 2 * k2[1], z + dt / 2 * k2[2])
        k4 = rhs(t + dt, x + dt * k3[0], v + dt * k3[1], z + dt * k3[2])
        if flip_tau0:
            e2_used = -e2
            z0_keep = ctl.z0_hat
            ctl.adapt(v, e2, dt)
            # redo the z0 observer with the injection sign flipped: tau0 = +e2
            ctl.z0_hat = ctl.friction.step_z(v, z0_keep, dt, injection=-e2_used)
        else:
            ctl.adapt(v, e2, dt)
        x += dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v += dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        z += dt / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
    vs_.append(lyap(n * dt, x, v, z))
    return np.array(vs_), dissipation, ctl


def test_lyapunov_function_never_increases_on_the_rigid_body_model():
    V, dissipation, ctl = _rigid_body_lyapunov_run()
    dV = np.diff(V)
    # never increases beyond integration error (per step, relative to V)
    assert np.max(dV) <= 1e-7 * V[0]
    # and it decreases by exactly the dissipation of the Lyapunov argument (docs/controller.md) (to 1 %):
    # every cross term cancels, or this identity breaks.
    assert V[0] - V[-1] == pytest.approx(dissipation, rel=0.01)
    assert V[-1] < 0.5 * V[0]
    # projection was never needed here (so the test checks the bare adaptive laws)
    lo, hi = ctl._lo, ctl._hi
    assert lo[0] < ctl.sigma0_hat < hi[0] and lo[1] < ctl.sigma1_hat < hi[1] and lo[2] < ctl.beta_hat < hi[2]


def test_a_flipped_observer_sign_breaks_the_lyapunov_identity():
    V, dissipation, _ = _rigid_body_lyapunov_run(flip_tau0=True, t_end=0.3)
    assert abs((V[0] - V[-1]) - dissipation) > 0.05 * dissipation or np.max(np.diff(V)) > 1e-7 * V[0]


def test_prefilter_unity_gain_and_consistent_derivatives():
    dt = 1e-3
    pf = Prefilter(300.0, dt)
    xs, vs, accs = [], [], []
    for _ in range(200):
        x, v, a = pf.update(1e-3)
        xs.append(x)
        vs.append(v)
        accs.append(a)
    assert xs[-1] == pytest.approx(1e-3, rel=1e-9)
    xs, vs, accs = map(np.array, (xs, vs, accs))
    # central differences of x give v, of v give a (to discretisation error)
    assert np.allclose(np.gradient(xs, dt)[5:-5], vs[5:-5], atol=0.03 * vs.max())
    assert np.allclose(np.gradient(vs, dt)[5:-5], accs[5:-5], atol=0.05 * np.abs(accs).max())
    assert np.all(np.diff(xs) >= -1e-15)  # critically damped: no overshoot


def test_zoh_discretisation_of_an_integrator():
    ad, bd = zoh(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), 0.1)
    assert np.allclose(ad, [[1, 0.1], [0, 1]]) and np.allclose(bd[:, 0], [0.005, 0.1])


def test_velocity_observer_poles_and_unbiased_under_constant_force():
    dt, w = 1e-3, 1500.0
    obs = VelocityObserver(w, dt, mass_kg=52.0)
    phi = np.array(obs._phi)
    gain = np.array(obs._gain).reshape(3, 1)
    c = np.array([[1.0, 0.0, 0.0]])
    eig = np.linalg.eigvals((np.eye(3) - gain @ c) @ phi)
    assert np.allclose(np.abs(eig), math.exp(-w * dt), rtol=2e-3)
    # Constant net acceleration with an unknown friction part: velocity estimate converges.
    force, friction, m = 400.0, 300.0, 52.0
    acc = (force - friction) / m
    for i in range(400):
        t = i * dt
        v_est = obs.update(0.5 * acc * t * t, force)
    assert v_est == pytest.approx(acc * 399 * dt, rel=1e-6)


def test_valve_inversion_gives_the_asked_force_rate():
    # The command from _force_to_command, put through the plant's own pressure equations,
    # gives the requested dFg/dt (outside the laminar region and saturation).
    ctl = make_controller("compensated", P, 1e-3)
    plant = CylinderPlant(P)
    cyl = P.cylinder
    rng = np.random.default_rng(3)
    for _ in range(50):
        x = rng.uniform(-0.05, 0.05)
        v = rng.uniform(-0.1, 0.1)
        p1 = rng.uniform(1e6, 15e6)
        p2 = rng.uniform(1e6, 15e6)
        fdot = rng.uniform(-2e5, 2e5)
        u = ctl._force_to_command(fdot, x, v, p1, p2, cyl.supply_pressure_pa)
        _, _, dp1, dp2, _, _ = plant._derivs(x, v, p1, p2, 0.0, 0.0, u, 0.0)
        assert cyl.area_cap_m2 * dp1 - cyl.area_rod_m2 * dp2 == pytest.approx(fdot, rel=1e-3, abs=1.0)


def test_estimates_stay_bounded_under_noise_and_sensor_spikes():
    params = P.replace(sensors__position_noise_std_m=1e-7, sensors__pressure_noise_std_pa=1e5)
    ctl = make_controller("compensated", params, 1e-3)
    plant = CylinderPlant(params)
    rng = np.random.default_rng(0)
    zmax = params.controller.z_bound_factor * params.friction.static_n / params.friction.sigma0_n_per_m
    nominal = (P.friction.sigma0_n_per_m, P.friction.sigma1_ns_per_m, P.friction.sigma1_ns_per_m + P.friction.sigma2_ns_per_m)
    for k in range(3000):
        s = plant.sample()
        x = s.position_m + (rng.normal(0, 1e-3) if k % 97 == 0 else 0.0)  # occasional spike
        out = ctl.update(Measurement(x, s.p1_pa, s.p2_pa), 1e-3 if (k // 500) % 2 else 0.0)
        plant.step(out.command_v, 1e-3)
        assert abs(out.z0_hat_m) <= zmax and abs(out.z1_hat_m) <= zmax
        for est, nom in zip((out.sigma0_hat, out.sigma1_hat, out.beta_hat), nominal):
            assert params.controller.param_lower_factor * nom <= est <= params.controller.param_upper_factor * nom
        assert abs(out.command_v) <= params.valve.saturation_v and math.isfinite(out.command_v)


def test_reset_clears_integrators():
    ctl = make_controller("compensated", P, 1e-3)
    for _ in range(100):
        ctl.update(Measurement(0.0, *P.cylinder.rest_pressures_pa()), 1e-3)
    assert ctl.z0_hat != 0.0
    ctl.reset(0.002)
    assert ctl.z0_hat == 0.0 and ctl.z1_hat == 0.0 and ctl.prefilter.xd == 0.002
    pid = make_controller("pid", P, 1e-3)
    for _ in range(100):
        pid.update(Measurement(0.0, *P.cylinder.rest_pressures_pa()), 1e-3)
    pid.reset(0.0)
    assert pid._integral == 0.0


def test_unknown_controller_name_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown controller 'pd'.*compensated, uncompensated, static_ff, pid, paper"):
        make_controller("pd", P, 1e-3)


def test_nan_measurement_gives_a_null_not_nan_command():
    ctl = make_controller("compensated", P, 1e-3)
    out = ctl.update(Measurement(float("nan"), *P.cylinder.rest_pressures_pa()), 0.0)
    assert out.command_v == 0.0 and out.saturated


@pytest.mark.parametrize("tau, delay", [(0.0, 3e-4), (1e-3, 0.0), (2e-3, 0.0), (1e-3, 2e-4)])
def test_valve_timing_model_gives_the_asked_average_opening(tau, delay):
    # The command chosen through _ValveTiming, put through the plant's own spool lag and
    # the transport delay, gives the average opening asked for over each period.
    from ehs_hil.control.controller import _ValveTiming

    T = 1e-3
    vt = _ValveTiming(tau, delay, T)
    rng = np.random.default_rng(1)
    sp, u_prev, n = 0.0, 0.0, 2000
    for _ in range(50):
        want = rng.uniform(-0.5, 0.5)
        a, b = vt.affine()
        u = (want - a) / b
        vt.sent(u)
        # integrate the spool finely: [0, delay] with u_prev, [delay, T] with u
        total = 0.0
        h = T / n
        for i in range(n):
            cmd = u_prev if (i + 0.5) * h < delay else u
            if tau > 0:
                sp += h * (cmd - sp) / tau
            else:
                sp = cmd
            total += sp * h
        assert total / T == pytest.approx(want, abs=2e-3 * max(1.0, abs(u)))
        u_prev = u


@pytest.mark.parametrize("tau, delay", [(1e-3, 0.0), (2e-3, 0.0), (0.0, 3e-4), (0.0, 4e-4)])
def test_known_spool_lag_and_transport_delay_keep_the_step_result(tau, delay):
    from ehs_hil import scenarios
    from ehs_hil.simulation import simulate

    p = P.replace(valve__spool_time_constant_s=tau, controller__command_delay_s=delay)
    m = simulate(scenarios.step(), "compensated", p, command_delay_s=delay).metrics
    assert m["settling_time_s"] <= 0.04 and m["overshoot_pct"] <= 8.0


def test_fourth_order_prefilter_has_continuous_jerk():
    # Order 3 jumps to the jerk p^3*A at the step; order 4 starts from zero and rises.
    dt = 1e-5
    third, fourth = Prefilter(350.0, dt, order=3), Prefilter(350.0, dt, order=4)
    third.update(1e-3)
    fourth.update(1e-3)
    assert third.jd == pytest.approx(350.0**3 * 1e-3, rel=0.02)
    assert abs(fourth.jd) < 0.02 * third.jd
    jerks = []
    for _ in range(3000):
        fourth.update(1e-3)
        jerks.append(fourth.jd)
    # continuous: per 10 us step it changes by about p*dt = 0.35 % of its peak per unit, never jumps
    assert max(np.abs(np.diff(jerks))) < 0.05 * max(np.abs(jerks))
    assert fourth.xd == pytest.approx(1e-3, rel=0.01)  # 30 ms in: within 1 %


# --- the robust law's changes (docs/controller.md), one property each ----------------------

from ehs_hil.control.controller import StaticFrictionController, UncompensatedController, SpoolLead as _SpoolLead, design_cascade, force_loop_phase_deg


@pytest.mark.parametrize("tau, delay", [(0.0, 0.0), (1e-3, 0.0), (2.5e-3, 0.0), (5e-3, 0.0), (0.0, 5e-4), (2.5e-3, 9e-4)])
def test_inner_force_loop_has_the_designed_phase_margin_on_the_linearised_model(tau, delay):
    p = P.replace(valve__spool_time_constant_s=tau, controller__command_delay_s=delay)
    d = design_cascade(p, 1e-3)
    lag = d.lead_ratio * d.spool_tau_s
    pm = 180.0 + force_loop_phase_deg(d.kf_rad_per_s, d.effective_delay_s, lag)
    assert pm >= P.controller.force_loop_phase_margin_deg - 1e-6
    assert d.kf_rad_per_s <= P.controller.force_loop_rad_per_s
    # with the exact inversion's lag (none) left out, the margin really is against the residual
    # lag: the unmodelled part of the spool would eat it
    if tau > 0.0:
        assert 180.0 + force_loop_phase_deg(d.kf_rad_per_s, d.effective_delay_s, tau) < pm
    # outer loop below the inner one
    assert d.k_per_s * P.controller.outer_bandwidth_ratio <= d.kf_rad_per_s + 1e-9


@pytest.mark.parametrize("sigma0", [1.2e5, 1e7, 1e8])
def test_designed_outer_gain_is_stable_on_the_linearised_sampled_loop_and_the_next_step_is_not_always(sigma0):
    from ehs_hil.control.loop_design import LinearController, LinearPlant, force_constants, spectral_radius

    p = P.replace(friction__sigma0_n_per_m=sigma0, friction__sigma1_ns_per_m=759.3 * math.sqrt(sigma0 / 1.2e5))
    d = design_cascade(p, 1e-3)
    kq, kh = force_constants(p)
    m, f = p.cylinder.mass_kg, p.friction

    def ctl(k):
        return LinearController(1e-3, m, k, d.kf_rad_per_s, m * k**3 / P.controller.integral_zero_ratio,
                                d.velocity_rad_per_s, 0.0, 1.0, kq, kh)

    stuck = LinearPlant(m, f.sigma0_n_per_m, f.sigma1_ns_per_m + f.sigma2_ns_per_m, kq, kh, 0.0, 0.0)
    sliding = LinearPlant(m, 0.0, f.sigma2_ns_per_m, kq, kh, 0.0, 0.0)
    for plant in (stuck, sliding):
        assert spectral_radius(plant, ctl(d.k_per_s)) < 1.0
        assert spectral_radius(plant, ctl(d.k_per_s), P.controller.outer_gain_margin) < 1.0
    if sigma0 >= 1e8:
        # stiff seals: the cap k = 300 itself is unstable on the stuck model (the 124 Hz
        # limit cycle of issue 8), which is why the search came down
        assert d.k_per_s < P.controller.k_per_s
        assert spectral_radius(stuck, ctl(P.controller.k_per_s)) > 1.0


def test_a_design_says_whether_its_outer_gain_was_found_stable():
    # the search's fallback (no k stable down to outer_gain_min_fraction of the cap, kf lowered
    # six times) is returned unchecked: the design says so (before change 14 it was what a spool
    # lag plus a delay got, silently)
    p = P.replace(valve__spool_time_constant_s=2.5e-3, controller__command_delay_s=0.95e-3)
    assert design_cascade(p, 1e-3).outer_gain_verified is True
    import ehs_hil.control.controller as C

    real = C._stable_k
    C._stable_k = lambda *a, **k: 0.0  # no k stable anywhere: the fallback
    try:
        d = design_cascade(p, 1e-3)
    finally:
        C._stable_k = real
    assert d.outer_gain_verified is False
    assert d.k_per_s == pytest.approx(P.controller.outer_gain_min_fraction
                                      * min(P.controller.k_per_s, d.kf_rad_per_s / P.controller.outer_bandwidth_ratio_spool))
    assert design_cascade(p, 1e-3, k_max=50.0).outer_gain_verified is None
    assert UncompensatedController(p, 1e-3).diagnostics()["outer_gain_verified"] is True


@pytest.mark.parametrize("sigma0, tau", [(1.2e5, 0.0), (1e7, 2.5e-3), (1e8, 0.0), (1e8, 2.5e-3)])
def test_a_canopen_delay_of_095_periods_keeps_the_designed_loop_stable_with_margin(sigma0, tau):
    # A CANopen drive applies the command with the next SYNC: command_delay 0.95 T. The design
    # (kf by phase margin against T/2 + (1 - gamma) d and the spool lead's residual lag, k by
    # the sampled-data search) must leave the linearised loop with the real delay stable with
    # the gain margin, stuck and sliding, and its inner loop with the asked phase margin.
    from ehs_hil.control.loop_design import LinearController, LinearPlant, force_constants, spectral_radius
    from ehs_hil.control.controller import integral_ratio

    T, d = 1e-3, 0.95e-3
    p = P.replace(friction__sigma0_n_per_m=sigma0, friction__sigma1_ns_per_m=759.3 * math.sqrt(sigma0 / 1.2e5),
                  valve__spool_time_constant_s=tau, controller__command_delay_s=d)
    dsg = design_cascade(p, T)
    assert 180.0 + force_loop_phase_deg(dsg.kf_rad_per_s, dsg.effective_delay_s, dsg.lead_ratio * tau) \
        >= p.controller.force_loop_phase_margin_deg - 1e-6
    kq, kh = force_constants(p)
    m, f = p.cylinder.mass_kg, p.friction
    assert dsg.ki_n_per_m_s == pytest.approx(m * dsg.k_per_s**3 / integral_ratio(p, dsg.k_per_s))
    ctl = LinearController(T, m, dsg.k_per_s, dsg.kf_rad_per_s, dsg.ki_n_per_m_s, dsg.velocity_rad_per_s, tau,
                           dsg.lead_ratio, kq, kh, d, dsg.delay_compensation)
    for s0, c in ((sigma0, f.sigma1_ns_per_m + f.sigma2_ns_per_m), (0.0, f.sigma2_ns_per_m)):
        plant = LinearPlant(m, s0, c, kq, kh, tau, d)
        for g in (1.0, p.controller.outer_gain_margin):
            assert spectral_radius(plant, ctl, g) < 1.0
    # the same loop designed for no delay is not what runs: the delay costs outer gain
    assert dsg.k_per_s <= design_cascade(p.replace(controller__command_delay_s=0.0), T).k_per_s + 1e-9
    # the delay correction's gain was chosen for the command's own recursion
    from ehs_hil.control.controller import COMMAND_RECURSION_RADIUS_MAX
    from ehs_hil.control.loop_design import command_recursion_radius

    a_used = dsg.delay_compensation * min(1.0, d / (T - d))
    assert command_recursion_radius(tau, dsg.lead_ratio, T, a_used) <= COMMAND_RECURSION_RADIUS_MAX
    if tau > 0.0:  # with a spool lag the configured gamma = 0.5 is what made the loop unstable
        assert dsg.delay_compensation < p.controller.delay_compensation
        a_cfg = p.controller.delay_compensation * min(1.0, d / (T - d))
        assert command_recursion_radius(tau, dsg.lead_ratio, T, a_cfg) > 0.9
    else:
        assert dsg.delay_compensation == p.controller.delay_compensation


@pytest.mark.parametrize("tau, delay", [(2.5e-3, 0.95e-3), (1e-3, 0.5e-3), (5e-3, 0.95e-3), (0.0, 0.5e-3)])
def test_the_command_recursion_radius_is_what_the_controllers_lead_and_delay_correction_do(tau, delay):
    # loop_design.command_recursion_radius against the cascade's own code: with the requested
    # opening held at 0, a perturbed modelled spool decays by the radius per period
    from ehs_hil.control.loop_design import command_recursion_radius

    p = P.replace(valve__spool_time_constant_s=tau, controller__command_delay_s=delay)
    for gamma in (0.5, 0.2):
        ctl = UncompensatedController(p.replace(controller__delay_compensation=gamma), 1e-3)
        a = ctl._dgain
        lead = ctl._lead
        lead.sp0, u_prev = (0.0, 1.0) if lead.ideal else (1.0, 0.0)
        norms = []
        for _ in range(200):
            ul = lead.command(0.0)
            ul += a * (ul - u_prev)
            lead.sent(ul)
            u_prev = ul
            norms.append(math.hypot(lead.sp0, u_prev))
        rate = (norms[-1] / norms[-51]) ** (1.0 / 50.0) if norms[-51] > 1e-300 else 0.0
        assert rate == pytest.approx(command_recursion_radius(tau, ctl.design.lead_ratio, 1e-3, a), abs=0.02)


@pytest.mark.parametrize("tau", [1e-3, 2.5e-3, 5e-3])
def test_spool_lead_gain_is_bounded_and_reaches_the_asked_opening(tau):
    alpha = P.controller.spool_lead_ratio
    lead = _SpoolLead(tau, alpha, 1e-3)
    exact = 1.0 / (1.0 - math.exp(-1e-3 / tau))  # the exact one-period inversion's gain
    assert 1.0 < lead.gain <= 1.0 / alpha + 1e-12 and lead.gain < exact
    # held request: the modelled spool converges to it (unity DC gain, no overshoot)
    sp = []
    for _ in range(200):
        u = lead.command(1.0)
        lead.sent(u)
        sp.append(lead.sp0)
    assert sp[-1] == pytest.approx(1.0, abs=1e-9) and max(sp) <= 1.0 + 1e-12


def test_z1_injection_and_bristle_term_are_bounded():
    stiff = P.replace(friction__sigma0_n_per_m=1e8, friction__sigma1_ns_per_m=21920.0)
    ctl = AdaptiveLuGreController(stiff, 1e-3)
    rng = np.random.default_rng(3)
    for _ in range(3000):
        vd = float(rng.normal(0.0, 0.1))
        e1 = float(rng.normal(0.0, 1e-4))
        e2 = float(rng.normal(0.0, 0.05))
        ctl.adapt(vd, e1, e2, 1e-3)
        # |vd|/g z1 bounded by |vd| in the friction estimate ...
        assert abs(ctl.bristle_rate_term(vd)) <= abs(vd) + 1e-15
        # ... so the friction estimate is bounded by sigma0_hat z_max + (sigma1_hat + beta_hat)|vd|
        bound = ctl.sigma0_hat * ctl._z_max + (ctl.sigma1_hat + ctl.beta_hat) * abs(vd)
        assert abs(ctl.friction_estimate(vd)) <= bound * (1 + 1e-12)
    # the z1 injection adds at most z1_injection_gain_ratio * h of feedback gain
    assert ctl._rho_max / ctl.sigma1_hat * ctl.sigma1_hat <= stiff.controller.z1_injection_gain_ratio * ctl._h + 1e-9
    # the bristle-force feedforward never reaches the whole breakaway force
    assert abs(ctl.bristle_force()) <= stiff.controller.static_feedforward_fraction * stiff.friction.static_n


def test_adaptation_dead_zone_leak_and_freeze():
    q = 1e-6
    p = P.replace(sensors__position_quantum_m=q)
    ctl = AdaptiveLuGreController(p, 1e-3)
    ctl.z0_hat, ctl.z1_hat = 1e-4, 1e-4
    nominal = (ctl.sigma0_hat, ctl.sigma1_hat, ctl.beta_hat)
    # e2 inside the dead zone (sensor floor): only the leak acts, and it is zero at nominal
    ctl.adapt(0.01, 0.0, 0.5 * ctl._dz2, 1e-3)
    assert (ctl.sigma0_hat, ctl.sigma1_hat, ctl.beta_hat) == nominal
    # saturated: nothing adapts, no injection (z0 only follows the reference model)
    ctl.sigma0_hat *= 1.5
    s0, z0 = ctl.sigma0_hat, ctl.z0_hat
    ctl.adapt(0.0, 1e-3, 1.0, 1e-3, saturated=True)
    assert ctl.sigma0_hat == s0 and ctl.z0_hat == z0
    # the leak pulls a displaced estimate back towards nominal when e2 is in the dead zone
    for _ in range(2000):
        ctl.adapt(0.0, 0.0, 0.0, 1e-3)
    assert abs(ctl.sigma0_hat - nominal[0]) < 0.5 * abs(s0 - nominal[0])


@pytest.mark.parametrize("cls", [UncompensatedController, StaticFrictionController])
def test_integral_anti_windup_freezes_while_saturated_and_is_clamped(cls):
    ctl = cls(P, 1e-3)
    p1, p2 = P.cylinder.rest_pressures_pa()
    frozen = None
    for _ in range(3000):  # 50 mm away and the piston never moves: saturated at once
        out = ctl.update(Measurement(0.0, p1, p2), 0.05)
        if out.saturated:
            frozen = ctl.integral_n if frozen is None else frozen
            assert ctl.integral_n == frozen
        assert abs(ctl.integral_n) <= P.controller.integral_limit_n
    # small error, unsaturated: integrates to the clamp and stays there
    ctl.reset(0.0)
    for _ in range(20000):
        ctl.update(Measurement(-1e-5, p1, p2), 0.0)
    assert ctl.integral_n == pytest.approx(P.controller.integral_limit_n)


def test_velocity_observer_is_sized_for_the_encoder():
    fine = design_cascade(P, 1e-3)
    coarse = design_cascade(P.replace(sensors__position_quantum_m=1e-6), 1e-3)
    assert fine.velocity_rad_per_s == P.controller.velocity_observer_rad_per_s
    assert coarse.velocity_rad_per_s == pytest.approx(P.controller.velocity_observer_rad_per_s * 0.1)


def test_registry_lists_every_controller_with_a_description_and_builds_each():
    from ehs_hil.control.registry import controller_names, describe_controllers

    names = controller_names()
    assert set(("compensated", "uncompensated", "static_ff", "pid", "paper")) <= set(names)
    for name, text in describe_controllers():
        assert text and "\n" not in text
        c = make_controller(name, P, 1e-3)
        c.reset(0.0)
        out = c.update(Measurement(0.0, 1e7, 1e7), 1e-3)
        assert math.isfinite(out.command_v) and isinstance(c.diagnostics(), dict)


def test_prefilter_rate_feedforward_removes_the_ramp_lag_and_keeps_the_step():
    # A ramp (equal moves every period) is followed without the steady lag n/p; a step is
    # never two equal moves, so its response is the plain filter's (no overshoot).
    dt, p, rate = 1e-3, 350.0, 1e-5
    plain, ff = Prefilter(p, dt), Prefilter(p, dt, rate_feedforward=True)
    for k in range(1, 300):
        plain.update(rate * k * dt)
        ff.update(rate * k * dt)
    target = rate * 299 * dt
    assert target - plain.xd == pytest.approx((4.0 / p - dt / 2) * rate, rel=0.01)  # the order-4 lag, held input
    # the feedforward (n/p - T/2) rate also takes out the held input's half-period lead:
    # xd is on the ramp at the samples (within 1 % of that lead)
    assert abs(ff.xd - target) <= 0.01 * 0.5 * dt * rate
    assert ff.vd == pytest.approx(rate, rel=1e-3)
    plain, ff = Prefilter(p, dt), Prefilter(p, dt, rate_feedforward=True)
    a = [plain.update(1e-3)[0] for _ in range(100)]
    b = [ff.update(1e-3)[0] for _ in range(100)]
    assert max(abs(x - y) for x, y in zip(a, b)) == 0.0
    assert max(b) <= 1e-3 * (1.0 + 1e-9)


# --- the PID baseline's tuning procedure (design_pid) ---------------------------------------

from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(m=st.floats(10.0, 300.0), c=st.floats(0.0, 500.0), kq=st.floats(5e4, 2e6), kh=st.floats(1e4, 1e6),
       w=st.floats(20.0, 400.0))
def test_pid_pole_placement_puts_the_sliding_axis_poles_at_minus_w(m, c, kq, kh, w):
    from ehs_hil.control.loop_design import pid_pole_placement

    kp, ki, kd, kpf = pid_pole_placement(m, c, kq, kh, w)
    # x' = v, m v' = Fg - c v, Fg' = Kq u - Kh v, I' = -x, u = -Kp x - Kd v - Kpf Fg + Ki I
    a = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, -c / m, 1.0 / m, 0.0],
                  [-kq * kp, -kh - kq * kd, -kq * kpf, kq * ki], [-1.0, 0.0, 0.0, 0.0]])
    coeffs = np.poly(a)
    assert np.allclose(coeffs, np.poly([-w] * 4), rtol=1e-6, atol=0.0)


@pytest.mark.parametrize("sigma0, tau, delay", [(1.2e5, 0.0, 0.0), (1e7, 0.0, 0.0), (1e8, 2.5e-3, 0.0),
                                                (1e6, 5e-3, 5e-4)])
def test_designed_pid_is_stable_with_margin_on_the_robustness_set_and_the_next_bandwidth_is_not(sigma0, tau, delay):
    from ehs_hil.control.controller import PID_BANDWIDTH_MAX_RAD_PER_S, design_pid
    from ehs_hil.control.loop_design import LinearPID, LinearPlant, force_constants, pid_loop_matrix, pid_pole_placement

    p = P.replace(friction__sigma0_n_per_m=sigma0, friction__sigma1_ns_per_m=759.3 * math.sqrt(sigma0 / 1.2e5),
                  valve__spool_time_constant_s=tau, controller__command_delay_s=delay)
    d = design_pid(p, 1e-3)
    kq, kh = force_constants(p)
    m, f, gm = p.cylinder.mass_kg, p.friction, P.controller.outer_gain_margin

    def rho(plant, kp, ki, kd, kpf, g=1.0):
        c = LinearPID(1e-3, m, kp, ki, kd, kpf, d.velocity_rad_per_s)
        return float(np.max(np.abs(np.linalg.eigvals(pid_loop_matrix(plant, c, g)))))

    taus = (tau,) if tau == 0.0 else (0.8 * tau, 1.2 * tau)
    e = P.controller.delay_error_s
    delays = (delay,) if delay == 0.0 else (max(0.0, delay - e), delay, min(0.95e-3, delay + e))
    plants = [LinearPlant(m, s0, f.sigma1_ns_per_m + f.sigma2_ns_per_m, kq, kh, t, dd)
              for s0 in (sigma0, 2 * sigma0, sigma0 / 2) for t in taus for dd in delays]
    plants += [LinearPlant(m, 0.0, f.sigma2_ns_per_m, kq, kh, t, dd) for t in taus for dd in delays]
    gains = (d.kp_v_per_m, d.ki_v_per_m_s, d.kd_v_s_per_m, d.kpf_v_per_n)
    assert all(rho(pl, *gains, g) < 1.0 for pl in plants for g in (1.0, gm))
    assert d.kpf_v_per_n > 0.0 and d.kp_v_per_m > 0.0 and d.ki_v_per_m_s > 0.0
    # the search took the largest bandwidth on its grid: one grid step faster fails somewhere
    # (or the design sits at the cap)
    w_up = d.bandwidth_rad_per_s / 0.96
    if w_up <= min(PID_BANDWIDTH_MAX_RAD_PER_S, 0.25 * d.velocity_rad_per_s):
        kp, ki, kd, kpf = pid_pole_placement(m, f.sigma2_ns_per_m, kq, kh, w_up)
        up = (kp, ki, max(0.0, kd), max(0.0, kpf))
        assert any(rho(pl, *up, g) >= 1.0 for pl in plants for g in (1.0, gm))


def test_pi_on_position_alone_cannot_damp_the_paper_axis():
    # why the baseline feeds back the load pressure: with Kd = Kpf = 0 no PI on a wide grid
    # is stable with the gain margin on the linearised paper axis (stuck and sliding; the
    # linear model has no valve leakage, so the sliding mode is damped by sigma2 only) or,
    # if one were, it would decay slower than 15 rad/s; the designed PID decays faster than
    # 100 rad/s on the same models.
    from ehs_hil.control.controller import design_pid
    from ehs_hil.control.loop_design import LinearPID, LinearPlant, force_constants, pid_loop_matrix

    kq, kh = force_constants(P)
    m, f = P.cylinder.mass_kg, P.friction
    plants = [LinearPlant(m, f.sigma0_n_per_m, f.sigma1_ns_per_m + f.sigma2_ns_per_m, kq, kh, 0.0, 0.0),
              LinearPlant(m, 0.0, f.sigma2_ns_per_m, kq, kh, 0.0, 0.0)]

    def slowest(c):
        rates = []
        for pl in plants:
            if max(np.max(np.abs(np.linalg.eigvals(pid_loop_matrix(pl, c, g)))) for g in (1.0, 1.5)) >= 1.0:
                return 0.0
            lam = np.linalg.eigvals(pid_loop_matrix(pl, c))
            lam = lam[np.abs(lam) > 1e-12].astype(complex)
            rates.append(-np.max(np.log(lam).real) / 1e-3)
        return min(rates)

    best = max(slowest(LinearPID(1e-3, m, kp, kp * wi, 0.0, 0.0, 1500.0))
               for kp in np.geomspace(0.3, 300.0, 25) for wi in (0.5, 1.0, 2.0, 5.0, 10.0, 20.0))
    assert best < 15.0
    d = design_pid(P, 1e-3)
    assert slowest(LinearPID(1e-3, m, d.kp_v_per_m, d.ki_v_per_m_s, d.kd_v_s_per_m, d.kpf_v_per_n,
                             d.velocity_rad_per_s)) > 100.0


@pytest.mark.parametrize("amplitude", [1e-4, 1e-3, 1e-2])
def test_prefilter_jerk_limit_keeps_the_steps_force_rate_within_the_valves(amplitude):
    # feasible reference: m * jerk within reference_jerk_fraction * Kq * u_sat; a move the
    # plain filter already keeps under the limit is untouched
    dt, p, jmax = 1e-4, 350.0, 6000.0
    lim, plain = Prefilter(p, dt, jerk_limit_m_per_s3=jmax), Prefilter(p, dt)
    jl, jp = [], []
    for _ in range(4000):
        lim.update(amplitude)
        plain.update(amplitude)
        jl.append(abs(lim.jd))
        jp.append(abs(plain.jd))
    assert max(jl) <= jmax * 1.02
    if max(jp) <= jmax:
        assert max(jl) == max(jp)
    else:
        assert lim.pole_rad_per_s < p
    assert lim.xd == pytest.approx(amplitude, rel=0.02) and max(abs(lim.xd), 0.0) <= amplitude * (1 + 1e-9)


def test_heavy_axis_reference_is_limited_by_the_valve_authority_and_the_paper_axis_is_not():
    from ehs_hil.control.loop_design import force_constants

    heavy = P.replace(cylinder__mass_kg=154.0)
    for params, limited in ((P, False), (heavy, True)):
        ctl = make_controller("compensated", params, 1e-3)
        for _ in range(3):
            ctl.update(Measurement(0.0, *params.cylinder.rest_pressures_pa()), 1e-3)
        kq = force_constants(params)[0]
        jmax = params.controller.reference_jerk_fraction * kq * params.valve.saturation_v / params.cylinder.mass_kg
        assert (ctl.prefilter.pole_rad_per_s < params.controller.prefilter_rad_per_s) == limited
        if limited:
            cj = 0.16818
            assert ctl.prefilter.pole_rad_per_s == pytest.approx((jmax / (cj * 1e-3)) ** (1 / 3), abs=1.0)


# --- change 11: the bristle observer follows the correction once the reference has stopped ---


def _stiff(gain=None):
    p = P.replace(friction__sigma0_n_per_m=1e8, friction__sigma1_ns_per_m=759.3 * math.sqrt(1e8 / 1.2e5),
                  friction__coulomb_n=600.0, friction__static_n=900.0)
    return p if gain is None else p.replace(controller__bristle_correction_gain=gain)


def test_held_breakaway_feedforward_flips_when_the_axis_overshot_and_not_inside_the_band():
    p = _stiff()
    band = AdaptiveLuGreController(p, 1e-3)._vr_band
    assert band == p.controller.bristle_correction_band_quanta * max(p.sensors.position_quantum_m, 1e-9) > 0.0
    for e1, case in ((150e-6, "ahead"), (-150e-6, "behind"), (0.5 * band, "band"), (-0.5 * band, "band")):
        ctl, off = AdaptiveLuGreController(p, 1e-3), AdaptiveLuGreController(_stiff(0.0), 1e-3)
        for c in (ctl, off):
            c.reset(0.0)
            c.z0_hat = 0.99 * c.friction.z_bound()  # the breakaway force held after a forward move
            c.adapt(1e-3, 0.0, 0.0, 1e-3)  # the move (|vd| > c k w) arms the correction
            c.z0_hat = 0.99 * c.friction.z_bound()
        z0 = ctl.z0_hat
        for _ in range(50):  # reference at rest, the axis held at e1 (observers and adaptation)
            for c in (ctl, off):
                c.adapt(0.0, e1, c._k * e1, 1e-3)
            assert abs(ctl.z0_hat) <= ctl._z_max
        # and never while saturated
        z_sat = ctl.z0_hat
        ctl.adapt(0.0, -e1, -ctl._k * e1, 1e-3, saturated=True)
        assert ctl.z0_hat == z_sat
        # without the correction the desired-compensation observer stays frozen at rest
        assert off.z0_hat == z0
        if case == "ahead":  # past the target in the direction the force is held: it reverses
            assert ctl.z0_hat < -0.5 * ctl.friction.z_bound()
        elif case == "behind":  # keep pushing: at least the Coulomb level, same direction
            assert ctl.z0_hat >= 0.95 * p.friction.coulomb_n / p.friction.sigma0_n_per_m
        else:  # inside the band: the desired-compensation observer, frozen at rest, and the
            # correction disarmed after 20 ms there: a short excursion (under 20 ms) leaves z0 alone
            assert ctl.z0_hat == z0 and not ctl._vr_armed
            for _ in range(ctl._vr_settle - 1):
                ctl.adapt(0.0, 150e-6, ctl._k * 150e-6, 1e-3)
            assert ctl.z0_hat == z0 and not ctl._vr_armed


def test_a_settled_axis_that_walks_out_of_the_band_rearms_the_correction_and_a_dither_does_not():
    # random plant 1 of seed 91 (sigma0 2.2e7, 3.7 ms spool, 1 um encoder) crept through the band
    # after its overshoot: 20 ms inside while still moving disarmed the correction with -0.99 Fs
    # held, and the axis walked 243 um away. Outside the band for 20 ms re-arms it; a dither
    # across the band edge never stays out that long.
    p = _stiff()
    zb = AdaptiveLuGreController(p, 1e-3).friction.z_bound()
    for pattern, rearmed in (("walked", True), ("dither", False)):
        ctl = AdaptiveLuGreController(p, 1e-3)
        ctl.reset(0.0)
        ctl.adapt(1e-3, 0.0, 0.0, 1e-3)  # a move arms it
        ctl.z0_hat = -0.99 * zb  # the wrong-way breakaway force the axis crept through the band with
        for _ in range(ctl._vr_settle):  # at rest inside the band: disarmed
            ctl.adapt(0.0, 0.0, 0.0, 1e-3)
        assert not ctl._vr_armed and ctl.z0_hat == -0.99 * zb
        w = ctl._vr_band
        for i in range(200):
            e1 = -50.0 * w if pattern == "walked" else (-1.5 * w if (i // 5) % 2 else 0.5 * w)
            ctl.adapt(0.0, e1, ctl._k * e1, 1e-3)
        if rearmed:  # short of the target: the held force turned to the direction of the correction
            assert ctl._vr_armed and ctl.z0_hat > -0.6 * zb
        else:
            assert not ctl._vr_armed and ctl.z0_hat == -0.99 * zb
    # never re-armed while saturated
    ctl = AdaptiveLuGreController(p, 1e-3)
    ctl.reset(0.0)
    for _ in range(3 * ctl._vr_settle):
        ctl.adapt(0.0, -50.0 * ctl._vr_band, 0.0, 1e-3, saturated=True)
    assert not ctl._vr_armed


def test_bristle_correction_leaves_the_moving_reference_alone():
    # while |vd| > c k w the observer is the desired-compensation one: a step's transient
    # is the same with and without the correction until the reference has nearly stopped
    p = _stiff()
    rest = p.cylinder.rest_pressures_pa()
    a, b = AdaptiveLuGreController(p, 1e-3), AdaptiveLuGreController(_stiff(0.0), 1e-3)
    ck_w = p.controller.bristle_correction_gain * a._k * a._vr_band
    for k in range(40):
        x = 0.5e-3 * (1.0 - math.exp(-k / 10.0))  # a made-up measured trajectory
        oa, ob = a.update(Measurement(x, *rest), 1e-3), b.update(Measurement(x, *rest), 1e-3)
        if abs(a.prefilter.vd) <= ck_w:
            break
        assert oa.command_v == ob.command_v and a.z0_hat == b.z0_hat
    assert k > 10


def test_pid_force_observer_filters_a_flip_of_one_pressure_reading_and_passes_a_real_change():
    # the wire's 125 Pa quantum: through Kpf the raw readings dithered the paper's axis 4 nm
    # p-p on their own. With the force observer (design_pid picks it for a quantised pressure)
    # a one-count flip of p1 moves the command by at most what the clip to the readings' band
    # lets through plus the observer's gain of it (under 0.4 of the raw feedback's step), a
    # real force change of 16 counts comes through to within that band.
    import copy

    p = P.replace(sensors__pressure_quantum_pa=125.0)
    p1, p2 = p.cylinder.rest_pressures_pa()
    pid = make_controller("pid", p, 1e-3)
    assert 0.0 < pid.design.force_gain < 0.5 and pid.design.force_observer_rad_per_s > 0.0
    pid.reset(0.0)
    for _ in range(200):  # at rest: the prediction settles on the reading
        pid.update(Measurement(0.0, p1, p2), 0.0)
    outs, est = [], []
    for dp in (0.0, 125.0, 2000.0):
        c = copy.deepcopy(pid)
        outs.append(c.update(Measurement(0.0, p1 + dp, p2), 0.0).command_v)
        est.append(c.force_estimate(p.cylinder.area_cap_m2 * (p1 + dp) - p.cylinder.area_rod_m2 * p2))
    flip = p.cylinder.area_cap_m2 * 125.0
    raw = pid.design.kpf_v_per_n * flip  # the raw feedback's step for one count
    band = (p.cylinder.area_cap_m2 + p.cylinder.area_rod_m2) * 0.5 * 125.0  # the clip around the reading
    # at most what the clip lets through (the estimate on the band's edge) plus the gain's share
    bound = pid.design.kpf_v_per_n * (max(0.0, flip - band) + pid.design.force_gain * flip)
    assert abs(outs[1] - outs[0]) <= 1.05 * bound < 0.4 * raw
    assert outs[2] < outs[0] - 0.5 * pid.design.kpf_v_per_n * (p.cylinder.area_cap_m2 * 2000.0 - band)
    assert abs(outs[2] - outs[0]) >= 0.5 * raw * 16


@pytest.mark.parametrize("tau, d", [(0.0, 0.0), (2.5e-3, 0.0), (1e-3, 0.5e-3), (0.0, 0.95e-3)])
def test_the_classical_margin_break_scales_only_the_plants_input(tau, d):
    # margin_break "plant": the loop gain g at the plant's input is the same loop as a plant
    # whose flow gain Kq is g times larger (the spool and the held command are linear in u:
    # the same spectrum, the plant's spool state scaled by g),
    # with the controller's own states (modelled spool, previous u) untouched; at g = 1 both
    # breaks are the design loop, and without a spool or a delay they have the same spectrum
    from dataclasses import replace

    from ehs_hil.control.loop_design import LinearController, LinearPlant, force_constants, loop_matrix

    T, p = 1e-3, P.replace(valve__spool_time_constant_s=tau, controller__command_delay_s=d)
    dsg = design_cascade(p, T)
    kq, kh = force_constants(p)
    m, f = p.cylinder.mass_kg, p.friction
    cmd = LinearController(T, m, dsg.k_per_s, dsg.kf_rad_per_s, dsg.ki_n_per_m_s, dsg.velocity_rad_per_s, tau,
                           dsg.lead_ratio, kq, kh, d, dsg.delay_compensation)
    cls = replace(cmd, margin_break="plant")
    g = 1.5
    for s0, c in ((f.sigma0_n_per_m, f.sigma1_ns_per_m + f.sigma2_ns_per_m), (0.0, f.sigma2_ns_per_m)):
        plant = LinearPlant(m, s0, c, kq, kh, tau, d)
        assert np.allclose(loop_matrix(plant, cls, 1.0), loop_matrix(plant, cmd, 1.0))
        strong = replace(plant, force_rate_per_v=g * kq)
        ev_s = np.sort_complex(np.linalg.eigvals(loop_matrix(strong, cls, 1.0)))
        ev_c = np.sort_complex(np.linalg.eigvals(loop_matrix(plant, cmd, g)))
        ev_p = np.sort_complex(np.linalg.eigvals(loop_matrix(plant, cls, g)))
        assert np.allclose(ev_p, ev_s, atol=1e-7)
        if tau == 0.0 and d == 0.0:
            assert np.allclose(ev_c, ev_p, atol=1e-9)
        elif tau > 0.0:
            assert not np.allclose(ev_c, ev_p, atol=1e-6)  # the two tests differ with a modelled spool
    with pytest.raises(ValueError, match="margin_break"):
        design_cascade(p, T, margin_break="nowhere")


@pytest.mark.parametrize("delay", [3e-4, 5e-4, 0.999e-3])
def test_force_prediction_behind_a_delay_gives_each_command_its_own_flow_gain(delay):
    # Change 17: over a period the plant's force rate is (d/T) dF(u_prev) + (1 - d/T) dF(u), each
    # from the plant's own pressure equations (the orifice law's gain differs by the opening's
    # sign); the force estimate's prediction must be that when the two commands differ in sign.
    # A single flow gain (the new opening's, as before) is off by the gains' difference.
    T = 1e-3
    p = P.replace(controller__command_delay_s=delay)
    ctl = make_controller("compensated", p, T)
    plant = CylinderPlant(p)
    cyl = p.cylinder
    ps = cyl.supply_pressure_pa
    rng = np.random.default_rng(17)
    worst_single = 0.0
    for _ in range(40):
        x, v = rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05)
        p1, p2 = rng.uniform(2e6, 14e6), rng.uniform(2e6, 14e6)
        fdot = rng.uniform(-1e5, 1e5)
        opening = ctl._force_to_command(fdot, x, v, p1, p2, ps)
        u = opening * rng.uniform(0.5, 1.5)
        u0 = -math.copysign(rng.uniform(0.05, 1.0), u)  # the held command: the other sign
        ctl._valve.u0, ctl._valve.sp0, ctl._fbias = u0, u0, 0.0
        kq = ctl._kq_now
        a, b = ctl._valve.affine()
        single = fdot + kq * (a + b * u - opening)  # the one-gain model

        def rate(cmd: float) -> float:
            _, _, dp1, dp2, _, _ = plant._derivs(x, v, p1, p2, 0.0, 0.0, cmd, 0.0)
            return cyl.area_cap_m2 * dp1 - cyl.area_rod_m2 * dp2

        true = (delay / T) * rate(u0) + (1.0 - delay / T) * rate(u)
        ctl._predict_force(0.0, fdot, opening, u, x, p1, p2, ps)
        assert ctl._f_pred / T == pytest.approx(true, rel=1e-3, abs=1.0)
        worst_single = max(worst_single, abs(single - true) / max(abs(true), 1e3))
    assert worst_single > 0.05


@pytest.mark.parametrize("tau, delay", [(0.0, 5e-4), (1e-3, 0.0), (2.5e-3, 5e-4), (1e-3, 0.95e-3)])
def test_valve_timing_signed_average_is_the_spools_opening_split_by_sign(tau, delay):
    # _ValveTiming.signed_average against a fine integration of the modelled spool (the previous
    # command held for the delay, then the new one): the positive and negative parts of the
    # period's average opening, and their sum is the affine model's a + b u.
    from ehs_hil.control.controller import _ValveTiming

    T, n = 1e-3, 4000
    vt = _ValveTiming(tau, delay, T)
    rng = np.random.default_rng(18)
    sp = u_prev = 0.0
    crossed = 0
    for _ in range(60):
        u = rng.uniform(-1.0, 1.0) * (1.0 if rng.uniform() < 0.5 else 1e-3)
        pos, neg = vt.signed_average(u)
        a, b = vt.affine()
        assert pos + neg == pytest.approx(a + b * u, abs=1e-12)
        assert pos >= 0.0 >= neg
        vt.sent(u)
        sp_start = sp
        h = T / n
        num_pos = num_neg = 0.0
        for i in range(n):
            t_mid = (i + 0.5) * h
            cmd = u_prev if t_mid < delay else u
            if tau > 0:
                sp = cmd + (sp - cmd) * math.exp(-h / tau)  # exact over the sub-step
                o = sp  # end of sub-step (first-order accurate in h)
            else:
                o = sp = cmd
            if o >= 0.0:
                num_pos += o * h
            else:
                num_neg += o * h
        scale = max(abs(u), abs(u_prev), abs(sp_start), 1e-3)
        assert pos == pytest.approx(num_pos / T, abs=1e-3 * scale)
        assert neg == pytest.approx(num_neg / T, abs=1e-3 * scale)
        crossed += pos > 1e-3 * scale and neg < -1e-3 * scale
        u_prev = u
    assert crossed >= 2  # the sign change inside a period was exercised

def test_pid_noise_rms_is_the_stationary_covariance_of_the_linear_loop():
    # pid_noise_rms solves P = M P M^T + N S N^T; a long run of the same linear loop driven by
    # white reading errors of those standard deviations gives the same RMS (within sampling
    # error), and the force observer the design picks for a 125 Pa wire makes the position
    # dither from the pressure quantum smaller than the raw force feedback does
    from ehs_hil.control.controller import design_pid
    from ehs_hil.control.loop_design import LinearPID, LinearPlant, _pid_loop, force_constants, pid_noise_rms

    p = P.replace(sensors__pressure_quantum_pa=125.0, sensors__position_quantum_m=1e-9)
    d = design_pid(p, 1e-3)
    kq, kh = force_constants(p)
    m, f = p.cylinder.mass_kg, p.friction
    plant = LinearPlant(m, f.sigma0_n_per_m, f.sigma1_ns_per_m + f.sigma2_ns_per_m, kq, kh, 0.0, 0.0)
    sx, sf = 1e-9 / math.sqrt(12.0), 0.05
    c = LinearPID(1e-3, m, d.kp_v_per_m, d.ki_v_per_m_s, d.kd_v_s_per_m, d.kpf_v_per_n, d.velocity_rad_per_s,
                  d.force_gain, kq, kh, 0.0, 0.0)
    x_rms, u_rms = pid_noise_rms(plant, c, sx, sf)
    mm, nn, cu, gu = _pid_loop(plant, c)
    rng = np.random.default_rng(3)
    X = np.zeros(mm.shape[0])
    xs, us = [], []
    for k in range(40000):
        n = rng.normal(0.0, 1.0, 2) * (sx, sf)
        us.append(cu @ X + gu @ n)
        X = mm @ X + nn @ n
        xs.append(X[0])
    xs, us = np.array(xs[2000:]), np.array(us[2000:])
    assert abs(np.std(xs) / x_rms - 1.0) < 0.1 and abs(np.std(us) / u_rms - 1.0) < 0.1
    assert 0.0 < d.force_gain < 1.0
    raw = LinearPID(1e-3, m, d.kp_v_per_m, d.ki_v_per_m_s, d.kd_v_s_per_m, d.kpf_v_per_n, d.velocity_rad_per_s)
    assert pid_noise_rms(plant, c, 0.0, sf)[0] < 0.5 * pid_noise_rms(plant, raw, 0.0, sf)[0]


def test_velocity_observer_reads_a_force_ramp_on_a_stuck_axis_as_velocity_3_rate_over_m_w2():
    # change 17's cause: with the position constant (a stuck axis) and the force input ramping
    # at r N/s (the integral building the breakaway force while friction cancels it), the
    # constant-disturbance observer settles on a velocity of 3 r / (m w^2) -- 100 x more at
    # 150 rad/s (1 um) than at 1500 rad/s (1 nm); with c of the ramp left out of its input,
    # (1 - c) of that
    from ehs_hil.control.controller import OBSERVER_INTEGRAL_FRACTION
    from ehs_hil.control.filters import VelocityObserver

    m, T, r = 52.0, 1e-3, 400.0

    def settled(w, c):
        obs = VelocityObserver(w, T, m)
        obs.reset(0.0)
        for k in range(int(60.0 / (w * T))):
            v = obs.update(0.0, 100.0 + (1.0 - c) * r * k * T)
        return v

    for w in (50.0, 150.0, 1500.0):
        v = settled(w, 0.0)
        # the continuous observer's value; the sampled one approaches it as w T -> 0
        if w * T <= 0.15:
            assert v == pytest.approx(3.0 * r / (m * w * w), rel=0.08)
        else:
            assert 0.5 * 3.0 * r / (m * w * w) < v < 3.0 * r / (m * w * w)
        assert settled(w, OBSERVER_INTEGRAL_FRACTION) == pytest.approx((1.0 - OBSERVER_INTEGRAL_FRACTION) * v, rel=1e-6)
    assert settled(150.0, 0.0) > 100.0 * settled(1500.0, 0.0)


@pytest.mark.parametrize("sigma0", [1.2e5, 1e7, 1e8])
def test_coarse_encoder_outer_gain_holds_with_and_without_the_integral_in_the_observer(sigma0):
    # change 17: with a 1 um encoder the law switches the observer's input from Fg to
    # Fg - c (Fi - Fi_latched) once the reference stops, so the designed k must be stable with
    # the gain margin in both regimes on the stuck and the sliding models; at 1 nm nothing
    # changes (the regime does not exist)
    import dataclasses as dc

    from ehs_hil.control.controller import OBSERVER_INTEGRAL_FRACTION, AdaptiveLuGreController, integral_ratio
    from ehs_hil.control.loop_design import LinearController, LinearPlant, force_constants, spectral_radius

    p = P.replace(friction__sigma0_n_per_m=sigma0, friction__sigma1_ns_per_m=759.3 * math.sqrt(sigma0 / 1.2e5),
                  sensors__position_quantum_m=1e-6)
    d = design_cascade(p, 1e-3)
    kq, kh = force_constants(p)
    m, f, k = p.cylinder.mass_kg, p.friction, d.k_per_s
    base = LinearController(1e-3, m, k, d.kf_rad_per_s, m * k**3 / integral_ratio(p, k), d.velocity_rad_per_s,
                            0.0, 1.0, kq, kh)
    stuck = LinearPlant(m, f.sigma0_n_per_m, f.sigma1_ns_per_m + f.sigma2_ns_per_m, kq, kh, 0.0, 0.0)
    sliding = LinearPlant(m, 0.0, f.sigma2_ns_per_m, kq, kh, 0.0, 0.0)
    for ctl in (base, dc.replace(base, observer_integral_fraction=OBSERVER_INTEGRAL_FRACTION)):
        for plant in (stuck, sliding):
            assert spectral_radius(plant, ctl) < 1.0
            assert spectral_radius(plant, ctl, P.controller.outer_gain_margin) < 1.0
    assert AdaptiveLuGreController(p, 1e-3)._obs_wo_i
    assert not AdaptiveLuGreController(P.replace(sensors__position_quantum_m=1e-9), 1e-3)._obs_wo_i


# --- change 19: coarse encoders, the observer's friction input and its stuck regime ---------


def test_stuck_presliding_fraction_is_the_spring_share_of_a_force_change_at_the_observer_bandwidth():
    # a force F at w on a free mass moves it F / (m w^2), on a stuck one F / (m w^2 + sigma0):
    # the observer that models a free mass must leave out sigma0 / (sigma0 + m w^2) of F
    from ehs_hil.control.controller import stuck_presliding_fraction

    m, w = P.cylinder.mass_kg, 150.0
    last = 0.0
    for s0 in (1.2e5, 1e6, 1e7, 1e8):
        c = stuck_presliding_fraction(P.replace(friction__sigma0_n_per_m=s0), w)
        assert 0.0 < c < 1.0 and c > last
        free, stuck = 1.0 / (m * w * w), 1.0 / (m * w * w + s0)
        assert (1.0 - c) * free == pytest.approx(stuck, rel=1e-12)
        last = c


@pytest.mark.parametrize("sigma0", [1.2e5, 1e7, 1e8])
def test_stuck_observer_fraction_is_the_largest_grid_value_that_keeps_the_design_stable_with_margin(sigma0):
    import dataclasses as dc

    from ehs_hil.control.controller import (OBSERVER_INTEGRAL_FRACTION, STUCK_FRACTION_STEP, integral_ratio,
                                            stuck_presliding_fraction)
    from ehs_hil.control.loop_design import LinearController, LinearPlant, force_constants, spectral_radius

    p = P.replace(friction__sigma0_n_per_m=sigma0, friction__sigma1_ns_per_m=759.3 * math.sqrt(sigma0 / 1.2e5),
                  sensors__position_quantum_m=1e-6)
    d = design_cascade(p, 1e-3)
    c = d.observer_stuck_fraction
    c0 = stuck_presliding_fraction(p, d.velocity_rad_per_s)
    assert 0.0 < c <= c0 + 1e-15
    kq, kh = force_constants(p)
    m, f, k = p.cylinder.mass_kg, p.friction, d.k_per_s
    base = LinearController(1e-3, m, k, d.kf_rad_per_s, m * k**3 / integral_ratio(p, k), d.velocity_rad_per_s,
                            0.0, 1.0, kq, kh, observer_integral_fraction=OBSERVER_INTEGRAL_FRACTION)
    plants = [LinearPlant(m, s, f.sigma1_ns_per_m + f.sigma2_ns_per_m, kq, kh, 0.0, 0.0)
              for s in (sigma0, 2.0 * sigma0, 0.5 * sigma0)] + [LinearPlant(m, 0.0, f.sigma2_ns_per_m, kq, kh, 0.0, 0.0)]

    def holds(cc):
        ctl = dc.replace(base, observer_stuck_fraction=cc)
        return all(spectral_radius(pl, ctl) < 1.0 and spectral_radius(pl, ctl, P.controller.outer_gain_margin) < 1.0
                   for pl in plants)

    assert holds(c)
    if c < c0 * (1.0 - 1e-9):
        assert not holds(c / STUCK_FRACTION_STEP)  # the grid's next value up fails
    # no regime at 1 nm and 0.1 um: the design leaves the observer alone
    for q in (1e-9, 1e-7):
        assert design_cascade(p.replace(sensors__position_quantum_m=q), 1e-3).observer_stuck_fraction == 0.0


def test_handing_the_left_out_force_to_the_disturbance_state_gives_the_same_prediction():
    # the stuck regime ends by d <- d - left/m and the full force: the observer then predicts
    # exactly what it would have with the input f - left, so the switch is bumpless
    import random

    rng = random.Random(3)
    a, b = VelocityObserver(150.0, 1e-3, 52.0), VelocityObserver(150.0, 1e-3, 52.0)
    left = 37.0
    b.d -= left / 52.0
    for k in range(200):
        x, f = rng.uniform(-1e-6, 1e-6) + 1e-5 * k * 1e-3, rng.uniform(-500.0, 500.0)
        assert a.update(x, f - left) == pytest.approx(b.update(x, f), abs=1e-12)


def _coarse_stuck_run(controller, n, fg_of_k, x=0.0):
    """The law held at rest (setpoint = the reading) on a stuck axis whose measured force follows
    fg_of_k; returns the velocity estimates."""
    ap, ah = P.cylinder.area_cap_m2, P.cylinder.area_rod_m2
    p2 = 5e6
    out = []
    for k in range(n):
        p1 = (fg_of_k(k) + ah * p2) / ap
        out.append(controller.update(Measurement(x, p1, p2), x).velocity_estimate_m_per_s)
    return out


@pytest.mark.parametrize("sigma0", [1e6, 1e8])
def test_on_a_stuck_coarse_axis_a_force_ramp_reads_as_less_velocity_in_the_stuck_regime(sigma0):
    # reference stopped, readings not moving: the observer's input leaves out c of the force change
    # since the regime began, so a ramp of the force (friction cancelling it) reads as (1 - c) of the
    # velocity it read before; with the readings moving the regime is off
    p = P.replace(friction__sigma0_n_per_m=sigma0, friction__sigma1_ns_per_m=759.3 * math.sqrt(sigma0 / 1.2e5),
                  sensors__position_quantum_m=1e-6)
    with_regime = AdaptiveLuGreController(p, 1e-3)
    without = AdaptiveLuGreController(p, 1e-3)
    without._stuck_c = 0.0
    c = with_regime._stuck_c
    assert c == with_regime.design.observer_stuck_fraction > 0.0
    ramp = lambda k: 100.0 + 2000.0 * 1e-3 * k  # noqa: E731  (2 kN/s)
    va = _coarse_stuck_run(with_regime, 400, ramp)
    vb = _coarse_stuck_run(without, 400, ramp)
    assert abs(vb[-1]) > 1e-5
    assert abs(va[-1]) < (1.0 - c) * abs(vb[-1]) * 1.3
    assert abs(va[-1]) > (1.0 - c) * abs(vb[-1]) * 0.7
    assert with_regime._stuck_f0 is not None
    # a reading that moves more than a quantum over the window ends the regime (bumpless)
    d_before = with_regime.velocity.d
    left = with_regime._stuck_left
    with_regime.update(Measurement(3e-6, 5e6, 5e6), 3e-6)
    assert with_regime._stuck_f0 is None
    assert with_regime.velocity.d != d_before and left != 0.0


def test_the_coarse_observer_takes_the_friction_feedforward_as_a_known_force_and_finer_encoders_do_not():
    # with a 1 um encoder the observer's input is Fg minus the law's (last period's) friction
    # estimate; 1 nm and 0.1 um keep Fg (their updates are those of before, bit for bit)
    coarse = AdaptiveLuGreController(P.replace(sensors__position_quantum_m=1e-6), 1e-3)
    assert coarse._obs_ff
    for q in (1e-9, 1e-7):
        fine = AdaptiveLuGreController(P.replace(sensors__position_quantum_m=q), 1e-3)
        assert not fine._obs_ff and fine._stuck_c == 0.0
    # the observer sees Fg - Ff^: feed a force equal to the feedforward on a ramp and the input
    # the observer got is (nearly) zero net force
    seen = []

    class Spy:
        def __init__(self, obs):
            self.obs = obs

        def update(self, x, f):
            seen.append(f)
            return self.obs.update(x, f)

        def __getattr__(self, name):
            return getattr(self.obs, name)

    coarse.velocity = Spy(coarse.velocity)
    ap, ah = P.cylinder.area_cap_m2, P.cylinder.area_rod_m2
    fprev = 0.0
    for k in range(300):
        r = 1e-3 * k * 1e-3
        out = coarse.update(Measurement(r, (fprev + ah * 5e6) / ap, 5e6), r)
        fprev = out.friction_estimate_n
    assert abs(fprev) > 20.0  # the feedforward carries the (presliding) friction of the 1 mm/s ramp
    assert abs(seen[-1]) < 1e-6 * abs(fprev) + 1e-6


def test_only_the_compensated_law_feeds_its_friction_model_to_the_coarse_observer():
    # change 19: the baselines keep Fg (uncompensated has no friction model; static_ff's
    # sign-switching feedforward is no force model for the observer) but get the stuck regime
    p = P.replace(sensors__position_quantum_m=1e-6)
    assert AdaptiveLuGreController(p, 1e-3)._obs_ff
    for cls in (UncompensatedController, StaticFrictionController):
        c = cls(p, 1e-3)
        assert not c._obs_ff and c._stuck_c == c.design.observer_stuck_fraction > 0.0
# --- change 20: the slow-ramp design (partly stuck bristles) -------------------------------


def _stiff_spool_params(tau_s=2.5e-3, sigma0=1e8):
    return P.replace(friction__sigma0_n_per_m=sigma0, friction__sigma1_ns_per_m=759.3 * math.sqrt(sigma0 / 1.2e5),
                     valve__spool_time_constant_s=tau_s, sensors__position_quantum_m=1e-9,
                     sensors__pressure_quantum_pa=125.0)


def _partial_radius(p, dsg, s):
    from ehs_hil.control.controller import integral_ratio
    from ehs_hil.control.loop_design import LinearController, LinearPlant, force_constants, spectral_radius

    kq, kh = force_constants(p)
    m, f, k = p.cylinder.mass_kg, p.friction, dsg.k_per_s
    tau = p.valve.spool_time_constant_s
    c = LinearController(1e-3, m, k, dsg.kf_rad_per_s, m * k**3 / integral_ratio(p, k), dsg.velocity_rad_per_s,
                         dsg.spool_tau_s, dsg.lead_ratio, kq, kh, p.controller.command_delay_s,
                         dsg.delay_compensation)
    return max(spectral_radius(LinearPlant(m, s * f.sigma0_n_per_m, s * f.sigma1_ns_per_m + f.sigma2_ns_per_m,
                                           kq, kh, t, p.controller.command_delay_s), c)
               for t in ((tau,) if tau <= 0.0 else (0.8 * tau, tau, 1.2 * tau)))


@pytest.mark.parametrize("tau_s", [1e-3, 2.5e-3, 5e-3])
def test_slow_ramp_design_is_stable_on_partly_stuck_bristles_where_the_main_design_is_not(tau_s):
    # change 20's cause: LuGre's tangent stiffness and damping on the way to breakaway are
    # s sigma0, s sigma1 (0 < s < 1); on the stiff seal with a spool lag the main design's loop
    # has an unstable 150-200 Hz mode there (the robustness set had s = 1 and 0 only), the
    # slow-ramp design has none, and it is still stable on the main set (stuck, sliding)
    from ehs_hil.control.controller import PARTIAL_STICK_FRACTIONS, design_slow_ramp

    p = _stiff_spool_params(tau_s)
    main, slow = design_cascade(p, 1e-3), design_slow_ramp(p, 1e-3)
    assert max(_partial_radius(p, main, s) for s in (0.4, 0.5, 0.6)) > 1.0
    for s in PARTIAL_STICK_FRACTIONS + (0.4, 0.6):
        assert _partial_radius(p, slow, s) < 1.0
    for s in (1.0, 0.0):
        assert _partial_radius(p, slow, s) < 1.0
    assert slow.outer_gain_verified is True
    assert slow.kf_rad_per_s <= main.kf_rad_per_s


def test_slow_ramp_design_equals_the_main_one_where_partial_sticking_is_stable():
    # on the paper's seal (and every matrix row below 1e8) the partial models do not bind: no
    # second design, the law is the one before
    from ehs_hil.control.controller import design_slow_ramp

    for p in (P, _stiff_spool_params(2.5e-3, sigma0=1e6)):
        a, b = design_cascade(p, 1e-3), design_slow_ramp(p, 1e-3)
        assert (a.k_per_s, a.kf_rad_per_s) == (b.k_per_s, b.kf_rad_per_s)
        assert AdaptiveLuGreController(p, 1e-3)._design_slow is None
    # coarse encoders (slow velocity observer) keep the main design on slow ramps too
    stiff = _stiff_spool_params(2.5e-3)
    assert AdaptiveLuGreController(stiff, 1e-3)._design_slow is not None
    for q in (1e-7, 1e-6):
        assert AdaptiveLuGreController(stiff.replace(sensors__position_quantum_m=q), 1e-3)._design_slow is None


def _drive(ctl, setpoints, x=0.0):
    flags = []
    for r in setpoints:
        ctl.update(Measurement(x, 5e6, 5e6, None), r)
        flags.append((ctl._slow_on, ctl._k, ctl._kf))
    return flags


@pytest.mark.parametrize("kind", ["compensated", "uncompensated", "static_ff"])
def test_slow_ramp_schedule_follows_the_setpoint_stream(kind):
    # the slow-ramp design while the raw setpoint moves as a ramp of at most Fs/sigma0 per
    # 20 ms, for SLOW_RAMP_HOLD_PERIODS after; a step, a fast ramp and rest keep the main one
    from ehs_hil.control.controller import SLOW_RAMP_HOLD_PERIODS

    p = _stiff_spool_params(2.5e-3)
    ctl = make_controller(kind, p, 1e-3)
    main, slow = ctl._design_main, ctl._design_slow
    assert slow is not None and slow.k_per_s != main.k_per_s
    ctl.reset(0.0)
    # a 1 mm step, then rest: never the slow design
    assert not any(f[0] for f in _drive(ctl, [1e-3] * 200))
    # a fast ramp (1 mm/s > 0.225 mm/s on this seal): never
    ctl.reset(0.0)
    assert not any(f[0] for f in _drive(ctl, [1e-6 * i for i in range(200)]))
    # 0.01 mm/s: from the third sample on, with the slow design's gains
    ctl.reset(0.0)
    flags = _drive(ctl, [1e-8 * i for i in range(100)])
    assert not flags[1][0] and all(f[0] for f in flags[2:])
    assert flags[-1][1:] == (slow.k_per_s, slow.kf_rad_per_s)
    # the ramp stops: the slow design is kept for the hold, then the main one
    flags = _drive(ctl, [1e-6] * (SLOW_RAMP_HOLD_PERIODS + 5))
    assert all(f[0] for f in flags[:SLOW_RAMP_HOLD_PERIODS - 1])
    assert not flags[-1][0] and flags[-1][1:] == (main.k_per_s, main.kf_rad_per_s)
    assert ctl.diagnostics()["slow_ramp_k_per_s"] == slow.k_per_s
    # reset returns to the main design
    _drive(ctl, [1e-8 * i for i in range(10)])
    ctl.reset(0.0)
    assert not ctl._slow_on and ctl._k == main.k_per_s


def test_slow_ramp_real_time_redesign_keeps_both_designs_ceilings():
    # set_command_delay re-designs without a search: neither design's k nor kf may rise above
    # what its search found (the slow design's lower kf is what makes it stable)
    p = _stiff_spool_params(1e-3)
    ctl = make_controller("compensated", p, 1e-3)
    main, slow = ctl._design_main, ctl._design_slow
    for d in (0.0, 2e-4, 5e-4, 9e-4):
        ctl.set_command_delay(d)
        assert ctl._design_main.k_per_s <= main.k_per_s + 1e-9
        assert ctl._design_main.kf_rad_per_s <= main.kf_rad_per_s + 1e-9
        assert ctl._design_slow.k_per_s <= slow.k_per_s + 1e-9
        assert ctl._design_slow.kf_rad_per_s <= slow.kf_rad_per_s + 1e-9


def test_slow_ramp_design_keeps_the_stiff_ramp_moving():
    # closed loop, in process: 1e8 N/m, 2.5 ms spool, 1 nm / 125 Pa, 0.01 mm/s for 3 s. With
    # the main design the ramp rode a 150-200 Hz presliding oscillation, ran 40 um ahead and
    # stuck for seconds (matrix: 13.9 um RMS, 2 stop-go events); now it follows
    from ehs_hil import scenarios
    from ehs_hil.simulation import simulate

    r = simulate(scenarios.ramp(1e-5, 3.0), "compensated", _stiff_spool_params(2.5e-3), period_s=1e-3)
    assert r.metrics["stick_slip_events"] == 0
    assert r.metrics["rms_tracking_error_m"] < 1e-6
    assert r.quality["stable"]
# --- change 21: the ramp path (docs/controller.md) ---

def _row(sigma0, q=1e-9):
    return P.replace(friction__sigma0_n_per_m=sigma0, friction__sigma1_ns_per_m=759.3 * math.sqrt(sigma0 / 1.2e5),
                     sensors__position_quantum_m=q)


def test_prefilter_flags_a_ramp_setpoint_and_never_a_step_or_a_hold():
    pf = Prefilter(350.0, 1e-3, 4, rate_feedforward=True)
    pf.reset(0.0)
    flags = []
    for k in range(50):
        pf.update(1e-5 * k * 1e-3)
        flags.append(pf.ramp)
    assert not any(flags[:2]) and all(flags[3:])  # two periods of history first
    assert pf.ramp_rate == pytest.approx(1e-5, rel=1e-6)  # the ramp's slope, m/s
    for sp in [1e-3] * 30 + [2e-3] * 30:  # steps and holds
        pf.update(sp)
        assert not pf.ramp and pf.ramp_rate == 0.0
    plain = Prefilter(350.0, 1e-3, 4)  # without the rate feedforward there is no ramp path
    for k in range(10):
        plain.update(1e-5 * k * 1e-3)
        assert not plain.ramp


def _run(ctl, setpoints, offset_m=0.0, q=0.0):
    """Feed the controller its own reference (plus an offset, quantised to q) as the measured position."""
    xd = setpoints[0]
    out = []
    for sp in setpoints:
        x = xd + offset_m
        if q > 0.0:
            x = round(x / q) * q
        o = ctl.update(Measurement(x, 6e6, 7e6), sp)
        xd = o.reference_m
        out.append(o)
    return out


@pytest.mark.parametrize("kind", ["compensated", "uncompensated", "static_ff", "pid"])
def test_the_ramp_path_leaves_a_step_bit_identical(kind, monkeypatch):
    # change 21 acts only while the setpoint is a ramp: a step (never two equal moves) gives the
    # same commands with every part of it switched off
    import ehs_hil.control.controller as C

    p = _row(1e8, 1e-7)
    sps = [0.0] * 5 + [1e-3] * 300
    a = [o.command_v for o in _run(make_controller(kind, p, 1e-3), sps, offset_m=-2e-7, q=1e-7)]
    monkeypatch.setattr(C, "RAMP_INTEGRAL_DEADZONE", True)
    monkeypatch.setattr(C, "RAMP_FEEDFORWARD_FRACTION", 0.99)
    monkeypatch.setattr(C, "RAMP_BRISTLE_GAIN", 0.0)
    b = [o.command_v for o in _run(make_controller(kind, p, 1e-3), sps, offset_m=-2e-7, q=1e-7)]
    assert a == b


@pytest.mark.parametrize("q", [1e-9, 1e-7])
def test_on_a_ramp_the_integral_takes_an_error_inside_the_dead_zone_and_at_rest_it_does_not(q):
    # the integral's dead zone of one quantum (change 2) is for the axis at rest; on a ramp the
    # position crosses codes and an error of a fraction of a quantum is integrated
    p = _row(1e6, q)
    ramp = [1e-5 * k * 1e-3 for k in range(400)]
    c = make_controller("uncompensated", p, 1e-3)
    _run(c, ramp, offset_m=-0.4 * q)
    assert c.integral_n > 0.0  # behind the reference: the integral pushes forward
    c2 = make_controller("uncompensated", p, 1e-3)
    _run(c2, [0.0] * 400, offset_m=-0.4 * q)
    assert c2.integral_n == 0.0


def test_on_a_ramp_the_bristle_feedforward_reaches_fs_and_returns_below_the_cap_after_it():
    # change 21: 0.99 Fs left 1 % of a sliding stiff axis' friction to the integral; the cap
    # is lifted on a ramp (fine encoder) and returns once the setpoint holds
    import ehs_hil.control.controller as C

    p = _row(1e8)
    fs = p.friction.static_n
    c = make_controller("compensated", p, 1e-3)
    ramp = [1e-4 * k * 1e-3 for k in range(600)]  # 0.1 mm/s: z0 reaches g(vd) ~ Fs/sigma0 in 0.2 s
    peak = max(c.bristle_force() for _ in _run(c, ramp))
    assert 0.995 * fs < peak <= fs * (1 + 1e-12)
    tail = [ramp[-1]] * 300
    forces = []
    xd = c.last_output.reference_m
    for k, sp in enumerate(tail):
        o = c.update(Measurement(xd, 6e6, 7e6), sp)
        xd = o.reference_m
        forces.append(c.bristle_force())
    cap = p.controller.static_feedforward_fraction * fs
    extra = (1.0 - p.controller.static_feedforward_fraction) * fs
    for k, f in enumerate(forces):  # never above the cap plus the decaying extra
        assert abs(f) <= cap + extra * math.exp(-k * 1e-3 / C.RAMP_CAP_RETURN_S) * 1.0001 + 1e-9
    assert abs(forces[-1]) <= cap + 0.01 * extra
    # a coarse encoder keeps the cap on the ramp
    c2 = make_controller("compensated", _row(1e8, 1e-7), 1e-3)
    assert max(c2.bristle_force() for _ in _run(c2, ramp)) <= 0.99 * fs * (1 + 1e-12)


def test_on_a_slow_ramp_the_bristle_observer_turns_towards_the_correction_and_is_unchanged_within_a_quantum(monkeypatch):
    # change 21: z0 is driven by vd - c k dz(e1, q): ahead of the reference by more than a
    # quantum the bristle estimate grows slower than the reference's LuGre state (less force
    # forward), behind it grows faster; within a quantum it is the reference's, exactly
    import ehs_hil.control.controller as C

    q = 1e-7
    p = _row(1e7, q)
    ramp = [1e-5 * k * 1e-3 for k in range(1500)]

    def z0(offset, gain=None):
        if gain is not None:
            monkeypatch.setattr(C, "RAMP_BRISTLE_GAIN", gain)
        c = make_controller("compensated", p, 1e-3)
        _run(c, ramp, offset_m=offset)
        assert c._slow_ramp  # 0.01 mm/s with 0.1 um is a slow ramp: |vd| <= k q
        return c.z0_hat

    ahead, behind, inside = z0(5 * q), z0(-5 * q), (z0(0.5 * q), z0(0.0), z0(-0.5 * q))  # the law as configured
    ref = z0(0.0, gain=0.0)
    assert z0(0.3 * q, gain=0.0) == ref  # without the correction z0 does not see e1
    assert ahead < ref < behind
    assert inside == (ref, ref, ref)  # within a quantum (the fed reference lags 0.1 q)
    g = p.friction.static_n / p.friction.sigma0_n_per_m
    assert max(abs(ahead), abs(behind)) <= 3 * g  # the observer's clamp (bounded estimate)


def test_a_fast_ramp_keeps_the_bristle_observer_on_the_reference():
    # the slow-ramp correction needs |vd| <= k max(q, 1 um): 1 mm/s is not slow with 1 nm, 0.1 um or
    # 1 um (k <= 300), 0.01 mm/s is (the next test's other half)
    for q, rate in ((1e-9, 1e-3), (1e-7, 1e-3), (1e-6, 1e-3)):
        p = _row(1e7, q)
        ramp = [rate * k * 1e-3 for k in range(300)]
        a = make_controller("compensated", p, 1e-3)
        _run(a, ramp, offset_m=5 * q)
        b = make_controller("compensated", p, 1e-3)
        _run(b, ramp, offset_m=0.0)
        assert not a._slow_ramp
        assert a.z0_hat == b.z0_hat
    c = make_controller("compensated", _row(1e7, 1e-9), 1e-3)
    _run(c, [1e-5 * k * 1e-3 for k in range(300)])
    assert c._slow_ramp


def test_the_pid_integral_takes_a_sub_quantum_error_on_a_ramp_and_not_at_rest():
    # change 21 (a) for the PID baseline too (its integral had the same dead zone of one quantum)
    q = 1e-7
    p = _row(1e6, q)
    c = make_controller("pid", p, 1e-3)
    _run(c, [1e-5 * k * 1e-3 for k in range(400)], offset_m=-0.4 * q)
    assert c._integral > 0.0  # behind: xd - x > 0 is integrated
    c2 = make_controller("pid", p, 1e-3)
    _run(c2, [0.0] * 400, offset_m=-0.4 * q)
    assert c2._integral == 0.0


# --- change 22: the move/rest schedule for coarse encoders -------------------------------


def _coarse_params(q: float) -> SystemParams:
    return SystemParams().replace(sensors__position_quantum_m=q)


def _rest_meas(ctl, x: float, fg: float) -> Measurement:
    """A reading at position x with the chambers giving the hydraulic force fg (p2 at 40 bar)."""
    c = ctl.params.cylinder
    p2 = 4e6
    return Measurement(x, (fg + c.area_rod_m2 * p2) / c.area_cap_m2, p2)


def test_move_rest_only_for_coarse_encoders_and_finer_ones_unchanged():
    # 1 nm and 0.1 um: the law itself (no wrapper), so those cells stay bit for bit; 1 um: the
    # schedule, its move law designed for the reference quantum (the nominal observer bandwidth)
    from ehs_hil.control.move_rest import MoveRestController

    for q in (1e-9, 1e-7):
        ctl = make_controller("compensated", _coarse_params(q), 1e-3)
        assert type(ctl) is AdaptiveLuGreController
    ctl = make_controller("compensated", _coarse_params(1e-6), 1e-3)
    assert isinstance(ctl, MoveRestController)
    cp = ctl.params.controller
    assert ctl.move.design.velocity_rad_per_s == cp.velocity_observer_rad_per_s
    assert ctl.rest.design.velocity_rad_per_s < 0.2 * cp.velocity_observer_rad_per_s


def test_move_rest_step_switches_to_the_move_law_bumplessly():
    # at rest on the rest law, then a 1 mm step: the first period of the step runs the move law,
    # whose force demand is the one the rest law would have asked (the integral moved for it),
    # and the observer's velocity carries over
    import copy

    ctl = make_controller("compensated", _coarse_params(1e-6), 1e-3)
    ctl.reset(0.0)
    for _ in range(60):
        ctl.update(_rest_meas(ctl, 0.0, 150.0), 0.0)
    assert ctl.active is ctl.rest and ctl.switches == 0
    alone = object.__new__(type(ctl.rest))  # the rest law as it would go on (a copy)
    alone.__dict__.update(copy.deepcopy(ctl.rest.__dict__))
    meas = _rest_meas(ctl, 1e-6, 160.0)
    want = alone.update(meas, 1e-3)
    out = ctl.update(meas, 1e-3)
    assert ctl.active is ctl.move and ctl.switches == 1
    assert out.force_demand_n == pytest.approx(want.force_demand_n, abs=1e-6)
    assert out.reference_m == want.reference_m


def test_move_rest_hysteresis_hold_and_no_chattering():
    # after a move: the rest law only once the reference has stopped and the error has stayed
    # within 3 quanta with still readings for the hold; back to the move law only beyond 25 quanta
    from ehs_hil.control import move_rest as mr

    q = 1e-6
    ctl = make_controller("compensated", _coarse_params(q), 1e-3)
    ctl.reset(0.0)
    ctl.update(_rest_meas(ctl, 0.0, 0.0), 1e-4)  # a 0.1 mm step: the move law
    assert ctl.active is ctl.move
    # the reference settles (prefilter, about 40 ms) with the axis following it exactly
    x = 0.0
    for _ in range(300):
        if ctl.active is ctl.rest:
            break
        x = ctl.move.prefilter.xd
        ctl.update(_rest_meas(ctl, round(x / q) * q, 100.0), 1e-4)
    assert ctl.active is ctl.rest
    n = ctl.switches
    assert n == 2
    # errors between the bands (5 and 20 quanta): the rest law stays
    for e in (5, 20, -20, 5):
        for _ in range(30):
            ctl.update(_rest_meas(ctl, 1e-4 + e * q, 100.0), 1e-4)
            assert ctl.active is ctl.rest
    # beyond the move band: the move law at once, and not back before the hold has passed again
    ctl.update(_rest_meas(ctl, 1e-4 + 30 * q, 100.0), 1e-4)
    assert ctl.active is ctl.move and ctl.switches == n + 1
    for i in range(mr.REST_HOLD_PERIODS - 1):
        ctl.update(_rest_meas(ctl, 1e-4, 100.0), 1e-4)
        assert ctl.active is ctl.move
    for _ in range(3):
        ctl.update(_rest_meas(ctl, 1e-4, 100.0), 1e-4)
    assert ctl.active is ctl.rest and ctl.switches == n + 2


def test_move_rest_entry_holds_the_mean_force_less_the_friction_beyond_coulomb():
    # the rest law takes over a resting axis with v = 0 and asks the mean measured force of the
    # hold, less the part of the move law's friction feedforward beyond the Coulomb level (held
    # above it a stuck LuGre axis creeps); the rest of the held force (a load) is kept. A stiff
    # seal (1e8 N/m): the cut's bound sigma0 * 3 quanta (300 N) is not reached here (see
    # test_move_rest_friction_cut_bounded_by_the_rest_band_on_the_presliding_stiffness)
    q = 1e-6
    p = _coarse_params(q).replace(friction__sigma0_n_per_m=1e8)
    fc = p.friction.coulomb_n
    fs = p.friction.static_n
    cases = [(h, None) for h in (0.5 * fc, 1.4 * fc, -1.4 * fc)]
    cases += [(1.4 * fc, 0.95 * fs), (-1.4 * fc, -0.95 * fs), (0.2 * fc, 0.95 * fs)]  # bristle force held
    clipped = 0
    for held, bristle in cases:
        ctl = make_controller("compensated", p, 1e-3)
        ctl.reset(0.0)
        ctl.update(_rest_meas(ctl, 0.0, held), 1e-4)
        ff = None
        for _ in range(300):
            if bristle is not None:  # the move law's bristle estimate held beyond Fc
                ctl.move.z0_hat = bristle / ctl.move.sigma0_hat
            ff = ctl.move._ff_prev
            ctl.update(_rest_meas(ctl, round(ctl.move.prefilter.xd / q) * q, held), 1e-4)
            if ctl.active is ctl.rest:
                break
        assert ctl.active is ctl.rest
        want = held - (ff - max(-fc, min(fc, ff)))
        clipped += abs(ff) > fc
        assert ctl.last_output.force_demand_n == pytest.approx(want, abs=1e-6)
        if abs(want - held) < 1e-9:  # (one update since, on still readings and the same force)
            assert abs(ctl.rest.velocity.v) < 1e-9
    assert clipped >= 3  # the Coulomb bound was exercised (all six on the stiff seal)


def test_move_rest_ramps_stay_on_the_rest_law():
    # a slow ramp from rest never switches: the 1 um ramps are the rest law's, as before change 22
    q = 1e-6
    p = _coarse_params(q)
    ctl = make_controller("compensated", p, 1e-3)
    ref = AdaptiveLuGreController(p, 1e-3)
    ctl.reset(0.0)
    ref.reset(0.0)
    for i in range(400):
        sp = 1e-8 * i
        m = _rest_meas(ctl, round(sp / q) * q, 120.0)
        assert ctl.update(m, sp) == ref.update(m, sp)
    assert ctl.switches == 0


def test_move_rest_timeout_entry_holds_the_measured_force_as_it_is():
    # the rest law after the timeout (error between the bands, readings still): the mean measured
    # force of the hold, nothing taken off for the friction beyond Coulomb (that kicked a creeping
    # axis back into the move law: random plant 79/1's 156 um, 0.5 V limit cycle)
    from ehs_hil.control import move_rest as mr

    q = 1e-6
    p = _coarse_params(q)
    fc, fs = p.friction.coulomb_n, p.friction.static_n
    for held in (1.4 * fc, -1.4 * fc):
        ctl = make_controller("compensated", p, 1e-3)
        ctl.reset(0.0)
        ctl.update(_rest_meas(ctl, 0.0, held), 1e-4)
        offset = 10 * q if held > 0 else -10 * q  # between the rest band (3) and the move band (25)
        ff = None
        entered_at = None
        for k in range(600):
            ctl.move.z0_hat = (0.95 * fs if held > 0 else -0.95 * fs) / ctl.move.sigma0_hat
            ff = ctl.move._ff_prev
            x = round((ctl.move.prefilter.xd + offset) / q) * q
            ctl.update(_rest_meas(ctl, x, held), 1e-4)
            if ctl.active is ctl.rest:
                entered_at = k
                break
        assert ctl.active is ctl.rest and entered_at is not None
        assert not ctl._in_band_entry  # it was the timeout, not the band
        assert abs(ff) > fc  # the friction feedforward was beyond Coulomb: the old rule would cut it
        assert ctl.last_output.force_demand_n == pytest.approx(held, abs=1e-6)
        # the timeout counts from the reference's stop: not before REST_TIMEOUT_PERIODS
        assert entered_at >= mr.REST_TIMEOUT_PERIODS


def test_move_rest_friction_cut_bounded_by_the_rest_band_on_the_presliding_stiffness():
    # an entry from the rest band takes off the friction feedforward beyond Coulomb, but at most
    # sigma0 * REST_BAND_QUANTA * q: a larger step in the held force walks a stuck axis on a
    # compliant seal out of the rest band (random plant 79/3: 86 N on 7.2e6 N/m, 20 um out)
    from hypothesis import given, settings, strategies as st
    from ehs_hil.control import move_rest as mr

    q = 1e-6
    ctl = make_controller("compensated", _coarse_params(q), 1e-3)

    @settings(max_examples=200, deadline=None)
    @given(st.floats(1e5, 1e9), st.floats(-3000.0, 3000.0))
    def prop(sigma0, ff):
        p = _coarse_params(q).replace(friction__sigma0_n_per_m=sigma0)
        ctl.params = p  # (the cut reads the model's friction parameters only)
        fc = p.friction.coulomb_n
        cut = ctl._friction_cut(ff)
        b = sigma0 * mr.REST_BAND_QUANTA * q
        assert abs(cut) <= b * (1 + 1e-6)
        beyond = ff - max(-fc, min(fc, ff))
        assert cut * beyond >= 0.0  # never the wrong way
        assert abs(ff - cut) >= min(abs(ff), fc) - 1e-9  # never below Coulomb
        if abs(beyond) <= b:
            assert cut == pytest.approx(beyond, abs=1e-9)  # within the bound: the rule as before
        else:
            assert abs(cut) == pytest.approx(b, rel=1e-6)  # beyond it: the bound exactly

    prop()
    # and through an actual entry from the rest band: a compliant seal (1e6 N/m, bound 3 N)
    p = _coarse_params(q).replace(friction__sigma0_n_per_m=1e6)
    fc, fs = p.friction.coulomb_n, p.friction.static_n
    for held in (1.4 * fc, -1.4 * fc):
        ctl = make_controller("compensated", p, 1e-3)
        ctl.reset(0.0)
        ctl.update(_rest_meas(ctl, 0.0, held), 1e-4)
        ff = None
        for _ in range(300):
            ctl.move.z0_hat = (0.95 * fs if held > 0 else -0.95 * fs) / ctl.move.sigma0_hat
            ff = ctl.move._ff_prev
            ctl.update(_rest_meas(ctl, round(ctl.move.prefilter.xd / q) * q, held), 1e-4)
            if ctl.active is ctl.rest:
                break
        assert ctl.active is ctl.rest and ctl._in_band_entry
        assert abs(ff) - fc > 10.0  # the old rule would have cut more than 10 N
        b = 1e6 * mr.REST_BAND_QUANTA * q
        want = held - math.copysign(b, ff)
        assert ctl.last_output.force_demand_n == pytest.approx(want, abs=1e-6)


def test_move_rest_timeout_entry_beyond_the_rest_band_observer_balances_this_periods_force():
    # after the timeout with the error beyond the rest band, the measured force of the entry period
    # differs from the hold's mean (the move law's force noise): the rest law still asks the mean,
    # but its observer balances the force it is given now, so a still axis does not read as moving
    # (balancing the mean, the slow observer integrated the difference into a velocity: random
    # plant 84/1 read -1 mm/s within 5 periods and the law pushed the axis 7 um further out)
    q = 1e-6
    p = _coarse_params(q)
    fc = p.friction.coulomb_n
    m = p.cylinder.mass_kg
    for held, wiggle in ((0.5 * fc, 30.0), (-0.5 * fc, -30.0)):
        ctl = make_controller("compensated", p, 1e-3)
        ctl.reset(0.0)
        ctl.update(_rest_meas(ctl, 0.0, held), 1e-4)
        x = 0.0
        fgs = []
        for k in range(600):
            x = round((ctl.move.prefilter.xd + 10 * q) / q) * q  # between the bands
            fg = held + (wiggle if k % 2 else -wiggle)
            fgs.append(fg)
            ctl.update(_rest_meas(ctl, x, fg), 1e-4)
            if ctl.active is ctl.rest:
                break
        assert ctl.active is ctl.rest and not ctl._in_band_entry
        mean = sum(fgs[-20:]) / 20
        assert abs(fgs[-1] - mean) == pytest.approx(abs(wiggle), rel=1e-6)  # the two differ
        assert ctl.last_output.force_demand_n == pytest.approx(mean, abs=1e-6)  # the law asks the mean
        vs = []
        for _ in range(5):  # still readings at this period's force
            ctl.update(_rest_meas(ctl, x, fgs[-1]), 1e-4)
            vs.append(abs(ctl.rest.velocity.v))
        # a 30 N mismatch for 5 periods on the observer would be of the order of 30 / m * 5e-3
        assert max(vs) < 0.1 * abs(wiggle) / m * 5e-3


# --- change 23 (issue 8): a held bristle force the axis shows to be more than the seal's ------------

def _stiff_seal(sigma0: float, fc: float, fs: float, model_factor: float = 1.0):
    base = SystemParams().replace(sensors__position_quantum_m=1e-9, sensors__pressure_quantum_pa=125.0)
    m = base.cylinder.mass_kg
    zeta = base.friction.sigma1_ns_per_m / (2.0 * math.sqrt(base.friction.sigma0_n_per_m * m))
    plant = base.replace(friction__sigma0_n_per_m=sigma0, friction__sigma1_ns_per_m=zeta * 2.0 * math.sqrt(sigma0 * m),
                         friction__coulomb_n=fc, friction__static_n=fs)
    ctl = plant.replace(friction__coulomb_n=fc * model_factor, friction__static_n=fs * model_factor)
    return ctl, plant


@pytest.mark.parametrize("sigma0", [1e7, 1e8])
def test_overshoot_past_the_presliding_range_drives_the_bristle_estimate_back(sigma0):
    # an axis past the reference, in the direction the held bristle force pushes, by more than
    # half the model's breakaway deflection Fs/sigma0 and still moving away slowly (|v| < 2 vs):
    # z0 is driven back by k dz(e1, w) over the period; behind the reference, too fast, or within
    # the presliding range, the step is the one without the correction
    p, _ = _stiff_seal(sigma0, 600.0, 900.0)
    T = 1e-3
    vs = p.friction.stribeck_velocity_m_per_s
    zb = LuGre(p.friction).z_bound()
    w = 0.5 * zb

    def z0_after(e1: float, v: float, z0: float) -> float:
        ctl = AdaptiveLuGreController(p, T)
        ctl.z0_hat = z0
        ctl._v_seen = v
        ctl.adapt(0.0, e1, 0.0, T)
        return ctl.z0_hat

    for sgn in (1.0, -1.0):
        z0 = sgn * 0.9 * zb
        free = z0_after(sgn * 0.2 * w, sgn * 0.5 * vs, z0)  # within w: no correction (vd = 0: z0 held)
        assert free == pytest.approx(z0, rel=1e-9)
        e1 = sgn * 3.0 * w
        ctl = AdaptiveLuGreController(p, T)
        got = z0_after(e1, sgn * 0.5 * vs, z0)
        assert sgn * (got - z0) < 0.0  # driven back, towards the seal's side
        # the drive is vr = -k dz(e1, w) through the LuGre step, z' = vr - |vr| z / g: against a
        # held z of the other sign it moves at most (1 + |z|/g) |vr| <= 2 |vr|
        assert abs(got - z0) <= 2.0 * ctl._k * (abs(e1) - w) * T * (1.0 + 1e-9)
        assert abs(got - z0) >= 0.5 * ctl._k * (abs(e1) - w) * T
        # behind the reference, moving back, or sliding faster than 2 vs: untouched
        assert z0_after(-e1, sgn * 0.5 * vs, z0) == pytest.approx(z0, rel=1e-9)
        assert z0_after(e1, -sgn * 0.5 * vs, z0) == pytest.approx(z0, rel=1e-9)
        assert z0_after(e1, sgn * 3.0 * vs, z0) == pytest.approx(z0, rel=1e-9)


def test_overestimated_friction_on_the_stiffest_seal_settles_the_1mm_step():
    # issue 8's failing cell: 1e8 N/m, 600-900 N, the controller's Fc, Fs 30 % high; before
    # change 23 the 1 mm step settled in 0.161 s with 18.6 % overshoot (the held 0.99 Fs_model
    # bristle force pushed the creeping axis past the target)
    from ehs_hil import scenarios
    from ehs_hil.simulation import simulate

    ctl, plant = _stiff_seal(1e8, 600.0, 900.0, 1.3)
    res = simulate(scenarios.step(1e-3, 0.5), "compensated", ctl, plant_params=plant, period_s=1e-3)
    assert res.quality["stable"]
    assert res.metrics["settling_time_s"] <= 0.08
    assert res.metrics["overshoot_pct"] < 10.0
