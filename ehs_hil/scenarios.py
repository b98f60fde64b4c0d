"""Reference scenarios: the paper's step and low-speed ramp, or a trajectory from CSV.

A scenario is plain data: a raw setpoint as a function of time and a duration. The
controller's prefilter turns it into a smooth xd; metrics compare the piston with the raw
setpoint (so the prefilter's delay counts against us).
"""

from __future__ import annotations

import bisect
import csv
import math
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
    lines: tuple[int, ...] = field(default=(), repr=False, compare=False)  # CSV line of each point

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

    Every row must have exactly those columns, with finite numbers; times start at >= 0
    and increase strictly; positions are relative to the start. Errors name the file and
    the line (the header is line 1). `check_limits` checks the stroke and the speed.
    """
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            lines = list(csv.reader(fh))
    except FileNotFoundError:
        raise ScenarioError(f"trajectory file not found: {path}") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not a text CSV file") from None
    except csv.Error as exc:
        raise ScenarioError(f"{path}: not a CSV file ({exc})") from None
    numbered = [(i, row) for i, row in enumerate(lines, start=1) if row and any(c.strip() for c in row)]
    if not numbered:
        raise ScenarioError(f"{path}: empty; needs a header with columns time_s,position_m")
    header_line, header = numbered[0]
    header = [h.strip() for h in header]
    if "time_s" not in header or "position_m" not in header:
        raise ScenarioError(f"{path}: needs a header with columns time_s,position_m (line {header_line} is "
                            f"{','.join(header)!r})")
    it, ix = header.index("time_s"), header.index("position_m")
    ts: list[float] = []
    xs: list[float] = []
    at: list[int] = []
    for line, row in numbered[1:]:
        if len(row) != len(header):
            raise ScenarioError(f"{path}, line {line}: {len(row)} column(s), the header has {len(header)} "
                                f"({','.join(header)}): a ragged row")
        values = []
        for col, name in ((it, "time_s"), (ix, "position_m")):
            text = row[col].strip()
            try:
                value = float(text)
            except ValueError:
                raise ScenarioError(f"{path}, line {line}: {name} {text!r} is not a number") from None
            if not math.isfinite(value):
                raise ScenarioError(f"{path}, line {line}: {name} must be a finite number, got {text!r}")
            values.append(value)
        t, x = values
        if not ts and t < 0:
            raise ScenarioError(f"{path}, line {line}: time_s must start at >= 0, got {t!r}")
        if ts and t <= ts[-1]:
            raise ScenarioError(f"{path}, line {line}: time_s must increase strictly ({t!r} after {ts[-1]!r})")
        ts.append(t)
        xs.append(x)
        at.append(line)
    if len(ts) < 2:
        raise ScenarioError(f"{path}: needs at least two rows of time_s,position_m, has {len(ts)}")
    return Scenario("trajectory", ts[-1], times_s=tuple(ts), positions_m=tuple(xs), source=str(path), lines=tuple(at))


def piston_speed_limits_m_per_s(params) -> tuple[float, float]:
    """(extending, retracting): the fastest the piston can possibly move, with no load and
    no friction: the valve fully open (saturation) across the whole supply-to-tank drop,
    Q = c u_sat sqrt(ps - pt) (the orifice law, docs/equations.md), over the cap area Ap
    when extending and the annulus Ah when retracting. A setpoint faster than this is
    impossible for any controller."""
    cyl, val = params.cylinder, params.valve
    q_max = val.orifice_coefficient(cyl) * val.saturation_v * math.sqrt(cyl.supply_pressure_pa - cyl.tank_pressure_pa)
    return q_max / cyl.area_cap_m2, q_max / cyl.area_rod_m2


def check_limits(scenario: Scenario, params) -> Scenario:
    """`scenario` if its setpoint stays inside the stroke (relative to the start at mid
    stroke, |x| < stroke_half_m) and no faster than `piston_speed_limits_m_per_s`;
    otherwise ScenarioError naming the point (CSV line) and the limit."""
    half = params.cylinder.stroke_half_m
    v_ext, v_ret = piston_speed_limits_m_per_s(params)
    where = scenario.source or scenario.name
    if scenario.name == "step":
        points = [(0.0, scenario.step_amplitude_m)]
    elif scenario.name == "ramp":
        rate = scenario.ramp_rate_m_per_s
        if rate > v_ext or -rate > v_ret:
            raise ScenarioError(f"ramp rate {rate:g} m/s is faster than the piston can move "
                                f"({v_ext:.3g} m/s extending, {v_ret:.3g} m/s retracting)")
        points = [(scenario.duration_s, rate * scenario.duration_s)]
    else:
        points = list(zip(scenario.times_s, scenario.positions_m))
    lines = scenario.lines if len(scenario.lines) == len(points) else None
    for k, (t, x) in enumerate(points):
        if not abs(x) < half:
            at = f", line {lines[k]}" if lines else ""
            raise ScenarioError(f"{where}{at}: setpoint {x:g} m at t = {t:g} s is outside the stroke "
                                f"(+-{half:g} m around the start at mid stroke, cylinder.stroke_half_m)")
    if scenario.name == "trajectory":
        ts, xs = scenario.times_s, scenario.positions_m
        for k in range(1, len(ts)):
            v = (xs[k] - xs[k - 1]) / (ts[k] - ts[k - 1])
            if v > v_ext or -v > v_ret:
                at = f", lines {lines[k - 1]}-{lines[k]}" if lines else ""
                raise ScenarioError(f"{where}{at}: {v:.3g} m/s between t = {ts[k - 1]:g} s and t = {ts[k]:g} s is faster "
                                    f"than the piston can move ({v_ext:.3g} m/s extending, {v_ret:.3g} m/s "
                                    f"retracting: valve fully open, no load)")
    return scenario


def by_name(name: str, duration_s: float | None = None) -> Scenario:
    """'step', 'ramp' or a path to a CSV file."""
    if name == "step":
        return step() if duration_s is None else step(duration_s=duration_s)
    if name == "ramp":
        return ramp() if duration_s is None else ramp(duration_s=duration_s)
    if name.endswith(".csv") or Path(name).exists():
        sc = from_csv(name)
        if duration_s is not None:
            sc = Scenario(sc.name, duration_s, times_s=sc.times_s, positions_m=sc.positions_m, source=sc.source,
                          lines=sc.lines)
        return sc
    raise ScenarioError(f"unknown scenario {name!r}: use step, ramp or a CSV file (time_s,position_m)")
