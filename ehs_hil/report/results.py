"""Run-result files: one metrics JSON plus one trace CSV next to it.

The same format serves `ehs-hil simulate` (kind "simulate") and the CAN loop `ehs-hil run`
(kind "run"), so `ehs-hil report` and the plots never care where a run came from.
docs/metrics.md describes every field.

    write_result("out/step.json", kind="simulate", scenario=sc.describe(), controller="pid",
                 period_s=1e-3, params=p.to_dict(), metrics=res.metrics, trace=res.trace)
    r = read_result("out/step.json")       # Result: metadata + trace as numpy arrays
    r.trace["position_m"], r.metrics["overshoot_pct"]

`out/step.json` holds the metadata and metrics (strict JSON: NaN and inf are written as
null and read back as NaN); `out/step.trace.csv` holds the trace, one header line of
column names, then one row per control period. Floats are written with Python's shortest
round-trip repr, so a trace reads back bit for bit.

Pure apart from the two functions that name a file. No printing.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..metrics import json_safe
from ..provenance import library_versions, utc_now_iso

SCHEMA = "ehs-hil/result/1"
RESULT_KINDS = ("simulate", "run")
TRACE_SUFFIX = ".trace.csv"
# Fields every result JSON must have (trace_file, versions, created_utc and extra may be
# absent in hand-made files; read_result fills defaults).
_REQUIRED = ("schema", "kind", "scenario", "controller", "period_s", "metrics")


class ResultError(ValueError):
    """A result file is missing, unreadable or not in the ehs-hil/result/1 format."""


@dataclass
class Result:
    """One run: metadata, metrics and the trace (numpy arrays, one entry per control period)."""

    kind: str
    scenario: dict
    controller: str
    period_s: float
    metrics: dict
    params: dict = field(default_factory=dict)
    trace: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    versions: dict = field(default_factory=dict)
    created_utc: str = ""
    extra: dict = field(default_factory=dict)
    quality: dict = field(default_factory=dict)  # ehs_hil.quality.QualityReport.to_dict(); {} if not judged
    schema: str = SCHEMA
    path: Path | None = None  # the JSON this was read from (None if built in memory)
    trace_file: str = ""

    @property
    def scenario_name(self) -> str:
        """'step', 'ramp' or 'trajectory'."""
        return str(self.scenario.get("name", "unknown"))

    @property
    def label(self) -> str:
        """Short name for tables and titles: 'step / compensated'."""
        return f"{self.scenario_name} / {self.controller}"


def trace_path_for(path_json: str | Path) -> Path:
    """`out/step.json` -> `out/step.trace.csv`."""
    p = Path(path_json)
    stem = p.name[: -len(".json")] if p.name.endswith(".json") else p.name
    return p.with_name(stem + TRACE_SUFFIX)


def result_document(
    *,
    kind: str,
    scenario: Mapping[str, Any],
    controller: str,
    period_s: float,
    params: Mapping[str, Any],
    metrics: Mapping[str, Any],
    trace_file: str,
    extra: Mapping[str, Any] | None = None,
    created_utc: str | None = None,
    quality: Mapping[str, Any] | None = None,
) -> dict:
    """The JSON document of a result (pure; json_safe applied)."""
    if kind not in RESULT_KINDS:
        raise ValueError(f"result kind must be one of {RESULT_KINDS}, got {kind!r}")
    doc = {
        "schema": SCHEMA,
        "kind": kind,
        "scenario": dict(scenario),
        "controller": str(controller),
        "period_s": float(period_s),
        "metrics": dict(metrics),
        "params": dict(params),
        "versions": library_versions(),
        "created_utc": created_utc or utc_now_iso(),
        "trace_file": trace_file,
        "extra": dict(extra or {}),
    }
    if quality:
        doc["quality"] = dict(quality)
    return json_safe(doc)


def trace_to_csv(trace: Mapping[str, np.ndarray]) -> str:
    """CSV text: header of column names, one row per sample, shortest round-trip floats."""
    if not trace:
        raise ValueError("a trace needs at least one column")
    names = list(trace)
    for name in names:
        if not name or any(c in name for c in ',\n\r"'):
            raise ValueError(f"trace column name {name!r} cannot be written to CSV")
    cols = [np.asarray(trace[n], dtype=float).ravel() for n in names]
    lengths = {c.size for c in cols}
    if len(lengths) != 1:
        raise ValueError(f"trace columns differ in length: {sorted(lengths)}")
    buf = io.StringIO()
    buf.write(",".join(names) + "\n")
    # float.__repr__ is the shortest string that reads back to the same double.
    for row in zip(*(c.tolist() for c in cols)):
        buf.write(",".join(map(repr, row)) + "\n")
    return buf.getvalue()


def trace_from_csv(text: str, source: str = "<trace>") -> dict[str, np.ndarray]:
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise ResultError(f"{source}: empty trace file (expected a header of column names)")
    names = [n.strip() for n in lines[0].split(",")]
    if len(set(names)) != len(names) or any(not n for n in names):
        raise ResultError(f"{source}: bad header (empty or repeated column names)")
    body = [ln for ln in lines[1:] if ln.strip()]
    if not body:
        return {n: np.empty(0) for n in names}
    try:
        data = np.loadtxt(io.StringIO("\n".join(body)), delimiter=",", dtype=float, ndmin=2)
    except ValueError as exc:
        raise ResultError(f"{source}: not a numeric CSV trace ({exc})") from None
    if data.shape[1] != len(names):
        raise ResultError(f"{source}: {data.shape[1]} values per row but {len(names)} header columns")
    return {n: data[:, i].copy() for i, n in enumerate(names)}


def write_result(
    path_json: str | Path,
    *,
    kind: str,
    scenario: Mapping[str, Any],
    controller: str,
    period_s: float,
    params: Mapping[str, Any],
    metrics: Mapping[str, Any],
    trace: Mapping[str, np.ndarray],
    extra: Mapping[str, Any] | None = None,
    quality: Mapping[str, Any] | None = None,
) -> Path:
    """Write `<stem>.json` (metadata, metrics) and `<stem>.trace.csv`; return the JSON path.

    Parent directories are created. The trace is written first, so a JSON on disk always
    has its trace next to it.
    """
    path_json = Path(path_json)
    trace_path = trace_path_for(path_json)
    doc = result_document(
        kind=kind,
        scenario=scenario,
        controller=controller,
        period_s=period_s,
        params=params,
        metrics=metrics,
        trace_file=trace_path.name,
        extra=extra,
        quality=quality,
    )
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    csv_text = trace_to_csv(trace)
    path_json.parent.mkdir(parents=True, exist_ok=True)
    trace_path.write_text(csv_text)
    path_json.write_text(text)
    return path_json


def _nan_for_none(metrics: dict) -> dict:
    return {k: (math.nan if v is None else v) for k, v in metrics.items()}


def result_from_document(doc: Any, trace: dict[str, np.ndarray] | None = None, source: str = "<result>") -> Result:
    """Validate a parsed JSON document and build a Result (pure)."""
    if not isinstance(doc, dict):
        raise ResultError(f"{source}: not an ehs-hil result (top level is not a JSON object)")
    missing = [k for k in _REQUIRED if k not in doc]
    if missing:
        raise ResultError(f"{source}: not an ehs-hil result (missing {', '.join(missing)})")
    if doc["schema"] != SCHEMA:
        raise ResultError(f"{source}: unsupported schema {doc['schema']!r} (this version reads {SCHEMA!r})")
    if doc["kind"] not in RESULT_KINDS:
        raise ResultError(f"{source}: kind must be one of {', '.join(RESULT_KINDS)}, got {doc['kind']!r}")
    if not isinstance(doc["scenario"], dict) or "name" not in doc["scenario"]:
        raise ResultError(f"{source}: 'scenario' must be an object with a 'name'")
    if not isinstance(doc["metrics"], dict):
        raise ResultError(f"{source}: 'metrics' must be an object")
    bad = [k for k, v in doc["metrics"].items() if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)))]
    if bad:
        raise ResultError(f"{source}: non-numeric metric(s) {', '.join(bad)}")
    period = doc["period_s"]
    if isinstance(period, bool) or not isinstance(period, (int, float)) or not period > 0:
        raise ResultError(f"{source}: period_s must be a number > 0, got {period!r}")
    for key in ("params", "versions", "extra", "quality"):
        if doc.get(key) is not None and not isinstance(doc[key], dict):
            raise ResultError(f"{source}: {key!r} must be an object")
    return Result(
        kind=doc["kind"],
        scenario=dict(doc["scenario"]),
        controller=str(doc["controller"]),
        period_s=float(period),
        metrics=_nan_for_none(doc["metrics"]),
        params=dict(doc.get("params") or {}),
        trace=trace or {},
        versions=dict(doc.get("versions") or {}),
        created_utc=str(doc.get("created_utc") or ""),
        extra=dict(doc.get("extra") or {}),
        quality=dict(doc.get("quality") or {}),
        schema=doc["schema"],
        trace_file=str(doc.get("trace_file") or ""),
    )


def read_result(path_json: str | Path, *, with_trace: bool = True) -> Result:
    """Read a result JSON and its trace CSV. Raises ResultError with the file and the problem.

    Metrics written as null (NaN, e.g. a step that never settled) read back as NaN.
    """
    path_json = Path(path_json)
    try:
        text = path_json.read_text()
    except FileNotFoundError:
        raise ResultError(f"result file not found: {path_json}") from None
    except IsADirectoryError:
        raise ResultError(f"{path_json} is a directory, not a result JSON") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ResultError(f"cannot read result file {path_json}: {exc}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ResultError(f"{path_json}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    res = result_from_document(doc, source=str(path_json))
    res.path = path_json
    if with_trace:
        # The trace sits next to the JSON; a relative trace_file is relative to the JSON.
        tp = path_json.parent / res.trace_file if res.trace_file else trace_path_for(path_json)
        try:
            trace_text = tp.read_text()
        except FileNotFoundError:
            raise ResultError(f"{path_json}: trace file not found: {tp}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ResultError(f"{path_json}: cannot read trace file {tp}: {exc}") from None
        res.trace = trace_from_csv(trace_text, source=str(tp))
    return res


def from_simulation(sim: Any, params: Any, extra: Mapping[str, Any] | None = None) -> Result:
    """A Result in memory from an ehs_hil.simulation.SimulationResult and its SystemParams."""
    return Result(
        kind="simulate",
        scenario=sim.scenario.describe(),
        controller=sim.controller,
        period_s=float(sim.period_s),
        metrics=dict(sim.metrics),
        params=params.to_dict() if hasattr(params, "to_dict") else dict(params),
        trace={k: np.asarray(v, dtype=float) for k, v in sim.trace.items()},
        versions=library_versions(),
        created_utc=utc_now_iso(),
        extra=dict(extra or {}),
        quality=dict(getattr(sim, "quality", None) or {}),
    )


def save_result(result: Result, path_json: str | Path) -> Path:
    """write_result for a Result object; sets result.path and result.trace_file."""
    out = write_result(
        path_json,
        kind=result.kind,
        scenario=result.scenario,
        controller=result.controller,
        period_s=result.period_s,
        params=result.params,
        metrics=result.metrics,
        trace=result.trace,
        extra=result.extra,
        quality=result.quality,
    )
    result.path = out
    result.trace_file = trace_path_for(out).name
    return out


# --- presentation of metric values (shared by `simulate` and `report`) -----------------

# What a CAN run's controller sees at least: the wire's resolution (docs/protocol.md).
WIRE_QUANTISATION = {"position_m": 1e-9, "p1_p2_pa": 125.0, "ps_pa": 500.0, "valve_command_v": 1e-8}


def effective_sensors(result: "Result") -> dict[str, float]:
    """The sensor resolution and noise the controller of `result` saw: its parameters'
    `sensors`, and for a CAN run (kind "run", from its JSON or from its log) at least the
    wire's resolution. Zero where the result says nothing."""
    s = result.params.get("sensors") if isinstance(result.params, dict) else None
    s = s if isinstance(s, dict) else {}

    def num(key: str) -> float:
        v = s.get(key)
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else 0.0

    out = {k: num(k) for k in ("position_quantum_m", "pressure_quantum_pa", "position_noise_std_m",
                               "pressure_noise_std_pa")}
    if result.kind == "run":
        wire = result.extra.get("wire_quantisation") if isinstance(result.extra.get("wire_quantisation"), dict) \
            else WIRE_QUANTISATION
        out["position_quantum_m"] = max(out["position_quantum_m"], float(wire.get("position_m") or 0.0))
        out["pressure_quantum_pa"] = max(out["pressure_quantum_pa"], float(wire.get("p1_p2_pa") or 0.0))
    return out


