"""Issue 13 item 2: an incomplete log is never a silent result.

One lock-step step run over udp_multicast records run.blf (with its sidecar); the cases
are cut from it: the BLF cut with `head -c`, a text log missing its last frames, a text
log whose sidecar says the run was longer, a `can.logger`-style capture (no sidecar)
missing its last commands. `report`, `plot` and `replay` must say INCOMPLETE in their
output and JSON and exit 3 unless --allow-incomplete; replay never says IDENTICAL.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

can = pytest.importorskip("can")

from test_bridge import ROOT, env, start_target, stop_process, unique_group  # noqa: E402

from ehs_hil.cli.main import main  # noqa: E402
from ehs_hil.logs.decode import decode_log, log_completeness
from ehs_hil.logs.sidecar import read_sidecar
from ehs_hil.report.from_log import result_from_log  # noqa: E402
from ehs_hil.protocol import Codec  # noqa: E402

CMD_ID = Codec().frame_id("DriveCommand")


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("incomplete")
    group = unique_group()
    target, tlog = start_target(["-c", group, "--mode", "lockstep"], tmp)
    try:
        r = subprocess.run([sys.executable, "-m", "ehs_hil", "run", "-c", group, "--mode", "lockstep",
                            "--scenario", "step", "--controller", "compensated", "--log", str(tmp / "run.blf"),
                            "--json", str(tmp / "run.json"), "-q"],
                           capture_output=True, text=True, env=env(), cwd=ROOT, timeout=120)
    finally:
        assert stop_process(target) == 0, tlog.read_text()
    assert r.returncode == 0, r.stderr
    msgs = list(can.LogReader(str(tmp / "run.blf")))
    out = {"dir": tmp, "full": tmp / "run.blf", "n": len(msgs)}
    # head -c of the BLF, its sidecar beside it
    data = (tmp / "run.blf").read_bytes()
    (tmp / "cut.blf").write_bytes(data[: len(data) // 2])
    shutil.copy(tmp / "run.blf.json", tmp / "cut.blf.json")
    out["cut"] = tmp / "cut.blf"

    def write_log(name: str, messages) -> Path:
        path = tmp / name
        with can.Logger(str(path)) as writer:
            for m in messages:
                writer.on_message_received(m)
        return path

    # the whole run as a text log with the sidecar (complete), and without its last 300 frames
    out["full_log"] = write_log("full.log", msgs)
    shutil.copy(tmp / "run.blf.json", tmp / "full.log.json")
    out["short_log"] = write_log("short.log", msgs[:-300])
    shutil.copy(tmp / "run.blf.json", tmp / "short.log.json")
    # a capture by can.logger (no sidecar) that missed the last 40 commands (and the disarm)
    cmd_rows = [i for i, m in enumerate(msgs) if m.arbitration_id == CMD_ID]
    gone = set(cmd_rows[-40:])
    out["capture"] = write_log("capture.log", [m for i, m in enumerate(msgs) if i not in gone])
    return out


def _cli(capsys, *argv) -> tuple[int, str, str]:
    rc = main(list(argv))
    got = capsys.readouterr()
    return rc, got.out, got.err


def test_the_complete_log_is_complete(logs, capsys):
    decoded = decode_log(logs["full"])
    comp = log_completeness(decoded, read_sidecar(logs["full"]))
    assert comp.complete and comp.verdict == "COMPLETE" and comp.frames_read == comp.frames_recorded == logs["n"]
    res = result_from_log(logs["full"])
    assert res.extra["completeness"]["complete"], res.extra["completeness"]
    tmp = logs["dir"]
    rc, out, _ = _cli(capsys, "report", str(logs["full"]), "--out", str(tmp / "rep_full"), "--no-plots")
    assert rc == 0 and "INCOMPLETE" not in out
    assert json.loads((tmp / "rep_full" / "report.json").read_text())["incomplete"] == []
    rc, out, _ = _cli(capsys, "replay", str(logs["full"]), "--json", str(tmp / "rp_full.json"))
    assert rc == 0 and "verdict: IDENTICAL (bit-exact)" in out
    assert json.loads((tmp / "rp_full.json").read_text())["complete"] is True
    assert result_from_log(logs["full_log"]).extra["completeness"]["complete"]


def test_a_cut_blf_is_incomplete_for_report_plot_and_replay(logs, capsys):
    tmp = logs["dir"]
    comp = result_from_log(logs["cut"]).extra["completeness"]
    assert not comp["complete"] and comp["samples"] < comp["samples_expected"] == 501
    assert any("incomplete BLF" in r for r in comp["reasons"]) and any("still running" in r for r in comp["reasons"])

    rc, out, _ = _cli(capsys, "report", str(logs["cut"]), "--out", str(tmp / "rep_cut"), "--no-plots")
    assert rc == 3 and "INCOMPLETE: step / compensated" in out
    doc = json.loads((tmp / "rep_cut" / "report.json").read_text())
    assert doc["incomplete"] and doc["runs"][0]["completeness"]["verdict"] == "INCOMPLETE"
    rc, out, _ = _cli(capsys, "report", str(logs["cut"]), "--out", str(tmp / "rep_cut2"), "--no-plots",
                      "--allow-incomplete")
    assert rc == 0 and "INCOMPLETE" in out

    rc, out, err = _cli(capsys, "plot", str(logs["cut"]), "-o", str(tmp / "cut.png"), "--json", str(tmp / "plot.json"))
    assert rc == 3 and "INCOMPLETE" in err and "INCOMPLETE" in out
    assert json.loads((tmp / "plot.json").read_text())["completeness"]["complete"] is False
    assert _cli(capsys, "plot", str(logs["cut"]), "-o", str(tmp / "cut2.png"), "--allow-incomplete")[0] == 0

    rc, out, _ = _cli(capsys, "replay", str(logs["cut"]), "--json", str(tmp / "rp_cut.json"))
    assert rc == 3 and "IDENTICAL (bit-exact)" not in out
    assert "verdict: INCOMPLETE" in out
    doc = json.loads((tmp / "rp_cut.json").read_text())
    assert doc["identical"] is False and doc["complete"] is False and doc["verdict"].startswith("incomplete")
    assert doc["compared_identical"] is True  # what is there still replays bit-exactly
    rc, out, _ = _cli(capsys, "replay", str(logs["cut"]), "--allow-incomplete")
    assert rc == 0 and "verdict: INCOMPLETE" in out


def test_a_log_missing_its_last_frames_is_incomplete(logs, capsys):
    comp = result_from_log(logs["short_log"]).extra["completeness"]
    assert not comp["complete"]
    assert any("frames were written" in r for r in comp["reasons"])  # the sidecar says the run was longer
    rc, out, _ = _cli(capsys, "replay", str(logs["short_log"]))
    assert rc == 3 and "verdict: INCOMPLETE" in out and "IDENTICAL (bit-exact)" not in out


def test_a_capture_missing_its_last_commands_is_incomplete(logs, capsys):
    """can.logger output: no sidecar, scenario given on the command line."""
    tmp = logs["dir"]
    res = result_from_log(logs["capture"], "step", "compensated", period_s=1e-3)
    comp = res.extra["completeness"]
    assert not comp["complete"] and any("no DriveCommand" in r or "still running" in r for r in comp["reasons"])
    rc, out, _ = _cli(capsys, "report", str(logs["capture"]), "--scenario", "step", "--controller", "compensated",
                      "--out", str(tmp / "rep_capture"), "--no-plots")
    assert rc == 3 and "INCOMPLETE" in out
