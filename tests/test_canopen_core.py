"""The pure parts of the CANopen link (issue 10): CiA 408 state machine, axis file, bus
budget, SYNC counter, sample pairing, noise-shaping quantiser, generated DBC, EDS files."""
from __future__ import annotations

import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import canopen
import cantools
import pytest
from hypothesis import given, settings, strategies as st

from ehs_hil.links.canopen.axis import AxisError, load_axis, parse_axis, default_axis_path, eds_folder
from ehs_hil.links.canopen.budget import BudgetError, bus_budget, check_budget, frame_bits
from ehs_hil.links.canopen.cia408 import (CW, FAULT_STATES, STATUS_PATTERN, Cia408Device, State, arming_word,
                                          state_from_status, valve_setpoint)
from ehs_hil.links.canopen.dbcgen import axis_database, default_scales
from ehs_hil.links.canopen.quantiser import NoiseShaper
from ehs_hil.links.canopen.sync import SamplePairer, SyncCounter

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TEXT = default_axis_path().read_text()


# --- CiA 408 state machine -------------------------------------------------------------

def _device_in(state: State) -> Cia408Device:
    """A device brought into `state` through the table itself."""
    d = Cia408Device()
    d.power_up()
    walk = {State.INIT: [], State.DISABLED: [1], State.HOLD: [1, 3], State.ACTIVE: [1, 3, 7]}
    if state in walk:
        for w in walk[state]:
            d.control(w)
        return d
    for w in (1, 3, 7):
        d.control(w)
    d.fault(0x8250)
    if state is State.FAULT_REACTION:
        return d
    d.evaluate()  # -> FAULT_HOLD
    if state is State.FAULT_DISABLED:
        d.control(int(CW.D))
    elif state is State.FAULT_INIT:
        d.control(int(CW.D))
        d.control(0)
    assert d.state is state
    return d


# (state, control word) -> next state: the table of the module docstring (Moog / CiA 408)
TABLE = {
    (State.INIT, 0b0001): State.DISABLED, (State.INIT, 0b0011): State.DISABLED, (State.INIT, 0b0111): State.DISABLED,
    (State.INIT, 0b0000): State.INIT, (State.INIT, 0b0110): State.INIT,
    (State.DISABLED, 0b0011): State.HOLD, (State.DISABLED, 0b0111): State.HOLD, (State.DISABLED, 0b0001): State.DISABLED,
    (State.DISABLED, 0b0000): State.INIT, (State.DISABLED, 0b0101): State.DISABLED,
    (State.HOLD, 0b0111): State.ACTIVE, (State.HOLD, 0b0011): State.HOLD, (State.HOLD, 0b0001): State.DISABLED,
    (State.HOLD, 0b0000): State.DISABLED,
    (State.ACTIVE, 0b0111): State.ACTIVE, (State.ACTIVE, 0b0011): State.HOLD, (State.ACTIVE, 0b0000): State.HOLD,
    (State.FAULT_REACTION, 0b0111): State.FAULT_HOLD,
    (State.FAULT_HOLD, 0b0111): State.FAULT_HOLD, (State.FAULT_HOLD, 0b0001): State.FAULT_DISABLED,
    (State.FAULT_HOLD, 0b1111): State.HOLD, (State.FAULT_HOLD, 0b1011): State.HOLD,
    (State.FAULT_DISABLED, 0b0011): State.FAULT_DISABLED, (State.FAULT_DISABLED, 0b0000): State.FAULT_INIT,
    (State.FAULT_DISABLED, 0b1001): State.DISABLED, (State.FAULT_DISABLED, 0b1111): State.DISABLED,
    (State.FAULT_INIT, 0b0111): State.FAULT_INIT, (State.FAULT_INIT, 0b1000): State.INIT,
    (State.FAULT_INIT, 0b1111): State.INIT,
}


