"""Plots of run results (matplotlib, imported lazily: `pip install ehs-hil[plot]`).

    plot_run(result, "out/step_compensated.png")      # one run, every signal
    plot_paper_figures({("step", "compensated"): r, ...}, "out/paper_figures.png")

Both take `ehs_hil.report.results.Result` objects, so a simulated run, a CAN run or a decoded
log plot the same way; `run_figure` and `paper_figure` return the Figure unsaved (the
tests inspect its artists). Figures are drawn on matplotlib's Agg canvas directly (no
pyplot, no global backend switch, safe in threads and under pytest). Trace columns that a
result does not have are skipped; estimates are drawn only where the controller has them.

Rules every figure keeps: legends sit outside the axes, right of the data, so they never
cover a trace; the raw setpoint and the reference are drawn above the position (dashed,
so the position shows through); units are fixed per quantity and scenario
(`results.metric_unit`); the sensor label is `results.sensor_label` of the result drawn;
the paper's numbers are markers on our curves (gid "paper-...") next to ours ("ours-...").
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..metrics import SETTLING_BAND
from .paper import PAPER_CLAIMS, agrees, presliding_note
from .results import COMMAND_UNIT, VOLT_FACTORS, Result, format_metric, scale_volts, sensor_label

STEP_WINDOW_S = 0.3  # the paper's Figures 1-2 show the first 0.3 s: our window is at least that
# z-order: the position under the setpoint lines (dashed), markers on top
Z_POSITION, Z_REFERENCE, Z_SETPOINT, Z_MARKER = 2.0, 2.5, 3.0, 4.0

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


def legend_outside(ax, **kwargs):
    """A legend right of the axes, outside the data area (constrained layout makes room)."""
    kwargs.setdefault("fontsize", 8)
    return ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)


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
    from ..physics.params import FrictionParams

    fr = dict(vars(FrictionParams()))
    stored = result.params.get("friction") if isinstance(result.params, dict) else None
    if isinstance(stored, dict):
        fr.update({k: v for k, v in stored.items() if isinstance(v, (int, float))})
    s0, s1, s2 = fr["sigma0_n_per_m"], fr["sigma1_ns_per_m"], fr["sigma2_ns_per_m"]
    return {"z": fr["static_n"] / s0, "sigma0": s0, "sigma1": s1, "beta": s1 + s2}


def _sensor_note(result: Result) -> str:
    return sensor_label(result)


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
        text = format_metric(n, m.get(n), result.scenario_name)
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
    error (µm); valve command (V for a step, mV for a ramp, with a zoomed inset when the
    transient dwarfs the rest); chamber pressures (MPa); friction, plant truth against the
    compensator's estimate (N); observer states and adapted parameters normalised to
    their nominal.
    """
    return _save(run_figure(result), out_png)


def run_figure(result: Result):
    """The Figure of `plot_run`, not saved."""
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

    fig = _figure(12.0, 1.85 * len(panels) + 1.0)
    axes = fig.subplots(len(panels), 1, sharex=True)
    axes = np.atleast_1d(axes)
    ax_of = dict(zip(panels, axes))

    ax = ax_of["position"]
    ax.plot(t, (x - x0) * k_len, color=_COLORS["position"], lw=1.6, label="position $x$", zorder=Z_POSITION)
    if ref is not None:
        ax.plot(t, (ref - x0) * k_len, color=_COLORS["reference"], lw=1.1, ls=(0, (5, 2)),
                label="reference $x_d$ (prefiltered)", zorder=Z_REFERENCE)
    if sp is not None:
        ax.plot(t, (sp - x0) * k_len, color="0.25", ls=(0, (2, 2)), lw=1.1, label="raw setpoint", zorder=Z_SETPOINT)
    ax.set_ylabel(f"position from start\n[{len_unit}]")
    legend_outside(ax)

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
            ax.set_title("y axis clipped: the raw-step error starts at the full step", fontsize=7, loc="left",
                         color="0.35")
    legend_outside(ax)

    if "command" in ax_of:
        ax = ax_of["command"]
        peak = float(np.nanmax(np.abs(u))) if np.any(np.isfinite(u)) else 0.0
        cu = COMMAND_UNIT.get(result.scenario_name) or scale_volts(peak)[1]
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
        legend_outside(ax)

    if "friction" in ax_of:
        ax = ax_of["friction"]
        if _present(ff):
            ax.plot(t, ff, color="tab:gray", lw=1.2, label="friction $F_f$ (plant truth)")
        if _present(fe):
            ax.plot(t, fe, color="tab:red", lw=1.0, ls="--", label=r"estimate $\hat F_f$")
        ax.set_ylabel("friction\n[N]")
        legend_outside(ax)

    if "z" in ax_of:
        ax = ax_of["z"]
        z = _col(result, "z_m")
        if _present(z):
            ax.plot(t, z / nom["z"], color="tab:gray", lw=1.2, label="$z$ (plant truth)")
        for name, label, ls in (("z0_hat_m", r"$\hat z_0$", "-"), ("z1_hat_m", r"$\hat z_1$", "--")):
            if _present(zcols[name]):
                ax.plot(t, zcols[name] / nom["z"], lw=1.0, ls=ls, label=label)
        ax.set_ylabel("bristle state\n" + r"[$F_s/\sigma_0$]")
        legend_outside(ax)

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
        legend_outside(ax)

    for a in axes:
        a.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(float(t[0]), float(t[-1]))
    fig.suptitle(f"{_describe(result)}\n{_key_metrics_text(result)}", fontsize=10)
    return fig


