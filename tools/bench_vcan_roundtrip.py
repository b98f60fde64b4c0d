#!/usr/bin/env python3
"""Measure python-can SocketCAN latency on vcan0 and print one JSON object.

    tools/with-vcan0 python3 tools/bench_vcan_roundtrip.py [--n 2000]

- rtt_us: two-process ping-pong through python-can's socketcan interface (this process
  sends, a child process echoes with a new id, this process receives), per round trip;
- oneway_us_per_frame: one process sends --oneway frames on one Bus, a second Bus in the
  same process receives them all, wall time divided by the count;
- raw_rtt_us: the same ping-pong with plain AF_CAN sockets (no python-can), for scale.
"""
import argparse
import json
import os
import platform
import socket
import statistics
import struct
import subprocess
import sys
import time

import can

PING, PONG, READY, STOP = 0x611, 0x612, 0x613, 0x614


def only(can_id):
    return {"can_id": can_id, "can_mask": 0x7FF, "extended": False}


def bus(channel, **kw):
    return can.Bus(interface="socketcan", channel=channel, **kw)


def echo(channel):
    with bus(channel, can_filters=[only(PING), only(STOP)]) as b:
        b.send(can.Message(arbitration_id=READY, is_extended_id=False))
        while True:
            msg = b.recv(timeout=60)
            if msg is None or msg.arbitration_id == STOP:
                return
            b.send(can.Message(arbitration_id=PONG, data=msg.data, is_extended_id=False))


def raw_echo(channel):
    fmt = "=IB3x8s"
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER,
                 struct.pack("=4I", PING, 0x7FF | 0x80000000, STOP, 0x7FF | 0x80000000))
    s.bind((channel,))
    s.send(struct.pack(fmt, READY, 0, b""))
    s.settimeout(60)
    while True:
        can_id, dlc, data = struct.unpack(fmt, s.recv(16))
        if can_id == STOP:
            return
        s.send(struct.pack(fmt, PONG, dlc, data))


def summary(seconds):
    us = sorted(x * 1e6 for x in seconds)
    n = len(us)
    return {
        "min": round(us[0], 1),
        "median": round(statistics.median(us), 1),
        "mean": round(statistics.fmean(us), 1),
        "p90": round(us[int(0.90 * (n - 1))], 1),
        "p99": round(us[int(0.99 * (n - 1))], 1),
        "max": round(us[-1], 1),
    }


def spawn(mode, channel):
    return subprocess.Popen([sys.executable, os.path.abspath(__file__), mode, "--channel", channel])


def python_can_rtt(channel, n, warmup):
    rtts = []
    with bus(channel, can_filters=[only(PONG), only(READY)]) as b:
        child = spawn("--echo", channel)
        try:
            ready = b.recv(timeout=60)
            if ready is None:
                raise SystemExit("echo process did not start")
            for i in range(warmup + n):
                data = struct.pack("<II", i, 0x5A5A5A5A)
                t0 = time.perf_counter()
                b.send(can.Message(arbitration_id=PING, data=data, is_extended_id=False))
                reply = b.recv(timeout=5)
                dt = time.perf_counter() - t0
                if reply is None or bytes(reply.data) != data:
                    raise SystemExit(f"bad or missing echo for ping {i}: {reply}")
                if i >= warmup:
                    rtts.append(dt)
            b.send(can.Message(arbitration_id=STOP, is_extended_id=False))
            child.wait(timeout=30)
        finally:
            if child.poll() is None:
                child.kill()
    return summary(rtts)


def raw_rtt(channel, n, warmup):
    fmt = "=IB3x8s"
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER,
                 struct.pack("=4I", PONG, 0x7FF | 0x80000000, READY, 0x7FF | 0x80000000))
    s.bind((channel,))
    s.settimeout(60)
    child = spawn("--raw-echo", channel)
    rtts = []
    try:
        s.recv(16)  # READY
        s.settimeout(5)
        for i in range(warmup + n):
            frame = struct.pack(fmt, PING, 8, struct.pack("<II", i, 0))
            t0 = time.perf_counter()
            s.send(frame)
            reply = s.recv(16)
            dt = time.perf_counter() - t0
            if reply[8:] != frame[8:]:
                raise SystemExit(f"bad raw echo for ping {i}")
            if i >= warmup:
                rtts.append(dt)
        s.send(struct.pack(fmt, STOP, 0, b""))
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
        s.close()
    return summary(rtts)


def oneway(channel, n):
    with bus(channel) as tx, bus(channel, can_filters=[only(0x620)]) as rx:
        msg = can.Message(arbitration_id=0x620, data=bytes(8), is_extended_id=False)
        got = 0
        t0 = time.perf_counter()
        # Bounded batches, so that the receive queue (and vcan's txqueue) never overflows.
        for start in range(0, n, 100):
            for _ in range(min(100, n - start)):
                tx.send(msg)
            while got < start + min(100, n - start):
                if rx.recv(timeout=5) is None:
                    raise SystemExit(f"one-way: only {got} of {n} frames arrived")
                got += 1
        return round((time.perf_counter() - t0) / n * 1e6, 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--n", type=int, default=2000, help="round trips to time (default 2000)")
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--oneway", type=int, default=10000, help="frames for the one-way run")
    ap.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--raw-echo", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo:
        return echo(a.channel)
    if a.raw_echo:
        return raw_echo(a.channel)
    result = {
        "channel": a.channel,
        "backend": os.environ.get("EHS_HIL_VCAN_BACKEND", "unknown"),
        "kernel": platform.release(),
        "cpus_online": os.cpu_count(),
        "python": platform.python_version(),
        "python_can": can.__version__,
        "n": a.n,
        "rtt_us": python_can_rtt(a.channel, a.n, a.warmup),
        "raw_rtt_us": raw_rtt(a.channel, a.n, a.warmup),
        "oneway_us_per_frame": oneway(a.channel, a.oneway),
    }
    json.dump(result, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
