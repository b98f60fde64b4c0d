"""The identified parameter file (TOML text) and the report text: pure, no I/O.

The file has every section and key of ehs_hil.physics.params.SystemParams, so `run --params` and
`simulate --params` read it as is. Each key carries a comment: `identified` with its 95 %
confidence interval, or `default` (not identified: the start parameters' value). A fitted
value whose interval is wider than `MAX_REL_CI` of the value, or that sits on a bound of
the fit, is not trusted: the key keeps its default and the comment says what the fit gave.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from ..physics.params import SystemParams, params_from_dict
from .fit import Estimate, IdentifyFit

MAX_REL_CI = 0.5
# A direction factor within 5 % of 1, or within twice its interval, is written as symmetric:
# on symmetric random plants the fit gave up to 10 % with intervals that did not cover 1
# (the model's errors in presliding; the intervals assume the model exact)
ASYMMETRY_MIN = 0.05
ASYMMETRY_CI_FACTOR = 2.0
SECTIONS = ("cylinder", "friction", "valve", "sensors", "controller")
# An untrusted sigma1 is not left at the start parameters' value when the file carries an
# identified sigma0 or mass: the paper's 759.3 N s/m with a fitted sigma0 of 9e7 N/m and
# 87 kg is a bristle damping ratio of 0.004, and the compensator's friction observer then
# rings (set 1 plant 0 of tools/identify_table.py: no settling, 122 % overshoot, against
# 33 ms / 0.9 % with the true file; the fit's sigma1 went to its bound 0 there: with stiff
# bristles the presliding mode, 158 Hz, is far above the fit's 25 Hz filter). Written
# instead: sigma1 = 2 zeta sqrt(sigma0 m) with this ratio and the file's sigma0 and mass.
# 0.3, the middle of the random plants' 0.1-0.5: the compensated step with the true file
# but sigma1 at a fixed ratio of 0.152 / 0.22 / 0.3 / 0.5 passed on 14 / 15 / 16 / 14 of
# sets 1-3's 40 plants, with the true sigma1 on 15 (docs/identify.md, "The closed loop").
SIGMA1_DEFAULT_DAMPING_RATIO = 0.3
# A fitted sigma1 whose damping ratio (with the fitted sigma0 and mass) is below this is
# a fit at its bound 0, whatever its interval: set 3 plant 6 got 0.01 +- 0.0034 N s/m
# (ratio 6e-8, true 0.26) and kept it as "identified"; every other plant of sets 1-3 fitted
# a ratio of 0.06 or more
SIGMA1_MIN_DAMPING_RATIO = 0.01
# A spool lag is written when its interval is within half its value (or 0.2 ms), or when
# the interval excludes 0: the default is the ideal valve (0), and the controller designs
# a different loop for a valve without lag (no spool lead, no +-20 % spool models), which
# a real lag of 0.48 ms makes fail (set 1 plant 10: the fit's 0.479 +- 0.282 ms was left
# out, no settling, 15 %; any lag of 0.1-2 ms in the file: 32-34 ms, about 1 %).
SPOOL_MIN_CI_S = 2e-4


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    return repr(float(value))


def _g(v: float) -> str:
    return f"{v:.4g}"


def toml_text(params: SystemParams, notes: dict[tuple[str, str], str] | None = None,
              header: list[str] | None = None, extra: dict[str, list[str]] | None = None) -> str:
    """Every key of `params` as TOML, with `notes[(section, key)]` as trailing comments and
    `extra[section]` comment lines at the end of a section."""
    notes = notes or {}
    extra = extra or {}
    lines = [f"# {h}" if h else "#" for h in (header or [])]
    d = params.to_dict()
    for sec in d:
        lines.append("")
        lines.append(f"[{sec}]")
        for key, value in d[sec].items():
            note = notes.get((sec, key))
            lines.append(f"{key} = {_fmt(value)}" + (f"  # {note}" if note else ""))
        for text in extra.get(sec, []):
            lines.append(f"# {text}")
    return "\n".join(lines) + "\n"


def _trusted(e: Estimate) -> bool:
    return math.isfinite(e.value) and math.isfinite(e.ci95) and e.value != 0 and abs(e.ci95) <= MAX_REL_CI * abs(e.value)


def identified_params(fit: IdentifyFit, start: SystemParams) -> tuple[SystemParams, dict[tuple[str, str], str],
                                                                        dict[str, list[str]]]:
    """(params, notes, extra comment lines): the start parameters with the trusted fits in."""
    v, f = fit.valve, fit.friction
    values: dict[str, dict[str, float]] = {s: {} for s in SECTIONS}
    notes: dict[tuple[str, str], str] = {}

    def put(sec: str, key: str, est: Estimate, unit: str, scale: float = 1.0, what: str = "") -> None:
        text = f"{_g(est.value * scale)} +- {_g(est.ci95 * scale)} {unit} (95 %)".strip()
        if _trusted(est):
            values[sec][key] = float(est.value)
            notes[(sec, key)] = f"identified{what}: {text}"
        else:
            notes[(sec, key)] = f"default: not identified (the fit gave {text}{what})"

    put("cylinder", "mass_kg", f.mass_kg, "kg")
    put("cylinder", "bulk_modulus_pa", v.bulk_modulus_pa, "MPa", 1e-6, " with the nominal chamber volumes")
    leak = v.leakage_m3_per_s_pa
    if leak.value > 0:
        put("cylinder", "internal_leakage_m3_per_s_pa", leak, "m^3/(s Pa)")
    else:  # a leak is >= 0: a negative fit is noise (or a null offset the model lacks)
        notes[("cylinder", "internal_leakage_m3_per_s_pa")] = (f"default: not identified (the fit gave "
                                                                f"{_g(leak.value)} +- {_g(leak.ci95)} m^3/(s Pa))")
    put("friction", "coulomb_n", f.coulomb_n, "N")
    bk_what = f" (the breakaway ramps, {f.breakaway.method})" if f.breakaway is not None else ""
    put("friction", "static_n", f.static_n, "N", what=bk_what if f.static_from_breakaway else "")
    put("friction", "stribeck_velocity_m_per_s", f.stribeck_velocity_m_per_s, "mm/s", 1e3)
    put("friction", "sigma2_ns_per_m", f.sigma2_ns_per_m, "N s/m",
        what=" (the slope of the steady sliding above 3 vs)" if f.sigma2_from_steady else " (the joint LuGre fit)")
    put("friction", "sigma0_n_per_m", f.sigma0_n_per_m, "N/m")
    s1_ratio = f.sigma1_ns_per_m.value / (2.0 * math.sqrt(max(f.sigma0_n_per_m.value * f.mass_kg.value, 1e-300)))
    if s1_ratio >= SIGMA1_MIN_DAMPING_RATIO:
        put("friction", "sigma1_ns_per_m", f.sigma1_ns_per_m, "N s/m")
    else:
        e = f.sigma1_ns_per_m
        notes[("friction", "sigma1_ns_per_m")] = (f"default: not identified (the fit gave {_g(e.value)} +- {_g(e.ci95)} "
                                                   f"N s/m (95 %), a damping ratio of {_g(s1_ratio)}: its bound 0)")
    # per direction: written only when the data show an asymmetry (the 95 % interval
    # excludes 1 and the factor differs from 1 by more than ASYMMETRY_MIN); else symmetric
    kn = f.negative_direction_factor
    text = f"{kn.value:.4f} +- {kn.ci95:.4f} (95 %)"
    if _trusted(kn) and abs(kn.value - 1.0) > max(ASYMMETRY_CI_FACTOR * kn.ci95, ASYMMETRY_MIN):
        values["friction"]["negative_direction_factor"] = float(kn.value)
        notes[("friction", "negative_direction_factor")] = (f"identified: {text}, friction levels for v < 0 over "
                                                             "v > 0 (Fc and Fs per direction)")
    else:
        notes[("friction", "negative_direction_factor")] = (f"default: symmetric (the fit gave {text}: no asymmetry "
                                                             f"beyond twice its interval or {ASYMMETRY_MIN:.0%})")
    ka = start.valve.ka_a_per_v
    gain = v.flow_gain_m3_per_s_v
    ksv = Estimate(gain.value / ka, gain.ci95 / ka)
    put("valve", "ksv_m3_per_s_a", ksv, "m^3/(s A)", what=f" from the flow gain Ksv*Ka = {_g(gain.value)} m^3/(s V) "
        f"(+ {_g(v.flow_gain_pos.value)}, - {_g(v.flow_gain_neg.value)}) with Ka at its default")
    tau = v.spool_time_constant_s
    tight = math.isfinite(tau.ci95) and tau.ci95 <= max(MAX_REL_CI * tau.value, SPOOL_MIN_CI_S)
    above_zero = math.isfinite(tau.value) and math.isfinite(tau.ci95) and tau.value > tau.ci95
    if tight or above_zero:
        values["valve"]["spool_time_constant_s"] = float(tau.value)
        notes[("valve", "spool_time_constant_s")] = (f"identified: {_g(tau.value * 1e3)} +- {_g(tau.ci95 * 1e3)} ms "
                                                     "(95 %)" + ("" if tight else ", wide but above 0: the ideal "
                                                                 "valve of the default is further off"))
    else:
        notes[("valve", "spool_time_constant_s")] = (f"default: not identified (the fit gave {_g(tau.value * 1e3)} +- "
                                                     f"{_g(tau.ci95 * 1e3)} ms)")
    # null offset and dead band: written when the 95 % interval excludes 0 (the ideal valve)
    for key, est, what in (("null_offset_v", v.null_offset_v, "the command that passes no flow"),
                           ("dead_band_v", v.dead_band_v, "half width of the no-flow band around the null")):
        text = f"{_g(est.value * 1e3)} +- {_g(est.ci95 * 1e3)} mV (95 %)"
        if math.isfinite(est.value) and math.isfinite(est.ci95) and abs(est.value) > est.ci95 and est.value != 0:
            values["valve"][key] = float(est.value)
            notes[("valve", key)] = f"identified: {text}, {what}"
        else:
            notes[("valve", key)] = f"default: not identified (the fit gave {text}: 0 within its interval)"
    # sigma1 not trusted but the bristles' sigma0 or the mass identified: the start
    # parameters' damping ratio, not their sigma1 (SIGMA1_DEFAULT_DAMPING_RATIO)
    fr_vals, cyl_vals = values["friction"], values["cylinder"]
    if "sigma1_ns_per_m" not in fr_vals and ("sigma0_n_per_m" in fr_vals or "mass_kg" in cyl_vals):
        s0 = fr_vals.get("sigma0_n_per_m", start.friction.sigma0_n_per_m)
        mk = cyl_vals.get("mass_kg", start.cylinder.mass_kg)
        s1 = 2.0 * SIGMA1_DEFAULT_DAMPING_RATIO * math.sqrt(s0 * mk)
        fr_vals["sigma1_ns_per_m"] = float(s1)
        e = f.sigma1_ns_per_m
        notes[("friction", "sigma1_ns_per_m")] = (
            f"default: not identified (the fit gave {_g(e.value)} +- {_g(e.ci95)} N s/m (95 %)); written from the "
            f"bristle damping ratio {SIGMA1_DEFAULT_DAMPING_RATIO} at this file's sigma0 and mass, "
            f"2 zeta sqrt(sigma0 m)")
    # Fs >= Fc must hold in the file even when only one of them is trusted
    fr = dataclasses.replace(start.friction, **values["friction"])
    if fr.static_n < fr.coulomb_n:
        values["friction"]["static_n"] = values["friction"].get("coulomb_n", fr.coulomb_n)
    data = {sec: vals for sec, vals in values.items() if vals}
    params = params_from_dict(data, base=start, source="identified parameters")
    for sec, keys in params.to_dict().items():
        for key in keys:
            notes.setdefault((sec, key), "default: not identified")
    extra = {
        "valve": [
            (f"transport delay: 0 by construction in lock step (not fitted)" if v.delay_fixed else
             f"transport delay beyond the period's hold: {_g(v.transport_delay_s.value * 1e3)} +- "
             f"{_g(v.transport_delay_s.ci95 * 1e3)} ms (no key here: `run` measures it live in real time)"),
        ],
        "friction": [f"sigma2 per direction (steady sliding; one key here, shared): + {_g(f.sigma2_pos.value)} +- "
                     f"{_g(f.sigma2_pos.ci95)}, - {_g(f.sigma2_neg.value)} +- {_g(f.sigma2_neg.ci95)} N s/m "
                     "(nan: fewer than three steady speeds above 3 vs in that direction)"],
        "cylinder": [f"external load seen at rest: {_g(f.load_n.value)} +- {_g(f.load_n.ci95)} N (external_load_n "
                     f"left at its default)"],
    }
    return params, notes, extra


def params_toml(fit: IdentifyFit, start: SystemParams, source: str = "") -> str:
    params, notes, extra = identified_params(fit, start)
    lo, hi = fit.stroke_used_m
    header = [
        "ehs-hil identify: the axis's parameters, fitted" + (f" from {source}" if source else ""),
        f"axis time {fit.axis_time_s:.1f} s, stroke used {lo * 1e3:+.1f} .. {hi * 1e3:+.1f} mm from the start position",
        "each key: `identified` (fitted, 95 % confidence interval) or `default` (the start parameters' value; "
        "sigma1 from a damping ratio where sigma0 or the mass is identified, its comment says)",
        f"valve fit rms residual {fit.valve.rms_residual_m3:.3g} m^3 per window; friction fit rms residual "
        f"{fit.friction.rms_residual_n:.3g} N",
    ] + [f"warning: {w}" for w in fit.warnings]
    return toml_text(params, notes, header, extra)


_NAN = Estimate(math.nan, math.nan)


def report_markdown(fit: IdentifyFit, start: SystemParams, plan_lines: list[str], images: list[str],
                    truth: SystemParams | None = None) -> str:
    """The report (Markdown); `truth` adds a column with the true values (virtual plants)."""
    params, notes, _ = identified_params(fit, start)
    v, f = fit.valve, fit.friction
    rows = [
        ("mass", f.mass_kg, 1, "kg", ("cylinder", "mass_kg")),
        ("Coulomb friction Fc", f.coulomb_n, 1, "N", ("friction", "coulomb_n")),
        ("static friction Fs", f.static_n, 1, "N", ("friction", "static_n")),
        ("Stribeck velocity vs", f.stribeck_velocity_m_per_s, 1e3, "mm/s", ("friction", "stribeck_velocity_m_per_s")),
        ("static friction, + direction (breakaway ramps)", f.breakaway.static_pos if f.breakaway else _NAN, 1, "N", None),
        ("static friction, - direction (breakaway ramps)", f.breakaway.static_neg if f.breakaway else _NAN, 1, "N", None),
        ("viscous sigma2", f.sigma2_ns_per_m, 1, "N s/m", ("friction", "sigma2_ns_per_m")),
        ("viscous sigma2, + direction (steady sliding)", f.sigma2_pos, 1, "N s/m", None),
        ("viscous sigma2, - direction (steady sliding)", f.sigma2_neg, 1, "N s/m", None),
        ("bristle stiffness sigma0", f.sigma0_n_per_m, 1, "N/m", ("friction", "sigma0_n_per_m")),
        ("bristle damping sigma1", f.sigma1_ns_per_m, 1, "N s/m", ("friction", "sigma1_ns_per_m")),
        ("friction direction factor (v<0 / v>0)", f.negative_direction_factor, 1, "-",
         ("friction", "negative_direction_factor")),
        ("flow gain Ksv*Ka", v.flow_gain_m3_per_s_v, 1, "m^3/(s V)", ("valve", "ksv_m3_per_s_a")),
        ("flow gain, + direction", v.flow_gain_pos, 1, "m^3/(s V)", None),
        ("flow gain, - direction", v.flow_gain_neg, 1, "m^3/(s V)", None),
        ("spool time constant", v.spool_time_constant_s, 1e3, "ms", ("valve", "spool_time_constant_s")),
        ("transport delay", v.transport_delay_s, 1e3, "ms", None),
        ("null offset", v.null_offset_v, 1e3, "mV", ("valve", "null_offset_v")),
        ("dead band", v.dead_band_v, 1e3, "mV", ("valve", "dead_band_v")),
        ("internal leakage Ci", v.leakage_m3_per_s_pa, 1, "m^3/(s Pa)", ("cylinder", "internal_leakage_m3_per_s_pa")),
        ("bulk modulus", v.bulk_modulus_pa, 1e-6, "MPa", ("cylinder", "bulk_modulus_pa")),
        ("external load", f.load_n, 1, "N", None),
    ]
    lo, hi = fit.stroke_used_m
    out = ["# Identification report", "",
           f"Axis time {fit.axis_time_s:.1f} s, stroke used {lo * 1e3:+.1f} .. {hi * 1e3:+.1f} mm.", ""]
    out += [f"- warning: {w}" for w in fit.warnings]
    head = "| parameter | fitted | 95 % CI | unit | in the file |" + (" true | error |" if truth else "")
    out += [head, "|---|---|---|---|---|" + ("---|---|" if truth else "")]
    tv = _truth_values(truth) if truth else {}
    for name, est, scale, unit, key in rows:
        note = "" if key is None else notes.get(key, "")
        where = "-" if key is None else ("identified" if note.startswith("identified") else
                                         "default (symmetric)" if note.startswith("default: symmetric") else
                                         f"default (damping ratio {SIGMA1_DEFAULT_DAMPING_RATIO})"
                                         if "bristle damping ratio" in note else "default (not trusted)")
        if name == "transport delay" and v.delay_fixed:
            out.append(f"| {name} | 0 | fixed: lock step | {unit} | - |" + (" - | - |" if truth else ""))
            continue
        line = f"| {name} | {_g(est.value * scale)} | +-{_g(est.ci95 * scale)} | {unit} | {where} |"
        if truth:
            t = tv.get(name)
            line += (f" {_g(t * scale)} | {100 * (est.value - t) / t:+.1f} % |" if t else " - | - |")
        out.append(line)
    out += ["", "## Plan", "", "```"] + plan_lines + ["```", ""]
    for img in images:
        out += [f"![{img}]({img})", ""]
    return "\n".join(out) + "\n"


def _truth_values(p: SystemParams) -> dict[str, float]:
    return {
        "mass": p.cylinder.mass_kg, "Coulomb friction Fc": p.friction.coulomb_n, "static friction Fs": p.friction.static_n,
        "Stribeck velocity vs": p.friction.stribeck_velocity_m_per_s, "viscous sigma2": p.friction.sigma2_ns_per_m,
        "viscous sigma2, + direction (steady sliding)": p.friction.sigma2_ns_per_m,
        "viscous sigma2, - direction (steady sliding)": p.friction.sigma2_ns_per_m,
        "bristle stiffness sigma0": p.friction.sigma0_n_per_m, "bristle damping sigma1": p.friction.sigma1_ns_per_m,
        "friction direction factor (v<0 / v>0)": p.friction.negative_direction_factor,
        "flow gain Ksv*Ka": p.valve.flow_gain_m3_per_s_v, "flow gain, + direction": p.valve.flow_gain_m3_per_s_v,
        "flow gain, - direction": p.valve.flow_gain_m3_per_s_v, "spool time constant": p.valve.spool_time_constant_s,
        "null offset": p.valve.null_offset_v, "dead band": p.valve.dead_band_v,
        "bulk modulus": p.cylinder.bulk_modulus_pa, "internal leakage Ci": p.cylinder.internal_leakage_m3_per_s_pa,
    }
