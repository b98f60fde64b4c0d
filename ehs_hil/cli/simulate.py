"""`ehs-hil simulate`: one closed-loop run in process (no CAN), metrics, JSON, plot.

    ehs-hil simulate --scenario step --controller compensated --json out/step.json --plot out/step.png
"""

from __future__ import annotations

import argparse
import math
import sys
import textwrap
from pathlib import Path

from ..control.registry import controller_names, describe_controllers
from ..physics.params import SensorParams, SystemParams, load_params
from ..report.build import run_one
from ..report.results import METRIC_DISPLAY, Result, format_metric, save_result
from ..simulation import DEFAULT_PERIOD_S
from .main import CliError

METRICS_HELP = """\
metrics (docs/metrics.md has the exact definitions):
  step (measured against the RAW 1 mm step at t = 0, prefilter delay included):
    rise_time_s           10 % -> 90 % of the step
    time_to_90pct_s       time from the step to 90 %
    overshoot_pct         peak above the step, % of the step
    settling_time_s       last entry into the +-2 % band (null/"not settled" if never)
    steady_state_error_m  mean error over the last 10 % of the record
  ramp (0.01 mm/s):
    stick_slip_events     stop-go cycles of a 100 ms windowed velocity (longer on a
                          coarse encoder; stopped < 25 %, moving > 75 % of the ramp speed)
    rms/max_tracking_error_m  from t = min(1 s, 10 % of the record): break-away excluded
  all scenarios:
    rms_tracking_error_m, max_tracking_error_m  |x - raw setpoint|
    peak_command_v, rms_command_v               valve command
quality (docs/metrics.md): over the last 0.2 s, a limit cycle (error swinging more than
  4 encoder quanta peak-to-peak, or command rms above 50 mV), sustained saturation or
  divergence makes the exit status 3 unless --allow-poor-quality; a NaN/inf stops the run
  with exit status 1 and no metrics.
"""


# Exit status: 0 done and sound, 1 stopped on a NaN/inf, 2 bad input, 3 poor control quality
# (limit cycle, sustained saturation, divergence: ehs_hil.quality) unless --allow-poor-quality.
EXIT_NOT_FINITE = 1
EXIT_POOR_QUALITY = 3


def add_quality_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--allow-poor-quality",
        action="store_true",
        help="exit 0 even when the quality check finds a limit cycle, sustained saturation or divergence "
        "(still named in the summary and the result's 'quality' section; default: exit status 3)",
    )


def add_common_options(p: argparse.ArgumentParser) -> None:
    """Options shared by `simulate` and `report` (the simulation set-up)."""
    p.add_argument(
        "--period-s",
        type=float,
        default=None,
        metavar="S",
        help=f"control period in seconds (default: the parameter file's [loop] period_s, {DEFAULT_PERIOD_S:g} = "
        "1 kHz, a rate a CAN loop can keep)",
    )
    p.add_argument(
        "--params",
        metavar="FILE.toml",
        help="parameter file (TOML, sections cylinder/friction/valve/sensors/controller) overriding the "
        "defaults (the paper's values plus our documented choices, docs/parameters.md)",
    )
    p.add_argument(
        "--realistic-sensors",
        action="store_true",
        help="replace the [sensors] section by SensorParams.realistic(): the quantisation the wire carries "
        "(1 nm, 125 Pa) plus encoder and pressure-sensor noise (seeded)",
    )


def build_params(args: argparse.Namespace) -> SystemParams:
    """SystemParams from --params and --realistic-sensors (ParameterError goes to main)."""
    params = load_params(args.params)
    if args.realistic_sensors:
        params = params.replace(sensors=SensorParams.realistic())
    return params


def build_plant_params(args: argparse.Namespace, params: SystemParams) -> SystemParams | None:
    """The plant's SystemParams: --plant-params over the controller's set (None: the same)."""
    path = getattr(args, "plant_params", None)
    if not path:
        return None
    plant = load_params(path, base=load_params(args.params))
    if args.realistic_sensors:
        plant = plant.replace(sensors=SensorParams.realistic())
    return plant


