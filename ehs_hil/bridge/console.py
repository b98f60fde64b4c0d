"""The console lines of a run (`ehs-hil run`, `demo`): timing and link health, from a
run result's `extra` (its JSON)."""

from __future__ import annotations

import collections
import math

__all__ = ["timing_line", "link_problems", "link_line"]


def timing_line(timing: dict) -> str:
    lat, jit = timing["latency_us"], timing["loop_period_jitter_us"]

    def us(v):
        return "n/a" if v is None or not math.isfinite(v) else f"{v:.0f} us"

    head = f"timing ({timing['mode']}): latency p50 {us(lat['p50'])}, p99 {us(lat['p99'])}, max {us(lat['max'])}; "
    if timing["mode"] == "lockstep":  # no clock, no deadline: the period is the round trip
        return head + f"round trip {us(timing['loop_period_us']['mean'])} per cycle"
    return head + (f"loop period jitter p99 {us(jit['p99'])}, max {us(jit['max'])}; "
                   f"missed deadlines {timing['missed_deadlines']} of {timing['samples']}")


def link_problems(extra: dict) -> list[str]:
    """What went wrong on the link and in the loop, from a run result's `extra` (its JSON):
    frames lost (E2E counter gaps), frames rejected by E2E (here and at the drive), sensor
    samples lost or stale, missed deadlines (real time only: lock step has no clock),
    injected faults (`--fault`), warnings (quality, supervision). Empty for a clean run."""
    out: list[str] = []
    e2e = extra.get("e2e") or {}
    lost = int(e2e.get("lost_frames") or 0)
    if lost:
        out.append(f"{lost} frames lost")
    viol = e2e.get("violations") or {}
    rejected = {k: v for k, v in viol.items() if v and k != "OK_SOME_LOST"}
    if rejected:
        out.append(f"{sum(rejected.values())} frames rejected by E2E ("
                   + ", ".join(f"{k} {v}" for k, v in sorted(rejected.items())) + ")")
    drive_rejected = extra.get("drive_rejected_frames") or 0
    if drive_rejected:
        out.append(f"{drive_rejected} commands rejected by the drive")
    counters = extra.get("counters") or {}
    for key, text in (("lost_samples", "sensor samples lost"), ("stale_samples", "stale samples")):
        if counters.get(key):
            out.append(f"{counters[key]} {text}")
    timing = extra.get("timing") or {}
    if timing.get("mode") == "realtime" and timing.get("missed_deadlines"):
        out.append(f"{timing['missed_deadlines']} of {timing.get('samples')} deadlines missed")
    injected = (extra.get("faults") or {}).get("directions") or {}
    if injected:
        total = collections.Counter()
        for d in injected.values():
            for key in ("dropped", "blocked", "delayed", "reordered", "injected", "undetectable"):
                total[key] += int(d.get(key) or 0)
            total["made invalid"] += sum((d.get("invalid") or {}).values())
        shown = ", ".join(f"{v} {k}" for k, v in total.items() if v)
        out.append("faults injected: " + (shown or "none hit"))
    quality = extra.get("quality")
    quality_warnings = quality.get("warnings") if isinstance(quality, dict) else None
    warnings = list(extra.get("warnings") or []) + [w for w in (quality_warnings or []) if w not in (extra.get("warnings") or [])]
    if warnings:
        out.append(f"{len(warnings)} warning{'s' if len(warnings) > 1 else ''}")
    return out


def link_line(extra: dict) -> str:
    """The summary's `link:` line (link_problems, or that the run was clean)."""
    problems = link_problems(extra)
    if not problems:
        missed = "" if (extra.get("timing") or {}).get("mode") == "lockstep" else ", no missed deadline"
        return f"link: clean (no frame lost or rejected{missed}, no warning)"
    return "link: " + "; ".join(problems)
