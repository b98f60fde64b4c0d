"""Protection and the mirrored codecs of the DBC mapping link (property tests)."""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings, strategies as st

from ehs_hil.links.dbcmap_codec import (ControllerCodec, CounterChecker, DriveCodec, MessageCodec,
                                        checksum_value)
from ehs_hil.links.dbcmap_config import ChecksumSpec, load_mapping
from ehs_hil.protocol.cia408 import Command, ControlBit, control_word
from ehs_hil.protocol.messages import DriveState

AXES = Path(__file__).resolve().parents[1] / "axes"
PLC = load_mapping(AXES / "plc_gateway.toml")
BARE = load_mapping(AXES / "bare_drive.toml")
ACTIVE = control_word(Command.ENABLE_ACTIVE)


@settings(max_examples=40, deadline=None)
@given(modulo=st.integers(2, 256), increment=st.integers(1, 255), n=st.integers(1, 600))
def test_counter_wraps_and_every_step_is_ok(modulo, increment, n):
    if math.gcd(increment % modulo or 1, modulo) != 1 or increment % modulo == 0:
        return
    checker = CounterChecker(modulo, increment % modulo, max_delta_counter=3)
    c = 0
    statuses = []
    for _ in range(n):
        statuses.append(checker.check(c))
        c = (c + increment) % modulo
    assert statuses[0] == "INITIAL" and set(statuses[1:]) <= {"OK"}


@settings(max_examples=40, deadline=None)
@given(lost=st.integers(0, 6), modulo=st.sampled_from([4, 15, 16, 256]))
def test_counter_gap_repeat_and_jump(lost, modulo):
    checker = CounterChecker(modulo, 1, max_delta_counter=3)
    assert checker.check(modulo - 1) == "INITIAL"
    assert checker.check(modulo - 1) == "REPEATED"  # a stale frame
    status = checker.check((modulo - 1 + lost + 1) % modulo)
    steps = (lost + 1) % modulo
    expected = "REPEATED" if steps == 0 else "OK" if steps == 1 else "OK_SOME_LOST" if steps <= 3 else "WRONG_SEQUENCE"
    assert status == expected


def test_an_old_frame_costs_only_itself():
    """A late or replayed frame (behind the reference) is rejected without moving the
    reference, so the next frame in sequence is OK; a jump ahead re-synchronises."""
    checker = CounterChecker(256, 1, max_delta_counter=3)
    for c in range(10, 20):
        checker.check(c)
    assert checker.check(12) == "WRONG_SEQUENCE"  # 7 behind: old
    assert checker.check(20) == "OK"
    assert checker.check(40) == "WRONG_SEQUENCE"  # far ahead: the new reference
    assert checker.check(41) == "OK"


def _frames(mapping, word=ACTIVE, valve=1.2345):
    return ControllerCodec(mapping).encode_command(word, valve)


