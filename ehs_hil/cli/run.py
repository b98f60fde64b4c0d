"""`ehs-hil run`: the controller process. Connects to a drive over CAN, arms it, runs a
scenario, disarms it, writes the result (same format as `ehs-hil simulate`).

    ehs-hil run --scenario step --controller compensated --json out/run.json --plot out/run.png
    ehs-hil run --scenario ramp --controller pid -i socketcan -c vcan0 --mode lockstep

The loop is `ehs_hil.session.ControllerSession` (pure) driven by this shell: read
(`bus.recv`, with a timeout that ends at the next supervision deadline, at most one
period), update (`session.on_frame` / `on_tick`), write (`bus.send`, the command right
after the PressureFeedback that completes a sample). Exit 0 when the scenario completed;
1 with `ehs-hil run: FAULT ...` on a fault; 130 / 143 on SIGINT / SIGTERM, after the null
command and DISABLE went out; 2 for a usage error.
"""

from __future__ import annotations

import argparse
import collections
import gc
import itertools
import logging
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from ..control.registry import controller_names
from ..hostcheck import StallTracker, describe_stall, stall_near
from ..report.results import WIRE_QUANTISATION  # one definition, shared with results.sensor_label
from ..transport import add_bus_arguments
from .main import CliError
from .simulate import EXIT_POOR_QUALITY, add_quality_option

log = logging.getLogger(__name__)

# frame timestamps further than this from time.time() are not on our clock (some
# hardware interfaces count from power-up): use the time of recv instead
_TIMESTAMP_SANITY_S = 1.0


class _Stop:
    def __init__(self) -> None:
        self.signum: int | None = None
        self.count = 0

    def __call__(self, signum, _frame) -> None:
        self.signum = signum
        self.count += 1


def set_realtime_priority(priority: int, cpu: int | None = None) -> str | None:
    """SCHED_FIFO at `priority` and/or pin to `cpu` (best effort); a warning text if refused."""
    problems = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {int(cpu)})
        except (AttributeError, OSError, ValueError) as exc:
            problems.append(f"cannot pin to CPU {cpu} ({exc})")
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        except (AttributeError, OSError, ValueError) as exc:
            problems.append(f"cannot set SCHED_FIFO priority {priority} ({exc}); running with normal priority")
    return "; ".join(problems) or None