# simulate keeps every sample of the trace in memory (19 float columns, 152 bytes a sample)
# and steps about 30 000 samples a second on one core (`time ehs-hil simulate --scenario ramp
# --duration-s 100 -q`: 3.5 s for 100 001 samples on a loaded 2-CPU machine): 1e6 samples
# is about 150 MB and half a minute of work, with a progress bar. Beyond that it refuses,
# saying why, instead of running for minutes.
MAX_SIMULATE_SAMPLES = 1_000_000


def check_work(duration_s: float, period_s: float) -> int:
    """The number of samples a simulation of `duration_s` at `period_s` steps; CliError
    above MAX_SIMULATE_SAMPLES."""
    samples = int(round(duration_s / period_s)) + 1
    if samples > MAX_SIMULATE_SAMPLES:
        raise CliError(f"{duration_s:g} s at a period of {period_s:g} s is {samples:,} samples; simulate keeps "
                       f"every sample in memory and does at most {MAX_SIMULATE_SAMPLES:,}: shorten --duration-s or "
                       f"lengthen --period-s")
    return samples


def check_period(period_s: float) -> float:
    """The one period check of every command (ehs_hil.physics.params.check_period_s)."""
    from ..physics.params import check_period_s

    return check_period_s(period_s)


def check_plot_path(opt: str, path: str | None) -> str | None:
    """`path` if matplotlib is installed and can write its extension: checked before any
    work or any file, so a typo (`--plot x.jpgx`) costs nothing and leaves nothing."""
    if not path:
        return path
    try:
        from matplotlib.backend_bases import FigureCanvasBase
    except ImportError:
        raise CliError(f"{opt} {path}: plotting needs matplotlib: pip install 'ehs-hil[plot]'") from None
    kinds = FigureCanvasBase.get_supported_filetypes()
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in kinds:
        shown = ", ".join(f".{k}" for k in ("png", "pdf", "svg", "jpg") if k in kinds)
        raise CliError(f"{opt} {path}: matplotlib cannot write {('.' + suffix) if suffix else 'a file without an extension'}; "
                       f"use {shown} (or another of {', '.join(sorted(kinds))})")
    return path


def check_controller(name: str) -> str:
    if name not in controller_names():
        raise CliError(f"unknown controller {name!r}: choose one of {', '.join(controller_names())} "
                       "(--controller list describes them)")
    return name


def controller_list_text() -> str:
    """`--controller list`: every registered controller with its one-line description."""
    rows = describe_controllers()
    width = max(len(n) for n, _ in rows)
    return "\n".join(f"{n:<{width}}  {d}" for n, d in rows)


def controller_help() -> str:
    return "one of " + ", ".join(controller_names()) + "; 'list' prints each with a one-line description"


def quality_text(quality: dict) -> str:
    """', quality ok' / ', POOR QUALITY: limit cycle (...)' for the summary's first line."""
    if not quality:
        return ""
    if quality.get("ok"):
        return f", quality {quality.get('summary', 'ok')}"
    return f", POOR QUALITY: {quality.get('summary', ', '.join(quality.get('problems', [])))}"


def summary_lines(result: Result) -> list[str]:
    """Short human summary of a result's metrics."""
    sc = result.scenario
    head = f"{result.scenario_name}"
    if result.scenario_name == "step":
        head += f" {format_metric('max_tracking_error_m', sc.get('step_amplitude_m'))}"
    elif result.scenario_name == "ramp":
        head += f" {sc.get('ramp_rate_m_per_s', 0) * 1e3:g} mm/s"
    else:
        head += f" {sc.get('source', '')}"
    head += f", {sc.get('duration_s', 0):g} s, {result.controller} controller, period {result.period_s * 1e3:g} ms"
    if result.extra.get("realistic_sensors"):
        head += ", realistic sensors"
    head += quality_text(result.quality)
    lines = [head]
    width = max((len(n) for n in result.metrics), default=0)
    for name, value in result.metrics.items():
        label = METRIC_DISPLAY.get(name, (name, "", 1.0))[0]
        lines.append(f"  {name:<{width}}  {format_metric(name, value):>14}   {label}")
    return lines


