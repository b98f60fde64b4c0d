"""Batch mode (numpy, N members at once) pinned to the scalar reference.

ehs_hil.control.batch and ehs_hil.physics.batch_plant restate the scalar core over arrays; these tests hold
them to `ehs_hil.simulation.simulate` / `ehs_hil.physics.plant.CylinderPlant` member by member.

Tolerances. The batch code keeps the scalar evaluation order, so the only differences come
from numpy's SIMD `exp` against `math.exp` (one ulp in about 6 % of arguments); measured
differences are about 1e-14 relative (1e-10 with quantised sensors, where an ulp moves a
rounding). The bounds below, |batch - scalar| <= 1e-9 * max|scalar| + atol, leave four
orders of margin. Members of one batch are independent element-wise computations, so a
member alone and the same member inside a larger batch agree bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ehs_hil import scenarios
from ehs_hil.control.batch import make_batch_controller
from ehs_hil.simulation import simulate_batch
from ehs_hil.physics.hydraulics import regularised_sqrt_array
from ehs_hil.control.controller import Measurement, make_controller
from ehs_hil.physics.hydraulics import regularised_sqrt
from ehs_hil.physics.params import SystemParams
from ehs_hil.simulation import TRACE_FIELDS, simulate
from ehs_hil.physics.batch_plant import BatchPlant
from ehs_hil.physics.plant import DEFAULT_INTERNAL_DT_S, CylinderPlant

P = SystemParams()
N0 = math.ceil(1e-3 / DEFAULT_INTERNAL_DT_S - 1e-9)  # base sub-step count per 1 ms period
FINE_DT = 2.5e-4
SETS = {
    "paper": P,
    "friction+30%": P.replace(friction__coulomb_n=1.3 * 300.0, friction__static_n=1.3 * 450.0),
    "friction-30%": P.replace(friction__coulomb_n=0.7 * 300.0, friction__static_n=0.7 * 450.0),
    "mass+20%": P.replace(cylinder__mass_kg=1.2 * 52.0),
    "leakage": P.replace(cylinder__internal_leakage_m3_per_s_pa=2e-13),
    "spool0.3ms": P.replace(valve__spool_time_constant_s=3e-4),
    "quantised": P.replace(sensors__position_quantum_m=1e-9, sensors__pressure_quantum_pa=125.0),
}
NAMES = list(SETS)
PLIST = [SETS[k] for k in NAMES]
KINDS = ("compensated", "uncompensated", "static_ff", "pid", "paper")
SCENARIOS = {"step": scenarios.step(duration_s=0.3), "ramp": scenarios.ramp(duration_s=0.4)}
COMPARED = ("position_m", "p1_pa", "p2_pa", "command_v")
ATOL = {"position_m": 1e-12, "measured_position_m": 1e-12, "command_v": 1e-12, "p1_pa": 1e-6, "p2_pa": 1e-6}
RTOL = 1e-9


def assert_trace_close(scalar: np.ndarray, batch: np.ndarray, field: str, label: str) -> None:
    scale = float(np.max(np.abs(scalar))) if scalar.size else 0.0
    tol = RTOL * scale + ATOL.get(field, 0.0)
    err = float(np.max(np.abs(batch - scalar)))
    assert err <= tol, f"{label} {field}: max |batch - scalar| = {err:.3g} > {tol:.3g}"


@pytest.fixture(scope="module")
def runs():
    """Scalar and batch runs (all members together), computed once.

    substeps="member": each member follows its own scalar sub-step rule, so the comparison
    holds even when one member's command crosses the rule's threshold and another's does
    not (the default "max" mode is checked against it separately).
    """
    out = {}
    for sc_name, sc in SCENARIOS.items():
        for kind in KINDS:
            batch = simulate_batch(sc, kind, PLIST, substeps="member")
            scalar = [simulate(sc, kind, p) for p in PLIST]
            out[sc_name, kind] = (batch, scalar)
    return out


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("sc_name", list(SCENARIOS))
def test_batch_traces_equal_scalar_simulate(runs, sc_name, kind):
    batch, scalar = runs[sc_name, kind]
    assert batch["trace"]["position_m"].shape == (len(PLIST), batch["steps"])
    for i, name in enumerate(NAMES):
        ref = scalar[i].trace
        assert ref["time_s"].shape[0] == batch["steps"]
        for field in TRACE_FIELDS:
            if field == "time_s":
                assert np.array_equal(batch["trace"]["time_s"][i], ref["time_s"])
                continue
            assert_trace_close(ref[field], batch["trace"][field][i], field, f"{sc_name}/{kind}/{name}")


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("sc_name", list(SCENARIOS))
def test_batch_metrics_equal_scalar_metrics(runs, sc_name, kind):
    batch, scalar = runs[sc_name, kind]
    for i, name in enumerate(NAMES):
        ref = scalar[i].metrics
        got = batch["metrics"][i]
        assert set(got) == set(ref), name
        for key, value in ref.items():
            if isinstance(value, float) and math.isnan(value):
                assert math.isnan(got[key]), (name, key)
            else:
                assert got[key] == pytest.approx(value, rel=1e-6, abs=1e-15), (name, key)
            assert batch["metrics_table"][key][i] == pytest.approx(got[key], nan_ok=True)


@pytest.mark.parametrize("kind", KINDS)
def test_one_member_alone_equals_same_member_in_a_batch(runs, kind):
    batch, _ = runs["step", kind]
    for i in (3, 5):  # mass +20 %, spool lag
        alone = simulate_batch(SCENARIOS["step"], kind, [PLIST[i]], trace_fields=COMPARED)
        for field in COMPARED:
            assert np.array_equal(alone["trace"][field][0], batch["trace"][field][i]), (NAMES[i], field)


@pytest.mark.parametrize("kind", ("compensated", "pid"))
def test_default_max_substeps_equals_member_mode_when_the_rule_agrees(runs, kind):
    batch, _ = runs["ramp", kind]
    default = simulate_batch(SCENARIOS["ramp"], kind, PLIST, trace_fields=COMPARED)
    assert default["max_substeps"] == N0  # small commands: every member's rule gives the base count
    for field in COMPARED:
        assert np.array_equal(default["trace"][field], batch["trace"][field]), field


def test_controller_and_plant_params_can_differ():
    # Controller tuned on the paper set, plants with +30 % friction / +20 % mass.
    plants = [SETS["friction+30%"], SETS["mass+20%"]]
    sc = SCENARIOS["step"]
    # At the finer step the 1-ulp differences between numpy's and libm's exp stay below the
    # tolerance; at the default step this chaotic-ish compensated run amplifies them to
    # ~7e-12 m (0.007 nm). The equivalence under test does not depend on the step size.
    # "paper": the controller with a numpy restatement (the others run as a loop of the
    # scalar controllers, exact by construction; their open-loop pin is below).
    batch = simulate_batch(sc, "paper", [P, P], plant_params_list=plants, internal_dt_s=FINE_DT)
    for i, pp in enumerate(plants):
        ref = simulate(sc, "paper", P, plant_params=pp, internal_dt_s=FINE_DT)
        for field in COMPARED:
            assert_trace_close(ref.trace[field], batch["trace"][field][i], field, f"mismatch/{i}")


def test_command_delay_matches_scalar():
    sc = SCENARIOS["step"]
    batch = simulate_batch(sc, "paper", [P, SETS["mass+20%"]], command_delay_s=3e-4, trace_fields=COMPARED, internal_dt_s=FINE_DT)
    for i, p in enumerate([P, SETS["mass+20%"]]):
        ref = simulate(sc, "paper", p, command_delay_s=3e-4, internal_dt_s=FINE_DT)
        for field in COMPARED:
            assert_trace_close(ref.trace[field], batch["trace"][field][i], field, f"delay/{i}")


# --- sub-step rule ---------------------------------------------------------------------

def _open_loop_commands(n: int) -> np.ndarray:
    """Commands that visit both valve branches, saturation and (at +9 V) an end stop."""
    k = np.arange(n)
    u = 0.05 * np.sin(2 * np.pi * k / 40.0)
    u[60:70] = 9.0  # |u| > 4.5 V: the scalar rule adds sub-steps
    u[70:80] = -25.0  # beyond saturation
    u[80:110] = 10.0  # drives the piston into the +x end stop
    return u


def test_batch_plant_equals_scalar_plant_open_loop_member_substeps():
    # Members get different commands (some saturate, some not), so their scalar sub-step
    # counts differ: 'member' mode must still give each one its scalar trajectory.
    plist = PLIST + [P.replace(cylinder__external_load_n=500.0)]
    n_steps = 130
    u = _open_loop_commands(n_steps)
    cmds = np.stack([np.roll(u, 7 * i) * (1.0 if i % 2 else 0.3) for i in range(len(plist))])
    bp = BatchPlant(plist, substeps="member")
    plants = [CylinderPlant(p) for p in plist]
    counts_seen = set()
    hit_stop = False
    for k in range(n_steps):
        counts_seen.update(bp.substep_counts(np.clip(cmds[:, k], -10, 10), 1e-3).tolist())
        bp.step(cmds[:, k], 1e-3)
        for i, pl in enumerate(plants):
            pl.step(float(cmds[i, k]), 1e-3)
        st = bp.state
        for i, pl in enumerate(plants):
            ref = pl.state
            for got, want, atol in (
                (st.position_m[i], ref.position_m, 1e-12),
                (st.velocity_m_per_s[i], ref.velocity_m_per_s, 1e-9),
                (st.p1_pa[i], ref.p1_pa, 1e-3),
                (st.p2_pa[i], ref.p2_pa, 1e-3),
                (st.z_m[i], ref.z_m, 1e-12),
                (st.spool_v[i], ref.spool_v, 1e-9),
            ):
                assert abs(got - want) <= atol + 1e-9 * abs(want), (k, NAMES[i] if i < len(NAMES) else "load", got, want)
            hit_stop |= ref.position_m == plist[i].cylinder.stroke_half_m
        hyd = bp.hydraulic_force_n()
        fr = bp.friction_force_n()
        for i, pl in enumerate(plants):
            assert hyd[i] == pytest.approx(pl.hydraulic_force_n(), rel=1e-9, abs=1e-6)
            assert fr[i] == pytest.approx(pl.friction_force_n(), rel=1e-9, abs=1e-6)
    assert max(counts_seen) > N0 and N0 in counts_seen  # the rule really differed between members
    assert hit_stop


def test_max_substeps_integrates_every_member_at_least_as_finely():
    # One member driven hard forces extra sub-steps on all: the quiet member then differs
    # from its scalar trajectory only by RK4 integration error (finer, not coarser).
    quiet, hard = P, P
    bp = BatchPlant([quiet, hard], substeps="max")
    counts = bp.substep_counts(np.array([0.02, 9.0]), 1e-3)
    n_hard = int(counts[1])
    assert counts[0] == N0 and n_hard > N0
    scalar_quiet = CylinderPlant(quiet)
    fine_quiet = CylinderPlant(quiet, internal_dt_s=1e-3 / n_hard)
    for k in range(40):
        u = np.array([0.02 * math.sin(k / 5.0), 9.0])
        bp.step(u, 1e-3)
        scalar_quiet.step(float(u[0]), 1e-3)
        fine_quiet.step(float(u[0]), 1e-3)
        assert bp.last_substeps == n_hard
    got = bp.state
    # Exactly the scalar plant run with the finer internal step (n_hard sub-steps a call) ...
    assert got.position_m[0] == pytest.approx(fine_quiet.state.position_m, rel=1e-12, abs=1e-15)
    assert got.p1_pa[0] == pytest.approx(fine_quiet.state.p1_pa, rel=1e-12)
    # ... and within integration error of the default-step scalar plant.
    assert got.position_m[0] == pytest.approx(scalar_quiet.state.position_m, rel=1e-5, abs=1e-10)
    assert got.p1_pa[0] == pytest.approx(scalar_quiet.state.p1_pa, rel=1e-5)


# --- sensors and pieces ----------------------------------------------------------------

def test_quantised_sensors_without_noise_match_scalar_sample():
    p = SETS["quantised"]
    bp = BatchPlant([p, P])
    pl, pl_ideal = CylinderPlant(p), CylinderPlant(P)
    for k in range(50):
        u = 0.03 * math.sin(k / 7.0)
        bp.step(np.array([u, u]), 1e-3)
        pl.step(u, 1e-3)
        pl_ideal.step(u, 1e-3)
        s = bp.sample()
        for i, ref in enumerate((pl.sample(), pl_ideal.sample())):
            assert s.position_m[i] == pytest.approx(ref.position_m, rel=1e-9, abs=1e-15)
            assert s.p1_pa[i] == pytest.approx(ref.p1_pa, rel=1e-12)
            assert s.p2_pa[i] == pytest.approx(ref.p2_pa, rel=1e-12)
            assert s.ps_pa[i] == ref.ps_pa
    q = p.sensors.position_quantum_m
    assert np.allclose(s.position_m[0] / q, np.round(s.position_m[0] / q), atol=1e-6)


def test_noise_is_seeded_per_batch_and_has_the_configured_spread():
    noisy = P.replace(sensors__position_noise_std_m=2e-9, sensors__pressure_noise_std_pa=5e3)
    plist = [noisy] * 64 + [P]
    a, b, c = BatchPlant(plist), BatchPlant(plist), BatchPlant(plist, noise_seed=123)
    xa = np.array([a.sample().position_m for _ in range(40)])
    xb = np.array([b.sample().position_m for _ in range(40)])
    xc = np.array([c.sample().position_m for _ in range(40)])
    assert np.array_equal(xa, xb)  # reproducible
    assert not np.array_equal(xa, xc)  # another seed, another stream
    assert np.all(xa[:, -1] == 0.0)  # the noise-free member stays exact
    assert np.std(xa[:, :-1]) == pytest.approx(2e-9, rel=0.1)
    p1 = np.array([a.sample().p1_pa for _ in range(40)])[:, :-1]
    assert np.std(p1 - p1.mean()) == pytest.approx(5e3, rel=0.1)
    a.reset()
    assert np.array_equal(np.array([a.sample().position_m for _ in range(40)]), xa)  # reset restarts it


def test_regularised_sqrt_array_is_the_scalar_law():
    lam, inv = 1e4, 1.0 / math.sqrt(1e4)
    dp = np.concatenate([np.linspace(-3e4, 3e4, 2001), [lam, -lam, 0.0, -0.0, 2e7, -2e7, 1e-300]])
    got = regularised_sqrt_array(dp, lam, inv)
    want = np.array([regularised_sqrt(float(d), lam, inv) for d in dp])
    assert np.array_equal(got, want)
    big = np.array([2e4, 1e7, lam])
    assert np.array_equal(regularised_sqrt_array(big, lam, inv, lam), [regularised_sqrt(float(d), lam, inv) for d in big])


ORDER3 = P.replace(controller__prefilter_order=3)
CONTROLLER_LISTS = {
    # Spool lag and command delay switch on the controller's valve-timing correction; an
    # order-3 prefilter next to order-4 ones exercises the padded (mixed-order) prefilter.
    "mixed": [P, SETS["mass+20%"], SETS["friction-30%"], SETS["spool0.3ms"], P.replace(controller__command_delay_s=3e-4), ORDER3],
    "order3": [ORDER3, ORDER3.replace(controller__prefilter_rad_per_s=200.0)],
}


@pytest.mark.parametrize("which", list(CONTROLLER_LISTS))
@pytest.mark.parametrize("kind", KINDS)
def test_batch_controller_update_equals_scalar_update(kind, which):
    # Open loop: the same measurement sequence into both, including large errors that
    # saturate and velocities high enough for the observers' exponential branch.
    rng = np.random.default_rng(7)
    plist = CONTROLLER_LISTS[which]
    bc = make_batch_controller(kind, plist, 1e-3)
    scal = [make_controller(kind, p, 1e-3) for p in plist]
    p1, p2 = P.cylinder.rest_pressures_pa()
    x = np.zeros(len(plist))
    for k in range(300):
        x = x + rng.normal(0.0, 2e-5, x.shape) + (1e-4 if k > 150 else 0.0)
        q1 = p1 + rng.normal(0.0, 3e5, x.shape)
        q2 = p2 + rng.normal(0.0, 3e5, x.shape)
        sp = np.full(x.shape, 1e-3 if k > 10 else 0.0)
        ob = bc.update(x, q1, q2, sp, np.full(x.shape, P.cylinder.supply_pressure_pa))
        for i, c in enumerate(scal):
            o = c.update(Measurement(float(x[i]), float(q1[i]), float(q2[i]), P.cylinder.supply_pressure_pa), float(sp[i]))
            for field in ("command_v", "reference_m", "velocity_estimate_m_per_s", "force_demand_n", "friction_estimate_n",
                          "z0_hat_m", "z1_hat_m", "sigma0_hat", "sigma1_hat", "beta_hat"):
                want, got = getattr(o, field), float(getattr(ob, field)[i])
                assert got == pytest.approx(want, rel=1e-9, abs=1e-12), (k, i, field)
            assert bool(ob.saturated[i]) == o.saturated
            assert float(bc.jd[i]) == pytest.approx(c.prefilter.jd, rel=1e-9, abs=1e-9)


def test_bad_arguments():
    with pytest.raises(ValueError):
        BatchPlant([])
    with pytest.raises(ValueError):
        BatchPlant([P], substeps="fast")
    with pytest.raises(ValueError):
        make_batch_controller("bang-bang", [P], 1e-3)
    with pytest.raises(ValueError):
        simulate_batch(SCENARIOS["step"], "pid", [P], plant_params_list=[P, P])
    with pytest.raises(ValueError):
        simulate_batch(SCENARIOS["step"], "pid", [P], trace_fields=("nope",))


def test_batch_plant_follows_the_stiff_friction_substep_rule_member_by_member():
    # sigma0 = 1e8 next to the paper's seal: the friction modes give the stiff member many
    # more sub-steps than the soft one; 'member' mode must still give each member its
    # scalar trajectory, and the counts must be the scalar rule's.
    s1 = 759.3 / (2.0 * math.sqrt(1.2e5 * 52.0)) * 2.0 * math.sqrt(1e8 * 52.0)
    stiff = P.replace(friction__sigma0_n_per_m=1e8, friction__sigma1_ns_per_m=s1)
    plist = [P, stiff, stiff.replace(valve__spool_time_constant_s=2e-3)]
    bp = BatchPlant(plist, substeps="member")
    plants = [CylinderPlant(p) for p in plist]
    seen = set()
    for k in range(40):
        u = 0.5 if (k // 10) % 2 == 0 else -0.5
        cmds = np.array([u * 0.3, u, u])
        for i, pl in enumerate(plants):
            pl.step(float(cmds[i]), 1e-3)
        bp.step(cmds, 1e-3)
        seen.update((i, pl.last_substeps) for i, pl in enumerate(plants))
        st = bp.state
        for i, pl in enumerate(plants):
            ref = pl.state
            assert st.position_m[i] == pytest.approx(ref.position_m, rel=1e-9, abs=1e-12), (k, i)
            assert st.z_m[i] == pytest.approx(ref.z_m, rel=1e-9, abs=1e-15), (k, i)
            assert st.p1_pa[i] == pytest.approx(ref.p1_pa, rel=1e-9, abs=1e-3), (k, i)
        assert bp.last_substeps == max(pl.last_substeps for pl in plants)
    assert max(n for i, n in seen if i == 1) > 10 * max(n for i, n in seen if i == 0)


def test_batch_plant_raises_on_a_non_finite_member():
    from ehs_hil.physics.batch_plant import BatchPlantState
    from ehs_hil.physics.plant import PlantDiverged

    bp = BatchPlant([P, P])
    st = bp.state
    v = st.velocity_m_per_s.copy()
    v[1] = np.nan
    bp.set_state(BatchPlantState(st.position_m, v, st.p1_pa, st.p2_pa, st.z_m, st.spool_v))
    with pytest.raises(PlantDiverged, match="member\\(s\\) 1"):
        bp.step(np.zeros(2), 1e-3)