@pytest.mark.parametrize("state,word", sorted(TABLE, key=lambda k: (k[0].value, k[1])))
def test_one_transition_per_word_as_in_the_table(state, word):
    d = _device_in(state)
    d._previous_r = False  # the word before it had R low: an R in `word` is an edge
    d.control(word)
    assert d.state is TABLE[state, word]


def test_status_patterns_are_the_profiles_and_decode_back():
    assert {s.value: f"{p:04b}" for s, p in STATUS_PATTERN.items()} == {
        "NOT_READY": "0000", "INIT": "1000", "DISABLED": "1001", "HOLD": "1011", "ACTIVE": "1111",
        "FAULT_REACTION": "0111", "FAULT_HOLD": "0011", "FAULT_DISABLED": "0001", "FAULT_INIT": "0000"}
    for s, p in STATUS_PATTERN.items():
        if s is not State.NOT_READY:
            assert state_from_status(p | 0xFFF0) is s
    assert state_from_status(0, powered_up=False) is State.NOT_READY


def test_a_stuck_reset_bit_resets_once():
    d = _device_in(State.FAULT_INIT)
    d.control(int(CW.R))
    assert d.state is State.INIT
    d.fault(0x8250)
    d.evaluate()
    d.control(int(CW.R))  # still high: no edge
    assert d.state in FAULT_STATES


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.integers(0, 15), st.just(-1)), max_size=60))
def test_random_words_and_faults_keep_the_safety_rules(events):
    """The valve follows the setpoint only in ACTIVE, reached only from HOLD by a word with
    D H M; a reset never lands in ACTIVE; a fault always leaves the non-fault states."""
    d = Cia408Device()
    d.power_up()
    for ev in events:
        before = d.state
        if ev < 0:
            d.fault(0x8250)
            assert d.state in FAULT_STATES
            continue
        d.control(ev)
        if d.state is State.ACTIVE and before is not State.ACTIVE:
            assert before is State.HOLD and ev & 7 == 7
        if before in FAULT_STATES and d.state not in FAULT_STATES:
            assert d.state in (State.HOLD, State.DISABLED, State.INIT) and ev & CW.R
        assert valve_setpoint(d.state, 5.0) == (5.0 if d.state is State.ACTIVE else 0.0)
        assert d.status == STATUS_PATTERN[d.state]


@pytest.mark.parametrize("start", [s for s in State if s is not State.NOT_READY])
def test_arming_words_bring_every_state_to_active_one_step_at_a_time(start):
    d = _device_in(start)
    word, seen = 0, [d.state]
    for _ in range(12):
        word = arming_word(d.state, word)
        d.control(word)
        if d.state is not seen[-1]:
            seen.append(d.state)
        if d.state is State.ACTIVE:
            break
    assert d.state is State.ACTIVE, seen
    assert len(seen) == 1 or seen[-2] is State.HOLD  # never straight into ACTIVE from below HOLD


# --- axis file and budget --------------------------------------------------------------

def test_default_axis_loads_and_fits_the_budget():
    axis = load_axis()
    assert axis.node_ids == (1, 2, 3) and axis.sync_period_s == 1e-3
    b = check_budget(axis)
    assert b.within_limit and 45 < b.cyclic_load_pct < 50


def test_frame_bits_equal_tools_bus_load():
    spec = importlib.util.spec_from_file_location("bus_load", ROOT / "tools" / "bus_load.py")
    bl = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bl)
    for dlc in range(9):
        for ext in (False, True):
            assert frame_bits(dlc, ext) == bl.frame_bits(dlc, ext)


def _three_pressure_devices(text: str, obj: str) -> str:
    text = text.replace('name = "p2"\nnode_id = 3\nchannel = 2', 'name = "p2"\nnode_id = 4\nchannel = 1')
    text = text.replace('name = "ps"\nnode_id = 3\nchannel = 3', 'name = "ps"\nnode_id = 5\nchannel = 1')
    return text.replace('object = "0x7130"', f'object = "{obj}"')


