#!/usr/bin/env python3
"""Robustness table of the compensated step and ramp (in process), printed as JSON.

Each case changes the plant away from the controller's model (or the loop timing) and
reports settling time, overshoot, steady-state error of the 1 mm step and RMS error and
stick-slip events of the 0.01 mm/s ramp, for the compensated and uncompensated laws, with
the sensor quantisation and noise the wire carries. docs/controller.md quotes this output.

    python3 tools/robustness.py            # all cases (about a minute)
    python3 tools/robustness.py --quick    # a few cases, 4 s ramp
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ehs_hil import scenarios  # noqa: E402
from ehs_hil.metrics import json_safe  # noqa: E402
from ehs_hil.params import SensorParams, SystemParams  # noqa: E402
from ehs_hil.simulation import simulate  # noqa: E402

# name -> (plant overrides, controller overrides, simulation kwargs)
CASES = {
    "nominal": ({}, {}, {}),
    "friction +30 %": (dict(friction__coulomb_n=390.0, friction__static_n=585.0), {}, {}),
    "friction -30 %": (dict(friction__coulomb_n=210.0, friction__static_n=315.0), {}, {}),
    "sigma0 x2": (dict(friction__sigma0_n_per_m=2.4e5), {}, {}),
    "mass +20 %": (dict(cylinder__mass_kg=62.4), {}, {}),
    "bulk modulus -30 %": (dict(cylinder__bulk_modulus_pa=4.9e8), {}, {}),
    "internal leakage 1e-12": (dict(cylinder__internal_leakage_m3_per_s_pa=1e-12), {}, {}),
    "external load 500 N": (dict(cylinder__external_load_n=500.0), {}, {}),
    "spool 1 ms, modelled": (dict(valve__spool_time_constant_s=1e-3), dict(valve__spool_time_constant_s=1e-3), {}),
    "spool 2 ms, modelled": (dict(valve__spool_time_constant_s=2e-3), dict(valve__spool_time_constant_s=2e-3), {}),
    "spool 1.3 ms, modelled 1 ms": (dict(valve__spool_time_constant_s=1.3e-3), dict(valve__spool_time_constant_s=1e-3), {}),
    "spool 1 ms, not modelled": (dict(valve__spool_time_constant_s=1e-3), {}, {}),
    "delay 0.2 ms, not modelled": ({}, {}, dict(command_delay_s=2e-4)),
    "delay 0.4 ms, not modelled": ({}, {}, dict(command_delay_s=4e-4)),
    "delay 0.4 ms, modelled": ({}, dict(controller__command_delay_s=4e-4), dict(command_delay_s=4e-4)),
    "delay 0.45 ms, modelled 0.25 ms": ({}, dict(controller__command_delay_s=2.5e-4), dict(command_delay_s=4.5e-4)),
    "delay 0.4 ms, modelled 0.3 ms": ({}, dict(controller__command_delay_s=3e-4), dict(command_delay_s=4e-4)),
    "delay 0.2 ms, modelled 0.4 ms": ({}, dict(controller__command_delay_s=4e-4), dict(command_delay_s=2e-4)),
    "delay 0.3 ms, modelled 0.45 ms": ({}, dict(controller__command_delay_s=4.5e-4), dict(command_delay_s=3e-4)),
    "2 kHz loop": ({}, {}, dict(period_s=5e-4)),
    "2 kHz loop, delay 0.3 ms": ({}, {}, dict(period_s=5e-4, command_delay_s=3e-4)),
}
QUICK = ("nominal", "friction +30 %", "spool 1 ms, modelled", "delay 0.4 ms, modelled")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a few cases and a 4 s ramp")
    args = ap.parse_args()
    base = SystemParams(sensors=SensorParams.realistic())
    ramp = scenarios.ramp(duration_s=4.0) if args.quick else scenarios.ramp()
    out = {"sensors": "realistic (1 nm, 125 Pa quantisation; 2 nm, 5 kPa noise)", "ramp_duration_s": ramp.duration_s, "cases": {}}
    for name in QUICK if args.quick else CASES:
        plant_over, ctl_over, sim_kw = CASES[name]
        ctl_params = base.replace(**ctl_over) if ctl_over else base
        plant_params = base.replace(**plant_over) if plant_over else base
        row = {}
        for kind in ("compensated", "uncompensated"):
            s = simulate(scenarios.step(), kind, ctl_params, plant_params=plant_params, **sim_kw).metrics
            r = simulate(ramp, kind, ctl_params, plant_params=plant_params, **sim_kw).metrics
            row[kind] = {
                "settling_time_s": s["settling_time_s"],
                "overshoot_pct": round(s["overshoot_pct"], 3),
                "steady_state_error_m": s["steady_state_error_m"],
                "ramp_rms_tracking_error_m": r["rms_tracking_error_m"],
                "ramp_stick_slip_events": r["stick_slip_events"],
            }
        out["cases"][name] = row
        print(f"{name}: done", file=sys.stderr)
    print(json.dumps(json_safe(out), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
