#!/usr/bin/env python3
"""Where a slow ramp's RMS error comes from, for one robustness-matrix cell (docs/controller.md, change 21).

Runs the cell's 0.01 mm/s ramp (10 s, 1 kHz, in process, the matrix's `build`) and prints JSON:
the RMS of the TRUE position's error against the raw setpoint (what `rms_tracking_error_m`
measures, from 1 s on) in time windows, its mean and standard deviation, the same for the
measured (quantised) position, the stop-go count, and at the end of the record the plant's
friction force against the law's friction estimate and the true velocity's spread.

    python3 tools/ramp_anatomy.py --sigma0 1e8 --fc 300 --case nominal
    python3 tools/ramp_anatomy.py --sigma0 1e7 --fc 300 --case 'encoder 0.1 um' --set RAMP_BRISTLE_GAIN=0
    python3 tools/ramp_anatomy.py --sigma0 1e8 --fc 600 --case 'encoder 0.1 um' --duration 3 --hold-after 2

`--hold-after S`: the ramp stops at S and the setpoint holds (a trajectory); the JSON then also
has the error at the end and its largest magnitude from S + 0.05 s on.

`--set NAME=VALUE` changes a module constant of ehs_hil.control.controller before the run
(the change-19 switches: RAMP_INTEGRAL_DEADZONE=True, RAMP_FEEDFORWARD_FRACTION=0.99,
RAMP_BRISTLE_GAIN=0 give the law before change 21).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

WINDOWS_S = ((1.0, 2.0), (2.0, 4.0), (4.0, 7.0), (7.0, 10.001))


def anatomy(trace: dict, t_from_s: float = 1.0) -> dict:
    t = trace["time_s"]
    x0 = trace["position_m"][0]
    r = trace["setpoint_m"] - trace["setpoint_m"][0]
    e = trace["position_m"] - x0 - r
    em = trace["measured_position_m"] - x0 - r
    sel = t >= t_from_s
    out = {f"rms_{a:g}_{b:g}_s_m": float(np.sqrt(np.mean(e[(t >= a) & (t < b)] ** 2)))
           for a, b in WINDOWS_S if np.any((t >= a) & (t < b))}
    end = t >= t[-1] - 1.0
    v = trace["velocity_m_per_s"][sel]
    out.update(
        rms_m=float(np.sqrt(np.mean(e[sel] ** 2))),
        mean_m=float(np.mean(e[sel])),
        std_m=float(np.std(e[sel])),
        rms_measured_m=float(np.sqrt(np.mean(em[sel] ** 2))),
        velocity_mean_m_per_s=float(np.mean(v)),
        velocity_std_m_per_s=float(np.std(v)),
        friction_last_s_n=float(np.mean(trace["friction_force_n"][end])),
        friction_estimate_last_s_n=float(np.mean(trace["friction_estimate_n"][end])),
    )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sigma0", type=float, required=True, help="friction row's sigma0 (N/m)")
    ap.add_argument("--fc", type=float, default=300.0, help="Coulomb force (N); Fs = 1.5 Fc (the matrix's rows)")
    ap.add_argument("--case", default="nominal", help="a case name of tools/robustness.py")
    ap.add_argument("--controller", default="compensated")
    ap.add_argument("--duration", type=float, default=10.0, help="ramp length (s)")
    ap.add_argument("--hold-after", type=float, default=0.0, metavar="S",
                    help="stop the ramp at S seconds and hold the setpoint (0: ramp to the end)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a module constant of ehs_hil.control.controller (repeatable)")
    a = ap.parse_args(argv)
    import ehs_hil.control.controller as C
    import robustness as R
    from ehs_hil import scenarios
    from ehs_hil.simulation import simulate

    for kv in a.set:
        name, _, value = kv.partition("=")
        if not hasattr(C, name) or not name.isupper():
            print(f"ramp_anatomy: no constant {name!r} in ehs_hil.control.controller", file=sys.stderr)
            return 2
        setattr(C, name, value == "True" if value in ("True", "False") else float(value))
    cases = {c["name"]: c for c in R.cases()}
    if a.case not in cases:
        print(f"ramp_anatomy: unknown case {a.case!r} (tools/robustness.py cases)", file=sys.stderr)
        return 2
    ctl, plant, notes = R.build(R.friction_row(a.sigma0, a.fc, 1.5 * a.fc), cases[a.case])
    if "modelled_delay_s" in notes:  # as the matrix: a modelled delay of a period or more is clamped below it
        ctl = ctl.replace(controller__command_delay_s=min(notes["modelled_delay_s"], 0.999 * R.PERIOD_S))
    if a.hold_after > 0.0:
        if not 0.0 < a.hold_after < a.duration:
            print("ramp_anatomy: --hold-after must be inside the run", file=sys.stderr)
            return 2
        x_end = 1e-5 * a.hold_after
        sc = scenarios.Scenario("trajectory", a.duration, times_s=(0.0, a.hold_after, a.duration),
                                positions_m=(0.0, x_end, x_end), source="ramp_anatomy")
    else:
        sc = scenarios.ramp(1e-5, a.duration)
    res = simulate(sc, a.controller, ctl, plant_params=plant, period_s=R.PERIOD_S)
    extra = {}
    if a.hold_after > 0.0:
        tr = res.trace
        e = tr["position_m"] - tr["setpoint_m"]
        after = tr["time_s"] >= a.hold_after + 0.05
        extra = {"end_error_m": float(e[-1]), "max_abs_error_after_stop_m": float(np.max(np.abs(e[after])))}
    doc = {"sigma0_n_per_m": a.sigma0, "coulomb_n": a.fc, "case": a.case, "controller": a.controller, "set": a.set,
           "stick_slip_events": res.metrics.get("stick_slip_events"), "quality": res.quality["summary"],
           **anatomy(res.trace), **extra}
    print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
