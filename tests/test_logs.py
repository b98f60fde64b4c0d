"""Logs: decoding any python-can log, interoperability with candump / cantools / can.logconvert,
E2E columns, broken logs, resampling, the run rebuilt from a log (metrics, report, plot),
and the `decode` / `plot` commands."""

from __future__ import annotations

import collections
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from ehs_hil import scenarios
from ehs_hil.cli.main import main
from ehs_hil.logs.decode import LogError, decode_frames, decode_log, is_log_file
from ehs_hil.logs.tables import frame_rows, message_rows, resampled_rows
from ehs_hil.logs.sidecar import sidecar_path
from ehs_hil.logs.trace import trace_from_log
from ehs_hil.report.from_log import result_from_log
from ehs_hil.protocol import (
    Codec,
    DriveCommand,
    E2ESession,
    PositionFeedback,
    PressureFeedback,
)

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "dbc" / "ehs_hil.dbc"
T0 = 1700000000.0


# --- fixtures -------------------------------------------------------------------------


def lockstep_run(scenario, controller="compensated", hop_s=20e-6):
    """ControllerSession and DriveNode in lock step, in process; every frame as the
    controller's log would hold it (drive frames rx, its own frames tx)."""
    ControllerSession = pytest.importorskip("ehs_hil.session").ControllerSession
    DriveNode = pytest.importorskip("sim_target.node").DriveNode

    node = DriveNode(None, 1e-3, "lockstep")
    sess = ControllerSession(None, controller, scenario, period_s=1e-3, mode="lockstep")
    frames: list[can.Message] = []
    t = T0
    queue = collections.deque(("C", a, d) for a, d in node.on_tick(t))

    def record(aid, data, rx):
        frames.append(can.Message(timestamp=t, arbitration_id=aid, data=data, is_extended_id=False,
                                  is_rx=rx, channel="vcan0"))

    for _ in range(200_000):
        if sess.finished:
            break
        if not queue:
            t += 0.05
            queue.extend(("C", a, d) for a, d in node.on_tick(t))
            queue.extend(("D", a, d) for a, d in sess.on_tick(t))
            continue
        dest, aid, data = queue.popleft()
        t += hop_s
        if dest == "C":
            record(aid, data, True)
            for a2, d2 in sess.on_frame(aid, data, t):
                t += hop_s
                record(a2, d2, False)
                if a2 == sess.command_id:
                    sess.command_sent(t)
                queue.append(("D", a2, d2))
        else:
            queue.extend(("C", a2, d2) for a2, d2 in node.on_frame(aid, data, t))
    assert sess.finished and sess.exit_status == 0, sess.result()
    return sess, frames


def write_log(path: Path, frames) -> Path:
    with can.Logger(str(path)) as writer:
        for m in frames:
            writer.on_message_received(m)
    return path


def write_sidecar(log: Path, sess) -> None:
    r = sess.result()
    sidecar_path(log).write_text(json.dumps({
        "scenario": r["scenario"], "controller": r["controller"], "period_s": r["period_s"],
        "mode": r["mode"], "t0_sample_index": r["t0_sample_index"],
    }))


@pytest.fixture(scope="module")
def step_run():
    return lockstep_run(scenarios.step())


@pytest.fixture(scope="module")
def logs(step_run, tmp_path_factory):
    """The step run written as .log, .asc, .blf, .csv and .trc (blf with a sidecar)."""
    _sess, frames = step_run
    d = tmp_path_factory.mktemp("logs")
    return {ext: write_log(d / f"run.{ext}", frames) for ext in ("log", "asc", "blf", "csv", "trc")}


def candump_line(ts: float, aid: int, data: bytes, channel: str = "vcan0") -> str:
    """Exactly what `candump -l` writes (no direction)."""
    return f"({ts:.6f}) {channel} {aid:03X}#{data.hex().upper()}"


# --- formats and the hand-written candump fixture ---------------------------------------


def test_is_log_file():
    assert is_log_file("a/run.blf") and is_log_file("x.log.gz") and is_log_file("RUN.ASC")
    assert not is_log_file("out/step.json") and not is_log_file("trace.csv.bak")


