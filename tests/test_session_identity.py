"""Issue 13 items 1 and 3: a run owns a fresh plant (session handshake, session id on the
wire) and both sides check that they speak the same protocol (DBC fingerprint).

Pure tests drive DriveNode and ControllerSession through `pump` (lock step, no bus); the
process tests run `ehs-hil target` and `ehs-hil run` over udp_multicast.
"""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("can")

from test_bridge import ROOT, env, pump, start_target, stop_process, unique_group  # noqa: E402

from ehs_hil import scenarios  # noqa: E402
from ehs_hil.physics.params import SystemParams  # noqa: E402
from ehs_hil.protocol import (  # noqa: E402
    Codec,
    DriveCommand,
    DriveState,
    DriveStatus,
    FaultCode,
    ProtocolError,
    SessionRequest,
    SessionResult,
    control_word,
    Command,
    register_identity_kind,
    status_word,
)
from ehs_hil.protocol.identity import IDENTITY_KINDS, canonical_dbc, identity_from_text  # noqa: E402
from ehs_hil.session import ControllerSession, Phase  # noqa: E402
from sim_target.node import DriveNode, drive_stats  # noqa: E402

T = 1e-3
CODEC = Codec()
DBC = ROOT / "dbc" / "ehs_hil.dbc"
STEP = scenarios.step(duration_s=0.3)


def _session(codec=CODEC, scenario=STEP, **kw) -> ControllerSession:
    return ControllerSession(SystemParams(), "compensated", scenario, T, "lockstep", codec, **kw)


def _dbc_variant(tmp_path: Path, name: str, edit) -> Path:
    text = edit(DBC.read_text())
    path = tmp_path / name
    path.write_text(text)
    return path


def _doubled_position_scale(text: str) -> str:
    old = 'SG_ Position : 32|32@1- (1e-09,0) [-2.147483648|2.147483647] "m"'
    assert old in text
    return text.replace(old, 'SG_ Position : 32|32@1- (2e-09,0) [-4.294967296|4.294967294] "m"')


def _cosmetic(text: str) -> str:
    """Same layout, other file: no comments, another version string, messages reordered."""
    lines = [line for line in text.splitlines() if not line.startswith("CM_ ")]
    text = "\n".join(lines).replace('VERSION "ehs-hil protocol 2"', 'VERSION "a copy"')
    blocks = re.split(r"\n\n(?=BO_ )", text)
    head, messages = blocks[0], blocks[1:]
    tail = messages[-1].split("\n\n", 1)
    messages[-1] = tail[0]
    return "\n\n".join([head, *reversed(messages), *(tail[1:] if len(tail) > 1 else [])]) + "\n"


# --- 1. a run owns a fresh plant -------------------------------------------------------


def test_two_sessions_against_one_drive_start_from_the_same_plant():
    node = DriveNode(SystemParams(), T, "lockstep", CODEC)
    runs = []
    for k in range(2):
        s = _session()
        pump(node, s)
        assert s.completed
        runs.append(s)
        if k == 0:  # between runs the drive times out (what `ehs-hil target` does after 0.5 s)
            node.machine.fault(FaultCode.COMMAND_TIMEOUT)
    first, second = runs
    assert first.metrics() == second.metrics()
    assert first.metrics()["overshoot_pct"] > 0.5  # the nominal step overshoots (0.77 %)
    assert second.session_id != first.session_id and node.sessions_opened == 2
    assert second.counters["fault_resets"] == 1  # the latched fault stays: reset by the controller
    assert [r.result()["session"]["plant"] for r in runs] == ["fresh", "fresh"]
    assert drive_stats(node)["session"]["plant"] == "fresh"


def test_keep_plant_state_is_explicit_and_every_result_says_so():
    node = DriveNode(SystemParams(), T, "lockstep", CODEC, keep_plant_state=True)
    runs = []
    for _ in range(2):
        s = _session()
        pump(node, s)
        runs.append(s)
    # the second step starts where the first ended: no overshoot (the 0.772 % -> 0 %)
    assert runs[0].metrics()["overshoot_pct"] > 0.5 and runs[1].metrics()["overshoot_pct"] < 0.1
    for s in runs:
        assert s.result()["session"]["plant"] == "kept"
        assert any("kept its plant state" in w for w in s.warnings)
    assert drive_stats(node)["session"]["plant"] == "kept"


