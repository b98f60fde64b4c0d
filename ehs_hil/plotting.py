"""Plots of run results (matplotlib, imported lazily: `pip install ehs-hil[plot]`).

    plot_run(result, "out/step_compensated.png")      # one run, every signal
    plot_paper_figures({("step", "compensated"): r, ...}, "out/paper_figures.png")

Both take `ehs_hil.results.Result` objects, so a simulated run, a CAN run or a decoded
log plot the same way. Figures are drawn on matplotlib's Agg canvas directly (no pyplot,
no global backend switch, safe in threads and under pytest). Trace columns that a result
does not have are skipped; estimates are drawn only where the controller has them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .paper import PAPER_CLAIMS
from .results import VOLT_FACTORS, Result, format_metric, scale_volts

STEP_WINDOW_S = 0.3  # the paper's Figures 1-2 show the first 0.3 s

_COLORS = {
    "setpoint": "0.55",
    "reference": "tab:orange",
    "position": "tab:blue",
    "pid": "tab:green",
    "error_raw": "tab:red",
    "error_ref": "tab:purple",
}


class PlottingUnavailable(RuntimeError):
    """matplotlib is not installed."""


def _figure(width_in: float, height_in: float):
    """A Figure on the Agg canvas (lazy import; clear error when matplotlib is missing)."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise PlottingUnavailable("plotting needs matplotlib: pip install ehs-hil[plot]") from None
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, out_png: str | Path) -> Path:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return out


def _col(result: Result, name: str) -> np.ndarray | None:
    a = result.trace.get(name)
    if a is None:
        return None
    a = np.asarray(a, dtype=float)
    return a if a.size else None


def _present(a: np.ndarray | None) -> bool:
    """A column carries information: some finite value, not all exactly zero."""
    if a is None:
        return False
    fin = a[np.isfinite(a)]
    return fin.size > 0 and bool(np.any(fin != 0.0))


def _varies(a: np.ndarray | None) -> bool:
    if a is None:
        return False
    fin = a[np.isfinite(a)]
    return fin.size > 1 and float(np.max(fin) - np.min(fin)) > 0.0


def _nominals(result: Result) -> dict[str, float]:
    """Nominal friction values for normalising the estimates: from the result's params,
    else the defaults (the paper's values)."""
    from .params import FrictionParams

    fr = dict(vars(FrictionParams()))
    stored = result.params.get("friction") if isinstance(result.params, dict) else None
    if isinstance(stored, dict):
        fr.update({k: v for k, v in stored.items() if isinstance(v, (int, float))})
    s0, s1, s2 = fr["sigma0_n_per_m"], fr["sigma1_ns_per_m"], fr["sigma2_ns_per_m"]
    return {"z": fr["static_n"] / s0, "sigma0": s0, "sigma1": s1, "beta": s1 + s2}


def _sensor_note(result: Result) -> str:
    s = result.params.get("sensors") if isinstance(result.params, dict) else None
    if not isinstance(s, dict):
        return ""
    keys = ("position_quantum_m", "pressure_quantum_pa", "position_noise_std_m", "pressure_noise_std_pa")
    return "ideal sensors" if all(not s.get(k) for k in keys) else "quantised, noisy sensors"


def _length_unit(span_m: float) -> tuple[float, str]:
    """mm for a millimetre step, µm for the 0.1 mm ramp."""
    return (1e3, "mm") if span_m >= 0.5e-3 else (1e6, "µm")


