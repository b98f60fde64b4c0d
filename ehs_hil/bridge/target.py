"""The target's bridge: a virtual drive (any `ehs_hil.links.TargetNode`) on a python-can bus.

    rc = run_target_node(node, bus_kwargs, TargetRun(log_path=..., duration_s=...))

Real time: a fixed-rate clock (absolute deadlines on `time.perf_counter`, sleep in `recv`
until `spin_s` before the deadline, then spin; no spin on a single CPU), `node.on_tick`
once a period, received frames always handled before a tick. Lock step: `node.on_tick`
after every frame and at least every `poll` seconds (the node re-sends while it waits).
On SIGINT/SIGTERM or `duration_s`: `node.stop()` (valve null, a last status) and exit 0;
a bus error: exit 1 after the same. The node itself is pure; this module owns the bus,
the recorder, the signals and the tick timing statistics.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from ..session import StreamStats
from .shell import FrameSender, Stop, install_signals, prepare_process, restore_signals, set_realtime_priority

__all__ = ["TargetRun", "TargetShellStats", "run_target_node", "realtime_loop", "lockstep_loop", "SPIN_S"]

# real-time shell: spin for the last 200 us before a deadline (not on one CPU, where the
# spinning drive would only delay the controller)
SPIN_S = 200e-6 if (os.cpu_count() or 1) >= 2 else 0.0


@dataclass
class TargetShellStats:
    """What the target's loop measured (tick lateness in us: running statistics and a 1-us
    histogram, so memory stays flat)."""

    send_errors: int = 0
    overruns: int = 0
    skipped_ticks: int = 0
    lateness_us: StreamStats = field(default_factory=StreamStats)

    def to_dict(self) -> dict[str, Any]:
        return {"send_errors": self.send_errors, "overruns": self.overruns, "skipped_ticks": self.skipped_ticks,
                "lateness_us": self.lateness_us}


@dataclass(frozen=True)
class TargetRun:
    """How the target process runs (everything but the node and the bus)."""

    log_path: str | None = None
    log_max_bytes: int = 0
    params_file: str | None = None
    duration_s: float | None = None
    spin_s: float = SPIN_S
    rt_priority: int = 0
    cpu: int | None = None
    stats_json: str | None = None
    prog: str = "ehs-hil target"


def run_target_node(node, bus_kwargs: dict, run: TargetRun | None = None,
                    write_stats: Callable[[str, Any, TargetShellStats, str | None], None] | None = None) -> int:
    """Open the bus (kernel filter: the node's receive ids), run the node until a signal or
    `duration_s`, power it down, close the log. Returns the exit status (0, 1 on a bus error).
    Raises TransportError / RecorderError before anything was sent."""
    import can

    from ..logs.recording import FrameRecorder
    from ..logs.sidecar import SidecarHeader, TargetSidecarStart
    from ..transport import id_filters, log_channel, open_bus

    run = run or TargetRun()
    prog = run.prog
    prepare_process()  # keep collector pauses short in the loop
    bus = open_bus(**bus_kwargs, can_filters=id_filters(node.receive_ids()))
    try:
        recorder = FrameRecorder(  # writes after a command arrives, while both loops wait (recording.py)
            run.log_path, max_bytes=run.log_max_bytes, wake_on="rx", channel=log_channel(bus_kwargs),
            sidecar=TargetSidecarStart(header=SidecarHeader.now("target"), node=node.describe(),
                                       params_file=run.params_file, bus=bus.channel_info,
                                       bus_config={k: v for k, v in bus_kwargs.items() if v is not None})
        ) if run.log_path else None
    except Exception:
        bus.shutdown()
        raise
    if recorder is not None:
        prepare_process(recording=True)
    warning = set_realtime_priority(run.rt_priority, run.cpu)
    if warning:
        print(f"{prog}: warning: {warning}", file=sys.stderr)
    stop = Stop()
    previous = install_signals(stop)
    print(f"{prog}: virtual drive on {bus.channel_info}, {node.start_text()}"
          + (f", log {run.log_path}" if run.log_path else ""), file=sys.stderr, flush=True)
    stats = TargetShellStats()
    sender = FrameSender(bus, recorder)

    def send(frames) -> None:
        sender(frames)
        stats.send_errors = sender.errors

    def handle(msg) -> None:
        if recorder is not None:
            recorder.record(msg)
        if msg.is_error_frame or msg.is_remote_frame:
            return
        send(node.on_frame(msg.arbitration_id, msg.data, time.time()))
        if node.notices:
            for text in node.notices:
                print(f"{prog}: {text}", file=sys.stderr, flush=True)
            node.notices.clear()

    end = time.perf_counter() + run.duration_s if run.duration_s else math.inf
    status = 0
    try:
        if node.lockstep:
            lockstep_loop(node, bus, send, handle, stop, end)
        else:
            realtime_loop(node, bus, send, handle, stop, end, stats, run.spin_s)
    except can.CanError as exc:
        print(f"{prog}: bus error: {exc}", file=sys.stderr)
        status = 1
    finally:
        try:
            send(node.stop())
        except Exception:  # the bus may be gone
            pass
        stopped_by = stop.name or ("duration" if time.perf_counter() >= end else "bus error")
        if recorder is not None:
            recorder.close(final={"exit": {"stopped_by": stopped_by, **node.exit_summary()},
                                  "shell": stats.to_dict()})
        bus.shutdown()
        restore_signals(previous)
        late = stats.lateness_us
        stop_name = stop.name or "duration"
        shell_text = ""
        if late.n:
            shell_text = (f"; tick lateness p50 {late.percentile(50):.0f} us, p99 "
                          f"{late.percentile(99):.0f} us, max {late.max:.0f} us, "
                          f"overruns {stats.overruns} ({stats.skipped_ticks} ticks skipped)")
        summary = f"{prog}: stopped ({stop_name}) " + node.summary_text(shell_text)
        if run.stats_json and write_stats is not None:
            write_stats(run.stats_json, node, stats, stop_name)
        if recorder is not None:
            summary += f"; log {recorder.written} frames"
        print(summary, file=sys.stderr, flush=True)
    return status


def realtime_loop(node, bus, send, handle, stop, end, stats: TargetShellStats, spin_s: float = SPIN_S) -> None:
    """Fixed-rate ticks on absolute deadlines (no drift). Received frames are always
    handled before a tick. A tick later than one period skips the ticks it missed (counted
    as overruns): the plant's time then stands still during the stall, as a real drive's
    would never stall, instead of a burst of ticks that would starve the command
    supervision of the controller's answers."""
    from ..transport import recv_pending

    period = node.period_s
    clock = time.perf_counter
    deadline = clock() + period
    late = stats.lateness_us
    while stop.signum is None:
        remaining = deadline - clock()
        if remaining > spin_s:
            msg = bus.recv(timeout=remaining - spin_s)
            if msg is not None:
                handle(msg)
            continue
        while clock() < deadline:  # short spin, still serving frames
            msg = bus.recv(timeout=0.0)
            if msg is not None:
                handle(msg)
        for msg in recv_pending(bus):  # every command that is waiting, before the tick
            handle(msg)
        now = clock()
        if now >= end:
            return
        lateness_us = (now - deadline) * 1e6
        late.add(lateness_us, lateness_us)
        send(node.on_tick(time.time()))
        deadline += period
        behind = clock() - deadline
        if behind > 0.0:
            skipped = int(behind // period) + 1
            stats.overruns += 1
            stats.skipped_ticks += skipped
            deadline += skipped * period


def lockstep_loop(node, bus, send, handle, stop, end, poll_s: float | None = None) -> None:
    clock = time.perf_counter
    poll = poll_s if poll_s is not None else min(0.01, getattr(node, "resend_interval_s", 0.05) / 5)
    while stop.signum is None and clock() < end:
        msg = bus.recv(timeout=poll)
        if msg is not None:
            handle(msg)
        send(node.on_tick(time.time()))
