#!/usr/bin/env python3
"""Diagnostics behind docs/identify.md "sigma2" and "Real time": one JSON line per plant.

    python3 tools/identify_diagnose.py --plants 20 --seed 1            # speeds, model residuals
    python3 tools/identify_diagnose.py --only 12 15 --speed-feedback 3  # the loop's speed feedback x3
    python3 tools/identify_diagnose.py --only 4 --timing                # the sequencer's CPU time per sample
    python3 tools/identify_diagnose.py --plants 10 --seed 2 --breakaways [--segment-max-s 1.2]
    python3 tools/identify_diagnose.py --seed 1 --only 0 10 --swap     # which key of the file fails the step
    python3 tools/identify_diagnose.py --seed 1 --only 10 --vary valve.spool_time_constant_s 0 1e-4 5e-4
    python3 tools/identify_diagnose.py --plants 20 --seed 1 --sigma1-ratio 0.152 0.22 0.3 0.5
    python3 tools/identify_diagnose.py --seed 1 --only 1 3 5 --true-only --vary sensors.position_quantum_m 0

For each random plant of tools/random_plants.py it plays the default plan in process (as
tools/identify_table.py does) and reports, without fitting:
- the constant-speed segments at the top speed: 10 ms mean speeds after the first quarter
  (min and max magnitude, mm/s) and std/mean of the top-decade segments' last quarter;
- (Fs - Fc) / sqrt(k_h m), the speed scale of compliant stick-slip (k_h from the volumes);
- the friction model's residual with the TRUE parameters (rms, N, low-passed as the fit
  does), as fit.py computes it and with the relaxation's |v| debiased for the position
  noise (sqrt(v^2 - sigma_v^2), sigma_v from the first hold), and with sigma2 x 0.7.
--timing: thread CPU time of ExperimentSequencer.update per sample (p50, p99, p99.9, max, us).
--swap: identify the plant (as tools/identify_table.py does), then the compensated 1 mm step
  on the true plant with the identified file, the true file, and for every key in which
  the two differ, the identified file with that one key from the true file and the true
  file with that one key from the identified file: which difference makes the controller
  fail (docs/identify.md, "The closed loop"). `--vary SECTION.KEY V [V ...]`: the step
  with the identified and the true file, that key set to each value.
--sigma1-ratio Z [Z ...]: no identification; the step with the true file and with the true file
  but sigma1 = 2 Z sqrt(sigma0 m) for each Z (what an untrusted sigma1 is written as:
  ehs_hil.identify.output.SIGMA1_DEFAULT_DAMPING_RATIO), and the count that pass.
--breakaways: in the Stribeck grid (the table's plants, with valve lands), the number of
  breakaways (10 ms speed from below 0.1 vs to above 0.5 vs), the time at 0.2-2 vs (the
  dip) and the time stuck (below 0.05 vs): what the whole-run fit has to read Fs and vs
  from where the steady windows cannot span the dip.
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

import numpy as np  # noqa: E402
from scipy import signal  # noqa: E402

from random_plants import random_plant  # noqa: E402

import ehs_hil.identify.fit as F  # noqa: E402
import ehs_hil.identify.sequencer as S  # noqa: E402
from ehs_hil.identify.inprocess import run_in_process  # noqa: E402
from ehs_hil.identify.plan import build_plan  # noqa: E402
from ehs_hil.physics.params import SystemParams  # noqa: E402


def lugre_debiased(v, dt, sigma0, sigma1, sigma2, fc, fs, vs, sigma_v):
    """fit.lugre_blocks with the relaxation rate on sqrt(max(v^2 - sigma_v^2, 0))."""
    out, z = [], 0.0
    inv_vs2, dfs_s, fc_s, s1dt, sv2 = 1 / (vs * vs), (fs - fc) / sigma0, fc / sigma0, sigma1 / dt, sigma_v**2
    for vj in v.tolist():
        g = fc_s + dfs_s * math.exp(-vj * vj * inv_vs2)
        a2 = vj * vj - sv2
        av = math.sqrt(a2) if a2 > 0 else 0.0
        rdt = av * dt / g
        if rdt < 1e-12:
            z_new, z_avg = z + vj * dt, z + 0.5 * vj * dt
        else:
            zss = vj * g / av
            e = math.exp(-rdt) if rdt < 700 else 0.0
            d = z - zss
            z_new, z_avg = zss + d * e, zss + d * (1 - e) / rdt
        out.append(sigma0 * z_avg + s1dt * (z_new - z) + sigma2 * vj)
        z = z_new
    return np.array(out)


def diagnose(i: int, seed: int) -> dict:
    truth = random_plant(seed, i)
    plan = build_plan()
    rec = run_in_process(truth, SystemParams(), plan)
    x, T = rec.position_m, rec.period_s
    vmax = max(abs(s.value) for s in rec.segments if s.kind == "ramp")
    top, cv = [], []
    for si, s in enumerate(rec.segments):
        if s.kind != "ramp" or abs(s.value) < 0.2 * vmax:
            continue
        idx = np.flatnonzero(rec.segment == si)
        v = np.diff(x[idx[int(0.25 * idx.size):]]) / T
        v = v[: v.size - v.size % 10]  # whole 10 ms blocks only
        v10 = v.reshape(-1, 10).mean(axis=1)
        if abs(s.value) > 0.9 * vmax:
            top.append([float(np.min(np.abs(v10)) * 1e3), float(np.max(np.abs(v10)) * 1e3)])
        last = np.diff(x[idx[int(0.75 * idx.size):]]) / T
        last = last[: last.size - last.size % 10]  # whole 10 ms blocks only
        l10 = last.reshape(-1, 10).mean(axis=1)
        cv.append(float(l10.std() / abs(last.mean())))
    c, f = truth.cylinder, truth.friction
    kh = c.bulk_modulus_pa * (c.area_cap_m2**2 / c.chamber1_dead_volume_m3 + c.area_rod_m2**2 / c.chamber2_dead_volume_m3)
    vb, fb, ab, _, dt = F._blocks(rec, SystemParams())
    bb, ba = signal.butter(2, F.FILTER_HZ / (0.5 / dt))
    sigma_v = float(np.std(vb[50:290]))  # the first hold: the piston at rest

    def rms(ff):
        r = signal.filtfilt(bb, ba, fb - c.mass_kg * ab - ff)[300:]
        return float(np.sqrt(np.mean(r**2)))

    args = (f.sigma0_n_per_m, f.sigma1_ns_per_m)
    shape = (f.coulomb_n, f.static_n, f.stribeck_velocity_m_per_s)
    res = {
        "as_fitted": rms(F.lugre_blocks(vb, dt, *args, f.sigma2_ns_per_m, *shape)),
        "as_fitted_sigma2x0.7": rms(F.lugre_blocks(vb, dt, *args, 0.7 * f.sigma2_ns_per_m, *shape)),
        "debiased": rms(lugre_debiased(vb, dt, *args, f.sigma2_ns_per_m, *shape, sigma_v)),
        "debiased_sigma2x0.7": rms(lugre_debiased(vb, dt, *args, 0.7 * f.sigma2_ns_per_m, *shape, sigma_v)),
    }
    return {"plant": i, "seed": seed, "aborted": rec.aborted, "speed_feedback": S.LOOP_KV, "accel_damping": S.ACCEL_DAMPING,
            "top_speed_10ms_min_max_mm_per_s": top, "top_decade_std_over_mean": cv,
            "stick_slip_speed_m_per_s": (f.static_n - f.coulomb_n) / math.sqrt(kh * c.mass_kg),
            "hydraulic_hz": math.sqrt(kh / c.mass_kg) / (2 * math.pi), "sigma_v_m_per_s": sigma_v,
            "true_param_residual_rms_n": res}


def timing(i: int, seed: int) -> dict:
    from ehs_hil.control.controller import Measurement
    from ehs_hil.identify.inprocess import WIRE_POSITION_M, WIRE_PRESSURE_PA, WIRE_SUPPLY_PA, _q
    from ehs_hil.physics.plant import CylinderPlant

    truth = random_plant(seed, i)
    plant, plan = CylinderPlant(truth), build_plan()
    seq = S.ExperimentSequencer(SystemParams(), plan)
    dts, first = [], True
    for _ in range(seq.n_samples):
        s = plant.sample()
        m = Measurement(_q(s.position_m, WIRE_POSITION_M), _q(s.p1_pa, WIRE_PRESSURE_PA), _q(s.p2_pa, WIRE_PRESSURE_PA),
                        _q(s.ps_pa, WIRE_SUPPLY_PA))
        if first:
            seq.reset(m.position_m)
            first = False
        t = time.thread_time()
        out = seq.update(m, m.position_m)
        dts.append(time.thread_time() - t)
        plant.step(out.command_v, plan.period_s)
    d = np.array(dts) * 1e6
    return {"plant": i, "seed": seed, "samples": int(d.size), "update_cpu_us": {
        "p50": float(np.percentile(d, 50)), "p99": float(np.percentile(d, 99)),
        "p99.9": float(np.percentile(d, 99.9)), "max": float(d.max())}}


def breakaways(i: int, seed: int, segment_max_s: float | None) -> dict:
    from ehs_hil.identify.plan import IdentifyLimits

    truth = random_plant(seed, i, lands=True)
    limits = IdentifyLimits() if segment_max_s is None else IdentifyLimits(segment_max_s=segment_max_s)
    rec = run_in_process(truth, SystemParams(), build_plan(limits))
    vs, x, T, k = truth.friction.stribeck_velocity_m_per_s, rec.position_m, rec.period_s, 10
    a = np.abs(x[k:] - x[:-k]) / (k * T)
    ramp = np.array([rec.segments[j].kind == "ramp" for j in rec.segment[:-k]])
    n_break, state = 0, None
    for j in np.flatnonzero(ramp & ((a < 0.1 * vs) | (a > 0.5 * vs))):
        now = a[j] > 0.5 * vs
        n_break += bool(now and state is not None and not state)
        state = now
    return {"plant": i, "seed": seed, "segment_max_s": limits.segment_max_s, "aborted": rec.aborted,
            "vs_mm_per_s": vs * 1e3, "breakaways": n_break, "dip_time_s": float(np.sum(ramp & (a > 0.2 * vs) & (a < 2 * vs)) * T),
            "stuck_time_s": float(np.sum(ramp & (a < 0.05 * vs)) * T), "ramp_time_s": float(np.sum(ramp) * T),
            "axis_time_s": rec.n * T}


def _identified_file(i: int, seed: int):
    import identify_table as IT

    from ehs_hil.identify.fit import fit_identification
    from ehs_hil.identify.output import identified_params

    truth, start = random_plant(seed, i, lands=True), SystemParams()
    rec = run_in_process(truth, start, build_plan(), plant=IT.make_plant(truth))
    ident, notes, _ = identified_params(fit_identification(rec, start, delay_s=0.0), start)
    return truth, ident, notes


def _step(params, truth) -> dict:
    import identify_table as IT

    cl = IT.closed_loop_step(params, truth)
    limit = 0.08 if truth.valve.spool_time_constant_s > 2.5e-3 else 0.04
    st = cl["settling_time_s"]
    return {"settling_ms": None if st is None or not math.isfinite(st) else round(st * 1e3, 1),
            "overshoot_pct": None if cl["overshoot_pct"] is None else round(float(cl["overshoot_pct"]), 2),
            "ok": IT._step_ok(cl, limit)}


def swap(i: int, seed: int) -> dict:
    from ehs_hil.physics.params import params_from_dict

    truth, ident, notes = _identified_file(i, seed)
    di, dt = ident.to_dict(), truth.to_dict()
    rows = []
    for sec in di:
        for key in di[sec]:
            if di[sec][key] == dt[sec][key]:
                continue
            rows.append({"key": f"{sec}.{key}", "identified": di[sec][key], "true": dt[sec][key],
                         "note": notes.get((sec, key), ""),
                         "identified_with_true_key": _step(params_from_dict({sec: {key: dt[sec][key]}}, base=ident), truth),
                         "true_with_identified_key": _step(params_from_dict({sec: {key: di[sec][key]}}, base=truth), truth)})
    return {"plant": i, "seed": seed, "identified_file": _step(ident, truth), "true_file": _step(truth, truth),
            "swaps": rows}


def vary(i: int, seed: int, name: str, values: list[float], true_only: bool = False) -> dict:
    from ehs_hil.physics.params import params_from_dict

    sec, key = name.split(".", 1)
    if true_only:
        truth, ident = random_plant(seed, i, lands=True), None
    else:
        truth, ident, _ = _identified_file(i, seed)
    row = {"plant": i, "seed": seed, "key": name, "true_value": getattr(getattr(truth, sec), key),
           "true_file": _step(truth, truth)}
    for v in values:
        r = {"true_file": _step(params_from_dict({sec: {key: v}}, base=truth), truth)}
        if ident is not None:
            r["identified_file"] = _step(params_from_dict({sec: {key: v}}, base=ident), truth)
        row[f"value_{v:g}"] = r
    return row


def sigma1_ratio(i: int, seed: int, ratios: list[float]) -> dict:
    from ehs_hil.physics.params import params_from_dict

    truth = random_plant(seed, i, lands=True)
    f, m = truth.friction, truth.cylinder.mass_kg
    row = {"plant": i, "seed": seed, "true_ratio": f.sigma1_ns_per_m / (2 * math.sqrt(f.sigma0_n_per_m * m)),
           "true_file": _step(truth, truth)}
    for z in ratios:
        p = params_from_dict({"friction": {"sigma1_ns_per_m": 2 * z * math.sqrt(f.sigma0_n_per_m * m)}}, base=truth)
        row[f"ratio_{z:g}"] = _step(p, truth)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", type=int, nargs="*", help="only these plant indices")
    ap.add_argument("--speed-feedback", type=float, default=None,
                    help="the sequencer's speed feedback gain (LOOP_KV, default 1) for this run")
    ap.add_argument("--accel-damping", type=float, default=None,
                    help="the sequencer's acceleration feedback (ACCEL_DAMPING, the damping ratio aimed at; 0 = off)")
    ap.add_argument("--timing", action="store_true", help="the sequencer's CPU time per sample instead")
    ap.add_argument("--breakaways", action="store_true", help="breakaways and time in the Stribeck dip instead")
    ap.add_argument("--segment-max-s", type=float, default=None, help="with --breakaways: the plan's segment_max_s")
    ap.add_argument("--sigma1-ratio", type=float, nargs="+", metavar="Z",
                    help="the step with the true file, sigma1 at these bristle damping ratios")
    ap.add_argument("--true-only", action="store_true", help="with --vary: the true file only (no identification)")
    ap.add_argument("--swap", action="store_true", help="the step with the identified file, one key swapped at a time")
    ap.add_argument("--vary", nargs="+", metavar="ARG", help="SECTION.KEY V [V ...]: the step with that key at each value")
    args = ap.parse_args(argv)
    if args.speed_feedback is not None:
        S.LOOP_KV = args.speed_feedback  # a diagnostic knob: the module constant, for this process only
    if args.accel_damping is not None:
        S.ACCEL_DAMPING = args.accel_damping  # the same, for the acceleration feedback
    counts: dict[str, int] = {}
    for i in (args.only if args.only else range(args.plants)):
        if args.sigma1_ratio:
            row = sigma1_ratio(i, args.seed, args.sigma1_ratio)
            for k, v in row.items():
                if isinstance(v, dict):
                    counts[k] = counts.get(k, 0) + bool(v["ok"])
            print(json.dumps(row), flush=True)
            continue
        if args.swap:
            row = swap(i, args.seed)
        elif args.vary:
            row = vary(i, args.seed, args.vary[0], [float(v) for v in args.vary[1:]], args.true_only)
            for k, v in row.items():
                if k.startswith("value_") or k == "true_file":
                    for col, res in ({"true_file": v} if k == "true_file" else v).items():
                        counts[f"{k}/{col}"] = counts.get(f"{k}/{col}", 0) + bool(res["ok"])
        elif args.breakaways:
            row = breakaways(i, args.seed, args.segment_max_s)
        else:
            row = timing(i, args.seed) if args.timing else diagnose(i, args.seed)
        print(json.dumps(row), flush=True)
    if counts:
        print(json.dumps({"passed": counts}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