class TransportDelayEstimator:
    """Real time: running estimate of the delay from a sample to its command's arrival.

    The drive applies a command when it arrives, so that delay sits inside every period
    and the controller corrects for it (`controller.command_delay_s`). The drive measures
    it and reports it in each PositionFeedback (`command_delay_s`, 64 us steps; the top
    value means late or none). Every `every` samples the estimate becomes the median of the
    last `window` reports that are not "late", capped at `max_fraction` of the period
    (beyond that the 1 kHz design fails anyway: docs/controller.md). The median ignores
    the rare late command; a short model is the safer error (tools/robustness.py).
    """

    def __init__(self, period_s: float, window: int = 200, every: int = 100, max_fraction: float = 0.6) -> None:
        from ..protocol.messages import COMMAND_DELAY_MAX_S

        self.period_s, self.window, self.every, self.max_fraction = period_s, window, every, max_fraction
        self._late_s = COMMAND_DELAY_MAX_S
        self._reports: list[float] = []
        self._count = 0
        self.estimate_s: float | None = None
        self.updates = 0
        self.late_reports = 0

    def observe(self, reported_delay_s: float) -> float | None:
        """Add one report; returns a new estimate when one is due, else None."""
        self._count += 1
        if reported_delay_s >= self._late_s - 1e-9:
            self.late_reports += 1
        else:
            reports = self._reports
            reports.append(reported_delay_s)
            if len(reports) > self.window:
                del reports[0]
        if self._count % self.every or not self._reports:
            return None
        median = sorted(self._reports)[len(self._reports) // 2]
        self.estimate_s = min(self.max_fraction * self.period_s, max(0.0, median))
        self.updates += 1
        return self.estimate_s


def run_session(session, bus, recorder=None, stop: _Stop | None = None, spin_s: float = 0.0,
                auto_delay: bool = False, progress=None) -> dict[str, Any]:
    """Drive `session` over `bus` until it finishes; returns shell statistics.

    `auto_delay` (real time): keep the controller's transport-delay correction at the
    measured value (TransportDelayEstimator); the last estimate is in the statistics.

    `spin_s` > 0 (real time): from `spin_s` before the next sample is due, poll the bus
    instead of sleeping in select, which saves the wake-up latency (tens of us on a VM)
    at the cost of CPU. Shared by `ehs-hil run`, the tests and tools/bench_bridge.py.

    `progress(samples_done)` (an ehs_hil.progress.Progress; None: nothing) is called once
    per loop pass, after the frames are out; it redraws at most five times a second.
    """
    import can

    from ..transport import recv_pending

    stop = stop or _Stop()
    stats: dict[str, Any] = {"send_errors": 0, "frames_sent": 0, "frames_received": 0, "rx_frames_before_start": 0}
    command_id = session.command_id
    position_id = session.e2e.codec.frame_id("PositionFeedback")
    period = session.period_s
    set_delay = getattr(session.controller, "set_command_delay", None)
    delay = TransportDelayEstimator(period) if auto_delay and not session.lockstep and set_delay else None
    idle_timeout = period if not session.lockstep else 0.02
    clock = time.time
    # real time: how much longer than asked this loop's waits took, so a fault can be named a host stall
    stalls = None if session.lockstep else StallTracker(min_gap_s=period)

    def send(frames) -> None:
        for arbitration_id, data in frames:
            msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False,
                              timestamp=clock(), is_rx=False)
            try:
                bus.send(msg)
            except can.CanError as exc:
                stats["send_errors"] += 1
                if stats["send_errors"] == 1:
                    log.warning("send failed: %s", exc)
                continue
            if arbitration_id == command_id:
                session.command_sent(clock())
            stats["frames_sent"] += 1
            if recorder is not None:
                recorder.record(msg)

    # Frames queued while this process was starting are old news (their arrival times
    # would read as a stalled drive): start from an empty queue. They did reach us, so
    # the log has them, first, and its sidecar counts them (replay skips them).
    for msg in recv_pending(bus):
        stats["frames_received"] += 1
        stats["rx_frames_before_start"] += 1
        if recorder is not None:
            recorder.record(msg)
    handled = 0
    while not session.finished:
        if progress is not None:
            progress(session._k)
        if stop.count > handled:
            handled = stop.count
            name = signal.Signals(stop.signum).name
            now = clock()
            if "stop" not in stats:  # where in the log the stop came: replay applies it there
                stats["stop"] = {"signal": name, "time_s": now,
                                 "at_frame": recorder.frames if recorder is not None else None}
            send(session.stop(name, now))
            if handled >= 2:  # second signal: do not wait for the drive's confirmation
                break
        timeout = idle_timeout
        deadline = session.next_deadline_s()
        now = clock()
        if deadline is not None:
            timeout = min(timeout, max(0.0, deadline - now) + 20e-6)
        if spin_s > 0.0:
            expected = session.expected_sample_s()
            if expected is not None:
                if now >= expected - spin_s:
                    if now < expected + period:  # spin window; a sample later than that is no reason to burn CPU
                        timeout = 0.0
                else:
                    timeout = min(timeout, expected - spin_s - now)
        if stalls is not None:
            stalls.note(now, timeout)
        msg = bus.recv(timeout=timeout)
        # Frames first, supervision after: after a stall of this process, the frames waiting
        # in the socket carry their arrival times; judging the drive before reading them
        # would blame it for our own delay (which counts as missed deadlines instead).
        if msg is not None:
            for msg in itertools.chain((msg,), recv_pending(bus)):
                stats["frames_received"] += 1
                if recorder is not None:
                    recorder.record(msg)
                if not (msg.is_error_frame or msg.is_remote_frame):
                    now = clock()
                    arrival = msg.timestamp if abs(msg.timestamp - now) < _TIMESTAMP_SANITY_S else now
                    if delay is not None and msg.arbitration_id == position_id:
                        # the drive's report of the delay (decoded without E2E state: a
                        # corrupt frame is caught by the session; here it is one report)
                        feedback = session.e2e.codec.decode(msg.arbitration_id, msg.data).record
                        if feedback is not None:
                            estimate = delay.observe(feedback.command_delay_s)
                            if estimate is not None:
                                set_delay(estimate)
                    send(session.on_frame(msg.arbitration_id, msg.data, arrival))
                if session.finished:
                    break
        send(session.on_tick(clock()))
    if stalls is not None:
        stalls.note(clock())
        stats["loop_max_gap_s"] = stalls.max_gap_s
        stats["loop_gaps"] = [list(g) for g in stalls.gaps]
        if session.fault is not None:  # the loop ends right after the fault
            stats["fault_wall_s"] = clock()
    if delay is not None:
        stats["command_delay_estimate_s"] = delay.estimate_s
        stats["command_delay_updates"] = delay.updates
        stats["command_delay_late_reports"] = delay.late_reports
    return stats


