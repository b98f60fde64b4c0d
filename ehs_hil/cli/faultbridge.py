"""`ehs-hil faultbridge`: forward frames between the controller's bus and the drive's bus,
injecting faults on the way (ehs_hil.faults).

    ehs-hil target -c 239.255.9.2 &                       # the drive on bus B
    ehs-hil faultbridge -A 239.255.9.1 -B 239.255.9.2 --fault drop:rate=0.01 --seed 1 &
    ehs-hil run -c 239.255.9.1 --scenario step --controller compensated   # the controller on bus A

    ehs-hil faultbridge -A 239.255.9.1 -B 239.255.9.2 --fault light --stats-json out/bridge.json
    ehs-hil faultbridge -i socketcan -A vcan0 -B vcan1 --fault "bitflip:dir=to_drive,after_s=2,frames=3"
    ehs-hil faultbridge --list                              # the fault kinds and their keys

Frames the controller sends (DriveCommand, diagnostics) go from A to B (`to_drive`), the
drive's (sensors, DriveStatus) from B to A (`to_controller`); nothing else is forwarded.
Runs until SIGINT/SIGTERM or --duration-s, then prints one line of counts and writes
--stats-json (per fault: frames matched and affected; per direction: in, out, dropped,
blocked, and the delivered frames a receiver must reject, by kind). Exit 0; 2 for a
bad fault spec or a bus that cannot be opened.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from .main import CliError


def _cmd(args: argparse.Namespace) -> int:
    from .. import faults
    from ..protocol import Codec
    from ..transport import TransportError, open_bus

    if args.list:
        print("Fault kinds" + faults.__doc__.split("Fault kinds", 1)[1].split("Accounting", 1)[0].rstrip())
        return 0
    if not args.channel_a or not args.channel_b:
        raise CliError("give both buses: -A CHANNEL (the controller's) and -B CHANNEL (the drive's)")
    if args.channel_a == args.channel_b and (args.interface_b or args.interface) == args.interface:
        raise CliError("-A and -B are the same bus: the bridge needs two (e.g. two multicast groups)")
    if args.duration_s is not None and not args.duration_s > 0:
        raise CliError(f"--duration-s must be > 0, got {args.duration_s!r}")
    codec = Codec(args.dbc)
    try:
        specs = faults.parse_faults(args.fault or [], codec)
    except faults.FaultError as exc:
        raise CliError(str(exc)) from None
    injector = faults.FaultInjector(specs, seed=args.seed, codec=codec)
    filters_a, filters_b = faults.bridge_filters(codec)
    try:
        bus_a = open_bus(args.interface, args.channel_a, can_filters=filters_a)
    except TransportError as exc:
        raise CliError(f"controller side (-A): {exc}") from None
    try:
        bus_b = open_bus(args.interface_b or args.interface, args.channel_b, can_filters=filters_b)
    except TransportError as exc:
        bus_a.shutdown()
        raise CliError(f"drive side (-B): {exc}") from None
    stopped = {"signal": None}

    def on_signal(signum, _frame):
        stopped["signal"] = signal.Signals(signum).name

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    text = ", ".join(s.describe() for s in specs) or "none"
    print(f"ehs-hil faultbridge: controller side {bus_a.channel_info}, drive side {bus_b.channel_info}; "
          f"faults: {text} (seed {args.seed})", file=sys.stderr, flush=True)
    t0 = time.time()
    try:
        shell = faults.run_bridge(bus_a, bus_b, injector, stop=lambda: stopped["signal"] is not None,
                                  duration_s=args.duration_s)
    finally:
        bus_a.shutdown()
        bus_b.shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    summary = injector.summary()
    doc = {"stopped_by": stopped["signal"] or "duration", "elapsed_s": time.time() - t0,
           "controller_bus": bus_a.channel_info, "drive_bus": bus_b.channel_info, **summary, "bridge": shell}
    d = summary["directions"]
    line = "; ".join(
        f"{name}: {s['in']} in, {s['out']} out, {s['dropped']} dropped, {s['blocked']} blocked"
        + "".join(f", {s[k]} {k}" for k in ("delayed", "reordered", "injected", "undetectable") if s.get(k))
        + ", invalid delivered " + (", ".join(f"{k} {v}" for k, v in s["invalid"].items() if v) or "none")
        for name, s in d.items())
    hit = sum(s["dropped"] + s["blocked"] + s.get("delayed", 0) + s.get("reordered", 0) + s.get("injected", 0)
              + sum(s["invalid"].values()) for s in d.values())
    line = (f"{hit} frames affected by faults" if hit else "no frame affected") + "; " + line
    print(f"ehs-hil faultbridge: stopped ({doc['stopped_by']}); {line}", file=sys.stderr, flush=True)
    if args.stats_json:
        path = Path(args.stats_json)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(doc, indent=2, default=str) + "\n")
        os.replace(tmp, path)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "faultbridge",
        help="forward frames between the controller's and the drive's bus, injecting faults",
        description=(
            "A bridge between two buses: the controller on A, the drive on B. It forwards the "
            "controller's frames to B and the drive's to A through a seeded fault schedule: drop, "
            "silence, delay, duplicate, reorder, bitflip, freeze_counter, stale, wrong_dlc, "
            "unknown_id, flood. Faults are 'kind[:key=value,...]' (see --list), scheduled by time "
            "(after_s, for_s) or frame count (after_frames, frames), per direction (dir=to_drive|"
            "to_controller) and message (id=NAME+NAME or 0x100), with a probability (rate)."
        ),
    )
    p.add_argument("-A", "--channel-a", metavar="CHANNEL", help="the controller's bus (e.g. a multicast group)")
    p.add_argument("-B", "--channel-b", metavar="CHANNEL", help="the drive's bus")
    p.add_argument("-i", "--interface", default=None, help="python-can interface of both buses (default udp_multicast)")
    p.add_argument("--interface-b", default=None, help="another interface for the drive's bus")
    p.add_argument("--fault", action="append", metavar="SPEC",
                   help="a fault, e.g. drop:rate=0.01 or 'bitflip:dir=to_drive,after_s=2,frames=3' "
                        "(repeat for more; 'light' = the soak's light random faults)")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same faults)")
    p.add_argument("--duration-s", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--stats-json", metavar="FILE", help="write the counts as JSON at exit")
    p.add_argument("--dbc", metavar="FILE", help="DBC (default dbc/ehs_hil.dbc): message names and E2E data IDs")
    p.add_argument("--list", action="store_true", help="list the fault kinds and their keys")
    p.set_defaults(func=_cmd)
