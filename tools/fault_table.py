#!/usr/bin/env python3
"""Run every fault scenario and write the fault table into docs/faults.md.

    python3 tools/fault_table.py                   # all rows; rewrites the table in docs/faults.md
    python3 tools/fault_table.py --no-process      # only the deterministic rows (about 3 s)
    python3 tools/fault_table.py --json out/faults.json --print

Deterministic rows run on hil_testkit/faultlab.py: the real DriveNode and ControllerSession
in real time on simulated time (1 kHz, 100 us per hop, so a command reaches the drive 200
us after its sample), frames through ehs_hil.faults.FaultInjector; faults start at
t = 0.15 s of a 0.3 s step run. Times are from the first frame the fault touched (onset)
to the first fault declared; "cycles" are 1 ms periods. Process rows run `ehs-hil target`,
`ehs-hil faultbridge` and `ehs-hil run` over udp_multicast on this machine: their times
are measured, so they vary from run to run (scheduling).

The table goes between the markers `<!-- fault-table:begin -->` and
`<!-- fault-table:end -->` of docs/faults.md; the rest of the page is left alone. Each
row names the test in tests/test_faults.py that asserts its behaviour.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ehs_hil import scenarios  # noqa: E402
from ehs_hil.protocol import DriveState, FaultCode  # noqa: E402
from hil_testkit.faultlab import run_lab  # noqa: E402

T = 1e-3
ONSET = 0.15
DOC = ROOT / "docs" / "faults.md"
BEGIN, END = "<!-- fault-table:begin -->", "<!-- fault-table:end -->"
TESTS = "tests/test_faults.py::"

# (row name, fault text shown, run_lab kwargs, test)
LAB_ROWS = [
    ("command loss", "no DriveCommand reaches the drive from 0.15 s (`silence:dir=to_drive`)",
     dict(faults=[f"silence:dir=to_drive,after_s={ONSET}"]), "test_command_loss_drive_at_null_within_its_timeout"),
    ("sensor loss", "no PositionFeedback / PressureFeedback reaches the controller",
     dict(faults=[f"silence:dir=to_controller,id=PositionFeedback+PressureFeedback,after_s={ONSET}"]),
     "test_sensor_loss_null_command_and_fault_within_three_cycles"),
    ("status loss", "no DriveStatus reaches the controller",
     dict(faults=[f"silence:dir=to_controller,id=DriveStatus,after_s={ONSET}"]),
     "test_drive_status_loss_faults_the_controller_after_three_status_cycles"),
    ("random loss", "1 % of the frames both ways dropped at random",
     dict(faults=[f"drop:after_s={ONSET},rate=0.01"], seed=3), "test_random_and_burst_loss_within_the_counter_tolerance"),
    ("burst loss, 2 frames", "2 PositionFeedback and PressureFeedback frames in a row dropped, and 2 DriveCommands",
     dict(faults=[f"drop:dir=to_controller,id=PositionFeedback+PressureFeedback,after_s={ONSET},frames=4",
                  f"drop:dir=to_drive,id=DriveCommand,after_s={ONSET},frames=2"]),
     "test_random_and_burst_loss_within_the_counter_tolerance"),
    ("burst loss, 3 sensor samples", "3 samples in a row dropped (6 frames)",
     dict(faults=[f"drop:dir=to_controller,id=PositionFeedback+PressureFeedback,after_s={ONSET},frames=6"]),
     "test_a_burst_of_three_lost_samples_is_a_sensor_timeout"),
    ("bad CRC, one command", "one DriveCommand with a flipped bit",
     dict(faults=[f"bitflip:dir=to_drive,id=DriveCommand,after_s={ONSET},frames=1"]),
     "test_single_bad_crc_is_rejected_counted_and_the_run_completes[to_drive]"),
    ("bad CRC, one sensor frame", "one PositionFeedback with a flipped bit",
     dict(faults=[f"bitflip:dir=to_controller,id=PositionFeedback,after_s={ONSET},frames=1"]),
     "test_single_bad_crc_is_rejected_counted_and_the_run_completes[to_controller]"),
    ("bad CRC, every command", "every DriveCommand with a flipped bit",
     dict(faults=[f"bitflip:dir=to_drive,id=DriveCommand,after_s={ONSET}"]),
     "test_sustained_bad_frames_fault_the_receiver_on_the_third[to_drive-bitflip-E2E_CRC]"),
    ("bad CRC, every PositionFeedback", "every PositionFeedback with a flipped bit",
     dict(faults=[f"bitflip:dir=to_controller,id=PositionFeedback,after_s={ONSET}"]),
     "test_sustained_bad_frames_fault_the_receiver_on_the_third[to_controller-bitflip-E2E_CRC]"),
    ("stuck counter, DriveCommand", "the alive counter frozen, CRC recomputed (`freeze_counter`)",
     dict(faults=[f"freeze_counter:dir=to_drive,id=DriveCommand,after_s={ONSET}"]),
     "test_sustained_bad_frames_fault_the_receiver_on_the_third[to_drive-freeze_counter-E2E_COUNTER]"),
    ("stuck counter, PositionFeedback", "the alive counter frozen, CRC recomputed",
     dict(faults=[f"freeze_counter:dir=to_controller,id=PositionFeedback,after_s={ONSET}"]),
     "test_sustained_bad_frames_fault_the_receiver_on_the_third[to_controller-freeze_counter-E2E_COUNTER]"),
    ("duplicated frames", "every frame both ways sent twice",
     dict(faults=[f"duplicate:after_s={ONSET}"]), "test_duplicated_frames_are_rejected_and_change_nothing"),
    ("reordered frames", "5 % of the frames both ways held until after the next one",
     dict(faults=[f"reorder:after_s={ONSET},rate=0.05"], seed=2), "test_reordered_frames_cost_samples_not_the_run"),
    ("reordered sensor pairs", "every PressureFeedback before its PositionFeedback",
     dict(faults=[f"reorder:dir=to_controller,after_s={ONSET}"]), "test_reordered_frames_cost_samples_not_the_run",
     "undetectable: each position pairs with the next sample's pressures (PressureFeedback has no SampleIndex)"),
    ("delayed sensors beyond the deadline", "every frame to the controller 10 ms late",
     dict(faults=[f"delay:dir=to_controller,after_s={ONSET},delay_s=0.010"]),
     "test_delay_beyond_the_deadline_is_a_timeout_and_late_frames_cannot_rearm"),
    ("delayed commands beyond the deadline", "every frame to the drive 10 ms late",
     dict(faults=[f"delay:dir=to_drive,after_s={ONSET},delay_s=0.010"], linger_s=0.1),
     "test_delay_beyond_the_deadline_is_a_timeout_and_late_frames_cannot_rearm"),
    ("delayed sensors below the timeouts", "every frame to the controller 2 ms late (frames still arrive every period)",
     dict(faults=[f"delay:dir=to_controller,after_s={ONSET},delay_s=0.002"]),
     "test_delay_below_the_timeouts_is_caught_by_the_sample_echo[to_controller]",
     "each command answers a sample 2 periods old (SampleEcho): ignored as stale"),
    ("delayed commands below the timeouts", "every frame to the drive 2 ms late",
     dict(faults=[f"delay:dir=to_drive,after_s={ONSET},delay_s=0.002"]),
     "test_delay_below_the_timeouts_is_caught_by_the_sample_echo[to_drive]",
     "each command answers a sample 2 periods old (SampleEcho): ignored as stale"),
    ("commands a period late", "every frame to the controller 1.2 ms late (each command lands after the next tick)",
     dict(faults=[f"delay:dir=to_controller,after_s={ONSET},delay_s=0.0012"]),
     "test_commands_a_period_late_for_25_periods_are_a_fault",
     "applied a period late 25 times in a row, then FAULT: the loop is built for less than a period"),
    ("wrong DLC, one frame each way", "one frame cut to 7 bytes each way",
     dict(faults=[f"wrong_dlc:after_s={ONSET},frames=1"]),
     "test_single_wrong_dlc_is_rejected_and_the_run_completes"),
    ("wrong DLC, every command", "every DriveCommand cut to 7 bytes",
     dict(faults=[f"wrong_dlc:dir=to_drive,id=DriveCommand,after_s={ONSET}"]),
     "test_sustained_bad_frames_fault_the_receiver_on_the_third[to_drive-wrong_dlc-INVALID_FRAMES]"),
    ("wrong DLC, every PositionFeedback", "every PositionFeedback cut to 7 bytes",
     dict(faults=[f"wrong_dlc:dir=to_controller,id=PositionFeedback,after_s={ONSET}"]),
     "test_sustained_bad_frames_fault_the_receiver_on_the_third[to_controller-wrong_dlc-INVALID_FRAMES]"),
    ("unknown ID", "a frame with ID 0x555 after every frame both ways",
     dict(faults=[f"unknown_id:after_s={ONSET}"]), "test_unknown_ids_are_ignored_and_change_nothing"),
    ("flood (babbling node)", "ID 0x000 at 20 kHz for 50 ms, wins every arbitration (nothing else passes)",
     dict(faults=[f"flood:after_s={ONSET},for_s=0.05,rate_hz=20000"]),
     "test_flood_of_a_babbling_node_both_sides_fail_safe"),
    ("stale replay", "one frame each way replayed 5 frames later",
     dict(faults=[f"stale:after_s={ONSET},frames=1,age=5"]),
     "test_stale_replays_are_rejected_even_when_the_counter_aliases"),
    ("stale replay, counter alias", "one DriveCommand replayed 13 frames later (its counter reads +2)",
     dict(faults=[f"stale:dir=to_drive,id=DriveCommand,after_s={ONSET},frames=1,age=13"]),
     "test_stale_replays_are_rejected_even_when_the_counter_aliases",
     "E2E accepts the replay (4-bit counter) and rejects the next genuine frame; the SampleEcho (13 periods old) "
     "keeps the old command off the valve"),
    ("light random faults", "tools/soak.py's set: 0.005-0.05 % each of drop, flip, duplicate, cut, stale, reorder, delay, unknown ID",
     dict(faults=["light"], seed=12, scenario=scenarios.step(duration_s=2.0)),
     "test_light_random_faults_cost_frames_not_the_run"),
    ("stale-session frame", "one DriveCommand of another session (ENABLE_ACTIVE, 5 V, E2E counter in step) at 0.15 s",
     dict(foreign_command_s=ONSET), "tests/test_session_identity.py::test_lab_a_stale_session_command_is_counted_not_applied",
     "the session id alone rejects it (the drive counts WRONG_SESSION)"),
    ("protocol mismatch", "the controller's DBC scales Position twice as coarse (another fingerprint)",
     dict(controller_dbc="doubled_position"),
     "tests/test_session_identity.py::test_lab_protocol_mismatch_is_refused_at_the_handshake",
     "refused at the session handshake, nothing armed; `ehs-hil run` exits 2"),
    ("killed controller", "the controller stops at 0.15 s (as SIGKILL)", dict(kill_controller_s=ONSET),
     "test_killed_controller_drive_at_null_within_its_timeout"),
    ("killed drive", "the drive stops at 0.15 s", dict(kill_drive_s=ONSET),
     "test_killed_drive_controller_faults_within_three_cycles"),
    ("SIGINT", "SIGINT to the controller at 0.15 s", dict(sigint_s=ONSET),
     "test_sigint_null_and_disable_at_once_and_the_drive_confirms"),
    ("recovery", "command loss for 20 ms, then a new `ehs-hil run`",
     dict(faults=[f"silence:dir=to_drive,after_s={ONSET},for_s=0.02"], sessions=2),
     "test_recovery_is_a_new_run_through_fault_reset_then_rising_edges"),
]


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x * 1e3:.1f} ms"


def _cycles(x: float | None) -> str:
    return "-" if x is None else f"{x / T:.1f}"


def doubled_position_dbc() -> Path:
    """The project's DBC with Position scaled 2e-9 m instead of 1e-9 m (a temporary file)."""
    import tempfile

    text = (ROOT / "dbc" / "ehs_hil.dbc").read_text().replace(
        'SG_ Position : 32|32@1- (1e-09,0) [-2.147483648|2.147483647] "m"',
        'SG_ Position : 32|32@1- (2e-09,0) [-4.294967296|4.294967294] "m"')
    path = Path(tempfile.gettempdir()) / f"ehs_hil_doubled_position_{os.getpid()}.dbc"
    path.write_text(text)
    return path


