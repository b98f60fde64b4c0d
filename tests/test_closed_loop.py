"""What the core must show (issue: core), on the full nonlinear plant in process.

Step metrics are taken on the true piston position against the raw 1 mm step at t = 0.
"""

import math

import numpy as np
import pytest

from ehs_hil import scenarios
from ehs_hil.physics.params import SensorParams, SystemParams
from ehs_hil.simulation import simulate

IDEAL = SystemParams()
REALISTIC = SystemParams(sensors=SensorParams.realistic())


_RUNS: dict = {}


def runs_cache(sensors, kind, scenario):
    return _RUNS[sensors, kind, scenario]


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name, p in (("ideal", IDEAL), ("realistic", REALISTIC)):
        for kind in ("compensated", "uncompensated", "static_ff", "pid"):
            out[name, kind, "step"] = simulate(scenarios.step(), kind, p).metrics
            out[name, kind, "ramp"] = simulate(scenarios.ramp(), kind, p).metrics
    _RUNS.update(out)
    return out


@pytest.mark.parametrize("sensors", ["ideal", "realistic"])
def test_compensated_step_beats_the_paper(runs, sensors):
    m = runs[sensors, "compensated", "step"]
    assert m["settling_time_s"] <= 0.04  # paper: about 0.04 s
    assert m["overshoot_pct"] <= 8.0  # paper: about 8 %
    # and well past it: what docs/controller.md reports
    assert m["settling_time_s"] <= 0.032 and m["overshoot_pct"] <= 2.0
    assert abs(m["steady_state_error_m"]) < 0.005 * scenarios.STEP_AMPLITUDE_M


@pytest.mark.parametrize("sensors", ["ideal", "realistic"])
def test_baselines_with_integral_action_settle_but_later_than_the_compensator(runs, sensors):
    comp, unc, sff = (runs_cache(sensors, k, "step") for k in ("compensated", "uncompensated", "static_ff"))
    for m in (comp, unc, sff):
        # the honest baselines have integral action: no steady-state error left
        assert abs(m["steady_state_error_m"]) < 0.005 * scenarios.STEP_AMPLITUDE_M
    assert comp["settling_time_s"] < unc["settling_time_s"] and comp["settling_time_s"] < sff["settling_time_s"]


@pytest.mark.parametrize("sensors", ["ideal", "realistic"])
def test_low_speed_ramp(runs, sensors):
    # On the paper's soft bristles (presliding range 3.75 mm) nothing breaks away in the
    # ramp: a baseline with integral action removes the presliding spring's error too, and
    # every cascade law sits at the prefilter's lag (about 0.11 um). The compensator must
    # not be worse than the best baseline there, and must not stick-slip.
    comp = runs[sensors, "compensated", "ramp"]
    best = min(runs[sensors, k, "ramp"]["rms_tracking_error_m"] for k in ("uncompensated", "static_ff", "pid"))
    assert comp["rms_tracking_error_m"] <= 1.05 * best
    assert comp["stick_slip_events"] == 0


@pytest.mark.parametrize("sensors", ["ideal", "realistic"])
def test_pid_baseline_is_an_honest_one(runs, sensors):
    # design_pid (pole placement + the cascade's robustness search) must give a PID that
    # settles the paper's step like a tuned industrial axis controller does: the old
    # resonance rule (Kp = 2.4 V/m) never settled in 0.5 s.
    pid = runs[sensors, "pid", "step"]
    assert pid["settling_time_s"] <= 0.05
    assert pid["overshoot_pct"] <= 5.0
    assert abs(pid["steady_state_error_m"]) < 0.005 * scenarios.STEP_AMPLITUDE_M


def test_runs_are_deterministic_even_with_noise():
    a = simulate(scenarios.step(duration_s=0.1), "compensated", REALISTIC)
    b = simulate(scenarios.step(duration_s=0.1), "compensated", REALISTIC)
    for name in a.trace:
        assert np.array_equal(a.trace[name], b.trace[name], equal_nan=True), name


