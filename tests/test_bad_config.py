"""Bad configuration and input: one clear error naming the problem, a non-zero exit, and
nothing half-written (no JSON, trace, plot, CSV or report file left behind).

Every case runs the real command line (`python3 -m ehs_hil ...`) as a subprocess, in a
fresh directory; the cases run in parallel (four at a time) to keep this file near 5 s.
Commands: run, target, simulate, decode, report, demo (and faultbridge). Problems: a
missing DBC, a malformed DBC, a DBC lacking a message or a signal, an unknown python-can
interface, a channel that does not exist, a parameter file with a wrong type or an
out-of-range value (or missing), an unreadable log.
"""

from __future__ import annotations

import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from test_bridge import ROOT, env

DBC_TEXT = (ROOT / "dbc" / "ehs_hil.dbc").read_text()
OUTPUTS = ("out.json", "out.trace.csv", "out.png", "out.csv", "rep", "demo", "bridge.json", "drive.json")


def _without_message(text: str, frame_id: int) -> str:
    """The DBC without one message: its BO_ block and every line that refers to it."""
    out, skip = [], False
    for line in text.splitlines():
        if line.startswith(f"BO_ {frame_id} "):
            skip = True
            continue
        if skip and line.startswith(" SG_"):
            continue
        skip = False
        if re.search(rf"\b(BO_|SG_) {frame_id}\b", line) or line.startswith(f"VAL_ {frame_id} "):
            continue
        out.append(line)
    return "\n".join(out) + "\n"


FILES = {
    "garbage.dbc": "this is not a DBC file\n",
    "nostatus.dbc": _without_message(DBC_TEXT, 288),
    "nosignal.dbc": DBC_TEXT.replace(" SG_ ValveCommand ", " SG_ ValveCmd ", 1),
    "badtype.toml": '[friction]\nsigma0_n_per_m = "stiff"\n',
    "range.toml": "[cylinder]\narea_ratio = 3.0\n",
    "garbage.blf": "not a BLF file at all, just text\n" * 4,
    "garbage.log": "this line is no candump frame\n",
}

RUN = ["run", "--scenario", "step", "--controller", "pid", "--connect-timeout-s", "1", "--json", "out.json",
       "--plot", "out.png"]
SIM = ["simulate", "--scenario", "step", "--controller", "pid", "--json", "out.json", "--plot", "out.png"]
TARGET = ["target", "--duration-s", "1", "--stats-json", "drive.json"]
DEMO = ["demo", "--out", "demo"]