def lab_row(name: str, fault: str, kwargs: dict, test: str, note: str | None = None) -> dict:
    if kwargs.get("controller_dbc") == "doubled_position":
        from ehs_hil.protocol import Codec

        path = doubled_position_dbc()
        kwargs = {k: v for k, v in kwargs.items() if k != "controller_dbc"}
        kwargs["controller_codec"] = Codec(path)
        path.unlink()
    run = run_lab(**kwargs)
    s = run.session
    onset = run.onset_s()
    ref = onset if onset is not None else ONSET
    df = run.drive_fault
    ended = run.session_end_s()
    # a drive timing out after the controller finished normally (DONE) is the documented
    # consequence of a controller that left, not a detection of this fault
    normal_end = s.phase.value == "DONE" and len(run.sessions) == 1
    drive_fault = df if df is not None and df[0] >= ref and not (normal_end and ended is not None and df[0] > ended) \
        else None
    ctl_fault = (run.controller_fault_s, s.fault.kind) if s.fault is not None else None
    detected = []
    if drive_fault is not None:
        last = run.last_command_applied_before(drive_fault[0])
        since = f"; {_ms(drive_fault[0] - last)} after the last valid command" if (
            drive_fault[1].name == "COMMAND_TIMEOUT" and last is not None) else ""
        detected.append(("drive", drive_fault[0], drive_fault[1].name, since))
    if ctl_fault is not None:
        last = {"SENSOR_TIMEOUT": s._last_sample_s, "STATUS_TIMEOUT": s._last_status_s}.get(ctl_fault[1])
        since = f"; {_ms(ctl_fault[0] - last)} after the last valid one" if last is not None else ""
        detected.append(("controller", ctl_fault[0], ctl_fault[1], since))
    detected.sort(key=lambda d: d[1])
    rejected_c = {("lost" if k == "OK_SOME_LOST" else k): (s.e2e.lost_frames if k == "OK_SOME_LOST" else v)
                  for k, v in s.e2e.violations.items() if v}
    rejected_d = {("lost" if k == "OK_SOME_LOST" else k): (run.node.e2e.lost_frames if k == "OK_SOME_LOST" else v)
                  for k, v in run.node.e2e.violations.items() if v}
    if detected:
        who = "; ".join(f"{w} {code} after {_ms(t - ref)} ({_cycles(t - ref)} cycles{since})"
                        for w, t, code, since in detected)
    else:
        counts = ", ".join(f"{k} {v}" for k, v in {**{f'controller {k}': v for k, v in rejected_c.items()},
                                                     **{f'drive {k}': v for k, v in rejected_d.items()}}.items())
        who = "not a fault: " + (f"rejected and counted ({counts})" if counts else "nothing rejected")
    null = run.valve_null_s
    if s.completed and not detected:
        valve = "followed the commands"
    elif null is not None and null >= ref - 1e-9:
        valve = f"null {_ms(null - ref)} after onset"
    elif null is not None:
        valve = "null"
    else:
        valve = "drive gone (its own hardware's safe state)" if "drive" in run.killed else "not null"
    if name == "recovery":
        first, second = run.sessions
        valve = f"null from the FAULT until the new run re-armed it ({second.counters['fault_resets']} fault reset)"
    outcome = run.outcome
    if s.completed and name.startswith("delayed sensors below"):
        m = s.metrics()
        outcome += f" undetected; overshoot {m['overshoot_pct']:.0f} % (nominal 0.8 %)"
    elif s.completed and len(run.sessions) == 1:
        m = s.metrics()
        outcome += f" (settling {m['settling_time_s']:.3f} s)" if m.get("settling_time_s") == m.get("settling_time_s") else ""
    if "controller" in run.killed:
        outcome = "controller gone; the drive stays in FAULT until a new run resets it"
    if s.stop_signal:
        t_disabled = next((t for t, st, _ in run.drive_states if st is DriveState.DISABLED and t >= ref), None)
        who = (f"controller, on the signal: null command and DISABLE at once; the drive DISABLED "
               f"{_ms(None if t_disabled is None else t_disabled - ref)} later (one hop), confirmed")
        outcome = f"stopped by {s.stop_signal}, exit {s.exit_status}"
    if note:
        outcome += f"; {note}"
    return {"row": name, "fault": fault, "detected": who, "valve": valve, "outcome": outcome,
            "test": test, "kind": "lab", "detail": run.summary()}


