"""What the seed paper claims, as data: the one place `report` and the plots take it from.

Cheng & Wang, "Analysis and Compensation for Friction in Electro-hydraulic Servo System",
CECNet 2011, Figures 1-4 (read off the figures and the text; the numbers are the paper's
"about" values). The paper's own parameter list cannot reproduce them exactly, so the
report shows them side by side with what our plant and controller do, never as a target
the code is tuned to, and `explain` says for each row where and why we differ.

PAPER_CLAIMS[scenario][controller][metric] is a number in the metric's SI unit (the names
of ehs_hil.metrics) or, where the paper is only qualitative, a string.
"""

from __future__ import annotations

PAPER_SOURCE = "Cheng & Wang, CECNet 2011, Figures 1-4"

PAPER_CLAIMS: dict[str, dict[str, dict[str, float | str]]] = {
    "step": {
        "uncompensated": {
            "settling_time_s": 0.18,  # Fig. 1: "settles in about 0.18 s"
            "overshoot_pct": 13.5,  # Fig. 1: "about 13.5 %"
            "rise_time_s": 0.02,  # Figs. 1-2: "about 0.02 s in both"
        },
        "compensated": {
            "settling_time_s": 0.04,  # Fig. 2
            "overshoot_pct": 8.0,  # Fig. 2
            "rise_time_s": 0.02,  # Figs. 1-2
        },
    },
    "ramp": {
        # 0.01 mm/s ramp; the paper gives no number, only the shape of Figures 3-4.
        "uncompensated": {"stick_slip_events": "stick-slip"},  # Fig. 3
        "compensated": {"stick_slip_events": "smooth"},  # Fig. 4
    },
}

PAPER_NOTES = {
    "step": "unit step (we read it as 1 mm); the paper does not say how it measures rise or settling time",
    "ramp": "0.01 mm/s ramp; qualitative only: stick-slip without compensation, smooth with it",
}


def paper_value(scenario: str, controller: str, metric: str) -> float | str | None:
    """The paper's claim for one metric, or None where the paper says nothing."""
    return PAPER_CLAIMS.get(scenario, {}).get(controller, {}).get(metric)


# --- where we agree with the paper, and why not where we do not -----------------------------

AGREE_RELATIVE = 0.3  # a time within 30 % of the paper's "about" value agrees
AGREE_OVERSHOOT_POINTS = 2.0  # an overshoot within 2 percentage points agrees


def _num(v) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v)


def _get(params: dict | None, section: str, key: str) -> float | None:
    if not isinstance(params, dict) or not isinstance(params.get(section), dict):
        return None
    return _num(params[section].get(key))


def agrees(metric: str, ours, paper) -> bool | None:
    """Does our value agree with the paper's claim? None where either is missing."""
    if isinstance(paper, str):
        n = _num(ours)
        if n is None:
            return None
        return (n > 0) == (paper == "stick-slip")
    o, p = _num(ours), _num(paper)
    if p is None or o is None or o != o:  # NaN: not settled
        return None if p is None else False
    if metric == "overshoot_pct":
        return abs(o - p) <= AGREE_OVERSHOOT_POINTS
    return abs(o - p) <= AGREE_RELATIVE * abs(p)


def _why_overshoot(params: dict | None) -> str:
    k, h = _get(params, "controller", "k_per_s"), _get(params, "controller", "h_ns_per_m")
    m = _get(params, "cylinder", "mass_kg")
    wp, order = _get(params, "controller", "prefilter_rad_per_s"), _get(params, "controller", "prefilter_order")
    ours = (f"our reference is prefiltered (order {order:g}, {wp:g} rad/s) and our error dynamics have a double "
            f"pole at -k = -{k:g} 1/s (h = m*k = {h:g} N s/m), a design without overshoot"
            if None not in (k, h, wp, order) else "our reference is prefiltered and our error dynamics critically damped")
    theirs = (f"the paper steps the raw reference with k = 50, h = 100, and its own numbers cannot give its "
              f"figures (m/h = {m / 100:.2g} s against its 0.18 s settling)" if m else
              "the paper steps the raw reference, and its own parameter list cannot give its figures")
    claims = [PAPER_CLAIMS["step"][c]["overshoot_pct"] for c in ("uncompensated", "compensated")]
    return f"{ours}; {theirs}, so its {claims[0]:g} % / {claims[1]:g} % cannot be reproduced from it"


