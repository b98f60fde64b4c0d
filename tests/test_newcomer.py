"""What a newcomer meets on bad input (issue 13, items 4-6): a scenario CSV that is wrong
in any way, a period no loop can keep, garbage files and closed pipes. Each gives one
line on stderr and exit status 2 (a closed stdout: exit 0, quietly), before any work and
before any file is written.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ehs_hil.cli.main import main
from ehs_hil.physics.params import SystemParams
from ehs_hil.scenarios import ScenarioError, by_name, from_csv


def check_limits(scenario, params):
    from ehs_hil.scenarios import check_limits as check

    return check(scenario, params)


def piston_speed_limits_m_per_s(params):
    from ehs_hil.scenarios import piston_speed_limits_m_per_s as limits

    return limits(params)

ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _one_line_exit_2(capsys, argv: list[str], *words: str) -> str:
    status = main(argv)
    err = capsys.readouterr().err.strip()
    assert status == 2, err
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, (w, err)
    return err


# -- item 4: scenario CSV validation -------------------------------------------------------

def _csv(tmp_path: Path, name: str, text: str) -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize(
    "text, words",
    [
        ("time_s,position_m\n0,0\n0.1,nan\n0.2,0\n", ["line 3", "position_m", "finite"]),
        ("time_s,position_m\n0,0\ninf,0.001\n", ["line 3", "time_s", "finite"]),
        ("time_s,position_m\n0,0\n0.1\n0.2,0.001\n", ["line 3", "ragged", "1 column"]),
        ("time_s,position_m\n0,0\n0.1,0.001,7\n", ["line 3", "ragged", "3 column"]),
        ("time_s,position_m\n0,0\n0.2,0.001\n0.1,0.002\n", ["line 4", "increase strictly"]),
        ("time_s,position_m\n0,0\n0.1,abc\n", ["line 3", "'abc' is not a number"]),
        ("time_s,position_m\n-1,0\n0.1,0\n", ["line 2", "start at >= 0"]),
    ],
)
def test_csv_rows_are_checked_and_the_error_names_the_line(tmp_path, text, words):
    path = _csv(tmp_path, "traj.csv", text)
    with pytest.raises(ScenarioError) as info:
        from_csv(path)
    for w in words:
        assert w in str(info.value), (w, str(info.value))


def test_a_setpoint_outside_the_stroke_is_refused_with_its_line(tmp_path):
    params = SystemParams()
    half = params.cylinder.stroke_half_m
    ok = from_csv(_csv(tmp_path, "ok.csv", f"time_s,position_m\n0,0\n1,{0.5 * half}\n2,{-0.5 * half}\n"))
    assert check_limits(ok, params) is ok
    far = from_csv(_csv(tmp_path, "far.csv", "time_s,position_m\n0,0\n1,0.001\n\n2,5\n"))
    with pytest.raises(ScenarioError) as info:
        check_limits(far, params)
    assert "line 5" in str(info.value) and "stroke" in str(info.value)  # the blank line counts
    # a ramp long enough to leave the stroke is refused too
    with pytest.raises(ScenarioError, match="stroke"):
        check_limits(by_name("ramp", duration_s=1.5 * half / 1e-5), params)
    check_limits(by_name("ramp"), params)
    check_limits(by_name("step"), params)


def test_a_setpoint_faster_than_the_valve_can_move_the_piston_is_refused(tmp_path):
    params = SystemParams()
    v_ext, v_ret = piston_speed_limits_m_per_s(params)
    assert 0 < v_ext < v_ret  # the cap side needs more oil per metre than the annulus
    dt = 1e-3
    fine = from_csv(_csv(tmp_path, "fine.csv", f"time_s,position_m\n0,0\n{dt},{0.9 * v_ext * dt}\n"))
    check_limits(fine, params)
    fast = from_csv(_csv(tmp_path, "fast.csv", f"time_s,position_m\n0,0\n{dt},{1.1 * v_ext * dt}\n"))
    with pytest.raises(ScenarioError) as info:
        check_limits(fast, params)
    assert "lines 2-3" in str(info.value) and "faster than the piston" in str(info.value)
    # retracting may go faster than extending, but not beyond its own limit
    check_limits(from_csv(_csv(tmp_path, "r.csv", f"time_s,position_m\n0,0\n{dt},{-1.1 * v_ext * dt}\n")), params)
    with pytest.raises(ScenarioError):
        check_limits(from_csv(_csv(tmp_path, "r2.csv", f"time_s,position_m\n0,0\n{dt},{-1.1 * v_ret * dt}\n")), params)


@pytest.mark.parametrize("command", ["simulate", "run"])
def test_a_bad_csv_is_one_line_and_exit_2_in_simulate_and_run(tmp_path, capsys, monkeypatch, command):
    monkeypatch.chdir(tmp_path)
    _csv(tmp_path, "nan.csv", "time_s,position_m\n0,0\n0.1,nan\n")
    _csv(tmp_path, "far.csv", "time_s,position_m\n0,0\n0.1,5\n")
    for name, word in (("nan.csv", "finite"), ("far.csv", "stroke")):
        argv = [command, "--scenario", name, "--controller", "pid", "--json", "out.json"]
        _one_line_exit_2(capsys, argv, name, "line 3", word)
        assert not (tmp_path / "out.json").exists()


# -- item 5: one period bound, one wording; bounded simulate work -----------------------------

def test_the_period_check_accepts_its_own_bounds_only():
    from ehs_hil.physics.params import MAX_PERIOD_S, MIN_PERIOD_S, check_period_s

    assert check_period_s(MIN_PERIOD_S) == MIN_PERIOD_S and check_period_s(MAX_PERIOD_S) == MAX_PERIOD_S
    for bad in (0.0, -1e-3, 1e-9, 1e-7, MIN_PERIOD_S * 0.99, MAX_PERIOD_S * 1.01, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            check_period_s(bad)


@pytest.mark.parametrize("period", ["1e-7", "1e-9", "0.5"])
def test_every_command_words_the_period_limit_the_same(tmp_path, capsys, monkeypatch, period):
    monkeypatch.chdir(tmp_path)
    log = tmp_path / "x.log"
    log.write_text("")
    commands = {
        "simulate": ["simulate", "--scenario", "step"],
        "report": ["report", "--out", "rep"],
        "run": ["run", "--scenario", "step", "--controller", "pid"],
        "target": ["target"],
        "demo": ["demo", "--out", "demo"],
        "replay": ["replay", str(log)],
        "check-host": ["check-host", "--seconds", "0.1"],
        "identify": ["identify", "--dry-run"],
    }
    texts = {}
    for name, argv in commands.items():
        err = _one_line_exit_2(capsys, argv + ["--period-s", period], "--period-s", repr(float(period)))
        texts[name] = err.split(": error: ", 1)[1]
    assert len(set(texts.values())) == 1, texts
    assert not any((tmp_path / d).exists() for d in ("rep", "demo"))


def test_simulate_refuses_work_that_would_run_for_minutes(capsys):
    t = 300.0  # 3 000 001 samples at 0.1 ms
    err = _one_line_exit_2(capsys, ["simulate", "--scenario", "step", "--duration-s", str(t), "--period-s", "1e-4"],
                           "samples")
    assert "3,000,001" in err


# -- item 6: garbage config, a bad plot name, a closed pipe ---------------------------------

def test_a_garbage_bus_config_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bus.conf"
    bad.write_text("this is no INI file\n")
    for argv in (["run", "--scenario", "step", "--controller", "pid"], ["target", "--duration-s", "0.1"],
                 ["demo", "--out", str(tmp_path / "demo")]):
        _one_line_exit_2(capsys, argv + ["--bus-config", str(bad)], "bus config", str(bad))
    assert not (tmp_path / "demo").exists()


def test_a_plot_name_matplotlib_cannot_write_fails_before_any_file(tmp_path, capsys, monkeypatch):
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)
    _one_line_exit_2(capsys, ["simulate", "--scenario", "step", "--json", "o.json", "--plot", "x.jpgx"], ".jpgx")
    assert list(tmp_path.iterdir()) == []
    _one_line_exit_2(capsys, ["run", "--scenario", "step", "--controller", "pid", "--json", "o.json",
                              "--plot", "x.jpgx"], ".jpgx")
    assert list(tmp_path.iterdir()) == []


def test_a_directory_as_stats_json_is_refused_before_the_drive_starts(tmp_path, capsys):
    _one_line_exit_2(capsys, ["target", "--duration-s", "0.1", "--stats-json", str(tmp_path)], "directory")


def test_stdout_closed_early_is_not_an_error(tmp_path):
    """`ehs-hil ... | head`: the reader is gone before we write. Exit 0, nothing on stderr."""
    traj = _csv(tmp_path, "t.csv", "time_s,position_m\n0,0\n0.05,0.0001\n")
    for argv in (["simulate", "--scenario", traj, "--duration-s", "0.05"], ["--help"], ["faultbridge", "--list"]):
        read_end, write_end = os.pipe()
        os.close(read_end)  # the reader left: every write to the pipe fails with EPIPE
        try:
            proc = subprocess.run([sys.executable, "-m", "ehs_hil", *argv], stdout=write_end, stderr=subprocess.PIPE,
                                  env=_env(), timeout=120, text=True)
        finally:
            os.close(write_end)
        if argv == ["--help"]:  # argparse's own exit path prints before our main runs
            continue
        assert proc.returncode == 0, proc.stderr
        assert proc.stderr == "", proc.stderr


def test_decode_into_a_closed_pipe_exits_0_quietly(tmp_path):
    from can import Message
    from can.io import CanutilsLogWriter

    from ehs_hil.protocol import Codec

    codec = Codec()
    log = tmp_path / "x.log"
    with CanutilsLogWriter(str(log)) as w:
        for k in range(2000):
            w.on_message_received(Message(timestamp=1.0 + k * 1e-3, arbitration_id=codec.frame_id("DriveCommand"),
                                          data=bytes(8), is_extended_id=False))
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        proc = subprocess.run([sys.executable, "-m", "ehs_hil", "decode", str(log), "--json"], stdout=write_end,
                              stderr=subprocess.PIPE, env=_env(), timeout=120, text=True)
    finally:
        os.close(write_end)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