HOST_STALL_FAULTS = ("SENSOR_TIMEOUT", "STATUS_TIMEOUT")
# faults a host that cannot keep time can cause (the drive's COMMAND_TIMEOUT/LATE arrive as DRIVE_FAULT)
TIMING_FAULTS = (*HOST_STALL_FAULTS, "MODE_MISMATCH", "DRIVE_FAULT")


def name_host_stall(session, shell: dict) -> dict | None:
    """A timeout fault in real time: the loop's largest own stall around it (`host_stall` in
    the result: how much longer than asked a wait of this loop took). When that stall is at
    least half the timeout that tripped, the host, not the bus or the drive, stalled: `text`
    says so ("host stall of 17.0 ms") and becomes the fault's `cause` in the result."""
    fault = session.fault
    if fault is None or fault.kind not in HOST_STALL_FAULTS or "fault_wall_s" not in shell:
        return None
    timeout = session.sensor_timeout_s if fault.kind == "SENSOR_TIMEOUT" else session.status_timeout_s
    near = stall_near(shell.get("loop_gaps") or [], shell["fault_wall_s"], timeout + session.period_s)
    gap = near[1] if near else 0.0
    named = gap >= 0.5 * timeout
    if named:
        text = describe_stall(gap, timeout)
    else:  # this loop ran: the frames stopped at the sender's end
        text = (f"this process ran on time around the fault (largest stall {gap * 1e3:.1f} ms): the frames "
                "stopped at the sender (the drive process or its host stalled, or the bus)")
    return {"text": text, "loop_gap_s": gap, "gap_end_wall_s": near[0] if near else None, "timeout_s": timeout,
            "named_host_stall": named, "loop_max_gap_s": shell.get("loop_max_gap_s")}


def _check_args(args: argparse.Namespace) -> None:
    if args.controller not in controller_names():
        raise CliError(f"unknown controller {args.controller!r}: choose one of {', '.join(controller_names())} "
                       "(ehs-hil simulate --controller list describes them)")
    from ..physics.params import check_period_s

    check_period_s(args.period_s)
    for opt in ("connect_timeout_s", "duration_s", "rate_limit_v_per_s", "sensor_timeout_cycles",
                "status_timeout_cycles", "trace_limit"):
        value = getattr(args, opt)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise CliError(f"--{opt.replace('_', '-')} must be > 0, got {value!r}")
    for opt, path in (("--json", args.json), ("--plot", args.plot)):
        if path and Path(path).is_dir():
            raise CliError(f"{opt} {path} is a directory; give a file name")
    if args.json and not args.json.endswith(".json"):
        raise CliError(f"--json {args.json}: the file name must end in .json (the trace goes next to it as .trace.csv)")
    from .simulate import check_plot_path

    check_plot_path("--plot", args.plot)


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


