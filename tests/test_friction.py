"""Properties of the LuGre model (docs/equations.md section 2)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehs_hil.physics.friction import LuGre
from ehs_hil.physics.params import FrictionParams

P = FrictionParams()
F = LuGre(P)


def integrate_z(v_of_t, z0, t_end, dt=1e-5):
    z, t = z0, 0.0
    while t < t_end:
        z = F.step_z(v_of_t(t), z, dt)
        t += dt
    return z


@pytest.mark.parametrize("v", [-0.2, -0.03, -0.01, -1e-3, -1e-5, 1e-5, 1e-3, 0.01, 0.015, 0.05, 0.3])
def test_steady_state_force_is_the_stribeck_curve(v):
    # Integrate the bristle at constant velocity until steady: Ff must equal
    # Fc sign(v) + (Fs - Fc) exp(-(v/vs)^2) sign(v) + sigma2 v, computed independently here.
    g = F.g(v)
    t_end = 12.0 * g / abs(v)  # 12 relaxation lengths
    z = F.step_z(v, 0.0, t_end)  # exact for constant v
    stribeck = math.copysign(P.coulomb_n + (P.static_n - P.coulomb_n) * math.exp(-((v / P.stribeck_velocity_m_per_s) ** 2)), v)
    expected = stribeck + P.sigma2_ns_per_m * v
    assert F.force(v, z) == pytest.approx(expected, rel=1e-4)
    assert F.steady_state_force(v) == pytest.approx(expected, rel=1e-12)


def test_exponential_update_matches_fine_euler():
    v, z = 0.02, -1e-3
    exact = F.step_z(v, z, 1e-3)
    euler = z
    for _ in range(10000):
        euler += 1e-7 * F.z_dot(v, euler)
    assert exact == pytest.approx(euler, rel=1e-5)


def test_presliding_stiffness_is_sigma0():
    # Move 1 um slowly from rest (far below g(0) = Fs/sigma0 = 3.75 mm): Ff/x -> sigma0.
    v = 1e-6
    z = integrate_z(lambda t: v, 0.0, 1.0, dt=1e-4)  # x = 1e-6 m
    stiffness = (F.force(v, z) - P.sigma1_ns_per_m * F.z_dot(v, z) - P.sigma2_ns_per_m * v) / 1e-6
    assert stiffness == pytest.approx(P.sigma0_n_per_m, rel=1e-3)
    # and the total force is the spring force plus bounded damping terms
    assert F.force(v, z) == pytest.approx(P.sigma0_n_per_m * 1e-6, rel=0.01)


def test_presliding_hysteresis_loop_has_positive_area():
    # Sinusoidal displacement of amplitude comparable to g(0): force-displacement loop
    # encloses positive area (energy dissipated), so unloading differs from loading.
    amp, w = 2e-3, 2 * math.pi * 1.0
    dt = 1e-4
    z, x = 0.0, 0.0
    work = 0.0
    xs, fs = [], []
    for i in range(int(2.0 / dt)):
        t = i * dt
        v = amp * w * math.cos(w * t)
        f = F.force(v, z)
        if t >= 1.0:  # second cycle, after the initial transient
            work += f * v * dt
            xs.append(x)
            fs.append(f)
        z = F.step_z(v, z, dt)
        x += v * dt
    assert work > 0.0
    xs, fs = np.array(xs), np.array(fs)
    # at the same displacement (x ~ 0) the force differs by direction: hysteresis
    near0 = np.abs(xs) < 1e-4
    assert fs[near0].max() - fs[near0].min() > 0.2 * P.coulomb_n


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(min_value=-0.5, max_value=0.5, allow_nan=False), min_size=1, max_size=40),
    st.floats(min_value=-1.0, max_value=1.0),
)
def test_bristle_stays_within_fs_over_sigma0(velocities, z_frac):
    bound = F.z_bound()
    z = z_frac * bound
    for v in velocities:
        for _ in range(20):
            z = F.step_z(v, z, 5e-4)
            assert abs(z) <= bound * (1 + 1e-12)


def _spring_driven_mass_velocity(k_spring, t_end=35.0, dt=1e-4, v_pull=0.1):
    p = FrictionParams(sigma0_n_per_m=1e4, sigma1_ns_per_m=100.0, sigma2_ns_per_m=0.4, coulomb_n=1.0, static_n=1.5, stribeck_velocity_m_per_s=0.001)
    f = LuGre(p)
    m = 1.0
    x = v = z = 0.0
    vs = []
    for i in range(int(t_end / dt)):
        force = k_spring * (v_pull * i * dt - x)
        zd = f.z_dot(v, z)
        acc = (force - (f.sigma0 * z + f.sigma1 * zd + f.sigma2 * v)) / m
        z += zd * dt
        v += acc * dt
        x += v * dt
        vs.append(v)
    return np.array(vs[int(5.0 / dt) :])


def _stops(vs, v_pull=0.1):
    return int(np.sum((vs[1:] < 0.02 * v_pull) & (vs[:-1] >= 0.02 * v_pull)))


def test_stick_slip_of_a_spring_driven_mass():
    # Classic LuGre check (Canudas de Wit 1995): a mass pulled at low speed through a soft
    # spring sticks and slips (velocity returns to ~0 repeatedly) because Fs > Fc; each
    # stick lasts about (Fs - (2 Fc - Fs)) / (k v_pull) = 5 s here.
    vs = _spring_driven_mass_velocity(k_spring=2.0)
    assert _stops(vs) >= 4
    assert vs.max() > 2.0 * 0.1
    # A stiff spring keeps steady sliding stable: no stops at all.
    stiff = _spring_driven_mass_velocity(k_spring=10.0, t_end=15.0)
    assert _stops(stiff) == 0 and stiff.min() > 0.0


def test_vectorised_g_matches_scalar():
    v = np.linspace(-0.1, 0.1, 41)
    assert np.allclose(F.g_array(v), [F.g(x) for x in v], rtol=1e-14)
    assert np.allclose(F.steady_state_force_array(v), [F.steady_state_force(x) for x in v], rtol=1e-14)
