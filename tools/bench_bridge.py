#!/usr/bin/env python3
"""Benchmark the CAN bridge end to end; prints one JSON object.

    python3 tools/bench_bridge.py                          # udp_multicast (and vcan0 if present)
    tools/with-vcan0 python3 tools/bench_bridge.py --bus all
    python3 tools/bench_bridge.py --rates 1000 1500 2000 --duration-s 5 --configs plain rt

For every bus, loop rate and scheduling configuration: `ehs-hil target` (real time) and
`ehs-hil run --scenario ramp --duration-s D --controller compensated` as two processes,
and from the run's result JSON the controller's timing: latency from a PositionFeedback's
arrival to the DriveCommand's send (p50, p99, max), loop period jitter, missed deadlines
(command later than one period after the sample); from the target its tick lateness.
Configurations: `plain` (normal priority; the drive spins the last 200 us before a tick),
`rt` (both SCHED_FIFO priority 50, drive pinned to CPU 0 and controller to CPU 1, the
controller also spins 150 us before a sample is due; on one CPU only the priority;
needs root or CAP_SYS_NICE, otherwise skipped with a note). A rate "keeps its
deadlines" when the run completes without a fault, its p99 latency is below the period and
at most 0.5 % of the commands miss it. "machine_noise" is a bare periodic sleep loop
(plain and SCHED_FIFO) for scale: how late this machine wakes any process.
Supervision is relaxed while measuring (see RELAXED); --strict uses the defaults.

Also: lock-step round trip per cycle (the intrinsic cost of one cycle over the bus, no
clock), the codec's cost per frame (tools/bench_codec.py) and the bus load per cycle
(tools/bus_load.py, scaled to each rate: the drive and controller send status and
diagnostics every 10 cycles, so all frame rates scale with the loop rate).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import random
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

# "Keeps its deadlines": p99 latency below the period and at most 0.5 % of the commands
# later than one period. Shared VMs stall every process for milliseconds now and then
# (see "machine_noise"), which no user-space loop can hide; 0.5 % is that stall rate.
MISSED_BUDGET = 5e-3
CONFIGS = {
    "plain": {"target": [], "run": []},
    "rt": {"target": ["--rt-priority", "50"], "run": ["--rt-priority", "50", "--spin-us", "150"]},
}
if (os.cpu_count() or 1) >= 2:  # rt: drive and controller on CPUs of their own
    CONFIGS["rt"]["target"] += ["--cpu", "0"]
    CONFIGS["rt"]["run"] += ["--cpu", "1"]
else:  # one CPU (the UML guest): a spinning process only delays the other
    CONFIGS["rt"]["run"] = ["--rt-priority", "50"]
# Supervision while measuring: relaxed (50 periods, 100 ms), so a scheduler stall does not
# end the run and the full timing distribution is measured; `sample_gaps_over_3_periods`
# counts how often the default 3-period rule would have tripped. --strict: the defaults.
RELAXED = {"target": ["--command-timeout-s", "0.1"],
           "run": ["--sensor-timeout-cycles", "50", "--status-timeout-cycles", "10"]}


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def vcan0_available() -> bool:
    if not os.path.exists("/sys/class/net/vcan0"):
        return False
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind(("vcan0",))
    except (OSError, AttributeError):
        return False
    return True


def rt_allowed() -> bool:
    try:
        pid = os.fork()
    except OSError:
        return False
    if pid == 0:  # try in a child so this process keeps its normal priority
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            os._exit(0)
        except (OSError, AttributeError):
            os._exit(1)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status) == 0


def _start_target(bus: list[str], period_s: float, mode: str, extra: list[str], log: Path) -> subprocess.Popen:
    fh = log.open("w")
    proc = subprocess.Popen([sys.executable, "-m", "ehs_hil", "target", *bus, "--mode", mode,
                             "--period-s", repr(period_s), *extra],
                            stdout=fh, stderr=fh, stdin=subprocess.DEVNULL, env=_env(), cwd=ROOT)
    fh.close()
    end = time.monotonic() + 30
    while "virtual drive on" not in log.read_text():
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise SystemExit(f"bench_bridge: target did not start: {log.read_text()}")
        time.sleep(0.02)
    return proc


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _lateness(text: str) -> dict | None:
    m = re.search(r"tick lateness p50 (\d+) us, p99 (\d+) us, max (\d+) us, overruns (\d+)", text)
    if not m:
        return None
    return {"p50": int(m[1]), "p99": int(m[2]), "max": int(m[3]), "overruns": int(m[4])}


def one_run(bus: list[str], rate_hz: float, mode: str, config: str, duration_s: float, tmp: Path,
            strict: bool = False) -> dict:
    period = 1.0 / rate_hz
    opts = {k: v + ([] if strict or mode != "realtime" else RELAXED[k]) for k, v in CONFIGS[config].items()}
    log = tmp / f"target_{mode}_{config}_{int(rate_hz)}.log"
    out = tmp / f"run_{mode}_{config}_{int(rate_hz)}.json"
    target = _start_target(bus, period, mode, opts["target"] if mode == "realtime" else [], log)
    t0 = time.monotonic()
    try:
        run = subprocess.run([sys.executable, "-m", "ehs_hil", "run", *bus, "--mode", mode, "--period-s", repr(period),
                              "--scenario", "ramp", "--duration-s", repr(duration_s), "--controller", "compensated",
                              "--json", str(out), "-q", *(opts["run"] if mode == "realtime" else [])],
                             capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=duration_s * 20 + 60)
    finally:
        wall = time.monotonic() - t0
        _stop(target)
    row: dict = {"rate_hz": rate_hz, "mode": mode, "config": config, "exit_status": run.returncode,
                 "wall_s": round(wall, 2)}
    if out.exists():
        doc = json.loads(out.read_text())
        extra = doc["extra"]
        timing = extra["timing"]
        row.update({
            "status": extra["status"],
            "fault": extra["fault"]["message"] if extra.get("fault") else None,
            "samples": timing["samples"],
            "latency_us": timing["latency_us"],
            "loop_period_us": timing["loop_period_us"],
            "loop_period_jitter_us": timing["loop_period_jitter_us"],
            "sample_period_jitter_us": timing["sample_period_jitter_us"],
            "missed_deadlines": timing["missed_deadlines"],
            "missed_fraction": (timing["missed_deadlines"] / timing["samples"]) if timing["samples"] else None,
            "sample_gaps_over_3_periods": timing.get("sample_gaps_over_3_periods"),
            "e2e_violations": {k: v for k, v in extra["e2e"]["violations"].items() if v},
        })
    else:
        row.update({"status": "no result", "fault": (run.stderr.strip().splitlines() or ["?"])[-1]})
    row["drive_tick_lateness_us"] = _lateness(log.read_text())
    if mode == "realtime":
        row["keeps_deadlines"] = bool(row.get("status") == "completed"
                                      and row.get("missed_fraction") is not None
                                      and row["missed_fraction"] <= MISSED_BUDGET
                                      and row["latency_us"]["p99"] < 1e6 * period)
    else:
        # one lock-step cycle = command out, plant period, sensors back, controller update
        mean = (row.get("loop_period_us") or {}).get("mean")
        row["round_trip_us_per_cycle"] = round(mean, 1) if mean is not None else None
        row["equivalent_rate_hz"] = round(1e6 / mean) if mean else None
    return row


def machine_noise(period_s: float = 5e-4, duration_s: float = 5.0) -> dict:
    """Wake-up lateness of a bare periodic loop (select-based sleep), plain and SCHED_FIFO."""
    code = (
        "import os, select, sys, time\n"
        "if sys.argv[1] == 'rt':\n"
        "    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))\n"
        f"T = {period_s!r}; late = []\n"
        "t = time.perf_counter() + T; end = t + float(sys.argv[2])\n"
        "while t < end:\n"
        "    d = t - time.perf_counter()\n"
        "    if d > 0: select.select([], [], [], d)\n"
        "    late.append(time.perf_counter() - t); t += T\n"
        "late.sort(); n = len(late)\n"
        "print(late[n // 2] * 1e6, late[int(0.99 * n)] * 1e6, late[int(0.999 * n)] * 1e6, late[-1] * 1e6,"
        " sum(x > 1e-3 for x in late), n)\n"
    )
    out = {}
    for config in ("plain", "rt"):
        if config == "rt" and not rt_allowed():
            continue
        text = subprocess.run([sys.executable, "-c", code, config, repr(duration_s)], capture_output=True,
                              text=True, timeout=duration_s + 30).stdout.split()
        p50, p99, p999, worst, over, n = (float(v) for v in text)
        out[config] = {"period_us": period_s * 1e6, "wakeups": int(n), "late_p50_us": round(p50),
                       "late_p99_us": round(p99), "late_p999_us": round(p999), "late_max_us": round(worst),
                       "late_over_1ms": int(over)}
    return out


def bus_load_per_cycle(rates: list[float]) -> dict:
    from bus_load import DEFAULT_DBC, bus_load

    base = bus_load(DEFAULT_DBC)  # GenMsgCycleTime: the 1 kHz design
    bits_cycle = sum(m["bits_worst_case"] * m["frames_per_s"] for m in base["messages"]) / 1000.0
    bits_spont = sum(m["bits_worst_case"] * m["spontaneous_frames_per_s_max"] for m in base["messages"]) / 1000.0
    return {
        "bitrate_bps": base["bitrate_bps"],
        "bits_per_cycle_cyclic": bits_cycle,
        "bits_per_cycle_worst_case": bits_cycle + bits_spont,
        "frames_per_cycle": sum(m["frames_per_s"] for m in base["messages"]) / 1000.0,
        "load_pct_at_rate": {
            str(int(r)): {"cyclic": round(100 * bits_cycle * r / base["bitrate_bps"], 2),
                          "worst_case": round(100 * (bits_cycle + bits_spont) * r / base["bitrate_bps"], 2)}
            for r in rates
        },
        "limit_pct": 50.0,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bus", choices=("auto", "udp_multicast", "vcan0", "all"), default="auto",
                        help="auto: udp_multicast, plus vcan0 when it exists")
    parser.add_argument("--rates", type=float, nargs="+", default=[1000.0, 1500.0, 2000.0])
    parser.add_argument("--configs", nargs="+", choices=tuple(CONFIGS), default=list(CONFIGS))
    parser.add_argument("--duration-s", type=float, default=5.0, help="ramp length per real-time run")
    parser.add_argument("--strict", action="store_true",
                        help="default supervision (3 periods, 5 ms) instead of the relaxed one (a stall ends the run)")
    parser.add_argument("--no-codec", action="store_true", help="skip the codec micro-benchmark")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)

    buses: list[tuple[str, list[str]]] = []
    group = f"239.255.{random.randrange(1, 250)}.{random.randrange(1, 250)}"
    if args.bus in ("auto", "udp_multicast", "all"):
        buses.append(("udp_multicast", ["-c", group]))
    if args.bus in ("vcan0", "all") or (args.bus == "auto" and vcan0_available()):
        if not vcan0_available():
            raise SystemExit("bench_bridge: no vcan0 here (run under tools/with-vcan0)")
        buses.append(("socketcan vcan0", ["-i", "socketcan", "-c", "vcan0"]))
    configs = list(args.configs)
    notes = []
    if "rt" in configs and not rt_allowed():
        configs.remove("rt")
        notes.append("rt configuration skipped: SCHED_FIFO refused (needs root or CAP_SYS_NICE)")

    result: dict = {
        "tool": "tools/bench_bridge.py",
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "kernel": platform.release(),
        "vcan_backend": os.environ.get("EHS_HIL_VCAN_BACKEND"),
        "scenario": f"ramp {args.duration_s:g} s, compensated",
        "missed_budget_fraction": MISSED_BUDGET,
        "supervision": "default (3 periods, 5 ms)" if args.strict else "relaxed (50 periods, 100 ms) to measure",
        "notes": notes,
        "buses": {},
    }
    with tempfile.TemporaryDirectory(prefix="bench_bridge_") as tmpdir:
        tmp = Path(tmpdir)
        for name, bus in buses:
            rows = [one_run(bus, 1000.0, "lockstep", "plain", 2.0, tmp)]
            for config in configs:
                for rate in args.rates:
                    rows.append(one_run(bus, rate, "realtime", config, args.duration_s, tmp, args.strict))
                    print(f"bench_bridge: {name} {config} {rate:g} Hz: {rows[-1].get('status')} "
                          f"missed {rows[-1].get('missed_deadlines')}", file=sys.stderr, flush=True)
            kept = [r["rate_hz"] for r in rows if r.get("keeps_deadlines")]
            best = {c: max((r["rate_hz"] for r in rows if r.get("keeps_deadlines") and r["config"] == c), default=None)
                    for c in configs}
            result["buses"][name] = {"runs": rows, "highest_rate_keeping_deadlines_hz": max(kept, default=None),
                                     "highest_rate_by_config_hz": best}
    result["machine_noise"] = machine_noise(duration_s=min(args.duration_s, 5.0))
    result["bus_load"] = bus_load_per_cycle(args.rates)
    if not args.no_codec:
        from bench_codec import bench

        codec = bench(2000, 15)
        result["codec_us_per_frame"] = {n: {"encode": v["encode_e2e_us"], "decode": v["decode_e2e_us"]}
                                        for n, v in codec["messages"].items()}
        result["codec_controller_per_cycle_us"] = codec["controller_per_cycle_us"]
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
