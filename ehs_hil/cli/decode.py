"""`ehs-hil decode`: a CAN log (any python-can format) to time-stamped physical signals.

    ehs-hil decode run.blf                               # summary only
    ehs-hil decode run.blf -o run.csv                    # one row per frame, every signal
    ehs-hil decode run.log -o run.csv --resample-s 0.001 # one row per ms, zero-order hold
    ehs-hil decode run.asc -o run.csv --split            # run.<Message>.csv, one per message
    ehs-hil decode run.blf -o run.parquet                # Parquet (needs pyarrow)

Exit status: 0; 1 when the log could not be read to its end (the readable part is
written and a warning names where it stopped); 2 for a missing or unreadable log, a DBC
that lacks what ehs-hil needs, or bad options. docs/logs.md describes the columns.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from ..logs.decode import DecodedLog, LogError, decode_log
from ..logs.tables import Table, frame_rows, message_rows, resampled_rows
from .main import CliError

OUTPUT_SUFFIXES = (".csv", ".parquet")
# --resample-s: beyond this many rows (a 10 s log at 1 us) the step is a typo, not a wish
MAX_RESAMPLED_ROWS = 10_000_000
_PARQUET_BATCH = 65536


def parse_messages(values: list[str] | None) -> list[str] | None:
    """--messages A,B --messages C -> [A, B, C] (None: all)."""
    if not values:
        return None
    names = [n.strip() for v in values for n in v.split(",") if n.strip()]
    return names or None


def write_table(table: Table, out: Path, progress=None) -> int:
    """Write a table as CSV or Parquet (by suffix); returns the number of rows.
    `progress(rows_written)` every 4096 rows, if given."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if progress is not None:
        from ..logs.reader import _counted

        table = Table(table.header, table.kinds, _counted(table.rows, progress))
    if out.suffix.lower() == ".parquet":
        return _write_parquet(table, out)
    n = 0
    with out.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(table.header)
        for row in table.rows:  # None -> empty cell; floats as repr (round-trip)
            w.writerow(row)
            n += 1
    return n


def require_pyarrow():
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        raise CliError("Parquet output needs pyarrow: pip install pyarrow (or write .csv)") from None
    return pyarrow


def _write_parquet(table: Table, out: Path) -> int:
    pa = require_pyarrow()
    import pyarrow.parquet as pq

    types = {"float": pa.float64(), "int": pa.int64(), "str": pa.string()}
    schema = pa.schema([(name, types[kind]) for name, kind in zip(table.header, table.kinds)])
    n = 0
    with pq.ParquetWriter(str(out), schema) as writer:
        batch: list[list] = []
        for row in table.rows:
            batch.append(row)
            if len(batch) >= _PARQUET_BATCH:
                writer.write_table(_to_arrow(pa, schema, batch))
                n += len(batch)
                batch = []
        if batch or n == 0:
            writer.write_table(_to_arrow(pa, schema, batch))
            n += len(batch)
    return n


def _to_arrow(pa, schema, rows: list[list]):
    columns = list(zip(*rows)) if rows else [[] for _ in schema]
    return pa.Table.from_arrays([pa.array(list(c), type=f.type) for c, f in zip(columns, schema)], schema=schema)


