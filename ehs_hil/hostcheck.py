"""What a real-time loop will meet on this host: wake-up lateness and scheduling gaps.

The same idea as `cyclictest` for C, measured with the strategy of the real-time loops in
this repo (`ehs_hil.bridge.target.realtime_loop`, `ehs_hil.bridge.controller.run_session`): absolute
deadlines on a monotonic clock, sleep until `spin_s` before the deadline, then spin.

    ticks = measure_ticks(period_s=1e-3, duration_s=2.0, spin_s=200e-6)   # the only part that waits
    stats = tick_stats(ticks, period_s=1e-3)                              # pure
    v = judge(stats, {"controller sensor timeout": 3e-3, "drive command timeout": 5e-3})
    v.level, v.lines                                                       # "ok" | "marginal" | "cannot"

Wake-up lateness is the time from a tick's deadline to the moment the loop saw its clock
past it. A gap is the interval between two consecutive ticks: a peer that expects a frame
every period sees nothing for that long, so a gap longer than a supervision timeout is a
timeout the host alone causes. `measure_ticks` takes the clock, the sleep and the spin
check as arguments, so the statistics and the verdict are tested on a made-up clock.

`StallTracker` is the same measurement inside a running loop: it keeps the loop's largest
recent stalls (waits that took longer than asked), so a SENSOR_TIMEOUT can be named a host
stall when this process itself was not scheduled around the fault (`stall_near`).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Mapping

import numpy as np

# Levels of `judge`: the period cannot be held when the median wake-up is a whole period
# late (the loop is behind on most cycles: `run` and `target` refuse to start); marginal
# when more than 1 % of the wake-ups are a period late, when one in a thousand eats more
# than half the period (the loop's own work must fit in the rest), or when some gap
# between ticks was longer than a supervision timeout.
MARGINAL_FRACTION = 0.5
STARTUP_CHECK_S = 0.4  # `run` / `target --mode realtime`: the short check at start-up


@dataclass(frozen=True)
class TickStats:
    """Wake-up lateness and tick gaps of one measurement, in microseconds."""

    period_s: float
    duration_s: float
    ticks: int
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_p999_us: float
    lateness_max_us: float
    lateness_mean_us: float
    gap_max_us: float
    gap_max_at_s: float  # when the longest gap ended, from the start of the measurement
    skipped_ticks: int  # deadlines that passed unseen during a stall (the loop skips them)
    gaps_over_us: dict[str, int] = field(default_factory=dict)  # timeout name -> gaps longer than it

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Verdict:
    """`level`: "ok", "marginal" (timeouts will trip now and then) or "cannot" (the period
    itself is not held). `lines`: the plain-language reasons, one per finding."""

    level: str
    period_held: bool
    timeouts_held: dict[str, bool]
    lines: list[str]

    @property
    def ok(self) -> bool:
        return self.level == "ok"

    def to_dict(self) -> dict:
        return asdict(self)


def _spin_until(deadline: float, clock: Callable[[], float]) -> float:
    now = clock()
    while now < deadline:
        now = clock()
    return now


def measure_ticks(period_s: float, duration_s: float, spin_s: float = 0.0, *,
                  clock: Callable[[], float] = time.perf_counter,
                  sleep: Callable[[float], None] = time.sleep,
                  spin: Callable[[float, Callable[[], float]], float] = _spin_until) -> tuple[list[float], list[float]]:
    """Run a fixed-rate loop for `duration_s`; returns (deadlines, wake times), both
    relative to the start, one entry per tick the loop executed.

    Each tick: sleep until `spin_s` before the deadline, spin to it, note the time. A tick
    later than one period skips the deadlines it missed, as `sim_target`'s loop does (they
    count in `skipped_ticks` of `tick_stats`)."""
    if not (period_s > 0 and math.isfinite(period_s)):
        raise ValueError(f"period must be > 0, got {period_s!r}")
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError(f"duration must be > 0, got {duration_s!r}")
    start = clock()
    end = start + duration_s
    deadline = start + period_s
    deadlines: list[float] = []
    wakes: list[float] = []
    while True:
        now = clock()
        remaining = deadline - now
        if remaining > spin_s:
            sleep(remaining - spin_s)
            continue
        now = spin(deadline, clock) if spin_s > 0 else now
        if now >= end:
            break
        deadlines.append(deadline - start)
        wakes.append(now - start)
        deadline += period_s
        behind = now - deadline
        if behind > 0.0:
            deadline += (int(behind // period_s) + 1) * period_s
    return deadlines, wakes


def tick_stats(deadlines, wakes, period_s: float, timeouts_s: Mapping[str, float] | None = None,
               duration_s: float | None = None) -> TickStats:
    """Statistics of one measurement (pure). `timeouts_s`: name -> timeout; for each, the
    number of tick gaps longer than it."""
    d = np.asarray(deadlines, dtype=float)
    w = np.asarray(wakes, dtype=float)
    if d.size == 0 or d.size != w.size:
        raise ValueError("need as many wake times as deadlines, at least one")
    late = (w - d) * 1e6
    gaps = np.diff(np.concatenate(([0.0], w)))
    i_gap = int(np.argmax(gaps))
    # deadlines that passed without a tick: consecutive executed deadlines more than one period apart
    steps = np.rint(np.diff(np.concatenate(([0.0], d))) / period_s).astype(np.int64)
    skipped = int(np.sum(np.maximum(steps - 1, 0)))

    def pct(q: float) -> float:
        return float(np.percentile(late, q))

    return TickStats(
        period_s=float(period_s),
        duration_s=float(duration_s if duration_s is not None else w[-1]),
        ticks=int(d.size),
        lateness_p50_us=pct(50), lateness_p99_us=pct(99), lateness_p999_us=pct(99.9),
        lateness_max_us=float(late.max()), lateness_mean_us=float(late.mean()),
        gap_max_us=float(gaps[i_gap] * 1e6), gap_max_at_s=float(w[i_gap]),
        skipped_ticks=skipped,
        gaps_over_us={name: int(np.count_nonzero(gaps > t)) for name, t in (timeouts_s or {}).items()},
    )


def _ms(us: float) -> str:
    return f"{us / 1e3:.2f} ms" if us >= 1000 else f"{us:.0f} us"


def judge(stats: TickStats, timeouts_s: Mapping[str, float]) -> Verdict:
    """The plain verdict on one measurement (pure).

    cannot: the median wake-up lateness reaches the period (the loop is a period behind on
    most cycles). marginal: the p99 lateness reaches the period, the p99.9 lateness is more
    than half the period, or some gap was longer than a supervision timeout (that timeout
    would have tripped on this host alone). ok otherwise."""
    period_us = stats.period_s * 1e6
    lines: list[str] = []
    period_held = stats.lateness_p50_us < period_us
    level = "ok"
    head = (f"period {_ms(period_us)}: wake-up lateness p50 {_ms(stats.lateness_p50_us)}, p99 "
            f"{_ms(stats.lateness_p99_us)}, p99.9 {_ms(stats.lateness_p999_us)}, max {_ms(stats.lateness_max_us)}; "
            f"longest gap between ticks {_ms(stats.gap_max_us)} ({stats.ticks} ticks in {stats.duration_s:.2f} s)")
    lines.append(head)
    if not period_held:
        level = "cannot"
        lines.append(f"the period cannot be held: most wake-ups come a whole period ({_ms(period_us)}) "
                     f"late or later")
    elif stats.lateness_p99_us >= period_us:
        level = "marginal"
        lines.append(f"the period is marginal: more than 1 % of the wake-ups come a whole period late "
                     f"(p99 {_ms(stats.lateness_p99_us)})")
    elif stats.lateness_p999_us > MARGINAL_FRACTION * period_us:
        level = "marginal"
        lines.append(f"the period is marginal: one wake-up in a thousand is more than half the period late "
                     f"(p99.9 {_ms(stats.lateness_p999_us)}), leaving little time for the loop's work")
    held: dict[str, bool] = {}
    for name, t in timeouts_s.items():
        n = stats.gaps_over_us.get(name)
        if n is None:
            n = 1 if stats.gap_max_us > t * 1e6 else 0
        held[name] = n == 0
        if n:
            if level == "ok":
                level = "marginal"
            every = stats.duration_s / n
            lines.append(f"the {name} ({_ms(t * 1e6)}) cannot be held: {n} gap(s) longer than it in "
                         f"{stats.duration_s:.2f} s, one every {every:.2g} s on average: a run with this timeout "
                         f"would fault on a host stall after about {every:.2g} s, not because of the bus or the drive")
        else:
            lines.append(f"the {name} ({_ms(t * 1e6)}) held: no gap longer than it")
    missed = [name for name, ok in held.items() if not ok]
    if level == "ok":
        lines.append("verdict: this host holds the period and the supervision timeouts")
    elif level == "marginal" and missed:
        lines.append(f"verdict: the period is held, the {', '.join(missed)} not: expect faults from host stalls "
                     "(raise the timeouts, use --rt-priority/--cpu, or a quieter machine)")
    elif level == "marginal":
        lines.append("verdict: marginal: the timeouts held, but the period leaves little time for the loop's work "
                     "(use --rt-priority/--cpu or a longer --period-s)")
    else:
        lines.append("verdict: this host cannot hold the period (use a longer --period-s, --rt-priority/--cpu, "
                     "or a quieter machine)")
    return Verdict(level=level, period_held=period_held, timeouts_held=held, lines=lines)


def check(period_s: float, duration_s: float, timeouts_s: Mapping[str, float], spin_s: float = 0.0,
          **measure_kwargs) -> tuple[TickStats, Verdict]:
    """measure_ticks + tick_stats + judge."""
    deadlines, wakes = measure_ticks(period_s, duration_s, spin_s, **measure_kwargs)
    stats = tick_stats(deadlines, wakes, period_s, timeouts_s, duration_s)
    return stats, judge(stats, timeouts_s)


WORSE = {"ok": 0, "marginal": 1, "cannot": 2}


def worst(levels) -> str:
    return max(levels, key=lambda lv: WORSE[lv], default="ok")


# --- inside a running loop ----------------------------------------------------------------


class StallTracker:
    """How much longer than it asked each wait of a running loop took: `note(now, wait_s)`
    once per iteration, with the timeout the loop is about to wait for. The excess of an
    iteration (time since the last note minus the wait asked then) is time this process
    was not running when it wanted to: a stall. Keeps the largest (at most `keep`, only
    those over `min_gap_s`), with the time each ended."""

    __slots__ = ("min_gap_s", "keep", "last_s", "last_wait_s", "gaps", "max_gap_s")

    def __init__(self, min_gap_s: float, keep: int = 64) -> None:
        self.min_gap_s = float(min_gap_s)
        self.keep = int(keep)
        self.last_s: float | None = None
        self.last_wait_s = 0.0
        self.gaps: list[tuple[float, float]] = []  # (end time, excess)
        self.max_gap_s = 0.0

    def note(self, now_s: float, wait_s: float = 0.0) -> None:
        last, self.last_s = self.last_s, now_s
        asked, self.last_wait_s = self.last_wait_s, max(0.0, wait_s)
        if last is None:
            return
        gap = now_s - last - asked
        if gap > self.max_gap_s:
            self.max_gap_s = gap
        if gap > self.min_gap_s:
            self.gaps.append((now_s, gap))
            if len(self.gaps) > self.keep:
                del self.gaps[0]


def stall_near(gaps, fault_s: float, window_s: float) -> tuple[float, float] | None:
    """The longest (end time, gap) whose interval [end - gap, end] overlaps
    [fault_s - window_s, fault_s + window_s], or None (pure)."""
    best = None
    for end, gap in gaps:
        if end + 0.0 >= fault_s - window_s and end - gap <= fault_s + window_s:
            if best is None or gap > best[1]:
                best = (end, gap)
    return best


def describe_stall(gap_s: float, timeout_s: float) -> str:
    """'host stall of 17.0 ms around the fault (...)'."""
    return (f"host stall of {gap_s * 1e3:.1f} ms around the fault: this process was not scheduled for that "
            f"long (timeout {timeout_s * 1e3:g} ms); the host, not the bus or the drive, is the limit "
            "(`ehs-hil check-host` measures it)")


# The supervision timeouts of a real-time run, for the checks (`ehs-hil check-host`, the
# start-up check of `run` / `target`)
DRIVE_COMMAND_TIMEOUT_CYCLES = 5  # sim_target.node.DEFAULT_COMMAND_TIMEOUT_CYCLES (the library may not import it)
STATUS_TIMEOUT_CYCLES = 3  # ehs_hil.session.SessionLimits.status_timeout_cycles; DriveStatus every 10 periods


def default_timeouts(period_s: float, sensor_timeout_cycles: int = 3, command_timeout_s: float | None = None,
                     status_timeout_cycles: int = STATUS_TIMEOUT_CYCLES) -> dict[str, float]:
    """The real-time supervision timeouts of a run at `period_s` (docs/bridge.md)."""
    return {
        "controller sensor timeout": sensor_timeout_cycles * period_s,
        "drive command timeout": command_timeout_s if command_timeout_s is not None
        else DRIVE_COMMAND_TIMEOUT_CYCLES * period_s,
        "controller status timeout": status_timeout_cycles * 10 * period_s,
    }