def test_candump_fixture_decodes_with_e2e_and_unknown_ids(tmp_path):
    codec = Codec()
    drive = E2ESession.drive(codec)
    ctl = E2ESession.controller(codec)
    p0 = drive.encode(PositionFeedback(0.001234567, 7))
    p1 = drive.encode(PositionFeedback(0.001234568, 8))
    flipped = bytearray(drive.encode(PositionFeedback(0.001234569, 9))[1])
    flipped[6] ^= 0x04  # one bit of Position
    p3 = drive.encode(PositionFeedback(0.00123457, 10))
    c0 = ctl.encode(DriveCommand(7, -1.25))
    lines = [
        candump_line(T0 + 0.000, *p0),
        candump_line(T0 + 0.001, *p1),
        candump_line(T0 + 0.002, p0[0], bytes(flipped)),
        candump_line(T0 + 0.003, *p3),
        candump_line(T0 + 0.004, *p3),  # the same frame again: repeated counter
        candump_line(T0 + 0.005, *c0),
        candump_line(T0 + 0.006, 0x7FF, bytes([1, 2])),  # not in the DBC
        candump_line(T0 + 0.007, 0x100, bytes([0, 1, 2])),  # DriveCommand with DLC 3
        "(1700000000.008000) vcan0 18FF0001#0011",  # extended ID
    ]
    path = tmp_path / "candump-2023-11-14_221320.log"
    path.write_text("\n".join(lines) + "\n")
    log = decode_log(path)
    assert log.complete and log.frames_read == 9 and not log.direction_recorded
    pos = log.messages["PositionFeedback"].columns
    assert list(pos["e2e_status"]) == ["INITIAL", "OK", "WRONG_CRC", "OK_SOME_LOST", "REPEATED"]
    assert list(pos["crc_ok"]) == [1, 1, 0, 1, 1]
    assert list(pos["counter_status"]) == ["INITIAL", "OK", "", "OK_SOME_LOST", "REPEATED"]
    assert list(pos["accepted"]) == [1, 1, 0, 1, 0]
    assert list(pos["SampleIndex"]) == [7, 8, 9, 10, 10]
    assert pos["Position"][0] == codec.decode(*p0).record.position_m
    assert set(pos["direction"]) == {""} and set(pos["channel"]) == {"vcan0"}
    assert list(pos["timestamp"]) == pytest.approx([T0, T0 + 0.001, T0 + 0.002, T0 + 0.003, T0 + 0.004], abs=1e-6)
    cmd = log.messages["DriveCommand"].columns
    assert cmd["ValveCommand"][0] == -1.25 and cmd["ControlWord"][0] == 7
    assert cmd["e2e_status"][1] == "WRONG_LENGTH" and math.isnan(cmd["ValveCommand"][1]) and math.isnan(cmd["crc_ok"][1])
    assert log.unknown_ids == {"0x7FF": 1, "0x18FF0001x": 1}
    assert log.violations() == {"OK_SOME_LOST": 1, "REPEATED": 1, "WRONG_CRC": 1, "WRONG_LENGTH": 1, "UNKNOWN_ID": 2}


def test_every_format_decodes_the_same(logs, step_run):
    sess, frames = step_run
    ref = decode_frames(frames)
    for ext, path in logs.items():
        log = decode_log(path)
        assert log.complete, (ext, log.problem)
        assert log.frames_read == len(frames) and not log.violations(), ext
        assert log.direction_recorded == (ext != "csv"), ext
        for name, m in ref.messages.items():
            got = log.messages[name].columns
            for s in m.signals:
                assert list(got[s]) == list(m.columns[s]), (ext, name, s)
            assert list(got["e2e_status"]) == list(m.columns["e2e_status"])
            if ext != "csv":
                assert got["direction"] == m.columns["direction"]
            t_ref = np.asarray(m.columns["timestamp"]) - ref.first_timestamp
            t_got = np.asarray(got["timestamp"]) - log.first_timestamp
            assert np.max(np.abs(t_got - t_ref)) < 2e-6, (ext, name)


