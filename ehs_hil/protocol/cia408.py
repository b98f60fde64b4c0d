"""Control word and status word, modelled on CiA 408 (fluid power) / CiA 402.

Not the real CiA 408 object dictionary: only the idea of a device state machine driven
by a control word and reported by a status word. Bits above those listed are reserved:
senders keep them 0, receivers ignore them.

Control word (DriveCommand.ControlWord):
    bit 0 ENABLE       device enable (CiA 408 "D")
    bit 1 HOLD         hold: drive armed, valve at null ("H")
    bit 2 ACTIVE       device mode active enable: valve follows the command ("M")
    bit 3 FAULT_RESET  a rising edge leaves FAULT, always into DISABLED ("R")

The requested level is ACTIVE only with ENABLE|HOLD|ACTIVE, HOLD with ENABLE|HOLD,
DISABLED otherwise, so a partly set word fails safe. Arming is edge-triggered: the
drive steps DISABLED -> HOLD -> ACTIVE only when the requested level rises between two
consecutive valid command frames, and fault reset needs a rising FAULT_RESET bit. A
stuck control word (even ENABLE_ACTIVE | FAULT_RESET) therefore cannot re-arm the valve.

Status word (DriveStatus.StatusWord):
    bit 0 READY             initialised (not INIT)
    bit 1 HOLD              state HOLD
    bit 2 ACTIVE            state ACTIVE: valve follows the command
    bit 3 FAULT             state FAULT
    bit 4 WARNING           some command frames failed E2E, below the fault limit
    bit 5 SUPERVISED        command timeout supervision is running
    bit 6 ARM_EDGE_PENDING  a higher level is requested but waits for a rising edge
"""

from __future__ import annotations

import enum

from .messages import DriveState

__all__ = [
    "ControlBit",
    "StatusBit",
    "Command",
    "control_word",
    "requested_state",
    "fault_reset_edge",
    "status_word",
    "state_from_status_word",
]


class ControlBit(enum.IntFlag):
    ENABLE = 1 << 0
    HOLD = 1 << 1
    ACTIVE = 1 << 2
    FAULT_RESET = 1 << 3


class StatusBit(enum.IntFlag):
    READY = 1 << 0
    HOLD = 1 << 1
    ACTIVE = 1 << 2
    FAULT = 1 << 3
    WARNING = 1 << 4
    SUPERVISED = 1 << 5
    ARM_EDGE_PENDING = 1 << 6


class Command(enum.Enum):
    DISABLE = "DISABLE"
    HOLD = "HOLD"
    ENABLE_ACTIVE = "ENABLE_ACTIVE"
    FAULT_RESET = "FAULT_RESET"


_COMMAND_WORDS = {
    Command.DISABLE: 0,
    Command.HOLD: int(ControlBit.ENABLE | ControlBit.HOLD),
    Command.ENABLE_ACTIVE: int(ControlBit.ENABLE | ControlBit.HOLD | ControlBit.ACTIVE),
    # reset alone: the controller then steps DISABLE -> HOLD -> ENABLE_ACTIVE again
    Command.FAULT_RESET: int(ControlBit.FAULT_RESET),
}

_HOLD_MASK = int(ControlBit.ENABLE | ControlBit.HOLD)
_ACTIVE_MASK = int(ControlBit.ENABLE | ControlBit.HOLD | ControlBit.ACTIVE)


def control_word(command: Command) -> int:
    """The control word for a command. A reset needs a word without FAULT_RESET before it."""
    return _COMMAND_WORDS[command]


def requested_state(word: int) -> DriveState:
    """Level a control word asks for: DISABLED, HOLD or ACTIVE (FAULT_RESET ignored)."""
    if word & _ACTIVE_MASK == _ACTIVE_MASK:
        return DriveState.ACTIVE
    if word & _HOLD_MASK == _HOLD_MASK:
        return DriveState.HOLD
    return DriveState.DISABLED


def fault_reset_edge(previous_word: int, word: int) -> bool:
    """True on a 0 -> 1 transition of FAULT_RESET between two consecutive valid frames."""
    return bool(word & ControlBit.FAULT_RESET) and not previous_word & ControlBit.FAULT_RESET


def status_word(
    state: DriveState,
    *,
    warning: bool = False,
    supervised: bool = False,
    arm_edge_pending: bool = False,
) -> int:
    word = 0
    if state is not DriveState.INIT:
        word |= StatusBit.READY
    if state is DriveState.HOLD:
        word |= StatusBit.HOLD
    elif state is DriveState.ACTIVE:
        word |= StatusBit.ACTIVE
    elif state is DriveState.FAULT:
        word |= StatusBit.FAULT
    if warning:
        word |= StatusBit.WARNING
    if supervised:
        word |= StatusBit.SUPERVISED
    if arm_edge_pending:
        word |= StatusBit.ARM_EDGE_PENDING
    return int(word)


def state_from_status_word(word: int) -> DriveState:
    """Decode the state; with contradictory bits the least permissive state wins."""
    if word & StatusBit.FAULT:
        return DriveState.FAULT
    if not word & StatusBit.READY:
        return DriveState.INIT
    if word & StatusBit.HOLD:
        return DriveState.HOLD
    if word & StatusBit.ACTIVE:
        return DriveState.ACTIVE
    return DriveState.DISABLED
