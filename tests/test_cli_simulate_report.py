"""`ehs-hil simulate` and `ehs-hil report`: result files, tables, plots, user errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ehs_hil.cli.main import main
from ehs_hil.report.build import build_report, render_text
from ehs_hil.report.results import SCHEMA, Result, ResultError, read_result, trace_path_for, write_result
from ehs_hil.simulation import TRACE_FIELDS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
STEP_S, RAMP_S = "0.15", "1.5"  # short records: fast, still long enough for every metric


def _strict_json(path):
    def no_constants(name):
        raise AssertionError(f"non-strict JSON constant {name} in {path}")

    return json.loads(path.read_text(), parse_constant=no_constants)


def _same_metrics(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, float) and math.isnan(x):
            if not (isinstance(y, float) and math.isnan(y)):
                return False
        elif x != y:
            return False
    return True


def _simulate(tmp_path, scenario, controller, duration, *extra, name=None):
    out = tmp_path / f"{name or scenario + '_' + controller}.json"
    argv = ["simulate", "--scenario", scenario, "--controller", controller, "--duration-s", duration, "--json", str(out), "-q", *extra]
    assert main(argv) == 0
    return out


def _one_line_error(capsys, argv, *expect):
    rc = main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"ehs-hil {argv[0]}: error: ")
    for word in expect:
        assert word in lines[0]
    return lines[0]


# --- simulate and the result files -------------------------------------------------------


def test_simulate_writes_result_that_reads_back(tmp_path, capsys):
    from ehs_hil import scenarios
    from ehs_hil.simulation import simulate

    out = tmp_path / "sub" / "step.json"
    assert main(["simulate", "--scenario", "step", "--controller", "compensated", "--duration-s", STEP_S, "--json", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "settling_time_s" in stdout and "overshoot_pct" in stdout and "compensated" in stdout

    doc = _strict_json(out)
    assert doc["schema"] == SCHEMA and doc["kind"] == "simulate"
    assert doc["scenario"]["name"] == "step" and doc["scenario"]["duration_s"] == float(STEP_S)
    assert doc["controller"] == "compensated" and doc["period_s"] == 1e-3
    assert set(doc["versions"]) == {"ehs-hil", "python", "numpy", "python-can", "cantools"}
    assert doc["created_utc"].endswith("Z") and doc["trace_file"] == "step.trace.csv"
    assert doc["params"]["friction"]["sigma0_n_per_m"] == 1.2e5
    assert doc["extra"]["realistic_sensors"] is False

    trace_csv = trace_path_for(out)
    assert trace_csv.exists()
    assert trace_csv.read_text().splitlines()[0].split(",") == list(TRACE_FIELDS)

    res = read_result(out)
    ref = simulate(scenarios.step(duration_s=float(STEP_S)), "compensated")
    assert _same_metrics(res.metrics, ref.metrics)
    assert list(res.trace) == list(TRACE_FIELDS)
    for name in TRACE_FIELDS:  # shortest round-trip repr: bit for bit
        np.testing.assert_array_equal(res.trace[name], ref.trace[name])
    assert res.trace["time_s"].size == int(round(float(STEP_S) / 1e-3)) + 1


def test_nan_metric_is_null_in_json_and_nan_again(tmp_path):
    out = write_result(
        tmp_path / "r.json",
        kind="run",
        scenario={"name": "step", "duration_s": 0.01},
        controller="pid",
        period_s=1e-3,
        params={},
        metrics={"settling_time_s": math.nan, "overshoot_pct": 1.5, "stick_slip_events": 3},
        trace={"time_s": np.array([0.0, 0.001]), "position_m": np.array([0.0, math.nan])},
        extra={"note": "hand-made"},
    )
    doc = _strict_json(out)
    assert doc["metrics"]["settling_time_s"] is None and doc["kind"] == "run"
    res = read_result(out)
    assert math.isnan(res.metrics["settling_time_s"]) and res.metrics["stick_slip_events"] == 3
    assert math.isnan(res.trace["position_m"][1]) and res.extra == {"note": "hand-made"}


def test_quiet_and_realistic_sensors(tmp_path, capsys):
    # With the realistic 5 kPa pressure noise the cascade's force loop moves the piston by
    # about 0.8 um peak-to-peak at 0.01 mm/s: the quality check (4 quanta of 1 nm) calls
    # that a sustained oscillation (exit 3), so this test of the files accepts it.
    out = _simulate(tmp_path, "ramp", "compensated", RAMP_S, "--realistic-sensors", "--allow-poor-quality")
    assert capsys.readouterr().out == ""
    assert read_result(out).quality["limit_cycle"] is True
    res = read_result(out)
    assert res.extra["realistic_sensors"] is True
    assert res.params["sensors"]["position_quantum_m"] == 1e-9
    assert "stick_slip_events" in res.metrics
    # The sensor reading is quantised to 1 nm, the truth is not.
    q = res.trace["measured_position_m"] / 1e-9
    np.testing.assert_allclose(q, np.round(q), atol=1e-6)


def test_simulate_csv_trajectory(tmp_path, capsys):
    csv = tmp_path / "traj.csv"
    csv.write_text("time_s,position_m\n0,0\n0.05,0.0001\n0.1,0.0001\n")
    out = tmp_path / "traj.json"
    assert main(["simulate", "--scenario", str(csv), "--controller", "pid", "--json", str(out), "-q"]) == 0
    res = read_result(out)
    assert res.scenario_name == "trajectory" and res.scenario["source"] == str(csv)
    assert {"rms_tracking_error_m", "peak_command_v"} <= set(res.metrics)


# --- report -----------------------------------------------------------------------------

STEP_ROWS = ("step: settling time", "step: overshoot", "step: rise time", "step: steady-state error",
             "step: RMS tracking error", "step: max tracking error", "step: peak command", "step: RMS command")
RAMP_ROWS = ("ramp: RMS tracking error", "ramp: max tracking error", "ramp: stick-slip events",
             "ramp: peak command", "ramp: RMS command")
COLUMNS = ("paper uncompensated", "paper compensated", "ours uncompensated", "ours compensated", "ours pid")


def _check_table(text: str):
    lines = text.splitlines()
    header = lines[0]
    for col in COLUMNS:
        assert col in header
    assert header.index("paper uncompensated") < header.index("ours uncompensated") < header.index("ours compensated") < header.index("ours pid")
    labels = [ln for ln in lines[2:] if ln.strip()]
    for row in STEP_ROWS + RAMP_ROWS:
        assert any(ln.startswith(row) for ln in labels), row
    settling = next(ln for ln in labels if ln.startswith("step: settling time"))
    assert "≈ 0.18" in settling and "≈ 0.04" in settling
    overshoot = next(ln for ln in labels if ln.startswith("step: overshoot"))
    assert "≈ 13.5" in overshoot and "≈ 8" in overshoot
    rise = next(ln for ln in labels if ln.startswith("step: rise time"))
    assert rise.count("≈ 0.02") == 2
    stick = next(ln for ln in labels if ln.startswith("ramp: stick-slip events"))
    assert "stick-slip" in stick and "smooth" in stick


def _check_outputs(out_dir, run_stems):
    for name in ("paper_figures.png", "report.md", "report.json"):
        assert (out_dir / name).exists(), name
    for stem in run_stems:
        png = out_dir / f"{stem}.png"
        assert png.read_bytes()[:8] == PNG_MAGIC, stem
    doc = _strict_json(out_dir / "report.json")
    assert doc["schema"] == "ehs-hil/report/1"
    assert doc["table"]["columns"][:2] == ["paper uncompensated", "paper compensated"]
    assert len(doc["runs"]) == len(run_stems)
    md = (out_dir / "report.md").read_text()
    assert "| step: settling time (2 %) | s |" in md
    return doc


def test_report_from_result_files(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    files = [
        _simulate(tmp_path, "step", ctl, STEP_S) for ctl in ("uncompensated", "compensated", "pid")
    ] + [_simulate(tmp_path, "ramp", ctl, RAMP_S) for ctl in ("uncompensated", "compensated", "pid")]
    out_dir = tmp_path / "rep"
    assert main(["report", *map(str, files), "--out", str(out_dir)]) == 0
    _check_table(capsys.readouterr().out)
    doc = _check_outputs(out_dir, [f.stem for f in files])
    # Scenario and controller come from each file's metadata.
    cols = {r["label"]: r["column"] for r in doc["runs"]}
    assert cols["step / pid"] == "ours pid" and cols["ramp / uncompensated"] == "ours uncompensated"
    row = next(r for r in doc["table"]["rows"] if r["scenario"] == "step" and r["metric"] == "overshoot_pct")
    assert row["values_si"]["paper uncompensated"] == 13.5
    assert row["values_si"]["ours compensated"] == read_result(files[1]).metrics["overshoot_pct"]


def test_report_from_scratch(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    out_dir = tmp_path / "scratch"
    assert main(["report", "--out", str(out_dir)]) == 0
    _check_table(capsys.readouterr().out)
    stems = [f"{s}_{c}" for s in ("step", "ramp") for c in ("uncompensated", "compensated", "pid")]
    _check_outputs(out_dir, stems)
    for stem in stems:  # the runs are saved as result files, readable again
        res = read_result(out_dir / f"{stem}.json")
        assert res.label == stem.replace("_", " / ")
    assert read_result(out_dir / "ramp_compensated.json").scenario["duration_s"] == 10.0


def test_build_report_does_not_care_where_results_came_from(tmp_path):
    """Results built in memory (as a CAN log decoder would), no plots, no files read."""
    t = np.arange(0, 0.2, 1e-3)
    x = 1e-3 * (1 - np.exp(-t / 0.01))
    trace = {"time_s": t, "setpoint_m": np.full_like(t, 1e-3), "position_m": x, "command_v": np.zeros_like(t)}
    from ehs_hil.metrics import scenario_metrics
    from ehs_hil.scenarios import step

    sc = step(duration_s=0.2)
    m = scenario_metrics(sc, t, x, trace["setpoint_m"], trace["command_v"])
    results = [Result(kind="run", scenario=sc.describe(), controller=c, period_s=1e-3, metrics=m, trace=trace)
               for c in ("compensated", "compensated")]
    rep = build_report(results, tmp_path / "mem", plots=False)
    assert rep["table"]["columns"] == ["paper uncompensated", "paper compensated",
                                       "ours compensated (CAN)", "ours compensated (CAN) #2"]
    assert "ramp" not in {r["scenario"] for r in rep["table"]["rows"]}
    assert "step: overshoot" in render_text(rep)
    assert (tmp_path / "mem" / "report.json").exists() and not (tmp_path / "mem" / "paper_figures.png").exists()


# --- plotting ---------------------------------------------------------------------------


def test_plots_are_png(tmp_path):
    pytest.importorskip("matplotlib")
    from ehs_hil.report.plotting import plot_paper_figures, plot_run

    s = read_result(_simulate(tmp_path, "step", "compensated", STEP_S))
    r = read_result(_simulate(tmp_path, "ramp", "uncompensated", RAMP_S))
    for res, name in ((s, "s.png"), (r, "r.png")):
        out = plot_run(res, tmp_path / name)
        data = out.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000
    # Missing panels are allowed (a note instead of a curve).
    out = plot_paper_figures({("step", "compensated"): s, "ramp/uncompensated": r}, tmp_path / "paper.png")
    assert out.read_bytes()[:8] == PNG_MAGIC


def test_simulate_plot_option(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    png = tmp_path / "p" / "run.png"
    assert main(["simulate", "--scenario", "step", "--controller", "pid", "--duration-s", STEP_S, "--plot", str(png), "-q"]) == 0
    assert png.read_bytes()[:8] == PNG_MAGIC


# --- user errors: exit 2, one line --------------------------------------------------------


def test_missing_params_file(tmp_path, capsys):
    _one_line_error(capsys, ["simulate", "--scenario", "step", "--params", str(tmp_path / "nope.toml")], "not found")


def test_unknown_scenario(capsys):
    _one_line_error(capsys, ["simulate", "--scenario", "sine", "--duration-s", STEP_S], "unknown scenario", "sine")


def test_unknown_controller(capsys):
    _one_line_error(capsys, ["simulate", "--scenario", "step", "--controller", "lqr"], "unknown controller", "lqr")


def test_params_file_with_wrong_type(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[friction]\ncoulomb_n = "three hundred"\n')
    _one_line_error(capsys, ["simulate", "--scenario", "step", "--params", str(bad)], "friction.coulomb_n")
    _one_line_error(capsys, ["report", "--params", str(bad), "--out", str(tmp_path / "r")], "friction.coulomb_n")


def test_corrupt_result_json(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": "ehs-hil/result/1", "kind": ')
    _one_line_error(capsys, ["report", str(bad), "--out", str(tmp_path / "r")], "not valid JSON", "bad.json")
    other = tmp_path / "other.json"
    other.write_text('{"hello": 1}')
    _one_line_error(capsys, ["report", str(other), "--out", str(tmp_path / "r")], "not an ehs-hil result")
    _one_line_error(capsys, ["report", str(tmp_path / "missing.json"), "--out", str(tmp_path / "r")], "not found")


def test_result_without_its_trace(tmp_path, capsys):
    out = _simulate(tmp_path, "step", "pid", STEP_S)
    trace_path_for(out).unlink()
    with pytest.raises(ResultError, match="trace file not found"):
        read_result(out)
    _one_line_error(capsys, ["report", str(out), "--out", str(tmp_path / "r")], "trace file not found")


def test_bad_numbers_and_conflicting_options(tmp_path, capsys):
    _one_line_error(capsys, ["simulate", "--scenario", "step", "--period-s", "0"], "--period-s")
    _one_line_error(capsys, ["simulate", "--scenario", "step", "--duration-s", "-1"], "--duration-s")
    _one_line_error(capsys, ["simulate", "--scenario", "step", "--json", str(tmp_path / "x.txt")], ".json")
    out = _simulate(tmp_path, "step", "pid", STEP_S)
    _one_line_error(capsys, ["report", str(out), "--realistic-sensors", "--out", str(tmp_path / "r")], "--realistic-sensors")


def test_simulate_takes_the_period_from_the_params_file(tmp_path, capsys):
    """`[loop] period_s` of --params is the period when --period-s is not given; given, the
    option wins; a period out of range in the file is refused (one line, exit 2)."""
    params = tmp_path / "p.toml"
    params.write_text("[loop]\nperiod_s = 0.002\n")
    out = tmp_path / "file.json"
    argv = ["simulate", "--scenario", "step", "--controller", "pid", "--duration-s", "0.2", "--params", str(params), "-q"]
    assert main([*argv, "--json", str(out)]) == 0
    doc = _strict_json(out)
    assert doc["period_s"] == 0.002
    assert read_result(out).trace["time_s"].size == 101  # 0.2 s at 2 ms, both ends
    given = tmp_path / "given.json"
    assert main([*argv, "--period-s", "0.0005", "--json", str(given)]) == 0
    assert _strict_json(given)["period_s"] == 0.0005
    default = tmp_path / "default.json"
    assert main(argv[:-3] + ["-q", "--json", str(default)]) == 0  # no --params: the one default
    assert _strict_json(default)["period_s"] == 1e-3
    params.write_text("[loop]\nperiod_s = 5.0\n")
    _one_line_error(capsys, argv, "period_s")
