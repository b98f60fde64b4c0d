"""The console says when a run was not clean (issue 13, item 7): frame loss, E2E
rejections, lost or stale samples, missed deadlines, injected faults and warnings are in
the run's summary (its first line and a `link:` line), not only in the JSON."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from test_bridge import ROOT, env, start_target, stop_process, unique_group


def test_a_clean_result_says_clean_and_each_problem_is_named():
    from ehs_hil.bridge.console import link_line, link_problems

    clean = {"e2e": {"lost_frames": 0, "violations": {"OK_SOME_LOST": 0, "WRONG_CRC": 0}},
             "counters": {"lost_samples": 0, "stale_samples": 0}, "timing": {"mode": "realtime", "missed_deadlines": 0,
                                                                            "samples": 501}, "warnings": []}
    assert link_problems(clean) == []
    assert link_line(clean).startswith("link: clean")
    bad = {"e2e": {"lost_frames": 3, "violations": {"OK_SOME_LOST": 2, "WRONG_CRC": 4, "REPEATED": 1}},
           "counters": {"lost_samples": 2, "stale_samples": 1}, "drive_rejected_frames": 5,
           "timing": {"mode": "realtime", "missed_deadlines": 7, "samples": 501},
           "warnings": ["the drive's clock drifts"], "quality": {"warnings": ["settling unstable"]}}
    text = link_line(bad)
    for words in ("3 frames lost", "5 frames rejected by E2E", "WRONG_CRC 4", "REPEATED 1",
                  "5 commands rejected by the drive", "2 sensor samples lost", "1 stale samples",
                  "7 of 501 deadlines missed", "2 warnings"):
        assert words in text, (words, text)
    # lock step has no clock: its "missed deadlines" mean nothing and are not reported
    lock = dict(bad, timing={"mode": "lockstep", "missed_deadlines": 12, "samples": 501})
    assert "deadlines" not in link_line(lock)


def _lockstep_run(tmp_path, *extra):
    # compensated, not pid: the tuned PID baseline (design_pid, pressure feedback) dithers the
    # paper's soft seal by 5-6 nm through the wire's 125 Pa pressure quantum, which the
    # 4-quanta limit-cycle rule flags (exit 3); this test is about the link summary
    group = unique_group()
    target, tlog = start_target(["-c", group], tmp_path, "--mode", "lockstep")
    try:
        proc = subprocess.run([sys.executable, "-m", "ehs_hil", "run", "-c", group, "--mode", "lockstep",
                               "--scenario", "step", "--controller", "compensated", "--duration-s", "0.3", *extra],
                              capture_output=True, text=True, env=env(), cwd=ROOT, timeout=120)
    finally:
        stop_process(target)
    return proc, tlog.read_text()


def test_frame_loss_shows_in_the_run_summary(tmp_path):
    proc, tlog = _lockstep_run(tmp_path, "--fault", "drop:rate=0.02", "--fault-seed", "3")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert "NOT CLEAN" in lines[0] and "frames lost" in lines[0], lines[0]
    link = [ln for ln in lines if ln.startswith("link:")]
    assert len(link) == 1 and "frames lost" in link[0] and "dropped" in link[0], proc.stdout
    # the drive's own exit line counts the commands it never got
    assert "command frames lost" in tlog, tlog


def test_a_clean_run_says_so(tmp_path):
    proc, _ = _lockstep_run(tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "NOT CLEAN" not in proc.stdout
    assert "link: clean" in proc.stdout, proc.stdout


def test_faultbridge_says_how_many_frames_its_faults_hit(tmp_path):
    """The bridge's exit line totals what the faults did, not only the JSON."""
    import can

    from ehs_hil.protocol import Codec
    from ehs_hil.transport import open_bus

    ga, gb = unique_group(), unique_group()
    log = tmp_path / "bridge.stderr"
    with log.open("w") as fh:
        bridge = subprocess.Popen([sys.executable, "-m", "ehs_hil", "faultbridge", "-A", ga, "-B", gb,
                                   "--fault", "drop:rate=1", "--duration-s", "3"], stdout=fh, stderr=fh,
                                  stdin=subprocess.DEVNULL, env=env(), cwd=ROOT)
    try:
        end = time.monotonic() + 30
        while "controller side" not in log.read_text():
            assert bridge.poll() is None and time.monotonic() < end, log.read_text()
            time.sleep(0.02)
        bus = open_bus(channel=ga)
        try:
            command = Codec().frame_id("DriveCommand")
            for _ in range(20):
                bus.send(can.Message(arbitration_id=command, data=bytes(8), is_extended_id=False))
                time.sleep(0.005)
        finally:
            bus.shutdown()
        bridge.wait(30)
    finally:
        stop_process(bridge)
    last = log.read_text().strip().splitlines()[-1]
    assert "stopped" in last and "20 frames affected by faults" in last and "20 dropped" in last, last
