"""Read CAN logs in any format python-can reads and turn them back into signals and runs.

    log = decode_log("run.blf")                      # DBC: dbc/ehs_hil.dbc (or dbc=...)
    log.messages["PositionFeedback"].columns["Position"]   # array('d'), one value per frame
    log.summary()                                    # frames per message, E2E violations, ...
    table = frame_rows(log)                          # one row per frame (CSV / Parquet)
    table = resampled_rows(log, 1e-3)                # one row per time step, zero-order hold
    trace = trace_from_log(log, scenario=step())     # the run's trace, TRACE_FIELDS names
    result = result_from_log("run.blf")              # a results.Result for `report` / plots

Reading: `can.LogReader` chooses the reader by extension (.log candump, .asc, .blf, .csv,
.trc, .db, .mf4 with asammdf; `.gz` compressed text logs too), so logs from candump,
`python -m can.logger`, CANalyzer/CANoe and friends all read the same way.

Decoding: every signal of every DBC message, as physical values (raw * scale + offset,
exactly the arithmetic of cantools and of `ehs_hil.protocol.Codec`). Every frame of an
ehs-hil message also goes through one `E2EChecker` per message, in log order, via
`Codec.decode`: the E2E columns say exactly what a receiver would have judged. Frames
with unknown IDs are counted, never fatal. A log that cannot be read to its end (a cut
.blf, a garbage line in a .log) gives what was readable plus `DecodedLog.problem` saying
where and why it stopped; only a log with no readable frame at all raises `LogError`.

The core (reading, decoding, rows, resampling, trace) uses no numpy: columns are
`array.array('d')` (NaN where a frame has no value, e.g. a short DLC) or lists of
strings; `np.frombuffer(col)` is a zero-copy numpy view. `result_from_log` builds numpy arrays,
as `ehs_hil.report.results.Result` and the metrics expect. docs/logs.md describes the columns.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import gzip
import heapq
import json
import logging
import math
import os
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

__all__ = [
    "LOG_SUFFIXES",
    "LogError",
    "MessageLog",
    "DecodedLog",
    "is_log_file",
    "decode_log",
    "decode_frames",
    "Table",
    "frame_rows",
    "message_rows",
    "resampled_rows",
    "trace_from_log",
    "sidecar_path",
    "read_sidecar",
    "result_from_log",
]

log = logging.getLogger(__name__)

# What can.LogReader reads (by extension); .mf4 needs asammdf. Text formats may be .gz.
# .db is python-can's SQLite log (table "messages").
LOG_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc", ".mf4", ".db")
_TEXT_SUFFIXES = (".log", ".asc", ".csv", ".trc")
_FORMAT_NAMES = {
    ".log": "candump .log",
    ".asc": "Vector ASC",
    ".blf": "Vector BLF",
    ".csv": "python-can CSV",
    ".trc": "PEAK TRC",
    ".mf4": "ASAM MDF4",
    ".db": "python-can SQLite",
}
NAN = math.nan

META_COLUMNS = ("frame", "timestamp", "direction", "channel")
E2E_COLUMNS = ("crc_ok", "counter_status", "e2e_status", "accepted")
E2E_SIGNALS = ("CRC", "AliveCounter")  # DBC signals every ehs-hil message carries


class LogError(Exception):
    """A log cannot be read at all (missing, unknown format, no readable frame) or a run
    cannot be rebuilt from it. One line, naming the file."""


def is_log_file(path: str | Path) -> bool:
    """True for a file name python-can can read as a CAN log (`run.blf`, `x.log.gz`)."""
    suffixes = [s.lower() for s in Path(path).suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    return bool(suffixes) and suffixes[-1] in LOG_SUFFIXES


def _log_suffix(path: Path) -> tuple[str, bool]:
    """('.blf', compressed?)"""
    suffixes = [s.lower() for s in path.suffixes]
    gz = bool(suffixes) and suffixes[-1] == ".gz"
    if gz:
        suffixes = suffixes[:-1]
    return (suffixes[-1] if suffixes else ""), gz


# --- decoded data ---------------------------------------------------------------------


@dataclass
class MessageLog:
    """Every frame of one DBC message, column-wise, in log order.

    columns: `frame` (index of the frame in the log, all frames counted), `timestamp` (s,
    as the log has it), `direction` ('rx', 'tx' or '' when the format does not record
    it), `channel` (str), one column per DBC signal (physical value; NaN when the frame
    is too short to hold it), and for ehs-hil messages the E2E columns: `crc_ok` (1/0,
    NaN for a wrong DLC), `counter_status` (INITIAL, OK, OK_SOME_LOST, REPEATED,
    WRONG_SEQUENCE; '' when not judged because CRC or DLC failed), `e2e_status` (the
    receiver's verdict, an E2EStatus name) and `accepted` (1 if a receiver would use the
    frame: E2E accepted and every value in its value table).
    """

    name: str
    frame_id: int
    signals: tuple[str, ...]
    units: dict[str, str]
    integer_signals: frozenset[str]
    e2e: bool
    columns: dict[str, Any]

    def __len__(self) -> int:
        return len(self.columns["timestamp"])

    def accepted_rows(self) -> Iterator[int]:
        acc = self.columns["accepted"]
        return (i for i in range(len(acc)) if acc[i] == 1.0)


@dataclass
class DecodedLog:
    path: Path | None
    format: str  # ".blf", or "" for frames not read from a file
    dbc_path: Path
    messages: dict[str, MessageLog]  # the selected messages, DBC order
    frame_counts: dict[str, int]  # every DBC message seen, selected or not
    frames_read: int = 0  # every frame the reader gave (data, remote, error)
    unknown_ids: dict[str, int] = field(default_factory=dict)  # "0x7FF" / "0x18FF0001x" -> count
    error_frames: int = 0
    remote_frames: int = 0
    first_timestamp: float | None = None  # earliest timestamp in the log (time_s = 0)
    last_timestamp: float | None = None  # latest
    direction_recorded: bool = False
    problem: str | None = None  # why the log could not be read to its end
    e2e_counts: dict[str, dict[str, int]] = field(default_factory=dict)  # message -> status -> n
    malformed: dict[str, int] = field(default_factory=dict)  # message -> frames with bad values
    cycle_times_s: dict[str, float | None] = field(default_factory=dict)  # DBC GenMsgCycleTime
    lost_frames: dict[str, int] = field(default_factory=dict)  # message -> inferred from counters

    @property
    def complete(self) -> bool:
        return self.problem is None

    @property
    def duration_s(self) -> float:
        if self.first_timestamp is None or self.last_timestamp is None:
            return 0.0
        return self.last_timestamp - self.first_timestamp

    def violations(self) -> dict[str, int]:
        """E2E violations by kind over all messages (as E2ESession counts them: every status
        but OK and INITIAL, plus MALFORMED and UNKNOWN_ID)."""
        out: dict[str, int] = {}
        for counts in self.e2e_counts.values():
            for status, n in counts.items():
                if n and status not in ("OK", "INITIAL"):
                    out[status] = out.get(status, 0) + n
        malformed = sum(self.malformed.values())
        if malformed:
            out["MALFORMED"] = malformed
        unknown = sum(self.unknown_ids.values())
        if unknown:
            out["UNKNOWN_ID"] = unknown
        return out

    def summary(self) -> dict[str, Any]:
        """Plain data: what `ehs-hil decode` prints (JSON-ready)."""
        per_message = {}
        for name, n in self.frame_counts.items():
            counts = self.e2e_counts.get(name, {})
            bad = {k: v for k, v in counts.items() if v and k not in ("OK", "INITIAL")}
            if self.malformed.get(name):
                bad["MALFORMED"] = self.malformed[name]
            per_message[name] = {
                "frames": n,
                "rate_hz": n / self.duration_s if self.duration_s > 0 else None,
                "violations": bad,
                "lost_frames": self.lost_frames.get(name, 0),
            }
        return {
            "log": str(self.path) if self.path else None,
            "format": self.format,
            "format_name": _FORMAT_NAMES.get(self.format, self.format),
            "dbc": str(self.dbc_path),
            "frames": self.frames_read,
            "first_timestamp": self.first_timestamp,
            "last_timestamp": self.last_timestamp,
            "start_utc": _utc(self.first_timestamp),
            "duration_s": self.duration_s,
            "direction_recorded": self.direction_recorded,
            "messages": per_message,
            "violations": self.violations(),
            "unknown_ids": dict(self.unknown_ids),
            "error_frames": self.error_frames,
            "remote_frames": self.remote_frames,
            "complete": self.complete,
            "problem": self.problem,
        }


@dataclass(frozen=True)
class LogCompleteness:
    """Whether a log holds the whole run, and if not, why (one sentence per reason).

    Built by `log_completeness` from what the file, its sidecar and the rebuilt trace
    show: a file cut short (a BLF whose header says more bytes, a text log whose last
    line is cut, an ASC without its end line), fewer frames than the sidecar says were
    written, a recorder that never closed or dropped frames, a run that ends in the log
    while it was still running (no disarm), samples without their DriveCommand, fewer
    samples than the sidecar's run had. `report`, `plot` and `replay` print INCOMPLETE
    and exit non-zero on it unless told `--allow-incomplete`.
    """

    reasons: tuple[str, ...] = ()
    frames_read: int | None = None
    frames_recorded: int | None = None  # the sidecar's count of frames written
    samples: int | None = None  # samples of the run rebuilt from the log
    samples_expected: int | None = None  # what the run had (sidecar) or planned

    @property
    def complete(self) -> bool:
        return not self.reasons

    @property
    def verdict(self) -> str:
        return "COMPLETE" if self.complete else "INCOMPLETE"

    def merged(self, *reasons: str, **fields) -> "LogCompleteness":
        extra = tuple(r for r in reasons if r and r not in self.reasons)
        return dataclasses.replace(self, reasons=self.reasons + extra, **fields)

    def line(self, what: str) -> str:
        """The one console line: `INCOMPLETE: <what>: reason; reason`."""
        return f"{self.verdict}: {what}" + (f": {'; '.join(self.reasons)}" if self.reasons else "")

    def to_dict(self) -> dict[str, Any]:
        return {"complete": self.complete, "verdict": self.verdict, "reasons": list(self.reasons),
                "frames_read": self.frames_read, "frames_recorded": self.frames_recorded,
                "samples": self.samples, "samples_expected": self.samples_expected}


def _sidecar_log(side: dict | None) -> dict:
    section = side.get("log") if isinstance(side, dict) else None
    return section if isinstance(section, dict) else {}


def log_completeness(decoded: "DecodedLog", side: dict | None = None, trace: "LogTrace | None" = None, *,
                     samples_expected: int | None = None) -> LogCompleteness:
    """The completeness record of a decoded log (with its sidecar and trace when known)."""
    reasons: list[str] = []
    if decoded.problem:
        reasons.append(decoded.problem)
    section = _sidecar_log(side)
    frames = section.get("frames") if isinstance(section.get("frames"), dict) else {}
    written = frames.get("written") if isinstance(frames.get("written"), int) else None
    files = section.get("files") if isinstance(section.get("files"), list) else []
    recorded = written if len(files) <= 1 else None  # rotated: this file is the newest part only
    if section.get("complete") is False:
        reasons.append("the sidecar says the recorder never closed this log (its process was killed or the "
                       "disk failed)")
    if recorded is not None and decoded.frames_read < recorded:
        reasons.append(f"the sidecar says {recorded} frames were written, the file holds {decoded.frames_read}")
    if frames.get("dropped"):
        reasons.append(f"the recorder dropped {frames['dropped']} frames")
    n = None
    if trace is not None:
        n = len(trace)
        exit_doc = side.get("exit") if isinstance(side, dict) and isinstance(side.get("exit"), dict) else {}
        ran = exit_doc.get("samples_run")
        slack = 0
        if isinstance(ran, int):  # what the run did (a fault ends it early) over what was planned
            samples_expected = ran
            slack = 0 if exit_doc.get("status") == "completed" else 1  # the faulted sample may have no command
        if trace.t0_sample_index is not None and trace.ended_by == "end of log":
            reasons.append(f"the log ends while the run was still running (sample {n}"
                           + (f" of {samples_expected}" if samples_expected else "") + ", no disarm command)")
        elif samples_expected is not None and n < samples_expected - slack:
            reasons.append(f"the log holds {n} samples of the run, the run had {samples_expected}")
        missing = trace.counters.get("missing_commands", 0)
        if missing:
            reasons.append(f"{missing} samples have no DriveCommand in the log")
    return LogCompleteness(tuple(reasons), decoded.frames_read, recorded, n, samples_expected)


def _utc(ts: float | None) -> str | None:
    """ISO time for a Unix timestamp; None for relative times (before 1990)."""
    if ts is None or not ts > 631152000.0:
        return None
    try:
        t = _dt.datetime.fromtimestamp(ts, _dt.timezone.utc)
    except (OverflowError, OSError, ValueError):
        return None
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


# --- the decoder ----------------------------------------------------------------------


def _status_columns() -> dict:
    """E2EStatus -> (e2e_status, crc_ok, counter_status): the counter is only judged on a
    frame of the right length with a good CRC."""
    from ..protocol import E2EStatus

    out = {}
    for status in E2EStatus:
        if status is E2EStatus.WRONG_LENGTH:
            out[status] = (status.name, NAN, "")
        elif status is E2EStatus.WRONG_CRC:
            out[status] = (status.name, 0.0, "")
        else:
            out[status] = (status.name, 1.0, status.name)
    return out


_STATUS_COLUMNS = _status_columns()


class _MessageDecoder:
    """Decodes one DBC message into column arrays."""

    __slots__ = ("log", "name", "frame_id", "length", "specs", "slow", "checker", "codec", "apps",
                 "c_frame", "c_ts", "c_dir", "c_chan", "c_crc", "c_cnt", "c_e2e", "c_acc",
                 "malformed", "message")

    def __init__(self, message, codec, max_delta_counter: int) -> None:
        self.message = message
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        self.codec = codec
        signals = list(message.signals)
        e2e = message.name in codec.message_names
        self.checker = codec.checker(message.name, max_delta_counter) if e2e else None
        integer = set()
        cols: dict[str, Any] = {
            "frame": array("q"),
            "timestamp": array("d"),
            "direction": [],
            "channel": [],
        }
        for s in signals:
            cols[s.name] = array("d")
            conv = s.conversion
            if not s.is_float and conv.scale == 1 and conv.offset == 0:
                integer.add(s.name)
        if e2e:
            cols["crc_ok"] = array("d")
            cols["counter_status"] = []
            cols["e2e_status"] = []
        cols["accepted"] = array("d")
        self.log = MessageLog(
            name=message.name,
            frame_id=message.frame_id,
            signals=tuple(s.name for s in signals),
            units={s.name: s.unit or "" for s in signals},
            integer_signals=frozenset(integer),
            e2e=e2e,
            columns=cols,
        )
        # Fast path: Intel, integer, not multiplexed (every ehs-hil signal); else cantools.
        self.slow = message.is_multiplexed() or any(
            s.byte_order != "little_endian" or s.is_float for s in signals
        )
        self.specs = tuple(
            (
                s.start,
                (1 << s.length) - 1,
                (1 << (s.length - 1)) if s.is_signed else 0,
                s.conversion.scale,
                s.conversion.offset,
                s.name in integer,
                cols[s.name].append,
            )
            for s in signals
        )
        self.apps = tuple(spec[6] for spec in self.specs)
        self.c_frame = cols["frame"].append
        self.c_ts = cols["timestamp"].append
        self.c_dir = cols["direction"].append
        self.c_chan = cols["channel"].append
        self.c_acc = cols["accepted"].append
        if e2e:
            self.c_crc = cols["crc_ok"].append
            self.c_cnt = cols["counter_status"].append
            self.c_e2e = cols["e2e_status"].append
        self.malformed = 0

    def add(self, frame_no: int, timestamp: float, data: bytes, direction: str, channel: str) -> None:
        self.c_frame(frame_no)
        self.c_ts(timestamp)
        self.c_dir(direction)
        self.c_chan(channel)
        if self.slow:
            self._add_slow(data)
        elif len(data) >= self.length:
            acc = int.from_bytes(data[: self.length], "little")
            for shift, mask, sign, scale, offset, identity, app in self.specs:
                raw = (acc >> shift) & mask
                if raw & sign:
                    raw -= mask + 1
                app(raw if identity else raw * scale + offset)
        else:
            for app in self.apps:
                app(NAN)
        if self.checker is None:
            self.c_acc(1.0)
            return
        decoded = self.codec.decode(self.frame_id, data, self.checker)
        status = decoded.status
        name, crc_ok, counter_status = _STATUS_COLUMNS.get(status) or ("MALFORMED", NAN, "")
        self.c_e2e(name)
        self.c_crc(crc_ok)
        self.c_cnt(counter_status)
        if decoded.record is not None:
            self.c_acc(1.0)
        else:
            self.c_acc(0.0)
            if status is None or status.accepted:
                self.malformed += 1

    def _add_slow(self, data: bytes) -> None:
        try:
            values = self.message.decode(bytes(data), decode_choices=False, scaling=True,
                                         allow_truncated=True, allow_excess=True)
        except Exception:
            values = {}
        for s, app in zip(self.log.signals, self.apps):
            v = values.get(s, NAN)
            app(float(v) if isinstance(v, (int, float)) else NAN)


def _load_codec(dbc):
    from ..protocol import Codec

    if dbc is None or isinstance(dbc, (str, Path)):
        return Codec(dbc)  # ProtocolError names the missing message or signal
    return dbc


def decode_frames(
    messages: Iterable,
    codec=None,
    *,
    select: Iterable[str] | None = None,
    max_delta_counter: int = 2,
    direction_recorded: bool = True,
    path: Path | None = None,
    fmt: str = "",
) -> DecodedLog:
    """Decode an iterable of `can.Message` (a LogReader, a list, a bus recording).

    A reader that raises part way stops the decoding; what was read is kept and
    `problem` says where it stopped. `select`: message names to decode (others are only
    counted); `codec`: a Codec or a DBC path (default dbc/ehs_hil.dbc).
    """
    codec = _load_codec(codec)
    db_messages = list(codec.database.messages)
    names = [m.name for m in db_messages]
    wanted = set(names) if select is None else set(select)
    unknown_names = wanted - set(names)
    if unknown_names:
        raise LogError(f"unknown message(s) {', '.join(sorted(unknown_names))}; the DBC has {', '.join(names)}")
    decoders = {m.name: _MessageDecoder(m, codec, max_delta_counter) for m in db_messages if m.name in wanted}
    by_id: dict[int, _MessageDecoder | str] = {}
    for m in db_messages:
        if not m.is_extended_frame:
            by_id[m.frame_id] = decoders.get(m.name, m.name)
    ext_ids = {m.frame_id: decoders.get(m.name, m.name) for m in db_messages if m.is_extended_frame}
    out = DecodedLog(path=path, format=fmt, dbc_path=Path(codec.dbc_path),
                     messages={n: d.log for n, d in decoders.items()},
                     frame_counts=dict.fromkeys(names, 0), direction_recorded=direction_recorded,
                     cycle_times_s={m.name: (m.cycle_time / 1000.0 if m.cycle_time else None) for m in db_messages})
    counts = out.frame_counts
    unknown = out.unknown_ids
    n = 0
    first = last = lo = hi = None
    it = iter(messages)
    while True:
        try:
            msg = next(it)
        except StopIteration:
            break
        except Exception as exc:  # the reader gave up: keep what was read
            where = f"after {n} frames" + (f" (last timestamp {last:.6f})" if last is not None else "")
            out.problem = f"stopped reading {where}: {type(exc).__name__}: {exc}"
            break
        n += 1
        ts = msg.timestamp
        if first is None:
            first = lo = hi = ts
        elif ts < lo:
            lo = ts
        elif ts > hi:
            hi = ts
        last = ts
        if msg.is_error_frame:
            out.error_frames += 1
            continue
        if msg.is_remote_frame:
            out.remote_frames += 1
            continue
        aid = msg.arbitration_id
        dec = ext_ids.get(aid) if msg.is_extended_id else by_id.get(aid)
        if dec is None:
            key = f"0x{aid:08X}x" if msg.is_extended_id else f"0x{aid:03X}"
            unknown[key] = unknown.get(key, 0) + 1
            continue
        if dec.__class__ is str:  # a DBC message not selected: count only
            counts[dec] += 1
            continue
        counts[dec.name] += 1
        channel = msg.channel
        dec.add(n - 1, ts, msg.data, ("rx" if msg.is_rx else "tx") if direction_recorded else "",
                "" if channel is None else str(channel))
    out.frames_read = n
    if first is not None:  # earliest and latest (a merged log need not be in time order)
        out.first_timestamp, out.last_timestamp = lo, hi
    for name, dec in decoders.items():
        if dec.checker is not None:
            out.e2e_counts[name] = {s.name: c for s, c in dec.checker.counters.items()}
            out.lost_frames[name] = dec.checker.lost_frames
        if dec.malformed:
            out.malformed[name] = dec.malformed
    return out


def _open_text(path: Path, gz: bool):
    return gzip.open(path, "rt", errors="replace") if gz else path.open("r", errors="replace")


def _direction_recorded(path: Path, suffix: str, gz: bool) -> bool:
    """Whether this log's format (and, for .log/.trc, this file) records rx/tx."""
    if suffix in (".asc", ".blf", ".mf4"):
        return True
    if suffix in (".csv", ".db"):
        return False
    try:
        with _open_text(path, gz) as fh:
            for i, line in enumerate(fh):
                text = line.strip()
                if suffix == ".log":
                    if text:
                        return text[-2:].lower() in (" r", " t")  # python-can and `candump -L` style
                elif suffix == ".trc":
                    if text.startswith(";$FILEVERSION="):
                        return text.split("=", 1)[1].strip() not in ("1.0",)
                    if text and not text.startswith(";"):
                        return False  # no version line: 1.0, no direction column
                if i > 50:
                    break
    except (OSError, EOFError, UnicodeError):
        pass
    return False


