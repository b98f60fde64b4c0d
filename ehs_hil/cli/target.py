"""`ehs-hil target`: the virtual servo-valve drive as a process on the bus.

    ehs-hil target                                  # real time, udp_multicast on loopback
    ehs-hil target -i socketcan -c vcan0 --mode lockstep --log out/drive.blf

The drive is the target side of the drive link chosen by `--link` (default `ehs`:
sim_target.node.DriveNode; `--link list`), run by ehs_hil.bridge.target; this module only
declares the command line and wires sim_target in. docs/bridge.md describes modes, timing and safe states.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

from ..transport import add_bus_arguments
from .args import add_session_arguments, link_choice, loop_params
from .main import CliError
from .run import add_log_arguments, add_realtime_arguments


def _cmd(args: argparse.Namespace) -> int:
    import sim_target.links  # noqa: F401  composition point: the CLI wires sim_target in
    from sim_target.node import write_stats

    from ..bridge.target import run_target_node
    from ..links import LinkError, TargetConfig, make_target_link
    from ..physics.params import check_period_s, load_params
    from ..logs.recording import RecorderError
    from ..transport import TransportError, bus_kwargs_from_args

    params = loop_params(args, load_params(args.params))  # the period: --period-s, else the file's [loop]
    check_period_s(args.period_s)
    if args.command_timeout_s is not None and not (math.isfinite(args.command_timeout_s) and args.command_timeout_s > 0):
        raise CliError(f"--command-timeout-s must be > 0, got {args.command_timeout_s!r}")
    if not (math.isfinite(args.spin_us) and 0 <= args.spin_us * 1e-6 < args.period_s):
        raise CliError(f"--spin-us must be in [0, period), got {args.spin_us!r}")
    from pathlib import Path

    if args.stats_json and Path(args.stats_json).is_dir():
        raise CliError(f"--stats-json {args.stats_json} is a directory; give a file name")
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise CliError(f"--duration-s must be > 0, got {args.duration_s!r}")
    link_name, options = link_choice(args, target=True)
    try:
        if args.mode == "realtime" and args.host_check_s:
            _host_check(args)
        try:
            node = make_target_link(link_name, params, TargetConfig(
                args.period_s, args.mode, args.command_timeout_s, bool(args.keep_plant_state),
                args.max_late_commands or 25, options={"dbc": args.dbc, **options}))
        except LinkError as exc:
            raise CliError(str(exc)) from None
        for text in getattr(node, "startup_warnings", ()):  # what the link's configuration costs (dbcmap)
            print(f"ehs-hil target: warning: {text}", file=sys.stderr)
        return run_target_node(node, bus_kwargs_from_args(args), _target_run(args),
                               write_stats=write_stats if link_name == "ehs" else None)
    except (TransportError, RecorderError) as exc:
        raise CliError(str(exc)) from None


def _target_run(args: argparse.Namespace):
    """The bridge's typed TargetRun from the parsed arguments (the library takes no Namespace)."""
    from ..bridge.target import TargetRun

    return TargetRun(log_path=args.log, log_max_bytes=args.log_max_bytes or 0, params_file=args.params,
                     duration_s=args.duration_s, spin_s=args.spin_us * 1e-6, rt_priority=args.rt_priority,
                     cpu=args.cpu, stats_json=args.stats_json)


def _host_check(args: argparse.Namespace) -> None:
    """The start-up host check, scheduled as the drive will be; a bad parameter file, DBC
    or bus is reported first (one line), as without the check."""
    from sim_target.node import DEFAULT_COMMAND_TIMEOUT_CYCLES

    from ..physics.params import load_params
    from ..protocol import Codec
    from ..transport import bus_kwargs_from_args, open_bus
    from ..bridge.shell import set_realtime_priority
    from .check_host import startup_check

    load_params(args.params)
    Codec(args.dbc)
    open_bus(**bus_kwargs_from_args(args)).shutdown()
    set_realtime_priority(args.rt_priority, args.cpu)  # the bridge warns again if refused
    timeout = args.command_timeout_s or DEFAULT_COMMAND_TIMEOUT_CYCLES * args.period_s
    startup_check("target", args.period_s, {"command timeout": timeout}, args.spin_us * 1e-6,
                  args.host_check_s, args.ignore_host_check)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "target",
        help="run the virtual servo-valve drive (plant + CiA 408-style state machine) on the bus",
        description=(
            "Run the virtual drive until SIGINT/SIGTERM: the nonlinear cylinder plant behind a "
            "CiA 408-style state machine (INIT, DISABLED, HOLD, ACTIVE, FAULT). It applies valve "
            "commands only in ACTIVE, holds the valve at null otherwise, and faults "
            "(COMMAND_TIMEOUT) when valid commands stop. realtime: own fixed-cycle clock, "
            "zero-order hold, sensors every period. lockstep: exactly one period per valid "
            "command frame (deterministic). On exit: valve null, DISABLED status, exit 0."
        ),
    )
    add_bus_arguments(p)
    add_session_arguments(p, mode_help="timing mode (default realtime); the controller must use the same",
                          period_help="control period in seconds (default: the parameter file's [loop] period_s, "
                                      "0.001 = 1 kHz); the controller must use the same (a mismatch is refused at "
                                      "the handshake)",
                          params_help="plant parameter file (TOML), as for simulate", link="target")
    add_log_arguments(p)
    p.add_argument("--command-timeout-s", type=float, default=None, metavar="S",
                   help="FAULT COMMAND_TIMEOUT after this long without a valid command (default 0.005 in "
                        "realtime, 0.5 s of wall time in lockstep)")
    p.add_argument("--duration-s", type=float, default=None, metavar="S",
                   help="stop after S seconds of wall time (for tests)")
    p.add_argument("--dbc", metavar="FILE", help="DBC file (default dbc/ehs_hil.dbc); must hold the ehs-hil messages")
    p.add_argument("--max-late-commands", type=int, default=25, metavar="N",
                   help="FAULT COMMAND_LATE after N commands in a row applied a period late (default 25)")
    p.add_argument("--keep-plant-state", action="store_true",
                   help="keep the plant's state when a controller opens a new session (default: every session "
                        "starts from the initial state); the run's result and --stats-json say which")
    p.add_argument("--stats-json", metavar="FILE",
                   help="at exit, write what the drive did as JSON (state, fault, commands, E2E counts, tick timing)")
    # spinning only pays where the controller has a CPU of its own
    add_realtime_arguments(p, spin_default_us=200.0 if (os.cpu_count() or 1) >= 2 else 0.0)
    from .check_host import add_startup_check_arguments

    add_startup_check_arguments(p)
    p.set_defaults(func=_cmd)
