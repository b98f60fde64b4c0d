#!/usr/bin/env python3
"""Real-time timing of link canopen beside link ehs, two processes over a bus; prints one JSON object.

    python3 tools/bench_canopen_realtime.py [--duration-s 5] [-i udp_multicast] [-c GROUP]
    tools/with-vcan0 python3 tools/bench_canopen_realtime.py -i socketcan -c vcan0

For each link: `ehs-hil target --link L --mode realtime` and `ehs-hil run --link L --mode
realtime --scenario ramp --duration-s D --controller compensated` with relaxed supervision
(sensor timeout 50 cycles, status timeout 10 cycles: the VM's stalls would otherwise end
the run; a fault is reported, not hidden). From the run's JSON: the session's latency from a
sample's first frame to the command's send (p50, p99, max), loop-period jitter, missed
deadlines (command later than one period after the sample), lost samples; for canopen
also the SYNC clock (interval and jitter of the SYNCs the master sent, SYNCs more than
half a period off) and SYNC -> last TPDO of its sample. SYNC to command = SYNC to sample
+ the session's latency (both reported; their p50 sum is `sync_to_command_p50_us`).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RELAXED = ["--sensor-timeout-cycles", "50", "--status-timeout-cycles", "10"]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _pair(link: str, bus: list[str], duration_s: float, tmp: Path) -> dict:
    err = (tmp / f"{link}.target.stderr").open("w")
    extra = ["--command-timeout-s", "0.1"] if link == "ehs" else []
    target = subprocess.Popen([sys.executable, "-m", "ehs_hil", "target", *bus, "--link", link, "--mode", "realtime",
                               *extra], stdout=err, stderr=err, env=_env(), cwd=ROOT)
    try:
        end = time.monotonic() + 30
        while "virtual drive on" not in (tmp / f"{link}.target.stderr").read_text():
            if target.poll() is not None or time.monotonic() > end:
                raise SystemExit(f"target {link} did not start: {(tmp / f'{link}.target.stderr').read_text()}")
            time.sleep(0.05)
        out = tmp / f"{link}.json"
        proc = subprocess.run([sys.executable, "-m", "ehs_hil", "run", *bus, "--link", link, "--mode", "realtime",
                               "--scenario", "ramp", "--duration-s", str(duration_s), "--controller", "compensated",
                               "--json", str(out), "-q", *RELAXED], capture_output=True, text=True, env=_env(), cwd=ROOT,
                              timeout=duration_s + 120)
    finally:
        target.terminate()
        target.wait(10)
    if not out.exists():
        return {"exit_status": proc.returncode, "error": proc.stderr.strip().splitlines()[-1:]}
    r = json.loads(out.read_text())
    extra = r.get("extra", {})
    t = extra.get("timing", {})
    row = {"exit_status": proc.returncode, "fault": extra.get("fault"), "samples": t.get("samples"),
           "latency_us": t.get("latency_us"), "loop_period_jitter_us": t.get("loop_period_jitter_us"),
           "missed_deadlines": t.get("missed_deadlines"),
           "lost_samples": extra.get("counters", {}).get("lost_samples"),
           "stderr_tail": proc.stderr.strip().splitlines()[-2:]}
    if link == "canopen":
        c = extra.get("canopen", {}).get("timing", {})
        row["canopen"] = c
        row["incomplete_samples"] = extra.get("counters", {}).get("incomplete_samples")
        try:
            row["sync_to_command_p50_us"] = c["sync_to_sample_us"]["p50"] + row["latency_us"]["p50"]
        except (KeyError, TypeError):
            pass
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration-s", type=float, default=5.0)
    ap.add_argument("-i", "--interface", default="udp_multicast")
    ap.add_argument("-c", "--channel", default=None)
    args = ap.parse_args(argv)
    channel = args.channel or f"239.255.{random.randrange(100, 200)}.{random.randrange(1, 250)}"
    bus = ["-i", args.interface, "-c", channel]
    tmp = Path(tempfile.mkdtemp(prefix="bench-canopen-rt-"))
    out = {"bus": {"interface": args.interface, "channel": channel}, "duration_s": args.duration_s,
           "load_average": os.getloadavg(), "cpus": os.cpu_count()}
    for link in ("ehs", "canopen"):
        out[link] = _pair(link, bus, args.duration_s, tmp)
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
