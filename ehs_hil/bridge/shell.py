"""Process-shell pieces shared by the controller (`bridge.controller`) and the target
(`bridge.target`): signal handling, interpreter settings for a real-time loop, scheduling
priority, and the send path (send, count errors, record)."""

from __future__ import annotations

import gc
import logging
import os
import signal
import sys
import time
from typing import Any, Callable, Iterable

__all__ = ["Stop", "install_signals", "restore_signals", "prepare_process", "set_realtime_priority",
           "FrameSender", "SWITCH_INTERVAL_RECORDING_S"]

log = logging.getLogger(__name__)

# with a log writer thread, the GIL switch interval (default 5 ms) would stall the loop
SWITCH_INTERVAL_RECORDING_S = 2e-4


class Stop:
    """SIGINT / SIGTERM handler that only notes the signal (the loop acts on it)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.count = 0

    def __call__(self, signum, _frame) -> None:
        self.signum = signum
        self.count += 1

    @property
    def name(self) -> str | None:
        return signal.Signals(self.signum).name if self.signum else None


def install_signals(stop: Stop) -> dict:
    """SIGINT and SIGTERM to `stop`; returns the previous handlers (restore_signals)."""
    return {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}


def restore_signals(previous: dict) -> None:
    for s, handler in previous.items():
        signal.signal(s, handler)


def prepare_process(recording: bool = False) -> None:
    """Before a real-time loop: collect and freeze the heap (short collector pauses);
    with a recorder thread, a short GIL switch interval."""
    gc.collect()
    gc.freeze()
    if recording:
        sys.setswitchinterval(SWITCH_INTERVAL_RECORDING_S)


def set_realtime_priority(priority: int, cpu: int | None = None) -> str | None:
    """SCHED_FIFO at `priority` and/or pin to `cpu` (best effort); a warning text if refused."""
    problems = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {int(cpu)})
        except (AttributeError, OSError, ValueError) as exc:
            problems.append(f"cannot pin to CPU {cpu} ({exc})")
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        except (AttributeError, OSError, ValueError) as exc:
            problems.append(f"cannot set SCHED_FIFO priority {priority} ({exc}); running with normal priority")
    return "; ".join(problems) or None


class FrameSender:
    """Sends `(arbitration_id, data)` frames on `bus` as classic CAN, stamped with `clock`;
    a send error is counted (the first one logged) and the frame skipped; every frame sent
    goes to `recorder`. `on_sent(arbitration_id)` after each successful send."""

    def __init__(self, bus, recorder=None, clock: Callable[[], float] = time.time,
                 on_sent: Callable[[int], None] | None = None) -> None:
        import can

        self._can = can
        self.bus, self.recorder, self.clock, self.on_sent = bus, recorder, clock, on_sent
        self.errors = 0
        self.consecutive_errors = 0  # failed sends since the last good one (bus-off, interface down)
        self.last_error = ""
        self.sent = 0

    def __call__(self, frames: Iterable[tuple[int, bytes]]) -> None:
        can = self._can
        for arbitration_id, data in frames:
            msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False,
                              timestamp=self.clock(), is_rx=False)
            try:
                self.bus.send(msg)
            except can.CanError as exc:
                self.errors += 1
                self.consecutive_errors += 1
                self.last_error = str(exc)
                if self.errors == 1:
                    log.warning("send failed: %s", exc)
                continue
            self.consecutive_errors = 0
            if self.on_sent is not None:
                self.on_sent(arbitration_id)
            self.sent += 1
            if self.recorder is not None:
                self.recorder.record(msg)


def stats_dict(obj: Any) -> dict[str, Any]:
    """A typed stats record as a dict (the JSON edge)."""
    import dataclasses

    return dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else dict(obj)
