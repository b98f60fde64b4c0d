"""The report: the paper's claims side by side with our runs (`ehs-hil report`, `demo`).

`build_report(results, out_dir)` does the work and does not care where a Result came from
(an in-process simulation, a CAN run, a decoded log): it writes `paper_figures.png`, one
plot per run, `report.md` and `report.json`, and returns the report as a dict;
`render_text(report)` gives the table the command prints.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterable

from ..metrics import json_safe
from .paper import PAPER_CLAIMS, PAPER_NOTES, PAPER_SOURCE, explain
from .results import (METRIC_DISPLAY, Result, derived_metrics, format_number, from_simulation, metric_unit, save_result,
                      sensor_label, trace_path_for)
from ..provenance import utc_now_iso
from ..physics.params import SystemParams

REPORT_SCHEMA = "ehs-hil/report/1"
DEFAULT_OUT_DIR = "out/report"
DEFAULT_SCENARIOS = ("step", "ramp")

# Rows of the table, in order: (scenario, metric). A section appears when some run has it.
ROWS: tuple[tuple[str, str], ...] = (
    ("step", "settling_time_s"),
    ("step", "overshoot_pct"),
    ("step", "rise_time_s"),
    ("step", "steady_state_error_m"),
    ("step", "rms_error_vs_reference_m"),  # results.derived_metrics: against the raw step both
    ("step", "max_error_vs_reference_m"),  # are the step itself (report.json keeps those)
    ("step", "peak_command_v"),
    ("step", "rms_command_v"),
    ("ramp", "rms_tracking_error_m"),
    ("ramp", "max_tracking_error_m"),
    ("ramp", "stick_slip_events"),
    ("ramp", "peak_command_v"),
    ("ramp", "rms_command_v"),
    ("trajectory", "rms_tracking_error_m"),
    ("trajectory", "max_tracking_error_m"),
    ("trajectory", "peak_command_v"),
    ("trajectory", "rms_command_v"),
)
ROW_NOTES = {
    ("ramp", "rms_tracking_error_m"): "break-away excluded",
    ("ramp", "max_tracking_error_m"): "break-away excluded",
}
PAPER_COLUMNS = ("uncompensated", "compensated")  # the paper has no PID


# --- building the report (no argparse, no printing) -----------------------------------


def _column_name(res: Result) -> str:
    name = f"ours {res.controller}"
    return name if res.kind == "simulate" else f"{name} (CAN)"


def assign_columns(results: Iterable[Result]) -> list[tuple[str, list[Result]]]:
    """Group runs into columns 'ours <controller>' (one step and one ramp run each); a second
    run of the same scenario and controller opens a column '... #2'. Ordered uncompensated,
    compensated, pid, then the rest."""
    columns: dict[str, dict[str, Result]] = {}
    controller_of: dict[str, str] = {}
    for res in results:
        base = _column_name(res)
        name, n = base, 1
        while name in columns and res.scenario_name in columns[name]:
            n += 1
            name = f"{base} #{n}"
        columns.setdefault(name, {})[res.scenario_name] = res
        controller_of[name] = res.controller
    rank = {"uncompensated": 0, "compensated": 1, "pid": 2}
    ordered = sorted(columns, key=lambda c: rank.get(controller_of[c], len(rank)))  # stable
    return [(name, list(columns[name].values())) for name in ordered]


def _cell(metric: str, value: Any, factor: float, duration_s: Any = None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        if metric == "settling_time_s":
            return f"> {duration_s:g} (not settled)" if isinstance(duration_s, (int, float)) else "not settled"
        return "n/a"
    if isinstance(value, str):
        return value
    if metric == "settling_time_s" and isinstance(duration_s, (int, float)) and value >= 0.98 * duration_s:
        return f"{format_number(float(value))} (end of record)"
    if metric == "stick_slip_events":
        return f"{int(value)} ({'stick-slip' if value > 0 else 'smooth'})"
    return format_number(float(value) * factor)


def build_table(results: list[Result]) -> dict:
    """The comparison table as plain data: columns, and rows with SI values and display text."""
    cols = assign_columns(results)
    col_names = [f"paper {c}" for c in PAPER_COLUMNS] + [name for name, _ in cols]
    present = {r.scenario_name for r in results}
    metrics_of = {id(r): {**r.metrics, **derived_metrics(r)} for r in results}
    rows = []
    for scenario, metric in ROWS:
        if scenario not in present:
            continue
        ours: dict[str, tuple[Any, Any]] = {}
        by_controller: dict[str, Any] = {}
        first_run = {}
        for name, runs in cols:
            run = next((r for r in runs if r.scenario_name == scenario), None)
            if run is not None and metric in metrics_of[id(run)]:
                ours[name] = (metrics_of[id(run)][metric], run.scenario.get("duration_s"))
                if run.controller not in by_controller:
                    by_controller[run.controller] = metrics_of[id(run)][metric]
                    first_run[run.controller] = run
        if not ours:
            continue
        paper = {f"paper {c}": PAPER_CLAIMS.get(scenario, {}).get(c, {}).get(metric) for c in PAPER_COLUMNS}
        unit, factor = metric_unit(scenario, metric)
        ref_run = first_run.get("uncompensated") or next(iter(first_run.values()))
        unc = first_run.get("uncompensated")
        note_text = explain(scenario, metric, by_controller, ref_run.params, ref_run.scenario,
                            {"steady_state_error_m": unc.metrics.get("steady_state_error_m") if unc else None})
        label = METRIC_DISPLAY.get(metric, (metric, "", 1.0))[0]
        note = ROW_NOTES.get((scenario, metric))
        display: dict[str, str] = {}
        for name in col_names:
            if name in paper:
                v = paper[name]
                display[name] = "–" if v is None else (v if isinstance(v, str) else f"≈ {format_number(v * factor)}")
            elif name in ours:
                display[name] = _cell(metric, ours[name][0], factor, ours[name][1])
            else:
                display[name] = "–"
        rows.append(
            {
                "scenario": scenario,
                "metric": metric,
                "label": f"{scenario}: {label}" + (f" ({note})" if note else ""),
                "unit": unit,
                "values_si": {**{k: v for k, v in paper.items()}, **{k: v for k, (v, _) in ours.items()}},
                "display": display,
                "note": note_text,
            }
        )
    return {"columns": col_names, "rows": rows, "runs_by_column": {name: [r.label for r in runs] for name, runs in cols}}


def render_text(report: dict) -> str:
    """Fixed-width text table of a report (what the command prints)."""
    table = report["table"]
    cols = table["columns"]
    head = ["metric", "unit", *cols, "notes"]
    notes: list[str] = []
    body = []
    for r in table["rows"]:
        ref = ""
        if r.get("note"):
            if r["note"] not in notes:
                notes.append(r["note"])
            ref = f"[{notes.index(r['note']) + 1}]"
        body.append([r["label"], r["unit"], *(r["display"][c] for c in cols), ref])
    widths = [max(len(str(row[i])) for row in [head, *body]) for i in range(len(head))]
    lines = ["  ".join(str(h).ljust(w) for h, w in zip(head, widths)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    for row in body:
        lines.append("  ".join(str(v).ljust(w) if i < 2 or i == len(row) - 1 else str(v).rjust(w)
                               for i, (v, w) in enumerate(zip(row, widths))).rstrip())
    if notes:
        lines.append("")
        lines += [f"[{i}] {text}" for i, text in enumerate(notes, 1)]
    return "\n".join(lines)


def render_markdown(report: dict) -> str:
    table = report["table"]
    cols = table["columns"]
    out = [
        "# ehs-hil report",
        "",
        f"Created {report['created_utc']}. Paper: {PAPER_SOURCE}. Our runs: "
        + ", ".join(f"{r['label']} ({r['kind']})" for r in report["runs"])
        + ".",
        "",
        "| metric | unit | " + " | ".join(cols) + " | notes |",
        "|---|---|" + "---:|" * len(cols) + "---|",
    ]
    def md(text: str) -> str:
        return str(text).replace("|", "\\|")

    for r in table["rows"]:
        out.append(f"| {md(r['label'])} | {md(r['unit'])} | " + " | ".join(md(r["display"][c]) for c in cols)
                   + f" | {md(r.get('note') or '')} |")
    out += [
        "",
        "Definitions: docs/metrics.md. Step metrics are measured against the raw step at t = 0"
        " (the reference prefilter's delay counts against the controller).",
        "",
        "Paper values are read off its Figures 1-4 (\"about\"):",
    ]
    out += [f"- {k}: {v}" for k, v in PAPER_NOTES.items()]
    out += ["", "## Runs", ""]
    for r in report["runs"]:
        bits = [f"**{r['label']}** ({r['kind']}, column {r['column']})", f"period {r['period_s'] * 1e3:g} ms"]
        if r.get("sensors"):
            bits.append(r["sensors"])
        if r.get("result_file"):
            bits.append(f"result `{r['result_file']}`")
        if r.get("plot_file"):
            bits.append(f"plot `{r['plot_file']}`")
        out.append("- " + ", ".join(bits))
    if report["files"].get("paper_figures"):
        out += ["", f"![paper figures]({Path(report['files']['paper_figures']).name})"]
    return "\n".join(out) + "\n"


def _plot_names(results: list[Result]) -> list[str]:
    names, seen = [], set()
    for r in results:
        base = r.path.stem if r.path is not None else f"{r.scenario_name}_{r.controller}"
        name, n = base, 1
        while name in seen or name == "paper_figures":
            n += 1
            name = f"{base}_{n}"
        seen.add(name)
        names.append(name + ".png")
    return names


def _rel(path: str | Path | None, base: Path) -> str | None:
    """A path relative to the report directory when it lies inside it, else as given."""
    if path is None:
        return None
    p = Path(path)
    try:
        return str(p.resolve().relative_to(base.resolve()))
    except ValueError:
        return str(p)


def _inside(path: Path, base: Path) -> Path | None:
    try:
        rp = path.resolve()
        rp.relative_to(base.resolve())
        return rp
    except (ValueError, OSError):
        return None


def _previous_outputs(out: Path) -> set[Path]:
    """The files the report last written into `out` made or used there (its report.json:
    `outputs`, else, for reports before that field, `files` and each run's plot and result)."""
    try:
        doc = json.loads((out / "report.json").read_text())
    except (OSError, ValueError):
        return set()
    if not isinstance(doc, dict):
        return set()
    names: list[str] = []
    if isinstance(doc.get("outputs"), list):
        names += [n for n in doc["outputs"] if isinstance(n, str)]
    if isinstance(doc.get("files"), dict):
        names += [v for v in doc["files"].values() if isinstance(v, str)]
    for run in doc.get("runs") or []:
        if isinstance(run, dict):
            for key in ("plot_file", "result_file"):
                if isinstance(run.get(key), str):
                    names.append(run[key])
                    if key == "result_file" and run[key].endswith(".json"):
                        names.append(str(trace_path_for(run[key])))
    found = set()
    for name in names:
        for cand in (out / name, Path(name)):
            rp = _inside(cand, out)
            if rp is not None and rp.is_file():
                found.add(rp)
    return found


def build_report(results: list[Result], out_dir: str | Path, *, plots: bool = True) -> dict:
    """Write paper_figures.png, one plot per run, report.md and report.json into out_dir.

    `results` may come from anywhere (simulate, CAN run, decoded logs): only their
    metadata (scenario, controller, kind) and metrics are used, and their traces for
    the plots. Returns the report dict (as written to report.json).

    A directory used before holds no stale files afterwards: the files the previous
    report wrote or used there (its `outputs`) that this one does not are removed (never
    an input of this report), and listed in `removed_stale`.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = list(results)
    names = _plot_names(results) if plots else []
    keep: set[Path] = {(out / n).resolve() for n in ("report.md", "report.json", *names)}
    if plots:
        keep.add((out / "paper_figures.png").resolve())
    for r in results:
        if r.path is not None:
            keep |= {Path(r.path).resolve(), trace_path_for(r.path).resolve()}
            extra_log = r.extra.get("log_file") if isinstance(r.extra, dict) else None
            if isinstance(extra_log, str):
                keep.add(Path(extra_log).resolve())
    removed = []
    for stale in sorted(_previous_outputs(out) - keep):
        try:
            stale.unlink()
            removed.append(str(stale.relative_to(out.resolve())))
        except OSError:
            pass
    table = build_table(results)
    col_of: dict[int, str] = {}
    for name, runs in assign_columns(results):
        for r in runs:
            col_of[id(r)] = name
    files: dict[str, str | None] = {"report_md": str(out / "report.md"), "report_json": str(out / "report.json"), "paper_figures": None}
    plot_files = [None] * len(results)
    if plots:
        from .plotting import plot_paper_figures, plot_run

        for i, (r, name) in enumerate(zip(results, names)):
            if r.trace:
                plot_files[i] = str(plot_run(r, out / name))
        by_key: dict[tuple[str, str], Result] = {}
        for r in results:
            by_key.setdefault((r.scenario_name, r.controller), r)
        files["paper_figures"] = str(plot_paper_figures(by_key, out / "paper_figures.png"))
    runs = [
        {
            "label": r.label,
            "column": col_of[id(r)],
            "kind": r.kind,
            "scenario": r.scenario,
            "controller": r.controller,
            "period_s": r.period_s,
            "sensors": sensor_label(r),
            "result_file": _rel(r.path, out),
            "plot_file": _rel(plot_files[i], out),
            "created_utc": r.created_utc,
            "versions": r.versions,
            "metrics": r.metrics,
            "completeness": r.extra.get("completeness"),  # logs: LogCompleteness.to_dict()
        }
        for i, r in enumerate(results)
    ]
    report = {
        "schema": REPORT_SCHEMA,
        "created_utc": utc_now_iso(),
        "paper": {"source": PAPER_SOURCE, "claims": PAPER_CLAIMS, "notes": PAPER_NOTES},
        "table": table,
        "runs": runs,
        "files": files,
        # what this report wrote or used in its directory: the next report there removes what it does not rewrite
        "outputs": sorted(str(k.relative_to(out.resolve())) for k in keep if _inside(k, out) is not None and k.exists()
                          or k.name in ("report.md", "report.json")),
        "removed_stale": removed,
        # runs rebuilt from logs that do not hold the whole run (INCOMPLETE)
        "incomplete": [{"label": r["label"], "reasons": r["completeness"]["reasons"]} for r in runs
                       if r.get("completeness") and not r["completeness"]["complete"]],
    }
    report = json_safe(report)
    (out / "report.json").write_text(json.dumps(report, indent=2, ensure_ascii=False, allow_nan=False) + "\n")
    (out / "report.md").write_text(render_markdown(report))
    return report


# --- the default runs -------------------------------------------------------------------


def run_one(scenario, controller: str, params: SystemParams, period_s: float, extra: dict | None = None,
            plant_params: SystemParams | None = None, progress=None) -> Result:
    """Simulate in process and wrap the outcome as a Result (kind 'simulate');
    `progress(samples_done)` as in ehs_hil.simulation.simulate.

    Raises ehs_hil.simulation.SimulationError when a value turns NaN or infinite."""
    from ..simulation import simulate

    sim = simulate(scenario, controller, params=params, plant_params=plant_params, period_s=period_s,
                   progress=progress)
    res = from_simulation(sim, params, extra=extra)
    if plant_params is not None:
        res.extra["plant_params"] = plant_params.to_dict()
    return res


def simulate_default_runs(out_dir: Path, params, period_s: float, extra: dict, quiet: bool = True) -> list[Result]:
    """Step and ramp x compensated, uncompensated, pid, saved as result files in out_dir
    (a progress bar over all of them on a terminal unless `quiet`)."""
    from ..progress import Progress
    from ..scenarios import by_name

    controllers = ("uncompensated", "compensated", "pid")
    scenarios = [by_name(scen) for scen in DEFAULT_SCENARIOS]
    samples = [int(round(sc.duration_s / period_s)) + 1 for sc in scenarios]
    results = []
    with Progress(len(controllers) * sum(samples), "report: simulating", quiet=quiet, keep=False) as bar:
        base = 0
        for scen, sc, n in zip(DEFAULT_SCENARIOS, scenarios, samples):
            for ctl in controllers:
                bar.label = f"report: simulating {scen} {ctl}"
                res = run_one(sc, ctl, params, period_s, extra,
                              progress=(lambda k, b=base: bar.update(b + k)) if bar.enabled else None)
                base += n
                save_result(res, out_dir / f"{scen}_{ctl}.json")
                results.append(res)
    return results
