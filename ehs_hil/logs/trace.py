"""A run's trace rebuilt from a decoded log, as the controller session saw it.

    trace = trace_from_log(log, scenario=step())     # TRACE_FIELDS names, plus extras
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from ..physics.params import DEFAULT_PERIOD_S
from ..links.pairing import SamplePairer
from ..protocol.cia408 import Command, control_word
from ..protocol.messages import DIAG_SAMPLE_INDEX_MODULO, SAMPLE_INDEX_MODULO, DriveState
from .decode import NAN, DecodedLog, LogError, MessageLog

__all__ = ["LogTrace", "TRACE_FROM_LOG", "TRACE_EXTRA", "trace_from_log"]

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
_SAMPLE_MODULO = SAMPLE_INDEX_MODULO
_DIAG_MODULO = DIAG_SAMPLE_INDEX_MODULO
_ACTIVE_WORD = control_word(Command.ENABLE_ACTIVE)
_ACTIVE_STATE = int(DriveState.ACTIVE)
_REJECTED_PRESSURE = "PressureFeedback (rejected)"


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
    """(frame, message, row) of the accepted frames of `names`, in log order, and the
    rejected PressureFeedback frames as `_REJECTED_PRESSURE` (they drop a waiting
    PositionFeedback, as in the link)."""
    iters = [_accepted_iter(decoded.messages[n]) for n in names if n in decoded.messages]
    iters.append(_rejected_iter(decoded.messages["PressureFeedback"], _REJECTED_PRESSURE))
    return heapq.merge(*iters)


def _accepted_iter(m: MessageLog) -> Iterator[tuple[int, str, int]]:
    fr, acc, name = m.columns["frame"], m.columns["accepted"], m.name
    return ((fr[i], name, i) for i in range(len(fr)) if acc[i] == 1.0)


def _rejected_iter(m: MessageLog, name: str) -> Iterator[tuple[int, str, int]]:
    fr, acc = m.columns["frame"], m.columns["accepted"]
    return ((fr[i], name, i) for i in range(len(fr)) if acc[i] != 1.0)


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
        period_s = decoded.cycle_times_s.get("PositionFeedback") or DEFAULT_PERIOD_S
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
    pairer: SamplePairer[int, int] = SamplePairer(_SAMPLE_MODULO)  # the link's pairing, on row numbers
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
            pairer.position(i)
        elif name == "PressureFeedback":
            paired = pairer.pressure(i)
            if paired is None:
                continue
            p = paired.position
            idx = int(pos_i[p])
            if pairer.advance(idx, count_lost=running) is None:
                continue  # stale: the drive's re-send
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
        elif name == _REJECTED_PRESSURE:
            pairer.pressure_rejected()  # the sample is not received (link ehs)
        elif name == "DriveStatus":
            status_frames += 1
            session = st["SessionId"][i] if "SessionId" in st else 0
            if not running and session != last_session:
                # a new session (the drive reset: SampleIndex starts again), as ControllerSession
                last_session = session
                pairer.reset()
            drive_state = st["DriveState"][i]
            valve_actual = st["ValveActual"][i]
            if status_frames > 1 and int(drive_state) == _ACTIVE_STATE:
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
    counters["stale_samples"] = pairer.stale_samples
    counters["lost_samples"] = pairer.lost_samples
    counters["unpaired_frames"] = pairer.unpaired_frames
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


def _first_sample_index(decoded: DecodedLog) -> int | None:
    m = decoded.messages.get("PositionFeedback")
    if m is None:
        return None
    for i in m.accepted_rows():
        return int(m.columns["SampleIndex"][i])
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