def _si(value: float, unit: str) -> str:
    for factor, prefix in ((1e-9, "n"), (1e-6, "µ"), (1e-3, "m"), (1.0, ""), (1e3, "k"), (1e6, "M")):
        if abs(value) < 1000 * factor:
            return f"{value / factor:.3g} {prefix}{unit}"
    return f"{value:.3g} {unit}"


def sensor_label(result: "Result") -> str:
    """What the sensors were, from the result itself: 'ideal sensors', or their steps and
    noise, e.g. 'sensors: steps 1 nm, 125 Pa; no noise' (a CAN run always has the wire's steps)."""
    e = effective_sensors(result)
    if not any(e.values()):
        return "ideal sensors"
    steps = (f"steps {_si(e['position_quantum_m'], 'm')}, {_si(e['pressure_quantum_pa'], 'Pa')}"
             if e["position_quantum_m"] or e["pressure_quantum_pa"] else "no quantisation")
    noise = (f"noise σ {_si(e['position_noise_std_m'], 'm')}, {_si(e['pressure_noise_std_pa'], 'Pa')}"
             if e["position_noise_std_m"] or e["pressure_noise_std_pa"] else "no noise")
    return f"sensors: {steps}; {noise}"


def derived_metrics(result: "Result") -> dict[str, float]:
    """Metrics the report adds from the trace (pure): the step's tracking error against the
    prefiltered reference x_d the controller was asked to follow (RMS and max |x - x_d|).
    Against the raw step both are dominated by the step itself (the max is the step size
    for every controller); against x_d they say how well each law tracks. Empty where the
    trace has no reference_m."""
    x, ref = result.trace.get("position_m"), result.trace.get("reference_m")
    if x is None or ref is None:
        return {}
    x, ref = np.asarray(x, dtype=float), np.asarray(ref, dtype=float)
    ok = np.isfinite(x) & np.isfinite(ref)
    if not np.any(ok):
        return {}
    e = x[ok] - ref[ok]
    return {"rms_error_vs_reference_m": float(np.sqrt(np.mean(e * e))),
            "max_error_vs_reference_m": float(np.max(np.abs(e)))}


