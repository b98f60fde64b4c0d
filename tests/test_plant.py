"""Properties of the nonlinear cylinder plant (docs/equations.md section 1)."""

import math

import pytest

from ehs_hil.physics.params import SystemParams
from ehs_hil.physics.hydraulics import regularised_sqrt
from ehs_hil.physics.plant import CylinderPlant

P = SystemParams()


def test_rest_pressures_balance_the_piston():
    p1, p2 = P.cylinder.rest_pressures_pa()
    assert P.cylinder.area_cap_m2 * p1 == pytest.approx(P.cylinder.area_rod_m2 * p2, rel=1e-12)
    n = P.cylinder.area_ratio
    assert p2 == pytest.approx(n**2 * (P.cylinder.supply_pressure_pa - p1), rel=1e-12)


def test_plant_at_rest_with_null_command_stays_at_rest():
    plant = CylinderPlant(P)
    before = plant.state
    for _ in range(2000):  # 2 s
        plant.step(0.0, 1e-3)
    after = plant.state
    assert after.position_m == 0.0 and after.velocity_m_per_s == 0.0
    assert after.p1_pa == before.p1_pa and after.p2_pa == before.p2_pa and after.z_m == 0.0


def test_regularised_sqrt_is_continuous_odd_and_c1_at_the_laminar_edge():
    lam = 1e4
    inv = 1 / math.sqrt(lam)
    eps = 1e-6
    for edge in (lam, -lam):
        inside, outside = regularised_sqrt(edge * (1 - eps), lam, inv), regularised_sqrt(edge * (1 + eps), lam, inv)
        assert inside == pytest.approx(outside, rel=1e-5)
        slope_in = (regularised_sqrt(edge * (1 - eps), lam, inv) - regularised_sqrt(edge * (1 - 2 * eps), lam, inv)) / (edge * eps)
        slope_out = (regularised_sqrt(edge * (1 + 2 * eps), lam, inv) - regularised_sqrt(edge * (1 + eps), lam, inv)) / (edge * eps)
        assert slope_in == pytest.approx(slope_out, rel=1e-3)
    for dp in (-5e6, -3e3, 0.0, 7e2, 2e7):
        assert regularised_sqrt(-dp, lam, inv) == -regularised_sqrt(dp, lam, inv)
        assert not math.isnan(regularised_sqrt(dp, lam, inv))


def test_closed_chambers_conserve_oil_mass():
    # With the valve closed and no leakage, each chamber is a fixed oil mass: for a
    # constant bulk modulus p + beta*ln(V) is invariant while an external load moves
    # the piston (dp1 = -beta*dV1/V1, dp2 = -beta*dV2/V2).
    plant = CylinderPlant(P.replace(cylinder__external_load_n=2000.0))
    cyl = P.cylinder
    beta = cyl.bulk_modulus_pa

    def invariants():
        s = plant.state
        v1 = cyl.chamber1_dead_volume_m3 + cyl.area_cap_m2 * s.position_m
        v2 = cyl.chamber2_dead_volume_m3 - cyl.area_rod_m2 * s.position_m
        return s.p1_pa + beta * math.log(v1), s.p2_pa + beta * math.log(v2)

    i1, i2 = invariants()
    for _ in range(500):
        plant.step(0.0, 1e-3)
    assert abs(plant.state.position_m) > 1e-5  # the load did move it
    j1, j2 = invariants()
    assert j1 == pytest.approx(i1, abs=1.0)  # Pa, against ~1.4e10 magnitude
    assert j2 == pytest.approx(i2, abs=1.0)


def test_mean_velocity_matches_valve_flow():
    # Constant command: on average over the lightly damped hydraulic oscillation the
    # piston moves at v = Q1/Ap = Q2/Ah, with Q from the orifice law at the chamber pressures.
    plant = CylinderPlant(P)
    u = 0.05
    cv = P.valve.orifice_coefficient(P.cylinder)
    for _ in range(200):
        plant.step(u, 1e-3)
    x0 = plant.state.position_m
    q1_over_ap, q2_over_ah = [], []
    for _ in range(400):
        plant.step(u, 1e-3)
        s = plant.state
        q1_over_ap.append(cv * u * math.sqrt(P.cylinder.supply_pressure_pa - s.p1_pa) / P.cylinder.area_cap_m2)
        q2_over_ah.append(cv * u * math.sqrt(s.p2_pa) / P.cylinder.area_rod_m2)
    mean_v = (plant.state.position_m - x0) / 0.4
    assert mean_v == pytest.approx(sum(q1_over_ap) / 400, rel=0.02)
    assert mean_v == pytest.approx(sum(q2_over_ah) / 400, rel=0.02)