def file_end_problem(path: str | Path, reader, frames_read: int) -> str | None:
    """Signs in the file that it was cut or never closed (the reader that read it to its
    end, for a BLF's header), None when there are none. For `replay`, which reads frames itself."""
    path = Path(path)
    suffix, gz = _log_suffix(path)
    return _completeness(path, suffix, gz, reader, frames_read)


def _completeness(path: Path, suffix: str, gz: bool, reader, frames_read: int) -> str | None:
    """Signs that a log was not closed properly, which a reader silently accepts."""
    if suffix == ".blf" and not gz:
        header_size = getattr(reader, "file_size", None)
        objects = getattr(reader, "object_count", None)
        actual = path.stat().st_size
        if header_size is not None and header_size != actual:
            if objects == 0 or header_size <= 144:
                why = "its header was never finalised (the writer was not closed)"
            else:
                why = f"its header says {header_size} bytes and {objects} objects but the file has {actual} bytes"
            return f"incomplete BLF: {why}; read {frames_read} frames up to where the file ends"
    if suffix in _TEXT_SUFFIXES and not gz:
        try:
            size = path.stat().st_size
            if size:
                with path.open("rb") as fh:
                    fh.seek(-1, os.SEEK_END)
                    if fh.read(1) not in (b"\n", b"\r"):
                        return f"the last line is cut (no newline at the end of the file); read {frames_read} frames"
            if suffix == ".asc":
                with path.open("rb") as fh:
                    fh.seek(max(0, size - 256))
                    if b"end triggerblock" not in fh.read().lower():
                        return f"incomplete ASC: no 'End TriggerBlock' line (the writer was not closed); read {frames_read} frames"
        except OSError:
            pass
    return None