def log_sidecar(session, bus_text: str, bus_kwargs: dict, params_file=None, **more: Any) -> dict[str, Any]:
    """The start of a controller log's sidecar (`<log>.json`, docs/logs.md): what replay
    needs to build the same ControllerSession, and where the log came from."""
    import dataclasses

    from ..logs.recording import sidecar_base

    return sidecar_base(
        "controller", scenario=session.scenario.describe(), controller=session.controller_kind,
        period_s=session.period_s, mode=session.mode, params=session.params.to_dict(), params_file=params_file,
        limits=dataclasses.asdict(session.limits), dbc=str(session.e2e.codec.dbc_path),
        protocol=session.e2e.codec.identity.text, bus=bus_text,
        bus_config={k: v for k, v in bus_kwargs.items() if v is not None}, t0_sample_index=None, **more)


def log_sidecar_final(session, shell: dict) -> dict[str, Any]:
    """What `FrameRecorder.close` adds to the sidecar when the run ends (every exit path)."""
    res = session.result()
    return {
        "t0_sample_index": res["t0_sample_index"], "start_position_m": res["start_position_m"],
        "rx_frames_before_start": shell.get("rx_frames_before_start"), "stop": shell.get("stop"),
        "exit": {k: res[k] for k in ("status", "exit_status", "fault", "stop_signal", "samples_run",
                                     "samples_planned", "warnings", "drive_fault_at_connect")},
        "metrics": res["metrics"], "timing": res["timing"], "e2e": res["e2e"], "counters": res["counters"],
        "session": res["session"],
        "shell": {k: v for k, v in shell.items() if k != "stop"},
    }


def execute_run(session, params, bus_kwargs: dict, *, log_path=None, json_path=None, plot_path=None,
                spin_s: float = 0.0, handle_signals: bool = True, params_file=None, auto_delay: bool = False,
                log_max_bytes: int = 0, faults=None, fault_seed: int = 0, host_check=None, quiet: bool = True,
                progress_label: str = ""):
    """Open the bus, drive `session` to its end, write the result files; returns the Result.

    The Result (kind "run") carries the session's outcome in `extra` (status, fault,
    timing, e2e, counters, bus). Raises TransportError / RecorderError before anything was
    sent. A bus that fails mid-run ends the session as FAULT BUS_ERROR. `log_path`: every
    frame to that log (rotated at `log_max_bytes` > 0) and its sidecar `<log>.json`.
    `host_check`: the start-up host check (cli.check_host.startup_check), kept in the result.
    """
    from ..logs.recording import FrameRecorder
    from ..session import Phase, SessionFault
    from ..transport import describe_bus, log_channel, open_bus, receive_filters

    gc.collect()
    gc.freeze()  # before the bus opens: a collection here would leave a backlog of stale frames
    from ..protocol import DRIVE_SENDS

    filters = receive_filters(DRIVE_SENDS, session.e2e.codec)  # sensors, status and the session answer
    bus = open_bus(**bus_kwargs, can_filters=filters)
    if faults:  # --fault: this process's frames pass a fault schedule (ehs_hil.faults), both directions
        from ..faults import FaultyBus

        bus = FaultyBus(bus, faults, role="controller", seed=fault_seed, codec=session.e2e.codec, can_filters=filters)
    bus_text = getattr(bus, "channel_info", "") or describe_bus(bus)
    try:
        recorder = FrameRecorder(log_path, max_bytes=log_max_bytes, channel=log_channel(bus_kwargs), sidecar=log_sidecar(
            session, bus_text, bus_kwargs, params_file, auto_delay=auto_delay and not session.lockstep)) if log_path else None
    except Exception:
        bus.shutdown()
        raise
    if recorder is not None:
        sys.setswitchinterval(2e-4)  # the writer thread must not hold the GIL for 5 ms
    stop = _Stop()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)} if handle_signals else {}
    log.info("controller on %s, mode %s, %s / %s", bus_text, session.mode, session.scenario.name,
             session.controller_kind)
    shell: dict[str, Any] = {}
    host_stall = None
    from ..progress import Progress

    bar = Progress(session.n_samples, progress_label or f"{session.scenario.name} {session.controller_kind}",
                   quiet=quiet, keep=False)  # quiet=False: a bar on a terminal (stderr)
    try:
        shell = run_session(session, bus, recorder, stop, spin_s=spin_s, auto_delay=auto_delay,
                            progress=bar if bar.enabled else None)
        host_stall = name_host_stall(session, shell)  # before the log's sidecar takes the fault text
    except Exception as exc:  # the bus went away: still try the null command
        import can

        frames = session.stop("SIGTERM", time.time()) if not session.finished else []
        try:
            for arbitration_id, data in frames:
                bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        except Exception:
            pass
        session.stop_signal = None
        session.fault = SessionFault("BUS_ERROR", f"bus error: {exc}", session.phase, session.scenario_time_s)
        session.phase = Phase.FAULT
    finally:
        bar.close()
        if recorder is not None:
            try:
                final = log_sidecar_final(session, shell)
            except Exception as exc:  # the log itself must still be closed
                final = {"exit": {"status": "unknown", "error": f"{type(exc).__name__}: {exc}"}}
            recorder.close(final=final)
        bus.shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    result = session.result()
    result["bus"] = bus_text
    if host_check is not None:
        result["host_check"] = host_check
    if host_stall is not None:
        result["host_stall"] = host_stall
        if host_stall["named_host_stall"] and result.get("fault"):
            result["fault"]["cause"] = host_stall["text"]
    result["shell"] = shell
    if faults:
        result["faults"] = bus.injector.summary()
    if recorder is not None:
        result["log"] = {"file": str(log_path), **recorder.counters, "files": recorder.files,
                         "sidecar": str(recorder.sidecar_path), "complete": recorder.complete}
    result["params_file"] = params_file
    return _save(result, session, params, json_path, plot_path)


