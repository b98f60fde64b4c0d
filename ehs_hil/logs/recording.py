"""Record every frame a node sends and receives, off the control loop, and say what the log is.

    with FrameRecorder("run.blf", sidecar={"role": "controller", ...}) as rec:
        rec.record(msg)                        # never blocks: a buffer feeds a writer thread
    rec.close(final={"exit": {...}})           # drains, flushes, closes, completes run.blf.json

python-can picks the writer by extension (`can.Logger(path)`: .log .asc .blf .csv .trc,
.mf4 with asammdf). With `max_bytes` > 0 python-can's `SizedRotatingLogger` writes
instead (.log .asc .blf .csv): when the current file reaches `max_bytes` it is closed and
renamed as python-can names it, `<stem>_<YYYY-MM-DDTHHMMSS>_#<NNN><suffix>` (#000 first),
and a new `path` is opened, so `path` always holds the newest part. `files` lists the
parts oldest first (the sidecar too).

Off the loop: `record` appends to a buffer and returns; a daemon thread writes. The
writer needs the GIL and a CPU, so it is woken by the frame that ends the node's part of
a cycle (`wake_on`) and at least every WAKE_S: "tx" for the controller (it sends its
command, then waits for the next sample), "rx" for a real-time drive (its sensor frames
start the controller's work; the command's arrival starts the slack of both). Then the
writer runs while both loops wait, not while one computes. Measured: waking on every
frame costs the 1 kHz controller about 80 us of median latency (docs/logs.md, "Logging
cost"). Text formats are flushed every `flush_interval_s` (a SIGKILLed process
loses at most that much). `close()` (idempotent, also on `with` exit) drains the buffer,
flushes and closes the file. When `max_queue` frames are waiting (the disk cannot keep
up) frames are dropped and counted in `dropped`, never stalling the loop.

Sidecar: with `sidecar` (a typed record of `ehs_hil.logs.sidecar` with `to_doc()`, or a dict), `<path>.json` (`run.blf.json`, where
`ehs_hil.logs.sidecar.read_sidecar` looks) is written when recording starts, with the
caller's keys plus a `log` section (`complete: false`), and rewritten by `close(final)`
with `final`'s keys, the frame counters, the files and `complete: true`. Both writes are
atomic (temporary file + rename), so the sidecar is always valid JSON; one still saying
`complete: false` belongs to a process that never closed its log (SIGKILL, power loss).
docs/logs.md lists the keys.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

import can
from can.io.generic import TextIOMessageWriter

from .sidecar import SIDECAR_SCHEMA, sidecar_doc, sidecar_path

__all__ = ["FrameRecorder", "RecorderError", "SIDECAR_SCHEMA", "ROTATING_SUFFIXES", "write_json_atomic"]

log = logging.getLogger(__name__)

# What python-can's SizedRotatingLogger can rotate (its _supported_formats, minus .txt)
ROTATING_SUFFIXES = (".asc", ".blf", ".csv", ".log")
WAKE_S = 0.05  # the writer also wakes this often (a node that only receives)
FORMATS_HINT = ".log, .asc, .blf, .csv or .trc (.mf4 with asammdf)"


class RecorderError(Exception):
    """The log file cannot be written (unknown extension, unwritable path, missing extra)."""


def _json_default(value: Any):
    try:
        import numpy as np

        if isinstance(value, np.generic):
            return value.item()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(value, (set, frozenset, tuple)):
        return list(value)
    if isinstance(value, Path):
        return str(value)
    return repr(value)


def _strict(value: Any) -> Any:
    """NaN/inf to None, recursively (strict JSON)."""
    if isinstance(value, float):
        return value if value == value and value not in (float("inf"), float("-inf")) else None
    if isinstance(value, dict):
        return {str(k): _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    return value


def write_json_atomic(path: str | Path, doc: dict) -> None:
    """Write `doc` as JSON to `path` through a temporary file and a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with tmp.open("w") as fh:
        json.dump(_strict(doc), fh, indent=1, default=_json_default, allow_nan=False)
        fh.write("\n")
    os.replace(tmp, path)


def _suffix(path: Path) -> str:
    suffixes = [s.lower() for s in path.suffixes]
    return "".join(suffixes[-2:]) if suffixes and suffixes[-1] == ".gz" else (suffixes[-1] if suffixes else "")