def _counted(frames: Iterable, progress, every: int = 4096):
    """`frames`, calling `progress(n)` every `every` frames and once at the end."""
    n = 0
    for msg in frames:
        n += 1
        if not n % every:
            progress(n)
        yield msg
    progress(n)


def decode_log(
    path: str | Path,
    dbc=None,
    *,
    messages: Iterable[str] | None = None,
    max_delta_counter: int = 2,
    progress=None,
) -> DecodedLog:
    """Read a log file (format by extension) and decode it. `dbc`: a path or a Codec.
    `progress(frames_read)`, if given, is called every 4096 frames and at the end.

    Raises LogError when the file is missing, its format unknown, or not one frame can be
    read; ProtocolError (from the Codec) when the DBC lacks what ehs-hil needs.
    """
    import can

    path = Path(path)
    codec = _load_codec(dbc)
    if not path.exists():
        raise LogError(f"log file not found: {path}")
    if path.is_dir():
        raise LogError(f"{path} is a directory, not a log file")
    suffix, gz = _log_suffix(path)
    if suffix not in LOG_SUFFIXES:
        raise LogError(f"{path}: unknown log format {suffix or '(no extension)'!r}; "
                       f"python-can reads {', '.join(LOG_SUFFIXES)} (text formats also as .gz)")
    fmt_name = _FORMAT_NAMES[suffix]
    direction = _direction_recorded(path, suffix, gz)
    attempts = [{"relative_timestamp": False}, {}] if suffix == ".asc" else [{}]
    decoded = None
    for kwargs in attempts:
        try:
            if gz and kwargs:  # can.LogReader drops keyword arguments for .gz files
                reader = can.ASCReader(gzip.open(path, "rt"), **kwargs)
            else:
                reader = can.LogReader(str(path), **kwargs)
        except NotImplementedError as exc:  # .mf4 without asammdf
            raise LogError(f"{path}: {exc}") from None
        except (OSError, EOFError) as exc:
            raise LogError(f"cannot read {path}: {exc}") from None
        except Exception as exc:  # BLFParseError, struct.error, ...: not this format
            raise LogError(f"{path} is not a readable {fmt_name} file ({type(exc).__name__}: {exc})") from None
        try:
            frames = reader if progress is None else _counted(reader, progress)
            decoded = decode_frames(frames, codec, select=messages, max_delta_counter=max_delta_counter,
                                    direction_recorded=direction, path=path, fmt=suffix)
        finally:
            try:
                reader.stop()
            except Exception:
                pass
        # An ASC header date python-can cannot parse: fall back to relative timestamps.
        if not (decoded.frames_read == 0 and decoded.problem and "datetime" in decoded.problem):
            break
    assert decoded is not None
    if decoded.frames_read == 0:
        why = f": {decoded.problem}" if decoded.problem else ""
        raise LogError(f"{path}: no CAN frame could be read as {fmt_name}{why}")
    if decoded.problem is None:
        decoded.problem = _completeness(path, suffix, gz, reader, decoded.frames_read)
    if decoded.problem:
        log.warning("%s: %s", path, decoded.problem)
    return decoded


