"""Record every frame a node sends and receives, off the control loop.

    with FrameRecorder("run.blf") as rec:      # writer by extension: .log .asc .blf .csv .trc ...
        rec.record(msg)                        # never blocks: a queue feeds a writer thread

python-can picks the writer (`can.Logger(path)`). `record` only enqueues; a daemon thread
writes. `close()` (idempotent, also on `with` exit) drains the queue, flushes and closes
the file. When the queue is full (the disk cannot keep up) frames are dropped and counted
in `dropped`, never stalling the loop.
"""

from __future__ import annotations

import logging
import queue
import threading
from pathlib import Path

import can

__all__ = ["FrameRecorder", "RecorderError"]

log = logging.getLogger(__name__)

_STOP = object()


class RecorderError(Exception):
    """The log file cannot be written (unknown extension, unwritable path)."""


class FrameRecorder:
    def __init__(self, path: str | Path, max_queue: int = 200_000) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = can.Logger(str(self.path))
        except ValueError as exc:  # python-can: unknown suffix
            raise RecorderError(f"cannot log to {self.path}: {exc} (use .log, .asc, .blf, .csv or .trc)") from None
        except OSError as exc:
            raise RecorderError(f"cannot log to {self.path}: {exc.strerror or exc}") from None
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self.sent = 0
        self.received = 0
        self.written = 0
        self.dropped = 0
        self.write_errors = 0
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"FrameRecorder({self.path.name})", daemon=True)
        self._thread.start()

    def record(self, msg: can.Message) -> None:
        """Queue one frame (`msg.is_rx` tells sent from received). Never blocks."""
        if self._closed:
            return
        try:
            self._queue.put_nowait(msg)
        except queue.Full:
            self.dropped += 1
            return
        if msg.is_rx:
            self.received += 1
        else:
            self.sent += 1

    def _run(self) -> None:
        writer = self._writer
        while True:
            msg = self._queue.get()
            if msg is _STOP:
                return
            try:
                writer.on_message_received(msg)
                self.written += 1
            except Exception as exc:  # one bad frame must not end the log
                self.write_errors += 1
                if self.write_errors == 1:
                    log.error("log %s: cannot write a frame: %s", self.path, exc)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, flush and close the file. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.error("log %s: writer did not finish within %.0f s", self.path, timeout_s)
        try:
            self._writer.stop()
        except Exception as exc:
            log.error("log %s: cannot close: %s", self.path, exc)

    @property
    def counters(self) -> dict[str, int]:
        return {"sent": self.sent, "received": self.received, "written": self.written,
                "dropped": self.dropped, "write_errors": self.write_errors}

    def __enter__(self) -> "FrameRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
