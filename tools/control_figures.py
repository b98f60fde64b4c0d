#!/usr/bin/env python3
"""The figures docs/controller.md quotes for the robust law and its baselines (in process).

Each check of issue 8's "What it must show" that concerns the control law, measured with
`ehs_hil.simulation.simulate` at 1 kHz, ideal sensors unless the check names an encoder:

  rows      1 mm step (0.4 s) and 10 mm step (0.5 s), every friction row, matched model
  spool     1 mm step with a spool lag of 1 / 2.5 / 5 ms, modelled with -20 % and +20 %
  ramp      0.01 mm/s ramp (4 s, the first second skipped), every controller, encoders
            1 nm / 0.1 um / 1 um: compensated RMS over the best baseline's
  off       1 mm step with the controller's friction parameters off (Fc, Fs +30 %,
            sigma0 x2, sigma0 / 2)
  rest      1 um encoder, 1 s after a 1 mm step: measured position peak-to-peak and
            command RMS over the last 0.2 s
  paper     the paper's case (paper friction, ideal sensors): 1 mm step and 10 s ramp

Friction rows: sigma0 in {1.2e5, 1e6, 1e7, 1e8} N/m, sigma1 scaled to keep the paper's
bristle damping ratio, Fc/Fs in {300/450, 600/900} N. Prints a JSON document; --markdown
writes the tables. Takes a few minutes on two cores (--jobs).

    python3 tools/control_figures.py --markdown out/control-figures.md --json out/control-figures.json
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from ehs_hil import scenarios  # noqa: E402
from ehs_hil.metrics import json_safe  # noqa: E402
from ehs_hil.physics.params import SystemParams  # noqa: E402
from ehs_hil.simulation import simulate  # noqa: E402

P = SystemParams()
ZETA_SIGMA1 = P.friction.sigma1_ns_per_m / math.sqrt(P.friction.sigma0_n_per_m)
ROWS = [(s0, fc, 1.5 * fc) for s0 in (1.2e5, 1e6, 1e7, 1e8) for fc in (300.0, 600.0)]
BASELINES = ("uncompensated", "static_ff", "pid")
SCEN = {
    "step1": lambda: scenarios.step(1e-3, 0.4),
    "step10": lambda: scenarios.step(1e-2, 0.5),
    "ramp": lambda: scenarios.ramp(1e-5, 4.0),
    "rest": lambda: scenarios.step(1e-3, 1.0),
    "paper_step": lambda: scenarios.step(),
    "paper_ramp": lambda: scenarios.ramp(),
}


def friction(s0: float, fc: float, fs: float) -> dict:
    return dict(friction__sigma0_n_per_m=s0, friction__sigma1_ns_per_m=ZETA_SIGMA1 * math.sqrt(s0),
                friction__coulomb_n=fc, friction__static_n=fs)


def row_name(r) -> str:
    return f"{r[0]:.1e} N/m, {r[1]:.0f}/{r[2]:.0f} N"


def run(job):
    controller, plant_kw, ctl_kw, sc = job
    plant = P.replace(**plant_kw) if plant_kw else P
    ctl = plant.replace(**ctl_kw) if ctl_kw else plant
    res = simulate(SCEN[sc](), controller, ctl, plant_params=plant)
    m = dict(res.metrics)
    n = int(round(0.2 / res.period_s))
    xm, u = res.trace["measured_position_m"][-n:], res.trace["command_v"][-n:]
    m["tail_measured_pp_m"] = float(np.ptp(xm))
    m["tail_command_rms_v"] = float(np.sqrt(np.mean(u * u)))
    return m


def jobs():
    out = []
    for r in ROWS:
        f = friction(*r)
        out.append(("rows", row_name(r), "step1", ("compensated", f, {}, "step1")))
        out.append(("rows", row_name(r), "step10", ("compensated", f, {}, "step10")))
        for tau in (1e-3, 2.5e-3, 5e-3):
            for err in (0.8, 1.2):
                out.append(("spool", row_name(r), f"{tau * 1e3:g} ms x{err:g}",
                            ("compensated", {**f, "valve__spool_time_constant_s": tau},
                             {"valve__spool_time_constant_s": tau * err}, "step1")))
        for q in (1e-9, 1e-7, 1e-6):
            for c in ("compensated",) + BASELINES:
                out.append(("ramp", row_name(r), f"{c} q={q:g}", (c, {**f, "sensors__position_quantum_m": q}, {}, "ramp")))
        for name, kw in (("Fc,Fs +30 %", dict(friction__coulomb_n=1.3 * r[1], friction__static_n=1.3 * r[2])),
                         ("sigma0 x2", dict(friction__sigma0_n_per_m=2 * r[0])),
                         ("sigma0 / 2", dict(friction__sigma0_n_per_m=r[0] / 2))):
            out.append(("off", row_name(r), name, ("compensated", f, kw, "step1")))
        out.append(("rest", row_name(r), "1 um", ("compensated", {**f, "sensors__position_quantum_m": 1e-6}, {}, "rest")))
    for c in ("compensated", "paper") + BASELINES:
        out.append(("paper", c, "step", (c, {}, {}, "paper_step")))
        out.append(("paper", c, "ramp", (c, {}, {}, "paper_ramp")))
    return out


def fmt(x, scale=1.0, digits=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "not settled"
    return f"{x * scale:.{digits}g}"


def markdown(doc) -> str:
    res = doc["results"]
    rows = [row_name(r) for r in ROWS]
    lines = ["### 1 mm and 10 mm steps, matched model (target: 1 mm settles <= 0.04 s, <= 5 %; 10 mm <= 5 %)", "",
             "| friction row | 1 mm settling (s) | 1 mm overshoot (%) | 10 mm settling (s) | 10 mm overshoot (%) |",
             "|---|---|---|---|---|"]
    for rn in rows:
        a, b = res["rows"][rn]["step1"], res["rows"][rn]["step10"]
        lines.append(f"| {rn} | {fmt(a['settling_time_s'])} | {a['overshoot_pct']:.2f} | {fmt(b['settling_time_s'])} | {b['overshoot_pct']:.2f} |")
    lines += ["", "### Spool lag, modelled with -20 % / +20 % error: 1 mm step settling (s) / overshoot (%)", "",
              "| friction row | " + " | ".join(res["spool"][rows[0]]) + " |", "|---|" + "---|" * len(res["spool"][rows[0]])]
    for rn in rows:
        cells = [f"{fmt(m['settling_time_s'])} / {m['overshoot_pct']:.1f}" for m in res["spool"][rn].values()]
        lines.append(f"| {rn} | " + " | ".join(cells) + " |")
    lines += ["", "### 0.01 mm/s ramp: RMS error (um), stick-slip events; ratio = compensated / best baseline "
              "(target <= 0.2 with 1 nm and 0.1 um, <= 0.5 with 1 um)", "",
              "| friction row | encoder | compensated | uncompensated | static_ff | pid | ratio |", "|---|---|---|---|---|---|---|"]
    for rn in rows:
        for q in (1e-9, 1e-7, 1e-6):
            ms = {c: res["ramp"][rn][f"{c} q={q:g}"] for c in ("compensated",) + BASELINES}
            best = min(ms[c]["rms_tracking_error_m"] for c in BASELINES)
            cells = [f"{ms[c]['rms_tracking_error_m'] * 1e6:.3g} ({ms[c]['stick_slip_events']})" for c in ("compensated",) + BASELINES]
            lines.append(f"| {rn} | {q * 1e6:g} um | " + " | ".join(cells) + f" | {ms['compensated']['rms_tracking_error_m'] / best:.2f} |")
    lines += ["", "### Controller friction parameters off: 1 mm step settling (s) / overshoot (%) (target: stable, <= 0.08 s)", "",
              "| friction row | Fc,Fs +30 % | sigma0 x2 | sigma0 / 2 |", "|---|---|---|---|"]
    for rn in rows:
        cells = [f"{fmt(m['settling_time_s'])} / {m['overshoot_pct']:.1f}" for m in res["off"][rn].values()]
        lines.append(f"| {rn} | " + " | ".join(cells) + " |")
    lines += ["", "### At rest with a 1 um encoder (last 0.2 s of a 1 s run after a 1 mm step; target <= 2 quanta p-p, <= 20 mV RMS)", "",
              "| friction row | measured p-p (um) | command RMS (mV) | settled at (s) |", "|---|---|---|---|"]
    for rn in rows:
        m = res["rest"][rn]["1 um"]
        lines.append(f"| {rn} | {m['tail_measured_pp_m'] * 1e6:.2f} | {m['tail_command_rms_v'] * 1e3:.1f} | {fmt(m['settling_time_s'])} |")
    lines += ["", "### The paper's case (target: settling <= 0.031 s, overshoot <= 1 %, ramp RMS <= 0.11 um)", "",
              "| controller | settling (s) | overshoot (%) | steady-state error (m) | ramp RMS (um) | stick-slip |", "|---|---|---|---|---|---|"]
    for c, v in res["paper"].items():
        s, r = v["step"], v["ramp"]
        lines.append(f"| {c} | {fmt(s['settling_time_s'])} | {s['overshoot_pct']:.2f} | {s['steady_state_error_m']:.2g} | "
                     f"{r['rms_tracking_error_m'] * 1e6:.3g} | {r['stick_slip_events']} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="OUT.json", help="write the results here (default: stdout)")
    ap.add_argument("--markdown", metavar="OUT.md", help="write the tables here")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    js = jobs()
    with mp.Pool(max(1, args.jobs)) as pool:
        metrics = pool.map(run, [j[3] for j in js], chunksize=1)
    results: dict = {}
    for (section, row, label, _), m in zip(js, metrics):
        results.setdefault(section, {}).setdefault(row, {})[label] = m
    doc = json_safe({"period_s": 1e-3, "results": results})
    text = json.dumps(doc, indent=1)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    else:
        print(text)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(markdown(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
