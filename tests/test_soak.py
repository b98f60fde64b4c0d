"""Soak: a bounded real-time run at 1 kHz with light random faults (opt in).

    python3 -m pytest -m soak                     # 25 s
    python3 tools/soak.py --minutes 10 --json out/soak.json

Asserts: the run completed; no invalid frame was accepted (for every kind of invalid
frame injected, the receiver rejected at least as many, CRC and DLC exactly); memory flat
after the warm-up (each process grew by less than 2 MiB); every sample was run. Real time
on a shared machine: a run that a scheduler stall ends (a timing fault, not an invalid
frame) is repeated once.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from test_bridge import ROOT, env

pytestmark = pytest.mark.soak


def test_short_soak_with_light_faults(tmp_path):
    for attempt in range(2):
        out = tmp_path / f"soak{attempt}.json"
        proc = subprocess.run([sys.executable, str(ROOT / "tools" / "soak.py"), "--seconds", "25", "--json", str(out),
                               "--keep", str(tmp_path / f"files{attempt}")], capture_output=True, text=True, env=env(),
                              cwd=ROOT, timeout=180)
        report = json.loads(out.read_text())
        print(proc.stderr.strip().splitlines()[-1])
        fault = (report.get("run") or {}).get("fault") or {}
        if report.get("run", {}).get("status") == "completed" or fault.get("kind") not in (
                "SENSOR_TIMEOUT", "STATUS_TIMEOUT", "DRIVE_FAULT", "POSITION_LIMIT"):
            break
    run = report["run"]
    assert run["status"] == "completed", run["fault"]
    assert run["samples_run"] == run["samples_planned"] >= 25_000
    assert not report["invalid_frame_accepted"], report["invalid_frames"]
    injected = sum(c["injected"] for d in report["invalid_frames"].values() for c in d.values())
    assert injected > 0  # the faults did act
    for name, mem in report["memory"].items():
        assert mem["growth_kib_after_warmup"] is not None and mem["growth_kib_after_warmup"] < 2048, (name, mem)
    assert proc.returncode == 0, proc.stderr[-2000:]