def test_halving_the_internal_step_changes_step_metrics_by_under_one_percent():
    from ehs_hil.physics.plant import DEFAULT_INTERNAL_DT_S

    a = simulate(scenarios.step(), "compensated", IDEAL, internal_dt_s=DEFAULT_INTERNAL_DT_S).metrics
    b = simulate(scenarios.step(), "compensated", IDEAL, internal_dt_s=DEFAULT_INTERNAL_DT_S / 2).metrics
    for key in ("rise_time_s", "overshoot_pct", "settling_time_s", "rms_tracking_error_m", "peak_command_v"):
        assert b[key] == pytest.approx(a[key], rel=0.01), key


def test_two_kilohertz_loop_meets_the_same_bounds():
    m = simulate(scenarios.step(), "compensated", REALISTIC, period_s=5e-4).metrics
    assert m["settling_time_s"] <= 0.04 and m["overshoot_pct"] <= 8.0


@pytest.mark.parametrize(
    "change",
    [
        dict(friction__coulomb_n=390.0, friction__static_n=585.0),  # friction 30 % higher than modelled
        dict(friction__coulomb_n=210.0, friction__static_n=315.0),  # 30 % lower
        dict(cylinder__mass_kg=62.4),  # 20 % heavier
        dict(cylinder__bulk_modulus_pa=4.9e8),  # softer oil (air)
    ],
)
def test_compensated_step_is_robust_to_plant_mismatch(change):
    m = simulate(scenarios.step(), "compensated", REALISTIC, plant_params=REALISTIC.replace(**change)).metrics
    assert m["settling_time_s"] <= 0.04 and m["overshoot_pct"] <= 8.0


# --- plants far from the default (stiff seals, valve lag, coarse encoder) -----------------

def _stiff(sigma0, fc, fs, **more):
    """A friction row of the robustness matrix: sigma1 scaled to keep the bristle damping ratio."""
    return IDEAL.replace(friction__sigma0_n_per_m=sigma0, friction__sigma1_ns_per_m=759.3 * math.sqrt(sigma0 / 1.2e5),
                         friction__coulomb_n=fc, friction__static_n=fs, **more)


def _tail(res, seconds=0.2):
    n = int(round(seconds / res.period_s))
    x, u = res.trace["position_m"][-n:], res.trace["command_v"][-n:]
    return float(x.max() - x.min()), float(np.sqrt(np.mean(u * u)))


@pytest.mark.parametrize("sigma0, fc, fs", [(1e8, 300.0, 450.0), (1e7, 600.0, 900.0)])
def test_stiff_seals_step_settles_without_limit_cycle(sigma0, fc, fs):
    p = _stiff(sigma0, fc, fs)
    res = simulate(scenarios.step(duration_s=0.4), "compensated", p)
    m = res.metrics
    assert m["settling_time_s"] <= 0.04 and m["overshoot_pct"] <= 5.0
    pp, rms = _tail(res)
    assert pp <= 4e-9 * 1000 and rms <= 0.05  # the limit-cycle criterion (4 quanta of 1 um; 50 mV)


def test_stiff_seals_break_the_paper_law_but_not_the_robust_one():
    p = _stiff(1e7, 300.0, 450.0)
    paper = simulate(scenarios.step(duration_s=0.3), "paper", p)
    robust = simulate(scenarios.step(duration_s=0.3), "compensated", p)
    assert _tail(paper)[1] > 1.0  # the paper's law limit-cycles at volts here (issue 8)
    assert _tail(robust)[1] < 0.05


def test_modelled_spool_lag_with_twenty_percent_error_on_a_stiff_plant():
    plant = _stiff(1e8, 300.0, 450.0, valve__spool_time_constant_s=2.5e-3)
    ctl = plant.replace(valve__spool_time_constant_s=3e-3)
    m = simulate(scenarios.step(duration_s=0.4), "compensated", ctl, plant_params=plant).metrics
    assert m["settling_time_s"] <= 0.04 and m["overshoot_pct"] <= 5.0
