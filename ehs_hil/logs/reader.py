"""Opening CAN logs: the one reader of ehs-hil, for every format python-can reads.

`can.LogReader` chooses the reader by extension (.log candump, .asc, .blf, .csv, .trc, .db,
.mf4 with asammdf; `.gz` compressed text logs too), so logs from candump,
`python -m can.logger`, CANalyzer/CANoe and friends all read the same way.
`check_log_path` + `reader_attempts` + `open_reader` are the opener (with the ASC fallback
to relative time stamps when python-can cannot parse a header date, also for `.gz`);
decoding (`ehs_hil.logs.decode`) and replay (`ehs_hil.logs.replay.read_log_frames`) read
through it. `file_end_problem` says whether a file was cut or never closed.
"""

from __future__ import annotations

import gzip
import os
from pathlib import Path
from typing import Iterable

__all__ = ["LOG_SUFFIXES", "LogError", "is_log_file", "check_log_path", "reader_attempts", "open_reader",
           "file_end_problem"]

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


def check_log_path(path: Path) -> tuple[str, bool]:
    """(suffix, gzipped) of a log file that exists and has a format python-can reads;
    LogError (one line) otherwise."""
    if not path.exists():
        raise LogError(f"log file not found: {path}")
    if path.is_dir():
        raise LogError(f"{path} is a directory, not a log file")
    suffix, gz = _log_suffix(path)
    if suffix not in LOG_SUFFIXES:
        raise LogError(f"{path}: unknown log format {suffix or '(no extension)'!r}; "
                       f"python-can reads {', '.join(LOG_SUFFIXES)} (text formats also as .gz)")
    return suffix, gz


def reader_attempts(suffix: str) -> list[dict]:
    """The reader keyword arguments to try in turn: for ASC, absolute time stamps first,
    then relative ones (a header date python-can cannot parse)."""
    return [{"relative_timestamp": False}, {}] if suffix == ".asc" else [{}]


def open_reader(path: Path, suffix: str, gz: bool, kwargs: dict):
    """The python-can reader of one attempt (`reader_attempts`), also for .gz text logs;
    LogError (one line) when the file is not of its format. The one log opener of ehs-hil:
    decode, plot, report, replay and identify read through it."""
    import can

    try:
        if gz and kwargs:  # can.LogReader drops keyword arguments for .gz files
            return can.ASCReader(gzip.open(path, "rt"), **kwargs)
        return can.LogReader(str(path), **kwargs)
    except NotImplementedError as exc:  # .mf4 without asammdf
        raise LogError(f"{path}: {exc}") from None
    except (OSError, EOFError) as exc:
        raise LogError(f"cannot read {path}: {exc}") from None
    except Exception as exc:  # BLFParseError, struct.error, ...: not this format
        raise LogError(f"{path} is not a readable {_FORMAT_NAMES[suffix]} file ({type(exc).__name__}: {exc})") from None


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

