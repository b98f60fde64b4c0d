#!/usr/bin/env python3
"""The two example axes of the DBC mapping link: what the mapping predicts at load and what
the loop measures; prints one JSON object (docs/dbcmap.md, "Measured").

    python3 tools/dbcmap_axes.py            # about 5 s

Each axis runs through hil_testkit/dbcmap_lab.py (link `dbcmap` and its mirrored target,
simulated time, 100 us per hop): the compensated 1 mm step in lock step and in real time,
and the 0.01 mm/s ramp for 2 s in lock step, whose tracking error (measured position -
setpoint, after 0.5 s) is set next to the load-time prediction from the position's step
q (quantisation alone: max q/2, RMS q/sqrt(12)). Lock step over udp_multicast or vcan0
gives the same figures (tests/test_dbcmap_bus.py runs the step there).
"""
from __future__ import annotations

import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ehs_hil import scenarios  # noqa: E402
from hil_testkit.dbcmap_lab import run_mapped  # noqa: E402


def _round(value, digits=4):
    return float(f"{value:.{digits}g}") if isinstance(value, float) and math.isfinite(value) else value


def axis_figures(axis: str) -> dict:
    out: dict = {}
    for mode in ("lockstep", "realtime"):
        run = run_mapped(axis, scenarios.step(), mode=mode)
        m = run.session.result()["metrics"]
        out[f"step_{mode}"] = {"outcome": run.outcome, "settling_time_s": _round(m.get("settling_time_s")),
                               "overshoot_pct": _round(m.get("overshoot_pct")),
                               "steady_state_error_m": _round(m.get("steady_state_error_m"))}
    run = run_mapped(axis, scenarios.ramp(duration_s=2.0), mode="lockstep")
    tr = run.session.trace()
    keep = tr["time_s"] >= 0.5
    err = tr["position_m"][keep] - tr["setpoint_m"][keep]
    p = run.mapping.predictions
    out["ramp_lockstep"] = {
        "outcome": run.outcome, "duration_s": 2.0,
        "predicted": {"position_step_m": p["position_step_m"],
                      "error_max_m": _round(p.get("ramp_quantisation_error_max_m", 0.0)),
                      "error_rms_m": _round(p.get("ramp_quantisation_error_rms_m", 0.0)),
                      "hunting_m": p.get("hunting_m", 0.0)},
        "measured": {"error_max_m": _round(float(np.max(np.abs(err)))),
                     "error_rms_m": _round(float(np.sqrt(np.mean(err ** 2))))},
    }
    out["warnings"] = run.mapping.warnings
    out["bus_load_pct"] = _round(run.mapping.bus_load_pct)
    return out


def main() -> int:
    logging.disable(logging.WARNING)
    result = {axis: axis_figures(axis) for axis in ("plc_gateway", "bare_drive")}
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
