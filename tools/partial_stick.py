"""The cascade's linearised loop with partly stuck bristles (docs/controller.md, change 20).

LuGre's tangent stiffness and damping between stuck (s = 1) and sliding (s = 0) are
s sigma0 and s sigma1 (+ sigma2): presliding on the way to breakaway, which a slow ramp on a
stiff seal crosses for seconds. For every friction row and case of tools/robustness.py this
prints, for the main design (design_cascade) and the slow-ramp design (design_slow_ramp), k, kf
and the largest closed-loop pole radius (and its frequency) over s in {0.1, 0.2, ..., 0.8} on
the linearised sampled-data loop (ehs_hil.control.loop_design.loop_matrix, the plant's own spool
lag and delay). Above 1: the loop is unstable there.

    python3 tools/partial_stick.py                       # every row and case, JSON
    python3 tools/partial_stick.py --sigma0 1e8 --case spool --markdown

A design tool, not a test: it runs the design search for every cell (about 10 s).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import robustness as R  # noqa: E402
from ehs_hil.control.controller import design_cascade, design_slow_ramp, integral_ratio  # noqa: E402
from ehs_hil.control.loop_design import LinearController, LinearPlant, force_constants, loop_matrix  # noqa: E402
from ehs_hil.progress import Progress  # noqa: E402

FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)


def worst_partial(ctl, plant, dsg) -> tuple[float, float, float]:
    """(largest pole radius, its frequency Hz, its s) over FRACTIONS for design dsg of the
    controller params ctl on the plant's spool lag and delay."""
    T = dsg.period_s
    m = ctl.cylinder.mass_kg
    kq, kh = force_constants(ctl)
    f = ctl.friction
    k = dsg.k_per_s
    n = integral_ratio(ctl, k)
    c = LinearController(T, m, k, dsg.kf_rad_per_s, m * k**3 / n if n > 0.0 else 0.0, dsg.velocity_rad_per_s,
                         dsg.spool_tau_s, dsg.lead_ratio, kq, kh, ctl.controller.command_delay_s, dsg.delay_compensation)
    best = (0.0, 0.0, 0.0)
    for s in FRACTIONS:
        pl = LinearPlant(m, s * f.sigma0_n_per_m, s * f.sigma1_ns_per_m + f.sigma2_ns_per_m, kq, kh,
                         plant.valve.spool_time_constant_s, plant.delay.transport_delay_s)
        lam = np.linalg.eigvals(loop_matrix(pl, c))
        osc = np.abs(np.angle(lam)) > 0.05  # the oscillatory poles (the integral's is real)
        if not osc.any():
            continue
        i = int(np.argmax(np.where(osc, np.abs(lam), 0.0)))
        r = float(abs(lam[i]))
        if r > best[0]:
            best = (r, float(abs(np.angle(lam[i])) / T / (2.0 * math.pi)), s)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--sigma0", type=float, action="append", help="only these friction rows (repeatable)")
    ap.add_argument("--case", action="append", help="only the cases whose name starts with this (repeatable)")
    ap.add_argument("--markdown", action="store_true", help="a Markdown table instead of JSON")
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    from delay_dither import cell_params

    rows = [(s0, fc) for s0 in R.SIGMA0 for fc, _ in R.FCFS
            if not args.sigma0 or any(math.isclose(s0, s, rel_tol=1e-9) for s in args.sigma0)]
    if not rows:
        print(f"partial_stick: --sigma0 must be one of {', '.join(f'{s:g}' for s in R.SIGMA0)}", file=sys.stderr)
        return 2
    cases = [c["name"] for c in R.cases() if not args.case or any(c["name"].startswith(p) for p in args.case)]
    if not cases:
        print("partial_stick: no case matches --case", file=sys.stderr)
        return 2
    out = []
    with Progress(total=len(rows) * len(cases), label="partial_stick", quiet=args.quiet) as bar:
        for s0, fc in rows:
            for name in cases:
                ctl, plant = cell_params(s0, fc, name)
                main_d, slow_d = design_cascade(ctl, R.PERIOD_S), design_slow_ramp(ctl, R.PERIOD_S)
                rm, fm, sm = worst_partial(ctl, plant, main_d)
                rs, fs_, ss = worst_partial(ctl, plant, slow_d)
                out.append({"sigma0_n_per_m": s0, "coulomb_n": fc, "case": name,
                            "main": {"k_per_s": main_d.k_per_s, "kf_rad_per_s": main_d.kf_rad_per_s,
                                     "radius": rm, "frequency_hz": fm, "s": sm},
                            "slow_ramp": {"k_per_s": slow_d.k_per_s, "kf_rad_per_s": slow_d.kf_rad_per_s,
                                          "radius": rs, "frequency_hz": fs_, "s": ss}})
                bar.advance()
    if args.markdown:
        print("| sigma0 | Fc | case | main k / kf | main radius (Hz, s) | slow-ramp k / kf | slow-ramp radius |")
        print("|---:|---:|---|---|---|---|---|")
        for r in out:
            m_, s_ = r["main"], r["slow_ramp"]
            print(f"| {r['sigma0_n_per_m']:.3g} | {r['coulomb_n']:g} | {r['case']} | {m_['k_per_s']:.0f} / "
                  f"{m_['kf_rad_per_s']:.0f} | {m_['radius']:.3f} ({m_['frequency_hz']:.0f} Hz, {m_['s']:g}) | "
                  f"{s_['k_per_s']:.0f} / {s_['kf_rad_per_s']:.0f} | {s_['radius']:.3f} |")
    else:
        print(json.dumps({"cells": out}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