def _cmd(args: argparse.Namespace) -> int:
    from ..physics.params import load_params
    from ..protocol import Codec
    from ..logs.recording import RecorderError
    from ..scenarios import by_name, check_limits
    from ..session import ControllerSession, SessionLimits
    from ..transport import TransportError, bus_kwargs_from_args

    _check_args(args)
    params, auto_delay = controller_params_for_mode(load_params(args.params), args.mode, args.period_s,
                                                    args.command_delay_s)
    scenario = check_limits(by_name(args.scenario, args.duration_s), params)
    limits = SessionLimits(
        connect_timeout_s=args.connect_timeout_s,
        fault_reset=not args.no_fault_reset,
        rate_limit_v_per_s=args.rate_limit_v_per_s,
        sensor_timeout_cycles=args.sensor_timeout_cycles,
        trace_limit=args.trace_limit,
        status_timeout_cycles=args.status_timeout_cycles,
    )
    codec = Codec(args.dbc)
    session = ControllerSession(params, args.controller, scenario, args.period_s, args.mode, codec, limits)
    try:
        from ..faults import FaultError, parse_faults

        faults = parse_faults(args.fault or [], codec)
    except FaultError as exc:
        raise CliError(str(exc)) from None
    warning = set_realtime_priority(args.rt_priority, args.cpu)
    if warning:
        print(f"ehs-hil run: warning: {warning}", file=sys.stderr)
    host_check = None
    if args.mode == "realtime" and args.host_check_s:  # after priority and pinning: scheduled as the run
        from ..transport import open_bus
        from .check_host import startup_check

        try:  # a bus that cannot be opened is the one error line, before the check
            open_bus(**bus_kwargs_from_args(args)).shutdown()
        except TransportError as exc:
            raise CliError(str(exc)) from None
        host_check = startup_check("run", args.period_s, {"sensor timeout": session.sensor_timeout_s,
                                                          "status timeout": session.status_timeout_s},
                                   args.spin_us * 1e-6, args.host_check_s, args.ignore_host_check)
    try:
        saved = execute_run(session, params, bus_kwargs_from_args(args), log_path=args.log, json_path=args.json,
                            plot_path=args.plot, spin_s=args.spin_us * 1e-6, params_file=args.params,
                            log_max_bytes=args.log_max_bytes,
                            auto_delay=auto_delay, faults=faults, fault_seed=args.fault_seed,
                            host_check=host_check, quiet=args.quiet)
    except (TransportError, RecorderError) as exc:
        raise CliError(str(exc)) from None
    bus_text = saved.extra.get("bus", "")
    if session.fault is not None and session.stop_signal is None:
        stall = saved.extra.get("host_stall") or {}
        if stall.get("named_host_stall"):
            print(f"ehs-hil run: {stall['text']}", file=sys.stderr)
        elif host_check and host_check["level"] != "ok" and session.fault.kind in TIMING_FAULTS:
            print(f"ehs-hil run: the start-up host check found this host {host_check['level']}: this timing fault "
                  "may be the host's, not the bus's, the drive's or the configuration's (`ehs-hil check-host`)",
                  file=sys.stderr)
        print(f"ehs-hil run: {session.fault.message}", file=sys.stderr)
    elif session.stop_signal is not None:
        confirmed = session.drive_status is not None and session.drive_status.drive_state.name in ("DISABLED", "INIT")
        print(f"ehs-hil run: stopped by {session.stop_signal}: null command and DISABLE sent"
              + (" (drive confirmed DISABLED)" if confirmed else ""), file=sys.stderr)
    elif not args.quiet:
        from .simulate import summary_lines

        lines = summary_lines(saved)
        lines[0] += f", {args.mode} over {bus_text}"
        problems = link_problems(saved.extra)
        if problems:  # the first line a reader sees says it was not a clean run
            lines[0] += f"; NOT CLEAN: {problems[0]}" + (f" (+{len(problems) - 1} more, see link:)" if len(problems) > 1 else "")
        for line in lines:
            print(line)
        print(timing_line(saved.extra["timing"]))
        print(link_line(saved.extra))
        for text in session.warnings:
            print(f"warning: {text}")
        if args.json:
            print(f"wrote {args.json}")
        if args.plot:
            print(f"wrote {args.plot}")
    if session.exit_status == 0 and not saved.quality.get("ok", True) and not args.allow_poor_quality:
        print(f"ehs-hil run: poor control quality: {saved.quality.get('summary')}", file=sys.stderr)
        return EXIT_POOR_QUALITY
    return session.exit_status