# --- tables ---------------------------------------------------------------------------


class Table(NamedTuple):
    """A streamed table: column names, their kinds ('float', 'int' or 'str'; None cells
    are empty), and an iterator of rows (lists)."""

    header: list[str]
    kinds: list[str]
    rows: Iterator[list]


def _selected(decoded: DecodedLog, messages: Iterable[str] | None) -> list[MessageLog]:
    if messages is None:
        return list(decoded.messages.values())
    out = []
    for name in messages:
        if name not in decoded.messages:
            raise LogError(f"message {name!r} was not decoded; decoded: {', '.join(decoded.messages)}")
        out.append(decoded.messages[name])
    return out


def _payload_signals(m: MessageLog) -> tuple[str, ...]:
    return tuple(s for s in m.signals if not (m.e2e and s in E2E_SIGNALS))


def _cell(value, integer: bool):
    """Table value: None for NaN (an empty CSV cell), int for integer signals."""
    if value != value:
        return None
    return int(value) if integer else value


FRAME_COLUMNS = ("time_s", "timestamp", "message", "frame_id", "direction", "channel",
                 "alive_counter", "crc", "crc_ok", "counter_status", "e2e_status", "accepted")
_FRAME_KINDS = ("float", "float", "str", "int", "str", "str", "int", "int", "int", "str", "str", "int")


