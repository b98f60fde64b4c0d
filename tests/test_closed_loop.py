"""What the core must show (issue: core), on the full nonlinear plant in process.

Step metrics are taken on the true piston position against the raw 1 mm step at t = 0.
"""

import math

import numpy as np
import pytest

from ehs_hil import scenarios
from ehs_hil.params import SensorParams, SystemParams
from ehs_hil.simulation import simulate

IDEAL = SystemParams()
REALISTIC = SystemParams(sensors=SensorParams.realistic())


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name, p in (("ideal", IDEAL), ("realistic", REALISTIC)):
        for kind in ("compensated", "uncompensated", "pid"):
            out[name, kind, "step"] = simulate(scenarios.step(), kind, p).metrics
            out[name, kind, "ramp"] = simulate(scenarios.ramp(), kind, p).metrics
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
def test_uncompensated_step_visibly_suffers_from_friction(runs, sensors):
    comp, unc = runs[sensors, "compensated", "step"], runs[sensors, "uncompensated", "step"]
    # friction leaves a steady-state error the same law without compensation cannot remove
    assert abs(unc["steady_state_error_m"]) > 0.01 * scenarios.STEP_AMPLITUDE_M
    assert abs(unc["steady_state_error_m"]) > 20 * abs(comp["steady_state_error_m"])
    assert math.isnan(unc["settling_time_s"]) or unc["settling_time_s"] > comp["settling_time_s"]


@pytest.mark.parametrize("sensors", ["ideal", "realistic"])
def test_low_speed_ramp(runs, sensors):
    comp, unc = runs[sensors, "compensated", "ramp"], runs[sensors, "uncompensated", "ramp"]
    assert comp["rms_tracking_error_m"] <= unc["rms_tracking_error_m"] / 5.0
    assert comp["stick_slip_events"] == 0


def test_pid_baseline_is_slower_than_the_compensator(runs):
    comp, pid = runs["realistic", "compensated", "step"], runs["realistic", "pid", "step"]
    assert math.isnan(pid["settling_time_s"]) or pid["settling_time_s"] > 3 * comp["settling_time_s"]
    assert pid["rise_time_s"] > 2 * comp["rise_time_s"]


def test_runs_are_deterministic_even_with_noise():
    a = simulate(scenarios.step(duration_s=0.1), "compensated", REALISTIC)
    b = simulate(scenarios.step(duration_s=0.1), "compensated", REALISTIC)
    for name in a.trace:
        assert np.array_equal(a.trace[name], b.trace[name], equal_nan=True), name


def test_halving_the_internal_step_changes_step_metrics_by_under_one_percent():
    from sim_target.plant import DEFAULT_INTERNAL_DT_S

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