# One display unit per quantity and scenario, whatever the values: tables and titles of
# different reports compare without reading the unit again (a ramp's valve command is
# from tens of µV (ideal sensors) to tens of mV (noisy ones), a step's volts).
COMMAND_UNIT = {"step": "V", "ramp": "mV", "trajectory": "V"}


def metric_unit(scenario: str, metric: str) -> tuple[str, float]:
    """(display unit, factor from SI) of a metric in a scenario; fixed, never value-dependent."""
    _label, unit, factor = METRIC_DISPLAY.get(metric, (metric, "", 1.0))
    if unit == "V":
        unit = COMMAND_UNIT.get(scenario, "V")
        factor = VOLT_FACTORS[unit]
    return unit, factor


# metric name -> (human label, display unit, factor from SI to the display unit)
METRIC_DISPLAY: dict[str, tuple[str, str, float]] = {
    "rms_error_vs_reference_m": ("RMS tracking error (vs prefiltered reference x_d)", "µm", 1e6),
    "max_error_vs_reference_m": ("max tracking error (vs prefiltered reference x_d)", "µm", 1e6),
    "settling_time_s": ("settling time (2 %)", "s", 1.0),
    "overshoot_pct": ("overshoot", "%", 1.0),
    "rise_time_s": ("rise time (10-90 %)", "s", 1.0),
    "time_to_90pct_s": ("time to 90 %", "s", 1.0),
    "steady_state_error_m": ("steady-state error", "µm", 1e6),
    "rms_tracking_error_m": ("RMS tracking error", "µm", 1e6),
    "max_tracking_error_m": ("max tracking error", "µm", 1e6),
    "stick_slip_events": ("stick-slip events", "count", 1.0),
    "peak_command_v": ("peak command (max abs)", "V", 1.0),
    "rms_command_v": ("RMS command", "V", 1.0),
}


