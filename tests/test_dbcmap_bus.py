"""Link `dbcmap` over a real bus: `ehs-hil target --link dbcmap` and `ehs-hil run --link
dbcmap` as two processes, lock step, for both example axes (udp_multicast here; the same
tests marked `vcan` run on SocketCAN vcan0 through tools/with-vcan0). The PLC run is also
recorded, and its frames decoded by plain cantools with the user's DBC give the trace."""

from __future__ import annotations

import json

import can
import cantools
import numpy as np
import pytest

from ehs_hil.report.results import read_result as load_result
from test_bridge import ROOT, start_run, start_target, stop_process, unique_group

AXES = ROOT / "axes"


def _bus(interface: str) -> list[str]:
    return ["-i", "udp_multicast", "-c", unique_group()] if interface == "udp_multicast" else ["-i", "socketcan",
                                                                                              "-c", "vcan0"]


def _mapped_step(tmp_path, axis: str, interface: str, log: bool = False):
    bus = _bus(interface)
    target, target_log = start_target(bus, tmp_path, "--link", "dbcmap", "--map", axis, "--mode", "lockstep")
    out = tmp_path / f"{axis}.json"
    extra = ["--log", str(tmp_path / f"{axis}.blf")] if log else []
    try:
        run = start_run(bus, tmp_path, "--link", "dbcmap", "--map", axis, "--mode", "lockstep", "--scenario", "step",
                        "--controller", "compensated", "--json", str(out), "-q", *extra)
        stdout, stderr = run.communicate(timeout=120)
    finally:
        target_status = stop_process(target)
    assert run.returncode == 0, f"{stdout}\n{stderr}\n{target_log.read_text()}"
    # SIGTERM: the target stops cleanly with its summary line (it crashed there before)
    assert target_status == 0 and "stopped (SIGTERM) dbcmap target" in target_log.read_text(), target_log.read_text()
    return load_result(out), stderr, target_log.read_text()


def _check_step(result, stderr, target_text, axis):
    m = result.metrics
    assert m["settling_time_s"] <= 0.04 and m["overshoot_pct"] <= 8.0, m
    assert result.extra["status"] == "completed"
    assert result.quality["ok"] and result.quality["quantum_m"] == result.extra["wire_quantisation"]["position_m"]
    if axis == "bare_drive":  # said loudly by both processes, before anything ran
        assert stderr.count("warning: UNPROTECTED message") == 3
        assert target_text.count("warning: UNPROTECTED message") == 3
    assert result.extra["wire_quantisation"]["position_m"] == pytest.approx(1e-6 if axis == "plc_gateway" else 1e-7)


def _cantools_check(result, log_path):
    """Every PLC_Feedback in the log, decoded by cantools alone (mm -> m, bar -> Pa by hand),
    against the trace the controller recorded."""
    db = cantools.database.load_file(str(AXES / "plc_gateway.dbc"))
    feedback = db.get_message_by_name("PLC_Feedback")
    theirs = []
    last = None
    resent = 0
    for msg in can.LogReader(str(log_path)):
        if msg.arbitration_id == feedback.frame_id and not msg.is_error_frame:
            data = bytes(msg.data)
            if data == last:
                # the target's lock-step re-send (it waited 50 ms for a command: same bytes,
                # same Alive counter), the same sample again, as the link takes it
                resent += 1
                continue
            last = data
            v = feedback.decode(data)
            theirs.append((v["ActPos"] * 1e-3, v["PressA"] * 1e5, v["PressB"] * 1e5))
    theirs = np.array(theirs)
    tr = result.trace
    ours = np.column_stack([tr["position_m"], tr["p1_pa"], tr["p2_pa"]])
    n = len(ours)
    assert n > 400 and len(theirs) >= n
    match = [k for k in range(len(theirs) - n + 1) if np.allclose(theirs[k:k + n], ours, rtol=0, atol=1e-9)]
    if not match:  # say where the best alignment parts (the log is kept under tmp_path)
        best = max(range(len(theirs) - n + 1),
                   key=lambda k: int(np.argmin(np.all(np.isclose(theirs[k:k + n], ours, rtol=0, atol=1e-9), axis=1))))
        same = np.all(np.isclose(theirs[best:best + n], ours, rtol=0, atol=1e-9), axis=1)
        first = int(np.argmin(same))
        raise AssertionError(f"the trace is not a contiguous run of the logged PLC_Feedback frames: {len(theirs)} "
                             f"frames ({resent} re-sends left out), trace {n} samples; best run from frame {best} "
                             f"parts at sample {first}: log {theirs[best + first]} vs trace {ours[first]}")


def _decode_with_the_mapping(log_path, result):
    """`ehs-hil decode` reads a mapped log with the mapping its sidecar names: every frame
    accepted (lock-step re-sends as RESENT), positions in metres equal to the trace's."""
    import csv

    from ehs_hil.cli.main import main

    out = log_path.with_suffix(".csv")
    assert main(["decode", str(log_path), "-o", str(out), "-q"]) == 0
    rows = list(csv.DictReader(out.open()))
    assert {r["message"] for r in rows} == {"PLC_Feedback", "PLC_Status", "HIL_Command"}
    assert all(r["accepted"] == "1" and r["status"] in ("OK", "INITIAL", "RESENT") for r in rows)
    positions = np.array([float(r["position_m"]) for r in rows if r["message"] == "PLC_Feedback"])
    trace = result.trace["position_m"]
    assert any(np.allclose(positions[k:k + len(trace)], trace, rtol=0, atol=1e-12)
               for k in range(len(positions) - len(trace) + 1))
    commands = [r for r in rows if r["message"] == "HIL_Command" and r["active"] == "1"]
    assert len(commands) >= len(trace)


