#!/usr/bin/env python3
"""What recording costs the 1 kHz loop: real-time runs with and without `--log`; one JSON object.

    python3 tools/bench_logging.py                             # none / .blf / .log, 3 repeats of 10 s
    python3 tools/bench_logging.py --formats none blf log asc --repeats 5 --duration-s 20 --out out/bench_logging.json

For every repeat, scheduling configuration (`--configs plain rt`, as tools/bench_bridge.py)
and format (in a shuffled order per repeat, so slow phases of a shared machine do not fall
on one format): `ehs-hil target` (real time, 1 kHz, udp_multicast on
loopback, its own group) and `ehs-hil run --scenario ramp --duration-s D --controller
compensated` as two processes, both with `--log FILE.<format>` (nothing for `none`).
From the run's result JSON: latency from a PositionFeedback's arrival to the
DriveCommand's send (p50, p99, p99.9, max), missed deadlines (command later than one
period after its sample), sample gaps over 3 periods; from the log: frames written and
dropped, file size; from the target: tick lateness and overruns. Supervision is relaxed
(tools/bench_bridge.py RELAXED) so a scheduler stall does not end a run. The summary per
format pools the repeats (medians of p50/p99, max of max, missed deadlines over all
samples) and compares each format with `none`.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from bench_bridge import CONFIGS, RELAXED, _env, _lateness, _start_target, _stop, machine_noise, rt_allowed  # noqa: E402

FORMATS = ("none", "blf", "log", "asc", "csv", "trc")


def one_run(fmt: str, duration_s: float, tmp: Path, index: int, config: str = "plain") -> dict:
    n = random.Random(os.getpid() * 1000 + index + time.time_ns()).randrange(0, 60000)
    bus = ["-c", f"239.255.{10 + n // 250}.{1 + n % 250}"]
    tag = f"{index:02d}_{config}_{fmt}"
    stderr = tmp / f"target_{tag}.stderr"
    logs = {} if fmt == "none" else {"target": tmp / f"drive_{tag}.{fmt}", "run": tmp / f"run_{tag}.{fmt}"}
    out = tmp / f"run_{tag}.json"
    target = _start_target(bus, 1e-3, "realtime", RELAXED["target"] + CONFIGS[config]["target"]
                           + (["--log", str(logs["target"])] if logs else []), stderr)
    t0 = time.monotonic()
    try:
        run = subprocess.run([sys.executable, "-m", "ehs_hil", "run", *bus, "--scenario", "ramp", "--duration-s",
                              repr(duration_s), "--controller", "compensated", "--json", str(out), "-q",
                              *RELAXED["run"], *CONFIGS[config]["run"], *(["--log", str(logs["run"])] if logs else [])],
                             capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=duration_s * 20 + 60)
    finally:
        wall = time.monotonic() - t0
        _stop(target)
    row: dict = {"format": fmt, "config": config, "repeat": index, "exit_status": run.returncode, "wall_s": round(wall, 2)}
    if not out.exists():
        row.update(status="no result", fault=(run.stderr.strip().splitlines() or ["?"])[-1])
        return row
    extra = json.loads(out.read_text())["extra"]
    timing = extra["timing"]
    row.update({
        "status": extra["status"],
        "fault": extra["fault"]["message"] if extra.get("fault") else None,
        "samples": timing["samples"],
        "latency_us": {k: round(v, 1) for k, v in timing["latency_us"].items() if v is not None},
        "missed_deadlines": timing["missed_deadlines"],
        "sample_gaps_over_3_periods": timing.get("sample_gaps_over_3_periods"),
        "loop_period_jitter_us": timing["loop_period_jitter_us"],
    })
    row["drive_tick_lateness_us"] = _lateness(stderr.read_text())
    if logs:
        rec = extra.get("log") or {}
        row["run_log"] = {"frames": rec.get("written"), "dropped": rec.get("dropped"),
                          "bytes": logs["run"].stat().st_size if logs["run"].exists() else None}
        side = logs["target"].with_name(logs["target"].name + ".json")
        if side.exists():
            frames = (json.loads(side.read_text()).get("log") or {}).get("frames") or {}
            row["drive_log"] = {"frames": frames.get("written"), "dropped": frames.get("dropped"),
                                "bytes": logs["target"].stat().st_size}
        for path in logs.values():  # keep the disk small over many repeats
            for p in (path, path.with_name(path.name + ".json")):
                p.unlink(missing_ok=True)
    return row


def summarise(rows: list[dict]) -> dict:
    """Per configuration, per format (module docstring)."""
    return {config: _summarise([r for r in rows if r["config"] == config])
            for config in dict.fromkeys(r["config"] for r in rows)}


def _summarise(rows: list[dict]) -> dict:
    out: dict = {}
    for fmt in dict.fromkeys(r["format"] for r in rows):
        ok = [r for r in rows if r["format"] == fmt and "latency_us" in r]
        if not ok:
            out[fmt] = {"runs": 0}
            continue
        samples = sum(r["samples"] for r in ok)
        missed = sum(r["missed_deadlines"] for r in ok)
        out[fmt] = {
            "runs": len(ok),
            "completed": sum(r["status"] == "completed" for r in ok),
            "samples": samples,
            "latency_p50_us_median": round(statistics.median(r["latency_us"]["p50"] for r in ok), 1),
            "latency_p99_us_median": round(statistics.median(r["latency_us"]["p99"] for r in ok), 1),
            "latency_p99_us_worst": max(r["latency_us"]["p99"] for r in ok),
            "latency_p999_us_median": round(statistics.median(r["latency_us"]["p999"] for r in ok), 1),
            "latency_max_us": max(r["latency_us"]["max"] for r in ok),
            "missed_deadlines": missed,
            "missed_per_run": [r["missed_deadlines"] for r in ok],
            "missed_per_run_median": statistics.median(r["missed_deadlines"] for r in ok),
            "missed_fraction": missed / samples if samples else None,
            "sample_gaps_over_3_periods": sum(r.get("sample_gaps_over_3_periods") or 0 for r in ok),
            "frames_dropped": sum((r.get("run_log") or {}).get("dropped") or 0 for r in ok)
            + sum((r.get("drive_log") or {}).get("dropped") or 0 for r in ok),
        }
    base = out.get("none")
    if base and base.get("runs"):
        for fmt, s in out.items():
            if fmt == "none" or not s.get("runs"):
                continue
            s["vs_none"] = {
                "latency_p50_us": round(s["latency_p50_us_median"] - base["latency_p50_us_median"], 1),
                "latency_p99_us": round(s["latency_p99_us_median"] - base["latency_p99_us_median"], 1),
                "missed_deadlines": s["missed_deadlines"] - base["missed_deadlines"],
                "missed_per_run_median": s["missed_per_run_median"] - base["missed_per_run_median"],
            }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--formats", nargs="+", choices=FORMATS, default=["none", "blf", "log"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--configs", nargs="+", choices=tuple(CONFIGS), default=["plain"],
                        help="scheduling as tools/bench_bridge.py: plain (normal), rt (SCHED_FIFO 50, pinned, spin)")
    parser.add_argument("--duration-s", type=float, default=10.0, help="ramp length per run (s)")
    parser.add_argument("--no-noise", action="store_true", help="skip the machine-noise reference (5 s)")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)
    configs = list(args.configs)
    notes = []
    if "rt" in configs and not rt_allowed():
        configs.remove("rt")
        notes.append("rt skipped: SCHED_FIFO not allowed here (needs root or CAP_SYS_NICE)")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_logging_") as d:
        tmp = Path(d)
        for rep in range(args.repeats):
            order = [(c, f) for c in configs for f in args.formats]
            random.Random(rep).shuffle(order)
            for config, fmt in order:
                row = one_run(fmt, args.duration_s, tmp, rep, config)
                rows.append(row)
                lat = row.get("latency_us", {})
                print(f"bench_logging: repeat {rep} {config} {fmt:4s}: {row.get('status')}, latency p50 {lat.get('p50')} "
                      f"p99 {lat.get('p99')} max {lat.get('max')} us, missed {row.get('missed_deadlines')} "
                      f"of {row.get('samples')}", file=sys.stderr, flush=True)
    import can

    doc = {
        "benchmark": "logging cost, real time 1 kHz over udp_multicast (loopback), both processes logging",
        "command": "python3 tools/bench_logging.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": {"python": platform.python_version(), "python_can": can.__version__,
                    "platform": platform.platform(), "cpus": os.cpu_count()},
        "duration_s": args.duration_s, "repeats": args.repeats, "notes": notes,
        "summary": summarise(rows),
        "runs": rows,
    }
    if not args.no_noise:
        doc["machine_noise"] = machine_noise(5e-4, 5.0)
    text = json.dumps(doc, indent=1)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