def _save(result: dict, session, params, json_path=None, plot_path=None):
    """The Result (kind "run"); writes JSON + trace CSV and the plot when asked."""
    from ..report.results import Result, library_versions, save_result, utc_now_iso

    extra = {k: v for k, v in result.items() if k not in ("metrics", "scenario", "controller", "period_s")}
    # what the controller saw: at least the wire's resolution (docs/protocol.md)
    extra["wire_quantisation"] = dict(WIRE_QUANTISATION)
    doc_params = params.to_dict()
    sensors = doc_params.get("sensors", {})
    sensors["position_quantum_m"] = max(sensors.get("position_quantum_m") or 0.0, WIRE_QUANTISATION["position_m"])
    sensors["pressure_quantum_pa"] = max(sensors.get("pressure_quantum_pa") or 0.0, WIRE_QUANTISATION["p1_p2_pa"])
    res = Result(kind="run", scenario=session.scenario.describe(), controller=session.controller_kind,
                 period_s=session.period_s, metrics=result["metrics"], params=doc_params,
                 trace=session.trace(), versions=library_versions(), created_utc=utc_now_iso(), extra=extra)
    res.quality = _quality(res, params, sensors["position_quantum_m"])
    if not res.quality.get("finite", True):
        res.metrics = {}  # never metrics of a broken trace
    if json_path:
        save_result(res, json_path)
    if plot_path and res.trace["time_s"].size >= 2:
        from ..report.plotting import PlottingUnavailable, plot_run

        try:
            plot_run(res, plot_path)
        except PlottingUnavailable as exc:
            print(f"ehs-hil run: no plot: {exc}", file=sys.stderr)
    return res


