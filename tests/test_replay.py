"""`ehs-hil replay`: a lock-step log replays bit-exactly; a changed gain, another
controller or a changed parameter file shows where and by how much the commands diverge;
bad input is one line and exit 2. Pure core in process, the command on a real lock-step
run over udp_multicast (ehs-hil target + ehs-hil run --log, separate processes)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

can = pytest.importorskip("can")

from ehs_hil import scenarios  # noqa: E402
from ehs_hil.cli.main import main  # noqa: E402
from ehs_hil.physics.params import SystemParams  # noqa: E402
from ehs_hil.logs.replay import ReplayError, ReplaySetup, ReplayStop, frames_from_messages, replay, setup_from_sidecar  # noqa: E402
from test_bridge import CODEC, ID, start_run, start_target, stop_process, unique_group  # noqa: E402
from test_logs import lockstep_run  # noqa: E402


# --- the pure core --------------------------------------------------------------------


@pytest.fixture(scope="module")
def inprocess():
    sess, frames = lockstep_run(scenarios.step(duration_s=0.2))
    return sess, frames_from_messages(frames)


def setup_for(sess, **changes) -> ReplaySetup:
    kw = dict(scenario=sess.scenario, controller=sess.controller_kind, period_s=sess.period_s, mode=sess.mode,
              params=sess.params, start_frame=0)
    kw.update(changes)
    return ReplaySetup(**kw)


def test_core_replays_an_in_process_lockstep_run_bit_exactly(inprocess):
    sess, frames = inprocess
    rep = replay(frames, setup_for(sess))
    assert rep["identical"] and rep["first_divergence"] is None
    cmd = rep["messages"]["DriveCommand"]
    assert cmd["recorded"] == cmd["replayed"] == sum(1 for f in frames if f.arbitration_id == ID["DriveCommand"])
    assert cmd["differing_frames"] == 0 and cmd["max_abs_diff_v"] == 0.0
    assert rep["session"]["status"] == "completed" and rep["session"]["t0_sample_index"] == sess.t0_sample_index
    # the in-process loop sends at the time the log shows: even the timing diagnostics agree
    assert rep["messages"]["ControllerDiagTiming"]["identical"]


def test_core_reports_where_a_changed_gain_diverges(inprocess):
    sess, frames = inprocess
    params = sess.params.replace(controller__k_per_s=sess.params.controller.k_per_s * 1.05)
    rep = replay(frames, setup_for(sess, params=params))
    assert not rep["identical"]
    first = rep["first_divergence"]
    assert first["message"] == "DriveCommand" and first["phase"] == "RUNNING"
    assert first["scenario_time_s"] == 0.0 and first["sample_index"] == sess.t0_sample_index
    cmd = rep["messages"]["DriveCommand"]
    t0_frame = next(i for i, f in enumerate(frames) if f.arbitration_id == ID["PositionFeedback"]
                    and CODEC.decode(f.arbitration_id, f.data).record.sample_index == sess.t0_sample_index)
    arming = sum(1 for f in frames[:t0_frame] if f.arbitration_id == ID["DriveCommand"])
    assert first["index"] == arming > 0  # the arming commands do not depend on the gain
    assert first["difference_v"] != 0.0 and cmd["max_abs_diff_v"] >= abs(first["difference_v"]) > 0
    assert cmd["differing_frames"] > 0.9 * sess.result()["samples_run"]


def test_core_applies_a_recorded_stop_where_it_came(inprocess):
    """A stop in the middle of the log: the same DISABLE frame at the same place."""
    sess, frames = inprocess
    cut = next(i for i, f in enumerate(frames) if f.arbitration_id == ID["DriveCommand"]) + 60
    # the log as a run stopped before frame `cut` would have it: inputs up to there, then
    # the null command the stop sent
    from ehs_hil.session import ControllerSession

    live = ControllerSession(sess.params, sess.controller_kind, sess.scenario, sess.period_s, sess.mode, CODEC)
    out = []
    for f in frames[:cut]:
        if f.arbitration_id in (ID["PositionFeedback"], ID["PressureFeedback"], ID["DriveStatus"]):
            out.append(f)
            for aid, data in live.on_frame(f.arbitration_id, f.data, f.timestamp):
                out.append(f._replace(arbitration_id=aid, data=data))
    at = len(out)
    for aid, data in live.stop("SIGINT", out[-1].timestamp):
        out.append(out[-1]._replace(arbitration_id=aid, data=data))
    rep = replay(out, setup_for(sess, stop=ReplayStop("SIGINT", at, None)))
    assert rep["identical"], rep["first_divergence"]
    assert rep["session"]["stop_signal"] == "SIGINT"
    without = replay(out, setup_for(sess))
    assert not without["identical"]  # without the stop the replay keeps running: one frame missing
    assert without["messages"]["DriveCommand"]["missing"] == 1


def test_setup_needs_a_sidecar_or_the_options():
    with pytest.raises(ReplayError, match="no sidecar saying what the run was: give --scenario, --controller, --mode"):
        setup_from_sidecar(None)
    with pytest.raises(ReplayError, match="target's log"):
        setup_from_sidecar({"role": "target", "mode": "lockstep"})
    s = setup_from_sidecar(None, scenario="step", controller="pid", mode="lockstep")
    assert s.params == SystemParams() and s.start_frame is None and s.sources["controller"] == "option"


# --- the command, on a real lock-step run ------------------------------------------------


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """`ehs-hil target --mode lockstep` + `ehs-hil run --mode lockstep --log run.log`."""
    tmp = tmp_path_factory.mktemp("replay")
    group = unique_group()
    run = start_run(["-c", group], tmp, "--mode", "lockstep", "--scenario", "step", "--duration-s", "0.3",
                    "--controller", "compensated", "--log", str(tmp / "run.log"), "--json", str(tmp / "run.json"),
                    "-q", "--connect-timeout-s", "30")
    end = time.monotonic() + 30
    while not (tmp / "run.log.json").exists():  # controller listening before the drive starts
        assert run.poll() is None and time.monotonic() < end, run.stderr.read()
        time.sleep(0.01)
    target, tlog = start_target(["-c", group, "--mode", "lockstep"], tmp)
    try:
        assert run.wait(60) == 0, run.stderr.read()
    finally:
        stop_process(run)
        assert stop_process(target) == 0, tlog.read_text()
    return tmp


def test_replay_of_a_lockstep_log_is_bit_exact(recorded, capsys):
    log = recorded / "run.log"
    rc = main(["replay", str(log), "--json", str(recorded / "same.json")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "verdict: IDENTICAL (bit-exact)" in out
    rep = json.loads((recorded / "same.json").read_text())
    sent = [m for m in can.LogReader(str(log)) if m.arbitration_id == ID["DriveCommand"]]
    cmd = rep["messages"]["DriveCommand"]
    assert cmd["recorded"] == cmd["replayed"] == len(sent) and cmd["differing_frames"] == 0
    for name in ("ControllerDiagTracking", "ControllerDiagObserver", "ControllerDiagAdaptation"):
        assert rep["messages"][name]["identical"] and rep["messages"][name]["recorded"] == 31, name
    assert rep["session"]["samples_run"] == 301 and rep["sources"]["params"] == "sidecar"
    own = json.loads((recorded / "run.json").read_text())
    assert rep["session"]["t0_sample_index"] == own["extra"]["t0_sample_index"]


def test_replay_with_one_gain_changed_reports_the_divergence(recorded, capsys, tmp_path):
    params = tmp_path / "k.toml"
    params.write_text("[controller]\nk_per_s = 315.0\n")  # 300 recorded
    rc = main(["replay", str(recorded / "run.log"), "--params", str(params), "--json", str(tmp_path / "k.json")])
    out = capsys.readouterr().out
    assert rc == 1, out
    rep = json.loads((tmp_path / "k.json").read_text())
    first = rep["first_divergence"]
    t0 = rep["session"]["t0_sample_index"]
    assert first["message"] == "DriveCommand" and first["sample_index"] == t0 and first["scenario_time_s"] == 0.0
    cmd = rep["messages"]["DriveCommand"]
    assert cmd["max_abs_diff_v"] > 1e-3 and cmd["rms_diff_v"] > 0 and cmd["differing_frames"] > 250
    assert first["recorded"]["valve_command_v"] != first["replayed"]["valve_command_v"]
    assert f"first divergence: DriveCommand #{first['index']}, sample index {t0}, t = 0.0000 s" in out
    assert "verdict: DIVERGED" in out and rep["sources"]["params"] == "option"
    # another controller: diverges too
    assert main(["replay", str(recorded / "run.log"), "--controller", "pid", "-q"]) == 1


@pytest.mark.parametrize("case", ["missing", "garbage", "no-sidecar", "bad-params", "extension"])
def test_bad_input_is_one_line_and_exit_2(recorded, capsys, tmp_path, case):
    log = recorded / "run.log"
    args = ["replay"]
    if case == "missing":
        args.append(str(tmp_path / "nope.blf"))
    elif case == "garbage":
        lines = log.read_text().splitlines(keepends=True)
        bad = tmp_path / "run.log"
        bad.write_text("".join(lines[:300]) + "this is not candump\n" + "".join(lines[300:]))
        (tmp_path / "run.log.json").write_text((recorded / "run.log.json").read_text())
        args.append(str(bad))
    elif case == "no-sidecar":
        bare = tmp_path / "bare.log"
        bare.write_text(log.read_text())
        args.append(str(bare))
    elif case == "bad-params":
        p = tmp_path / "p.toml"
        p.write_text("[controller]\nk_per_s = 'fast'\n")
        args += [str(log), "--params", str(p)]
    else:
        other = tmp_path / "run.txt"
        other.write_text("x")
        args.append(str(other))
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ehs-hil replay: error: ") and "\n" not in err, err
    print(err)


def test_to_bus_plays_the_recorded_frames_with_their_timing(recorded, tmp_path):
    """`--to-bus --frames inputs`: the drive's frames of the log, in order, with the recorded gaps."""
    import subprocess
    import sys

    from ehs_hil.transport import open_bus
    from test_bridge import ROOT, env

    log = recorded / "run.log"
    group = unique_group()
    observer = open_bus(channel=group)
    try:
        proc = subprocess.Popen([sys.executable, "-m", "ehs_hil", "replay", str(log), "--to-bus", "-c", group,
                                 "--frames", "inputs", "--json", str(tmp_path / "played.json")],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(), cwd=ROOT)
        got = []
        while True:
            msg = observer.recv(0.5)
            if msg is not None:
                got.append(msg)
            elif proc.poll() is not None:
                break
    finally:
        observer.shutdown()
    out, err = proc.communicate(10)
    assert proc.returncode == 0, err
    from ehs_hil.logs.replay import INPUT_MESSAGES

    inputs = {ID[n] for n in INPUT_MESSAGES}  # what the controller receives, the session answer included
    ref = [m for m in can.LogReader(str(log)) if m.arbitration_id in inputs]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in ref]
    played = json.loads((tmp_path / "played.json").read_text())
    assert played["sent"] == len(ref) and played["send_errors"] == 0
    span_ref, span_got = ref[-1].timestamp - ref[0].timestamp, got[-1].timestamp - got[0].timestamp
    assert span_got == pytest.approx(span_ref, abs=0.05)  # original timing, not back to back
    print(out.strip())
