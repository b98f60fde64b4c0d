"""`ehs-hil check-host`: can this host hold a real-time period and its supervision timeouts?

    ehs-hil check-host --period-s 0.001                 # 2 s at 1 kHz, normal priority, plain verdict
    ehs-hil check-host --period-s 0.001 --cpu all --rt-priority 80 --json out/host.json

The measurement and the verdict are `ehs_hil.hostcheck` (docs/bridge.md, "Can this host
hold real time?"); this module is the command line and the short start-up check that
`run --mode realtime` and `target --mode realtime` do (`startup_check`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Any

from ..hostcheck import DRIVE_COMMAND_TIMEOUT_CYCLES, default_timeouts
from .main import CliError

def _set_scheduling(cpu: int | None, priority: int) -> str | None:
    """Pin / raise priority for one measurement; an error text if refused."""
    try:
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
        if priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError, ValueError) as exc:
        return str(exc)
    return None


def _restore_scheduling(affinity, policy, param) -> None:
    try:
        if affinity is not None:
            os.sched_setaffinity(0, affinity)
        if policy is not None:
            os.sched_setscheduler(0, policy, param)
    except (AttributeError, OSError, ValueError):  # pragma: no cover
        pass


def measure_configurations(period_s: float, seconds: float, spin_s: float, timeouts: dict[str, float],
                           cpus: list[int | None], priorities: list[int], quiet: bool = True,
                           check=None) -> list[dict[str, Any]]:
    """One measurement per (cpu, priority); the scheduling is restored after each."""
    from ..hostcheck import check as default_check
    from ..progress import Progress

    check = check or default_check
    try:
        affinity = os.sched_getaffinity(0)
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        affinity = policy = param = None
    configs = [(c, p) for c in cpus for p in priorities]
    out = []
    with Progress(total=len(configs) * seconds, label="check-host", quiet=quiet) as bar:
        for i, (cpu, prio) in enumerate(configs):
            entry: dict[str, Any] = {"cpu": cpu, "rt_priority": prio}
            refused = _set_scheduling(cpu, prio)
            try:
                if refused:
                    entry.update(level="not measured", error=refused)
                else:
                    stats, verdict = check(period_s, seconds, timeouts, spin_s)
                    entry.update(stats=stats.to_dict(), verdict=verdict.to_dict(), level=verdict.level)
            finally:
                _restore_scheduling(affinity, policy, param)
            out.append(entry)
            bar.update((i + 1) * seconds)
    return out


def _label(entry: dict) -> str:
    where = "any CPU" if entry["cpu"] is None else f"CPU {entry['cpu']}"
    prio = f"SCHED_FIFO {entry['rt_priority']}" if entry["rt_priority"] else "normal priority"
    return f"{where}, {prio}"


def _cpus(spec: list[str] | None) -> list[int | None]:
    if not spec:
        return [None]
    out: list[int | None] = []
    for s in spec:
        if s == "all":
            try:
                out += sorted(os.sched_getaffinity(0))
            except AttributeError:  # pragma: no cover
                raise CliError("--cpu all: this system cannot pin processes") from None
            continue
        try:
            out.append(int(s))
        except ValueError:
            raise CliError(f"--cpu must be a CPU number or 'all', got {s!r}") from None
    return out


def _cmd(args: argparse.Namespace) -> int:
    from ..hostcheck import worst

    period = args.period_s
    from ..physics.params import check_period_s

    check_period_s(period)  # the bound and the words of every command
    if not (math.isfinite(args.seconds) and 0 < args.seconds <= 3600):
        raise CliError(f"--seconds must be in (0, 3600], got {args.seconds!r}")
    if args.spin_us is None:  # as the drive spins, but never most of a short period
        args.spin_us = min(200.0, 0.2 * period * 1e6) if (os.cpu_count() or 1) >= 2 else 0.0
    if not (math.isfinite(args.spin_us) and 0 <= args.spin_us * 1e-6 < period):
        raise CliError(f"--spin-us must be in [0, period), got {args.spin_us!r}")
    if args.sensor_timeout_cycles < 1:
        raise CliError(f"--sensor-timeout-cycles must be >= 1, got {args.sensor_timeout_cycles}")
    if args.command_timeout_s is not None and not (math.isfinite(args.command_timeout_s) and args.command_timeout_s > 0):
        raise CliError(f"--command-timeout-s must be > 0, got {args.command_timeout_s!r}")
    if not 0 <= args.rt_priority <= 99:
        raise CliError(f"--rt-priority must be in 0..99, got {args.rt_priority}")
    cpus = _cpus(args.cpu)
    timeouts = default_timeouts(period, args.sensor_timeout_cycles, args.command_timeout_s)
    priorities = [0, args.rt_priority] if args.rt_priority else [0]
    to_stdout = args.json == "-"
    entries = measure_configurations(period, args.seconds, args.spin_us * 1e-6, timeouts, cpus, priorities,
                                     quiet=args.quiet or to_stdout)
    measured = [e for e in entries if e["level"] != "not measured"]
    level = worst(e["level"] for e in measured) if measured else "not measured"
    doc = {"schema": "ehs-hil/check-host/1", "period_s": period, "seconds_each": args.seconds,
           "spin_s": args.spin_us * 1e-6, "timeouts_s": timeouts, "cpu_count": os.cpu_count(),
           "level": level, "configurations": entries}
    if args.json:
        text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
        if to_stdout:
            sys.stdout.write(text)
        else:
            from pathlib import Path

            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(text)
    if not to_stdout and not args.quiet:
        for e in entries:
            print(f"{_label(e)}:")
            if e["level"] == "not measured":
                print(f"  not measured: {e['error']}")
                continue
            for line in e["verdict"]["lines"]:
                print(f"  {line}")
        if len(entries) > 1:
            print(f"overall: {level} (the worst of {len(measured)} measured configurations)")
        if not args.rt_priority:
            print("(normal priority only; --rt-priority N also measures SCHED_FIFO N where allowed)")
        if args.json:
            print(f"wrote {args.json}")
    return 0 if level == "ok" else 1


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "check-host",
        help="measure whether this host can hold a real-time period and its supervision timeouts",
        description=(
            "Like cyclictest for the Python loops of ehs-hil: run a fixed-rate loop at --period-s with the "
            "same sleep-then-spin strategy as `target` and `run` in real time, and report the wake-up "
            "lateness (p50, p99, p99.9, max), the longest gap between ticks and how many gaps were longer than "
            "each supervision timeout (controller sensor timeout, drive command timeout, controller status "
            "timeout), per CPU with --cpu and also with SCHED_FIFO with --rt-priority. Ends with a plain "
            "verdict. Exit 0 when everything is held, 1 when not (marginal or cannot), 2 on bad options."
        ),
        epilog="docs/bridge.md, 'Can this host hold real time?'",
    )
    p.add_argument("--period-s", type=float, required=True, metavar="S", help="the loop period to test, e.g. 0.001")
    p.add_argument("--seconds", type=float, default=2.0, metavar="N",
                   help="measurement time per configuration (default 2)")
    p.add_argument("--spin-us", type=float, default=None, metavar="US",
                   help="spin for the last US microseconds before each deadline, as the drive does "
                        "(default 200, at most a fifth of the period, on two or more CPUs; else 0)")
    p.add_argument("--cpu", action="append", metavar="N|all",
                   help="pin to CPU N for a measurement (repeatable; 'all': each CPU this process may use in turn)")
    p.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="also measure with SCHED_FIFO priority N (needs root or CAP_SYS_NICE; refused ones are "
                        "reported as not measured)")
    p.add_argument("--sensor-timeout-cycles", type=int, default=3, metavar="N",
                   help="the controller's sensor timeout in periods, as `run` (default 3)")
    p.add_argument("--command-timeout-s", type=float, default=None, metavar="S",
                   help=f"the drive's command timeout (default {DRIVE_COMMAND_TIMEOUT_CYCLES} periods, as `target`)")
    p.add_argument("--json", nargs="?", const="-", metavar="FILE",
                   help="write the measurements as JSON to FILE (no FILE: to stdout instead of the text)")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing; the exit status is the verdict")
    p.set_defaults(func=_cmd)


# --- the short check at the start of `run` and `target` in real time -----------------------


def add_startup_check_arguments(p: argparse.ArgumentParser) -> None:
    from ..hostcheck import STARTUP_CHECK_S

    p.add_argument("--host-check-s", type=float, default=STARTUP_CHECK_S, metavar="S",
                   help=f"real time: measure the host for S seconds before starting (default {STARTUP_CHECK_S:g}; "
                        "0 skips it); warns when a supervision timeout is at risk, refuses when the period "
                        "cannot be held (see `ehs-hil check-host`)")
    p.add_argument("--ignore-host-check", action="store_true",
                   help="run even when the start-up host check says the period cannot be held")


def startup_check(prog: str, period_s: float, timeouts: dict[str, float], spin_s: float, seconds: float,
                  ignore: bool, check=None) -> dict[str, Any] | None:
    """The short check before a real-time run: None when skipped (seconds == 0), else the
    measurement as a dict (for the result). Prints one warning line on stderr when the
    verdict is not ok; raises CliError (exit 2, nothing sent yet) when the period cannot be
    held, unless `ignore`."""
    if not seconds:
        return None
    if not (math.isfinite(seconds) and 0 < seconds <= 60):
        raise CliError(f"--host-check-s must be in [0, 60], got {seconds!r}")
    from ..hostcheck import check as default_check

    stats, verdict = (check or default_check)(period_s, seconds, timeouts, spin_s)
    found = [ln for ln in verdict.lines[1:-1] if "cannot" in ln or "marginal" in ln]
    detail = f"{verdict.lines[0]}; " + "; ".join(found)
    if verdict.level == "cannot" and not ignore:
        raise CliError(f"host check: {detail} (--ignore-host-check runs anyway; "
                       f"`ehs-hil check-host --period-s {period_s:g}` measures longer)")
    if verdict.level != "ok":
        print(f"ehs-hil {prog}: warning: host check ({seconds:g} s): {detail}; "
              f"`ehs-hil check-host --period-s {period_s:g}` measures longer", file=sys.stderr, flush=True)
    return {"seconds": seconds, "level": verdict.level, "stats": stats.to_dict(), "lines": verdict.lines}