def _quality(res, params, quantum_m: float) -> dict:
    """ehs_hil.quality over the run's trace (measured position, as the controller saw it);
    {} when the trace is too short to judge (a run that faulted early)."""
    from ..quality import assess_trace

    tr = res.trace
    if tr.get("time_s") is None or tr["time_s"].size < 10:
        return {}
    start = float(res.extra.get("start_position_m") or 0.0)
    trace = {"time_s": tr["time_s"], "position_m": tr["position_m"] - start, "setpoint_m": tr["setpoint_m"] - start,
             "command_v": tr["command_v"]}
    q = assess_trace(trace, res.scenario, saturation_v=params.valve.saturation_v, quantum_m=quantum_m,
                     noise_std_m=params.sensors.position_noise_std_m)
    return q.to_dict()


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run",
        help="run a scenario against a drive over CAN (arm, run, disarm) and report metrics and timing",
        description=(
            "The controller process: connect to a drive (`ehs-hil target` or a real one) over CAN, "
            "walk it DISABLED -> HOLD -> ACTIVE, run the scenario, bring it back to DISABLED, and "
            "report the metrics of `ehs-hil simulate` plus loop timing. Supervises its inputs: "
            "missing, invalid or stale sensor frames give a null command and a FAULT within three "
            "cycles. Exit 0 when the scenario completed, 1 on a fault (one line on stderr), "
            "3 when it completed with poor control quality (limit cycle, sustained saturation, divergence; "
            "--allow-poor-quality to accept), "
            "130/143 on SIGINT/SIGTERM after the null command and DISABLE went out."
        ),
    )
    p.add_argument("--scenario", required=True, metavar="step|ramp|FILE.csv",
                   help="step: 1 mm, 0.5 s; ramp: 0.01 mm/s for 10 s; FILE.csv: columns time_s,position_m")
    p.add_argument("--controller", required=True, metavar="NAME",
                   help="a registered controller: " + ", ".join(controller_names())
                   + " (ehs-hil simulate --controller list describes them)")
    add_bus_arguments(p)
    p.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime",
                   help="timing mode (default realtime); the drive must use the same")
    p.add_argument("--period-s", type=float, default=1e-3, metavar="S",
                   help="control period (default 0.001 = 1 kHz); the drive must use the same")
    p.add_argument("--params", metavar="FILE.toml", help="controller parameter file (TOML), as for simulate")
    p.add_argument("--duration-s", type=float, default=None, metavar="S", help="override the scenario's duration")
    p.add_argument("--json", metavar="OUT.json", help="write the result JSON (+ OUT.trace.csv), also on a fault")
    p.add_argument("--plot", metavar="OUT.png", help="plot the run (needs matplotlib)")
    add_quality_option(p)
    add_log_arguments(p)
    p.add_argument("--connect-timeout-s", type=float, default=5.0, metavar="S",
                   help="give up when no DriveStatus arrives within S seconds (default 5)")
    add_command_delay_argument(p)
    p.add_argument("--rate-limit-v-per-s", type=float, default=2e4, metavar="V_PER_S",
                   help="valve command rate limit (default 2e4 V/s; the nominal step needs 3.1e3)")
    p.add_argument("--sensor-timeout-cycles", type=int, default=3, metavar="N",
                   help="real time: FAULT SENSOR_TIMEOUT after N periods without a valid sensor sample (default 3)")
    p.add_argument("--status-timeout-cycles", type=int, default=3, metavar="N",
                   help="real time: FAULT STATUS_TIMEOUT after N DriveStatus cycles (10 periods each) without a valid "
                        "DriveStatus (default 3)")
    p.add_argument("--no-fault-reset", action="store_true",
                   help="refuse to start when the drive is in FAULT instead of sending a fault reset")
    add_realtime_arguments(p)
    from .check_host import add_startup_check_arguments

    add_startup_check_arguments(p)
    p.add_argument("--dbc", metavar="FILE", help="DBC file (default dbc/ehs_hil.dbc); must hold the ehs-hil messages")
    p.add_argument("--fault", action="append", metavar="SPEC",
                   help="inject faults into this process's frames, e.g. drop:rate=0.01 or 'light' (repeatable; "
                        "ehs-hil faultbridge --list); the result's `faults` counts them")
    p.add_argument("--fault-seed", type=int, default=0, metavar="N", help="seed of --fault (default 0)")
    p.add_argument("--trace-limit", type=int, default=None, metavar="N",
                   help="keep only the last N samples of the trace and stream the timing statistics, so memory "
                        "stays flat in long runs (metrics are then not computed); default: keep everything")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="print nothing on success, and no progress bar (there is none when stderr is no terminal)")
    p.set_defaults(func=_cmd)


