#!/usr/bin/env python3
"""What the canopen library's per-frame machinery costs, beside link canopen's fast path;
prints one JSON object.

    python3 tools/bench_canopen.py [--samples 2000] [--repeats 15]

Controller side, per SYNC sample (three TPDOs: valve, encoder, 3-channel pressure):
  - library: a `canopen.RemoteNode` per device with its TPDO maps (read from the EDS),
    fed through `Network.notify` (what its notifier thread does per frame), values read
    with `.raw` / `.phys` per variable;
  - ours: `CanopenLink.on_frame` for the three TPDOs (pairing by SYNC, precompiled struct,
    DriveSample + StatusEvent out).
Device side, per SYNC (one RPDO in, three TPDOs out): the library's `LocalNode` RPDO map
(`PdoMap.on_message`, which decodes into the map but not into the object dictionary) vs
`CanopenTargetNode.on_frame` for the RPDO and the SYNC (plant step excluded by timing
the plant step alone and subtracting it). Median microseconds over --repeats batches.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import struct
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import canopen  # noqa: E402

from ehs_hil.links import LinkConfig  # noqa: E402
from ehs_hil.links.canopen.axis import load_axis  # noqa: E402
from ehs_hil.links.canopen.link import CanopenLink  # noqa: E402
from sim_target.canopen.node import CanopenTargetNode  # noqa: E402


def _median_us(fn, n: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n)
        times.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(times)


def _started_pair(axis):
    """A link and a target through startup (pure, in process), ready for TPDOs."""
    link = CanopenLink(LinkConfig(period_s=axis.sync_period_s, mode="lockstep"), axis=axis)
    target = CanopenTargetNode(axis=axis, mode="lockstep")
    queue, t = [], 0.0

    def handle(events):
        for e in events:
            if hasattr(e, "frames"):
                queue.extend(e.frames)
    handle(link.start(t))
    for _ in range(2000):
        t += 1e-3
        for cid, data in target.on_tick(t):
            handle(link.on_frame(cid, data, t))
        handle(link.on_tick(t))
        while queue:
            cid, data = queue.pop(0)
            for rid, rdata in target.on_frame(cid, data, t):
                handle(link.on_frame(rid, rdata, t))
        if link.phase == "RUN":
            return link, target
    raise SystemExit("startup did not finish")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args(argv)
    axis = load_axis()
    link, target = _started_pair(axis)
    # one SYNC's TPDOs as the target sends them
    target.on_frame(0x200 + axis.valve.node_id, struct.pack("<Hi", 7, 0), 0.0)
    frames = [f for f in target.on_frame(0x80, b"\x01", 0.0) if 0x180 < f[0] < 0x200]

    def ours(n):
        for i in range(n):
            link.pairer.on_sync(1, 0.0)
            for cid, data in frames:
                link.on_frame(cid, data, 0.0)

    net = canopen.Network()
    nodes = []
    for node_id, eds in [(axis.valve.node_id, axis.valve.eds), (axis.encoder.node_id, axis.encoder.eds),
                         (axis.pressures[0].node_id, axis.pressures[0].eds)]:
        node = canopen.RemoteNode(node_id, str(eds))
        net.add_node(node)
        node.tpdo.read(from_od=True)
        nodes.append(node)

    def library(n):
        for i in range(n):
            for (cid, data), node in zip(frames, nodes):
                net.notify(cid, bytearray(data), 0.0)
                vals = [v.raw for v in node.tpdo[1].map]

    rpdo = struct.pack("<Hi", 7, 12345)
    local = canopen.LocalNode(axis.valve.node_id, str(axis.valve.eds))
    lnet = canopen.Network()
    lnet.add_node(local)
    local.rpdo.read(from_od=True)

    def library_device(n):
        for i in range(n):
            lnet.notify(0x200 + axis.valve.node_id, bytearray(rpdo), 0.0)
            vals = [v.raw for v in local.rpdo[1].map]

    def ours_device(n):
        for i in range(n):
            target.on_frame(0x200 + axis.valve.node_id, rpdo, 0.0)
            target.on_frame(0x80, b"\x01", 0.0)

    plant = target.plant

    def plant_only(n):
        for i in range(n):
            plant.step(0.0, target.period_s)
            plant.sample()

    lib_us = _median_us(library, args.samples, args.repeats)
    ours_us = _median_us(ours, args.samples, args.repeats)
    lib_dev_us = _median_us(library_device, args.samples, args.repeats)
    dev_us = _median_us(ours_device, args.samples, args.repeats)
    plant_us = _median_us(plant_only, args.samples, args.repeats)
    out = {
        "python": platform.python_version(), "canopen": canopen.__version__,
        "samples": args.samples, "repeats": args.repeats,
        "controller_per_sample_us": {"library_remote_node_notify": round(lib_us, 2),
                                     "link_canopen_fast_path": round(ours_us, 2),
                                     "ratio": round(lib_us / ours_us, 2)},
        "device_per_sync_us": {"library_local_node_rpdo_only": round(lib_dev_us, 2),
                               "target_rpdo_sync_and_3_tpdos_without_plant": round(dev_us - plant_us, 2),
                               "plant_step_and_sample": round(plant_us, 2)},
    }
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