def test_a_frame_of_an_old_session_is_rejected_and_counted():
    node = DriveNode(SystemParams(), T, "lockstep", CODEC)
    old = _session()
    pump(node, old)
    new = _session(scenario=scenarios.step(duration_s=5.0))
    # run the new session until it is RUNNING
    now = 100.0  # later than the first run (the drive re-sends its status to a new controller)
    to_ctl = node.on_tick(now)
    for _ in range(100000):
        if new.phase is Phase.RUNNING and new._k >= 20:
            break
        now += 1e-5
        to_drive = [f for fid, data in to_ctl for f in new.on_frame(fid, data, now)] + new.on_tick(now)
        to_ctl = [f for fid, data in to_drive for f in node.on_frame(fid, data, now)]
    assert new.session_id != old.session_id == 1
    applied, state, cycle = node.commands_applied, node.state, node.cycle
    # a frame of the old session that passes E2E (CRC and, by chance, the counter): the
    # session id alone rejects it
    stale = new.e2e.encode(DriveCommand(control_word(Command.ENABLE_ACTIVE), 5.0, 0, old.session_id))
    assert node.on_frame(*stale, now) == []
    assert node.commands_wrong_session == 1 and node.e2e.violations["WRONG_SESSION"] == 1
    assert (node.commands_applied, node.state, node.cycle, node.valve_setpoint_v != 5.0) == (applied, state, cycle, True)
    # a second controller cannot take the armed drive: refused BUSY, counted
    intruder = _session()
    intruder.session_id = 77
    out = node.on_frame(*intruder._request(now)[0], now)
    answers = [CODEC.decode(fid, data).record for fid, data in out]
    assert answers[0].result == SessionResult.BUSY and node.sessions_refused["BUSY"] == 1
    assert node.session_id == new.session_id and node.state is DriveState.ACTIVE
    # controller side: a DriveStatus of the old session is rejected and counted, not acted on
    for _ in range(2):
        frame = node.e2e.encode(DriveStatus(status_word(DriveState.FAULT), int(FaultCode.USER_STOP),
                                            DriveState.FAULT, 0.0, 0, old.session_id))
        assert new.on_frame(*frame, now) == []
    assert new.phase is Phase.RUNNING and new.counters["wrong_session_frames"] == 2
    assert new.e2e.violations["WRONG_SESSION"] == 2


def _run_json(group: str, tmp_path: Path, name: str, *extra: str) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path / f"{name}.json"
    r = subprocess.run([sys.executable, "-m", "ehs_hil", "run", "-c", group, "--mode", "lockstep",
                        "--scenario", "step", "--controller", "compensated", "--json", str(out), *extra],
                       capture_output=True, text=True, env=env(), cwd=ROOT, timeout=120)
    return r, (json.loads(out.read_text()) if out.exists() else {})


def test_two_runs_in_a_row_against_one_target_give_identical_metrics(tmp_path):
    """The issue's case: the second `run` against a running lock-step target started from
    the first run's plant (step overshoot 0.772 % -> 0 %)."""
    group = unique_group()
    stats = tmp_path / "target.json"
    target, log = start_target(["-c", group, "--mode", "lockstep"], tmp_path, "--stats-json", str(stats))
    try:
        (r1, a), (r2, b) = _run_json(group, tmp_path, "first"), _run_json(group, tmp_path, "second")
    finally:
        assert stop_process(target) == 0, log.read_text()
    assert r1.returncode == 0 and r2.returncode == 0, r1.stderr + r2.stderr
    assert a["metrics"]["overshoot_pct"] > 0.5
    assert a["metrics"] == b["metrics"]
    assert a["extra"]["session"]["plant"] == b["extra"]["session"]["plant"] == "fresh"
    assert a["extra"]["session"]["id"] != b["extra"]["session"]["id"]
    drive = json.loads(stats.read_text())["session"]
    assert drive["sessions_opened"] == 2 and drive["plant"] == "fresh"


# --- 3. protocol identity ----------------------------------------------------------------


def test_the_fingerprint_is_the_layout_not_the_file(tmp_path):
    same = Codec(_dbc_variant(tmp_path, "cosmetic.dbc", _cosmetic))
    assert same.identity.fingerprint == CODEC.identity.fingerprint
    assert same.identity.text == CODEC.identity.text and re.fullmatch(r"dbc:[0-9a-f]{8}", CODEC.identity.text)
    doubled = Codec(_dbc_variant(tmp_path, "doubled.dbc", _doubled_position_scale))
    assert doubled.identity.fingerprint != CODEC.identity.fingerprint
    # every field that changes what a frame means changes the canonical text
    for old, new in (('"N*s/m"', '"kN*s/m"'), ('1 "COMMAND_TIMEOUT"', '1 "OTHER"'),
                     ('BA_ "E2EDataID" BO_ 256 57600', 'BA_ "E2EDataID" BO_ 256 57700'),
                     ("SG_ ValveActual : 40|24@1- (2e-06,0)", "SG_ ValveActual : 40|24@1- (1e-06,0)")):
        text = DBC.read_text()
        assert old in text, old
        other = Codec(_dbc_variant(tmp_path, "other.dbc", lambda t: t.replace(old, new)))
        assert canonical_dbc(other.database) != canonical_dbc(CODEC.database), old
        assert other.identity.fingerprint != CODEC.identity.fingerprint, old