@pytest.mark.parametrize("axis", ["plc_gateway", "bare_drive"])
def test_mapped_axis_lockstep_over_udp_multicast(tmp_path, axis):
    result, stderr, target_text = _mapped_step(tmp_path, axis, "udp_multicast", log=axis == "plc_gateway")
    _check_step(result, stderr, target_text, axis)
    if axis == "plc_gateway":
        _cantools_check(result, tmp_path / "plc_gateway.blf")
        sidecar = json.loads((tmp_path / "plc_gateway.blf.json").read_text())
        assert sidecar["link"] == "dbcmap" and sidecar["protocol"].startswith("dbcmap:")
        assert "[inputs.position]" in sidecar["mapping_text"]  # the mapping travels with the log
        assert sidecar["exit"]["status"] == "completed"
        _decode_with_the_mapping(tmp_path / "plc_gateway.blf", result)
        # plot, report and replay of a mapped log: tests/test_other_link_logs.py


@pytest.mark.vcan
@pytest.mark.parametrize("axis", ["plc_gateway", "bare_drive"])
def test_mapped_axis_lockstep_over_vcan0(tmp_path, axis):
    result, stderr, target_text = _mapped_step(tmp_path, axis, "socketcan", log=axis == "plc_gateway")
    _check_step(result, stderr, target_text, axis)
    if axis == "plc_gateway":
        _cantools_check(result, tmp_path / "plc_gateway.blf")


# --- real time -------------------------------------------------------------------------

RT_SUPERVISION = ["--sensor-timeout-cycles", "20", "--status-timeout-cycles", "10"]


def _mapped_realtime_step(tmp_path, axis: str, attempts: int = 3):
    """A 1 kHz real-time compensated step of a mapped axis, two processes over udp_multicast;
    retried (up to `attempts`) while a run faults or misses a deadline, i.e. while the shared
    machine did not give it clean timing (the pattern of test_bridge.realtime_step, with
    its relaxed supervision: 20 periods, 50 ms command timeout). Returns the first clean run,
    or the last one, and the texts of every attempt."""
    seen = []
    for attempt in range(attempts):
        bus = _bus("udp_multicast")
        target, target_log = start_target(bus, tmp_path, "--link", "dbcmap", "--map", axis, "--mode", "realtime",
                                          "--command-timeout-s", "0.05", name=f"{axis}-target{attempt}")
        out = tmp_path / f"{axis}-rt{attempt}.json"
        try:
            run = start_run(bus, tmp_path, "--link", "dbcmap", "--map", axis, "--mode", "realtime", "--scenario",
                            "step", "--controller", "compensated", "--json", str(out), "-q", *RT_SUPERVISION)
            _, stderr = run.communicate(timeout=120)
        finally:
            target_status = stop_process(target)
        target_text = target_log.read_text()
        result = load_result(out) if out.exists() else None
        timing = result.extra.get("timing", {}) if result is not None else {}
        clean = run.returncode in (0, 3) and result is not None and result.extra["status"] == "completed" \
            and timing.get("missed_deadlines") == 0
        line = (f"{axis} realtime attempt {attempt}: exit {run.returncode}, "
                + (f"settling {result.metrics['settling_time_s']}, overshoot {result.metrics['overshoot_pct']:.2f} %, "
                   f"latency p50 {timing['latency_us']['p50']:.0f} us p99 {timing['latency_us']['p99']:.0f} us, "
                   f"missed {timing['missed_deadlines']}, delay model "
                   f"{(result.extra['shell'].get('command_delay_estimate_s') or 0) * 1e6:.0f} us"
                   if timing.get("latency_us") else stderr.strip().splitlines()[-1:]))
        print(line)
        print(target_text.strip().splitlines()[-1])
        seen.append(line)
        if clean:
            break
    return result, stderr, target_text, target_status, seen


@pytest.mark.realtime
@pytest.mark.parametrize("axis", ["plc_gateway", "bare_drive"])
def test_mapped_axis_realtime_1khz_over_udp_multicast(tmp_path, axis):
    """Issue 11 item 4: the mirrored drive tests a user's DBC in real time too. The drive's
    own clock, the command acting from its arrival, the controller's delay model following
    its own sample-to-command latency (a user's DBC reports no delay). The issue's step
    bounds are asserted on the first clean run (no missed deadline); opt in
    (`pytest -m realtime`), as the other 1 kHz tests, since a loaded host can miss them all.
    As test_bridge's 1 kHz test: the bounds on the first clean run, or on the last one when
    none was clean (the missed deadlines are printed, not asserted)."""
    result, stderr, target_text, target_status, seen = _mapped_realtime_step(tmp_path, axis)
    assert result is not None, seen
    assert result.extra["status"] == "completed", seen
    shell = result.extra["shell"]
    assert shell["command_delay_source"] == "own_latency" and shell["command_delay_updates"] > 0
    # the model follows the measured latency (it misses the bus hops: short, never longer)
    assert 0.0 < shell["command_delay_estimate_s"] <= result.extra["timing"]["latency_us"]["p99"] * 1e-6
    m = result.metrics
    assert m["settling_time_s"] is not None and m["settling_time_s"] <= 0.04, seen
    assert m["overshoot_pct"] <= 8.0, seen
    assert target_status == 0 and "command arrival after its sample p50" in target_text
