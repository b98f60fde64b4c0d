"""Supervision of control quality: limit cycles, sustained saturation, divergence (no I/O).

Metrics (ehs_hil.metrics) say how well a run did; this module says whether the loop was
sound at all, from the signals a controller has (measured position, raw setpoint, valve
command), so the same check serves `simulate` and the bus path `run`. docs/metrics.md
("Quality") states the rules; the thresholds are the module constants below.

Over the final `window_s` (0.2 s) of the record, i.e. after the move has settled:

- limit cycle: the position error x - r, with its straight-line trend removed (a ramp is
  not an oscillation), swings back and forth (at least two reversals, each larger than the
  bound: a slow monotone creep towards the setpoint is not an oscillation) with a
  peak-to-peak above 4 encoder quanta (plus the noise floor, 6 noise standard deviations,
  when the encoder is noisy); or the command, trend removed, has an RMS above 50 mV;
- sustained saturation: the command sits at the valve's limit in more than a quarter of
  the window;
- diverged: the error in the window exceeds 1.5 times the largest excursion the reference
  asks for (and at least 100 quanta);
- off setpoint: the setpoint is held through the window (a step after its move), the
  position is outside the settling band (2 % of the move, at least 4 quanta) over the
  whole window and not closing in (the error's mean magnitude over the last quarter of the
  window is not below 0.7 times that over the first quarter): the loop stopped short of
  the setpoint or walks away from it, which the other checks miss (no oscillation, no
  saturation, less than the divergence bound);
- not finite: any NaN or infinite sample (then nothing else is judged and no metric may be
  reported from the trace).

A record shorter than the window is not judged (`judged: false`, `ok` stays true).

Motion: `stop_go_events` counts stop-go cycles of a ramp with a velocity window long
enough to span several encoder quanta (metrics.stick_slip_window_s), so a position that
toggles between two adjacent codes is never taken for stopping and going; `hunting` is
that sub-quantum dithering (the measured position reverses at least twice in the window
without exceeding the limit-cycle bound), reported, not a failure by itself.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from .metrics import SETTLING_BAND, stick_slip_events, stick_slip_window_s

WINDOW_S = 0.2
LIMIT_CYCLE_PP_QUANTA = 4.0
LIMIT_CYCLE_COMMAND_RMS_V = 0.05
NOISE_PP_SIGMAS = 6.0
SATURATION_FRACTION = 0.25
SATURATION_LEVEL = 0.999  # |u| >= 0.999 * saturation_v counts as saturated
DIVERGENCE_FACTOR = 1.5
DIVERGENCE_MIN_QUANTA = 100.0
DECAY_RATIO = 0.7  # second half of the window below 0.7x the first half's p-p: ringing that dies out
DEFAULT_QUANTUM_M = 1e-9  # the wire's position resolution (docs/protocol.md)

APPROACH_RATIO = 0.7  # off setpoint only when the error is not shrinking by this much over the window

PROBLEMS = ("not_finite", "diverged", "limit_cycle", "sustained_saturation", "off_setpoint")


@dataclass(frozen=True)
class QualityReport:
    """The verdict on one run. `ok` is False when any of `problems` was found."""

    ok: bool
    problems: tuple[str, ...]
    finite: bool
    judged: bool = True  # False: the record is shorter than the window (nothing to judge; ok stays True)
    limit_cycle: bool = False
    sustained_saturation: bool = False
    diverged: bool = False
    off_setpoint: bool = False
    hunting: bool = False
    window_s: float = WINDOW_S
    window_start_s: float = math.nan
    quantum_m: float = DEFAULT_QUANTUM_M
    position_pp_m: float = math.nan
    position_pp_quanta: float = math.nan
    position_pp_limit_m: float = math.nan
    swings: int = 0
    command_rms_v: float = math.nan
    command_rms_limit_v: float = LIMIT_CYCLE_COMMAND_RMS_V
    saturated_fraction: float = math.nan
    max_error_m: float = math.nan
    divergence_limit_m: float = math.nan
    settling_band_m: float = math.nan
    final_error_m: float = math.nan
    stop_go_events: int | None = None
    notes: tuple[str, ...] = field(default=())

    @property
    def stable(self) -> bool:
        """Finite, bounded, no limit cycle and no sustained saturation."""
        return self.finite and not (self.diverged or self.limit_cycle or self.sustained_saturation)

    @property
    def summary(self) -> str:
        """'ok' or the problems, e.g. 'limit_cycle (pp 37 quanta, command rms 0.81 V)'."""
        if self.ok and not self.judged:
            return f"not judged (record shorter than the {self.window_s:g} s window)"
        if self.ok:
            return "ok" + (", hunting" if self.hunting else "") + (", ringing that dies out" if any(
                n.startswith("ringing") for n in self.notes) else "")
        parts = []
        for p in self.problems:
            if p == "limit_cycle" and self.command_rms_v > self.command_rms_limit_v and not self.swings >= 2:
                parts.append(f"limit cycle (command rms {self.command_rms_v:.3g} V)")
            elif p == "limit_cycle":
                parts.append(f"limit cycle (pp {self.position_pp_quanta:.3g} quanta, command rms {self.command_rms_v:.3g} V)")
            elif p == "sustained_saturation":
                parts.append(f"sustained saturation ({100 * self.saturated_fraction:.0f} % of the last {self.window_s:g} s)")
            elif p == "diverged":
                parts.append(f"diverged (|e| {self.max_error_m:.3g} m)")
            elif p == "off_setpoint":
                parts.append(f"off setpoint (error {self.final_error_m:.3g} m at the end, band {self.settling_band_m:.3g} m, "
                             f"not closing in)")
            else:
                parts.append(p.replace("_", " "))
        return "; ".join(parts)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["problems"] = list(self.problems)
        d["notes"] = list(self.notes)
        d["stable"] = self.stable
        d["summary"] = self.summary
        return d


def _detrended(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """y minus its least-squares straight line over t."""
    if y.size < 3:
        return y - y.mean() if y.size else y
    tc = t - t.mean()
    den = float(np.dot(tc, tc))
    slope = float(np.dot(tc, y - y.mean())) / den if den > 0 else 0.0
    return y - y.mean() - slope * tc


def _swings(e: np.ndarray, threshold: float) -> tuple[int, float]:
    """Zig-zag of e: the number of swings larger than `threshold` (a move from a running
    extreme back by more than it) and the largest swing. Monotone creep has no swing;
    an oscillation of peak-to-peak above the threshold has two per period."""
    if e.size < 2:
        return 0, 0.0
    lo = hi = float(e[0])
    direction = 0  # +1 rising from lo, -1 falling from hi
    swings, biggest = 0, 0.0
    for y in e.tolist():
        if direction >= 0:
            if y > hi:
                hi = y
            elif hi - y > threshold:
                swings += 1 if direction else 0
                biggest = max(biggest, hi - lo if direction else hi - y)
                direction, lo = -1, y
                continue
        if direction <= 0:
            if y < lo:
                lo = y
            elif y - lo > threshold:
                swings += 1 if direction else 0
                biggest = max(biggest, hi - lo if direction else y - lo)
                direction, hi = 1, y
    return swings, biggest


def _reversals(x: np.ndarray) -> int:
    """Direction changes of a (quantised) position sequence, ignoring flat stretches."""
    d = np.diff(x)
    d = d[d != 0.0]
    if d.size < 2:
        return 0
    return int(np.count_nonzero(np.sign(d[1:]) != np.sign(d[:-1])))


def assess(
    t_s,
    position_m,
    reference_m,
    command_v,
    *,
    saturation_v: float,
    quantum_m: float = 0.0,
    noise_std_m: float = 0.0,
    ramp_rate_m_per_s: float = 0.0,
    window_s: float = WINDOW_S,
) -> QualityReport:
    """Judge one run from its measured position, raw reference and command (arrays).

    `quantum_m`: the encoder resolution (0 or less than the wire's 1 nm: 1 nm);
    `ramp_rate_m_per_s`: non-zero for a ramp, to count stop-go events.
    """
    t, x, r, u = (np.asarray(a, dtype=float) for a in (t_s, position_m, reference_m, command_v))
    q = max(float(quantum_m), DEFAULT_QUANTUM_M)
    if not (np.isfinite(t).all() and np.isfinite(x).all() and np.isfinite(r).all() and np.isfinite(u).all()):
        return QualityReport(ok=False, problems=("not_finite",), finite=False, quantum_m=q, window_s=window_s)
    dt = float(np.median(np.diff(t))) if t.size > 1 else math.nan
    if t.size < 10 or not (dt > 0) or t[-1] - t[0] < window_s + dt:
        return QualityReport(ok=True, problems=(), finite=True, judged=False, quantum_m=q, window_s=window_s,
                             notes=(f"the record must be longer than the {window_s:g} s window to be judged",))
    sel = t >= t[-1] - window_s + 0.5 * dt
    tw, xw, rw, uw = t[sel], x[sel], r[sel], u[sel]
    e = xw - rw
    e_ac = _detrended(tw, e)
    pp = float(np.ptp(e_ac))
    pp_limit = LIMIT_CYCLE_PP_QUANTA * q + NOISE_PP_SIGMAS * max(0.0, float(noise_std_m))
    # Swings of the error itself, not of its detrended residual: a monotone creep minus its
    # straight line is a U, which would read as two swings (a slow PID still converging).
    swings, _biggest = _swings(e, pp_limit)
    u_ac = _detrended(tw, uw)
    u_rms = float(np.sqrt(np.mean(u_ac * u_ac)))
    sat_frac = float(np.mean(np.abs(uw) >= SATURATION_LEVEL * saturation_v))
    excursion = float(np.max(np.abs(r - x[0])))
    div_limit = max(DIVERGENCE_FACTOR * excursion, DIVERGENCE_MIN_QUANTA * q)
    max_err = float(np.max(np.abs(e)))
    # Sustained, not ringing: an oscillation whose peak-to-peak falls by more than DECAY_RATIO
    # from the first half of the window to the second dies out (a lightly damped loop still
    # settling, reported by the metrics as not settled), which is no limit cycle.
    half = e_ac.size // 2
    pp_first, pp_second = float(np.ptp(e_ac[:half])), float(np.ptp(e_ac[half:]))
    decaying = pp_second < DECAY_RATIO * pp_first
    limit_cycle = (pp > pp_limit and swings >= 2 and not decaying) or u_rms > LIMIT_CYCLE_COMMAND_RMS_V
    saturated = sat_frac > SATURATION_FRACTION
    diverged = max_err > div_limit
    # A held setpoint the position neither reaches nor approaches: not a sound end of a move.
    band = max(SETTLING_BAND * excursion, LIMIT_CYCLE_PP_QUANTA * q)
    quarter = max(1, e.size // 4)
    held = float(np.ptp(rw)) == 0.0 and excursion > 0.0
    off_setpoint = (held and not diverged and float(np.min(np.abs(e))) > band
                    and float(np.mean(np.abs(e[-quarter:]))) >= APPROACH_RATIO * float(np.mean(np.abs(e[:quarter]))))
    hunting = (not limit_cycle) and _reversals(xw) >= 2 and float(np.ptp(xw - rw)) <= pp_limit
    stop_go = None
    if ramp_rate_m_per_s:
        stop_go = stick_slip_events(t, x, ramp_rate_m_per_s, quantum_m=q)
    notes = ((f"ringing that dies out: p-p {pp_first:.3g} m then {pp_second:.3g} m over the two halves of the "
              f"window (not a limit cycle)",) if pp > pp_limit and swings >= 2 and decaying else ())
    problems = tuple(
        name for name, flag in (("diverged", diverged), ("limit_cycle", limit_cycle), ("sustained_saturation", saturated),
                                ("off_setpoint", off_setpoint)) if flag
    )
    return QualityReport(
        ok=not problems,
        problems=problems,
        finite=True,
        limit_cycle=limit_cycle,
        sustained_saturation=saturated,
        diverged=diverged,
        off_setpoint=off_setpoint,
        hunting=hunting,
        window_s=window_s,
        window_start_s=float(tw[0]),
        quantum_m=q,
        position_pp_m=pp,
        position_pp_quanta=pp / q,
        position_pp_limit_m=pp_limit,
        swings=swings,
        command_rms_v=u_rms,
        saturated_fraction=sat_frac,
        max_error_m=max_err,
        divergence_limit_m=div_limit,
        settling_band_m=band,
        final_error_m=float(e[-1]),
        stop_go_events=stop_go,
        notes=notes,
    )


def not_finite_report(reason: str, quantum_m: float = 0.0) -> QualityReport:
    """The report of a run stopped because a value turned NaN or infinite."""
    return QualityReport(ok=False, problems=("not_finite",), finite=False,
                         quantum_m=max(float(quantum_m), DEFAULT_QUANTUM_M), notes=(reason,))


def assess_trace(trace: dict, scenario: dict, *, saturation_v: float, quantum_m: float = 0.0,
                 noise_std_m: float = 0.0, position_field: str = "position_m") -> QualityReport:
    """`assess` over a result trace (columns time_s, setpoint_m, command_v and the position)."""
    rate = float(scenario.get("ramp_rate_m_per_s") or 0.0) if scenario.get("name") == "ramp" else 0.0
    return assess(trace["time_s"], trace[position_field], trace["setpoint_m"], trace["command_v"],
                  saturation_v=saturation_v, quantum_m=quantum_m, noise_std_m=noise_std_m, ramp_rate_m_per_s=rate)
