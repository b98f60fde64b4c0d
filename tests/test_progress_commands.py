"""Progress on long work in the commands (issue 13, item 14): a bar with elapsed and
remaining time on stderr when it is a terminal (a pseudo-terminal here), nothing with
-q/--quiet, nothing when stderr is no terminal."""

from __future__ import annotations

import io
import os
import pty
import subprocess
import sys
import time

import pytest

from ehs_hil.progress import Progress
from test_bridge import ROOT, env, start_target, stop_process, unique_group


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_a_bar_that_is_not_kept_erases_itself_and_is_a_callback():
    out = _Tty()
    bar = Progress(10, "run", stream=out, keep=False)
    bar(3)  # the callback form the library loops take
    assert "run [" in out.getvalue()
    bar.close()
    assert out.getvalue().endswith("\r" + " " * 80 + "\r")


def _on_a_terminal(argv: list[str], timeout: float = 120.0) -> tuple[int, str, str]:
    """Run `python -m ehs_hil ARGV` with stderr on a pseudo-terminal: (status, stdout, terminal text)."""
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "ehs_hil", *argv], stdout=subprocess.PIPE, stderr=slave,
                            stdin=subprocess.DEVNULL, env=env(), cwd=ROOT)
    os.close(slave)
    chunks = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: every writer closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    out = proc.stdout.read().decode()
    proc.wait(10)
    return proc.returncode, out, b"".join(chunks).decode(errors="replace")


def _has_bar(text: str, label: str) -> bool:
    return f"{label} [" in text and "elapsed" in text and "left" in text


def test_simulate_shows_a_bar_on_a_terminal_and_none_with_quiet_or_off_a_terminal():
    status, out, tty = _on_a_terminal(["simulate", "--scenario", "ramp", "--duration-s", "3"])
    assert status == 0 and _has_bar(tty, "ramp compensated"), tty
    assert "rms_tracking_error_m" in out  # the result still goes to stdout, after the bar
    status, out, tty = _on_a_terminal(["simulate", "--scenario", "ramp", "--duration-s", "3", "-q"])
    assert status == 0 and tty == "" and out == ""
    proc = subprocess.run([sys.executable, "-m", "ehs_hil", "simulate", "--scenario", "ramp", "--duration-s", "3"],
                          capture_output=True, text=True, env=env(), cwd=ROOT, timeout=120)
    assert proc.returncode == 0 and proc.stderr == ""


def test_report_shows_a_bar_while_it_simulates(tmp_path):
    status, out, tty = _on_a_terminal(["report", "--no-plots", "--out", str(tmp_path / "rep")])
    assert status == 0, tty
    assert _has_bar(tty, "report: simulating ramp pid"), tty


def test_run_and_decode_show_a_bar(tmp_path):
    group = unique_group()
    target, _ = start_target(["-c", group], tmp_path, "--mode", "lockstep")
    try:
        status, out, tty = _on_a_terminal(["run", "-c", group, "--mode", "lockstep", "--scenario", "ramp",
                                           "--duration-s", "1.5", "--controller", "pid",
                                           # the tuned PID's ramp dithers 5-6 nm on the 1 nm wire,
                                           # which the 4-quanta rule flags (exit 3): not this test's subject
                                           "--allow-poor-quality",
                                           "--log", str(tmp_path / "run.log")])
    finally:
        stop_process(target)
    assert status == 0, tty
    assert _has_bar(tty, "ramp pid"), tty
    status, out, tty = _on_a_terminal(["decode", str(tmp_path / "run.log"), "-o", str(tmp_path / "run.csv")])
    assert status == 0, tty
    assert _has_bar(tty, "decode run.log") and _has_bar(tty, "write run.csv"), tty
    status, out, tty = _on_a_terminal(["decode", str(tmp_path / "run.log"), "-q"])
    assert status == 0 and tty == ""
