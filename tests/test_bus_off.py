"""Bus-off and a bus that refuses every send end the run in FAULT, loudly, for any link:
the shell (ehs_hil.bridge.controller.run_session) sees them, not the protocol."""
from __future__ import annotations

import can
import pytest

from ehs_hil import scenarios
from ehs_hil.bridge.controller import CAN_ERR_BUSOFF, SEND_FAILURES_TO_FAULT, run_session
from ehs_hil.links import controller_link
from ehs_hil.physics.params import SystemParams
from ehs_hil.protocol import Codec, DriveState, DriveStatus, FaultCode, status_word
from ehs_hil.session import ControllerSession
from sim_target.node import DriveNode

T = 1e-3


class _ScriptedBus(can.BusABC):
    """A bus whose receive queue is a script and whose send may fail."""

    def __init__(self, frames=(), send_fails: bool = False) -> None:
        # the shell first drains what was queued before it started (old news): None ends that
        self._frames = [None, *frames]
        self.send_fails = send_fails
        self.sent: list[can.Message] = []
        super().__init__(channel="scripted")

    def _recv_internal(self, timeout):
        return (self._frames.pop(0) if self._frames else None), False

    def send(self, msg, timeout=None):
        if self.send_fails:
            raise can.CanOperationError("No buffer space available")
        self.sent.append(msg)


def _drive_status() -> can.Message:
    """A DriveStatus of a fresh virtual drive (DISABLED, no session yet): the ehs link answers
    it with a SessionRequest, so the session has something to send."""
    node = DriveNode(SystemParams(), T, "lockstep", Codec())
    fid, data = node.e2e.encode(DriveStatus(status_word(DriveState.DISABLED), int(FaultCode.NONE),
                                            DriveState.DISABLED, 0.0, 0, 0))
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


def _session():
    link = controller_link("ehs", T, "lockstep", None, {})
    return ControllerSession(SystemParams(), "compensated", scenarios.step(duration_s=0.1), T, "lockstep", link=link)


def test_a_bus_off_error_frame_faults_the_run():
    err = can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, dlc=8, data=bytes(8))
    session = _session()
    bus = _ScriptedBus([err])
    run_session(session, bus)
    bus.shutdown()
    assert session.fault is not None and session.fault.kind == "BUS_OFF"
    assert session.exit_status != 0


def test_an_error_frame_of_another_class_is_not_a_fault():
    # a lost-arbitration / controller-warning error frame is counted by the bus, not a stop
    err = can.Message(arbitration_id=0x04, is_error_frame=True, dlc=8, data=bytes(8))
    session = _session()
    bus = _ScriptedBus([err, _drive_status()], send_fails=True)
    # the run goes on past it and ends on the next thing that is a fault (here: its sends)
    run_session(session, bus)
    bus.shutdown()
    assert session.fault is not None and session.fault.kind == "SEND_FAILED"


def test_sends_failing_in_a_row_fault_the_run():
    session = _session()
    bus = _ScriptedBus([_drive_status()], send_fails=True)
    stats = run_session(session, bus)
    bus.shutdown()
    assert session.fault is not None and session.fault.kind == "SEND_FAILED"
    assert stats.send_errors >= SEND_FAILURES_TO_FAULT
    assert "No buffer space" in session.fault.detail