def test_end_stops_hold_the_piston_inside_the_stroke():
    plant = CylinderPlant(P)
    for _ in range(3000):
        plant.step(10.0, 1e-3)  # saturated, drives hard into the cap-side stop
        s = plant.state
        assert abs(s.position_m) <= P.cylinder.stroke_half_m
        assert all(math.isfinite(v) for v in (s.p1_pa, s.p2_pa, s.velocity_m_per_s))
    assert s.position_m == P.cylinder.stroke_half_m
    # pressures settle to supply (cap side) and tank (rod side) without blowing up
    assert s.p1_pa == pytest.approx(P.cylinder.supply_pressure_pa, rel=1e-3)
    assert s.p2_pa == pytest.approx(P.cylinder.tank_pressure_pa, abs=2e4)
    for _ in range(3000):
        plant.step(-10.0, 1e-3)
    assert plant.state.position_m == -P.cylinder.stroke_half_m


def test_command_saturates():
    a, b = CylinderPlant(P), CylinderPlant(P)
    for _ in range(50):
        a.step(10.0, 1e-3)
        b.step(1e6, 1e-3)
    assert a.state == b.state


def _run(params, n=300, u=0.02):
    plant = CylinderPlant(params)
    out = []
    for k in range(n):
        plant.step(u * math.sin(0.05 * k), 1e-3)
        out.append(plant.sample())
    return out


def test_plant_is_deterministic_with_seeded_noise():
    noisy = P.replace(sensors__position_noise_std_m=5e-9, sensors__pressure_noise_std_pa=5e3, sensors__seed=7)
    assert _run(noisy) == _run(noisy)
    other_seed = noisy.replace(sensors__seed=8)
    assert _run(noisy) != _run(other_seed)


def test_sensor_quantisation():
    q = P.replace(sensors__position_quantum_m=1e-9, sensors__pressure_quantum_pa=125.0)
    for s in _run(q, n=50):
        assert abs(s.position_m / 1e-9 - round(s.position_m / 1e-9)) < 1e-6
        assert s.p1_pa % 125.0 == 0.0 and s.p2_pa % 125.0 == 0.0


def test_halving_the_internal_step_barely_changes_the_trajectory():
    a, b = CylinderPlant(P), CylinderPlant(P, internal_dt_s=1.25e-4)
    for k in range(400):
        u = 0.05 * math.sin(0.02 * k)
        a.step(u, 1e-3)
        b.step(u, 1e-3)
    assert a.state.position_m == pytest.approx(b.state.position_m, rel=1e-6, abs=1e-12)
    assert a.state.p1_pa == pytest.approx(b.state.p1_pa, rel=1e-6)


def test_spool_lag_delays_the_flow():
    lag = CylinderPlant(P.replace(valve__spool_time_constant_s=0.005))
    ideal = CylinderPlant(P)
    for _ in range(5):
        lag.step(0.01, 1e-3)
        ideal.step(0.01, 1e-3)
    assert 0 < lag.state.spool_v < 0.01
    assert lag.state.position_m < ideal.state.position_m


def test_shipped_realistic_sensor_file_matches_the_code():
    from pathlib import Path

    from ehs_hil.physics.params import SensorParams, load_params

    path = Path(__file__).resolve().parents[1] / "params" / "realistic-sensors.toml"
    assert load_params(path).sensors == SensorParams.realistic()


def test_nan_command_is_the_null_command():
    a, b = CylinderPlant(P), CylinderPlant(P)
    for _ in range(20):
        a.step(float("nan"), 1e-3)
        b.step(0.0, 1e-3)
    assert a.state == b.state


def test_substeps_follow_a_spool_still_open_after_the_command_dropped():
    plant = CylinderPlant(P.replace(valve__spool_time_constant_s=2e-3))
    for _ in range(200):
        plant.step(10.0, 1e-3)
    assert plant.state.spool_v > 9.0
    assert plant._substeps(0.0, 1e-3) == plant._substeps(plant.state.spool_v, 1e-3) > 2


# --- stiff friction: the sub-step rule and non-finite states ------------------------------

ZETA = P.friction.sigma1_ns_per_m / (2.0 * math.sqrt(P.friction.sigma0_n_per_m * P.cylinder.mass_kg))


def _stiff(sigma0=1e8, fc=600.0, fs=900.0):
    """A seal with sigma0 (N/m) and the paper's bristle damping ratio."""
    s1 = ZETA * 2.0 * math.sqrt(sigma0 * P.cylinder.mass_kg)
    return P.replace(friction__sigma0_n_per_m=sigma0, friction__sigma1_ns_per_m=s1,
                     friction__coulomb_n=fc, friction__static_n=fs)


