#!/usr/bin/env python3
"""The fault rows of a mapped axis (docs/faults.md, "A mapped axis"), printed as Markdown.

    python3 tools/dbcmap_faults.py            # the rows, about 3 s
    python3 tools/dbcmap_faults.py --json out/dbcmap_faults.json

Each scenario of hil_testkit.dbcmap_lab.FAULTS runs link `dbcmap` and its mirrored target
(sim_target/dbcmap_target.py) in real time on simulated time (1 kHz, 100 us per hop),
faults from t = 0.15 s of a 0.3 s step run, as tools/fault_table.py does for link `ehs`.
Times are from the first frame the fault changed (onset); "cycles" are 1 ms periods.
tests/test_dbcmap_link.py::test_mapped_fault_rows asserts each row's behaviour.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil_testkit.dbcmap_lab import FAULTS, run_fault  # noqa: E402

TEST = "`tests/test_dbcmap_link.py::test_mapped_fault_rows`"


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.1f} ms ({seconds * 1e3:.1f} cycles)"


def row(name: str) -> dict:
    axis, direction, message, _, what = FAULTS[name]
    run = run_fault(name)
    res = run.session.result()
    onset = run.onset_s
    found = []
    if res["fault"] is not None and run.controller_fault_s is not None:
        found.append(f"controller {res['fault']['kind']} after {_ms(run.controller_fault_s - onset)}")
    if run.drive_fault is not None and run.outcome != "completed":
        found.append(f"drive {run.drive_fault[1].name} after {_ms(run.drive_fault[0] - onset)}")
    rejected = {k: v for k, v in res["e2e"]["violations"].items() if v}
    if run.outcome == "completed":
        sp = run.session.trace()["setpoint_m"][-1]
        drift = max(abs(x - sp) for t, x in run.truth if t >= onset)
        if rejected:
            detected = "not a fault: rejected and counted (controller " + ", ".join(
                f"{k} {v}" for k, v in rejected.items()) + ")"
            outcome = f"completed (settling {res['metrics']['settling_time_s']:.3f} s)"
        else:
            detected = "nothing: no counter, no checksum"
            outcome = (f"completed, WRONG: the controller held a frozen position while the piston drifted "
                       f"{drift * 1e3:.1f} mm from the setpoint")
        valve = "followed the commands"
    else:
        detected = "; ".join(found)
        valve = f"null {_ms(run.valve_null_s - onset).split(' (')[0]} after onset" if run.valve_null_s else "not null"
        outcome = run.outcome
    return {"fault": name, "axis": axis, "what": f"{axis}: {what}", "detected": detected, "valve": valve,
            "run": outcome, "test": TEST}


def main(argv: list[str] | None = None) -> int:
    logging.disable(logging.WARNING)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    rows = [row(name) for name in FAULTS]
    print("| fault | what was done | detected by, after | valve | run | test |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['fault']} | {r['what']} | {r['detected']} | {r['valve']} | {r['run']} | {r['test']} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