def _key_metrics_text(result: Result) -> str:
    m = result.metrics
    if result.scenario_name == "step":
        names = ("settling_time_s", "overshoot_pct", "rise_time_s", "steady_state_error_m")
        short = ("settling", "overshoot", "rise", "ss error")
    elif result.scenario_name == "ramp":
        names = ("rms_tracking_error_m", "max_tracking_error_m", "stick_slip_events")
        short = ("RMS error", "max error", "stick-slip events")
    else:
        names = ("rms_tracking_error_m", "max_tracking_error_m", "peak_command_v")
        short = ("RMS error", "max error", "peak command")
    parts = []
    for s, n in zip(short, names):
        if n not in m:
            continue
        text = format_metric(n, m.get(n))
        if text == "not settled":
            dur = result.scenario.get("duration_s")
            text = f"not settled within {dur:g} s" if isinstance(dur, (int, float)) else "not settled"
            parts.append(text)
        else:
            dur = result.scenario.get("duration_s")
            v = m.get(n)
            if n == "settling_time_s" and isinstance(dur, (int, float)) and isinstance(v, (int, float)) and v >= 0.98 * dur:
                text += " (end of record)"
            parts.append(f"{s} {text}")
    return ", ".join(parts)


def _describe(result: Result) -> str:
    sc = result.scenario
    if result.scenario_name == "step":
        amp = sc.get("step_amplitude_m")
        what = f"step {amp * 1e3:g} mm" if isinstance(amp, (int, float)) else "step"
    elif result.scenario_name == "ramp":
        rate = sc.get("ramp_rate_m_per_s")
        what = f"ramp {rate * 1e3:g} mm/s" if isinstance(rate, (int, float)) else "ramp"
    else:
        what = f"trajectory {Path(str(sc.get('source', ''))).name}"
    bits = [what, f"{result.controller} controller", result.kind, f"period {result.period_s * 1e3:g} ms"]
    note = _sensor_note(result)
    if note:
        bits.append(note)
    return ", ".join(bits)


