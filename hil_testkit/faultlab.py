"""The virtual drive and the controller session in one closed loop, with a fault injector
between them, on simulated time: deterministic fault scenarios for the tests and
tools/fault_table.py.

    from hil_testkit.faultlab import run_lab
    run = run_lab(["silence:dir=to_drive,after_s=0.15"])
    run.drive_fault            # (t_s, FaultCode) of the drive's first FAULT, or None
    run.controller_fault       # the session's SessionFault (run.controller_fault_s: when)
    run.valve_null_s           # from when on the drive's valve stayed at null (None: it did not)
    run.outcome                # "completed", "stopped: FAULT E2E_CRC", ...

What runs is exactly what runs over a bus: `DriveNode` in real time (or lock step) and
`ControllerSession`, frames as bytes, each frame through `FaultInjector` (directions
`to_drive` / `to_controller`) and then a fixed transport delay per hop (`hop_s`, 100 us:
a command reaches the drive 200 us after its sample, as on udp_multicast here). Time moves
in steps of period/20; the drive ticks every period, the session is supervised every step.
Nothing depends on the machine's load, so every figure in docs/faults.md is reproducible.

Process-level events have their pure equivalents: `kill_controller_s` (the controller stops
sending and supervising, as SIGKILL), `kill_drive_s` (the drive stops), `sigint_s`
(`session.stop("SIGINT")`). `sessions=2` starts a new controller session (a new `ehs-hil
run`) `restart_after_s` after the first one ended: the recovery path through FAULT_RESET.

The project's dependency direction holds: sim_target uses ehs_hil, never the reverse.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Iterable

from ehs_hil import scenarios
from ehs_hil.faults import FaultInjector, FaultSpec
from ehs_hil.physics.params import SystemParams
from ehs_hil.protocol import Codec, DriveState, FaultCode
from ehs_hil.session import ControllerSession, Phase, SessionLimits

from sim_target.node import DriveNode

__all__ = ["LabRun", "run_lab", "DEFAULT_SCENARIO", "STEPS_PER_PERIOD"]

STEPS_PER_PERIOD = 20
DEFAULT_SCENARIO = scenarios.step(duration_s=0.3)
_CODEC: Codec | None = None


def _codec() -> Codec:
    global _CODEC
    if _CODEC is None:
        _CODEC = Codec()
    return _CODEC


@dataclass
class LabRun:
    """What happened (module docstring); times in seconds of simulated time."""

    sessions: list[ControllerSession]
    node: DriveNode
    injector: FaultInjector
    period_s: float
    t_end_s: float
    drive_states: list[tuple[float, DriveState, FaultCode]] = field(default_factory=list)
    valve: list[tuple[float, float]] = field(default_factory=list)  # (t, setpoint) at every change
    phases: list[tuple[float, int, Phase]] = field(default_factory=list)  # (t, session number, phase)
    controller_fault_s: float | None = None
    commands_applied_at: list[float] = field(default_factory=list)  # DriveCommands the drive accepted
    running_s: float | None = None  # first RUNNING
    killed: dict[str, float] = field(default_factory=dict)  # process events (and injected frames) by time
    sent: list[tuple[float, int, bytes]] = field(default_factory=list)  # every frame the controller(s) sent
    ended: list[float] = field(default_factory=list)  # when each session finished (DONE / FAULT) or was killed

    def session_end_s(self, index: int = 0) -> float | None:
        return self.ended[index] if index < len(self.ended) else None

    def commands_sent(self) -> list[tuple[float, Any]]:
        """(t, DriveCommand) for every command the controller sent (before any fault)."""
        cid = self.session.command_id
        codec = self.session.e2e.codec
        return [(t, codec.decode(aid, data).record) for t, aid, data in self.sent if aid == cid]

    @property
    def session(self) -> ControllerSession:
        return self.sessions[0]

    @property
    def controller_fault(self):
        return self.session.fault

    @property
    def drive_fault(self) -> tuple[float, FaultCode] | None:
        for t, state, code in self.drive_states:
            if state is DriveState.FAULT:
                return t, code
        return None

    @property
    def valve_null_s(self) -> float | None:
        """Start of the final stretch with the valve at null (None: it ended non-null)."""
        if not self.valve or self.valve[-1][1] != 0.0:
            return None
        t = self.valve[-1][0]
        return t

    def onset_s(self) -> float | None:
        """When the first fault first touched a frame (or the first process event)."""
        times = [f["first_s"] for f in self.injector.summary()["faults"] if f["first_s"] is not None and f["affected"]]
        times += list(self.killed.values())
        return min(times) if times else None

    def last_command_applied_before(self, t_s: float) -> float | None:
        before = [t for t in self.commands_applied_at if t <= t_s]
        return before[-1] if before else None

    @property
    def outcome(self) -> str:
        s = self.sessions[-1]
        if s.completed:
            return "completed" + (" after a new run" if len(self.sessions) > 1 else "")
        if s.stop_signal:
            return f"stopped by {s.stop_signal}"
        if s.fault is not None:
            return f"stopped: FAULT {s.fault.kind}"
        return f"unfinished ({s.phase.value})"

    def summary(self) -> dict[str, Any]:
        onset = self.onset_s()
        df = self.drive_fault
        s = self.session
        return {
            "outcome": self.outcome,
            "onset_s": onset,
            "drive_fault": None if df is None else {"t_s": df[0], "code": df[1].name},
            "controller_fault": None if s.fault is None else {"t_s": self.controller_fault_s, "kind": s.fault.kind,
                                                               "message": s.fault.message},
            "valve_null_s": self.valve_null_s,
            "samples_run": s._k,
            "controller_violations": {k: v for k, v in s.e2e.violations.items() if v},
            "drive_violations": {k: v for k, v in self.node.e2e.violations.items() if v},
            "injector": self.injector.summary()["directions"],
        }


def lab_params(hop_s: float, base: SystemParams | None = None) -> SystemParams:
    """The controller's parameters for the lab: it corrects the lab's transport delay (two hops)."""
    return (base or SystemParams()).replace(controller__command_delay_s=2 * hop_s)


def run_lab(
    faults: Iterable[FaultSpec | str] = (),
    *,
    scenario=None,
    controller: str = "compensated",
    mode: str = "realtime",
    period_s: float = 1e-3,
    seed: int = 0,
    hop_s: float = 100e-6,
    limits: SessionLimits | None = None,
    command_timeout_s: float | None = None,
    params: SystemParams | None = None,
    kill_controller_s: float | None = None,
    kill_drive_s: float | None = None,
    sigint_s: float | None = None,
    sessions: int = 1,
    restart_after_s: float = 0.05,
    linger_s: float = 0.05,
    max_s: float = 5.0,
    codec: Codec | None = None,
    controller_codec: Codec | None = None,
    foreign_command_s: float | None = None,
) -> LabRun:
    """Run the closed loop with `faults` (module docstring) and return what happened.

    `controller_codec`: the controller's own DBC (another protocol than the drive's: the
    session handshake refuses it). `foreign_command_s`: at that time a DriveCommand of
    another session (ENABLE_ACTIVE, 5 V, answering the current sample, its E2E counter in
    step with the controller's so only the session id tells) reaches the drive once."""
    codec = codec or _codec()
    scenario = scenario or DEFAULT_SCENARIO
    plant_params = params or SystemParams()
    ctl_params = lab_params(hop_s if mode == "realtime" else 0.0, params)
    node = DriveNode(plant_params, period_s, mode, codec, command_timeout_s)
    injector = FaultInjector(faults, seed=seed, codec=codec, t0_s=0.0)
    dt = period_s / STEPS_PER_PERIOD
    hop = max(0, int(round(hop_s / dt)))
    wire: deque = deque()  # (due step, direction, arbitration id, data)

    def new_session() -> ControllerSession:
        return ControllerSession(ctl_params, controller, scenario, period_s, mode, controller_codec or codec, limits)

    run = LabRun([new_session()], node, injector, period_s, 0.0)
    if controller_codec is not None:
        run.killed["protocol"] = 0.0  # the "fault" is there from the start
    session = run.sessions[0]
    command_id = session.command_id
    controller_alive, drive_alive = True, True
    last_state = (node.state, node.machine.fault_code)
    run.drive_states.append((0.0, *last_state))
    last_valve = node.valve_setpoint_v
    run.valve.append((0.0, last_valve))
    last_phase = session.phase
    run.phases.append((0.0, 0, last_phase))
    ended_s: float | None = None
    applied = node.commands_applied
    max_steps = int(max_s / dt)
    lockstep_poll = STEPS_PER_PERIOD  # lock step: the drive's shell ticks for re-sends only

    def from_controller(frames, t: float) -> None:
        for aid, data in frames:
            run.sent.append((t, aid, data))
            injector.push("to_drive", aid, data, t)
            if aid == command_id:
                session.command_sent(t)

    def from_drive(frames, t: float) -> None:
        for aid, data in frames:
            injector.push("to_controller", aid, data, t)

    for step in range(max_steps):
        t = step * dt
        if kill_controller_s is not None and controller_alive and t >= kill_controller_s:
            controller_alive = False
            run.killed["controller"] = t
        if kill_drive_s is not None and drive_alive and t >= kill_drive_s:
            drive_alive = False
            run.killed["drive"] = t
        if drive_alive and step % (STEPS_PER_PERIOD if mode == "realtime" else lockstep_poll) == 0:
            from_drive(node.on_tick(t), t)
        while wire and wire[0][0] <= step:
            _, direction, aid, data = wire.popleft()
            if direction == "to_controller":
                if controller_alive:
                    from_controller(session.on_frame(aid, data, t), t)
            elif drive_alive:
                from_drive(node.on_frame(aid, data, t), t)
                if node.commands_applied != applied:
                    applied = node.commands_applied
                    run.commands_applied_at.append(t)
        if foreign_command_s is not None and t >= foreign_command_s and "foreign_command" not in run.killed:
            run.killed["foreign_command"] = t
            from ehs_hil.protocol import Command, DriveCommand, control_word, sample_echo_for

            other = session.session_id % 255 + 1
            aid, data = session.e2e.encode(DriveCommand(control_word(Command.ENABLE_ACTIVE), 5.0,
                                                        sample_echo_for(node.sample_index), other))
            injector.push("to_drive", aid, data, t)
        if controller_alive:
            if sigint_s is not None and t >= sigint_s and session.stop_signal is None and not session.finished:
                from_controller(session.stop("SIGINT", t), t)
            from_controller(session.on_tick(t), t)
        for direction, aid, data in injector.poll(t):
            wire.append((step + hop, direction, aid, data))
        # what happened
        state = (node.state, node.machine.fault_code)
        if state != last_state:
            last_state = state
            run.drive_states.append((t, *state))
        valve = node.valve_setpoint_v
        if valve != last_valve:
            last_valve = valve
            run.valve.append((t, valve))
        if session.phase is not last_phase:
            last_phase = session.phase
            run.phases.append((t, len(run.sessions) - 1, last_phase))
            if last_phase is Phase.RUNNING and run.running_s is None:
                run.running_s = t
            if last_phase is Phase.FAULT and len(run.sessions) == 1:
                run.controller_fault_s = t
        if ended_s is None and (session.finished or not controller_alive):
            ended_s = t
            run.ended.append(t)
        if ended_s is not None:
            if len(run.sessions) < sessions and controller_alive and t >= ended_s + restart_after_s:
                session = new_session()
                run.sessions.append(session)
                last_phase = session.phase
                run.phases.append((t, len(run.sessions) - 1, last_phase))
                ended_s = None
                continue
            if t >= ended_s + linger_s and len(run.sessions) >= sessions:
                break
    run.t_end_s = t
    return run


def first_after(events: list[tuple], t_s: float) -> tuple | None:
    for e in events:
        if e[0] >= t_s:
            return e
    return None


def cycles(duration_s: float | None, period_s: float) -> float | None:
    return None if duration_s is None or not math.isfinite(duration_s) else duration_s / period_s