def test_the_handshake_layout_is_pinned(tmp_path):
    moved = _dbc_variant(tmp_path, "moved.dbc", lambda t: t.replace(
        'SG_ Fingerprint : 32|32@1+ (1,0) [0|4294967295] "" Drive',
        'SG_ Fingerprint : 32|32@1+ (2,0) [0|8589934590] "" Drive'))
    with pytest.raises(ProtocolError, match="SessionRequest: signal Fingerprint: must start at bit 32 with scale 1"):
        Codec(moved)


def test_other_drive_links_announce_their_identity_the_same_way():
    register_identity_kind("canopen-eds", 2)
    try:
        ident = identity_from_text("canopen-eds", "6064h position actual value, INT32, inc\n", "axis.eds")
        assert ident.text.startswith("canopen-eds:") and ident.wire[0] == 2
        with pytest.raises(ValueError, match="already"):
            register_identity_kind("mapping", 2)
        # a drive with that identity refuses our DBC controller like any other mismatch
        req = SessionRequest(5, ident.fingerprint, ident.code)
        assert not CODEC.identity.matches(req.identity_kind, req.fingerprint)
    finally:
        IDENTITY_KINDS.pop("canopen-eds", None)


def test_a_controller_with_another_dbc_is_refused_before_anything_is_armed(tmp_path):
    doubled = Codec(_dbc_variant(tmp_path, "doubled.dbc", _doubled_position_scale))
    node = DriveNode(SystemParams(), T, "lockstep", CODEC)
    s = _session(codec=doubled)
    states = set()
    now, to_ctl = 0.0, node.on_tick(0.0)
    for _ in range(20000):
        if s.finished:
            break
        now += 1e-5
        to_drive = [f for fid, data in to_ctl for f in s.on_frame(fid, data, now)] + s.on_tick(now)
        to_ctl = [f for fid, data in to_drive for f in node.on_frame(fid, data, now)] + node.on_tick(now)
        states.add(node.state)
    assert s.fault is not None and s.fault.kind == "PROTOCOL_MISMATCH" and s.exit_status == 2
    assert doubled.identity.text in s.fault.detail and CODEC.identity.text in s.fault.detail
    assert s.counters["session_requests"] >= 1 and s._k == 0
    assert states <= {DriveState.INIT} and node.valve_setpoint_v == 0.0 and node.commands_applied == 0
    assert node.sessions_refused["PROTOCOL_MISMATCH"] >= 1 and node.sessions_opened == 0
    assert len(node.notices) == 1 and "refused session" in node.notices[0]


def test_run_with_a_doubled_position_scale_exits_2_with_one_line(tmp_path):
    """The issue's case: such a controller "completed" with 37.9 % overshoot."""
    doubled = _dbc_variant(tmp_path, "doubled.dbc", _doubled_position_scale)
    group = unique_group()
    target, log = start_target(["-c", group, "--mode", "lockstep"], tmp_path)
    try:
        r, result = _run_json(group, tmp_path, "mismatch", "--dbc", str(doubled), "--connect-timeout-s", "3")
    finally:
        assert stop_process(target) == 0, log.read_text()
    assert r.returncode == 2, r.stdout + r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "FAULT PROTOCOL_MISMATCH" in lines[0], r.stderr
    assert result["extra"]["fault"]["kind"] == "PROTOCOL_MISMATCH" and result["extra"]["samples_run"] == 0
    assert "refused session" in log.read_text()
    assert "state INIT" in log.read_text().splitlines()[-1]  # never armed


# --- the fault table's rows for these (tools/fault_table.py, docs/faults.md) -------------


def test_lab_a_stale_session_command_is_counted_not_applied():
    from hil_testkit.faultlab import run_lab

    run = run_lab(foreign_command_s=0.15)
    # the drive's COMMAND_TIMEOUT after the run ended is the controller leaving, not this frame
    assert run.session.completed and (run.drive_fault is None or run.drive_fault[0] > run.session_end_s())
    assert run.node.commands_wrong_session == 1 and run.node.e2e.violations["WRONG_SESSION"] == 1
    assert all(v != 5.0 for _, v in run.valve)  # never on the valve


def test_lab_protocol_mismatch_is_refused_at_the_handshake(tmp_path):
    from hil_testkit.faultlab import run_lab

    doubled = Codec(_dbc_variant(tmp_path, "doubled.dbc", _doubled_position_scale))
    run = run_lab(controller_codec=doubled)
    s = run.session
    assert s.fault.kind == "PROTOCOL_MISMATCH" and s.exit_status == 2 and s._k == 0
    assert {st for _, st, _ in run.drive_states} <= {DriveState.INIT} and run.commands_applied_at == []
    assert all(v == 0.0 for _, v in run.valve)
