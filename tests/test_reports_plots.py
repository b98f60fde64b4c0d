"""Reports and plots (issue 13, item 11): what a person sees, asserted through the artists.

Legends outside the data, setpoints drawn above the position, the paper's numbers as
markers, a step window that shows the PID settle, sensor labels from the result, no
deadline in a lock-step timing plot, fixed units, rows that carry information, notes
that explain each disagreement with the paper, no stale files in a reused directory."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from ehs_hil import scenarios  # noqa: E402
from ehs_hil.cli.main import main  # noqa: E402
from ehs_hil.report.build import build_report, build_table, render_text, run_one  # noqa: E402
from ehs_hil.report.paper import PAPER_CLAIMS  # noqa: E402
from ehs_hil.physics.params import SensorParams, SystemParams  # noqa: E402
from ehs_hil.report.plotting import paper_figure, run_figure  # noqa: E402
from ehs_hil.report.results import metric_unit, save_result, sensor_label  # noqa: E402

T = 1e-3
STEP_S, RAMP_S = 0.5, 2.0


@pytest.fixture(scope="module")
def runs():
    """step (0.5 s) and a short ramp (2 s) x the three controllers, in process."""
    p = SystemParams()
    out = {}
    for scen, dur in (("step", STEP_S), ("ramp", RAMP_S)):
        for ctl in ("uncompensated", "compensated", "pid"):
            out[(scen, ctl)] = run_one(scenarios.by_name(scen, dur), ctl, p, T)
    return out


def _overlap(a, b) -> bool:
    return a.x0 < b.x1 - 0.5 and b.x0 < a.x1 - 0.5 and a.y0 < b.y1 - 0.5 and b.y0 < a.y1 - 0.5


def _assert_legends_outside(fig) -> int:
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    n = 0
    for ax in fig.axes:
        leg = ax.get_legend()
        if leg is None:
            continue
        n += 1
        box = leg.get_window_extent(renderer)
        for other in fig.axes:  # not over its own data nor over a neighbour's
            assert not _overlap(box, other.get_window_extent(renderer)), (ax.get_ylabel(), other.get_ylabel())
    return n


def test_legends_sit_outside_every_axes(runs):
    for key in (("step", "compensated"), ("ramp", "uncompensated")):
        assert _assert_legends_outside(run_figure(runs[key])) >= 4  # position, error, pressure, friction...
    assert _assert_legends_outside(paper_figure(runs)) == 4


def _lines(ax):
    return {ln.get_label(): ln for ln in ax.get_lines()}


def test_setpoint_and_reference_are_drawn_above_the_position(runs):
    fig = run_figure(runs[("step", "compensated")])
    lines = _lines(fig.axes[0])
    pos = lines["position $x$"].get_zorder()
    assert lines["raw setpoint"].get_zorder() > pos and lines["reference $x_d$ (prefiltered)"].get_zorder() > pos
    assert lines["raw setpoint"].get_linestyle() != "-"  # dashed: the position shows through
    for ax in paper_figure(runs).axes[:1]:
        lines = _lines(ax)
        pos = next(v for k, v in lines.items() if k.startswith("position,\nuncomp"))
        assert lines["raw setpoint"].get_zorder() > pos.get_zorder()


def _by_gid(ax, gid):
    return [a for a in ax.get_children() if getattr(a, "get_gid", lambda: None)() == gid]


def test_paper_numbers_are_markers_on_our_step_curves_not_text_boxes(runs):
    fig = paper_figure(runs)
    step_axes = [ax for ax in fig.axes if ax.get_title().startswith("Fig. 1") or ax.get_title().startswith("Fig. 2")]
    assert len(step_axes) == 2
    for ax, ctl in zip(step_axes, ("uncompensated", "compensated")):
        claims = PAPER_CLAIMS["step"][ctl]
        amp_mm = runs[("step", ctl)].scenario["step_amplitude_m"] * 1e3
        (settle,) = _by_gid(ax, "paper-settling")
        assert settle.get_xdata()[0] == pytest.approx(claims["settling_time_s"])
        assert settle.get_ydata()[0] == pytest.approx(amp_mm)
        (over,) = _by_gid(ax, "paper-overshoot")
        assert np.allclose(over.get_ydata(), amp_mm * (1 + claims["overshoot_pct"] / 100))
        assert ax.get_ylim()[1] > amp_mm * (1 + claims["overshoot_pct"] / 100)  # the marker is in view
        (peak,) = _by_gid(ax, "ours-peak")
        m = runs[("step", ctl)].metrics
        x = runs[("step", ctl)].trace["position_m"]
        t = runs[("step", ctl)].trace["time_s"]
        shown = t - t[0] <= ax.get_xlim()[1] + 1e-9  # the panel's window (step_window_s)
        assert peak.get_ydata()[0] == pytest.approx((x[shown].max() - x[0]) * 1e3)  # on our curve, at its top
        if m["overshoot_pct"] > 0:
            assert peak.get_ydata()[0] == pytest.approx(amp_mm * (1 + m["overshoot_pct"] / 100), rel=1e-6)
        assert _by_gid(ax, "ours-settling")
        # no text boxes on the data
        assert not [t for t in ax.texts if t.get_bbox_patch() is not None]


def test_step_panels_are_not_cut_while_the_pid_still_moves(runs):
    fig = paper_figure(runs)
    ax = next(ax for ax in fig.axes if ax.get_title().startswith("Fig. 1"))
    pid_settling = runs[("step", "pid")].metrics["settling_time_s"]
    # (the PID of issue 8 still moved at 0.3 s; design_pid's settles in 0.027 s: either way
    # the panel must show it until it has settled, and never less than the paper's 0.3 s)
    right = ax.get_xlim()[1]
    assert right >= 0.3 - 1e-9
    pid_line = next(ln for ln in ax.get_lines() if ln.get_label() == "position, PID")
    if np.isnan(pid_settling):  # a curve that never settles (2 %): the whole record is shown
        assert right == pytest.approx(STEP_S)
        assert pid_line.get_xdata()[-1] == pytest.approx(STEP_S)
    else:
        assert right >= pid_settling
        assert pid_line.get_xdata()[-1] >= pid_settling


def test_sensor_label_is_the_results_own_sensor_parameters(runs, tmp_path):
    ideal = runs[("step", "pid")]
    assert sensor_label(ideal) == "ideal sensors"
    noisy = run_one(scenarios.step(duration_s=0.05), "pid", SystemParams(sensors=SensorParams.realistic()), T)
    s = noisy.params["sensors"]
    label = sensor_label(noisy)
    assert f"{s['position_noise_std_m'] * 1e9:.3g} nm" in label and f"{s['pressure_noise_std_pa'] / 1e3:.3g} kPa" in label
    # quantised but without noise (what a CAN run's JSON holds): never called noisy
    quantised = dataclasses.replace(ideal, params={**ideal.params, "sensors": {**ideal.params["sensors"],
                                    "position_quantum_m": 1e-9, "pressure_quantum_pa": 125.0}})
    assert "no noise" in sensor_label(quantised) and "noisy" not in sensor_label(quantised)
    # a CAN run from its JSON (wire quanta folded into the params) and from its log (sidecar params, no
    # quanta): the same run, the same label
    run_json = dataclasses.replace(quantised, kind="run", extra={"wire_quantisation": {"position_m": 1e-9,
                                                                                      "p1_p2_pa": 125.0}})
    run_log = dataclasses.replace(ideal, kind="run", extra={"source": "log"})
    assert sensor_label(run_json) == sensor_label(run_log) == "sensors: steps 1 nm, 125 Pa; no noise"
    # the plot says what the result says
    for r in (ideal, noisy, run_json):
        assert sensor_label(r) in run_figure(r)._suptitle.get_text()
    rep = build_report([noisy, ideal], tmp_path / "r", plots=False)
    assert [r["sensors"] for r in rep["runs"]] == [sensor_label(noisy), sensor_label(ideal)]


@pytest.fixture(scope="module")
def lockstep_frames():
    from test_logs import lockstep_run

    return lockstep_run(scenarios.step())


def _timing_fig(tmp_path, mode, lockstep_frames):
    from test_logs import write_log

    from ehs_hil.report.timing import timing_figure
    from ehs_hil.logs.decode import decode_log
    from ehs_hil.logs.sidecar import sidecar_path
    from ehs_hil.report.from_log import result_from_log

    sess, frames = lockstep_frames
    log = write_log(tmp_path / f"{mode}.blf", frames)
    r = sess.result()
    sidecar_path(log).write_text(json.dumps({"scenario": r["scenario"], "controller": r["controller"],
                                             "period_s": r["period_s"], "mode": mode,
                                             "t0_sample_index": r["t0_sample_index"]}))
    decoded = decode_log(log)
    return timing_figure(decoded, result_from_log(log, decoded=decoded), T)


def _deadline_artists(fig):
    texts = [fig._suptitle.get_text()] + [t.get_text() for ax in fig.axes for t in ax.texts]
    labels = [ln.get_label() for ax in fig.axes for ln in ax.get_lines()]
    return ([t for t in texts if "missed deadline" in t],
            [lb for lb in labels if lb.startswith("deadline") or lb.startswith("period ")])


def test_lock_step_timing_plot_has_no_deadline(tmp_path, lockstep_frames):
    fig = _timing_fig(tmp_path, "lockstep", lockstep_frames)
    assert _deadline_artists(fig) == ([], [])
    assert "lock step: no deadline" in fig._suptitle.get_text()
    _assert_legends_outside(fig)
    # in real time the deadline is there (the same log, said to be real time)
    texts, labels = _deadline_artists(_timing_fig(tmp_path, "realtime", lockstep_frames))
    assert labels


def test_one_unit_per_quantity_whatever_the_values(runs):
    results = list(runs.values())
    table = build_table(results)
    # ten times larger commands: the same units (the issue saw mV in one report and µV in another)
    louder = [dataclasses.replace(r, metrics={k: (v * 10 if k.endswith("_command_v") else v)
                                              for k, v in r.metrics.items()}) for r in results]
    table2 = build_table(louder)
    units = {(r["scenario"], r["metric"]): r["unit"] for r in table["rows"]}
    assert units == {(r["scenario"], r["metric"]): r["unit"] for r in table2["rows"]}
    assert units[("ramp", "peak_command_v")] == units[("ramp", "rms_command_v")] == "mV"
    assert units[("step", "peak_command_v")] == units[("step", "rms_command_v")] == "V"
    for (scen, metric), unit in units.items():
        assert unit == metric_unit(scen, metric)[0]
    # and the run plots use the same command unit as the table
    fig = run_figure(runs[("ramp", "compensated")])
    cmd_ax = next(ax for ax in fig.axes if ax.get_ylabel().startswith("valve command"))
    assert "[mV]" in cmd_ax.get_ylabel()


def test_step_tracking_rows_carry_information(runs):
    table = build_table(list(runs.values()))
    rows = {r["metric"]: r for r in table["rows"] if r["scenario"] == "step"}
    amp = runs[("step", "pid")].scenario["step_amplitude_m"]
    cols = ("ours uncompensated", "ours compensated", "ours pid")
    # against the raw step, the max is the step size for every controller: not a row any more
    assert all(runs[("step", c)].metrics["max_tracking_error_m"] == pytest.approx(amp) for c in
               ("uncompensated", "compensated", "pid"))
    assert "max_tracking_error_m" not in rows and "rms_tracking_error_m" not in rows
    mx = [rows["max_error_vs_reference_m"]["values_si"][c] for c in cols]
    rms = [rows["rms_error_vs_reference_m"]["values_si"][c] for c in cols]
    assert all(v < 0.5 * amp for v in mx[:2]) and len(set(mx)) == 3
    for c, v in zip(("uncompensated", "compensated", "pid"), rms):
        assert v < runs[("step", c)].metrics["rms_tracking_error_m"]
    # the compensator follows x_d better than the same cascade without compensation; the PID
    # (pole placement with pressure feedback, change 13 of docs/controller.md) follows its
    # x_d closest of the three on the paper's soft seal
    assert rms[1] < rms[0] and rms[2] < rms[1]


def test_notes_explain_each_disagreement_with_the_paper(runs):
    table = build_table(list(runs.values()))
    note = {(r["scenario"], r["metric"]): r["note"] for r in table["rows"]}
    assert "differs" in note[("step", "overshoot_pct")] and "prefiltered" in note[("step", "overshoot_pct")]
    assert "13.5" in note[("step", "overshoot_pct")] and "8" in note[("step", "overshoot_pct")]
    assert note[("step", "rise_time_s")].count("agrees") == 2
    stick = note[("ramp", "stick_slip_events")]
    assert "uncompensated differs" in stick and "compensated agrees" in stick and "3.75 mm" in stick
    settle = note[("step", "settling_time_s")]
    assert "uncompensated differs" in settle and ":" in settle.split("uncompensated differs", 1)[1]  # with its reason
    # the reasons come from the runs' own parameters: bristles 100 x stiffer, 100 x smaller range
    stiff = SystemParams().replace(friction__sigma0_n_per_m=1.2e7)
    r = run_one(scenarios.by_name("ramp", 0.5), "uncompensated", stiff, T)
    other = build_table([r])
    stick = next(x["note"] for x in other["rows"] if x["metric"] == "stick_slip_events")
    assert "0.0375 mm" in stick
    text = render_text({"table": table})
    assert "notes" in text.splitlines()[0] and "[1]" in text


def test_a_second_report_in_the_same_directory_leaves_no_stale_files(runs, tmp_path):
    out = tmp_path / "report"
    first = []
    for (scen, ctl), r in runs.items():
        if scen == "step":
            r2 = dataclasses.replace(r)
            save_result(r2, out / f"{scen}_{ctl}.json")
            first.append(r2)
    build_report(first, out)
    assert len(list(out.glob("*.png"))) == 4
    # a second report of two other runs into the same directory
    elsewhere = tmp_path / "elsewhere"
    second = []
    for key in (("step", "compensated"), ("ramp", "compensated")):
        r2 = dataclasses.replace(runs[key])
        save_result(r2, elsewhere / f"new_{key[0]}.json")
        second.append(r2)
    rep = build_report(second, out)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["new_ramp.png", "new_step.png", "paper_figures.png", "report.json", "report.md"]
    assert len(rep["removed_stale"]) == 3 + 6  # the three plots and the three results with their traces
    assert (elsewhere / "new_step.json").exists()  # inputs are never touched
    # a report whose inputs live in its own directory keeps them
    rep = build_report([dataclasses.replace(first[0])], out)
    assert rep["removed_stale"] == ["new_ramp.png", "new_step.png"]


def test_report_command_says_what_it_removed(tmp_path, capsys, runs):
    out = tmp_path / "rep"
    files = []
    for key in (("step", "compensated"), ("step", "pid")):
        r2 = dataclasses.replace(runs[key])
        files.append(save_result(r2, tmp_path / f"{key[0]}_{key[1]}.json"))
    assert main(["report", *map(str, files), "--out", str(out)]) == 0
    assert main(["report", str(files[0]), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "removed 1 files of the previous report" in text and "step_pid.png" in text
    assert not (out / "step_pid.png").exists() and (out / "step_compensated.png").exists()