def estimate_frames(path: Path) -> int:
    """About how many frames the log holds, for the progress bar (0: unknown): the lines
    of a text log (headers make it a slight overestimate), the object count in a BLF
    header (0 when the BLF was never closed), unknown for .gz, .mf4 and .db."""
    try:
        suffix = path.suffix.lower()
        if suffix == ".blf":
            import can

            reader = can.BLFReader(str(path))
            try:
                return int(getattr(reader, "object_count", 0) or 0)
            finally:
                reader.stop()
        if suffix in (".log", ".asc", ".csv", ".trc"):
            n = 0
            with path.open("rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    n += chunk.count(b"\n")
            return n
    except Exception:  # an estimate only: the decoding reports real problems
        return 0
    return 0


def split_path(out: Path, message: str) -> Path:
    """run.csv -> run.DriveCommand.csv"""
    return out.with_name(f"{out.stem}.{message}{out.suffix}")


def summary_text(decoded: DecodedLog) -> str:
    s = decoded.summary()
    head = f"{decoded.path} ({s['format_name'] or '?'}): {s['frames']} frames over {s['duration_s']:.3f} s"
    if s["start_utc"]:
        head += f" from {s['start_utc']}"
    head += ", rx/tx recorded" if s["direction_recorded"] else ", no rx/tx in this format"
    lines = [head]
    rows = [("message", "frames", "rate/s", "E2E violations")]
    for name, m in s["messages"].items():
        bad = ", ".join(f"{k} {v}" for k, v in m["violations"].items()) or "none"
        if m["lost_frames"]:
            bad += f" ({m['lost_frames']} lost)"
        rate = f"{m['rate_hz']:.1f}" if m["rate_hz"] is not None else "-"
        rows.append((name, str(m["frames"]), rate, bad))
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        lines.append(f"  {r[0]:<{w[0]}}  {r[1]:>{w[1]}}  {r[2]:>{w[2]}}  {r[3]}")
    v = s["violations"]
    lines.append("E2E violations: " + (", ".join(f"{k} {n}" for k, n in v.items()) + f" (total {sum(v.values())})"
                                       if v else "none"))
    if s["unknown_ids"]:
        lines.append("unknown IDs: " + ", ".join(f"{k} ({n} frames)" for k, n in sorted(s["unknown_ids"].items())))
    if s["error_frames"] or s["remote_frames"]:
        lines.append(f"error frames: {s['error_frames']}, remote frames: {s['remote_frames']}")
    return "\n".join(lines)


def _cmd(args: argparse.Namespace) -> int:
    messages = parse_messages(args.messages)
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix.lower() not in OUTPUT_SUFFIXES:
        raise CliError(f"-o {out}: use a .csv or .parquet file name")
    if args.resample_s is not None and not args.resample_s > 0:
        raise CliError(f"--resample-s must be > 0, got {args.resample_s:g}")
    if args.split and args.resample_s is not None:
        raise CliError("--split writes the frames of each message; it does not combine with --resample-s")
    if (args.split or args.resample_s is not None) and out is None:
        raise CliError("--split and --resample-s need an output file (-o OUT.csv)")
    if out is not None and out.suffix.lower() == ".parquet":
        require_pyarrow()  # fail before the decoding work
    other = _decode_other_link(args, out, messages)  # links dbcmap, canopen (docs/dbcmap.md, docs/canopen.md)
    if other is not None:
        return other
    from ..progress import Progress

    bar = Progress(0, f"decode {Path(args.log).name}", quiet=args.quiet or args.json, keep=False)
    if bar.enabled:
        bar.total = float(estimate_frames(Path(args.log)))
    try:
        with bar:
            decoded = decode_log(args.log, args.dbc, messages=messages, progress=bar if bar.enabled else None)
    except LogError as exc:
        raise CliError(str(exc)) from None
    written = []

    def writing(rows: int, what: str) -> Progress:
        return Progress(rows, f"write {what}", quiet=args.quiet or args.json, keep=False)

    if out is not None:
        if args.split:
            for name, m in decoded.messages.items():
                if len(m):
                    p = split_path(out, name)
                    with writing(len(m), p.name) as wbar:
                        written.append((p, write_table(message_rows(decoded, name), p, wbar if wbar.enabled else None),
                                        "frames of " + name))
        elif args.resample_s is not None:
            rows = int(decoded.duration_s / args.resample_s) + 1
            if rows > MAX_RESAMPLED_ROWS:
                raise CliError(f"--resample-s {args.resample_s:g} over the log's {decoded.duration_s:.3f} s is {rows:,} "
                               f"rows (at most {MAX_RESAMPLED_ROWS:,}): use a longer step")
            table = resampled_rows(decoded, args.resample_s)
            with writing(rows, out.name) as wbar:
                written.append((out, write_table(table, out, wbar if wbar.enabled else None),
                                f"one row per {args.resample_s:g} s, zero-order hold"))
        else:
            with writing(decoded.frames_read, out.name) as wbar:
                written.append((out, write_table(frame_rows(decoded), out, wbar if wbar.enabled else None),
                                "one row per frame"))
    if args.json:
        doc = decoded.summary()
        doc["written"] = [{"file": str(p), "rows": n} for p, n, _ in written]
        print(json.dumps(doc, indent=2))
    elif not args.quiet:
        print(summary_text(decoded))
        for p, n, what in written:
            print(f"wrote {p}: {n} rows ({what})")
    if decoded.problem:
        print(f"ehs-hil decode: warning: {decoded.path}: {decoded.problem}", file=sys.stderr)
        return 1
    return 0


def _decode_other_link(args: argparse.Namespace, out: Path | None, messages) -> int | None:
    """A log whose sidecar names link dbcmap (decoded with the mapping it names,
    ehs_hil.links.dbcmap_log) or link canopen (with the DBC generated from the axis file it
    names, ehs_hil.logs.canopen_log): one row per frame; None for any other log."""
    from ..links.dbcmap_config import MappingError
    from ..logs.sidecar import read_sidecar

    try:
        side = read_sidecar(args.log)
    except LogError:
        return None  # reported by the ordinary path
    link = side.link if side is not None else None
    if link == "dbcmap":
        from ..links.dbcmap_log import decode_mapped_log as decode_log_of_link

        how, rows_are = "with the mapping its sidecar names", "SI quantities of the mapping"
        side_arg = side.doc  # the mapped-log reader takes the JSON document
    elif link == "canopen":
        from ..logs.canopen_log import decode_canopen_log as decode_log_of_link

        how, rows_are = "with the DBC generated from its axis file", "the generated DBC's signals"
        side_arg = side
    else:
        return None
    if args.dbc or args.split or args.resample_s is not None or messages or (out and out.suffix.lower() != ".csv"):
        raise CliError(f"a log of link {link} is decoded {how}: -o OUT.csv and --json only (no --dbc, --messages, "
                       f"--split, --resample-s or parquet yet)")
    try:
        log = decode_log_of_link(args.log, side_arg)
    except (MappingError, LogError, OSError) as exc:
        raise CliError(str(exc)) from None
    if out is not None:
        with out.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(log.columns)
            w.writerows(log.rows)
    if args.json:
        doc = log.summary()
        doc["written"] = [] if out is None else [{"file": str(out), "rows": len(log.rows)}]
        print(json.dumps(doc, indent=2))
    elif not args.quiet:
        print(log.summary_text())
        if out is not None:
            print(f"wrote {out}: {len(log.rows)} rows (one row per frame, {rows_are})")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "decode",
        help="decode a CAN log (candump .log, .asc, .blf, .csv, .trc, .mf4) into signals with E2E checks",
        description=(
            "Read a CAN log with python-can (format by extension) and decode every frame with the DBC: "
            "physical values of every signal and, per frame, what an E2E receiver would have judged "
            "(CRC, alive counter). Prints a summary (frames per message, E2E violations by kind, unknown "
            "IDs, duration). With -o, writes one row per frame (all messages in one table, a column per "
            "signal named Message.Signal), or with --resample-s one row per time step (zero-order hold of "
            "accepted frames), or with --split one dense table per message."
        ),
        epilog="Columns and formats: docs/logs.md. Exit status 1: the log was cut (partial data written).",
    )
    p.add_argument("log", metavar="LOG", help="log file (.log .asc .blf .csv .trc .mf4, text formats also .gz)")
    p.add_argument("--dbc", metavar="FILE", help="DBC file (default: dbc/ehs_hil.dbc); must hold the ehs-hil messages")
    p.add_argument("-o", "--out", metavar="OUT.csv", help="output table: .csv or .parquet (pyarrow)")
    p.add_argument("--resample-s", type=float, metavar="DT",
                   help="one row per DT seconds from the first frame (zero-order hold) instead of one per frame")
    p.add_argument("--messages", action="append", metavar="NAMES",
                   help="comma-separated message names to decode (default: all); repeatable")
    p.add_argument("--split", action="store_true", help="one file per message: OUT.<Message>.csv")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="print nothing but warnings and errors, and no progress bar (there is none when stderr is no "
                        "terminal)")
    p.set_defaults(func=_cmd)
