"""The DBC mapping file: loader and load-time checks (ehs_hil.links.dbcmap_config)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from ehs_hil.busload import frame_bits
from ehs_hil.links.dbcmap_config import MappingError, load_mapping
from ehs_hil.protocol.messages import DriveState

AXES = Path(__file__).resolve().parents[1] / "axes"
PLC = AXES / "plc_gateway.toml"
BARE = AXES / "bare_drive.toml"


def _variant(tmp_path: Path, source: Path, old: str, new: str, dbc_edit: tuple[str, str] | None = None) -> Path:
    """A copy of an example mapping (and its DBC) with one text replaced."""
    text = source.read_text()
    assert old in text, old
    dbc_name = source.with_suffix(".dbc").name
    dbc_text = (AXES / dbc_name).read_text()
    if dbc_edit is not None:
        assert dbc_edit[0] in dbc_text, dbc_edit[0]
        dbc_text = dbc_text.replace(dbc_edit[0], dbc_edit[1])
    (tmp_path / dbc_name).write_text(dbc_text)
    path = tmp_path / source.name
    path.write_text(text.replace(old, new, 1))
    return path


def test_examples_load_with_their_layout():
    plc = load_mapping(PLC)
    assert plc.sample_trigger == ("PLC_Feedback", "PLC_Status")
    pos = plc.inputs["position"]
    assert pos.lsb_si == pytest.approx(1e-6) and pos.to_si(1.5) == pytest.approx(1.5e-3)
    assert plc.inputs["p1"].to_si(210.0) == pytest.approx(21e6)
    assert plc.outputs["valve_command"].from_si(5.0) == pytest.approx(50.0)  # percent of 10 V
    assert plc.state.values[8] is DriveState.FAULT
    assert plc.messages["HIL_Command"].counter.modulo == 256
    bare = load_mapping(BARE)
    assert bare.sample_trigger == ("Valve_Sample",)
    assert bare.state.values == {0: DriveState.INIT, 1: DriveState.DISABLED, 2: DriveState.HOLD,
                                 3: DriveState.ACTIVE, 4: DriveState.FAULT}  # from the DBC's value table
    # sign -1 and a gauge offset: 1000 um read is -1 mm; 201.325 kPa absolute is 1 bar gauge
    assert bare.inputs["position"].to_si(1000.0) == pytest.approx(-1e-3)
    assert bare.inputs["p1"].to_si(201.325) == pytest.approx(1e5)
    assert bare.outputs["valve_command"].from_si(-10.0) == pytest.approx(-10.0)  # mA, 10 mA = 10 V
    assert bare.messages["Valve_State"].timeout_s == pytest.approx(0.03)  # 3 x GenMsgCycleTime 10 ms


def test_warnings_state_the_expected_cost():
    plc = load_mapping(PLC)
    text = "\n".join(plc.warnings)
    assert "position step 1 um: expect hunting of about 1 um" in text
    assert "cannot carry the 0.01 mm/s ramp, which crosses one step every 0.1 s (100 samples)" in text
    assert plc.predictions["ramp_quantisation_error_rms_m"] == pytest.approx(1e-6 / 12 ** 0.5)
    assert "less than the stroke" in text  # 16-bit mm position: +-32.767 mm of a +-100 mm stroke
    assert not any("UNPROTECTED" in w for w in plc.warnings)
    bare = load_mapping(BARE)
    assert sum("UNPROTECTED" in w for w in bare.warnings) == 3


def test_bus_load_is_the_frame_arithmetic_at_the_period():
    plc = load_mapping(PLC)
    assert plc.bus_load_pct == pytest.approx(100 * 3 * frame_bits(8) * 1000 / 1e6)
    slow = load_mapping(PLC, period_s=2e-3)
    assert slow.bus_load_pct == pytest.approx(plc.bus_load_pct / 2)
    bare = load_mapping(BARE)  # the 10 ms status frame at its own cycle
    assert bare.bus_load_pct == pytest.approx(100 * (2000 + 100) * frame_bits(8) / 1e6)


@pytest.mark.parametrize("source, old, new, expected", [
    (PLC, 'message = "PLC_Feedback"\nsignal = "ActPos"', 'message = "PLC_Feedbak"\nsignal = "ActPos"',
     "message 'PLC_Feedbak' is not in plc_gateway.dbc"),
    (PLC, 'signal = "PressA"', 'signal = "PressAA"', "signal 'PressAA' is not in message PLC_Feedback"),
    (PLC, 'signal = "PressB"\nunit = "bar"', 'signal = "PressB"\nunit = "atm"', "unknown unit 'atm'"),
    (PLC, 'signal = "PressB"\nunit = "bar"', 'signal = "PressB"\nunit = "mm"', "unit mm is not a unit of pressure"),
    (BARE, '[inputs.ps]\nmessage = "Valve_Sample"\nsignal = "PS"\nunit = "kPa"\noffset = -101.325\n', '',
     "required input inputs.ps is missing"),
    (PLC, '[outputs.valve_command]\nmessage = "HIL_Command"\nsignal = "ValveCmd"',
     '[outputs.valve_command]\nmessage = "PLC_Status"\nsignal = "ValveAct"',
     "message PLC_Status is sent by PLC, not by the controller (HIL)"),
    (PLC, '[inputs.ps]\nmessage = "PLC_Status"\nsignal = "PressP"', '[inputs.ps]\nmessage = "HIL_Command"\nsignal = "Alive"',
     "message HIL_Command is sent by HIL, not by the drive (PLC)"),
    (PLC, 'full_scale = "10 V"\n\n[outputs.enable]', 'full_scale = "1 V"\n\n[outputs.enable]',
     "carries -1..1 V, too narrow for the command range -10..10 V"),
])
def test_mapping_errors_are_one_line(tmp_path, source, old, new, expected):
    path = _variant(tmp_path, source, old, new)
    with pytest.raises(MappingError) as info:
        load_mapping(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"mapping {path.name}: ")
    assert expected in message


def test_output_too_narrow_by_bit_width(tmp_path):
    # a 12-bit command at 0.1 % carries +-204.7 %: enough; at 0.01 % only +-20.47 %: too narrow
    path = _variant(tmp_path, PLC, 'dbc = "plc_gateway.dbc"', 'dbc = "plc_gateway.dbc"',
                    (' SG_ ValveCmd : 7|16@0- (0.01,0) [-100|100] "%" PLC',
                     ' SG_ ValveCmd : 7|12@0- (0.01,0) [-20.48|20.47] "%" PLC'))
    with pytest.raises(MappingError, match="too narrow for the command range"):
        load_mapping(path)


@pytest.mark.parametrize("old, new, expected", [
    ('bit = 3', 'bit = 9', "outputs.fault_reset.bit must be 0..7"),
    ('counter = { signal = "Alive", modulo = 256, increment = 1 }',
     'counter = { signal = "Alive", modulo = 256, increment = 2 }', "share no factor with the modulo 256"),
    ('checksum = { kind = "sum", signal = "Checksum" }\n\n[messages.PLC_Status]',
     'checksum = { kind = "crc8_j1850", signal = "Checksum" }\n\n[messages.PLC_Status]', "crc8_j1850 needs data_id"),
    ('checksum = { kind = "sum", signal = "Checksum" }\n\n[messages.PLC_Status]',
     'checksum = { kind = "nosuchmodule:f", signal = "Checksum" }\n\n[messages.PLC_Status]', "cannot import 'nosuchmodule'"),
    ('values = { INIT = 0, DISABLED = 1, HOLD = 2, ACTIVE = 3, FAULT = 8 }',
     'values = { INIT = 0, DISABLED = 1, HOLD = 2, ACTIVE = 3 }', "no value for FAULT"),
    ('sample = ["PLC_Feedback", "PLC_Status"]', 'sample = ["PLC_Status"]', "must be part of the sample"),
    ('unit = "mm"', 'unit = "mm"\nscale = 2', "unknown key 'scale'"),
])
def test_protection_and_structure_errors(tmp_path, old, new, expected):
    path = _variant(tmp_path, PLC, old, new)
    with pytest.raises(MappingError, match=expected):
        load_mapping(path)


def test_missing_dbc_and_bad_toml(tmp_path):
    shutil.copy(PLC, tmp_path / "plc_gateway.toml")
    with pytest.raises(MappingError, match="DBC file not found"):
        load_mapping(tmp_path / "plc_gateway.toml")
    (tmp_path / "bad.toml").write_text("dbc = \n")
    with pytest.raises(MappingError, match="not valid TOML"):
        load_mapping(tmp_path / "bad.toml")


def test_flag_words_the_signal_cannot_carry(tmp_path):
    # CtrlWord limited to 0..5 in the DBC: ENABLE|HOLD|ACTIVE = 7 cannot be sent: an error
    narrow = (' SG_ CtrlWord : 23|8@0+ (1,0) [0|255] "" PLC', ' SG_ CtrlWord : 23|8@0+ (1,0) [0|5] "" PLC')
    path = _variant(tmp_path, PLC, 'bit = 2', 'bit = 2', narrow)
    with pytest.raises(MappingError, match="the ACTIVE word sets HIL_Command.CtrlWord to 7.*could never be armed"):
        load_mapping(path)
    # 0..7: ACTIVE fits, the reset bit (8) does not: a warning, and the reset word is sent as 0
    path = _variant(tmp_path, PLC, 'bit = 2', 'bit = 2', (narrow[0], narrow[1].replace("[0|5]", "[0|7]")))
    mapping = load_mapping(path)
    assert any("FAULT_RESET word" in w and "never be reset" in w for w in mapping.warnings)
    from ehs_hil.links.dbcmap_codec import ControllerCodec, DriveCodec
    from ehs_hil.protocol.cia408 import Command, control_word

    ctl, drive = ControllerCodec(mapping), DriveCodec(mapping)
    for command, expected in ((Command.ENABLE_ACTIVE, 7), (Command.FAULT_RESET, 0), (Command.HOLD, 3)):
        (fid, data), = ctl.encode_command(control_word(command), 0.0)
        bits = drive.decode_command(fid, data).word_bits
        assert sum(bit for bit, on in bits.items() if on) == expected  # fail safe: never a clamped 7
