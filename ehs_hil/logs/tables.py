"""A decoded log as tables: one row per frame, per message, or per time step (zero-order
hold), for CSV and Parquet (`ehs-hil decode`).

    table = frame_rows(log)                          # one row per frame
    table = resampled_rows(log, 1e-3)                # one row per time step
"""

from __future__ import annotations

import heapq
import math
from typing import Iterable, Iterator, NamedTuple

from .decode import E2E_COLUMNS, E2E_SIGNALS, DecodedLog, LogError, MessageLog

__all__ = ["Table", "FRAME_COLUMNS", "frame_rows", "message_rows", "resampled_rows"]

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