def _frame_iter(m: MessageLog) -> Iterator[tuple[int, int, MessageLog]]:
    return ((f, i, m) for i, f in enumerate(m.columns["frame"]))


def frame_rows(decoded: DecodedLog, messages: Iterable[str] | None = None) -> Table:
    """One row per frame of the selected messages, in log order (streamed).

    Columns: FRAME_COLUMNS, then `<Message>.<Signal>` for every payload signal of every
    selected message (None where a row's message does not carry the signal). time_s is
    seconds from the first frame of the log, rounded to 1 us (a float64 Unix timestamp
    carries about 0.24 us); `timestamp` is the log's own value.
    """
    msgs = _selected(decoded, messages)
    header = list(FRAME_COLUMNS)
    kinds = list(_FRAME_KINDS)
    slots: dict[str, list[tuple[int, str, bool]]] = {}
    for m in msgs:
        cols = []
        for s in _payload_signals(m):
            cols.append((len(header), s, s in m.integer_signals))
            header.append(f"{m.name}.{s}")
            kinds.append("int" if s in m.integer_signals else "float")
        slots[m.name] = cols
    t0 = decoded.first_timestamp or 0.0
    width = len(header)

    def rows() -> Iterator[list]:
        iters = [_frame_iter(m) for m in msgs]
        for _frame, i, m in heapq.merge(*iters, key=lambda x: x[0]):
            c = m.columns
            ts = c["timestamp"][i]
            row: list = [None] * width
            row[0] = round(ts - t0, 6)
            row[1] = ts
            row[2] = m.name
            row[3] = m.frame_id
            row[4] = c["direction"][i]
            row[5] = c["channel"][i]
            if m.e2e:
                row[6] = _cell(c["AliveCounter"][i], True)
                row[7] = _cell(c["CRC"][i], True)
                row[8] = _cell(c["crc_ok"][i], True)
                row[9] = c["counter_status"][i]
                row[10] = c["e2e_status"][i]
            row[11] = int(c["accepted"][i])
            for pos, s, integer in slots[m.name]:
                row[pos] = _cell(c[s][i], integer)
            yield row

    return Table(header, kinds, rows())