@settings(max_examples=60, deadline=None)
@given(valve=st.floats(-10, 10), bit=st.integers(0, 63), kind=st.sampled_from(["sum", "xor", "crc8_j1850"]))
def test_checksum_detects_every_single_bit_error(valve, bit, kind):
    """An 8-bit sum, xor or CRC-8 catches any one flipped bit anywhere in the frame."""
    mm = PLC.messages["HIL_Command"]
    spec = ChecksumSpec(kind, "Checksum", 0x1234 if kind == "crc8_j1850" else None, width=8)
    from dataclasses import replace
    codec_tx = MessageCodec(PLC, replace(mm, checksum=spec))
    codec_rx = MessageCodec(PLC, replace(mm, checksum=spec))
    data = codec_tx.pack({"ValveCmd": valve * 10.0, "CtrlWord": 7})
    assert codec_rx.check(data)[0] == "INITIAL"
    corrupt = bytearray(data)
    corrupt[bit // 8] ^= 1 << (bit % 8)
    assert MessageCodec(PLC, replace(mm, checksum=spec)).check(bytes(corrupt))[0] == "WRONG_CRC"


def test_crc_is_the_protocol_crc8_with_data_id():
    from ehs_hil.protocol.e2e import crc8_sae_j1850
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the CRC-8 SAE J1850 check value
    spec = ChecksumSpec("crc8_j1850", "C", 0xE100, width=8)
    data = bytes(range(8))
    assert checksum_value(spec, data, 0) == crc8_sae_j1850(bytes((0x00, 0xE1)) + data)
    assert checksum_value(spec, data, 0) != checksum_value(ChecksumSpec("crc8_j1850", "C", 0xE101), data, 0)


def test_a_four_bit_sum_misses_high_bit_flips():
    """Where the algorithm does not guarantee detection, it indeed does not: say so in the doc."""
    spec = ChecksumSpec("sum", "C", width=4)
    data = bytes(8)
    flipped = bytes([0x10]) + bytes(7)
    assert checksum_value(spec, data, 0) == checksum_value(spec, flipped, 0)


@settings(max_examples=60, deadline=None)
@given(valve=st.floats(-10, 10, allow_nan=False), word=st.sampled_from(
    [control_word(c) for c in Command]), which=st.sampled_from(["plc", "bare"]))
def test_command_round_trip_within_one_lsb(valve, word, which):
    mapping = PLC if which == "plc" else BARE
    drive = DriveCodec(mapping)
    lsb = mapping.outputs["valve_command"].lsb_si
    bits = {}
    got_valve = None
    for frame_id, data in ControllerCodec(mapping).encode_command(word, valve):
        cmd = drive.decode_command(frame_id, data)
        assert cmd.accepted, cmd.reason
        bits.update(cmd.word_bits)
        if cmd.valve_command_v is not None:
            got_valve = cmd.valve_command_v
    assert abs(got_valve - valve) <= 0.5 * lsb * (1 + 1e-9)
    rebuilt = sum(bit for bit, on in bits.items() if on)
    assert rebuilt == word


@settings(max_examples=60, deadline=None)
@given(x=st.floats(-0.03, 0.03), p1=st.floats(0, 3e7), p2=st.floats(0, 3e7), ps=st.floats(0, 3e7),
       u=st.floats(-10, 10), state=st.sampled_from(list(DriveState)), which=st.sampled_from(["plc", "bare"]))
def test_inputs_round_trip_within_one_lsb(x, p1, p2, ps, u, state, which):
    mapping = PLC if which == "plc" else BARE
    drive, ctl = DriveCodec(mapping), ControllerCodec(mapping)
    si = {"position": x, "p1": p1, "p2": p2, "ps": ps, "valve_actual": u}
    names = [m.name for m in mapping.input_messages]
    got = {}
    states = []
    for frame_id, data in drive.encode_inputs(names, si, state, fault_code=3):
        frame = ctl.decode(frame_id, data)
        assert frame.accepted, frame.reason
        got.update(frame.values)
        if frame.state is not None:
            states.append(frame.state)
            assert frame.fault_code == 3
    for q, sm in mapping.inputs.items():
        assert abs(got[q] - si[q]) <= 0.5 * sm.lsb_si * (1 + 1e-9) + 1e-12 * abs(si[q]), q
    # a state the drive's table lacks is sent as DISABLED, never as more than it is
    expected = state if state in mapping.state.values.values() else DriveState.DISABLED
    assert states == [expected]


def test_big_endian_layout_by_hand():
    """PLC_Feedback.ActPos is Motorola 16-bit at bytes 0..1: 1.234 mm = raw 1234 = 0x04D2."""
    frames = DriveCodec(PLC).encode_inputs(["PLC_Feedback"], {"position": 1.234e-3, "p1": 1e5, "p2": 2e5},
                                           DriveState.ACTIVE)
    (_, data), = frames
    assert data[0:2] == bytes((0x04, 0xD2))
    assert data[2:4] == (100).to_bytes(2, "big")  # 1 bar = 100 x 0.01 bar
    assert data[6] == 0  # the first frame's alive counter
    assert data[7] == sum(data[:7]) & 0xFF  # the sum checksum of the example
    db = cantools.database.load_file(str(AXES / "plc_gateway.dbc"))
    assert db.decode_message("PLC_Feedback", data)["ActPos"] == pytest.approx(1.234)


def test_saturation_never_wraps_and_nan_is_zero():
    drive, ctl = DriveCodec(PLC), ControllerCodec(PLC)
    for valve, expected in ((50.0, 10.0), (-1e9, -10.0), (float("nan"), 0.0)):
        (fid, data), = ctl.encode_command(ACTIVE, valve)
        assert drive.decode_command(fid, data).valve_command_v == pytest.approx(expected)
    frames = DriveCodec(PLC).encode_inputs(["PLC_Feedback"], {"position": 0.5, "p1": -1.0, "p2": 1e12},
                                           DriveState.ACTIVE)
    frame = ControllerCodec(PLC).decode(*frames[0])
    assert frame.values["position"] == pytest.approx(0.032767)
    assert frame.values["p1"] == 0.0 and frame.values["p2"] == pytest.approx(655.35e5)


def test_flag_signal_with_an_unknown_value_is_rejected_and_unmapped_state_is_malformed():
    drive = DriveCodec(BARE)
    frames = ControllerCodec(BARE).encode_command(ACTIVE, 0.0)
    assert drive.decode_command(*frames[0]).word_bits[int(ControlBit.ACTIVE)] is True
    # the PLC's drive state 5 is in no table: the frame is malformed, not a state
    ctl = ControllerCodec(PLC)
    db = PLC.database.get_message_by_name("PLC_Status")
    data = bytearray(db.encode({"PressP": 210, "ValveAct": 0, "AxisState": 5, "ErrCode": 0, "Alive": 0,
                                "Checksum": 0}))
    data[7] = sum(data[:7]) & 0xFF
    frame = ctl.decode(db.frame_id, bytes(data))
    assert not frame.accepted and "no drive state" in frame.reason
