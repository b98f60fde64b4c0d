"""Controller side of the bridge: a pure session core, stepped by frames and time.

    session = ControllerSession(params, "compensated", scenarios.step(), period_s=1e-3, mode="lockstep")
    out = session.on_frame(arbitration_id, data, arrival_s)   # -> [(arbitration_id, data), ...]
    out = session.on_tick(now_s)                                # supervision
    session.command_sent(sent_s)                                # shell: after sending a DriveCommand
    session.finished, session.exit_status, session.result()

No I/O and no clock: `arrival_s` / `now_s` / `sent_s` are seconds on one clock chosen by
the shell (`ehs_hil.cli.run` uses `time.time()` and the frames' kernel timestamps), so a
recorded log can drive it too. It never sees a `can.Message`, only IDs and bytes.

Phases:
    CONNECTING  wait for a DriveStatus, then open a session (docs/protocol.md, "Sessions
                and protocol identity"): SessionRequest(id, this DBC's fingerprint) after
                the next PressureFeedback, again every 50 ms until a SessionAnswer; a
                fingerprint mismatch -> FAULT PROTOCOL_MISMATCH (exit status 2), BUSY ->
                FAULT SESSION_BUSY; ACCEPTED -> ARMING at the first DriveStatus carrying
                the id (feedback before it belongs to the previous session: dropped).
                Every DriveCommand carries the id. Connect timeout -> FAULT CONNECT_TIMEOUT.
    ARMING      one command per sensor sample, walking the drive's state machine with
                rising edges, one step per frame: INIT -> DISABLE; DISABLED -> HOLD;
                HOLD -> ENABLE_ACTIVE (valve 0 V). A drive in FAULT gets one FAULT_RESET
                edge (at most 3 tries) unless `fault_reset=False`. A step not confirmed
                by a DriveStatus within ARM_RETRY_SAMPLES samples is retried by dropping
                one level for one frame (a new edge). Arm timeout -> FAULT ARM_TIMEOUT.
    RUNNING     starts at the first sensor sample whose PositionFeedback arrives after a
                DriveStatus saying ACTIVE: scenario t = 0 there, controller.reset(measured
                position), setpoint = that position + scenario.setpoint(t). Per paired
                sample (PositionFeedback, then the PressureFeedback that follows it):
                controller.update, soft position limit, saturation, rate limit,
                DriveCommand(ENABLE_ACTIVE, u); ControllerDiag* every `diag_every` samples.
                After the scenario's round(duration / period) + 1 samples (as `simulate`)
                -> DISARMING.
    DISARMING   DriveCommand(DISABLE, 0 V) per sample until a DriveStatus says DISABLED
                (or INIT/FAULT) -> DONE; `disarm_timeout_s` -> DONE with a warning.
    DONE, FAULT terminal. Entering FAULT sends one DriveCommand(DISABLE, 0 V).

Supervision (exact rules):
  * Sensor timeout, real time: FAULT SENSOR_TIMEOUT when `now - a > sensor_timeout_cycles
    * period` (3 periods), where `a` is the arrival of the PositionFeedback of the last
    complete, accepted, new sample (both frames E2E-accepted, SampleIndex advanced). A
    frame that fails E2E counts as not received, a repeated SampleIndex as stale (not
    new), so missing, invalid and stale data all end here, with the rejected frames by
    kind in the message. The shell checks at least every period, so the fault and the
    null command go out at most 3 periods after the last good sample.
  * Sensor timeout, lock step: the same rule with `lockstep_timeout_s` (0.5 s) of wall time.
    A repeated sample (the drive re-sends while it waits) re-sends the last command once
    per `lockstep_resend_s`, so a lost frame costs a re-send, not the run; a SampleIndex
    jump while RUNNING is FAULT SEQUENCE.
  * Drive status: FAULT -> FAULT DRIVE_FAULT (the drive's fault code in the message);
    leaving ACTIVE while RUNNING -> FAULT DRIVE_STATE.
  * Soft position limit |x| > position_limit_fraction * stroke_half (0.9) -> FAULT
    POSITION_LIMIT (ARMING and RUNNING).
  * Command: saturation at +-valve.saturation_v, then rate limit |du| <= rate_limit_v_per_s
    * period (default 2e4 V/s; the nominal step needs at most 3.1e3 V/s, see
    docs/bridge.md); both counted. A non-finite command -> FAULT CONTROLLER.
  * Mode check: in real time, the mean interval of the first 32 samples must lie within
    0.6..1.6 periods, else FAULT MODE_MISMATCH (a lock-step drive, or another period);
    in lock step, a new SampleIndex before any command was sent is FAULT MODE_MISMATCH.

Trace: the columns of `ehs_hil.simulation.TRACE_FIELDS`. Over the bus `position_m` is the
measured position (the truth is not on the wire; it equals `measured_position_m`),
`p1_pa`/`p2_pa` the measured pressures, and `velocity_m_per_s`, `friction_force_n`,
`z_m` are NaN. Extra columns: `sample_index`, `latency_s`.
"""

from __future__ import annotations

import enum
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .control.controller import Measurement, make_controller
from .metrics import scenario_metrics
from .physics.params import SystemParams
from .protocol import (
    Codec,
    Command,
    ControlBit,
    ControllerDiagAdaptation,
    ControllerDiagObserver,
    ControllerDiagTiming,
    ControllerDiagTracking,
    DriveCommand,
    DriveState,
    DriveStatus,
    E2ESession,
    FaultCode,
    PlantState,
    SessionRequest,
    SessionResult,
    control_word,
    describe_wire_identity,
    sample_echo_for,
)
from .scenarios import Scenario
from .simulation import TRACE_FIELDS

__all__ = ["Phase", "SessionLimits", "SessionFault", "ControllerSession", "EXTRA_TRACE_FIELDS", "timing_summary",
           "StreamStats"]