def format_number(value: Any, digits: int = 4) -> str:
    """Compact human number: 4 significant digits, 'n/a' for None/NaN."""
    if value is None:
        return "n/a"
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            return "n/a"
        if value == 0:
            return "0"
        return f"{value:.{digits}g}"
    return str(value)


def scale_volts(value_v: float) -> tuple[float, str]:
    """A voltage in V, mV or µV so that a tiny valve command stays readable."""
    a = abs(value_v)
    if a == 0 or a >= 0.1:
        return value_v, "V"
    if a >= 1e-4:
        return value_v * 1e3, "mV"
    if a >= 1e-7:
        return value_v * 1e6, "µV"
    return value_v * 1e9, "nV"


VOLT_FACTORS = {"V": 1.0, "mV": 1e3, "µV": 1e6, "nV": 1e9}


def format_metric(name: str, value: Any, scenario: str | None = None) -> str:
    """'0.03 s', '0.3025 µm', '8.076 V', '100.1 µV', 'not settled' for a NaN settling time.
    With `scenario`, in the fixed unit of `metric_unit` (reports and plots); without, a
    voltage picks V, mV or µV by its size (one run's summary)."""
    _label, unit, factor = METRIC_DISPLAY.get(name, (name, "", 1.0))
    if scenario is not None:
        unit, factor = metric_unit(scenario, name)
    if value is None or (isinstance(value, (float, np.floating)) and not math.isfinite(value)):
        return "not settled" if name == "settling_time_s" else "n/a"
    if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
        if unit == "V" and scenario is None:
            value, unit = scale_volts(float(value))
        elif factor != 1.0:
            value = float(value) * factor
    text = format_number(value)
    return text if unit in ("", "count") else f"{text} {unit}"