def test_substeps_follow_the_bristle_mode_and_the_lugre_relaxation():
    from ehs_hil.physics.plant import _RK4_ACCURATE_LAMBDA_DT, PlantState

    stiff = _stiff()
    plant = CylinderPlant(stiff)
    m = P.cylinder.mass_kg
    # At rest: the bristle oscillation sqrt(sigma0/m) = 1387 rad/s decides.
    assert plant._substeps(0.0, 1e-3) == math.ceil(math.sqrt(1e8 / m) * 1e-3 / _RK4_ACCURATE_LAMBDA_DT)
    # Sliding at 0.1 m/s: the relaxation rate |v| sigma0/Fc = 1.7e4 /s decides.
    s = plant.state
    plant.set_state(PlantState(s.position_m, 0.1, s.p1_pa, s.p2_pa, 600.0 / 1e8, 0.0))
    assert plant._substeps(0.0, 1e-3) == math.ceil(0.1 * 1e8 / 600.0 * 1e-3 / _RK4_ACCURATE_LAMBDA_DT)
    # ... and the speed the call can reach counts: an acceleration of 100 m/s^2 adds 0.1 m/s.
    assert plant._substeps(0.0, 1e-3, dv=100.0) == math.ceil(0.2 * 1e8 / 600.0 * 1e-3 / _RK4_ACCURATE_LAMBDA_DT)
    # The paper's soft seal keeps the base count of 2 per millisecond.
    assert CylinderPlant(P)._substeps(0.0, 1e-3) == 2
    # Halving internal_dt_s halves the friction-driven sub-steps too.
    at_rest = math.sqrt(1e8 / m) * 1e-3 / _RK4_ACCURATE_LAMBDA_DT
    assert CylinderPlant(stiff, internal_dt_s=2.5e-4)._substeps(0.0, 1e-3) == math.ceil(2 * at_rest)


def _p_loop(params, internal_dt_s, scenario, kp=7.0):
    """A plain proportional position loop written here (independent of ehs_hil.control.controller),
    1 kHz, on the plant alone: stiction, stick-slip and the hydraulic resonance included."""
    from ehs_hil.metrics import scenario_metrics

    plant = CylinderPlant(params, internal_dt_s=internal_dt_s)
    n = int(round(scenario.duration_s / 1e-3)) + 1
    t, x, r, u_log = [], [], [], []
    for k in range(n):
        tk = k * 1e-3
        ref = scenario.setpoint(tk)
        u = max(-10.0, min(10.0, kp * (ref - plant.state.position_m)))
        t.append(tk), x.append(plant.state.position_m), r.append(ref), u_log.append(u)
        plant.step(u, 1e-3)
    return scenario_metrics(scenario, t, x, r, u_log)


def _assert_within_1_percent(a: dict, b: dict) -> None:
    finite = 0
    for key in a:
        if isinstance(a[key], float) and math.isnan(a[key]):
            assert math.isnan(b[key]), key  # "never settled" in both
            continue
        finite += 1
        assert abs(a[key] - b[key]) <= 0.01 * abs(b[key]) + 1e-12, (key, a[key], b[key])
    assert finite >= 3


@pytest.mark.parametrize("loop", ["own P loop", "uncompensated"])
@pytest.mark.parametrize("which", ["step 1 mm", "step 10 mm", "ramp 1 mm/s"])
def test_halving_the_step_changes_metrics_under_1_percent_at_sigma0_1e8(which, loop):
    from ehs_hil import scenarios
    from ehs_hil.simulation import simulate
    from ehs_hil.physics.plant import DEFAULT_INTERNAL_DT_S

    sc = {"step 1 mm": scenarios.step(1e-3, 0.3), "step 10 mm": scenarios.step(1e-2, 0.3),
          "ramp 1 mm/s": scenarios.ramp(1e-3, 0.5)}[which]
    stiff = _stiff()
    if loop == "own P loop":
        a = _p_loop(stiff, DEFAULT_INTERNAL_DT_S, sc)
        b = _p_loop(stiff, DEFAULT_INTERNAL_DT_S / 2, sc)
    else:  # the cascade baseline of ehs_hil, its model matched to the stiff seal
        a = simulate(sc, loop, stiff, internal_dt_s=DEFAULT_INTERNAL_DT_S).metrics
        b = simulate(sc, loop, stiff, internal_dt_s=DEFAULT_INTERNAL_DT_S / 2).metrics
    _assert_within_1_percent(a, b)


def test_stiff_seal_bang_bang_stays_finite_and_converges():
    # A +-2 V square wave at 50 Hz: the piston breaks away and re-sticks 100 times a second
    # on a sigma0 = 1e8 seal. Every state stays finite, and halving the step moves the
    # final position by under 0.1 % of the travel.
    def run(dt):
        plant = CylinderPlant(_stiff(), internal_dt_s=dt)
        lo = hi = 0.0
        for k in range(100):
            plant.step(2.0 if (k // 10) % 2 == 0 else -2.0, 1e-3)
            s = plant.state
            assert all(math.isfinite(v) for v in (s.position_m, s.velocity_m_per_s, s.p1_pa, s.p2_pa, s.z_m))
            lo, hi = min(lo, s.position_m), max(hi, s.position_m)
        return plant.state.position_m, hi - lo

    (xa, travel), (xb, _) = run(5e-4), run(2.5e-4)
    assert travel > 1e-3
    assert abs(xa - xb) < 1e-3 * travel


def test_a_non_finite_state_raises_and_leaves_the_state_as_it_was():
    from ehs_hil.physics.plant import PlantDiverged, PlantState

    plant = CylinderPlant(P)
    s = plant.state
    plant.set_state(PlantState(s.position_m, float("inf"), s.p1_pa, s.p2_pa, 0.0, 0.0))
    before = plant.state
    with pytest.raises(PlantDiverged, match="not finite"):
        plant.step(0.1, 1e-3)
    assert plant.state == before and plant.time_s == 0.0