def message_rows(decoded: DecodedLog, name: str) -> Table:
    """One message's frames as a dense table: time_s, timestamp, direction, channel, every
    DBC signal (CRC and AliveCounter included), then the E2E columns."""
    (m,) = _selected(decoded, [name])
    c = m.columns
    t0 = decoded.first_timestamp or 0.0
    e2e = [k for k in E2E_COLUMNS if k in c]
    header = ["time_s", "timestamp", "direction", "channel", *m.signals, *e2e]
    kinds = ["float", "float", "str", "str"]
    kinds += ["int" if s in m.integer_signals else "float" for s in m.signals]
    kinds += ["int" if k in ("crc_ok", "accepted") else "str" for k in e2e]

    def rows() -> Iterator[list]:
        sig_cols = [(c[s], s in m.integer_signals) for s in m.signals]
        e2e_cols = [(c[k], k in ("crc_ok", "accepted")) for k in e2e]
        for i in range(len(m)):
            ts = c["timestamp"][i]
            row = [round(ts - t0, 6), ts, c["direction"][i], c["channel"][i]]
            row += [_cell(col[i], integer) for col, integer in sig_cols]
            row += [(_cell(col[i], True) if integer else col[i]) for col, integer in e2e_cols]
            yield row

    return Table(header, kinds, rows())


def resampled_rows(
    decoded: DecodedLog, dt_s: float, messages: Iterable[str] | None = None
) -> Table:
    """Every payload signal on one time base, zero-order hold (streamed).

    Grid t = 0, dt, 2 dt, ... up to the last frame (seconds from the first frame of the
    log); each cell is the signal's value in the last *accepted* frame at or before t
    (what a receiver would hold), None before the first one. Frame times are taken to
    1 us, as time_s of the frame table. E2E columns are not
    resampled: use the frame table for them.
    """
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise LogError(f"resampling step must be a number > 0 s, got {dt_s!r}")
    msgs = _selected(decoded, messages)
    t0 = decoded.first_timestamp or 0.0
    n = int(math.floor(decoded.duration_s / dt_s + 1e-6)) + 1
    header = ["time_s"]
    kinds = ["float"]
    feeds = []
    for m in msgs:
        sigs = _payload_signals(m)
        header += [f"{m.name}.{s}" for s in sigs]
        kinds += ["int" if s in m.integer_signals else "float" for s in sigs]
        c = m.columns
        keep = [i for i in m.accepted_rows()]
        times = [round(c["timestamp"][i] - t0, 6) for i in keep]  # as time_s in the frame table
        cols = [([c[s][i] for i in keep], s in m.integer_signals) for s in sigs]
        feeds.append((times, cols, len(sigs)))

    def rows() -> Iterator[list]:
        pos = [0] * len(feeds)
        eps = min(dt_s * 1e-3, 1e-9)
        for k in range(n):
            t = k * dt_s
            row: list = [round(t, 9)]
            for j, (times, cols, width) in enumerate(feeds):
                p = pos[j]
                while p < len(times) and times[p] <= t + eps:
                    p += 1
                pos[j] = p
                if p == 0:
                    row += [None] * width
                else:
                    row += [_cell(col[p - 1], integer) for col, integer in cols]
            yield row

    return Table(header, kinds, rows())


# --- a run's trace from a log ---------------------------------------------------------

# Trace columns rebuilt from the bus (TRACE_FIELDS names where they exist), then extras.
TRACE_FROM_LOG = (
    "time_s", "setpoint_m", "reference_m", "position_m", "measured_position_m", "command_v",
    "p1_pa", "p2_pa", "friction_estimate_n", "z0_hat_m", "z1_hat_m", "sigma0_hat",
    "sigma1_hat", "beta_hat",
)
TRACE_EXTRA = (
    "sample_index", "log_time_s", "latency_s", "ps_pa", "tracking_error_m", "diag_sample",
    "control_word", "drive_state", "valve_actual_v", "loop_period_us", "latency_us",
    "missed_deadlines",
)
_SAMPLE_MODULO = 65536
_DIAG_MODULO = 4096
_ACTIVE_WORD = 0x0007  # cia408 Command.ENABLE_ACTIVE


@dataclass
class LogTrace:
    """A run rebuilt from a log: columns (lists of floats, NaN where unknown) and facts."""

    columns: dict[str, list[float]]
    period_s: float
    t0_sample_index: int | None
    start_position_m: float | None
    start_rule: str
    ended_by: str  # "planned samples", "command word", "end of log"
    counters: dict[str, int]
    warnings: list[str]

    def __len__(self) -> int:
        return len(self.columns["time_s"])


def _events(decoded: DecodedLog, names: Iterable[str]) -> Iterator[tuple[int, str, int]]:
    """(frame, message, row) of the accepted frames of `names`, in log order."""
    iters = [_accepted_iter(decoded.messages[n]) for n in names if n in decoded.messages]
    return heapq.merge(*iters)


def _accepted_iter(m: MessageLog) -> Iterator[tuple[int, str, int]]:
    fr, acc, name = m.columns["frame"], m.columns["accepted"], m.name
    return ((fr[i], name, i) for i in range(len(fr)) if acc[i] == 1.0)