def test_budget_arithmetic_matches_the_issue_figures():
    """Issue 10: SYNC + RPDO + valve TPDO + encoder TPDO + three pressure TPDOs ~ 64.5 %, one
    3-channel module ~ 47.5 % at 1 kHz, 1 Mbit/s. These hold with a SYNC without data
    (DLC 0) and 32-bit pressure values in the separate devices; the counter byte adds 10
    bits per period (+1.0 %)."""
    module = parse_axis(DEFAULT_TEXT, "module.toml")
    separate = parse_axis(_three_pressure_devices(DEFAULT_TEXT, "0x9130"), "separate.toml")
    assert bus_budget(module, sync_dlc=0).cyclic_load_pct == pytest.approx(47.5)
    assert bus_budget(separate, sync_dlc=0).cyclic_load_pct == pytest.approx(64.5)
    assert bus_budget(module).cyclic_load_pct == pytest.approx(48.5)
    assert bus_budget(separate).cyclic_load_pct == pytest.approx(65.5)
    with pytest.raises(BudgetError, match="over the 50 % limit"):
        check_budget(separate)
    allowed = parse_axis(_three_pressure_devices(DEFAULT_TEXT, "0x9130").replace(
        "allow_over_budget = false", "allow_over_budget = true"), "allowed.toml")
    assert not check_budget(allowed).within_limit  # allowed, still reported as over


def test_a_pdo_over_8_bytes_is_refused():
    axis = parse_axis(DEFAULT_TEXT.replace('object = "0x7130"', 'object = "0x9130"'), "big.toml")
    with pytest.raises(BudgetError, match="maps 12 bytes: a PDO holds 8"):
        bus_budget(axis)


@pytest.mark.parametrize("old,new,message", [
    ('node_id = 1\n', 'node_id = 0\n', "valve.node_id: 0 outside"),
    ('node_id = 2\n', 'node_id = 1\n', "encoder.node_id: node 1 is the valve's"),
    ('setpoint = "0x6308"', 'setpoint = "0x6301:01"', "valve.setpoint: 0x6301:01 is not a spool setpoint"),
    ('setpoint = "0x6308"', 'setpoint = "6300"', "is not an object like"),
    ('eds = "ehs_valve_cia408.eds"', 'eds = "nope.eds"', "valve.eds: no such file 'nope.eds'"),
    ('sync_period_s = 0.001', 'sync_period_s = "1 ms"', "bus.sync_period_s: expected float"),
    ('sync_counter_overflow = 240', 'sync_counter_overflow = 1', "1 is reserved"),
    ('name = "ps"', 'name = "p3"', "need exactly p1, p2 and ps"),
    ('unit = "bar"', 'unit = "psi"', "unit: 'psi'"),
    ('device_mode = 1 ', 'device_mode = 0 ', "device mode must be 1"),
])
def test_bad_axis_files_fail_with_one_line_naming_the_key(old, new, message):
    assert old in DEFAULT_TEXT
    with pytest.raises(AxisError) as info:
        parse_axis(DEFAULT_TEXT.replace(old, new, 1), "bad.toml")
    text = str(info.value)
    assert "\n" not in text and text.startswith("bad.toml: ") and message in text


# --- SYNC counter and pairing ----------------------------------------------------------

@given(st.integers(2, 240), st.integers(1, 600))
def test_sync_counter_runs_1_to_overflow(overflow, n):
    c = SyncCounter(overflow)
    values = [c.next_data()[0] for _ in range(n)]
    assert values == [(k % overflow) + 1 for k in range(n)]
    assert all(SyncCounter.follows(a, b, overflow) for a, b in zip(values, values[1:]))
    assert SyncCounter(0).next_data() == b""