def _cmd(args: argparse.Namespace) -> int:
    from ..scenarios import by_name, check_limits

    if args.controller == "list":
        print(controller_list_text())
        return 0
    if args.scenario is None:
        raise CliError("--scenario is required (step, ramp or FILE.csv)")
    controller = check_controller(args.controller)
    params = build_params(args)  # ParameterError (exit 2) before the period: the period may come from the file
    period_s = check_period(args.period_s if args.period_s is not None else params.loop.period_s)
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise CliError(f"--duration-s must be > 0, got {args.duration_s!r}")
    for opt, path in (("--json", args.json), ("--plot", args.plot)):
        if path and Path(path).is_dir():
            raise CliError(f"{opt} {path} is a directory; give a file name")
    if args.json and not args.json.endswith(".json"):
        raise CliError(f"--json {args.json}: the file name must end in .json (the trace goes next to it as .trace.csv)")
    check_plot_path("--plot", args.plot)
    plant_params = build_plant_params(args, params)
    scenario = check_limits(by_name(args.scenario, args.duration_s), params)
    samples = check_work(scenario.duration_s, period_s)
    extra = {"realistic_sensors": bool(args.realistic_sensors), "params_file": args.params,
             "plant_params_file": args.plant_params}
    from ..progress import Progress
    from ..simulation import SimulationError

    try:
        with Progress(samples, f"{scenario.name} {controller}", quiet=args.quiet, keep=False) as bar:
            result = run_one(scenario, controller, params, period_s, extra, plant_params=plant_params,
                             progress=bar if bar.enabled else None)
    except SimulationError as exc:  # NaN/inf: stopped, no metrics
        print(f"ehs-hil simulate: error: {exc}", file=sys.stderr)
        return EXIT_NOT_FINITE
    except ValueError as exc:  # metrics on a record too short, a bad period for the controller
        raise CliError(str(exc)) from None
    if args.json:
        save_result(result, args.json)
    if args.plot:
        from ..report.plotting import PlottingUnavailable, plot_run

        try:
            plot_run(result, args.plot)
        except PlottingUnavailable as exc:
            raise CliError(str(exc)) from None
    if not args.quiet:
        for line in summary_lines(result):
            print(line)
        if args.json:
            print(f"wrote {args.json} and {result.trace_file}")
        if args.plot:
            print(f"wrote {args.plot}")
    if not result.quality.get("ok", True) and not args.allow_poor_quality:
        if args.quiet:
            print(f"ehs-hil simulate: poor control quality: {result.quality.get('summary')}", file=sys.stderr)
        return EXIT_POOR_QUALITY
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="run one scenario in process (plant + controller, no CAN) and report its metrics",
        description=textwrap.fill(
            "Run one closed-loop scenario in process: the nonlinear cylinder plant with LuGre "
            "friction and one of the controllers, stepped once per control period as a drive "
            "would. Prints the metrics; optionally writes a result JSON (+ trace CSV next to it, "
            "the format `ehs-hil report` reads) and a plot.",
            width=79,
        ),
        epilog=METRICS_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--scenario",
        metavar="step|ramp|FILE.csv",
        help="step: 1 mm step, 0.5 s; ramp: 0.01 mm/s for 10 s; FILE.csv: a trajectory with columns "
        "time_s,position_m (relative to the start position)",
    )
    p.add_argument(
        "--controller",
        default="compensated",
        metavar="NAME",
        help=controller_help() + " (default compensated)",
    )
    add_common_options(p)
    p.add_argument(
        "--plant-params",
        metavar="PLANT.toml",
        help="parameters of the simulated plant where it differs from the controller's model (--params): "
        "read over --params, e.g. [friction] sigma0_n_per_m, [valve] spool_time_constant_s, "
        "[delay] transport_delay_s / jitter_s / jitter_seed, [cylinder] external_load_n",
    )
    add_quality_option(p)
    p.add_argument("--duration-s", type=float, metavar="S", help="override the scenario's duration (seconds)")
    p.add_argument("--json", metavar="OUT.json", help="write the result JSON here and the trace to OUT.trace.csv")
    p.add_argument("--plot", metavar="OUT.png", help="write a plot of every signal (needs matplotlib)")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="print nothing on success, and no progress bar (there is none when stderr is no terminal)")
    p.set_defaults(func=_cmd)


__all__ = ["register", "add_common_options", "add_quality_option", "build_params", "build_plant_params",
           "summary_lines", "quality_text", "EXIT_POOR_QUALITY", "EXIT_NOT_FINITE"]