# Real time: the drive applies a command when it arrives, a typical 0.2-0.5 ms after the
# sample on udp_multicast and vcan0 (docs/bridge.md), so the controller starts by correcting
# for 0.25 ms (capped at 40 % of the period) and then follows the drive's reports.
# tools/robustness.py: models 0.1-0.2 ms too short met the step bounds in every case there;
# a model too long can fail (0.45 ms against a true 0.3 ms).
DEFAULT_REALTIME_COMMAND_DELAY_S = 2.5e-4


def controller_params_for_mode(params, mode: str, period_s: float, command_delay_s: float | None):
    """(params, auto): the controller's parameters for this run and whether the shell
    should keep `controller.command_delay_s` at its measured value.

    An explicit `--command-delay-s` is used as given (fixed). Otherwise, in real time with
    a parameter file that leaves it 0, the run starts from the default transport delay and
    adapts (auto). Lock step: as the file says (0: the drive waits for the command).
    """
    if command_delay_s is not None:
        delay, auto = command_delay_s, False
    elif mode == "realtime" and params.controller.command_delay_s == 0.0:
        delay, auto = min(DEFAULT_REALTIME_COMMAND_DELAY_S, 0.4 * period_s), True
    else:
        return params, False
    if not 0.0 <= delay < period_s:
        raise CliError(f"--command-delay-s must be in [0, period) = [0, {period_s:g}) s, got {delay!r}")
    return params.replace(controller__command_delay_s=delay), auto


def add_command_delay_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--command-delay-s",
        type=float,
        default=None,
        metavar="S",
        help=(
            "fixed transport delay from sample to command arrival at the drive, corrected by the controller "
            f"(default in real time: start at {DEFAULT_REALTIME_COMMAND_DELAY_S * 1e3:g} ms, capped at 40 %% of "
            "the period, then follow the measured latency; 0 in lock step, where the drive waits for the command)"
        ),
    )


def add_log_arguments(p: argparse.ArgumentParser) -> None:
    """--log FILE and --log-max-bytes N, shared with `ehs-hil target`."""
    p.add_argument("--log", metavar="FILE",
                   help="record every frame sent and received, format by extension (.log .asc .blf .csv .trc; "
                        ".mf4 with the mf4 extra), and FILE.json saying what the run was (docs/logs.md)")
    p.add_argument("--log-max-bytes", type=int, default=0, metavar="N",
                   help="rotate the log at N bytes (python-can's SizedRotatingLogger; .log .asc .blf .csv): full "
                        "parts are renamed <stem>_<YYYY-MM-DDTHHMMSS>_#000<ext>, #001, ...; FILE is the newest")


def add_realtime_arguments(p: argparse.ArgumentParser, spin_default_us: float = 0.0) -> None:
    """--rt-priority, --cpu and --spin-us, shared with `ehs-hil target` and `demo`."""
    p.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="run with SCHED_FIFO priority N (1-99; needs root or CAP_SYS_NICE; default 0 = normal)")
    p.add_argument("--cpu", type=int, default=None, metavar="N", help="pin this process to CPU N")
    p.add_argument("--spin-us", type=float, default=spin_default_us, metavar="US",
                   help=f"real time: poll instead of sleeping for the last US microseconds before a frame "
                        f"is due (default {spin_default_us:g})")
