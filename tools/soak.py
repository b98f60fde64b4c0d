#!/usr/bin/env python3
"""Soak: a bounded long real-time run at 1 kHz with light random faults; one JSON report.

    python3 tools/soak.py                          # 30 s
    python3 tools/soak.py --minutes 10 --json out/soak.json
    python3 tools/soak.py --seconds 20 --faults none
    python3 tools/soak.py --minutes 10 --fault "drop:rate=0.002" --fault "bitflip:rate=0.001"

Three processes over udp_multicast on loopback: `ehs-hil target` (the drive, real time)
on group B, `ehs-hil faultbridge` between B and group A with the light faults of
ehs_hil.faults.LIGHT_FAULTS (isolated dropped, corrupted, duplicated, cut, stale,
reordered and delayed frames, unknown IDs; seeded), and `ehs-hil run` (the compensated
controller) on A with a repeating trajectory: ramps of 0.5 mm/s up and down over +-0.5 mm
(a CSV written for the run), `--trace-limit` so its memory stays flat.

Reported (JSON, also --json FILE): the run's outcome, its timing (latency p50/p99/p99.9/
max, loop jitter, missed deadlines, gaps over 3 periods), every supervision counter of
both sides (E2E violations by kind, lost frames, rejected frames, stale/lost samples,
longest invalid run, the drive's tick lateness and overruns), the bridge's accounting of
what it injected, whether any invalid frame was accepted (for each kind of invalid frame
the bridge delivered, the receiver must have rejected at least as many: CRC and DLC
exactly), and memory: the RSS of the three processes sampled every `--sample-s` seconds
with its least-squares slope (KiB/min) over the samples after the first minute (or the
second half of a short run).

Supervision is relaxed by default to ride out stalls of `--tolerate-stall-ms` (200 ms:
sensor 200 periods, status 20 cycles, drive 200 ms): this VM stops processes for 3-35 ms
now and then, and for 50 ms and more now and then in minutes (docs/bridge.md), which
would end a minutes-long run at the default 3 periods / 5 ms. That is for measuring, not
safety: `sample_gaps_over_3_periods` and the drive's overruns count how often the default
rules would have tripped. `--strict` keeps the defaults. Exit 0 when the
run completed, no invalid frame was accepted and no process grew by more than
`--max-growth-kib` (1 MiB) after the warm-up (the slope is reported; over seconds it is
page-size noise); 1 otherwise.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

WINDOW_START_S = 3.0


def relaxed(stall_ms: float, period_s: float) -> dict[str, list[str]]:
    """Supervision that rides out a stall of `stall_ms` of either process."""
    cycles = max(3, int(round(stall_ms * 1e-3 / period_s)))
    return {"run": ["--sensor-timeout-cycles", str(cycles), "--status-timeout-cycles", str(max(3, cycles // 10))],
            "target": ["--command-timeout-s", repr(stall_ms * 1e-3)]}


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def write_trajectory(path: Path, duration_s: float, amplitude_m: float = 5e-4, rate_m_per_s: float = 5e-4) -> None:
    """Ramps up and down between -amplitude and +amplitude at `rate`, from 0, repeated."""
    leg = amplitude_m / rate_m_per_s
    points = [(0.0, 0.0)]
    levels = (amplitude_m, 0.0, -amplitude_m, 0.0)
    t, i = 0.0, 0
    while t < duration_s:
        t = min(t + leg, duration_s)
        x = levels[i % 4]
        if t == duration_s and t - points[-1][0] < leg:  # cut the last leg short
            x0 = points[-1][1]
            x = x0 + (x - x0) * (t - points[-1][0]) / leg
        points.append((t, x))
        i += 1
    path.write_text("time_s,position_m\n" + "".join(f"{a!r},{b!r}\n" for a, b in points))


def rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def slope_kib_per_min(samples: list[tuple[float, int]], skip_s: float) -> float | None:
    pts = [(t, v) for t, v in samples if t >= skip_s and v is not None]
    if len(pts) < 3:
        return None
    n = len(pts)
    mt = sum(t for t, _ in pts) / n
    mv = sum(v for _, v in pts) / n
    den = sum((t - mt) ** 2 for t, _ in pts)
    if den == 0:
        return None
    return 60.0 * sum((t - mt) * (v - mv) for t, v in pts) / den


def _growth(samples: list[tuple[float, int]], skip_s: float) -> int | None:
    pts = [v for t, v in samples if t >= skip_s and v is not None]
    return pts[-1] - pts[0] if len(pts) >= 2 else None


def _start(cmd: list[str], log: Path, ready: str, timeout_s: float = 30.0) -> subprocess.Popen:
    fh = log.open("w")
    proc = subprocess.Popen(cmd, stdout=fh, stderr=fh, stdin=subprocess.DEVNULL, env=_env(), cwd=ROOT)
    fh.close()
    end = time.monotonic() + timeout_s
    while ready not in log.read_text():
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise SystemExit(f"soak: {cmd[3]} did not start: {log.read_text()}")
        time.sleep(0.02)
    return proc


def _stop(proc: subprocess.Popen, sig=signal.SIGTERM) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def accepted_invalid(bridge: dict, run: dict, drive: dict) -> dict:
    """For each direction: what the bridge delivered that the receiver must reject, against
    what it rejected. A kind with fewer rejections than injections means an invalid frame was
    accepted. Only the IDs the receiver takes count (the drive takes DriveCommand only; the
    controller's diagnostics pass the bridge too). CRC and DLC failures have no other source
    here, so they must match exactly; a duplicate or a frozen counter is REPEATED, a replay
    WRONG_SEQUENCE (and, after a lost frame, either), so those together at least."""
    out = {}
    received = {"to_controller": ("0x110", "0x111", "0x120"), "to_drive": ("0x100",)}
    for direction, receiver in (("to_controller", run["e2e"]["violations"]), ("to_drive", drive["e2e"]["violations"])):
        by_id = bridge["directions"][direction].get("invalid_by_id", {})
        inv: dict[str, int] = {}
        for aid in received[direction]:
            for tag, n in by_id.get(aid, {}).items():
                inv[tag] = inv.get(tag, 0) + n
        checks = {
            "crc": (inv.get("crc", 0), receiver.get("WRONG_CRC", 0), "exact"),
            "length": (inv.get("length", 0), receiver.get("WRONG_LENGTH", 0), "exact"),
            "counter_stale_repeated": (inv.get("counter", 0) + inv.get("stale", 0) + inv.get("repeated", 0),
                                       receiver.get("REPEATED", 0) + receiver.get("WRONG_SEQUENCE", 0), "at least"),
        }
        out[direction] = {k: {"injected": a, "rejected": b, "rule": rule,
                              "ok": (b == a) if rule == "exact" else (b >= a)} for k, (a, b, rule) in checks.items()}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    length = ap.add_mutually_exclusive_group()
    length.add_argument("--seconds", type=float, default=None, help="run length (default 30)")
    length.add_argument("--minutes", type=float, default=None, help="run length in minutes")
    ap.add_argument("--fault", action="append", metavar="SPEC", help="faults (default: light); 'none' for none")
    ap.add_argument("--seed", type=int, default=None, help="fault seed (default: random, reported)")
    ap.add_argument("--period-s", type=float, default=1e-3)
    ap.add_argument("--controller", default="compensated")
    ap.add_argument("--sample-s", type=float, default=None, help="RSS sampling interval (default 5 s, 1 s if short)")
    ap.add_argument("--strict", action="store_true", help="default supervision (3 periods, 5 ms)")
    ap.add_argument("--tolerate-stall-ms", type=float, default=200.0,
                    help="relaxed supervision rides out stalls this long (default 200 ms)")
    ap.add_argument("--via", choices=("bridge", "wrapper"), default="wrapper",
                    help="faults in the controller's own bus (`ehs-hil run --fault`, default), or in an "
                         "`ehs-hil faultbridge` process between two groups (two more hops of latency)")
    ap.add_argument("--drive-spin-us", type=float, default=200.0,
                    help="the drive's spin before each tick (default 200 us, as ehs-hil target on two CPUs)")
    ap.add_argument("--max-growth-kib", type=float, default=1024.0,
                    help="memory counts as flat when no process grew more than this after the warm-up (default 1 MiB)")
    ap.add_argument("--json", metavar="OUT", help="write the report here too")
    ap.add_argument("--keep", metavar="DIR", help="keep the processes' files (logs, JSON) in DIR")
    args = ap.parse_args(argv)
    duration = 30.0 if args.seconds is None and args.minutes is None else (args.seconds or 60.0 * args.minutes)
    seed = args.seed if args.seed is not None else random.randrange(1 << 20)
    faults = args.fault or ["light"]
    if faults == ["light"]:
        # the light faults act while the controller is certainly listening: from 3 s after the
        # injector starts (the run has connected) to 1 s before the planned end, so every
        # invalid frame delivered meets a running receiver and the accounting is exact
        from ehs_hil.faults import LIGHT_FAULTS

        faults = [f"{spec},after_s={WINDOW_START_S:g},for_s={max(duration - WINDOW_START_S - 1.0, 0.0):g}"
                  for spec in LIGHT_FAULTS]
    sample_s = args.sample_s or (5.0 if duration >= 120 else 1.0)
    rng = random.Random()
    n = rng.randrange(0, 60000)
    group_a = f"239.255.{10 + n // 250}.{1 + n % 250}"
    group_b = f"239.255.{10 + (n + 1) // 250}.{1 + (n + 1) % 250}"
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="ehs-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    traj = work / "trajectory.csv"
    write_trajectory(traj, duration)
    py = [sys.executable, "-m", "ehs_hil"]
    relaxed_args = {} if args.strict else relaxed(args.tolerate_stall_ms, args.period_s)
    if args.via == "wrapper":
        group_b = group_a
    target = _start(py + ["target", "-c", group_b, "--period-s", repr(args.period_s), "--stats-json",
                          str(work / "drive.json"), "--spin-us", repr(args.drive_spin_us), *relaxed_args.get("target", [])],
                    work / "target.stderr", "virtual drive on")
    fault_args = [a for f in faults for a in ("--fault", f)]
    bridge = None
    if args.via == "bridge":
        bridge = _start(py + ["faultbridge", "-A", group_a, "-B", group_b, "--seed", str(seed), "--stats-json",
                              str(work / "bridge.json"), *fault_args], work / "bridge.stderr", "controller side")
    run_cmd = py + ["run", "-c", group_a, "--scenario", str(traj), "--controller", args.controller,
                    "--period-s", repr(args.period_s), "--json", str(work / "run.json"), "--trace-limit", "5000",
                    "--connect-timeout-s", "20", "-q", *relaxed_args.get("run", [])]
    if args.via == "wrapper":
        run_cmd += [*fault_args, "--fault-seed", str(seed)]
    t0 = time.monotonic()
    run = subprocess.Popen(run_cmd, stdout=subprocess.PIPE, stderr=(work / "run.stderr").open("w"),
                           stdin=subprocess.DEVNULL, env=_env(), cwd=ROOT, text=True)
    procs = {"run": run, "target": target, **({"bridge": bridge} if bridge is not None else {})}
    rss = {k: [] for k in procs}
    cpu = {k: [] for k in procs}
    print(f"soak: {duration:.0f} s at {1 / args.period_s:.0f} Hz, faults {' '.join(faults)} (seed {seed}), "
          f"files in {work}", file=sys.stderr, flush=True)
    next_sample = 0.0
    deadline = duration + 60.0
    try:
        while run.poll() is None:
            t = time.monotonic() - t0
            if t >= next_sample:
                for k, p in procs.items():
                    rss[k].append((t, rss_kib(p.pid)))
                    cpu[k].append((t, cpu_s(p.pid)))
                next_sample += sample_s
            if t > deadline:
                print("soak: the run did not end in time; stopping it", file=sys.stderr)
                _stop(run, signal.SIGINT)
                break
            time.sleep(0.2)
    except KeyboardInterrupt:
        _stop(run, signal.SIGINT)
    elapsed = time.monotonic() - t0
    rc = run.wait()
    if bridge is not None:
        _stop(bridge)
    _stop(target)
    report: dict = {"duration_s": duration, "elapsed_s": elapsed, "period_s": args.period_s, "faults": faults,
                    "seed": seed, "via": args.via, "strict_supervision": args.strict,
                    "relaxed_supervision": relaxed_args, "run_exit_status": rc,
                    "files": str(work), "machine": {"cpus": os.cpu_count(), "loadavg_at_end": os.getloadavg()}}
    try:
        run_doc = json.loads((work / "run.json").read_text())
    except (OSError, ValueError) as exc:
        report["error"] = f"no run result: {exc}; {(work / 'run.stderr').read_text()[-500:]}"
        print(json.dumps(report, indent=2))
        return 1
    extra = run_doc["extra"]
    drive = json.loads((work / "drive.json").read_text())
    bridge_doc = json.loads((work / "bridge.json").read_text()) if bridge is not None else extra["faults"]
    skip = 60.0 if duration >= 180 else duration / 2
    report["run"] = {"status": extra["status"], "fault": extra.get("fault"), "samples_run": extra["samples_run"],
                     "samples_planned": extra["samples_planned"], "timing": extra["timing"],
                     "e2e": extra["e2e"], "counters": extra["counters"], "supervision": extra.get("supervision"),
                     "shell": extra.get("shell"), "drive_rejected_frames": extra.get("drive_rejected_frames")}
    report["drive"] = drive
    report["faults_injected"] = {"faults": bridge_doc["faults"], "directions": bridge_doc["directions"],
                                 "forwarding": bridge_doc.get("bridge")}
    checks = accepted_invalid(bridge_doc, extra, drive)
    report["invalid_frames"] = checks
    report["invalid_frame_accepted"] = not all(c["ok"] for d in checks.values() for c in d.values())
    report["memory"] = {k: {"rss_kib_first": v[0][1] if v else None, "rss_kib_last": v[-1][1] if v else None,
                            "rss_kib_max": max((x for _, x in v if x is not None), default=None),
                            "growth_kib_after_warmup": _growth(v, skip),
                            "slope_kib_per_min": slope_kib_per_min(v, skip), "samples": len(v),
                            "slope_from_s": skip}
                        for k, v in rss.items()}
    report["cpu_fraction"] = {k: ((v[-1][1] - v[0][1]) / (v[-1][0] - v[0][0]))
                              if len(v) > 1 and v[-1][1] is not None and v[0][1] is not None and v[-1][0] > v[0][0]
                              else None for k, v in cpu.items()}
    report["rss_samples"] = {k: [[round(t, 1), x] for t, x in v] for k, v in rss.items()}
    growth = [m["growth_kib_after_warmup"] for m in report["memory"].values()]
    report["memory_flat"] = all(g is not None and g < args.max_growth_kib for g in growth)
    ok = extra["status"] == "completed" and not report["invalid_frame_accepted"] and report["memory_flat"]
    report["ok"] = ok
    text = json.dumps(report, indent=2, default=str)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    tm = extra["timing"]
    print(f"soak: {extra['status']} after {elapsed:.0f} s, {extra['samples_run']} samples; latency p50 "
          f"{tm['latency_us']['p50']:.0f} us p99 {tm['latency_us']['p99']:.0f} us max {tm['latency_us']['max']:.0f} us; "
          f"missed {tm['missed_deadlines']}; invalid accepted: {report['invalid_frame_accepted']}; RSS slopes "
          + ", ".join(f"{k} {m['slope_kib_per_min']:.1f}" for k, m in report["memory"].items()
                      if m["slope_kib_per_min"] is not None) + " KiB/min", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
