#!/usr/bin/env python3
"""Worst-case CAN bus load of the ehs-hil DBC; prints one JSON object.

    python3 tools/bus_load.py [--dbc dbc/ehs_hil.dbc] [--bitrate 1000000] [--limit-pct 50]

Cycle times come from GenMsgCycleTime, the bitrate from the DBC's Baudrate attribute
unless --bitrate is given. Frame length with worst-case bit stuffing (classic CAN):

    standard ID:  47 + 8n + floor((34 + 8n - 1) / 4)  bits   (n = 8: 135)
    extended ID:  67 + 8n + floor((54 + 8n - 1) / 4)  bits   (n = 8: 160)

including the 3-bit intermission. Messages sent "CyclicAndSpontaneous" add at most one
spontaneous frame per GenMsgDelayTime on top of their cycle; "Spontaneous" ones (the
session handshake) have no cycle and send at most one frame per GenMsgDelayTime. Exit status 1 when the
worst case exceeds --limit-pct.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cantools

from ehs_hil.busload import frame_bits  # one implementation of the frame arithmetic

DEFAULT_DBC = Path(__file__).resolve().parents[1] / "dbc" / "ehs_hil.dbc"


def _attribute(message, name: str, default=None):
    attribute = message.dbc.attributes.get(name) if message.dbc else None
    return default if attribute is None else attribute.value


def bus_load(dbc_path: Path, bitrate: float | None = None) -> dict:
    db = cantools.database.load_file(str(dbc_path))
    if bitrate is None:
        attribute = db.dbc.attributes.get("Baudrate") if db.dbc else None
        bitrate = float(attribute.value) if attribute is not None else 1e6
    send_types = db.dbc.attribute_definitions["GenMsgSendType"].choices if (
        db.dbc and "GenMsgSendType" in db.dbc.attribute_definitions) else []
    rows, cyclic_bps, event_bps = [], 0.0, 0.0
    for message in sorted(db.messages, key=lambda m: m.frame_id):
        send_type = _attribute(message, "GenMsgSendType", 0)
        send_type = send_types[send_type] if isinstance(send_type, int) and send_types else send_type
        if not message.cycle_time and send_type != "Spontaneous":
            raise SystemExit(f"{message.name}: no GenMsgCycleTime")
        bits = frame_bits(message.length, message.is_extended_frame)
        rate = 1000.0 / message.cycle_time if message.cycle_time else 0.0
        event_rate = 0.0
        if send_type in ("CyclicAndSpontaneous", "Spontaneous"):
            delay_ms = _attribute(message, "GenMsgDelayTime", 0)
            if not delay_ms:
                raise SystemExit(f"{message.name}: spontaneous without GenMsgDelayTime")
            event_rate = 1000.0 / delay_ms
        cyclic_bps += bits * rate
        event_bps += bits * event_rate
        rows.append({
            "name": message.name,
            "id": f"{message.frame_id:#05x}",
            "dlc": message.length,
            "cycle_ms": message.cycle_time,
            "send_type": send_type or "Cyclic",
            "bits_worst_case": bits,
            "bits_no_stuffing": frame_bits(message.length, message.is_extended_frame, False),
            "frames_per_s": rate,
            "spontaneous_frames_per_s_max": event_rate,
            "load_pct": round(100.0 * bits * rate / bitrate, 3),
        })
    return {
        "dbc": str(dbc_path),
        "bitrate_bps": bitrate,
        "messages": rows,
        "cyclic_load_pct": round(100.0 * cyclic_bps / bitrate, 3),
        "spontaneous_load_pct_max": round(100.0 * event_bps / bitrate, 3),
        "worst_case_load_pct": round(100.0 * (cyclic_bps + event_bps) / bitrate, 3),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dbc", type=Path, default=DEFAULT_DBC)
    parser.add_argument("--bitrate", type=float, default=None)
    parser.add_argument("--limit-pct", type=float, default=50.0)
    args = parser.parse_args(argv)
    result = bus_load(args.dbc, args.bitrate)
    result["limit_pct"] = args.limit_pct
    result["within_limit"] = result["worst_case_load_pct"] <= args.limit_pct
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0 if result["within_limit"] else 1


if __name__ == "__main__":
    sys.exit(main())