class FrameRecorder:
    def __init__(self, path: str | Path, max_queue: int = 200_000, *, max_bytes: int = 0,
                 sidecar: Any = None, flush_interval_s: float = 0.5,
                 wake_on: str = "tx", channel: str | None = None) -> None:
        # python-can's writers name a frame without a channel "vcan0" (candump) or 1: give
        # ours the bus's real channel (transport.log_channel), as received frames carry it
        self.channel = channel
        if wake_on not in ("tx", "rx"):
            raise ValueError(f"wake_on must be 'tx' or 'rx', not {wake_on!r}")
        self._wake_on_rx = wake_on == "rx"
        self.path = Path(path)
        self.max_bytes = int(max_bytes or 0)
        self.flush_interval_s = float(flush_interval_s)
        suffix = _suffix(self.path)
        if self.max_bytes < 0:
            raise RecorderError(f"--log-max-bytes must be >= 0, got {max_bytes}")
        if self.max_bytes and suffix not in ROTATING_SUFFIXES:
            raise RecorderError(f"cannot rotate {self.path.name}: python-can rotates {', '.join(ROTATING_SUFFIXES)} "
                                f"logs only (drop --log-max-bytes or use one of those)")
        self._rotated: list[str] = []
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if self.max_bytes:
                self._writer = can.SizedRotatingLogger(str(self.path), max_bytes=self.max_bytes)
                self._writer.namer = self._name_part
            else:
                self._writer = can.Logger(str(self.path))
        except NotImplementedError as exc:  # .mf4 without asammdf
            raise RecorderError(f"cannot log to {self.path}: {exc} (pip install 'ehs-hil[mf4]')") from None
        except ValueError as exc:  # python-can: unknown suffix
            raise RecorderError(f"cannot log to {self.path}: {exc} (use {FORMATS_HINT})") from None
        except OSError as exc:
            raise RecorderError(f"cannot log to {self.path}: {exc.strerror or exc}") from None
        self.format = suffix
        self.sent = 0
        self.received = 0
        self.written = 0
        self.dropped = 0
        self.write_errors = 0
        self.complete = False
        self._closed = False
        self._sidecar: dict[str, Any] | None = None
        if sidecar is not None:
            self._sidecar = sidecar_doc(sidecar)  # the JSON edge
            self._sidecar["log"] = self._log_section(started=True)
            try:
                write_json_atomic(self.sidecar_path, self._sidecar)
            except OSError as exc:
                self._writer.stop()
                raise RecorderError(f"cannot write {self.sidecar_path}: {exc.strerror or exc}") from None
        self._buf: collections.deque = collections.deque()
        self._max_queue = int(max_queue)
        self._wake = threading.Event()
        self._stopping = False
        self._owner_tid = threading.get_native_id()
        self._thread = threading.Thread(target=self._run, name=f"FrameRecorder({self.path.name})", daemon=True)
        self._thread.start()

    # -- the loop's side ---------------------------------------------------------------

    def record(self, msg: can.Message) -> None:
        """Queue one frame (`msg.is_rx` tells sent from received). Never blocks."""
        if self._closed:
            return
        if len(self._buf) >= self._max_queue:
            self.dropped += 1
            return
        if msg.channel is None and self.channel is not None:
            msg.channel = self.channel
        self._buf.append(msg)
        if msg.is_rx:
            self.received += 1
        else:
            self.sent += 1
        if msg.is_rx is self._wake_on_rx:
            # the frame that ends this node's part of a cycle: write now, in the slack
            # (module docstring), not while this node or its peer computes
            self._wake.set()

    @property
    def frames(self) -> int:
        """Frames queued so far: the index in the log of the next frame recorded."""
        return self.sent + self.received

    # -- the writer thread -------------------------------------------------------------

    def _name_part(self, default_name: str) -> str:
        self._rotated.append(os.path.basename(default_name))
        return default_name

    def _flush(self) -> None:
        w = self._writer
        w = getattr(w, "writer", w)  # the rotating logger's current file
        if isinstance(w, TextIOMessageWriter):
            try:
                w.file.flush()
            except Exception:  # flushing is best effort; close() reports real errors
                pass

    @staticmethod
    def _demote_thread() -> None:
        """The writer is never real-time: a thread inherits SCHED_FIFO from a loop that set
        it before the thread started (`--rt-priority`), and would then not yield the CPU
        to its loop. Normal policy (Linux; best effort). A CPU pin (`--cpu`) is kept on
        purpose: on the loop's CPU the writer runs exactly when the loop blocks, and a
        real-time loop on another CPU cannot preempt it while it holds the GIL."""
        try:
            if os.sched_getscheduler(0) != os.SCHED_OTHER:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (AttributeError, OSError, ValueError):
            pass

    def _follow_owner_cpus(self) -> None:
        """Keep the writer on the CPUs of the thread that created the recorder, also when
        that thread pins itself later (`ehs-hil target` opens its log first)."""
        try:
            cpus = os.sched_getaffinity(self._owner_tid)
            if cpus != os.sched_getaffinity(0):
                os.sched_setaffinity(0, cpus)
        except (AttributeError, OSError, ValueError):
            pass

    def _run(self) -> None:
        self._demote_thread()
        self._follow_owner_cpus()
        next_check = time.monotonic() + 1.0
        writer = self._writer
        buf = self._buf
        popleft = buf.popleft
        wake = self._wake
        interval = self.flush_interval_s
        last_flush = time.monotonic()
        dirty = False
        while True:
            wake.wait(WAKE_S)
            wake.clear()
            while buf:
                msg = popleft()
                try:
                    writer.on_message_received(msg)
                    self.written += 1
                    dirty = True
                except Exception as exc:  # one bad frame must not end the log
                    self.write_errors += 1
                    if self.write_errors == 1:
                        log.error("log %s: cannot write a frame: %s", self.path, exc)
            if self._stopping:
                return
            now = time.monotonic()
            if now >= next_check:
                self._follow_owner_cpus()
                next_check = now + 1.0
            if dirty and now - last_flush >= interval:
                self._flush()
                last_flush = time.monotonic()
                dirty = False

    # -- closing -----------------------------------------------------------------------

    def close(self, timeout_s: float = 10.0, final: Any = None) -> None:
        """Write what is queued, flush and close the file, complete the sidecar with
        `final`'s keys (a typed record with `to_doc()`, or a dict). Safe to call twice (the second call does nothing)."""
        if self._closed:
            return
        self._closed = True
        self._stopping = True
        self._wake.set()
        self._thread.join(timeout_s)
        drained = not self._thread.is_alive()
        if not drained:
            log.error("log %s: writer did not finish within %.0f s", self.path, timeout_s)
        closed = True
        try:
            self._writer.stop()
        except Exception as exc:
            closed = False
            log.error("log %s: cannot close: %s", self.path, exc)
        self.complete = drained and closed
        if self._sidecar is not None:
            doc = self._sidecar
            if final:
                doc.update(sidecar_doc(final))
            doc["log"] = self._log_section(started=False)
            try:
                write_json_atomic(self.sidecar_path, doc)
            except OSError as exc:
                log.error("cannot write %s: %s", self.sidecar_path, exc)

    # -- what the log is ---------------------------------------------------------------

    @property
    def sidecar_path(self) -> Path:
        return sidecar_path(self.path)

    @property
    def files(self) -> list[str]:
        """The log's files, oldest first (names in the log's folder); one without rotation."""
        return [*self._rotated, self.path.name]

    @property
    def counters(self) -> dict[str, int]:
        return {"sent": self.sent, "received": self.received, "written": self.written,
                "dropped": self.dropped, "write_errors": self.write_errors}

    def _log_section(self, started: bool) -> dict[str, Any]:
        from ..provenance import utc_now_iso

        section: dict[str, Any] = {"file": self.path.name, "format": self.format, "writer": "python-can " +
                                   ("SizedRotatingLogger" if self.max_bytes else "Logger"),
                                   "max_bytes": self.max_bytes or None, "files": self.files}
        if started:
            section.update(complete=False, started_utc=utc_now_iso(), started_unix=time.time(), frames=None)
        else:
            section.update(self._sidecar.get("log", {}) if self._sidecar else {})
            section.update(files=self.files, complete=self.complete, closed_utc=utc_now_iso(),
                           closed_unix=time.time(), frames=self.counters)
        return section

    def __enter__(self) -> "FrameRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
