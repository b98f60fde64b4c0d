#!/usr/bin/env python3
"""Change 19 taken apart: the compensated law with a 1 um encoder, with and without the velocity
observer's friction input and stuck regime (docs/controller.md, change 19).

For each friction row of the robustness matrix (tools/robustness.py, case "encoder 1 um":
1 um encoder, 125 Pa pressures, matched model, 1 kHz) the 1 mm step (0.5 s) and the 1 mm/s
ramp (1 s) run three times: `main` (the law without change 19), `friction` (the observer's
force input is Fg minus the law's friction feedforward, no stuck regime) and `change 19`
(both parts). Per run: settling time and overshoot, the velocity estimate's error against the
plant's true velocity (RMS over the first 0.1 s, the move), the last 0.2 s's position p-p and
command RMS (the at-rest criterion), the ramp's RMS error. Prints JSON; `--markdown` a table.

    PYTHONPATH=. python3 tools/coarse_observer.py --markdown out/coarse-observer.md   # ~30 s
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from ehs_hil import scenarios  # noqa: E402
from ehs_hil.control import controller as C  # noqa: E402
from ehs_hil.control.registry import register_controller  # noqa: E402
from ehs_hil.metrics import json_safe  # noqa: E402
from ehs_hil.progress import Progress  # noqa: E402
from ehs_hil.simulation import simulate  # noqa: E402

import robustness as R  # noqa: E402

VARIANTS = ("main", "friction", "change 19")


def _key(variant: str) -> str:
    return "coarse_" + variant.replace(" ", "")


def _variant(name: str):
    def make(params, period_s):
        c = C.AdaptiveLuGreController(params, period_s)
        if name in ("main", "friction"):
            c._stuck_c = 0.0
        if name == "main":
            c._obs_ff = False
        return c

    return make


for _v in VARIANTS:
    register_controller(_key(_v), f"compensated, change 19 variant '{_v}' (tools/coarse_observer.py)")(_variant(_v))


def run(row: dict, variant: str) -> dict:
    ctl, plant, _ = R.build(row, {"name": "encoder 1 um", "encoder_m": 1e-6})
    out = {"sigma0_n_per_m": row["sigma0_n_per_m"], "coulomb_n": row["coulomb_n"], "static_n": row["static_n"],
           "variant": variant}
    res = simulate(scenarios.step(1e-3, 0.5), _key(variant), ctl, plant_params=plant, period_s=R.PERIOD_S)
    t = res.trace
    n_move = int(round(0.1 / R.PERIOD_S))
    err = t["velocity_estimate_m_per_s"] - t["velocity_m_per_s"]
    tail = slice(len(err) - int(round(0.2 / R.PERIOD_S)), len(err))
    out.update(settling_time_s=res.metrics["settling_time_s"], overshoot_pct=res.metrics["overshoot_pct"],
               velocity_error_rms_move_m_per_s=float(math.sqrt(np.mean(err[:n_move] ** 2))),
               velocity_error_rms_rest_m_per_s=float(math.sqrt(np.mean(err[tail] ** 2))),
               rest_pp_m=res.quality["position_pp_m"], rest_command_rms_v=res.quality["command_rms_v"],
               step_quality=res.quality["summary"])
    r = simulate(scenarios.ramp(1e-3, 1.0), _key(variant), ctl, plant_params=plant, period_s=R.PERIOD_S)
    out.update(ramp_1mm_s_rms_m=r.metrics["rms_tracking_error_m"], ramp_quality=r.quality["summary"])
    return out


def markdown(rows: list[dict]) -> str:
    lines = ["| friction row | variant | 1 mm settle (s) | OS (%) | v^ error RMS, move (mm/s) | at rest p-p (um) | "
             "at rest command (mV) | 1 mm/s ramp RMS (um) |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        st = r["settling_time_s"]
        lines.append(f"| {r['sigma0_n_per_m']:.1e} / {r['coulomb_n']:g}-{r['static_n']:g} | {r['variant']} | "
                     f"{'not settled' if st is None or st != st else f'{st:.3f}'} | {r['overshoot_pct']:.1f} | "
                     f"{r['velocity_error_rms_move_m_per_s'] * 1e3:.1f} | {r['rest_pp_m'] * 1e6:.2f} | "
                     f"{r['rest_command_rms_v'] * 1e3:.1f} | {r['ramp_1mm_s_rms_m'] * 1e6:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--markdown", help="write the table here")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    todo = [(row, v) for row in R.rows() for v in VARIANTS]
    rows = []
    with Progress(total=len(todo), label="coarse observer", quiet=a.quiet) as bar:
        for i, (row, v) in enumerate(todo):
            rows.append(run(row, v))
            bar.update(i + 1)
    print(json.dumps(json_safe({"rows": rows}), indent=1))
    if a.markdown:
        Path(a.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(a.markdown).write_text(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