def plot_run(result: Result, out_png: str | Path) -> Path:
    """One run, every signal it has, stacked over a common time axis; returns the PNG path.

    Panels: position against the prefiltered reference and the raw setpoint; tracking
    error (µm); valve command (V, mV or µV, with a zoomed inset when the transient dwarfs
    the rest); chamber pressures (MPa); friction, plant truth against the compensator's
    estimate (N); observer states and adapted parameters normalised to their nominal.
    """
    t = _col(result, "time_s")
    x = _col(result, "position_m")
    if t is None or x is None:
        raise ValueError(f"{result.label}: the trace needs time_s and position_m columns to plot")
    sp, ref = _col(result, "setpoint_m"), _col(result, "reference_m")
    x0 = float(x[0])
    span = float(np.nanmax(np.abs((sp if sp is not None else x) - x0)))
    k_len, len_unit = _length_unit(span)

    nom = _nominals(result)
    u = _col(result, "command_v")
    p1, p2 = _col(result, "p1_pa"), _col(result, "p2_pa")
    ff, fe = _col(result, "friction_force_n"), _col(result, "friction_estimate_n")
    zcols = {n: _col(result, n) for n in ("z0_hat_m", "z1_hat_m")}
    pcols = {n: _col(result, n) for n in ("sigma0_hat", "sigma1_hat", "beta_hat")}
    have_z = any(_present(a) for a in zcols.values())
    # The uncompensated controller carries constant nominal values; the PID zeros.
    have_p = any(_varies(a) for a in pcols.values())

    panels = ["position", "error"]
    if u is not None:
        panels.append("command")
    if p1 is not None or p2 is not None:
        panels.append("pressure")
    if _present(ff) or _present(fe):
        panels.append("friction")
    if have_z:
        panels.append("z")
    if have_p:
        panels.append("params")

    fig = _figure(10.0, 1.85 * len(panels) + 1.0)
    axes = fig.subplots(len(panels), 1, sharex=True)
    axes = np.atleast_1d(axes)
    ax_of = dict(zip(panels, axes))

    ax = ax_of["position"]
    if sp is not None:
        ax.plot(t, (sp - x0) * k_len, color=_COLORS["setpoint"], ls="--", lw=1.2, label="raw setpoint")
    if ref is not None:
        ax.plot(t, (ref - x0) * k_len, color=_COLORS["reference"], lw=1.2, label="reference $x_d$ (prefiltered)")
    ax.plot(t, (x - x0) * k_len, color=_COLORS["position"], lw=1.4, label="position $x$")
    ax.set_ylabel(f"position from start\n[{len_unit}]")
    ax.legend(loc="lower right", fontsize=8)

    ax = ax_of["error"]
    if sp is not None:
        ax.plot(t, (x - sp) * 1e6, color=_COLORS["error_raw"], lw=1.0, label="$x$ − raw setpoint")
    if ref is not None:
        ax.plot(t, (x - ref) * 1e6, color=_COLORS["error_ref"], lw=1.0, label="$x - x_d$ (vs reference)")
    ax.axhline(0.0, color="0.7", lw=0.6)
    ax.set_ylabel("tracking error\n[µm]")
    if sp is not None and ref is not None and result.scenario_name == "step":
        # The raw-step error starts at the full amplitude; show the settled part readably.
        tail = t > 0.1 * t[-1]
        e = np.concatenate([(x - sp)[tail], (x - ref)]) * 1e6
        lim = float(np.nanmax(np.abs(e))) * 1.2 or 1.0
        full = float(np.nanmax(np.abs(x - sp))) * 1e6
        if lim < full:
            ax.set_ylim(-lim, lim)
            ax.text(0.01, 0.95, "y axis clipped: the raw-step error starts at the full step", transform=ax.transAxes,
                    fontsize=7, va="top", color="0.35")
    ax.legend(loc="upper right", fontsize=8)

    if "command" in ax_of:
        ax = ax_of["command"]
        peak = float(np.nanmax(np.abs(u))) if np.any(np.isfinite(u)) else 0.0
        _, cu = scale_volts(peak)
        k_u = VOLT_FACTORS[cu]
        ax.plot(t, u * k_u, color="tab:brown", lw=1.0)
        ax.set_ylabel(f"valve command\n[{cu}]")
        # When a transient dwarfs the rest (a step), zoom on the second half in an inset,
        # unless what is left is numerical dust (below 10 nV, far below any valve's resolution).
        half = t >= t[0] + 0.5 * (t[-1] - t[0])
        late = float(np.nanmax(np.abs(u[half]))) if np.any(half) else 0.0
        if peak > 0 and 1e-8 <= late < 0.05 * peak:
            _, iu = scale_volts(late)
            k_i = VOLT_FACTORS[iu]
            ins = ax.inset_axes([0.56, 0.38, 0.42, 0.5])
            ins.plot(t[half], u[half] * k_i, color="tab:brown", lw=0.8)
            ins.set_ylabel(f"[{iu}]", fontsize=7, labelpad=1)
            ins.text(0.01, 0.97, "zoom: second half", transform=ins.transAxes, fontsize=7, va="top", color="0.35")
            ins.tick_params(labelsize=6)
            ins.ticklabel_format(useOffset=False, style="plain", axis="y")
            ins.grid(True, alpha=0.3)

    if "pressure" in ax_of:
        ax = ax_of["pressure"]
        if p1 is not None:
            ax.plot(t, p1 * 1e-6, lw=1.0, label="$p_1$ (cap side)")
        if p2 is not None:
            ax.plot(t, p2 * 1e-6, lw=1.0, label="$p_2$ (rod side)")
        ax.set_ylabel("chamber pressure\n[MPa]")
        ax.ticklabel_format(useOffset=False, axis="y")
        ax.legend(loc="upper right", fontsize=8, ncols=2)

    if "friction" in ax_of:
        ax = ax_of["friction"]
        if _present(ff):
            ax.plot(t, ff, color="tab:gray", lw=1.2, label="friction $F_f$ (plant truth)")
        if _present(fe):
            ax.plot(t, fe, color="tab:red", lw=1.0, ls="--", label=r"estimate $\hat F_f$")
        ax.set_ylabel("friction\n[N]")
        ax.legend(loc="best", fontsize=8)

    if "z" in ax_of:
        ax = ax_of["z"]
        z = _col(result, "z_m")
        if _present(z):
            ax.plot(t, z / nom["z"], color="tab:gray", lw=1.2, label="$z$ (plant truth)")
        for name, label, ls in (("z0_hat_m", r"$\hat z_0$", "-"), ("z1_hat_m", r"$\hat z_1$", "--")):
            if _present(zcols[name]):
                ax.plot(t, zcols[name] / nom["z"], lw=1.0, ls=ls, label=label)
        ax.set_ylabel("bristle state\n" + r"[$F_s/\sigma_0$]")
        ax.legend(loc="best", fontsize=8, ncols=3)

    if "params" in ax_of:
        ax = ax_of["params"]
        curves = []
        for name, label, key in (
            ("sigma0_hat", r"$\hat\sigma_0/\sigma_0$", "sigma0"),
            ("sigma1_hat", r"$\hat\sigma_1/\sigma_1$", "sigma1"),
            ("beta_hat", r"$\hat\beta/(\sigma_1+\sigma_2)$", "beta"),
        ):
            if _present(pcols[name]):
                curves.append((pcols[name] / nom[key] - 1.0, label + " − 1"))
        dev = max((float(np.nanmax(np.abs(c))) for c, _ in curves), default=0.0)
        # Adaptation often moves the estimates by parts per million: say so in the unit.
        k_dev, dev_unit = (1e2, "%") if dev >= 1e-3 else (1e6, "ppm")
        for c, label in curves:
            ax.plot(t, c * k_dev, lw=1.0, label=label)
        ax.axhline(0.0, color="0.7", lw=0.6)
        ax.set_ylabel(f"estimate / nominal − 1\n[{dev_unit}]")
        ax.ticklabel_format(useOffset=False, style="plain", axis="y")
        ax.legend(loc="best", fontsize=8, ncols=3)

    for a in axes:
        a.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(float(t[0]), float(t[-1]))
    fig.suptitle(f"{_describe(result)}\n{_key_metrics_text(result)}", fontsize=10)
    return _save(fig, out_png)


