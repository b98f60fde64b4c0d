"""CAN protocol layer: DBC-driven codec, typed records, E2E protection, CiA 408-style words."""

from .cia408 import (
    Command,
    ControlBit,
    StatusBit,
    control_word,
    fault_reset_edge,
    requested_state,
    state_from_status_word,
    status_word,
)
from .codec import (
    CONTROLLER_SENDS,
    DEFAULT_DBC_PATH,
    DRIVE_RECEIVES,
    DRIVE_SENDS,
    Codec,
    Decoded,
    E2ESession,
    ProtocolError,
)
from .identity import ProtocolIdentity, dbc_identity, describe_wire_identity, register_identity_kind
from .e2e import E2EChecker, E2EProtector, E2EStatus, crc8_sae_j1850, e2e_crc
from .messages import (
    ECHO_NONE,
    echo_lag,
    sample_echo_for,
    ControllerDiagAdaptation,
    ControllerDiagObserver,
    ControllerDiagTiming,
    ControllerDiagTracking,
    DriveCommand,
    DriveState,
    DriveStatus,
    FaultCode,
    PositionFeedback,
    PressureFeedback,
    PlantState,
    Record,
    SESSION_NONE,
    SessionAnswer,
    SessionRequest,
    SessionResult,
)

__all__ = [
    "Codec", "Decoded", "E2ESession", "ProtocolError", "DEFAULT_DBC_PATH",
    "CONTROLLER_SENDS", "DRIVE_SENDS", "DRIVE_RECEIVES",
    "ProtocolIdentity", "dbc_identity", "describe_wire_identity", "register_identity_kind",
    "SESSION_NONE", "SessionRequest", "SessionAnswer", "SessionResult", "PlantState",
    "E2EChecker", "E2EProtector", "E2EStatus", "crc8_sae_j1850", "e2e_crc",
    "Command", "ControlBit", "StatusBit", "control_word", "fault_reset_edge",
    "requested_state", "state_from_status_word", "status_word",
    "DriveCommand", "PositionFeedback", "PressureFeedback", "DriveStatus",
    "ControllerDiagTracking", "ControllerDiagObserver", "ControllerDiagAdaptation",
    "ControllerDiagTiming", "DriveState", "FaultCode", "Record", "ECHO_NONE", "sample_echo_for", "echo_lag",
]
