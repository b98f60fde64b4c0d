#!/usr/bin/env python3
"""Time the ehs-hil codec per frame; prints one JSON object.

    python3 tools/bench_codec.py [--frames 2000] [--repeats 25]

For every message: median microseconds per encode (with E2EProtector: counter + CRC)
and per decode (with E2EChecker over an in-sequence stream, so every frame is fully
unpacked), next to plain cantools `message.encode(dict)` / `message.decode(bytes)`
without E2E. Median over --repeats batches of --frames calls.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ehs_hil.protocol import (  # noqa: E402
    Codec,
    ControllerDiagAdaptation,
    ControllerDiagObserver,
    ControllerDiagTiming,
    ControllerDiagTracking,
    DriveCommand,
    DriveState,
    DriveStatus,
    PositionFeedback,
    PressureFeedback,
)

SAMPLES = (
    DriveCommand(7, -3.21987654),
    PositionFeedback(0.012345678, 54321),
    PressureFeedback(10.5e6, 7.77e6, 21e6),
    DriveStatus(0x25, 0, DriveState.ACTIVE, 1.234567, 3),
    ControllerDiagTracking(-2.5e-6, -312.4, 4000),
    ControllerDiagObserver(1.3e-3, -3.9e-3, 17),
    ControllerDiagAdaptation(1.2e5, 759.3, 783.8),
    ControllerDiagTiming(1003, 210, 2),
)


def _median_us(batch, frames: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter_ns()
        batch()
        times.append((time.perf_counter_ns() - start) / frames / 1000.0)
    return round(statistics.median(times), 3)


def bench(frames: int, repeats: int) -> dict:
    codec = Codec()
    results = {}
    for record in SAMPLES:
        name = codec.message_name(record)
        message = codec.database.get_message_by_name(name)
        arbitration_id = codec.frame_id(name)
        protector = codec.protector(name)
        stream = [codec.encode(record, protector)[1] for _ in range(frames)]

        def encode(record=record, protector=protector):
            for _ in range(frames):
                codec.encode(record, protector)

        def decode(name=name, arbitration_id=arbitration_id, stream=stream):
            checker = codec.checker(name)
            for data in stream:
                codec.decode(arbitration_id, data, checker)

        signals = message.decode(stream[0], decode_choices=False)

        def ct_encode(message=message, signals=signals):
            for _ in range(frames):
                message.encode(signals)

        def ct_decode(message=message, data=stream[0]):
            for _ in range(frames):
                message.decode(data)

        assert codec.decode(arbitration_id, stream[0]).accepted
        results[name] = {
            "encode_e2e_us": _median_us(encode, frames, repeats),
            "decode_e2e_us": _median_us(decode, frames, repeats),
            "cantools_encode_us": _median_us(ct_encode, frames, repeats),
            "cantools_decode_us": _median_us(ct_decode, frames, repeats),
        }
    cyclic_1ms = ("DriveCommand", "PositionFeedback", "PressureFeedback")
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "frames_per_batch": frames,
        "batches": repeats,
        "messages": results,
        # controller per 1 ms cycle: encode the command, decode both feedback frames
        "controller_per_cycle_us": round(
            results["DriveCommand"]["encode_e2e_us"]
            + sum(results[n]["decode_e2e_us"] for n in cyclic_1ms[1:]), 3),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=25)
    args = parser.parse_args(argv)
    json.dump(bench(args.frames, args.repeats), sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