def _normalise_keys(results_by_key: Mapping[Any, Result]) -> dict[tuple[str, str], Result]:
    out: dict[tuple[str, str], Result] = {}
    for key, res in results_by_key.items():
        if isinstance(key, str):
            key = tuple(key.replace("/", " ").split())
        out.setdefault((str(key[0]), str(key[1])), res)
    return out


def _paper_text(scenario: str, controller: str) -> str:
    claims = PAPER_CLAIMS.get(scenario, {}).get(controller, {})
    if scenario == "step":
        parts = [
            f"{s} ≈ {format_metric(n, claims[n])}"
            for s, n in (("settling", "settling_time_s"), ("overshoot", "overshoot_pct"), ("rise", "rise_time_s"))
            if n in claims
        ]
        return "paper: " + ", ".join(parts)
    return f"paper: {claims.get('stick_slip_events', '–')}"


def plot_paper_figures(results_by_key: Mapping[Any, Result], out_png: str | Path) -> Path:
    """The paper's Figures 1-4 side by side, from our runs (2 x 2).

    Keys are (scenario, controller) tuples or 'step/compensated' strings. Top row: step
    without and with compensation, position in mm over the first 0.3 s, a PID result
    ('step', 'pid') overlaid if given. Bottom row: the 0.01 mm/s ramp, position in µm,
    with its tracking error (µm) in a strip below (a 1 µm error is invisible on a 100 µm
    axis). Each panel states our metrics next to the paper's. A missing run leaves its
    panel with a note.
    """
    res = _normalise_keys(results_by_key)
    fig = _figure(13.0, 9.6)
    gs = fig.add_gridspec(3, 2, height_ratios=[3.0, 2.3, 1.0])
    layout = (
        ("step", "uncompensated", "Fig. 1: step, without compensation", gs[0, 0]),
        ("step", "compensated", "Fig. 2: step, with compensation", gs[0, 1]),
        ("ramp", "uncompensated", "Fig. 3: 0.01 mm/s ramp, without compensation", gs[1, 0]),
        ("ramp", "compensated", "Fig. 4: 0.01 mm/s ramp, with compensation", gs[1, 1]),
    )
    pid = res.get(("step", "pid"))
    notes: list[str] = []
    ramp_err_axes = []
    for col, (scen, ctl, title, cell) in enumerate(layout):
        ax = fig.add_subplot(cell)
        ax.set_title(title, fontsize=10)
        ax.grid(True, alpha=0.3)
        ax_err = None
        if scen == "ramp":
            ax_err = fig.add_subplot(gs[2, col % 2], sharex=ax)
            ax_err.grid(True, alpha=0.3)
            ax_err.set_xlabel("time [s]")
            ax_err.set_ylabel("error $x$ − setpoint\n[µm]")
            ax.tick_params(labelbottom=False)
        else:
            ax.set_xlabel("time [s]")
        unit = "mm" if scen == "step" else "µm"
        ax.set_ylabel(f"position from start [{unit}]")
        r = res.get((scen, ctl))
        if r is None or _col(r, "time_s") is None or _col(r, "position_m") is None:
            ax.text(0.5, 0.5, f"no {scen} / {ctl} result", ha="center", va="center", transform=ax.transAxes, color="0.4")
            for a in (ax, ax_err):
                if a is not None:
                    a.set_xticks([])
                    a.set_yticks([])
            continue
        if not notes:
            notes += [_sensor_note(r), f"period {r.period_s * 1e3:g} ms"]
        t, x = _col(r, "time_s"), _col(r, "position_m")
        sp, ref = _col(r, "setpoint_m"), _col(r, "reference_m")
        x0 = float(x[0])
        k = 1e3 if scen == "step" else 1e6
        sel = t <= t[0] + STEP_WINDOW_S if scen == "step" else np.ones_like(t, dtype=bool)
        if sp is not None:
            ax.plot(t[sel], (sp[sel] - x0) * k, color=_COLORS["setpoint"], ls="--", lw=1.2, label="raw setpoint")
        if ref is not None:
            ax.plot(t[sel], (ref[sel] - x0) * k, color=_COLORS["reference"], lw=1.0, label="reference $x_d$")
        ax.plot(t[sel], (x[sel] - x0) * k, color=_COLORS["position"], lw=1.5, label=f"position, {ctl}")
        ours = "ours: " + _key_metrics_text(r)
        if scen == "step" and pid is not None and _col(pid, "position_m") is not None:
            tp, xp = _col(pid, "time_s"), _col(pid, "position_m")
            psel = tp <= tp[0] + STEP_WINDOW_S
            ax.plot(tp[psel], (xp[psel] - xp[0]) * k, color=_COLORS["pid"], lw=1.0, ls="-.", label="position, PID")
            ours += "\nPID: " + _key_metrics_text(pid)
        if scen == "step":
            # Head room above the response for the annotation box.
            top = float(np.nanmax((x[sel] - x0) * k))
            if sp is not None:
                top = max(top, float(np.nanmax((sp[sel] - x0) * k)))
            ax.set_ylim(-0.05 * top, 1.5 * top)
        if ax_err is not None and sp is not None:
            ax_err.plot(t, (x - sp) * 1e6, color=_COLORS["error_raw"], lw=0.9)
            ax_err.axhline(0.0, color="0.6", lw=0.6)
            ramp_err_axes.append(ax_err)
        ax.legend(loc="lower right", fontsize=8)
        ax.set_xlim(float(t[sel][0]), float(t[sel][-1]))
        text = f"{ours}\n{_paper_text(scen, ctl)}"
        ax.text(0.02, 0.97, text, transform=ax.transAxes, va="top", fontsize=7.5,
                bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
    # One error scale for both ramp strips, so the two runs compare at a glance.
    if len(ramp_err_axes) == 2:
        lims = [a.get_ylim() for a in ramp_err_axes]
        lo, hi = min(l[0] for l in lims), max(l[1] for l in lims)
        for a in ramp_err_axes:
            a.set_ylim(lo, hi)
    sub = ", ".join(n for n in notes if n)
    fig.suptitle("The paper's Figures 1-4 from our plant and controller" + (f" ({sub})" if sub else ""), fontsize=11)
    return _save(fig, out_png)