log = logging.getLogger(__name__)

MODES = ("realtime", "lockstep")
EXTRA_TRACE_FIELDS = ("sample_index", "latency_s")
ARM_RETRY_SAMPLES = 25  # > status gap (10) + cyclic status (10) + slack
MAX_FAULT_RESETS = 3
MODE_CHECK_SAMPLES = 32
SAMPLE_MODULO = 65536
SESSION_REQUEST_INTERVAL_S = 0.05  # re-send an unanswered SessionRequest (the DBC's GenMsgDelayTime)
# faults that are bad input (the two sides do not speak the same protocol): exit 2
USAGE_FAULTS = ("PROTOCOL_MISMATCH",)

_DISABLE = control_word(Command.DISABLE)
_HOLD = control_word(Command.HOLD)
_ACTIVE = control_word(Command.ENABLE_ACTIVE)
_RESET = control_word(Command.FAULT_RESET)
_LOWER = {_HOLD: _DISABLE, _ACTIVE: _HOLD}


class Phase(enum.Enum):
    CONNECTING = "CONNECTING"
    ARMING = "ARMING"
    RUNNING = "RUNNING"
    DISARMING = "DISARMING"
    DONE = "DONE"
    FAULT = "FAULT"


@dataclass(frozen=True)
class SessionLimits:
    position_limit_fraction: float = 0.9  # soft limit: fraction of the half stroke
    rate_limit_v_per_s: float = 2e4
    sensor_timeout_cycles: int = 3  # real time, cycles of PositionFeedback (GenMsgCycleTime)
    status_timeout_cycles: int = 3  # real time, cycles of DriveStatus (GenMsgCycleTime 10 ms)
    max_invalid_frames: int = 3  # consecutive frames of one message failing E2E -> FAULT
    max_delta_counter: int = 3  # counter jump still accepted: up to max_invalid_frames - 1 lost frames
    trace_limit: int | None = None  # keep only the last N trace samples; timing streamed (soak)
    lockstep_timeout_s: float = 0.5  # lock step, wall time
    lockstep_resend_s: float = 0.05  # the drive's re-send interval while waiting
    connect_timeout_s: float = 5.0
    arm_timeout_s: float = 2.0
    disarm_timeout_s: float = 1.0
    fault_reset: bool = True
    diag_every: int = 10


@dataclass(frozen=True)
class SessionFault:
    kind: str  # FaultCode name where one fits, else CONNECT_TIMEOUT, ARM_TIMEOUT, DRIVE_FAULT, ...
    detail: str
    phase: Phase
    t_s: float | None  # scenario time of the last sample, when RUNNING

    @property
    def message(self) -> str:
        where = f"at t={self.t_s:.3f} s" if self.t_s is not None else f"during {self.phase.value}"
        return f"FAULT {self.kind}: {self.detail} {where}"


