"""Reference scenarios: the paper's step and low-speed ramp, or a trajectory from CSV.

A scenario is plain data: a raw setpoint as a function of time and a duration. The
controller's prefilter turns it into a smooth xd; metrics compare the piston with the raw
setpoint (so the prefilter's delay counts against us).
"""

from __future__ import annotations

import bisect
import csv
from dataclasses import dataclass, field
from pathlib import Path

# The paper's "unit step" has no unit; we read it as 1 mm (a typical positioning step for
# a 52 kg axis; its Figures 1-2 settle in 0.04-0.18 s, which a 1 m step could not).
STEP_AMPLITUDE_M = 1e-3
STEP_DURATION_S = 0.5
# The paper's ramp: 0.01 mm/s. 10 s covers 0.1 mm, long enough for several stick-slip
# cycles without compensation.
RAMP_RATE_M_PER_S = 1e-5
RAMP_DURATION_S = 10.0


class ScenarioError(ValueError):
    pass


@dataclass(frozen=True)
class Scenario:
    name: str  # "step", "ramp" or "trajectory"
    duration_s: float
    step_amplitude_m: float = 0.0
    ramp_rate_m_per_s: float = 0.0
    times_s: tuple[float, ...] = field(default=(), repr=False)
    positions_m: tuple[float, ...] = field(default=(), repr=False)
    source: str = ""

    def setpoint(self, t_s: float) -> float:
        """Raw position setpoint at time t (m), relative to the start position."""
        if self.name == "step":
            return self.step_amplitude_m if t_s >= 0.0 else 0.0
        if self.name == "ramp":
            return self.ramp_rate_m_per_s * max(t_s, 0.0)
        ts, xs = self.times_s, self.positions_m
        if t_s <= ts[0]:
            return xs[0]
        if t_s >= ts[-1]:
            return xs[-1]
        i = bisect.bisect_right(ts, t_s)
        t0, t1 = ts[i - 1], ts[i]
        return xs[i - 1] + (xs[i] - xs[i - 1]) * (t_s - t0) / (t1 - t0)

    def describe(self) -> dict:
        d = {"name": self.name, "duration_s": self.duration_s}
        if self.name == "step":
            d["step_amplitude_m"] = self.step_amplitude_m
        elif self.name == "ramp":
            d["ramp_rate_m_per_s"] = self.ramp_rate_m_per_s
        else:
            d["source"] = self.source
            d["points"] = len(self.times_s)
        return d


def step(amplitude_m: float = STEP_AMPLITUDE_M, duration_s: float = STEP_DURATION_S) -> Scenario:
    return Scenario("step", duration_s, step_amplitude_m=amplitude_m)


def ramp(rate_m_per_s: float = RAMP_RATE_M_PER_S, duration_s: float = RAMP_DURATION_S) -> Scenario:
    return Scenario("ramp", duration_s, ramp_rate_m_per_s=rate_m_per_s)


def from_csv(path: str | Path) -> Scenario:
    """Trajectory from a CSV with columns time_s, position_m (header required).

    Times must start at >= 0 and increase strictly; positions are relative to the start.
    """
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except FileNotFoundError:
        raise ScenarioError(f"trajectory file not found: {path}") from None
    if not rows or "time_s" not in rows[0] or "position_m" not in rows[0]:
        raise ScenarioError(f"{path}: needs a header with columns time_s,position_m")
    try:
        ts = tuple(float(r["time_s"]) for r in rows)
        xs = tuple(float(r["position_m"]) for r in rows)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{path}: non-numeric value ({exc})") from None
    if len(ts) < 2 or ts[0] < 0 or any(b <= a for a, b in zip(ts, ts[1:])):
        raise ScenarioError(f"{path}: time_s must start >= 0 and increase strictly, with at least two rows")
    return Scenario("trajectory", ts[-1], times_s=ts, positions_m=xs, source=str(path))


def by_name(name: str, duration_s: float | None = None) -> Scenario:
    """'step', 'ramp' or a path to a CSV file."""
    if name == "step":
        return step() if duration_s is None else step(duration_s=duration_s)
    if name == "ramp":
        return ramp() if duration_s is None else ramp(duration_s=duration_s)
    if name.endswith(".csv") or Path(name).exists():
        sc = from_csv(name)
        if duration_s is not None:
            sc = Scenario(sc.name, duration_s, times_s=sc.times_s, positions_m=sc.positions_m, source=sc.source)
        return sc
    raise ScenarioError(f"unknown scenario {name!r}: use step, ramp or a CSV file (time_s,position_m)")
