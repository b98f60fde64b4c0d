"""`ehs-hil demo`: the whole loop in one command, the README's main job.

    ehs-hil demo                      # lock step over udp_multicast on loopback -> out/demo
    ehs-hil demo --mode realtime      # 1 kHz real time (about 45 s)
    ehs-hil demo -i socketcan -c vcan0 --out out/demo-vcan
    ehs-hil demo --link canopen       # the same against the virtual CANopen axis (docs/canopen.md)

Runs step and ramp with the compensated, uncompensated and PID controllers: six runs,
each against a freshly started `ehs-hil target` process (the virtual drive) with this
process as the controller, so drive and controller are two processes on the bus. Writes
one result JSON + trace CSV per run into --out, then the report (`build_report`: paper
figures, one plot per run, report.md, report.json) and prints the table.

One target process per run, not one reset between runs: every run must start with the
plant at rest at mid stroke, as `ehs-hil simulate` does, and a drive has no command that
moves the piston back (a CiA 408 drive cannot teleport its axis); a fresh process gives
exactly that state, so lock step reproduces the in-process simulation. It costs about
0.6 s of start-up per run; in lock step that is overlapped with the previous run (the
next target starts on its own multicast group while the current run is still going), in
real time not (a starting process would steal CPU from the running loop).

In real time a run that a scheduler stall ends with SENSOR_TIMEOUT or the drive's
COMMAND_TIMEOUT is repeated (at most twice, and said so): on a shared VM either process is
sometimes not scheduled for several milliseconds (docs/bridge.md, "Measured").

On the default bus each run gets its own multicast group (239.255.X.Y, random per demo),
so parallel demos and tests on one machine never cross-talk. With -i/-c (e.g. vcan0) the
runs share that bus one after the other.
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import time
from pathlib import Path

from ..transport import (DEFAULT_UDP_GROUP, TransportError, add_bus_arguments, bus_kwargs_from_args, open_bus,
                         resolve_bus_config)
from .main import CliError

SCENARIOS = ("step", "ramp")
CONTROLLERS = ("uncompensated", "compensated", "pid")
DEFAULT_OUT = "out/demo"
TARGET_READY_TIMEOUT_S = 20.0
# Real time on a shared machine: a multi-millisecond stall of either process trips the
# 3-period / 5 ms supervision (as it should); such a run is repeated, at most twice.
REALTIME_RETRIES = 2
TIMING_FAULTS = ("SENSOR_TIMEOUT", "DRIVE_FAULT")


def _unique_groups(n: int, rng: random.Random) -> list[str]:
    base = rng.randrange(1, 250)
    lo = rng.randrange(1, 250 - n)
    return [f"239.255.{base}.{lo + i}" for i in range(n)]


class _Target:
    """One `ehs-hil target` subprocess; ready once its start-up line is on stderr."""

    def __init__(self, bus_args: list[str], mode: str, period_s: float, log_file: Path, extra: list[str]) -> None:
        self.log_file = log_file
        self._fh = log_file.open("w")
        cmd = [sys.executable, "-m", "ehs_hil", "target", "--mode", mode, "--period-s", repr(period_s),
               *bus_args, *extra]
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen(cmd, stdout=self._fh, stderr=self._fh, env=env, stdin=subprocess.DEVNULL)

    def wait_ready(self, timeout_s: float = TARGET_READY_TIMEOUT_S) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if "virtual drive on" in self.log_file.read_text():
                return
            if self.proc.poll() is not None:
                raise CliError(f"the target exited with status {self.proc.returncode}: {self.tail()}")
            time.sleep(0.02)
        raise CliError(f"the target did not start within {timeout_s:g} s: {self.tail()}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._fh.close()

    def tail(self) -> str:
        lines = [ln for ln in self.log_file.read_text().splitlines() if ln.strip()]
        return " | ".join(lines[-3:]) or "(no output)"


def _cmd(args: argparse.Namespace) -> int:
    from ..physics.params import load_params
    from ..scenarios import by_name
    from ..session import ControllerSession, SessionLimits
    from ..report.build import build_report, render_text
    from ..bridge.console import timing_line
    from ..bridge.controller import execute_run
    from ..bridge.shell import set_realtime_priority
    from .run import controller_params_for_mode

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} exists and is not a directory")
    from ..physics.params import check_period_s
    from .args import adapt_to_link, link_choice, loop_params

    loop_base = loop_params(args, load_params(args.params))  # the period: --period-s, else the file's [loop]
    check_period_s(args.period_s)
    if args.sensor_timeout_cycles < 1:
        raise CliError(f"--sensor-timeout-cycles must be >= 1, got {args.sensor_timeout_cycles}")
    if args.command_timeout_s is not None and not args.command_timeout_s > 0:
        raise CliError(f"--command-timeout-s must be > 0, got {args.command_timeout_s!r}")
    bus_kwargs = bus_kwargs_from_args(args)
    try:
        config = resolve_bus_config(**bus_kwargs)
        open_bus(**bus_kwargs).shutdown()  # a channel that cannot be opened fails here, before any file
    except TransportError as exc:
        raise CliError(str(exc)) from None
    runs = [(s, c) for s in SCENARIOS for c in CONTROLLERS]
    unique = config["interface"] == "udp_multicast" and config.get("channel") == DEFAULT_UDP_GROUP and not args.channel
    groups = _unique_groups(len(runs), random.Random()) if unique else [None] * len(runs)
    fixed = []
    for opt, value in (("-i", args.interface), ("-c", args.channel), ("-b", args.bitrate), ("--bus-config", args.bus_config)):
        if value is not None:
            fixed += [opt, str(value)]
    if args.fd:
        fixed.append("--fd")

    def target_args(i: int) -> list[str]:
        return fixed + (["-c", groups[i]] if groups[i] else [])

    params, auto_delay = controller_params_for_mode(loop_base, args.mode, args.period_s,
                                                    args.command_delay_s)
    from ..links import LinkError, controller_link
    from .args import _link_options

    link_name, link_opts = link_choice(args)
    try:  # built once here so a bad link configuration is one line before any process starts
        first_link = controller_link(link_name, args.period_s, args.mode, None, {"dbc": args.dbc, "params": params,
                                                                                   **link_opts})
    except LinkError as exc:
        raise CliError(str(exc)) from None
    params, auto_delay = adapt_to_link("demo", first_link, params, auto_delay, args.command_delay_s)
    out.mkdir(parents=True, exist_ok=True)  # only once the configuration is known to be good
    rt = ["--rt-priority", str(args.rt_priority)] if args.rt_priority else []
    warning = set_realtime_priority(args.rt_priority, args.cpu)
    if warning:
        print(f"ehs-hil demo: warning: {warning}", file=sys.stderr)
    extra = rt + (["--params", args.params] if args.params else []) + (["--dbc", args.dbc] if args.dbc else [])
    if args.command_timeout_s is not None:
        extra += ["--command-timeout-s", repr(args.command_timeout_s)]
    extra += ["--link", link_name]  # the drive speaks the same link, with the same link options
    for opt in _link_options(True).get(link_name, ()):  # the target side's options (canopen: --axis, not --noise-shaping)
        if opt.dest in link_opts:
            extra += [opt.flag, str(link_opts[opt.dest])]
    # Start the next target while the current run goes, but only in lock step: a shared bus
    # (vcan0) cannot host two drives, and in real time a process starting up (0.6 s of CPU)
    # would steal the CPU the drive and the controller need.
    overlap = unique and args.mode == "lockstep"
    t_start = time.monotonic()
    print(f"ehs-hil demo: {len(runs)} runs, {args.mode}, period {args.period_s * 1e3:g} ms, "
          f"bus {config['interface']}" + (" (one multicast group per run)" if unique else f" {config.get('channel')}"),
          flush=True)
    results, failures, poor = [], [], []
    pending = _Target(target_args(0), args.mode, args.period_s, out / f"target_{runs[0][0]}_{runs[0][1]}.log", extra)
    try:
        for i, (scen, ctl) in enumerate(runs):
            target = pending
            pending = None
            target.wait_ready()
            if overlap and i + 1 < len(runs):
                nxt = runs[i + 1]
                pending = _Target(target_args(i + 1), args.mode, args.period_s,
                                  out / f"target_{nxt[0]}_{nxt[1]}.log", extra)
            scenario = by_name(scen)
            run_bus = dict(bus_kwargs)
            if groups[i]:
                run_bus["channel"] = groups[i]
            t0 = time.monotonic()
            for attempt in range(1 + (REALTIME_RETRIES if args.mode == "realtime" else 0)):
                if attempt:
                    print(f"  {scen:<5} {ctl:<14} retry  ({session.fault.message}: a scheduler stall?)", flush=True)
                    target = _Target(target_args(i), args.mode, args.period_s,
                                     out / f"target_{scen}_{ctl}_retry{attempt}.log", extra)
                    target.wait_ready()
                limits = SessionLimits(sensor_timeout_cycles=args.sensor_timeout_cycles)
                session = ControllerSession(params, ctl, scenario, args.period_s, args.mode, limits=limits,
                                            link=controller_link(link_name, args.period_s, args.mode, limits,
                                                                 {"dbc": args.dbc, **link_opts}))
                try:
                    res = execute_run(session, params, run_bus, json_path=out / f"{scen}_{ctl}.json",
                                      log_path=(out / f"{scen}_{ctl}.blf") if args.log else None,
                                      spin_s=args.spin_us * 1e-6, params_file=args.params,
                                      auto_delay=auto_delay, quiet=args.quiet,
                                      progress_label=f"  {scen:<5} {ctl:<14} run {i + 1} of {len(runs)}")
                finally:
                    target.stop()
                if session.stop_signal is not None:
                    raise KeyboardInterrupt
                if session.completed or session.fault is None or session.fault.kind not in TIMING_FAULTS:
                    break
            took = time.monotonic() - t0
            if session.completed:
                results.append(res)
                quality = res.quality or {}
                good = quality.get("ok", True)
                if not good:
                    poor.append(f"{scen}/{ctl}: {quality.get('summary', 'poor control quality')}")
                print(f"  {scen:<5} {ctl:<14} {'ok    ' if good else 'POOR  '} {took:5.1f} s   "
                      f"{timing_line(res.extra['timing'])}" + ("" if good else f"; POOR QUALITY: {quality.get('summary')}"),
                      flush=True)
            else:
                failures.append(f"{scen}/{ctl}: {session.fault.message if session.fault else 'not completed'}")
                print(f"  {scen:<5} {ctl:<14} FAILED {took:5.1f} s   {failures[-1]} (target log: {target.log_file})",
                      flush=True)
            if pending is None and i + 1 < len(runs):
                nxt = runs[i + 1]
                pending = _Target(target_args(i + 1), args.mode, args.period_s,
                                  out / f"target_{nxt[0]}_{nxt[1]}.log", extra)
    except KeyboardInterrupt:
        print("ehs-hil demo: interrupted", file=sys.stderr)
        return 130
    finally:
        if pending is not None:
            pending.stop()
    plots = True
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        plots = False
        print("ehs-hil demo: matplotlib missing, report without figures (pip install ehs-hil[plot])", file=sys.stderr)
    if results:
        if not args.quiet and sys.stderr.isatty():  # the figures take a few seconds
            print("  writing the report and its figures ...", file=sys.stderr, flush=True)
        report = build_report(results, out, plots=plots)
        print()
        print(render_text(report))
        print()
        written = [report["files"]["report_md"], report["files"]["report_json"]]
        if report["files"].get("paper_figures"):
            written.append(report["files"]["paper_figures"])
        print(f"wrote {', '.join(written)} and {len(results)} result files in {out} "
              f"({time.monotonic() - t_start:.0f} s)")
    for text in poor:
        # The demo compares laws, baselines included: a run of poor control quality is a
        # finding of the comparison, said here and in its JSON (`quality`), not a failure of
        # the demo; `ehs-hil run` and `simulate` exit 3 on such a run.
        print(f"ehs-hil demo: POOR QUALITY {text} (quality in its JSON)", file=sys.stderr)
    for text in failures:
        print(f"ehs-hil demo: {text}", file=sys.stderr)
    return 0 if not failures else 1


def register(subparsers) -> None:
    from .run import add_command_delay_argument, add_realtime_arguments

    p = subparsers.add_parser(
        "demo",
        help="the whole loop: virtual drive + controller as two processes on the bus, step and ramp "
             "x 3 controllers, report",
        description=(
            "Start the virtual drive (`ehs-hil target`) as a subprocess and run step and ramp with the "
            "compensated, uncompensated and PID controllers against it over CAN (default: "
            "udp_multicast on loopback, one multicast group per run; works without kernel CAN), "
            "then write the report (paper figures, table, one plot per run) into --out and print "
            "the table. Lock step takes about 20 s, real time about 45 s."
        ),
    )
    add_bus_arguments(p)
    from .args import add_session_arguments

    add_session_arguments(p, mode_default="lockstep",
                          mode_help="lockstep (default: deterministic, reproduces `ehs-hil simulate`) or realtime (1 kHz)",
                          period_help="control period (default: the parameter file's [loop] period_s, 0.001)",
                          params_help="parameter file for drive and controller", link="controller")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"output directory (default {DEFAULT_OUT})")
    p.add_argument("--log", action="store_true", help="also record every frame of each run (DIR/<run>.blf)")
    p.add_argument("--dbc", metavar="FILE", help="DBC file for both sides (default dbc/ehs_hil.dbc)")
    p.add_argument("--sensor-timeout-cycles", type=int, default=3, metavar="N",
                   help="controller supervision in real time (default 3 periods; raise it on a noisy machine)")
    p.add_argument("--command-timeout-s", type=float, default=None, metavar="S",
                   help="drive supervision (default 0.005 s in real time, 0.5 s in lock step)")
    add_realtime_arguments(p)
    add_command_delay_argument(p)
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bar during the runs (there is none when stderr is no terminal)")
    p.set_defaults(func=_cmd)