def trace_from_log(
    decoded: DecodedLog,
    scenario=None,
    *,
    period_s: float | None = None,
    t0_sample_index: int | None = None,
    n_samples: int | None = None,
) -> LogTrace:
    """Rebuild the controller's trace from the frames, mirroring `ControllerSession`.

    A sample is an accepted PositionFeedback completed by the next accepted
    PressureFeedback, with a new SampleIndex (repeats are the drive's re-sends). The run
    (scenario t = 0) starts at `t0_sample_index` when given (the sidecar has it), else
    as the session starts it: at the first sample completed after an accepted
    DriveStatus saying ACTIVE that is not the first DriveStatus of the log (the session
    connects on the first one). Sample k has time_s = k * period_s; its command is the
    first accepted DriveCommand after it; the run ends at `n_samples`, at a DriveCommand
    whose word is not ENABLE_ACTIVE (disarm, fault) or at the end of the log.

    Diagnostics (every 10th sample) are matched by SampleIndex = k mod 4096
    (ControllerDiagTracking, ControllerDiagObserver) or belong to the latest sample
    (ControllerDiagAdaptation, ControllerDiagTiming). reference_m = position -
    TrackingError at the matched samples, linearly interpolated between them; the
    estimates and timing are held (zero-order hold) until the next diagnostic frame.
    `diag_sample` is 1 on the samples a diagnostic frame belongs to.
    """
    need = ("PositionFeedback", "PressureFeedback")
    missing = [n for n in need if n not in decoded.messages]
    if missing:
        raise LogError(f"a trace needs {', '.join(missing)} decoded")
    if period_s is None:
        period_s = decoded.cycle_times_s.get("PositionFeedback") or 1e-3
    msgs = decoded.messages
    get = lambda name, col: msgs[name].columns[col]  # noqa: E731
    pos_ts, pos_x, pos_i = get("PositionFeedback", "timestamp"), get("PositionFeedback", "Position"), get("PositionFeedback", "SampleIndex")
    pr = msgs["PressureFeedback"].columns
    cmd = msgs["DriveCommand"].columns if "DriveCommand" in msgs else None
    st = msgs["DriveStatus"].columns if "DriveStatus" in msgs else None
    diag = {n: msgs[n].columns for n in ("ControllerDiagTracking", "ControllerDiagObserver",
                                          "ControllerDiagAdaptation", "ControllerDiagTiming") if n in msgs}
    t_log0 = decoded.first_timestamp or 0.0

    cols: dict[str, list[float]] = {name: [] for name in TRACE_FROM_LOG + TRACE_EXTRA}
    counters = {"stale_samples": 0, "lost_samples": 0, "unpaired_frames": 0, "missing_commands": 0,
                "unmatched_diag_frames": 0}
    warnings: list[str] = []
    pending = None
    last_index = None
    status_frames = 0
    last_session = None
    active_seen = False
    running = False
    done = False
    ended_by = "end of log"
    k = 0
    start_m = None
    t0_idx = None
    awaiting_command = False
    last_command = NAN
    last_word = NAN
    last_pos_ts = NAN
    drive_state = NAN
    valve_actual = NAN
    row_of_diag: dict[int, int] = {}
    diag_rows: dict[int, dict[str, float]] = {}
    rule = ("sidecar t0_sample_index" if t0_sample_index is not None
            else "first sample after the drive reported ACTIVE")
    names = ["PositionFeedback", "PressureFeedback", "DriveStatus", "DriveCommand", *diag]
    for _frame, name, i in _events(decoded, names):
        if done:
            break
        if name == "PositionFeedback":
            if pending is not None:
                counters["unpaired_frames"] += 1
            pending = i
        elif name == "PressureFeedback":
            p, pending = pending, None
            if p is None:
                counters["unpaired_frames"] += 1
                continue
            idx = int(pos_i[p])
            if last_index is not None:
                delta = (idx - last_index) % _SAMPLE_MODULO
                if delta == 0 or delta > _SAMPLE_MODULO // 2:
                    counters["stale_samples"] += 1
                    continue
                if running and delta > 1:
                    counters["lost_samples"] += delta - 1
            last_index = idx
            if not running:
                if t0_sample_index is not None:
                    if idx != t0_sample_index % _SAMPLE_MODULO:
                        continue
                elif not active_seen:
                    continue
                running = True
                start_m = pos_x[p]
                t0_idx = idx
            if n_samples is not None and k >= n_samples:
                ended_by = "planned samples"
                done = True
                continue
            if awaiting_command:
                counters["missing_commands"] += 1
                cols["command_v"].append(last_command)
                cols["control_word"].append(last_word)
                cols["latency_s"].append(NAN)
            ts = last_pos_ts = pos_ts[p]
            t = k * period_s
            cols["time_s"].append(t)
            cols["setpoint_m"].append(start_m + scenario.setpoint(t) if scenario is not None else NAN)
            cols["position_m"].append(pos_x[p])
            cols["measured_position_m"].append(pos_x[p])
            cols["p1_pa"].append(pr["P1"][i])
            cols["p2_pa"].append(pr["P2"][i])
            cols["ps_pa"].append(pr["PS"][i])
            cols["sample_index"].append(float(idx))
            cols["log_time_s"].append(ts - t_log0)
            cols["drive_state"].append(drive_state)
            cols["valve_actual_v"].append(valve_actual)
            row_of_diag[k % _DIAG_MODULO] = k
            awaiting_command = True
            k += 1
        elif name == "DriveStatus":
            status_frames += 1
            session = st["SessionId"][i] if "SessionId" in st else 0
            if not running and session != last_session:
                # a new session (the drive reset: SampleIndex starts again), as ControllerSession
                last_session, last_index, pending = session, None, None
            drive_state = st["DriveState"][i]
            valve_actual = st["ValveActual"][i]
            if status_frames > 1 and int(drive_state) == 3:  # DriveState.ACTIVE
                active_seen = True
        elif name == "DriveCommand":
            if not running or not awaiting_command:
                if running and k > 0 and int(cmd["ControlWord"][i]) != _ACTIVE_WORD:
                    ended_by = "command word"
                    done = True
                continue
            word = cmd["ControlWord"][i]
            if int(word) != _ACTIVE_WORD:
                # disarm or fault: the controller did not run this sample
                k -= 1
                _drop_last_row(cols, k)
                row_of_diag.pop(k % _DIAG_MODULO, None)
                awaiting_command = False
                ended_by = "command word"
                done = True
                continue
            last_command, last_word = cmd["ValveCommand"][i], word
            cols["command_v"].append(last_command)
            cols["control_word"].append(word)
            cols["latency_s"].append(cmd["timestamp"][i] - last_pos_ts)
            awaiting_command = False
        elif running:
            c = diag[name]
            if name in ("ControllerDiagTracking", "ControllerDiagObserver"):
                s = int(c["SampleIndex"][i])
                row = row_of_diag.get(s)
                if row is None or k - 1 - row > _DIAG_MODULO // 2:
                    counters["unmatched_diag_frames"] += 1
                    continue
            else:
                row = k - 1
            d = diag_rows.setdefault(row, {})
            if name == "ControllerDiagTracking":
                d["tracking_error_m"] = c["TrackingError"][i]
                d["friction_estimate_n"] = c["FrictionEstimate"][i]
            elif name == "ControllerDiagObserver":
                d["z0_hat_m"] = c["Z0Hat"][i]
                d["z1_hat_m"] = c["Z1Hat"][i]
            elif name == "ControllerDiagAdaptation":
                d["sigma0_hat"] = c["Sigma0Hat"][i]
                d["sigma1_hat"] = c["Sigma1Hat"][i]
                d["beta_hat"] = c["BetaHat"][i]
            else:
                d["loop_period_us"] = c["LoopPeriod"][i]
                d["latency_us"] = c["Latency"][i]
                d["missed_deadlines"] = c["MissedDeadlines"][i]
    if awaiting_command:  # the log ends between a sample and its command
        k -= 1
        _drop_last_row(cols, k)
    n = len(cols["time_s"])
    if not running:
        if t0_sample_index is not None:
            warnings.append(f"sample index {t0_sample_index} (t = 0 from the sidecar) is not in the log")
        else:
            warnings.append("no run start in the log (no sample after a DriveStatus saying ACTIVE)")
    _fill_diagnostics(cols, diag_rows, n)
    if counters["missing_commands"]:
        warnings.append(f"{counters['missing_commands']} samples without a DriveCommand in the log (held the previous one)")
    if counters["lost_samples"]:
        warnings.append(f"{counters['lost_samples']} samples lost (SampleIndex gaps)")
    return LogTrace(cols, float(period_s), t0_idx, start_m, rule, ended_by, counters, warnings)


