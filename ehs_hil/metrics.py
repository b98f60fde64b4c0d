"""Step and ramp metrics from time series (numpy, no I/O).

The same functions serve the in-process simulation, CAN runs and decoded logs. Field names
are a contract (docs/metrics.md): JSON outputs of `simulate`, `run` and `report` use them.

Step metrics compare the piston position with the RAW step issued at t = 0, so the
reference prefilter's delay counts against the controller.
"""

from __future__ import annotations

import math

import numpy as np

SETTLING_BAND = 0.02  # 2 % settling
STICK_FRACTION = 0.25  # "stopped" below 25 % of the ramp speed
GO_FRACTION = 0.75  # "moving" above 75 % of it (hysteresis between the two)
VELOCITY_WINDOW_S = 0.1  # stick-slip velocity from a 100 ms position difference (see stick_slip_events)
QUANTA_PER_WINDOW = 8.0  # a coarse encoder lengthens that window to span 8 quanta (stick_slip_window_s)


def _as_arrays(*arrays):
    return [np.asarray(a, dtype=float) for a in arrays]


def step_metrics(t_s, position_m, amplitude_m: float, t_step_s: float = 0.0, start_m: float = 0.0) -> dict:
    """Rise time (10-90 %), overshoot (%), 2 % settling time, steady-state error.

    Times are measured from the raw step at t_step_s. The steady-state error is the mean
    error over the last 10 % of the record (at least 5 samples).
    """
    t, x = _as_arrays(t_s, position_m)
    if t.size < 10 or amplitude_m == 0:
        raise ValueError("step metrics need at least 10 samples and a non-zero amplitude")
    sel = t >= t_step_s
    t, y = t[sel] - t_step_s, (x[sel] - start_m) / amplitude_m  # normalised response
    i10 = np.flatnonzero(y >= 0.1)
    i90 = np.flatnonzero(y >= 0.9)
    rise = float(t[i90[0]] - t[i10[0]]) if i10.size and i90.size else math.nan
    t90 = float(t[i90[0]]) if i90.size else math.nan
    overshoot = max(0.0, float(np.max(y) - 1.0)) * 100.0
    outside = np.flatnonzero(np.abs(y - 1.0) > SETTLING_BAND)
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == y.size - 1:
        settling = math.nan  # never settled within the record
    else:
        settling = float(t[outside[-1] + 1])
    tail = max(5, y.size // 10)
    sse = float(np.mean(y[-tail:] - 1.0)) * amplitude_m
    return {
        "rise_time_s": rise,
        "time_to_90pct_s": t90,
        "overshoot_pct": overshoot,
        "settling_time_s": settling,
        "steady_state_error_m": sse,
    }


def tracking_metrics(t_s, position_m, reference_m, t_from_s: float = 0.0) -> dict:
    """RMS and max |x - r| against the raw reference, from t_from_s on."""
    t, x, r = _as_arrays(t_s, position_m, reference_m)
    sel = t >= t_from_s
    e = x[sel] - r[sel]
    return {
        "rms_tracking_error_m": float(np.sqrt(np.mean(e * e))) if e.size else math.nan,
        "max_tracking_error_m": float(np.max(np.abs(e))) if e.size else math.nan,
    }


def window_velocity(t_s, position_m, window_s: float = VELOCITY_WINDOW_S) -> np.ndarray:
    """Velocity from a centred position difference over window_s (robust to 1 nm steps)."""
    t, x = _as_arrays(t_s, position_m)
    if t.size < 3:
        return np.zeros_like(t)
    dt = float(np.median(np.diff(t)))
    half = max(1, int(round(0.5 * window_s / dt)))
    v = np.zeros_like(x)
    if x.size > 2 * half:
        v[half:-half] = (x[2 * half :] - x[: -2 * half]) / (t[2 * half :] - t[: -2 * half])
        v[:half] = v[half]
        v[-half:] = v[-half - 1]
    return v


def stick_slip_window_s(ramp_rate_m_per_s: float, quantum_m: float = 0.0) -> float:
    """Velocity window of the stop-go counter: VELOCITY_WINDOW_S, or longer when the
    encoder is coarse, so that the window spans QUANTA_PER_WINDOW quanta of the ramp.

    A quantised position read over a window W has a velocity error of up to q/W; with
    W >= 8 q/|rate| that is at most 1/8 of the ramp speed, below the stop threshold (1/4),
    so sub-quantum hunting (a position toggling between two codes) never reads as a
    stop followed by a go, while a real stop still does.
    """
    if quantum_m > 0.0 and ramp_rate_m_per_s:
        return max(VELOCITY_WINDOW_S, QUANTA_PER_WINDOW * quantum_m / abs(ramp_rate_m_per_s))
    return VELOCITY_WINDOW_S


def stick_slip_events(
    t_s,
    position_m,
    ramp_rate_m_per_s: float,
    t_from_s: float = 0.0,
    window_s: float | None = None,
    quantum_m: float = 0.0,
) -> int:
    """Stop-go count during a ramp: times the piston starts moving again after a stop.

    Stopped: |v| below STICK_FRACTION of the ramp speed; moving again: above GO_FRACTION
    (hysteresis, so noise around one threshold does not count). The initial break-away
    from rest is not an event; each later stop followed by a go is one. The velocity is a
    windowed difference (window_s; default `stick_slip_window_s(rate, quantum_m)`).
    """
    t, x = _as_arrays(t_s, position_m)
    if window_s is None:
        window_s = stick_slip_window_s(ramp_rate_m_per_s, quantum_m)
    v = window_velocity(t, x, window_s)
    sel = t >= t_from_s
    speed = np.abs(v[sel])
    lo, hi = STICK_FRACTION * abs(ramp_rate_m_per_s), GO_FRACTION * abs(ramp_rate_m_per_s)
    moving_seen = False
    stopped = False
    events = 0
    for s in speed:
        if s > hi:
            if stopped and moving_seen:
                events += 1
            moving_seen = True
            stopped = False
        elif s < lo and moving_seen:
            stopped = True
    return events


def command_metrics(command_v) -> dict:
    (u,) = _as_arrays(command_v)
    return {
        "peak_command_v": float(np.max(np.abs(u))) if u.size else math.nan,
        "rms_command_v": float(np.sqrt(np.mean(u * u))) if u.size else math.nan,
    }


def scenario_metrics(scenario, t_s, position_m, reference_m, command_v, quantum_m: float = 0.0) -> dict:
    """All metrics that apply to a scenario (step, ramp or trajectory).

    `quantum_m`: the resolution of `position_m` when it is a quantised measurement (sizes
    the stop-go counter's window); 0 for a true position. A non-finite sample anywhere
    raises ValueError: metrics are never computed from a broken trace.
    """
    for name, arr in (("time", t_s), ("position", position_m), ("reference", reference_m), ("command", command_v)):
        if not np.isfinite(np.asarray(arr, dtype=float)).all():
            raise ValueError(f"non-finite {name} samples in the trace: no metrics")
    out: dict = {}
    if scenario.name == "step":
        out.update(step_metrics(t_s, position_m, scenario.step_amplitude_m))
        out.update(tracking_metrics(t_s, position_m, reference_m))
    elif scenario.name == "ramp":
        t = np.asarray(t_s, dtype=float)
        # Skip the first second: the break-away transient is not tracking.
        out.update(tracking_metrics(t_s, position_m, reference_m, t_from_s=min(1.0, 0.1 * float(t[-1]))))
        out["stick_slip_events"] = stick_slip_events(t_s, position_m, scenario.ramp_rate_m_per_s, t_from_s=0.0,
                                                     quantum_m=quantum_m)
    else:
        out.update(tracking_metrics(t_s, position_m, reference_m))
    out.update(command_metrics(command_v))
    return out


def json_safe(d):
    """NaN/inf to None so the JSON stays strict."""
    if isinstance(d, dict):
        return {k: json_safe(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [json_safe(v) for v in d]
    if isinstance(d, float) and not math.isfinite(d):
        return None
    if isinstance(d, (np.floating,)):
        return json_safe(float(d))
    if isinstance(d, (np.integer,)):
        return int(d)
    return d