def test_interop_cantools_decode_prints_the_same_values(tmp_path, step_run):
    """`python -m cantools decode` on a candump file of ours: the same physical values."""
    _sess, frames = step_run
    path = tmp_path / "cantools.log"
    path.write_text("".join(candump_line(m.timestamp, m.arbitration_id, bytes(m.data)) + "\n" for m in frames[:400]))
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", "--no-decode-choices", str(DBC)],
                         stdin=path.open(), capture_output=True, text=True, timeout=60, check=True).stdout
    rows, checked = assert_cantools_decode_matches(out, decode_log(path))
    assert sum(rows.values()) == 400 and checked > 1500


def assert_cantools_decode_matches(cantools_stdout: str, log) -> tuple[dict[str, int], int]:
    """Every signal value of `cantools decode --single-line` output equals ours, frame by
    frame per message; returns frames per message and the number of values compared."""
    rows = dict.fromkeys(log.messages, 0)
    checked = 0
    for line in cantools_stdout.splitlines():
        _, _, decoded = line.partition(" :: ")
        name, _, body = decoded.partition("(")
        m = log.messages[name]
        i = rows[name]
        rows[name] += 1
        for item in body.rstrip(")").split(", "):
            sig, _, value = item.partition(": ")
            assert float(value.split()[0]) == m.columns[sig][i], (name, i, sig)
            checked += 1
    return rows, checked


@pytest.mark.parametrize("ext", ["blf", "log"])
def test_interop_can_logconvert_to_asc(tmp_path, logs, ext):
    """`python -m can.logconvert` reads our .blf/.log and writes .asc; we decode the same values."""
    out = tmp_path / f"converted_{ext}.asc"
    subprocess.run([sys.executable, "-m", "can.logconvert", str(logs[ext]), str(out)],
                   capture_output=True, text=True, timeout=60, check=True)
    a, b = decode_log(logs[ext]), decode_log(out)
    assert b.frames_read == a.frames_read and not b.violations()
    for name, m in a.messages.items():
        for s in m.signals:
            assert list(b.messages[name].columns[s]) == list(m.columns[s]), (name, s)
        assert b.messages[name].columns["direction"] == m.columns["direction"]


# --- broken logs ----------------------------------------------------------------------


def test_truncated_blf_gives_partial_data_and_says_so(tmp_path, step_run):
    _sess, frames = step_run
    full = write_log(tmp_path / "full.blf", frames * 8)  # several BLF containers
    data = full.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) // 2])
    log = decode_log(cut)
    assert 0 < log.frames_read < len(frames) * 8
    assert not log.complete and "incomplete BLF" in log.problem and "bytes" in log.problem
    whole = decode_log(full)
    n = len(log.messages["PositionFeedback"])
    assert n > 0 and list(log.messages["PositionFeedback"].columns["Position"]) == list(
        whole.messages["PositionFeedback"].columns["Position"][:n])  # what is there is right
    assert main(["decode", str(cut), "-q"]) == 1


def test_garbage_mid_log_stops_there_with_the_frames_before(tmp_path, step_run):
    _sess, frames = step_run
    good = [candump_line(m.timestamp, m.arbitration_id, bytes(m.data)) for m in frames[:100]]
    path = tmp_path / "broken.log"
    path.write_text("\n".join(good[:60] + ["this is not a candump line"] + good[60:]) + "\n")
    log = decode_log(path)
    assert log.frames_read == 60
    assert log.problem.startswith("stopped reading after 60 frames (last timestamp 17000000")
    assert main(["decode", str(path), "-o", str(tmp_path / "broken.csv"), "-q"]) == 1
    assert len((tmp_path / "broken.csv").read_text().splitlines()) == 61