def _normalise_keys(results_by_key: Mapping[Any, Result]) -> dict[tuple[str, str], Result]:
    out: dict[tuple[str, str], Result] = {}
    for key, res in results_by_key.items():
        if isinstance(key, str):
            key = tuple(key.replace("/", " ").split())
        out.setdefault((str(key[0]), str(key[1])), res)
    return out


def step_window_s(results: list[Result]) -> float:
    """Time shown in the step panels: at least the paper's 0.3 s, and long enough that every
    curve drawn has settled (1.25 x the latest 2 % settling time); the whole record when one
    of them never settles (the PID settles at 0.45 s: its panel must not end at 0.3 s)."""
    ends, settle = [], []
    for r in results:
        t = _col(r, "time_s")
        if t is None:
            continue
        ends.append(float(t[-1] - t[0]))
        v = r.metrics.get("settling_time_s")
        settle.append(float(v) if isinstance(v, (int, float)) and np.isfinite(v) else np.inf)
    if not ends:
        return STEP_WINDOW_S
    want = max(STEP_WINDOW_S, 1.25 * max(settle))
    return min(max(ends), want)


def _peak(t: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    i = int(np.nanargmax(y))
    return float(t[i]), float(y[i])


def _step_markers(ax, r: Result, t, y, amp: float, ctl: str, window_end: float) -> None:
    """The paper's settling time and overshoot as markers on our step panel, ours next to
    them: agreement or disagreement is where the two sit."""
    claims = PAPER_CLAIMS.get("step", {}).get(ctl, {})
    t0 = float(t[0])
    ax.axhspan(amp * (1 - SETTLING_BAND), amp * (1 + SETTLING_BAND), color="0.85", alpha=0.6, lw=0, zorder=1,
               label="2 % band")
    ts = claims.get("settling_time_s")
    if isinstance(ts, (int, float)):
        ax.plot([t0 + ts], [amp], marker="|", ms=22, mew=2.5, color="black", ls="none", zorder=Z_MARKER,
                gid="paper-settling", label=f"paper: settled\n≈ {ts:g} s")
    ov = claims.get("overshoot_pct")
    if isinstance(ov, (int, float)):
        level = amp * (1 + ov / 100.0)
        ax.plot([t0, t0 + window_end], [level, level], color="black", ls=":", lw=1.2, zorder=Z_MARKER,
                gid="paper-overshoot", label=f"paper: peak,\n{ov:g} % overshoot")
    m = r.metrics
    ours_ts = m.get("settling_time_s")
    if isinstance(ours_ts, (int, float)) and np.isfinite(ours_ts):
        k = int(np.searchsorted(t, t0 + ours_ts))
        k = min(k, len(t) - 1)
        ax.plot([t[k]], [y[k]], marker="o", ms=7, mfc="none", mew=1.8, color=_COLORS["position"], ls="none",
                zorder=Z_MARKER, gid="ours-settling", label=f"ours: settled\n{ours_ts:.3g} s")
    else:
        ax.plot([], [], marker="o", mfc="none", color=_COLORS["position"], ls="none", gid="ours-settling",
                label="ours: not settled\n(2 %) in the record")
    tp, yp = _peak(t, y)
    ours_ov = m.get("overshoot_pct")
    ov_text = f"{ours_ov:.2g} %" if isinstance(ours_ov, (int, float)) and np.isfinite(ours_ov) else "n/a"
    ax.plot([tp], [yp], marker="^", ms=8, color=_COLORS["position"], ls="none", zorder=Z_MARKER,
            gid="ours-peak", label=f"ours: peak,\n{ov_text} overshoot")


def plot_paper_figures(results_by_key: Mapping[Any, Result], out_png: str | Path) -> Path:
    """The paper's Figures 1-4 side by side, from our runs (2 x 2), saved as a PNG.

    Keys are (scenario, controller) tuples or 'step/compensated' strings. Top row: step
    without and with compensation, position in mm, a PID result ('step', 'pid') overlaid
    if given, over `step_window_s` (at least the paper's 0.3 s, until every curve has
    settled); the paper's settling time and overshoot are markers on the panel, ours
    beside them, the 2 % band shaded. Bottom row: the 0.01 mm/s ramp, position in µm,
    with its tracking error (µm) in a strip below (a 1 µm error is invisible on a 100 µm
    axis); the paper's qualitative claim and our count in the title. Legends right of each
    panel. A missing run leaves its panel with a note.
    """
    return _save(paper_figure(results_by_key), out_png)


def paper_figure(results_by_key: Mapping[Any, Result]):
    """The Figure of `plot_paper_figures`, not saved."""
    res = _normalise_keys(results_by_key)
    fig = _figure(16.0, 10.0)
    gs = fig.add_gridspec(3, 2, height_ratios=[3.0, 2.3, 1.0])
    layout = (
        ("step", "uncompensated", "Fig. 1: step, without compensation", gs[0, 0]),
        ("step", "compensated", "Fig. 2: step, with compensation", gs[0, 1]),
        ("ramp", "uncompensated", "Fig. 3: 0.01 mm/s ramp, without compensation", gs[1, 0]),
        ("ramp", "compensated", "Fig. 4: 0.01 mm/s ramp, with compensation", gs[1, 1]),
    )
    pid = res.get(("step", "pid"))
    steps = [r for (sc, _c), r in res.items() if sc == "step"]
    window = step_window_s(steps)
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
        label = _sensor_note(r)
        if label not in notes:
            notes.append(label)
        t, x = _col(r, "time_s"), _col(r, "position_m")
        sp, ref = _col(r, "setpoint_m"), _col(r, "reference_m")
        x0 = float(x[0])
        k = 1e3 if scen == "step" else 1e6
        sel = t <= t[0] + window + 1e-12 if scen == "step" else np.ones_like(t, dtype=bool)
        ours = _key_metrics_text(r)
        ax.plot(t[sel], (x[sel] - x0) * k, color=_COLORS["position"], lw=1.7, zorder=Z_POSITION,
                label=f"position,\n{ctl}")
        if ref is not None:
            ax.plot(t[sel], (ref[sel] - x0) * k, color=_COLORS["reference"], lw=1.0, ls=(0, (5, 2)),
                    zorder=Z_REFERENCE, label="reference $x_d$")
        if sp is not None:
            ax.plot(t[sel], (sp[sel] - x0) * k, color="0.25", ls=(0, (2, 2)), lw=1.1, zorder=Z_SETPOINT,
                    label="raw setpoint")
        if scen == "step" and pid is not None and _col(pid, "position_m") is not None:
            tp, xp = _col(pid, "time_s"), _col(pid, "position_m")
            psel = tp <= tp[0] + window + 1e-12
            ax.plot(tp[psel], (xp[psel] - xp[0]) * k, color=_COLORS["pid"], lw=1.0, ls="-.", zorder=Z_POSITION,
                    label="position, PID")
        if scen == "step":
            amp = r.scenario.get("step_amplitude_m")
            amp_k = float(amp) * k if isinstance(amp, (int, float)) else float(np.nanmax((x[sel] - x0) * k))
            _step_markers(ax, r, t[sel], (x[sel] - x0) * k, amp_k, ctl, window)
            ov = PAPER_CLAIMS.get("step", {}).get(ctl, {}).get("overshoot_pct", 0.0)
            top = max(float(np.nanmax((x[sel] - x0) * k)), amp_k * (1 + float(ov) / 100.0))
            ax.set_ylim(-0.05 * top, 1.12 * top)
            lines = [f"ours: {ours}"] + ([f"PID: {_key_metrics_text(pid)}"] if pid is not None else [])
            ax.set_title(title + "\n" + "\n".join(textwrap.fill(ln, 80) for ln in lines), fontsize=8.5)
        else:
            claim = PAPER_CLAIMS.get("ramp", {}).get(ctl, {}).get("stick_slip_events", "–")
            text = f"paper: {claim}; ours: {ours}"
            if agrees("stick_slip_events", r.metrics.get("stick_slip_events"), claim) is False:
                text += f" ({presliding_note(r.params, r.scenario)})"
            ax.set_title(f"{title}\n" + textwrap.fill(text, 95), fontsize=8.5)
        if ax_err is not None and sp is not None:
            ax_err.plot(t, (x - sp) * 1e6, color=_COLORS["error_raw"], lw=0.9, label="$x$ − setpoint")
            ax_err.axhline(0.0, color="0.6", lw=0.6)
            ramp_err_axes.append(ax_err)
        legend_outside(ax)
        ax.set_xlim(float(t[sel][0]), float(t[sel][-1]))
    # One error scale for both ramp strips, so the two runs compare at a glance.
    if len(ramp_err_axes) == 2:
        lims = [a.get_ylim() for a in ramp_err_axes]
        lo, hi = min(l[0] for l in lims), max(l[1] for l in lims)
        for a in ramp_err_axes:
            a.set_ylim(lo, hi)
    period = next((f"period {r.period_s * 1e3:g} ms" for r in res.values()), "")
    sub = "; ".join(n for n in [*notes, period] if n)
    fig.suptitle("The paper's Figures 1-4 from our plant and controller" + (f" ({sub})" if sub else "")
                 + "\nblack: the paper's numbers as markers; blue: ours", fontsize=11)
    return fig