def _drop_last_row(cols: dict[str, list[float]], n: int) -> None:
    for values in cols.values():
        if len(values) > n:
            values.pop()


def _fill_diagnostics(cols: dict[str, list[float]], diag_rows: dict[int, dict[str, float]], n: int) -> None:
    """Place the 100 Hz diagnostics on the 1 kHz trace: reference interpolated, rest held."""
    held = ("friction_estimate_n", "z0_hat_m", "z1_hat_m", "sigma0_hat", "sigma1_hat", "beta_hat",
            "loop_period_us", "latency_us", "missed_deadlines")
    for name in held:
        value = NAN
        out = cols[name]
        for r in range(n):
            d = diag_rows.get(r)
            if d is not None and name in d:
                value = d[name]
            out.append(value)
    x = cols["position_m"]
    flags = cols["diag_sample"]
    flags.extend(1.0 if r in diag_rows else 0.0 for r in range(n))
    known = sorted(r for r, d in diag_rows.items() if "tracking_error_m" in d and r < n)
    ref = [NAN] * n
    err = [NAN] * n
    for r in known:
        err[r] = diag_rows[r]["tracking_error_m"]
        ref[r] = x[r] - err[r]
    for a, b in zip(known, known[1:]):
        ra, rb = ref[a], ref[b]
        for r in range(a + 1, b):
            ref[r] = ra + (rb - ra) * (r - a) / (b - a)
    if known:  # hold the last reference over the few samples after the last diagnostic
        for r in range(known[-1] + 1, n):
            ref[r] = ref[known[-1]]
    for r in range(n):
        if err[r] != err[r]:
            err[r] = x[r] - ref[r]
    cols["reference_m"].extend(ref)
    cols["tracking_error_m"].extend(err)


# --- sidecar and Result ---------------------------------------------------------------


def _first_sample_index(decoded: DecodedLog) -> int | None:
    m = decoded.messages.get("PositionFeedback")
    if m is None:
        return None
    for i in m.accepted_rows():
        return int(m.columns["SampleIndex"][i])
    return None


def sidecar_path(log_path: str | Path) -> Path:
    """`run.blf` -> `run.blf.json` (written by the recorder next to the log)."""
    p = Path(log_path)
    return p.with_name(p.name + ".json")


def read_sidecar(log_path: str | Path) -> dict | None:
    """The sidecar JSON of a log as a dict, None when there is none. LogError if unreadable."""
    p = sidecar_path(log_path)
    if not p.exists():
        return None
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise LogError(f"cannot read sidecar {p}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise LogError(f"sidecar {p}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(doc, dict):
        raise LogError(f"sidecar {p}: top level is not a JSON object")
    return doc


def _side(doc: dict | None, key: str):
    """A sidecar value, at the top level or inside its run/session/result section."""
    if not doc:
        return None
    if doc.get(key) is not None:
        return doc[key]
    for section in ("run", "session", "result"):
        sub = doc.get(section)
        if isinstance(sub, dict) and sub.get(key) is not None:
            return sub[key]
    return None


def _scenario_from(value, where: str, base_dir: Path | None = None):
    """A Scenario from a Scenario, a name/CSV path, or a `Scenario.describe()` dict."""
    from .. import scenarios as sc

    if value is None:
        return None
    if isinstance(value, sc.Scenario):
        return value
    if isinstance(value, str):
        return sc.by_name(value)
    if isinstance(value, dict):
        name = value.get("name")
        dur = value.get("duration_s")
        dur = float(dur) if isinstance(dur, (int, float)) and not isinstance(dur, bool) else None
        if name == "step":
            amp = value.get("step_amplitude_m", sc.STEP_AMPLITUDE_M)
            return sc.step(float(amp), dur if dur is not None else sc.STEP_DURATION_S)
        if name == "ramp":
            rate = value.get("ramp_rate_m_per_s", sc.RAMP_RATE_M_PER_S)
            return sc.ramp(float(rate), dur if dur is not None else sc.RAMP_DURATION_S)
        if name == "trajectory" and value.get("source"):
            src = Path(str(value["source"]))
            if not src.exists() and base_dir is not None and (base_dir / src).exists():
                src = base_dir / src
            return sc.by_name(str(src), dur)
    raise LogError(f"{where}: cannot make a scenario from {value!r} (use step, ramp or a CSV file)")