def _why_not_settled(params: dict | None, sse_m) -> str:
    k, h = _get(params, "controller", "k_per_s"), _get(params, "controller", "h_ns_per_m")
    e = _num(sse_m)
    if k is None or h is None or e is None:
        return "without compensation nothing integrates the friction left at rest"
    stiffness = k * h
    return (f"the uncompensated law has no integral action: the friction left at rest is balanced by the error "
            f"alone, e = Ff/(k*h); our steady-state error {e * 1e6:.3g} µm times k*h = {stiffness:.3g} N/m is "
            f"{abs(e) * stiffness:.3g} N of friction, and |e| is {'outside' if abs(e) > 0.02e-3 else 'near'} "
            f"the 2 % band of a 1 mm step (20 µm)")


def _why_no_stick_slip(params: dict | None, scenario: dict | None) -> str:
    fs, s0 = _get(params, "friction", "static_n"), _get(params, "friction", "sigma0_n_per_m")
    rate = _num((scenario or {}).get("ramp_rate_m_per_s"))
    dur = _num((scenario or {}).get("duration_s"))
    if fs is None or s0 is None:
        return "the bristles of the friction model never break away on so slow and short a ramp"
    travel = rate * dur if rate is not None and dur is not None else None
    text = (f"the paper's friction set cannot stick-slip on its own ramp: the presliding range "
            f"Fs/sigma0 = {fs:g} N / {s0:g} N/m = {fs / s0 * 1e3:.3g} mm")
    if travel:
        text += (f" is {fs / s0 / travel:.3g} times the ramp's {travel * 1e3:.3g} mm travel, so the bristles never "
                 "break away and friction stays a presliding spring (the uncompensated error is its deflection)")
    return text


def explain(scenario: str, metric: str, ours: dict, params: dict | None = None,
            scenario_doc: dict | None = None, context: dict | None = None) -> str:
    """The notes column of a report row (pure): for each controller the paper has a claim
    for, whether our value agrees and, where not, why. `ours`: controller -> our value (SI);
    `params`, `scenario_doc`: of our runs (for the numbers in the reasons); `context`:
    other metrics of the same runs ("steady_state_error_m" of the uncompensated step)."""
    context = context or {}
    if metric in ("rms_error_vs_reference_m", "max_error_vs_reference_m"):
        return ("against the prefiltered reference x_d the law follows; against the raw step the max is the "
                "step size for every law and the RMS is the step's own rise (both in report.json)")
    if metric in ("rms_tracking_error_m", "max_tracking_error_m") and scenario == "ramp":
        return "after the first second (break-away); the paper gives no number"
    claims = PAPER_CLAIMS.get(scenario, {})
    parts: list[str] = []
    reasons: list[str] = []
    for ctl in ("uncompensated", "compensated"):
        paper = claims.get(ctl, {}).get(metric)
        if paper is None or ctl not in ours:
            continue
        ok = agrees(metric, ours[ctl], paper)
        if ok is None:
            continue
        o = _num(ours[ctl])
        shown = ("not settled" if o is not None and o != o else
                 (f"{int(o)} events" if metric == "stick_slip_events" else f"{o:.3g}"))
        shown_paper = paper if isinstance(paper, str) else f"≈ {paper:g}"
        parts.append(f"{ctl} {'agrees' if ok else 'differs'} ({shown} vs paper {shown_paper})")
        if ok:
            continue
        if metric == "overshoot_pct":
            reason = _why_overshoot(params)
        elif metric == "settling_time_s" and o is not None and o != o:
            reason = _why_not_settled(params, context.get("steady_state_error_m"))
        elif metric == "settling_time_s":
            reason = ("our law is tuned faster than the paper's (k, h in docs/controller.md)" if o < paper
                      else "slower than the paper's figure")
        elif metric == "stick_slip_events" and paper == "stick-slip":
            reason = _why_no_stick_slip(params, scenario_doc)
        elif metric == "stick_slip_events":
            reason = "stop-go events where the paper shows smooth motion: see the run's plot"
        else:
            reason = ""
        if reason and reason not in reasons:
            reasons.append(reason)
    if not parts:
        return ""
    return "; ".join(parts) + (": " + "; ".join(reasons) if reasons else "")


def presliding_note(params: dict | None, scenario: dict | None) -> str:
    """'presliding range Fs/sigma0 = 3.75 mm, 37.5 x the 0.1 mm travel: no break-away' (short, for a title)."""
    fs, s0 = _get(params, "friction", "static_n"), _get(params, "friction", "sigma0_n_per_m")
    rate, dur = _num((scenario or {}).get("ramp_rate_m_per_s")), _num((scenario or {}).get("duration_s"))
    if fs is None or s0 is None or not s0:
        return "see the report's notes"
    text = f"presliding range Fs/σ0 = {fs / s0 * 1e3:.3g} mm"
    if rate and dur:
        text += f", {fs / s0 / (rate * dur):.3g} x the {rate * dur * 1e3:.3g} mm travel: no break-away"
    return text