def test_pairing_collects_the_tpdos_of_one_sync():
    p = SamplePairer({0x181, 0x182, 0x183})
    p.on_sync(1, 0.0)
    assert p.on_frame(0x181, b"a", 0.0001) is None
    assert p.on_frame(0x182, b"b", 0.0002) is None
    assert p.on_frame(0x182, b"x", 0.0002) is None and p.duplicates == 1
    s = p.on_frame(0x183, b"c", 0.0003)
    assert s is not None and s.counter == 1 and s.frames == {0x181: b"a", 0x182: b"b", 0x183: b"c"}
    p.on_sync(2, 0.001)
    p.on_frame(0x181, b"a", 0.0011)
    p.on_sync(3, 0.002)  # 0x182, 0x183 of SYNC 2 never came
    assert p.incomplete == 1 and p.waiting_for == {0x181, 0x182, 0x183}
    assert p.on_frame(0x7FF, b"", 0.0) is None


# --- noise-shaping quantiser -----------------------------------------------------------

@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-3000.0, 3000.0), min_size=1, max_size=400))
def test_noise_shaping_keeps_the_running_error_within_half_a_count(u):
    q = NoiseShaper()
    total = 0.0
    for x in u:
        total += x - q(x)
        assert abs(total) <= 0.5 + 1e-9


@given(st.floats(0.05, 0.95), st.integers(50, 400))
def test_mean_command_follows_a_fractional_input_only_with_shaping(frac, n):
    shaped, plain = NoiseShaper(), NoiseShaper(shaping=False)
    u = 100.0 + frac
    mean_shaped = sum(shaped(u) for _ in range(n)) / n
    mean_plain = sum(plain(u) for _ in range(n)) / n
    assert abs(mean_shaped - u) <= 0.5 / n + 1e-12
    assert abs(mean_plain - u) == pytest.approx(min(frac, 1 - frac) if frac != 0.5 else 0.5, abs=1e-9)


def test_the_error_is_shaped_to_high_frequencies():
    """Error spectrum of a slow ramp: below a tenth of the Nyquist frequency the shaped
    error has far less power than plain rounding (first-order shaping: |1 - z^-1|^2)."""
    import numpy as np

    n = 4096
    u = np.linspace(-20.0, 20.0, n) + 0.37
    q = NoiseShaper()
    e_shaped = u - np.array([q(float(x)) for x in u])
    q = NoiseShaper(shaping=False)
    e_plain = u - np.array([q(float(x)) for x in u])
    band = slice(1, n // 20)
    p_shaped = np.sum(np.abs(np.fft.rfft(e_shaped))[band] ** 2)
    p_plain = np.sum(np.abs(np.fft.rfft(e_plain))[band] ** 2)
    assert p_shaped < 0.05 * p_plain
    assert NoiseShaper(lo=-10, hi=10)(1e6) == 10


# --- generated DBC and EDS files -------------------------------------------------------

def test_generated_dbc_loads_and_scales_the_signals():
    axis = load_axis()
    db = cantools.database.load_string(axis_database(axis).as_dbc_string(), "dbc")
    enc = db.get_message_by_frame_id(0x182)
    assert enc.decode(enc.encode({"Position": 0.012345}))["Position"] == pytest.approx(0.012345, abs=1e-9)
    prs = db.get_message_by_frame_id(0x183)
    assert prs.decode(bytes([0x10, 0x27, 0, 0, 0xE8, 0x03]))["P_p1"] == pytest.approx(1e7)  # 100.00 bar
    assert db.get_message_by_name("SYNC").cycle_time == 1
    scales = default_scales(axis)
    assert scales.pressure_pa_per_count["ps"] == pytest.approx(1e3)


def test_eds_files_are_the_generators_and_load_in_the_library():
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "make_eds.py"), "--check"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    types = {"ehs_valve_cia408.eds": 408, "ehs_encoder_cia406.eds": 406, "ehs_pressure_cia404.eds": 404}
    for name, profile in types.items():
        od = canopen.import_od(str(eds_folder() / name), node_id=7)
        assert od[0x1000].default & 0xFFFF == profile
        assert od[0x1800][1].default == 0x187 and od[0x1017].default == 0
