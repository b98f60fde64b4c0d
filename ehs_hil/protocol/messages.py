"""Typed records for every ehs-hil CAN message, in physical SI units.

The controller and the drive only ever see these; the DBC and the bit layout stay in
the codec. Records are frozen and slotted: cheap to build at 1 kHz, safe to share.
AliveCounter and CRC are not fields: the E2E layer owns them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = [
    "ECHO_NONE",
    "SAMPLE_INDEX_MODULO",
    "DIAG_SAMPLE_INDEX_MODULO",
    "sample_echo_for",
    "echo_lag",
    "DriveState",
    "FaultCode",
    "SESSION_NONE",
    "SessionResult",
    "PlantState",
    "DriveCommand",
    "SessionRequest",
    "SessionAnswer",
    "PositionFeedback",
    "PressureFeedback",
    "DriveStatus",
    "ControllerDiagTracking",
    "ControllerDiagObserver",
    "ControllerDiagAdaptation",
    "ControllerDiagTiming",
    "Record",
]


class DriveState(enum.IntEnum):
    """CiA 408-style device states (values are the DBC DriveState VAL_ table)."""

    INIT = 0
    DISABLED = 1
    HOLD = 2
    ACTIVE = 3
    FAULT = 4


class FaultCode(enum.IntEnum):
    """Why the drive is in FAULT (values are the DBC FaultCode VAL_ table, 4 bits on the wire)."""

    NONE = 0
    COMMAND_TIMEOUT = 1  # no valid command frame within the supervision time
    SENSOR_TIMEOUT = 2
    E2E_CRC = 3
    E2E_COUNTER = 4
    INVALID_FRAMES = 5  # too many consecutive command frames failed E2E
    POSITION_LIMIT = 6
    OVERPRESSURE = 7
    INTERNAL = 8
    USER_STOP = 9
    CONTROLLER = 10  # controller-side fault reported to the drive
    COMMAND_LATE = 11  # commands answering samples too old (DriveCommand.SampleEcho)


SESSION_NONE = 0  # DriveCommand / DriveStatus of no session (a drive nobody opened yet)


class SessionResult(enum.IntEnum):
    """SessionAnswer.Result (DBC VAL_ table)."""

    ACCEPTED = 0
    PROTOCOL_MISMATCH = 1  # the fingerprints differ: the drive stays as it was, valve null
    BUSY = 2  # the drive is armed (HOLD/ACTIVE) in another session


class PlantState(enum.IntEnum):
    """SessionAnswer.PlantState: what the new session starts from."""

    FRESH = 0  # reset to the initial state when the session opened
    KEPT = 1  # kept from the previous session (`ehs-hil target --keep-plant-state`)


@dataclass(frozen=True, slots=True)
class DriveCommand:
    """Controller -> Drive, every cycle. `control_word`: see cia408.ControlBit.

    `sample_echo`: which sample the command answers, `sample_echo_for(SampleIndex)` (1..15);
    0 (ECHO_NONE) for a command that answers no sample (the null command of a fault or a
    stop). The drive rejects an answer to a sample too old (docs/faults.md).
    `session_id`: the session the command belongs to (SessionRequest); the drive ignores
    and counts a command of another session (SESSION_NONE only while it has none).
    """

    control_word: int
    valve_command_v: float
    sample_echo: int = 0
    session_id: int = SESSION_NONE


@dataclass(frozen=True, slots=True)
class SessionRequest:
    """Controller -> Drive, until answered: open session `session_id` (1..255) with a
    controller whose protocol identity is (`identity_kind`, `fingerprint`)
    (ehs_hil.protocol.identity). A new id resets the drive to its initial state."""

    session_id: int
    fingerprint: int
    identity_kind: int


@dataclass(frozen=True, slots=True)
class SessionAnswer:
    """Drive -> Controller: the answer to a SessionRequest, with the drive's own identity.
    `result` and `plant_state` stay ints so a value unknown to this side keeps the frame."""

    session_id: int
    result: int
    plant_state: int
    fingerprint: int
    identity_kind: int


ECHO_NONE = 0
ECHO_MODULO = 15  # echoes 1..15 stand for SampleIndex mod 15
# SampleIndex wraps: 16 bits in PositionFeedback, 12 bits in the diagnostic frames
# (the codec's message specs take the signal widths from these and check the DBC at load)
SAMPLE_INDEX_MODULO = 65536
DIAG_SAMPLE_INDEX_MODULO = 4096


def sample_echo_for(sample_index: int) -> int:
    """DriveCommand.sample_echo of a command answering the sample `sample_index`."""
    return sample_index % ECHO_MODULO + 1


def echo_lag(echo: int, sample_index: int) -> int | None:
    """Periods between the sample `echo` answers and `sample_index` (the drive's latest),
    modulo 15; None for ECHO_NONE."""
    if echo == ECHO_NONE:
        return None
    return (sample_index - (echo - 1)) % ECHO_MODULO


@dataclass(frozen=True, slots=True)
class PositionFeedback:
    """Drive -> Controller, every cycle. `sample_index`: drive cycle index modulo 65536.

    `command_delay_s` (real time): how long after its sample instant the last command
    arrived at the drive, in 64 us steps; COMMAND_DELAY_MAX_S means that late or later (or
    no command); 0 in lock step. The controller corrects its valve command for this delay.
    """

    position_m: float
    sample_index: int
    command_delay_s: float = 0.0


COMMAND_DELAY_MAX_S = 15 * 6.4e-5  # the 4-bit CommandDelay signal's top value


@dataclass(frozen=True, slots=True)
class PressureFeedback:
    p1_pa: float
    p2_pa: float
    ps_pa: float


@dataclass(frozen=True, slots=True)
class DriveStatus:
    """`fault_code` stays an int so a code unknown to this side does not drop the frame."""

    status_word: int
    fault_code: int
    drive_state: DriveState
    valve_actual_v: float
    rejected_frames: int
    session_id: int = SESSION_NONE  # the session the drive serves; sensor frames after it belong to it


@dataclass(frozen=True, slots=True)
class ControllerDiagTracking:
    """e1 = x - xd and the friction estimate. The reference is Position - TrackingError
    at the same sample (no room for it in the frame). `sample_index` is modulo 4096."""

    tracking_error_m: float
    friction_estimate_n: float
    sample_index: int


@dataclass(frozen=True, slots=True)
class ControllerDiagObserver:
    """Bristle deflection estimates of the two observers; `sample_index` modulo 4096."""

    z0_hat_m: float
    z1_hat_m: float
    sample_index: int


@dataclass(frozen=True, slots=True)
class ControllerDiagAdaptation:
    """Adaptive estimates; split from the observer frame to fit 52 payload bits."""

    sigma0_hat_n_per_m: float
    sigma1_hat_ns_per_m: float
    beta_hat_ns_per_m: float


@dataclass(frozen=True, slots=True)
class ControllerDiagTiming:
    loop_period_us: float
    latency_us: float
    missed_deadlines: int


Record = (
    DriveCommand
    | SessionRequest
    | SessionAnswer
    | PositionFeedback
    | PressureFeedback
    | DriveStatus
    | ControllerDiagTracking
    | ControllerDiagObserver
    | ControllerDiagAdaptation
    | ControllerDiagTiming
)
