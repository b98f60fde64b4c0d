#!/usr/bin/env python3
"""Identify seeded random plants and judge the fits against the truth (issue 9).

    python3 tools/identify_table.py --plants 20 --seed 1 --json out/identify_table.json --markdown out/identify_table.md

For each plant of tools/random_plants.py: the identification plan (ehs_hil.identify) runs
in process against the plant object (read-update-write once per period, the loop of
`simulate`; the bus in lock step gives the same samples), starting from the paper's
default parameters only; then the fits, the errors against the true values with the
issue's tolerances (Fc, Fs, flow gain +-5 %; vs, sigma2 +-20 %; spool lag +-20 % or
0.2 ms; mass +-10 %; sigma0 a factor 1.5, 3 with the 1 um encoder), the axis time and
stroke used, and the compensated 1 mm step with the identified file on the true plant
(settling <= 0.04 s, overshoot <= 5 %; 0.08 s settling where the spool lag exceeds
2.5 ms). Prints JSON lines as it goes, then a summary; --markdown writes the table
docs/identify.md quotes. Exit 0 when every plant ran (pass or fail is in the table).

Each row of --json stores the identified file as written (`file`), so a change of the
control law can be judged on the same files in seconds, without identifying again:

    python3 tools/identify_table.py --closed-loop-from out/identify_table.json --json out/rejudged.json --markdown out/rejudged.md
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from random_plants import random_plant  # noqa: E402

from ehs_hil.control.controller import Measurement, make_controller  # noqa: E402
from ehs_hil.identify.fit import fit_identification  # noqa: E402
from ehs_hil.identify.inprocess import run_in_process  # noqa: E402
from ehs_hil.identify.output import identified_params  # noqa: E402
from ehs_hil.identify.plan import build_plan  # noqa: E402
from ehs_hil.metrics import scenario_metrics  # noqa: E402
from ehs_hil.physics.params import SystemParams, params_from_dict  # noqa: E402
from ehs_hil.progress import Progress  # noqa: E402
from ehs_hil.scenarios import step  # noqa: E402


def make_plant(params: SystemParams):
    """The plant; where this tree's plant does not yet sub-step for the LuGre relaxation
    (|v| sigma0 / Fc, stiff at sigma0 = 1e8 N/m and speed), a subclass that does: the rule
    of the adaptive-sub-step plant (same limit, lambda*dt <= 0.5)."""
    import ehs_hil.physics.plant as P

    if hasattr(P, "fixed_rate_per_s"):  # the plant already follows the fastest mode
        return P.CylinderPlant(params)

    class _SubsteppedPlant(P.CylinderPlant):
        def _substeps(self, u, dt):
            n = super()._substeps(u, dt)
            k1 = self._derivs(self._x, self._v, self._p1, self._p2, self._z, self._spool, u, self._load)
            speed = abs(self._v) + abs(k1[1]) * dt
            f = self.params.friction
            cyl = self.params.cylinder
            lam = max(speed * f.sigma0_n_per_m / f.coulomb_n, math.sqrt(f.sigma0_n_per_m / cyl.mass_kg),
                      (f.sigma1_ns_per_m + f.sigma2_ns_per_m) / cyl.mass_kg)
            return max(n, math.ceil(lam * dt / 0.5))

    return _SubsteppedPlant(params)


TOLERANCES = {  # name: (kind, tolerance)
    "coulomb_n": ("rel", 0.05), "static_n": ("rel", 0.05), "flow_gain": ("rel", 0.05),
    "stribeck_velocity_m_per_s": ("rel", 0.20), "sigma2_ns_per_m": ("rel", 0.20),
    "spool_time_constant_s": ("spool", 0.20), "mass_kg": ("rel", 0.10), "sigma0_n_per_m": ("factor", 1.5),
    # not in the list: the valve's null offset and dead band, judged here at 0.1 mV
    # (a tenth of the random plants' range)
    "null_offset_v": ("abs", 1e-4), "dead_band_v": ("abs", 1e-4),
}


def judge(name: str, est: float, true: float, coarse: bool) -> tuple[float, bool]:
    kind, tol = TOLERANCES[name]
    if kind == "rel":
        err = (est - true) / true
        return err, abs(err) <= tol
    if kind == "abs":
        err = est - true
        return err, abs(err) <= tol
    if kind == "spool":
        err = est - true
        return err, abs(err) <= max(tol * true, 2e-4)
    factor = max(est / true, true / est) if est > 0 else math.inf
    return factor, factor <= (3.0 if coarse else tol)


def closed_loop_step(ident: SystemParams, plant_params: SystemParams, period_s: float = 1e-3) -> dict:
    sc = step()
    plant = make_plant(plant_params)
    ctl = make_controller("compensated", ident, period_s)
    n = int(round(sc.duration_s / period_s)) + 1
    ts, xs, rs, us = [], [], [], []
    ctl.reset(plant.sample().position_m)
    start = plant.state.position_m
    for k in range(n):
        t = k * period_s
        s = plant.sample()
        r = start + sc.setpoint(t)
        out = ctl.update(Measurement(s.position_m, s.p1_pa, s.p2_pa, s.ps_pa), r)
        ts.append(t)
        xs.append(plant.state.position_m - start)
        rs.append(r - start)
        us.append(out.command_v)
        plant.step(out.command_v, period_s)
        if not math.isfinite(plant.state.position_m):
            return {"settling_time_s": math.inf, "overshoot_pct": math.inf, "diverged": True}
    import numpy as np

    m = scenario_metrics(sc, np.array(ts), np.array(xs), np.array(rs), np.array(us))
    return {"settling_time_s": m.get("settling_time_s"), "overshoot_pct": m.get("overshoot_pct"), "diverged": False}


def _step_ok(cl: dict, settle_limit: float) -> bool:
    st, ov = cl["settling_time_s"], cl["overshoot_pct"]
    return bool(st is not None and ov is not None and math.isfinite(st) and st <= settle_limit and ov <= 5.0)


def identify_one(i: int, seed: int, closed_loop: bool = True, lands: bool = True) -> dict:
    truth = random_plant(seed, i, lands=lands)
    start = SystemParams()
    plan = build_plan()
    t0 = time.perf_counter()
    rec = run_in_process(truth, start, plan, plant=make_plant(truth))
    fit = fit_identification(rec, start, delay_s=0.0)  # the in-process loop is lock step
    ident, notes, _ = identified_params(fit, start)
    wall = time.perf_counter() - t0
    coarse = truth.sensors.position_quantum_m >= 1e-6
    f, v = fit.friction, fit.valve
    tf = truth.friction
    pairs = {
        "coulomb_n": (f.coulomb_n.value, tf.coulomb_n), "static_n": (f.static_n.value, tf.static_n),
        "flow_gain": (v.flow_gain_m3_per_s_v.value, truth.valve.flow_gain_m3_per_s_v),
        "stribeck_velocity_m_per_s": (f.stribeck_velocity_m_per_s.value, tf.stribeck_velocity_m_per_s),
        "sigma2_ns_per_m": (f.sigma2_ns_per_m.value, tf.sigma2_ns_per_m),
        "spool_time_constant_s": (v.spool_time_constant_s.value, truth.valve.spool_time_constant_s),
        "mass_kg": (f.mass_kg.value, truth.cylinder.mass_kg),
        "sigma0_n_per_m": (f.sigma0_n_per_m.value, tf.sigma0_n_per_m),
        "null_offset_v": (v.null_offset_v.value, truth.valve.null_offset_v),
        "dead_band_v": (v.dead_band_v.value, truth.valve.dead_band_v),
    }
    row = {"plant": i, "seed": seed, "encoder_m": truth.sensors.position_quantum_m, "aborted": rec.aborted,
           "axis_time_s": fit.axis_time_s, "stroke_used_m": list(fit.stroke_used_m), "wall_s": wall, "params": {}}
    ok_all = True
    for name, (est, true) in pairs.items():
        err, ok = judge(name, est, true, coarse)
        row["params"][name] = {"fitted": float(est), "true": float(true), "error": float(err), "ok": bool(ok)}
        if name not in ("null_offset_v", "dead_band_v"):  # the list only
            ok_all &= ok
    row["fit_ok"] = bool(ok_all)
    # what went into the file (a fit the output does not trust keeps its default) and the
    # parameters the random plants do not vary (symmetric friction, no leakage: must stay so)
    row["sigma2_ci95"] = float(f.sigma2_ns_per_m.ci95)
    row["sigma2_from_steady"] = bool(f.sigma2_from_steady)
    row["sigma2_per_direction"] = [[float(f.sigma2_pos.value), float(f.sigma2_pos.ci95)],
                                   [float(f.sigma2_neg.value), float(f.sigma2_neg.ci95)]]
    row["lands_in_file"] = [ident.valve.null_offset_v, ident.valve.dead_band_v]
    # what the file carries for the two the table does not judge but the controller is
    # sensitive to (docs/identify.md, "The closed loop"): sigma1 and the spool lag
    row["sigma1"] = {"fitted": float(f.sigma1_ns_per_m.value), "ci95": float(f.sigma1_ns_per_m.ci95),
                     "true": float(tf.sigma1_ns_per_m), "in_file": float(ident.friction.sigma1_ns_per_m),
                     "note": notes[("friction", "sigma1_ns_per_m")]}
    row["spool_in_file_s"] = float(ident.valve.spool_time_constant_s)
    row["mass_in_file_kg"] = float(ident.cylinder.mass_kg)
    row["sigma2_in_file"] = notes[("friction", "sigma2_ns_per_m")].startswith("identified")
    row["negative_direction_factor"] = [float(f.negative_direction_factor.value), float(f.negative_direction_factor.ci95)]
    row["direction_factor_in_file"] = notes[("friction", "negative_direction_factor")].startswith("identified")
    row["leakage_m3_per_s_pa"] = [float(v.leakage_m3_per_s_pa.value), float(v.leakage_m3_per_s_pa.ci95)]
    row["leakage_in_file"] = ident.cylinder.internal_leakage_m3_per_s_pa
    # the file as written, so a control change can be judged on it again without identifying
    # (--closed-loop-from)
    row["lands"] = bool(lands)
    row["file"] = ident.to_dict()
    if closed_loop:
        row["closed_loop"] = judge_closed_loop(ident, truth)
    return row


def judge_closed_loop(ident: SystemParams, truth: SystemParams) -> dict:
    """The compensated 1 mm step with the identified file and, as the reference, the true one."""
    cl = closed_loop_step(ident, truth)
    settle_limit = 0.08 if truth.valve.spool_time_constant_s > 2.5e-3 else 0.04
    cl["settling_limit_s"] = settle_limit
    cl["ok"] = _step_ok(cl, settle_limit)
    ref = closed_loop_step(truth, truth)  # the same controller with the true file: the reference
    ref["ok"] = _step_ok(ref, settle_limit)
    cl["matched"] = ref
    return cl


def rejudge_closed_loop(row: dict) -> dict:
    """A row of an earlier --json with its closed-loop columns recomputed from the file it
    stored (the identification is not run again: for judging a change of the control law)."""
    if "file" not in row:
        raise SystemExit(f"identify_table: plant {row.get('plant')}: the row has no stored file "
                         f"(written before --closed-loop-from existed); run the table again")
    truth = random_plant(row["seed"], row["plant"], lands=row.get("lands", True))
    ident = params_from_dict(row["file"], source=f"plant {row['plant']}'s stored file")
    return {**row, "closed_loop": judge_closed_loop(ident, truth)}


def _one(work: tuple[int, int, bool, bool]) -> dict:
    i, seed, closed_loop, lands = work
    return identify_one(i, seed, closed_loop=closed_loop, lands=lands)


def markdown(rows: list[dict], seed: int) -> str:
    def pct(p):
        return f"{100 * p['error']:+.1f} %" + ("" if p["ok"] else " **x**")

    def s2(r):
        text = pct(r["params"]["sigma2_ns_per_m"]) + (" (steady)" if r.get("sigma2_from_steady") else "")
        return text if r.get("sigma2_in_file", True) else text + " (default kept)"

    def spool(p):
        return f"{p['true'] * 1e3:.2f} / {p['fitted'] * 1e3:.2f}" + ("" if p["ok"] else " **x**")

    def mv(p):
        return f"{p['true'] * 1e3:+.2f} / {p['fitted'] * 1e3:+.2f}" + ("" if p["ok"] else " **x**")

    def fac(p):
        return f"x{p['error']:.2f}" + ("" if p["ok"] else " **x**")

    def step_text(cl):
        if cl is None:
            return "-"
        st, ov = cl["settling_time_s"], cl["overshoot_pct"]
        ok = "" if cl["ok"] else " **x**"
        if st is None or not math.isfinite(st):
            return ("no settling" if ov is None or not math.isfinite(ov) else f"no settling, {ov:.0f} %") + ok
        return f"{st * 1e3:.0f} ms / {ov:.1f} %{ok}"

    out = [f"| plant | encoder | Fc | Fs | flow gain | vs | sigma2 | spool lag true / fitted (ms) | mass | sigma0 | "
           f"null offset true / fitted (mV) | dead band true / fitted (mV) | "
           f"axis time | stroke (mm) | step, identified file | step, true file |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p = r["params"]
        lo, hi = r["stroke_used_m"]
        cl = r.get("closed_loop")
        cl_text = step_text(cl) + " | " + step_text(None if cl is None else cl.get("matched"))
        out.append(f"| {r['plant']} | {'1 nm' if r['encoder_m'] < 1e-7 else '1 um'} | {pct(p['coulomb_n'])} | "
                   f"{pct(p['static_n'])} | {pct(p['flow_gain'])} | {pct(p['stribeck_velocity_m_per_s'])} | "
                   f"{s2(r)} | {spool(p['spool_time_constant_s'])} | {pct(p['mass_kg'])} | "
                   f"{fac(p['sigma0_n_per_m'])} | {mv(p['null_offset_v'])} | {mv(p['dead_band_v'])} | "
                   f"{r['axis_time_s']:.1f} s | {lo * 1e3:+.1f} .. {hi * 1e3:+.1f} | "
                   f"{cl_text} |")
    n = len(rows)
    fit_ok = sum(r["fit_ok"] for r in rows)
    cl_ok = sum(bool(r.get("closed_loop", {}).get("ok")) for r in rows)
    ref_ok = sum(bool(r.get("closed_loop", {}).get("matched", {}).get("ok")) for r in rows)
    per = {name: sum(r["params"][name]["ok"] for r in rows) for name in TOLERANCES}
    s2_bad = [r for r in rows if not r["params"]["sigma2_ns_per_m"]["ok"]]
    s2_flagged = sum(1 for r in s2_bad if not r.get("sigma2_in_file", True))
    asym = sum(1 for r in rows if r.get("direction_factor_in_file"))
    leaky = sum(1 for r in rows if r.get("leakage_in_file"))
    kmax = max((abs(r["negative_direction_factor"][0] - 1) for r in rows if "negative_direction_factor" in r), default=0)
    out += ["", f"sigma2 misses: {len(s2_bad)}, of which {s2_flagged} not written to the file (its interval too "
            f"wide: the default kept, marked so) and {len(s2_bad) - s2_flagged} written wrong. On these symmetric, "
            f"leak-free plants the direction factor went into the file on {asym} (largest |k - 1| fitted "
            f"{100 * kmax:.2f} %) and a leakage on {leaky}."]
    out += ["", f"{fit_ok} of {n} plants have every fitted parameter within its tolerance (per parameter: "
            + ", ".join(f"{k} {v}/{n}" for k, v in per.items()) + f"); the compensated step meets its bounds on "
            f"{cl_ok} of {n} with the identified file and on {ref_ok} of {n} with the true file (set {seed}; "
            f"**x** marks a miss)."]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", type=int, nargs="*", help="only these plant indices")
    ap.add_argument("--json", help="write all rows as JSON")
    ap.add_argument("--markdown", help="write the table as Markdown")
    ap.add_argument("--no-closed-loop", action="store_true")
    ap.add_argument("--ideal-valve", action="store_true",
                    help="plants without a null offset or dead band (every other parameter the same)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--render", metavar="JSON", help="only write --markdown from the rows of a --json file")
    ap.add_argument("--closed-loop-from", metavar="JSON",
                    help="do not identify: recompute the closed-loop columns from the files a --json of "
                         "this tool stored (judges a control change on the same identified files)")
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.render:
        doc = json.loads(Path(args.render).read_text())
        text = markdown(doc["rows"], doc["seed"])
        if args.markdown:
            Path(args.markdown).write_text(text)
        else:
            print(text)
        return 0
    if args.closed_loop_from:
        doc = json.loads(Path(args.closed_loop_from).read_text())
        old_rows = [r for r in doc["rows"] if not args.only or r["plant"] in args.only]
        rows = []
        with Progress(len(old_rows), "closed loop", quiet=args.quiet) as bar:
            for r in old_rows:
                rows.append(rejudge_closed_loop(r))
                bar.update(len(rows))
        return _write(rows, doc["seed"], args)
    idx = args.only if args.only else list(range(args.plants))
    rows = []
    work = [(i, args.seed, not args.no_closed_loop, not args.ideal_valve) for i in idx]
    with Progress(len(idx), "identify plants", quiet=args.quiet) as bar:
        if args.jobs > 1:
            import multiprocessing

            with multiprocessing.Pool(args.jobs) as pool:
                for row in pool.imap_unordered(_one, work):
                    rows.append(row)
                    print(json.dumps(row), flush=True)
                    bar.update(len(rows))
        else:
            for w in work:
                rows.append(_one(w))
                print(json.dumps(rows[-1]), flush=True)
                bar.update(len(rows))
    return _write(rows, args.seed, args)


def _write(rows: list[dict], seed: int, args) -> int:
    rows.sort(key=lambda r: r["plant"])
    summary = {"plants": len(rows), "fit_ok": sum(r["fit_ok"] for r in rows),
               "closed_loop_ok": sum(bool(r.get("closed_loop", {}).get("ok")) for r in rows),
               "max_axis_time_s": max(r["axis_time_s"] for r in rows),
               "max_stroke_m": max(max(abs(v) for v in r["stroke_used_m"]) for r in rows)}
    print(json.dumps({"summary": summary}))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"rows": rows, "summary": summary, "seed": seed}, indent=1))
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(markdown(rows, seed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
