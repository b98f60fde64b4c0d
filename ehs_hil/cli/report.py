"""`ehs-hil report`: the paper's claims side by side with our runs.

    ehs-hil report                         # simulate step and ramp x 3 controllers into out/report
    ehs-hil report out/a.json out/b.json   # use existing results (simulate now, CAN `run` later)

Argument parsing only: the work is ehs_hil.report.build (`build_report`,
`simulate_default_runs`) and ehs_hil.logs.decode (`result_from_log`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..report.build import DEFAULT_OUT_DIR, build_report, render_text, simulate_default_runs
from ..report.results import ResultError, read_result
from .main import CliError
from .simulate import add_common_options, build_params, check_period


def _cmd(args: argparse.Namespace) -> int:
    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        raise CliError(f"--out {out_dir} exists and is not a directory")
    if not args.no_plots:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise CliError("plots need matplotlib: pip install ehs-hil[plot] (or pass --no-plots)") from None
    if args.results:  # `ehs-hil identify --log` logs: the fits' report, one directory each
        from ..identify.session import is_identify_log
        from . import identify as _identify

        ident = [p for p in args.results if is_identify_log(p)]
        if ident:
            if len(ident) != len(args.results):
                raise CliError("an identification log cannot be compared with runs: report it on its own "
                               f"({', '.join(ident)})")
            for p in ident:
                d = out_dir if len(ident) == 1 else out_dir / Path(p).stem
                _identify.report_log(p, d, dbc=args.dbc, quiet=args.quiet)
            return 0
    if args.results:
        sim_opts = [o for o, given in (("--params", args.params), ("--realistic-sensors", args.realistic_sensors),
                                       ("--period-s", args.period_s is not None)) if given]
        if sim_opts:
            raise CliError(f"{', '.join(sim_opts)} only apply when report runs the simulations itself (no RESULT files)")
        from ..logs.decode import LogError, is_log_file
        from ..report.from_log import result_from_log

        results = []
        for path in args.results:
            try:
                if is_log_file(path):
                    results.append(result_from_log(path, args.scenario, args.controller, dbc=args.dbc))
                else:
                    results.append(read_result(path))
            except (ResultError, LogError) as exc:
                raise CliError(str(exc)) from None
    else:
        params = build_params(args)
        period_s = check_period(args.period_s if args.period_s is not None else params.loop.period_s)
        extra = {"realistic_sensors": bool(args.realistic_sensors), "params_file": args.params}
        out_dir.mkdir(parents=True, exist_ok=True)
        results = simulate_default_runs(out_dir, params, period_s, extra, quiet=args.quiet)
    report = build_report(results, out_dir, plots=not args.no_plots)
    if not args.quiet:
        print(render_text(report))
        print()
        written = [report["files"]["report_md"], report["files"]["report_json"]]
        if report["files"].get("paper_figures"):
            written.append(report["files"]["paper_figures"])
        n_plots = sum(1 for r in report["runs"] if r.get("plot_file"))
        print(f"wrote {', '.join(written)}" + (f" and {n_plots} run plots" if n_plots else "") + f" in {out_dir}")
        if report.get("removed_stale"):
            gone = report["removed_stale"]
            print(f"removed {len(gone)} files of the previous report in {out_dir}: " + ", ".join(gone[:8])
                  + (f" and {len(gone) - 8} more (report.json: removed_stale)" if len(gone) > 8 else ""))
    for item in report.get("incomplete", []):
        print(f"INCOMPLETE: {item['label']}: {'; '.join(item['reasons'])}")
    if report.get("incomplete") and not args.allow_incomplete:
        from .replay import EXIT_INCOMPLETE

        return EXIT_INCOMPLETE
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report",
        help="compare our runs with the paper's claims: table, paper figures, one plot per run",
        description=(
            "Compare runs with the claims of Cheng & Wang 2011 (Figures 1-4). Without RESULT files, "
            "simulate the step and the ramp with the uncompensated, compensated and PID controllers "
            "first and save them into --out. With RESULT files (from `ehs-hil simulate --json` or a "
            "CAN run) or CAN logs (`--log` of `ehs-hil run`, candump, can.logger, .asc/.blf), use those; scenario and controller come from each file's metadata. Writes "
            "paper_figures.png, one PNG per run, report.md and report.json, and prints the table."
        ),
        epilog="Metric definitions: docs/metrics.md (or `ehs-hil simulate --help`).",
    )
    p.add_argument(
        "results",
        nargs="*",
        metavar="RESULT.json|LOG",
        help="result files or CAN logs (.log .asc .blf .csv .trc; default: run the simulations)",
    )
    p.add_argument("--scenario", default=None, help="for logs without a sidecar JSON: step, ramp or FILE.csv")
    p.add_argument("--controller", default=None, help="for logs without a sidecar JSON: a registered controller (ehs-hil simulate --controller list)")
    p.add_argument("--dbc", default=None, metavar="FILE", help="DBC for decoding logs (default: the project's)")
    p.add_argument("--out", default=DEFAULT_OUT_DIR, metavar="DIR", help=f"output directory (default {DEFAULT_OUT_DIR})")
    add_common_options(p)  # --period-s None = not given: refused with RESULT files, else the file's [loop]
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs (no matplotlib needed)")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="exit 0 when a log is INCOMPLETE (cut, never closed, ends mid-run) instead of 3; the report "
                        "still marks it")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=_cmd)