# (id, argv, words the one error line must contain)
CASES = [
    ("run-missing-dbc", RUN + ["--dbc", "missing.dbc"], ["DBC file not found", "missing.dbc"]),
    ("run-garbage-dbc", RUN + ["--dbc", "garbage.dbc"], ["cannot load DBC", "garbage.dbc"]),
    ("run-dbc-no-message", RUN + ["--dbc", "nostatus.dbc"], ["message DriveStatus is missing"]),
    ("run-dbc-no-signal", RUN + ["--dbc", "nosignal.dbc"], ["DriveCommand", "signal ValveCommand is missing"]),
    ("run-unknown-interface", RUN + ["-i", "nosuchbus"], ["unknown CAN interface 'nosuchbus'"]),
    ("run-no-such-channel", RUN + ["-i", "socketcan", "-c", "nosuch0"], ["socketcan channel 'nosuch0'"]),
    ("run-params-type", RUN + ["--params", "badtype.toml"], ["badtype.toml", "friction.sigma0_n_per_m", "str"]),
    ("run-params-range", RUN + ["--params", "range.toml"], ["cylinder.area_ratio"]),
    ("run-params-missing", RUN + ["--params", "nope.toml"], ["parameter file not found", "nope.toml"]),
    ("run-bad-fault", RUN + ["--fault", "drop:rate=7"], ["rate must be in [0, 1]"]),
    ("target-garbage-dbc", TARGET + ["--dbc", "garbage.dbc"], ["cannot load DBC", "garbage.dbc"]),
    ("target-dbc-no-signal", TARGET + ["--dbc", "nosignal.dbc"], ["signal ValveCommand is missing"]),
    ("target-unknown-interface", TARGET + ["-i", "nosuchbus"], ["unknown CAN interface 'nosuchbus'"]),
    ("target-no-such-channel", TARGET + ["-i", "socketcan", "-c", "nosuch0"], ["socketcan channel 'nosuch0'"]),
    ("target-params-type", TARGET + ["--params", "badtype.toml"], ["friction.sigma0_n_per_m"]),
    ("target-params-range", TARGET + ["--params", "range.toml"], ["cylinder.area_ratio"]),
    ("simulate-params-type", SIM + ["--params", "badtype.toml"], ["friction.sigma0_n_per_m"]),
    ("simulate-params-range", SIM + ["--params", "range.toml"], ["cylinder.area_ratio"]),
    ("decode-unreadable-blf", ["decode", "garbage.blf", "-o", "out.csv"], ["garbage.blf", "not a readable Vector BLF"]),
    ("decode-unreadable-log", ["decode", "garbage.log", "-o", "out.csv"], ["garbage.log", "no CAN frame could be read"]),
    ("decode-missing-log", ["decode", "missing.blf", "-o", "out.csv"], ["log file not found", "missing.blf"]),
    ("decode-dbc-no-message", ["decode", "garbage.log", "--dbc", "nostatus.dbc", "-o", "out.csv"],
     ["message DriveStatus is missing"]),
    ("report-unreadable-log", ["report", "garbage.blf", "--scenario", "step", "--controller", "pid", "--out", "rep"],
     ["garbage.blf", "not a readable Vector BLF"]),
    ("report-params-range", ["report", "--params", "range.toml", "--out", "rep", "--no-plots"],
     ["cylinder.area_ratio"]),
    ("report-garbage-dbc", ["report", "garbage.log", "--dbc", "garbage.dbc", "--scenario", "step", "--controller",
                            "pid", "--out", "rep"], ["cannot load DBC", "garbage.dbc"]),
    ("demo-params-type", DEMO + ["--params", "badtype.toml"], ["friction.sigma0_n_per_m"]),
    ("demo-dbc-no-signal", DEMO + ["--dbc", "nosignal.dbc"], ["signal ValveCommand is missing"]),
    ("demo-unknown-interface", DEMO + ["-i", "nosuchbus"], ["unknown CAN interface 'nosuchbus'"]),
    ("demo-no-such-channel", DEMO + ["-i", "socketcan", "-c", "nosuch0"], ["socketcan channel 'nosuch0'"]),
    ("faultbridge-dbc-no-message", ["faultbridge", "-A", "239.255.9.1", "-B", "239.255.9.2", "--dbc", "nostatus.dbc",
                                    "--stats-json", "bridge.json"], ["message DriveStatus is missing"]),
    ("faultbridge-bad-fault", ["faultbridge", "-A", "239.255.9.1", "-B", "239.255.9.2", "--fault", "nope",
                               "--stats-json", "bridge.json"], ["unknown fault kind 'nope'"]),
]


def _run_case(tmp_root: Path, case) -> tuple:
    name, argv, _words = case
    d = tmp_root / name
    d.mkdir()
    for fname, text in FILES.items():
        (d / fname).write_text(text)
    proc = subprocess.run([sys.executable, "-m", "ehs_hil", *argv], cwd=d, env=env(), capture_output=True,
                          text=True, timeout=60, stdin=subprocess.DEVNULL)
    left = sorted(p.name for p in d.iterdir() if p.name not in FILES)
    return proc.returncode, proc.stdout, proc.stderr, left


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    root = tmp_path_factory.mktemp("badconfig")
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(lambda c: _run_case(root, c), CASES))
    return {case[0]: result for case, result in zip(CASES, results)}


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_one_clear_error_nonzero_exit_nothing_written(outcomes, case):
    name, argv, words = case
    rc, out, err, left = outcomes[name]
    command = argv[0]
    assert rc == 2, (rc, out, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err  # one line, no traceback
    assert lines[0].startswith(f"ehs-hil {command}: error: "), lines[0]
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert "Traceback" not in err and not out.strip()
    assert left == [], f"{name} left {left} behind"