# --- process rows ------------------------------------------------------------------------


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _group(rng: random.Random) -> str:
    n = rng.randrange(0, 60000)
    return f"239.255.{10 + n // 250}.{1 + n % 250}"


def _start(args: list[str], log: Path, ready: str) -> subprocess.Popen:
    fh = log.open("w")
    proc = subprocess.Popen([sys.executable, "-m", "ehs_hil", *args], stdout=fh, stderr=fh,
                            stdin=subprocess.DEVNULL, env=_env(), cwd=ROOT)
    fh.close()
    end = time.monotonic() + 30
    while ready not in log.read_text():
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise RuntimeError(f"{args[0]} did not start: {log.read_text()}")
        time.sleep(0.02)
    return proc


def _stop(proc, sig=signal.SIGTERM):
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _Observer(group: str):
    from hil_testkit.observer import BusObserver

    return BusObserver(channel=group)


def _active(name, record) -> bool:
    return name == "DriveStatus" and record.drive_state is DriveState.ACTIVE


def process_rows(work: Path, rng: random.Random) -> list[dict]:
    rows = []
    # killed controller, through the bridge
    ga, gb = _group(rng), _group(rng)
    target = _start(["target", "-c", gb], work / "t1.log", "virtual drive on")
    bridge = _start(["faultbridge", "-A", ga, "-B", gb], work / "b1.log", "controller side")
    obs = _Observer(gb)
    run = subprocess.Popen([sys.executable, "-m", "ehs_hil", "run", "-c", ga, "--scenario", "ramp", "--controller",
                            "compensated", "--sensor-timeout-cycles", "50", "--status-timeout-cycles", "10"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env(), cwd=ROOT, text=True)
    try:
        obs.poll(20, until=_active)
        obs.poll(0.3)
        run.kill()
        run.wait()
        obs.poll(1.0, until=lambda n, r: n == "DriveStatus" and r.drive_state is DriveState.FAULT)
    finally:
        obs.close()
        _stop(run)
        _stop(bridge)
        _stop(target)
    last = obs.of("DriveCommand")[-1][0] if obs.of("DriveCommand") else None
    fault = [(t, r) for t, r in obs.of("DriveStatus") if r.drive_state is DriveState.FAULT]
    if last is not None and fault:
        t, r = fault[0]
        rows.append({"row": "killed controller (processes)", "fault": "SIGKILL to `ehs-hil run` during a ramp",
                     "detected": f"drive {FaultCode(r.fault_code).name}: its FAULT status seen {_ms(t - last)} "
                                 f"after the last command (5 ms timeout + status gap + observer)",
                     "valve": f"null (ValveActual {r.valve_actual_v:g} V)", "outcome": "drive stays in FAULT",
                     "test": "test_process_killed_controller_through_the_bridge", "kind": "process"})
    # killed drive and SIGINT
    for event in ("kill-drive", "sigint"):
        for attempt in range(3):
            ga, gb = _group(rng), _group(rng)
            extra_t = ["--command-timeout-s", "0.05"] if event == "sigint" else []
            target = _start(["target", "-c", gb, *extra_t], work / f"t-{event}.log", "virtual drive on")
            bridge = _start(["faultbridge", "-A", ga, "-B", gb], work / f"b-{event}.log", "controller side")
            obs = _Observer(ga if event == "kill-drive" else gb)
            extra_r = [] if event == "kill-drive" else ["--sensor-timeout-cycles", "50", "--status-timeout-cycles", "10"]
            run = subprocess.Popen([sys.executable, "-m", "ehs_hil", "run", "-c", ga, "--scenario", "ramp",
                                    "--controller", "compensated", *extra_r], stdout=subprocess.DEVNULL,
                                   stderr=subprocess.PIPE, env=_env(), cwd=ROOT, text=True)
            try:
                obs.poll(20, until=_active)
                obs.poll(0.1)
                alive = run.poll() is None
                t0 = time.monotonic()
                if event == "kill-drive":
                    target.kill()
                else:
                    run.send_signal(signal.SIGINT)
                    obs.poll(2.0, until=lambda n, r: n == "DriveStatus" and r.drive_state is DriveState.DISABLED)
                rc = run.wait(10)
                took = time.monotonic() - t0
                err = run.stderr.read().strip()
            finally:
                obs.close()
                _stop(run)
                _stop(bridge)
                _stop(target)
            if alive:
                break
        line = err.splitlines()[-1] if err else ""
        if event == "kill-drive":
            m = re.search(r"for (\d+) cycles \(([0-9.]+) ms\)", line)
            rows.append({"row": "killed drive (processes)", "fault": "SIGKILL to `ehs-hil target` during a ramp",
                         "detected": f"controller SENSOR_TIMEOUT after {m.group(2) if m else '?'} ms "
                                     f"({m.group(1) if m else '?'} cycles); exit {rc}: `{line}`",
                         "valve": "drive gone; the controller's null command went out",
                         "outcome": f"stopped, exit {rc}, {took * 1e3:.0f} ms after the kill",
                         "test": "test_process_killed_drive_and_sigint_through_the_bridge", "kind": "process"})
        else:
            disabled = [t for t, r in obs.of("DriveStatus") if r.drive_state is DriveState.DISABLED and t >= t0]
            rows.append({"row": "SIGINT (processes)", "fault": "SIGINT to `ehs-hil run` during a ramp",
                         "detected": f"controller: null command and DISABLE at once; DISABLED status seen "
                                     f"{_ms(disabled[0] - t0) if disabled else '?'} after the signal",
                         "valve": "null (DISABLED)", "outcome": f"stopped, exit {rc}: `{line}`",
                         "test": "test_process_killed_drive_and_sigint_through_the_bridge", "kind": "process"})
    # flood on udp_multicast: without arbitration (the frames only load the receivers), then with
    rows.append(_udp_flood(work, rng, block=False))
    rows.append(_udp_flood(work, rng, block=True))
    return rows


def _udp_flood(work: Path, rng: random.Random, block: bool) -> dict:
    relaxed_r = ["--sensor-timeout-cycles", "50", "--status-timeout-cycles", "10"]
    spec = f"flood:after_s=2,for_s={0.3 if block else 30},rate_hz=20000,block={int(block)}"
    for attempt in range(3):
        ga, gb = _group(rng), _group(rng)
        drive_json, bridge_json, run_json = work / "fd.json", work / "fb.json", work / "fr.json"
        for p in (drive_json, bridge_json, run_json):
            p.unlink(missing_ok=True)
        target = _start(["target", "-c", gb, "--command-timeout-s", "0.02", "--stats-json", str(drive_json)],
                        work / "tf.log", "virtual drive on")
        bridge = _start(["faultbridge", "-A", ga, "-B", gb, "--fault", spec, "--stats-json", str(bridge_json)],
                        work / "bf.log", "controller side")
        run = subprocess.run([sys.executable, "-m", "ehs_hil", "run", "-c", ga, "--scenario", "ramp", "--duration-s",
                              "6", "--controller", "compensated", "--json", str(run_json), "-q", *relaxed_r],
                             capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=60)
        _stop(bridge)
        _stop(target)
        b = json.loads(bridge_json.read_text())
        flood = b["directions"]["to_controller"]["invalid"]["flood"] + b["directions"]["to_drive"]["invalid"]["flood"]
        if flood:
            break
    r = json.loads(run_json.read_text())["extra"]
    d = json.loads(drive_json.read_text())
    rate = flood / 2 / max(1e-9, min(b["elapsed_s"] - 2.0, 0.3 if block else 30))  # per group
    tm = r["timing"]
    fault = r["fault"]["message"] if r["fault"] else None
    if block:
        return {"row": "flood, arbitration modelled (processes)",
                "fault": "bridge floods ID 0x000 for 0.3 s and passes nothing else",
                "detected": f"controller {fault}; drive {d['fault_code']}",
                "valve": f"null (drive {d['state']}, setpoint {d['valve_setpoint_v']:g} V)",
                "outcome": f"stopped ({r['status']}); relaxed supervision (50 cycles, 10 status cycles, drive 20 ms)",
                "test": "test_process_flood_on_udp_multicast_fails_safe", "kind": "process"}
    return {"row": "flood on udp_multicast, no arbitration (processes)",
            "fault": f"bridge sends ID 0x000 to both groups, {rate:.0f} frames/s each achieved, from 2 s on",
            "detected": (f"controller {fault}" if fault else "nothing to detect: the frames are filtered")
                        + f"; latency p50 {tm['latency_us']['p50']:.0f} us, p99 {tm['latency_us']['p99']:.0f} us, "
                        f"missed deadlines {tm['missed_deadlines']} of {tm['samples']}",
            "valve": "followed the commands" if r["status"] == "completed" else f"null (drive {d['fault_code']})",
            "outcome": f"{r['status']}; the receivers drop each frame in python-can's filter (about 10 us each)",
            "test": "test_process_flood_on_udp_multicast_without_arbitration_fails_safe", "kind": "process"}


def render(rows: list[dict]) -> str:
    head = ("| fault | what was done | detected by, after | valve | run | test |\n"
            "|---|---|---|---|---|---|\n")
    body = "".join(f"| {r['row']} | {r['fault']} | {r['detected']} | {r['valve']} | {r['outcome']} | "
                   f"`{r['test'] if r['test'].startswith('test_') is False else TESTS + r['test']}` |\n" for r in rows)
    return head + body


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--no-process", action="store_true", help="skip the process rows (keep those in the page)")
    ap.add_argument("--json", metavar="OUT")
    ap.add_argument("--print", action="store_true", help="print the table instead of writing docs/faults.md")
    ap.add_argument("--doc", default=str(DOC))
    args = ap.parse_args(argv)
    logging.disable(logging.WARNING)
    t0 = time.monotonic()
    rows = [lab_row(*r) for r in LAB_ROWS]
    if not args.no_process:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            rows += process_rows(Path(tmp), random.Random())
    table = render(rows)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=2, default=str) + "\n")
    if args.print:
        print(table)
        return 0
    doc = Path(args.doc)
    text = doc.read_text() if doc.exists() else f"# Faults\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{doc}: markers {BEGIN} / {END} not found")
    before, rest = text.split(BEGIN, 1)
    old, after = rest.split(END, 1)
    if args.no_process:  # keep the process rows already in the page
        kept = [ln for ln in old.splitlines() if "(processes)" in ln]
        table += "".join(ln + "\n" for ln in kept)
    stamp = (f"\n_Generated by `python3 tools/fault_table.py` in {time.monotonic() - t0:.0f} s; "
             f"process rows measured on this machine on {time.strftime('%Y-%m-%d')}._\n\n")
    doc.write_text(before + BEGIN + "\n" + table + stamp + END + after)
    print(f"wrote {len(rows)} rows into {doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
