#!/usr/bin/env python3
"""Time log decoding on a long log; prints one JSON object.

    python3 tools/bench_decode.py [--duration-s 60] [--repeats 3] [--formats log,asc,blf]

Makes a log of a 1 kHz run with every message, as the bus carries it: per 1 ms cycle
DriveStatus (every 10th cycle), PositionFeedback, PressureFeedback, DriveCommand, and
the four ControllerDiag* frames every 10th cycle (3500 frames/s, 210 000 frames a
minute). Frames are encoded with the Codec (real E2E counters and CRCs, moving signal
values) and written with `can.Logger` in each format. Then, per format, the median over
--repeats of:

  read_s     iterating `can.LogReader` alone (python-can's parser, the floor)
  decode_s   `ehs_hil.logs.decode.decode_log` (read + decode every signal + E2E check)
  trace_s    `trace_from_log` on the decoded log (the run rebuilt for report/plot)

with frames per second and the multiple of real time (log duration / decode_s).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from ehs_hil.logs.decode import decode_log
from ehs_hil.logs.trace import trace_from_log  # noqa: E402
from ehs_hil.protocol import (  # noqa: E402
    Codec,
    ControllerDiagAdaptation,
    ControllerDiagObserver,
    ControllerDiagTiming,
    ControllerDiagTracking,
    DriveCommand,
    DriveState,
    DriveStatus,
    E2ESession,
    PositionFeedback,
    PressureFeedback,
    status_word,
)


def run_frames(duration_s: float, period_s: float = 1e-3, t0: float = 1700000000.0):
    """The frames of a 1 kHz run (controller-side view: drive frames rx, own frames tx)."""
    codec = Codec()
    drive = E2ESession.drive(codec)
    ctl = E2ESession.controller(codec)
    n = int(round(duration_s / period_s))
    msgs = []

    def add(t, frame, rx):
        aid, data = frame
        msgs.append(can.Message(timestamp=t, arbitration_id=aid, data=data, is_extended_id=False,
                                is_rx=rx, channel="vcan0"))

    for k in range(n):
        t = t0 + k * period_s
        x = 1e-3 * math.sin(2 * math.pi * 0.5 * k * period_s)
        if k % 10 == 0:
            add(t + 5e-6, drive.encode(DriveStatus(status_word(DriveState.ACTIVE), 0, DriveState.ACTIVE,
                                                   0.1 * math.cos(k * 1e-3), 0)), True)
        add(t + 20e-6, drive.encode(PositionFeedback(x, k % 65536)), True)
        add(t + 40e-6, drive.encode(PressureFeedback(10e6 + 1e5 * x, 8e6 - 1e5 * x, 21e6)), True)
        add(t + 150e-6, ctl.encode(DriveCommand(7, 0.5 * math.cos(k * 1e-3))), False)
        if k % 10 == 0:
            i12 = k % 4096
            add(t + 160e-6, ctl.encode(ControllerDiagTracking(1e-6 * math.sin(k), 120.0, i12)), False)
            add(t + 170e-6, ctl.encode(ControllerDiagObserver(1e-3, -1e-3, i12)), False)
            add(t + 180e-6, ctl.encode(ControllerDiagAdaptation(1.2e5, 759.3, 783.8)), False)
            add(t + 190e-6, ctl.encode(ControllerDiagTiming(1000, 110, 0)), False)
    return msgs


def _median(f, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--formats", default="log,asc,blf")
    ap.add_argument("--keep", metavar="DIR", help="write the logs here and keep them")
    args = ap.parse_args()
    frames = run_frames(args.duration_s)
    out = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python-can": can.__version__,
        "duration_s": args.duration_s,
        "frames": len(frames),
        "frames_per_s_of_log": len(frames) / args.duration_s,
        "repeats": args.repeats,
        "formats": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.keep) if args.keep else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        for fmt in args.formats.split(","):
            path = base / f"bench.{fmt}"
            t = time.perf_counter()
            with can.Logger(str(path)) as writer:
                for m in frames:
                    writer.on_message_received(m)
            write_s = time.perf_counter() - t

            def read():
                with can.LogReader(str(path)) as reader:
                    for _ in reader:
                        pass

            decoded = decode_log(path)
            assert decoded.frames_read == len(frames) and not decoded.violations(), decoded.summary()
            read_s = _median(read, args.repeats)
            decode_s = _median(lambda: decode_log(path), args.repeats)
            trace_s = _median(lambda: trace_from_log(decoded, t0_sample_index=0), args.repeats)
            out["formats"][fmt] = {
                "file_bytes": path.stat().st_size,
                "write_s": round(write_s, 3),
                "read_s": round(read_s, 3),
                "decode_s": round(decode_s, 3),
                "trace_s": round(trace_s, 3),
                "read_frames_per_s": round(len(frames) / read_s),
                "decode_frames_per_s": round(len(frames) / decode_s),
                "decode_x_real_time": round(args.duration_s / decode_s, 1),
                "decode_plus_trace_x_real_time": round(args.duration_s / (decode_s + trace_s), 1),
            }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
