"""CiA 408-style drive state machine of the virtual drive."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehs_hil.protocol.cia408 import (
    Command,
    ControlBit,
    StatusBit,
    control_word,
    requested_state,
    state_from_status_word,
)
from ehs_hil.protocol.messages import DriveState, FaultCode
from sim_target.drive import DriveStateMachine

DISABLE = control_word(Command.DISABLE)
HOLD = control_word(Command.HOLD)
ACTIVE = control_word(Command.ENABLE_ACTIVE)
RESET = control_word(Command.FAULT_RESET)


def make(state: DriveState = DriveState.INIT, **kwargs) -> DriveStateMachine:
    drive = DriveStateMachine(**kwargs)
    path = {
        DriveState.INIT: [],
        DriveState.DISABLED: [DISABLE],
        DriveState.HOLD: [DISABLE, DISABLE, HOLD],
        DriveState.ACTIVE: [DISABLE, DISABLE, HOLD, ACTIVE],
    }
    if state is DriveState.FAULT:
        drive.on_command(DISABLE, 0.0)
        drive.fault(FaultCode.USER_STOP)
    else:
        for word in path[state]:
            drive.on_command(word, 0.0)
    assert drive.state is state
    return drive


# -- control / status words ---------------------------------------------------------


def test_command_words():
    assert requested_state(DISABLE) is DriveState.DISABLED
    assert requested_state(HOLD) is DriveState.HOLD
    assert requested_state(ACTIVE) is DriveState.ACTIVE
    assert requested_state(ControlBit.ENABLE | ControlBit.ACTIVE) is DriveState.DISABLED  # no HOLD
    assert requested_state(ControlBit.HOLD | ControlBit.ACTIVE) is DriveState.DISABLED  # no ENABLE
    assert RESET & ControlBit.FAULT_RESET and requested_state(RESET) is DriveState.DISABLED


@pytest.mark.parametrize("state", list(DriveState))
def test_status_word_decodes_to_state(state):
    assert state_from_status_word(make(state).status_word) is state


def test_contradictory_status_word_decodes_to_least_permissive():
    assert state_from_status_word(StatusBit.READY | StatusBit.ACTIVE | StatusBit.FAULT) is DriveState.FAULT
    assert state_from_status_word(StatusBit.READY | StatusBit.ACTIVE | StatusBit.HOLD) is DriveState.HOLD
    assert state_from_status_word(StatusBit.ACTIVE) is DriveState.INIT


# -- transitions --------------------------------------------------------------------


def test_init_to_disabled_on_first_valid_command_whatever_the_word():
    drive = DriveStateMachine()
    assert drive.state is DriveState.INIT and drive.fault_code is FaultCode.NONE
    drive.on_command(ACTIVE, 5.0)
    assert drive.state is DriveState.DISABLED and drive.valve_setpoint_v == 0.0
    drive.on_command(ACTIVE, 5.0)  # held word is no rising edge
    assert drive.state is DriveState.DISABLED
    assert drive.status_word & StatusBit.ARM_EDGE_PENDING


def test_full_enable_sequence_and_valve_only_in_active():
    drive = make(DriveState.DISABLED)
    drive.on_command(HOLD, 2.0)
    assert drive.state is DriveState.HOLD and drive.valve_setpoint_v == 0.0
    drive.on_command(ACTIVE, 2.0)
    assert drive.state is DriveState.ACTIVE and drive.valve_setpoint_v == 2.0
    drive.on_command(ACTIVE, -0.5)
    assert drive.valve_setpoint_v == -0.5
    assert drive.status_word & StatusBit.ACTIVE and drive.status_word & StatusBit.READY


def test_disabled_to_active_word_steps_only_to_hold():
    drive = make(DriveState.DISABLED)
    drive.on_command(ACTIVE, 1.0)
    assert drive.state is DriveState.HOLD
    drive.on_command(ACTIVE, 1.0)  # no new edge: stays in HOLD
    assert drive.state is DriveState.HOLD and drive.valve_setpoint_v == 0.0
    drive.on_command(HOLD, 1.0)
    drive.on_command(ACTIVE, 1.0)
    assert drive.state is DriveState.ACTIVE


def test_active_to_hold_and_disabled_are_immediate():
    drive = make(DriveState.ACTIVE)
    drive.on_command(ACTIVE, 3.0)
    drive.on_command(HOLD, 3.0)
    assert drive.state is DriveState.HOLD and drive.valve_setpoint_v == 0.0
    drive.on_command(DISABLE, 3.0)
    assert drive.state is DriveState.DISABLED
    drive = make(DriveState.ACTIVE)
    drive.on_command(DISABLE, 3.0)
    assert drive.state is DriveState.DISABLED and drive.valve_setpoint_v == 0.0


def test_partial_word_in_active_drops_to_disabled():
    drive = make(DriveState.ACTIVE)
    drive.on_command(ControlBit.ENABLE | ControlBit.ACTIVE, 3.0)
    assert drive.state is DriveState.DISABLED


@pytest.mark.parametrize("state", [DriveState.INIT, DriveState.DISABLED, DriveState.HOLD,
                                   DriveState.ACTIVE])
def test_fault_from_every_state(state):
    drive = make(state)
    drive.fault(FaultCode.OVERPRESSURE)
    assert drive.state is DriveState.FAULT and drive.fault_code is FaultCode.OVERPRESSURE
    assert drive.valve_setpoint_v == 0.0 and drive.status_word & StatusBit.FAULT


def test_first_fault_code_is_kept():
    drive = make(DriveState.ACTIVE)
    drive.fault(FaultCode.POSITION_LIMIT)
    drive.fault(FaultCode.OVERPRESSURE)
    assert drive.fault_code is FaultCode.POSITION_LIMIT


def test_fault_none_is_a_programming_error():
    with pytest.raises(ValueError):
        make(DriveState.ACTIVE).fault(FaultCode.NONE)


def test_fault_reset_needs_rising_edge_and_lands_in_disabled():
    drive = make(DriveState.ACTIVE)
    drive.fault(FaultCode.USER_STOP)
    drive.on_command(ACTIVE, 1.0)
    drive.on_command(HOLD, 1.0)
    assert drive.state is DriveState.FAULT  # commands do nothing in FAULT
    drive.on_command(RESET | ACTIVE, 1.0)
    assert drive.state is DriveState.DISABLED and drive.fault_code is FaultCode.NONE
    assert drive.valve_setpoint_v == 0.0


def test_held_reset_bit_cannot_reset_twice():
    drive = make(DriveState.DISABLED)
    drive.fault(FaultCode.USER_STOP)
    drive.on_command(RESET, 0.0)
    assert drive.state is DriveState.DISABLED
    drive.fault(FaultCode.USER_STOP)
    for _ in range(5):
        drive.on_command(RESET, 0.0)
    assert drive.state is DriveState.FAULT


def test_reset_bit_held_from_before_the_fault_is_no_edge():
    drive = make(DriveState.DISABLED)
    drive.on_command(RESET, 0.0)
    drive.fault(FaultCode.USER_STOP)
    drive.on_command(RESET, 0.0)
    assert drive.state is DriveState.FAULT


def test_stuck_control_word_cannot_rearm_after_fault_reset():
    drive = make(DriveState.ACTIVE)
    drive.on_command(ACTIVE | RESET, 1.0)  # controller stuck on enable + reset
    drive.fault(FaultCode.POSITION_LIMIT)
    drive.on_command(ACTIVE, 1.0)
    drive.on_command(ACTIVE | RESET, 1.0)  # one genuine edge
    assert drive.state is DriveState.DISABLED
    for _ in range(100):
        drive.on_command(ACTIVE | RESET, 1.0)
        assert drive.state is DriveState.DISABLED and drive.valve_setpoint_v == 0.0
    # deliberate re-arm sequence works
    for word in (DISABLE, HOLD, ACTIVE):
        drive.on_command(word, 1.0)
    assert drive.state is DriveState.ACTIVE and drive.valve_setpoint_v == 1.0


def test_reset_bit_outside_fault_is_ignored():
    drive = make(DriveState.ACTIVE)
    drive.on_command(ACTIVE | RESET, 1.0)
    assert drive.state is DriveState.ACTIVE


@pytest.mark.parametrize("state", [DriveState.DISABLED, DriveState.HOLD])
def test_valve_command_ignored_when_not_active(state):
    drive = make(state)
    drive.on_command(requested_state_word(state), 9.0)
    assert drive.state is state and drive.valve_setpoint_v == 0.0


def requested_state_word(state: DriveState) -> int:
    return {DriveState.DISABLED: DISABLE, DriveState.HOLD: HOLD}[state]


def test_valve_command_ignored_in_init_and_fault():
    drive = DriveStateMachine()
    drive.on_command(ACTIVE, 9.0)
    assert drive.valve_setpoint_v == 0.0
    drive = make(DriveState.FAULT)
    drive.on_command(ACTIVE, 9.0)
    assert drive.valve_setpoint_v == 0.0


def test_leaving_active_forgets_the_command():
    drive = make(DriveState.ACTIVE)
    drive.on_command(ACTIVE, 4.0)
    drive.on_command(HOLD, 4.0)
    drive.on_command(ACTIVE, 0.25)
    assert drive.valve_setpoint_v == 0.25


def test_non_finite_command_is_null():
    drive = make(DriveState.ACTIVE)
    drive.on_command(ACTIVE, float("nan"))
    assert drive.valve_setpoint_v == 0.0


# -- supervision --------------------------------------------------------------------


def test_default_timeout_is_5ms():
    drive = make(DriveState.ACTIVE)
    for _ in range(4):
        drive.tick(1e-3)
    assert drive.state is DriveState.ACTIVE
    drive.tick(1.5e-3)
    assert drive.state is DriveState.FAULT and drive.fault_code is FaultCode.COMMAND_TIMEOUT
    assert drive.valve_setpoint_v == 0.0


def test_valid_command_restarts_timeout():
    drive = make(DriveState.ACTIVE)
    for _ in range(50):
        drive.tick(4e-3)
        drive.on_command(ACTIVE, 1.0)
    assert drive.state is DriveState.ACTIVE


@pytest.mark.parametrize("state", [DriveState.DISABLED, DriveState.HOLD, DriveState.ACTIVE])
def test_timeout_in_every_supervised_state(state):
    drive = make(state, command_timeout_s=0.02)
    drive.tick(0.019)
    assert drive.state is state
    drive.tick(0.002)
    assert drive.fault_code is FaultCode.COMMAND_TIMEOUT


def test_no_timeout_before_first_command_or_in_fault():
    drive = DriveStateMachine()
    drive.tick(10.0)
    assert drive.state is DriveState.INIT
    drive = make(DriveState.FAULT)
    drive.tick(10.0)
    assert drive.fault_code is FaultCode.USER_STOP
    assert not drive.status_word & StatusBit.SUPERVISED


def test_invalid_frames_do_not_feed_the_timeout():
    drive = make(DriveState.ACTIVE, max_invalid_frames=100)
    for _ in range(6):
        drive.on_command_invalid()
        drive.tick(1e-3)
    assert drive.fault_code is FaultCode.COMMAND_TIMEOUT


def test_consecutive_invalid_frames_fault_after_limit():
    drive = make(DriveState.ACTIVE)
    drive.on_command_invalid()
    drive.on_command_invalid()
    assert drive.state is DriveState.ACTIVE and drive.status_word & StatusBit.WARNING
    drive.on_command_invalid(FaultCode.E2E_CRC)
    assert drive.state is DriveState.FAULT and drive.fault_code is FaultCode.E2E_CRC
    assert drive.rejected_frames == 3


def test_valid_frame_resets_the_invalid_run():
    drive = make(DriveState.ACTIVE)
    for _ in range(10):
        drive.on_command_invalid()
        drive.on_command_invalid()
        drive.on_command(ACTIVE, 1.0)
    assert drive.state is DriveState.ACTIVE and drive.rejected_frames == 20
    assert not drive.status_word & StatusBit.WARNING


def test_invalid_frame_limit_is_configurable_and_default_code():
    drive = make(DriveState.HOLD, max_invalid_frames=1)
    drive.on_command_invalid()
    assert drive.fault_code is FaultCode.INVALID_FRAMES


@pytest.mark.parametrize("kwargs", [{"command_timeout_s": 0}, {"max_invalid_frames": 0}])
def test_bad_configuration_rejected(kwargs):
    with pytest.raises(ValueError):
        DriveStateMachine(**kwargs)


# -- property: the valve is null outside ACTIVE -------------------------------------

EVENTS = st.lists(
    st.one_of(
        st.tuples(st.just("cmd"), st.one_of(st.sampled_from([DISABLE, HOLD, ACTIVE, RESET,
                                                              ACTIVE | RESET, HOLD | RESET]),
                                            st.integers(0, 0xFFFF)),
                  st.floats(-20, 20, allow_nan=False)),
        st.tuples(st.just("invalid"), st.just(0), st.just(0.0)),
        st.tuples(st.just("tick"), st.just(0), st.floats(0, 0.01)),
        st.tuples(st.just("fault"), st.sampled_from(list(FaultCode)[1:]), st.just(0.0)),
    ),
    max_size=80,
)


@settings(max_examples=500, deadline=None)
@given(EVENTS)
def test_random_sequences_never_drive_the_valve_outside_active(events):
    drive = DriveStateMachine()
    previous_state, previous_word = drive.state, 0xFFFF
    for kind, arg, value in events:
        if kind == "cmd":
            drive.on_command(arg, value)
        elif kind == "invalid":
            drive.on_command_invalid()
        elif kind == "tick":
            drive.tick(value)
        else:
            drive.fault(arg)
        state = drive.state
        if state is not DriveState.ACTIVE:
            assert drive.valve_setpoint_v == 0.0
        assert state_from_status_word(drive.status_word) is state
        # FAULT is left only into DISABLED, and only on a reset edge
        if previous_state is DriveState.FAULT and state is not DriveState.FAULT:
            assert state is DriveState.DISABLED
            assert kind == "cmd" and arg & ControlBit.FAULT_RESET
            assert not previous_word & ControlBit.FAULT_RESET
        # ACTIVE is entered only from HOLD
        if state is DriveState.ACTIVE and previous_state is not DriveState.ACTIVE:
            assert previous_state is DriveState.HOLD
        previous_state = state
        if kind == "cmd":
            previous_word = arg


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0xFFFF), st.integers(1, 200))
def test_any_stuck_word_never_rearms_after_fault(word, frames):
    drive = make(DriveState.ACTIVE)
    drive.fault(FaultCode.USER_STOP)
    for _ in range(frames):
        drive.on_command(word, 5.0)
        assert drive.state in (DriveState.FAULT, DriveState.DISABLED)
        assert drive.valve_setpoint_v == 0.0
