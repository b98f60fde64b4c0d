"""CiA 408-style drive state machine of the virtual servo-valve drive.

Pure: no I/O, no clock. The CAN node feeds it each command frame after E2E checking
(`on_command` for accepted frames, `on_command_invalid` for rejected ones) and the
elapsed time (`tick`); it answers with the valve setpoint to apply and the status.

    INIT --first valid command--> DISABLED
    DISABLED --requested level rises to >= HOLD--> HOLD
    HOLD --requested level rises to ACTIVE--> ACTIVE
    ACTIVE --level HOLD--> HOLD;  HOLD/ACTIVE --level DISABLED--> DISABLED
    any but FAULT --timeout / invalid frames / fault()--> FAULT
    FAULT --rising FAULT_RESET edge--> DISABLED   (never directly HOLD or ACTIVE)

Arming needs a rising edge between consecutive valid frames, so a stuck control word
can neither arm the valve after power-up nor re-arm it after a fault reset. The valve
setpoint is the command only in ACTIVE and 0.0 (null, safe) in every other state.
"""

from __future__ import annotations

import logging
import math

from ehs_hil.protocol.cia408 import fault_reset_edge, requested_state, status_word
from ehs_hil.protocol.messages import DriveState, FaultCode

__all__ = ["DriveStateMachine"]

log = logging.getLogger(__name__)

# A word with every bit high: nothing can rise on the first frame after INIT.
_ALL_BITS = 0xFFFF
_LEVEL = {DriveState.DISABLED: 0, DriveState.HOLD: 1, DriveState.ACTIVE: 2}


class DriveStateMachine:
    def __init__(self, command_timeout_s: float = 5e-3, max_invalid_frames: int = 3) -> None:
        if command_timeout_s <= 0:
            raise ValueError("command_timeout_s must be > 0")
        if max_invalid_frames < 1:
            raise ValueError("max_invalid_frames must be >= 1")
        self.command_timeout_s = command_timeout_s
        self.max_invalid_frames = max_invalid_frames
        self.reset()

    def reset(self) -> None:
        """Back to power-up (INIT, nothing counted): a new session on a drive not in FAULT."""
        self._state = DriveState.INIT
        self._fault_code = FaultCode.NONE
        self._valve_command_v = 0.0
        self._previous_word = _ALL_BITS
        self._since_command_s = 0.0
        self._consecutive_invalid = 0
        self._rejected_frames = 0
        self._stale_since_command = False

    # -- inputs -------------------------------------------------------------------

    def on_command(self, control_word: int, valve_command_v: float) -> None:
        """A command frame that passed E2E."""
        self._since_command_s = 0.0
        self._consecutive_invalid = 0
        self._stale_since_command = False
        previous, self._previous_word = self._previous_word, control_word
        state = self._state
        if state is DriveState.FAULT:
            if fault_reset_edge(previous, control_word):
                log.info("fault %s reset -> DISABLED", self._fault_code.name)
                self._fault_code = FaultCode.NONE
                self._enter(DriveState.DISABLED)
            return
        if state is DriveState.INIT:
            self._enter(DriveState.DISABLED)
            return
        level = _LEVEL[requested_state(control_word)]
        rising = level > _LEVEL[requested_state(previous)]
        current = _LEVEL[state]
        if level < current:
            # dropping a level is immediate (level-triggered): safe direction
            self._enter(DriveState.HOLD if level == 1 else DriveState.DISABLED)
        elif level > current and rising:
            # one step per frame: DISABLED -> HOLD -> ACTIVE
            self._enter(DriveState.HOLD if current == 0 else DriveState.ACTIVE)
        if self._state is DriveState.ACTIVE:
            # non-finite commands would poison the plant: treat as null
            self._valve_command_v = valve_command_v if math.isfinite(valve_command_v) else 0.0

    def on_command_invalid(self, fault_code: FaultCode = FaultCode.INVALID_FRAMES) -> None:
        """A command frame that failed E2E; `fault_code` is used if this trips the limit."""
        self._rejected_frames += 1
        self._consecutive_invalid += 1
        if self._consecutive_invalid >= self.max_invalid_frames and self._state is not DriveState.FAULT:
            self.fault(fault_code)

    def on_command_stale(self) -> None:
        """A valid command frame that answers a sample too old: not a command. It does not
        refresh the timeout, and a timeout that trips after one names COMMAND_LATE."""
        self._stale_since_command = True

    def tick(self, elapsed_s: float) -> None:
        """Advance supervision time; FAULT COMMAND_TIMEOUT after more than
        `command_timeout_s` without a valid command (supervised once out of INIT)."""
        if not self.supervised:
            return
        self._since_command_s += elapsed_s
        if self._since_command_s > self.command_timeout_s:
            self.fault(FaultCode.COMMAND_LATE if self._stale_since_command else FaultCode.COMMAND_TIMEOUT)

    def fault(self, code: FaultCode) -> None:
        """Enter FAULT. The first fault's code is kept until a reset."""
        code = FaultCode(code)
        if code is FaultCode.NONE:
            raise ValueError("fault() needs a fault code other than NONE")
        if self._state is DriveState.FAULT:
            return
        log.warning("drive fault %s in %s", code.name, self._state.name)
        self._fault_code = code
        self._enter(DriveState.FAULT)

    def _enter(self, state: DriveState) -> None:
        if state is not DriveState.ACTIVE:
            self._valve_command_v = 0.0
        self._state = state

    # -- outputs ------------------------------------------------------------------

    @property
    def state(self) -> DriveState:
        return self._state

    @property
    def fault_code(self) -> FaultCode:
        return self._fault_code

    @property
    def valve_setpoint_v(self) -> float:
        return self._valve_command_v if self._state is DriveState.ACTIVE else 0.0

    @property
    def supervised(self) -> bool:
        return self._state in (DriveState.DISABLED, DriveState.HOLD, DriveState.ACTIVE)

    @property
    def rejected_frames(self) -> int:
        """Command frames that failed E2E since start (the codec saturates it on the wire)."""
        return self._rejected_frames

    @property
    def arm_edge_pending(self) -> bool:
        """A higher level is requested but no rising edge has been seen."""
        if not self.supervised:
            return False
        return _LEVEL[requested_state(self._previous_word)] > _LEVEL[self._state]

    @property
    def status_word(self) -> int:
        return status_word(
            self._state,
            warning=0 < self._consecutive_invalid < self.max_invalid_frames,
            supervised=self.supervised,
            arm_edge_pending=self.arm_edge_pending,
        )