def _pct(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def timing_summary(period_s: float, arrivals: list[float], sends: list[float], latencies: list[float],
                   missed: int, mode: str) -> dict[str, Any]:
    """Timing statistics in microseconds (JSON-ready, NaN where there is no data)."""
    a = np.asarray(arrivals, dtype=float)
    s = np.asarray(sends, dtype=float)
    lat = np.asarray(latencies, dtype=float) * 1e6
    out: dict[str, Any] = {"mode": mode, "period_us": period_s * 1e6, "samples": int(a.size)}
    for name, times in (("sample_period", a), ("loop_period", s)):
        d = np.diff(times) * 1e6 if times.size > 1 else np.zeros(0)
        dev = np.abs(d - period_s * 1e6)
        out[f"{name}_us"] = {
            "mean": float(d.mean()) if d.size else math.nan,
            "std": float(d.std()) if d.size else math.nan,
            "min": float(d.min()) if d.size else math.nan,
            "max": float(d.max()) if d.size else math.nan,
        }
        if mode == "lockstep":  # no clock to keep: the period is the round trip
            out[f"{name}_jitter_us"] = {"p99": math.nan, "max": math.nan}
        else:
            out[f"{name}_jitter_us"] = {"p99": _pct(dev, 99), "max": float(dev.max()) if dev.size else math.nan}
    out["latency_us"] = {
        "p50": _pct(lat, 50), "p99": _pct(lat, 99), "p999": _pct(lat, 99.9),
        "max": float(lat.max()) if lat.size else math.nan,
        "mean": float(lat.mean()) if lat.size else math.nan,
    }
    out["missed_deadlines"] = int(missed)
    out["deadline_us"] = period_s * 1e6
    # how often the default real-time supervision (3 periods) would have tripped
    gaps = np.diff(a) if a.size > 1 else np.zeros(0)
    out["sample_gaps_over_3_periods"] = int(np.count_nonzero(gaps > 3 * period_s)) if mode == "realtime" else 0
    return out


class ControllerSession:
    """Pure controller-side core (module docstring)."""

    def __init__(
        self,
        params: SystemParams | None,
        controller_kind: str,
        scenario: Scenario,
        period_s: float = 1e-3,
        mode: str = "realtime",
        codec: Codec | None = None,
        limits: SessionLimits | None = None,
        session_id: int | None = None,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, not {mode!r}")
        self.params = params or SystemParams()
        self.controller_kind = controller_kind
        self.controller = make_controller(controller_kind, self.params, period_s)
        self.scenario = scenario
        self.period_s = float(period_s)
        self.mode = mode
        self.lockstep = mode == "lockstep"
        self.limits = limits or SessionLimits()
        lim = self.limits
        if lim.max_invalid_frames < 1 or lim.sensor_timeout_cycles <= 0 or lim.status_timeout_cycles <= 0:
            raise ValueError("max_invalid_frames and the timeout cycles must be >= 1")
        self.e2e = E2ESession.controller(codec or Codec(), max_delta_counter=lim.max_delta_counter)
        codec = self.e2e.codec
        self._pos_id = codec.frame_id("PositionFeedback")
        self._press_id = codec.frame_id("PressureFeedback")
        self._status_id = codec.frame_id("DriveStatus")
        self._answer_id = codec.frame_id("SessionAnswer")
        self.command_id = codec.frame_id("DriveCommand")
        # session: id chosen when the drive's first DriveStatus shows which one it serves
        # (a different one, so the drive resets); fixed when given (replay of a log)
        if session_id is not None and not 1 <= int(session_id) <= 255:
            raise ValueError(f"session_id must be in 1..255, got {session_id!r}")
        self.session_id: int = 0 if session_id is None else int(session_id)
        self._session_fixed = session_id is not None
        self.identity = codec.identity
        self.session_answer = None  # the drive's accepted SessionAnswer
        self._request_s: float | None = None
        self._drive_seen_s: float | None = None  # the drive's first DriveStatus
        self._bound = False  # a DriveStatus of our session arrived: its feedback is ours
        self._wrong_session_run = 0
        # Receive timeouts from the DBC's cycle times (GenMsgCycleTime), which describe the
        # 1 ms design: at another loop period every frame's cycle scales with it.
        base = codec.cycle_time_s("DriveCommand") or 1e-3
        scale = self.period_s / base
        self.sensor_cycle_s = (codec.cycle_time_s("PositionFeedback") or base) * scale
        self.status_cycle_s = (codec.cycle_time_s("DriveStatus") or 10 * base) * scale
        self.sensor_timeout_s = lim.sensor_timeout_cycles * self.sensor_cycle_s
        self.status_timeout_s = lim.status_timeout_cycles * self.status_cycle_s
        self.n_samples = int(round(scenario.duration_s / self.period_s)) + 1
        self._usat = self.params.valve.saturation_v
        self._du_max = self.limits.rate_limit_v_per_s * self.period_s
        self._x_limit = self.limits.position_limit_fraction * self.params.cylinder.stroke_half_m

        self.phase = Phase.CONNECTING
        self.fault: SessionFault | None = None
        self.warnings: list[str] = []
        self.stop_signal: str | None = None
        self.drive_status: DriveStatus | None = None
        self.drive_fault_at_connect: str | None = None
        self._first_s: float | None = None
        self._phase_s: float | None = None
        self._pending_pos = None  # (PositionFeedback, arrival_s)
        self._last_index: int | None = None
        self._last_sample_s: float | None = None
        self._rejected_since: dict[str, int] = {}
        self._invalid_run: dict[int, int] = {}  # consecutive E2E failures per received message
        self._last_status_s: float | None = None  # arrival of the last accepted DriveStatus
        self._samples_seen = 0
        self._arrivals_check: list[float] = []
        self._last_word = _DISABLE
        self._last_command: DriveCommand | None = None
        self._last_command_s: float | None = None
        self._arm_target: int | None = None
        self._arm_since = 0
        self._fault_resets = 0
        self._last_reset_sample = -(10**9)
        self._active_seen = False
        # running
        self._k = 0
        self._start_m = 0.0
        self.t0_sample_index: int | None = None
        self._u_prev = 0.0
        self._awaiting_send: float | None = None
        limit = lim.trace_limit
        self._rows: dict[str, Any] = {name: ([] if limit is None else deque(maxlen=int(limit)))
                                      for name in TRACE_FIELDS + EXTRA_TRACE_FIELDS}
        # counters and timing
        self.counters = {
            "stale_samples": 0, "lost_samples": 0, "unpaired_frames": 0, "resent_commands": 0,
            "saturated_commands": 0, "rate_limited_commands": 0, "status_frames": 0,
            "fault_resets": 0, "rejected_frames": 0, "max_invalid_run": 0,
            "session_requests": 0, "frames_before_session": 0, "wrong_session_frames": 0,
        }
        self._timing = _TimingRecorder(self.period_s, streaming=limit is not None)
        self._missed = 0
        self._last_period_us = 0.0
        self._last_latency_us = 0.0

    # -- outcome ------------------------------------------------------------------

    @property
    def finished(self) -> bool:
        return self.phase in (Phase.DONE, Phase.FAULT)

    @property
    def completed(self) -> bool:
        """The whole scenario ran and the drive was brought back (or disarm timed out)."""
        return self.phase is Phase.DONE and self._k >= self.n_samples and self.stop_signal is None

    @property
    def exit_status(self) -> int:
        if self.fault is not None and self.fault.kind in USAGE_FAULTS and self.stop_signal is None:
            return 2
        if self.stop_signal == "SIGINT":
            return 130
        if self.stop_signal == "SIGTERM":
            return 143
        return 0 if self.completed else 1

    @property
    def scenario_time_s(self) -> float | None:
        return (self._k - 1) * self.period_s if self._k > 0 else None

    # -- inputs -------------------------------------------------------------------

    def on_frame(self, arbitration_id: int, data: bytes, arrival_s: float) -> list[tuple[int, bytes]]:
        if self._first_s is None:
            self._first_s = self._phase_s = arrival_s
        if self.finished:
            return []
        decoded = self.e2e.decode(arbitration_id, data)
        if not self._bound and arbitration_id in (self._pos_id, self._press_id):
            # feedback before the drive confirmed our session: the previous session's
            self.counters["frames_before_session"] += 1
            if (arbitration_id == self._press_id and self._drive_seen_s is not None and self._request_s is None
                    and self.phase is Phase.CONNECTING):
                return self._request(arrival_s)  # after the drive's batch (status, sensors), as commands are
            return []
        if arbitration_id == self._pos_id:
            if decoded.record is None:
                return self._note_rejected(decoded, arbitration_id, arrival_s)
            self._invalid_run[arbitration_id] = 0
            if self._pending_pos is not None:
                self.counters["unpaired_frames"] += 1
            self._pending_pos = (decoded.record, arrival_s)
            return []
        if arbitration_id == self._press_id:
            pending, self._pending_pos = self._pending_pos, None
            if decoded.record is None:  # the sample is not received
                return self._note_rejected(decoded, arbitration_id, arrival_s)
            self._invalid_run[arbitration_id] = 0
            if pending is None:
                self.counters["unpaired_frames"] += 1
                return []
            return self._on_sample(pending[0], decoded.record, pending[1], arrival_s)
        if arbitration_id == self._status_id:
            if decoded.record is None:
                return self._note_rejected(decoded, arbitration_id, arrival_s)
            self._invalid_run[arbitration_id] = 0
            st = decoded.record
            if not self._bound:
                return self._on_status_before_session(st, arrival_s)
            if st.session_id != self.session_id:
                return self._on_wrong_session(st, arrival_s)
            self._wrong_session_run = 0
            self._last_status_s = arrival_s
            return self._on_status(st, arrival_s)
        if arbitration_id == self._answer_id and decoded.record is not None:
            return self._on_answer(decoded.record, arrival_s)
        return []

    # -- session handshake --------------------------------------------------------

    def _request(self, now_s: float) -> list[tuple[int, bytes]]:
        self._request_s = now_s
        self.counters["session_requests"] += 1
        kind, fingerprint = self.identity.wire
        return [self.e2e.encode(SessionRequest(self.session_id, fingerprint, kind))]

    def _on_status_before_session(self, st: DriveStatus, now_s: float) -> list[tuple[int, bytes]]:
        if self.phase is not Phase.CONNECTING:
            return []
        if self.session_answer is not None and st.session_id == self.session_id:
            self._bound = True
            self._last_status_s = now_s
            return self._on_status(st, now_s)
        self.counters["frames_before_session"] += 1
        if self._request_s is None and self._drive_seen_s is None:
            # the drive is there: open a session it does not serve yet, with the next
            # PressureFeedback (or the next tick)
            self._drive_seen_s = now_s
            if not self._session_fixed:
                self.session_id = st.session_id % 255 + 1  # 1..255, never the drive's current one
        return []

    def _on_answer(self, answer, now_s: float) -> list[tuple[int, bytes]]:
        if self.phase is not Phase.CONNECTING or self._request_s is None:
            return []
        if answer.session_id != self.session_id:
            self.counters["wrong_session_frames"] += 1
            return []
        mine = self.identity
        theirs = describe_wire_identity(answer.identity_kind, answer.fingerprint)
        if answer.result == SessionResult.PROTOCOL_MISMATCH or not mine.matches(answer.identity_kind,
                                                                               answer.fingerprint):
            return self._fault("PROTOCOL_MISMATCH", f"the drive speaks protocol {theirs}, this controller "
                               f"{mine.text} ({mine.source}): both sides need the same DBC; nothing was armed",
                               now_s)
        if answer.result == SessionResult.BUSY:
            return self._fault("SESSION_BUSY", f"the drive refused session {self.session_id}: it is armed by "
                               f"another controller", now_s)
        if answer.result != SessionResult.ACCEPTED:
            return self._fault("SESSION_REFUSED", f"the drive answered session {self.session_id} with result "
                               f"{answer.result}", now_s)
        if self.session_answer is None:
            self.session_answer = answer
            if answer.plant_state == PlantState.KEPT:
                self.warnings.append("the drive kept its plant state from an earlier session (target "
                                     "--keep-plant-state): this run does not start from the initial state")
        return []

    def _on_wrong_session(self, st: DriveStatus, now_s: float) -> list[tuple[int, bytes]]:
        """A DriveStatus of another session after ours was confirmed: rejected and counted;
        `max_invalid_frames` in a row: the drive serves someone else now."""
        self.counters["wrong_session_frames"] += 1
        self.e2e.violations["WRONG_SESSION"] += 1
        self._rejected_since["WRONG_SESSION"] = self._rejected_since.get("WRONG_SESSION", 0) + 1
        self._wrong_session_run += 1
        if self._wrong_session_run >= self.limits.max_invalid_frames:
            return self._fault("SESSION_LOST", f"the drive reports session {st.session_id}, not ours "
                               f"({self.session_id}), {self._wrong_session_run} times in a row", now_s)
        return []

    def session_summary(self) -> dict[str, Any]:
        a = self.session_answer
        plant = None if a is None else ("kept" if a.plant_state == PlantState.KEPT else "fresh")
        return {"id": self.session_id, "identity": self.identity.to_dict(),
                "drive_identity": None if a is None else describe_wire_identity(a.identity_kind, a.fingerprint),
                "accepted": a is not None, "plant": plant}

    def on_tick(self, now_s: float) -> list[tuple[int, bytes]]:
        if self._first_s is None:
            self._first_s = self._phase_s = now_s
        phase = self.phase
        if phase in (Phase.DONE, Phase.FAULT):
            return []
        lim = self.limits
        if phase is Phase.CONNECTING:
            if now_s - self._first_s > lim.connect_timeout_s:
                if self._request_s is not None:
                    return self._fault("CONNECT_TIMEOUT", f"the drive did not open session {self.session_id} "
                                       f"within {lim.connect_timeout_s:g} s (no SessionAnswer, or no DriveStatus "
                                       f"of the session after it): does it run this protocol version?")
                return self._fault("CONNECT_TIMEOUT",
                                   f"no DriveStatus within {lim.connect_timeout_s:g} s: is `ehs-hil target` "
                                   f"running on this bus (same interface, channel and --mode)?")
            if self._request_s is not None and now_s - self._request_s >= SESSION_REQUEST_INTERVAL_S:
                return self._request(now_s)  # unanswered (lost, or the drive was busy): again
            if (self._request_s is None and self._drive_seen_s is not None
                    and now_s - self._drive_seen_s >= self.sensor_cycle_s):
                return self._request(now_s)  # no sensor frame after the drive's status: ask anyway
            return []
        ref = self._last_sample_s if self._last_sample_s is not None else self._phase_s
        elapsed = now_s - ref
        if self.lockstep:
            if elapsed > lim.lockstep_timeout_s:
                return self._fault("SENSOR_TIMEOUT", f"no {self._missing_frame()} for {elapsed:.2f} s "
                                   f"(lock step, timeout {lim.lockstep_timeout_s:g} s){self._rejected_text()}")
        elif elapsed > self.sensor_timeout_s:
            cycles = int(elapsed / self.sensor_cycle_s)
            return self._fault("SENSOR_TIMEOUT", f"no {self._missing_frame()} for {cycles} cycles "
                               f"({elapsed * 1e3:.1f} ms){self._rejected_text()}")
        if phase in (Phase.ARMING, Phase.RUNNING) and self._last_status_s is not None:
            quiet = now_s - self._last_status_s
            limit = lim.lockstep_timeout_s if self.lockstep else self.status_timeout_s
            if quiet > limit:
                return self._fault("STATUS_TIMEOUT", f"no DriveStatus for {quiet * 1e3:.1f} ms (timeout "
                                   f"{limit * 1e3:g} ms: {lim.status_timeout_cycles if not self.lockstep else 'lock step'}"
                                   f"{' cycles of ' + format(self.status_cycle_s * 1e3, 'g') + ' ms' if not self.lockstep else ''})"
                                   f"{self._rejected_text()}")
        if phase is Phase.ARMING and now_s - self._phase_s > lim.arm_timeout_s:
            state = self.drive_status.drive_state.name if self.drive_status else "unknown"
            return self._fault("ARM_TIMEOUT", f"drive did not reach ACTIVE within {lim.arm_timeout_s:g} s (state {state})")
        if phase is Phase.DISARMING and now_s - self._phase_s > lim.disarm_timeout_s:
            self.warnings.append(f"drive did not confirm DISABLED within {lim.disarm_timeout_s:g} s")
            self._enter(Phase.DONE, now_s)
        return []

    def next_deadline_s(self) -> float | None:
        """Latest time the shell must call on_tick (the sensor-timeout instant)."""
        if self.finished or self.phase is Phase.CONNECTING:
            return None
        ref = self._last_sample_s if self._last_sample_s is not None else self._phase_s
        if ref is None:
            return None
        if self.lockstep:
            deadline = ref + self.limits.lockstep_timeout_s
            if self._last_status_s is not None and self.phase in (Phase.ARMING, Phase.RUNNING):
                deadline = min(deadline, self._last_status_s + self.limits.lockstep_timeout_s)
            return deadline
        deadline = ref + self.sensor_timeout_s
        if self._last_status_s is not None and self.phase in (Phase.ARMING, Phase.RUNNING):
            deadline = min(deadline, self._last_status_s + self.status_timeout_s)
        return deadline

    def expected_sample_s(self) -> float | None:
        """Real time: when the next sensor sample is due (last arrival + one period)."""
        if self.lockstep or self._last_sample_s is None or self.finished or self.phase is Phase.CONNECTING:
            return None
        return self._last_sample_s + self.period_s

    def command_sent(self, sent_s: float) -> None:
        """The shell sent the DriveCommand the last sample produced, at `sent_s`."""
        arrival, self._awaiting_send = self._awaiting_send, None
        if arrival is None:
            return
        latency = sent_s - arrival
        if self._timing.last_send is not None:
            self._last_period_us = (sent_s - self._timing.last_send) * 1e6
        self._timing.sent(sent_s, latency)
        self._last_latency_us = latency * 1e6
        if latency > self.period_s:
            self._missed += 1
        if self._rows["latency_s"]:
            self._rows["latency_s"][-1] = latency

    def stop(self, signal_name: str, now_s: float) -> list[tuple[int, bytes]]:
        """SIGINT/SIGTERM: null command and DISABLE now; then DISARMING until DISABLED."""
        self.stop_signal = signal_name
        if self.finished:
            return []
        frames = [self._command(_DISABLE, 0.0)]
        if self.phase is Phase.CONNECTING:
            self._enter(Phase.DONE, now_s)
        else:
            self._enter(Phase.DISARMING, now_s)
        return frames

    # -- internals ----------------------------------------------------------------

    def _enter(self, phase: Phase, now_s: float | None) -> None:
        if phase is not self.phase:
            log.debug("phase %s -> %s", self.phase.value, phase.value)
        self.phase = phase
        self._phase_s = now_s

    def _fault(self, kind: str, detail: str, now_s: float | None = None) -> list[tuple[int, bytes]]:
        self.fault = SessionFault(kind, detail, self.phase, self.scenario_time_s if self._k else None)
        log.info("%s", self.fault.message)  # the shell prints it (one line)
        self._enter(Phase.FAULT, now_s)
        return [self._command(_DISABLE, 0.0)]

    def _command(self, word: int, valve_v: float, echo: int = 0) -> tuple[int, bytes]:
        """A DriveCommand; `echo`: sample_echo_for(the sample it answers), 0 for the null
        command of a fault or a stop (answers no sample, so the drive never rejects it as late)."""
        cmd = DriveCommand(word, valve_v, echo, self.session_id)
        self._last_word = word
        self._last_command = cmd
        return self.e2e.encode(cmd)

    def _note_rejected(self, decoded, arbitration_id: int, now_s: float) -> list[tuple[int, bytes]]:
        """A frame of a received message failed its checks: counted, not received; the
        `max_invalid_frames`-th in a row of one message is a FAULT named after the cause."""
        status = decoded.status
        kind = "MALFORMED" if status is None or status.accepted else status.name
        self._rejected_since[kind] = self._rejected_since.get(kind, 0) + 1
        self.counters["rejected_frames"] += 1
        run = self._invalid_run.get(arbitration_id, 0) + 1
        self._invalid_run[arbitration_id] = run
        if run > self.counters["max_invalid_run"]:
            self.counters["max_invalid_run"] = run
        if run >= self.limits.max_invalid_frames and self.phase is not Phase.CONNECTING:
            name = decoded.name or f"0x{arbitration_id:X}"
            return self._fault(_E2E_FAULT_KIND.get(kind, "INVALID_FRAMES"),
                               f"{run} {name} frames in a row failed their checks (last {kind})"
                               f"{self._rejected_text()}", now_s)
        return []

    def _rejected_text(self) -> str:
        if not self._rejected_since:
            return ""
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(self._rejected_since.items()))
        return f"; rejected frames: {kinds}"

    def _missing_frame(self) -> str:
        return "PressureFeedback" if self._pending_pos is not None else "PositionFeedback"

    def _on_status(self, st: DriveStatus, now_s: float) -> list[tuple[int, bytes]]:
        self.drive_status = st
        self.counters["status_frames"] += 1
        state = st.drive_state
        phase = self.phase
        if phase is Phase.CONNECTING:
            log.info("drive found: %s", state.name)
            if state is DriveState.FAULT:
                self.drive_fault_at_connect = _fault_name(st.fault_code)
            self._enter(Phase.ARMING, now_s)
            self._last_sample_s = None
        elif phase is Phase.ARMING:
            if state is DriveState.ACTIVE:
                self._active_seen = True
        elif phase is Phase.RUNNING:
            if state is DriveState.FAULT:
                return self._fault("DRIVE_FAULT", f"drive reported FAULT {_fault_name(st.fault_code)} "
                                   f"(code {st.fault_code})", now_s)
            if state is not DriveState.ACTIVE:
                return self._fault("DRIVE_STATE", f"drive left ACTIVE, now {state.name} "
                                   f"(fault code {_fault_name(st.fault_code)})", now_s)
        elif phase is Phase.DISARMING:
            if state in (DriveState.DISABLED, DriveState.INIT):
                self._enter(Phase.DONE, now_s)
            elif state is DriveState.FAULT:
                self.warnings.append(f"drive reported FAULT {_fault_name(st.fault_code)} while disabling")
                self._enter(Phase.DONE, now_s)
        return []

    def _on_sample(self, pos, press, arrival_s: float, now_s: float) -> list[tuple[int, bytes]]:
        idx = pos.sample_index
        if self._last_index is not None:
            delta = (idx - self._last_index) % SAMPLE_MODULO
            if delta == 0 or delta > SAMPLE_MODULO // 2:
                self.counters["stale_samples"] += 1
                if (self.lockstep and self._last_command is not None and self.phase is not Phase.CONNECTING
                        and now_s - (self._last_command_s or now_s) >= 0.75 * self.limits.lockstep_resend_s):
                    self.counters["resent_commands"] += 1
                    self._last_command_s = now_s
                    return [self.e2e.encode(self._last_command)]
                return []
            if self.lockstep and self._last_command is None:
                return self._fault("MODE_MISMATCH", "the drive advanced without a command: it is not in lock "
                                   "step (start `ehs-hil target --mode lockstep`, or run with --mode realtime)", now_s)
            if delta > 1:
                if self.lockstep and self.phase is Phase.RUNNING:
                    return self._fault("SEQUENCE", f"lock-step SampleIndex jumped from {self._last_index} to {idx}", now_s)
                self.counters["lost_samples"] += delta - 1
        self._last_index = idx
        self._last_sample_s = arrival_s
        self._rejected_since.clear()
        self._samples_seen += 1
        if not self.lockstep and len(self._arrivals_check) <= MODE_CHECK_SAMPLES:
            self._arrivals_check.append(arrival_s)
            if len(self._arrivals_check) == MODE_CHECK_SAMPLES + 1:
                # the mean rate: a drive catching up after a stall sends a burst, but its
                # absolute clock keeps the mean at one period
                a = self._arrivals_check
                mean = (a[-1] - a[0]) / MODE_CHECK_SAMPLES
                if not 0.6 * self.period_s < mean < 1.6 * self.period_s:
                    return self._fault("MODE_MISMATCH", f"the drive sends a sample every {mean * 1e3:.3f} ms, "
                                       f"not every {self.period_s * 1e3:g} ms: use the same --mode and --period-s "
                                       f"on both sides", now_s)
        phase = self.phase
        if phase is Phase.CONNECTING:
            return []
        if phase is not Phase.DISARMING and abs(pos.position_m) > self._x_limit:
            return self._fault("POSITION_LIMIT", f"position {pos.position_m * 1e3:+.3f} mm is beyond the soft "
                               f"limit +-{self._x_limit * 1e3:.1f} mm", now_s)
        if phase is Phase.ARMING:
            if not self._active_seen:
                word = self._arm_word(now_s)
                if isinstance(word, list):  # faulted: the null command
                    return word
                self._last_command_s = now_s
                return [self._command(word, 0.0, sample_echo_for(idx))]
            self._enter(Phase.RUNNING, now_s)
            self.controller.reset(pos.position_m)
            self._start_m = pos.position_m
            self.t0_sample_index = idx
            log.info("RUNNING from sample %d at %.9f m", idx, pos.position_m)
        if self.phase is Phase.RUNNING:
            return self._run_sample(pos, press, arrival_s, now_s)
        # DISARMING
        self._last_command_s = now_s
        return [self._command(_DISABLE, 0.0, sample_echo_for(idx))]

    def _arm_word(self, now_s: float) -> int | list[tuple[int, bytes]]:
        st = self.drive_status
        state = st.drive_state
        n = self._samples_seen
        if state is DriveState.FAULT:
            name = _fault_name(st.fault_code)
            if not self.limits.fault_reset:
                return self._fault("DRIVE_FAULT", f"drive is in FAULT {name} (code {st.fault_code}); run "
                                   f"without --no-fault-reset to reset it", now_s)
            if self._last_word & ControlBit.FAULT_RESET:
                return _DISABLE  # let the bit fall so the next reset is a rising edge
            if n - self._last_reset_sample > ARM_RETRY_SAMPLES:
                if self._fault_resets >= MAX_FAULT_RESETS:
                    return self._fault("DRIVE_FAULT", f"drive stays in FAULT {name} after "
                                       f"{self._fault_resets} fault resets", now_s)
                self._fault_resets += 1
                self.counters["fault_resets"] = self._fault_resets
                self._last_reset_sample = n
                log.info("drive in FAULT %s: fault reset %d", name, self._fault_resets)
                return _RESET
            return _DISABLE
        target = {DriveState.INIT: _DISABLE, DriveState.DISABLED: _HOLD, DriveState.HOLD: _ACTIVE}.get(state, _DISABLE)
        if target != self._arm_target:
            self._arm_target = target
            self._arm_since = n
        elif target in _LOWER and n - self._arm_since > ARM_RETRY_SAMPLES:
            self._arm_since = n  # edge lost: drop one level for one frame, then rise again
            return _LOWER[target]
        return target

    def _run_sample(self, pos, press, arrival_s: float, now_s: float) -> list[tuple[int, bytes]]:
        k = self._k
        t = k * self.period_s
        x = pos.position_m
        setpoint = self._start_m + self.scenario.setpoint(t)
        out = self.controller.update(Measurement(x, press.p1_pa, press.p2_pa, press.ps_pa), setpoint)
        u = out.command_v
        if not math.isfinite(u):
            self._k += 1
            return self._fault("CONTROLLER", f"controller gave a non-finite command {u!r}", now_s)
        if u > self._usat or u < -self._usat:
            u = self._usat if u > 0 else -self._usat
            self.counters["saturated_commands"] += 1
        elif out.saturated:
            self.counters["saturated_commands"] += 1
        du = u - self._u_prev
        if du > self._du_max or du < -self._du_max:
            u = self._u_prev + (self._du_max if du > 0 else -self._du_max)
            self.counters["rate_limited_commands"] += 1
        self._u_prev = u
        frames = [self._command(_ACTIVE, u, sample_echo_for(pos.sample_index))]
        self._last_command_s = now_s
        self._awaiting_send = arrival_s
        self._timing.arrival(arrival_s)
        rows = self._rows
        nan = math.nan
        for name, value in (
            ("time_s", t), ("setpoint_m", setpoint), ("reference_m", out.reference_m), ("position_m", x),
            ("measured_position_m", x), ("velocity_m_per_s", nan),
            ("velocity_estimate_m_per_s", out.velocity_estimate_m_per_s), ("command_v", u),
            ("p1_pa", press.p1_pa), ("p2_pa", press.p2_pa), ("hydraulic_force_n", out.hydraulic_force_n),
            ("friction_force_n", nan), ("friction_estimate_n", out.friction_estimate_n), ("z_m", nan),
            ("z0_hat_m", out.z0_hat_m), ("z1_hat_m", out.z1_hat_m), ("sigma0_hat", out.sigma0_hat),
            ("sigma1_hat", out.sigma1_hat), ("beta_hat", out.beta_hat), ("sample_index", pos.sample_index),
            ("latency_s", nan),
        ):
            rows[name].append(value)
        if k % self.limits.diag_every == 0:
            i12 = k % 4096
            frames += [
                self.e2e.encode(ControllerDiagTracking(out.tracking_error_m, out.friction_estimate_n, i12)),
                self.e2e.encode(ControllerDiagObserver(out.z0_hat_m, out.z1_hat_m, i12)),
                self.e2e.encode(ControllerDiagAdaptation(out.sigma0_hat, out.sigma1_hat, out.beta_hat)),
                self.e2e.encode(ControllerDiagTiming(self._last_period_us, self._last_latency_us, self._missed)),
            ]
        self._k = k + 1
        if self._k >= self.n_samples:
            self._enter(Phase.DISARMING, now_s)
        return frames

    # -- results ------------------------------------------------------------------

    def trace(self) -> dict[str, np.ndarray]:
        return {name: np.asarray(values, dtype=float) for name, values in self._rows.items()}

    def timing(self) -> dict[str, Any]:
        return self._timing.summary(self._missed, self.mode)

    def metrics(self) -> dict[str, Any]:
        """scenario_metrics over the samples run so far ({} with fewer than 10, or when
        `trace_limit` dropped the start of the trace)."""
        tr = self.trace()
        if tr["time_s"].size < 10 or tr["time_s"].size < self._k:
            return {}
        start = self._start_m
        try:
            return scenario_metrics(self.scenario, tr["time_s"], tr["position_m"] - start,
                                    tr["setpoint_m"] - start, tr["command_v"])
        except ValueError:
            return {}

    def result(self) -> dict[str, Any]:
        """Everything a run reports (metrics, timing, E2E, counters, outcome); no trace."""
        status = "completed" if self.completed else ("stopped" if self.stop_signal else "fault")
        return {
            "status": status,
            "exit_status": self.exit_status,
            "fault": None if self.fault is None else {
                "kind": self.fault.kind, "detail": self.fault.detail, "phase": self.fault.phase.value,
                "t_s": self.fault.t_s, "message": self.fault.message},
            "stop_signal": self.stop_signal,
            "warnings": list(self.warnings),
            "mode": self.mode,
            "period_s": self.period_s,
            "controller": self.controller_kind,
            "scenario": self.scenario.describe(),
            "samples_run": self._k,
            "samples_planned": self.n_samples,
            "t0_sample_index": self.t0_sample_index,
            "start_position_m": self._start_m,
            "drive_fault_at_connect": self.drive_fault_at_connect,
            "metrics": self.metrics(),
            "timing": self.timing(),
            "e2e": {"violations": dict(self.e2e.violations), "lost_frames": self.e2e.lost_frames,
                    "ignored_frames": self.e2e.ignored},
            "counters": dict(self.counters),
            "supervision": {
                "sensor_timeout_s": self.lockstep and self.limits.lockstep_timeout_s or self.sensor_timeout_s,
                "status_timeout_s": self.lockstep and self.limits.lockstep_timeout_s or self.status_timeout_s,
                "max_invalid_frames": self.limits.max_invalid_frames,
                "max_delta_counter": self.limits.max_delta_counter,
                "trace_limit": self.limits.trace_limit,
            },
            "drive_rejected_frames": None if self.drive_status is None else self.drive_status.rejected_frames,
            "session": self.session_summary(),
        }


_E2E_FAULT_KIND = {"WRONG_CRC": "E2E_CRC", "REPEATED": "E2E_COUNTER", "WRONG_SEQUENCE": "E2E_COUNTER",
                   "WRONG_LENGTH": "INVALID_FRAMES", "MALFORMED": "INVALID_FRAMES"}


class StreamStats:
    """Running count, mean, std, min, max, and a histogram in 1-us bins for percentiles."""

    BINS = 1 << 16  # 65.5 ms; larger values land in the last bin (the max stays exact)

    __slots__ = ("n", "mean", "m2", "min", "max", "hist", "hmax")

    def __init__(self) -> None:
        self.n = 0
        self.mean = self.m2 = 0.0
        self.min, self.max = math.inf, -math.inf
        self.hist = np.zeros(self.BINS + 1, dtype=np.int64)
        self.hmax = -math.inf

    def add(self, value: float, hist_value: float) -> None:
        self.n += 1
        delta = value - self.mean
        self.mean += delta / self.n
        self.m2 += delta * (value - self.mean)
        if value < self.min:
            self.min = value
        if value > self.max:
            self.max = value
        if hist_value > self.hmax:
            self.hmax = hist_value
        i = int(hist_value) if hist_value > 0 else 0
        self.hist[i if i < self.BINS else self.BINS] += 1

    def __repr__(self) -> str:  # JSON writers fall back to repr: keep it a readable summary
        return f"StreamStats(n={self.n}, mean={self.mean:.6g}, max={self.max:.6g})"

    def stats(self) -> dict[str, float]:
        if not self.n:
            return {"mean": math.nan, "std": math.nan, "min": math.nan, "max": math.nan}
        return {"mean": self.mean, "std": math.sqrt(self.m2 / self.n), "min": self.min, "max": self.max}

    def percentile(self, q: float) -> float:
        if not self.n:
            return math.nan
        cum = np.cumsum(self.hist)
        i = int(np.searchsorted(cum, q / 100.0 * self.n))
        return min(i + 0.5, self.hmax) if i < self.BINS else self.hmax


class _TimingRecorder:
    """Sample arrivals, command sends and latencies for the timing summary: every value
    (default, exact percentiles), or with `streaming` running sums and 1-us histograms, so
    memory stays flat however long the run (SessionLimits.trace_limit, soak runs)."""

    def __init__(self, period_s: float, streaming: bool = False) -> None:
        self.period_s = period_s
        self.streaming = streaming
        self.arrivals: list[float] = []
        self.sends: list[float] = []
        self.latencies: list[float] = []
        self.last_arrival: float | None = None
        self.last_send: float | None = None
        self.n_arrivals = 0
        self.gaps_over_3 = 0
        if streaming:
            self._arr, self._snd, self._lat = StreamStats(), StreamStats(), StreamStats()

    def arrival(self, a: float) -> None:
        if self.streaming:
            if self.last_arrival is not None:
                d = (a - self.last_arrival) * 1e6
                self._arr.add(d, abs(d - self.period_s * 1e6))
                if a - self.last_arrival > 3 * self.period_s:
                    self.gaps_over_3 += 1
        else:
            self.arrivals.append(a)
        self.last_arrival = a
        self.n_arrivals += 1

    def sent(self, s: float, latency: float) -> None:
        if self.streaming:
            if self.last_send is not None:
                d = (s - self.last_send) * 1e6
                self._snd.add(d, abs(d - self.period_s * 1e6))
            self._lat.add(latency * 1e6, latency * 1e6)
        else:
            self.sends.append(s)
            self.latencies.append(latency)
        self.last_send = s

    def summary(self, missed: int, mode: str) -> dict[str, Any]:
        if not self.streaming:
            return timing_summary(self.period_s, self.arrivals, self.sends, self.latencies, missed, mode)
        out: dict[str, Any] = {"mode": mode, "period_us": self.period_s * 1e6, "samples": self.n_arrivals,
                               "streamed": True}
        for name, st in (("sample_period", self._arr), ("loop_period", self._snd)):
            out[f"{name}_us"] = st.stats()
            if mode == "lockstep":
                out[f"{name}_jitter_us"] = {"p99": math.nan, "max": math.nan}
            else:
                out[f"{name}_jitter_us"] = {"p99": st.percentile(99), "max": st.hmax if st.n else math.nan}
        lat = self._lat
        out["latency_us"] = {"p50": lat.percentile(50), "p99": lat.percentile(99), "p999": lat.percentile(99.9),
                             "max": lat.max if lat.n else math.nan, "mean": lat.mean if lat.n else math.nan}
        out["missed_deadlines"] = int(missed)
        out["deadline_us"] = self.period_s * 1e6
        out["sample_gaps_over_3_periods"] = self.gaps_over_3 if mode == "realtime" else 0
        return out


def _fault_name(code: int) -> str:
    try:
        return FaultCode(code).name
    except ValueError:
        return f"UNKNOWN_{code}"