@pytest.mark.parametrize("name, content, message", [
    ("garbage.blf", b"\x00garbage" * 40, "is not a readable Vector BLF file"),
    ("garbage.log", b"hello world\nmore text\n", "no CAN frame could be read as candump .log"),
    ("garbage.asc", b"nothing to see here\n", "no CAN frame could be read as Vector ASC"),
    ("run.xyz", b"", "unknown log format '.xyz'"),
])
def test_unreadable_log_is_one_clear_error(tmp_path, capsys, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(LogError, match=message.replace(".", r"\.").replace("(", r"\(")):
        decode_log(path)
    assert main(["decode", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ehs-hil decode: error:") and message in err[0]


def test_decode_cli_missing_log_and_wrong_dbc(tmp_path, capsys, logs):
    assert main(["decode", str(tmp_path / "nope.blf")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "log file not found" in err[0]
    text = DBC.read_text()
    start = text.index("BO_ 256 DriveCommand")
    end = text.index("BO_ ", start + 1)
    bad = tmp_path / "no_command.dbc"
    bad.write_text(text[:start] + text[end:])
    assert main(["decode", str(logs["blf"]), "--dbc", str(bad), "-o", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "DriveCommand is missing" in err[0]
    assert not (tmp_path / "x.csv").exists()
    assert main(["decode", str(logs["blf"]), "--messages", "PositionFeedback,Nope"]) == 2
    assert "unknown message(s) Nope" in capsys.readouterr().err


# --- tables ---------------------------------------------------------------------------


def test_decode_cli_frame_table_split_and_summary(tmp_path, capsys, logs, step_run):
    _sess, frames = step_run
    out = tmp_path / "run.csv"
    assert main(["decode", str(logs["blf"]), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "PositionFeedback" in text and "E2E violations: none" in text and f"{len(frames)} frames" in text
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(frames)
    first_pos = next(r for r in rows if r["message"] == "PositionFeedback")
    assert first_pos["e2e_status"] == "INITIAL" and first_pos["direction"] == "rx" and first_pos["DriveCommand.ValveCommand"] == ""
    log = decode_log(logs["blf"])
    assert float(first_pos["PositionFeedback.Position"]) == log.messages["PositionFeedback"].columns["Position"][0]
    assert main(["decode", str(logs["blf"]), "-o", str(out), "--split", "--messages", "DriveStatus", "-q"]) == 0
    with (tmp_path / "run.DriveStatus.csv").open() as fh:
        st = list(csv.DictReader(fh))
    assert len(st) == len(log.messages["DriveStatus"]) and {"CRC", "AliveCounter", "DriveState", "e2e_status"} <= set(st[0])
    assert main(["decode", str(logs["blf"]), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["frames"] == len(frames) and doc["messages"]["DriveCommand"]["frames"] == len(log.messages["DriveCommand"])


def test_parquet_without_pyarrow_is_a_clear_error(tmp_path, capsys, logs, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    assert main(["decode", str(logs["blf"]), "-o", str(tmp_path / "x.parquet")]) == 2
    assert "Parquet output needs pyarrow" in capsys.readouterr().err


def test_resampling_is_a_zero_order_hold_of_accepted_frames():
    codec = Codec()
    drive = E2ESession.drive(codec)
    msgs = []
    for k, x in enumerate([1e-3, 2e-3, 3e-3]):
        aid, data = drive.encode(PositionFeedback(x, k))
        if k == 2:
            data = bytes([data[0] ^ 0xFF]) + data[1:]  # bad CRC: a receiver holds 2 mm
        msgs.append(can.Message(timestamp=T0 + 0.0025 * k, arbitration_id=aid, data=data, is_extended_id=False))
    aid, data = drive.encode(PressureFeedback(1e6, 2e6, 21e6))
    msgs.append(can.Message(timestamp=T0 + 0.0030, arbitration_id=aid, data=data, is_extended_id=False))
    log = decode_frames(msgs, codec)
    table = resampled_rows(log, 1e-3, ["PositionFeedback", "PressureFeedback"])
    assert table.header == ["time_s", "PositionFeedback.CommandDelay", "PositionFeedback.SampleIndex", "PositionFeedback.Position",
                            "PressureFeedback.P1", "PressureFeedback.P2", "PressureFeedback.PS"]
    rows = list(table.rows)
    col = table.header.index
    assert [r[0] for r in rows] == [0.0, 0.001, 0.002, 0.003, 0.004, 0.005]
    assert [r[col("PositionFeedback.Position")] for r in rows] == [1e-3, 1e-3, 1e-3, 2e-3, 2e-3, 2e-3]
    assert [r[col("PositionFeedback.SampleIndex")] for r in rows] == [0, 0, 0, 1, 1, 1]
    assert [r[col("PressureFeedback.P1")] for r in rows] == [None, None, None, 1e6, 1e6, 1e6]
    with pytest.raises(LogError):
        resampled_rows(log, 0.0)
    header, kinds, _ = message_rows(log, "PositionFeedback")
    assert header[:4] == ["time_s", "timestamp", "direction", "channel"] and kinds[header.index("SampleIndex")] == "int"
    ft = frame_rows(log)
    assert len(list(ft.rows)) == 4 and len(ft.header) == len(ft.kinds)


# --- the run from a log ---------------------------------------------------------------


def test_trace_from_log_mirrors_the_session(step_run):
    sess, frames = step_run
    tr = trace_from_log(decode_frames(frames), scenarios.step())
    st = sess.trace()
    assert tr.t0_sample_index == sess.t0_sample_index and tr.ended_by == "command word"
    assert len(tr) == len(st["time_s"]) == sess.n_samples and not tr.warnings
    for name in ("time_s", "setpoint_m", "position_m", "p1_pa", "p2_pa"):
        assert np.array_equal(np.asarray(tr.columns[name]), st[name]), name
    assert np.max(np.abs(np.asarray(tr.columns["command_v"]) - st["command_v"])) <= 5e-9  # 1e-8 V LSB
    diag = np.asarray(tr.columns["diag_sample"]) == 1
    assert diag.sum() == len(range(0, sess.n_samples, 10))
    for name, lsb in (("reference_m", 1e-8), ("friction_estimate_n", 0.1), ("z0_hat_m", 1e-8),
                      ("z1_hat_m", 1e-8), ("sigma0_hat", 2.0), ("sigma1_hat", 0.2), ("beta_hat", 0.2)):
        err = np.abs(np.asarray(tr.columns[name])[diag] - st[name][diag])
        assert np.max(err) <= 0.5 * lsb + 1e-12 * np.max(np.abs(st[name])), name


def test_result_from_log_has_the_sessions_metrics_and_feeds_the_report(tmp_path, logs, step_run):
    from ehs_hil.report.build import build_report

    sess, _frames = step_run
    log = tmp_path / "run.blf"
    log.write_bytes(logs["blf"].read_bytes())
    write_sidecar(log, sess)
    res = result_from_log(log)
    assert res.kind == "run" and res.controller == "compensated" and res.scenario == sess.scenario.describe()
    assert res.extra["run_complete"] and res.extra["log_complete"] and res.extra["start_rule"] == "sidecar t0_sample_index"
    want = sess.metrics()
    assert set(res.metrics) == set(want)
    for k, v in want.items():
        assert res.metrics[k] == pytest.approx(v, abs=1e-8), k  # commands differ by the 1e-8 V LSB
    # no sidecar: scenario and controller as arguments, start found as the session finds it
    res2 = result_from_log(logs["log"], "step", "compensated")
    assert res2.metrics["settling_time_s"] == want["settling_time_s"] and len(res2.trace["time_s"]) == sess.n_samples
    with pytest.raises(LogError, match="scenario unknown"):
        result_from_log(logs["log"])
    report = build_report([res, res2], tmp_path / "report", plots=False)
    assert [r["kind"] for r in report["runs"]] == ["run", "run"]
    assert any(row["metric"] == "settling_time_s" for row in report["table"]["rows"])


def test_plot_cli_writes_both_pngs(tmp_path, capsys, logs):
    out = tmp_path / "fig" / "run.png"
    assert main(["plot", str(logs["trc"]), "-o", str(out), "--scenario", "step", "--controller", "compensated"]) == 0
    timing = tmp_path / "fig" / "run.timing.png"
    for p in (out, timing):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 20_000
    assert "wrote" in capsys.readouterr().out
    assert main(["plot", str(logs["trc"]), "-o", str(tmp_path / "x.jpg")]) == 2
