"""Frames of a mapped axis <-> SI values: protection and the two mirrored codecs.

Pure objects, built from a checked `Mapping` (dbcmap_config). cantools packs and unpacks
every frame (factor, offset, byte order, sign); this module adds what a user's protocol
needs around it, in the style of opendbc's CANPacker / CANParser (counter advanced and
checksum computed on packing, counter and checksum checked and timeouts per message on
parsing):

* Alive counter (per message): `signal`, `modulo`, `increment`. The sender's first
  frame carries 0, each next one (c + increment) mod modulo. The receiver accepts a
  step of 1..max_delta_counter increments (more than one: OK_SOME_LOST, frames lost),
  calls a step of 0 REPEATED (a stale frame) and anything else WRONG_SEQUENCE: a value
  behind the reference (more than half the modulo back: an old frame, late or replayed)
  leaves the reference where it is, a jump ahead becomes the new reference (so one jump
  costs one frame, and one old frame costs only itself).
* Checksum (per message), over the whole frame with the checksum signal's bits zeroed:
  - `crc8_j1850`: CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xor-out 0xFF; the same
    function as our protocol's E2E, ehs_hil.protocol.e2e) over the 16-bit data ID (low
    byte, high byte) then the frame bytes; detects every error of up to 3 bits in a
    frame of up to 8 bytes, and any frame valid for another data ID.
  - `sum`: the byte sum modulo 2^width; `xor`: the bytes XORed (folded to the width
    below 8 bits). An 8-bit or wider sum or xor detects every single-bit error; a
    narrower one does not (a flipped bit above the width vanishes from the sum).
  - a user function `module:function`, called `f(data, frame_id, data_id) -> int` with
    the checksum bits zeroed in `data`.
  - `none`.
* Values out of a signal's range saturate at its end (never wrap); a non-finite value
  encodes as 0 of the quantity. Control flags compose one integer per signal; a value
  the signal cannot carry encodes as 0 (every flag off: DISABLE), never clamped.

`ControllerCodec`: decodes the inputs, encodes the outputs. `DriveCodec`: the mirror
(the virtual target encodes the inputs and decodes the outputs) from the same mapping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ..protocol.cia408 import ControlBit
from ..protocol.e2e import crc8_sae_j1850
from ..protocol.messages import DriveState
from .dbcmap_config import ChecksumSpec, Mapping, MessageMap, SignalMap

__all__ = [
    "checksum_value",
    "CounterChecker",
    "MessageCodec",
    "InputFrame",
    "CommandFrame",
    "ControllerCodec",
    "DriveCodec",
    "ACCEPTED",
    "FLAG_BITS",
]

ACCEPTED = frozenset({"OK", "OK_SOME_LOST", "INITIAL"})
FLAG_BITS = {"enable": int(ControlBit.ENABLE), "hold": int(ControlBit.HOLD), "active": int(ControlBit.ACTIVE),
             "fault_reset": int(ControlBit.FAULT_RESET)}


def checksum_value(spec: ChecksumSpec, data: bytes, frame_id: int) -> int:
    """The checksum of `data` (checksum bits already zeroed)."""
    mask = (1 << spec.width) - 1
    kind = spec.kind
    if kind == "crc8_j1850":
        did = spec.data_id or 0
        return crc8_sae_j1850(bytes((did & 0xFF, (did >> 8) & 0xFF)) + bytes(data))
    if kind == "sum":
        return sum(data) & mask
    if kind == "xor":
        x = 0
        for byte in data:
            x ^= byte
        if spec.width < 8:
            folded = 0
            while x:
                folded ^= x & mask
                x >>= spec.width
            x = folded
        return x & mask
    if kind == "user":
        return int(spec.function(bytes(data), frame_id, spec.data_id)) & mask
    raise ValueError(f"no checksum of kind {kind!r}")


class CounterChecker:
    """Receiver side of one alive counter (module docstring)."""

    __slots__ = ("modulo", "increment", "max_delta", "last", "lost_frames", "_steps")

    def __init__(self, modulo: int, increment: int = 1, max_delta_counter: int = 3) -> None:
        self.modulo = modulo
        self.increment = increment
        self.max_delta = max(1, min(max_delta_counter, modulo - 1))
        self.last: int | None = None
        self.lost_frames = 0
        # counter difference -> number of increments it stands for
        self._steps = {(k * increment) % modulo: k for k in range(modulo - 1, 0, -1)}

    def reset(self) -> None:
        self.last = None

    def check(self, value: int) -> str:
        if not 0 <= value < self.modulo:
            return "WRONG_SEQUENCE"
        last = self.last
        if last is None:
            self.last = value
            return "INITIAL"
        delta = (value - last) % self.modulo
        if delta == 0:
            return "REPEATED"
        steps = self._steps.get(delta, self.modulo)
        if self.modulo > 2 * self.max_delta + 1 and steps > self.modulo // 2:
            return "WRONG_SEQUENCE"  # behind the reference: an old frame; the reference stays
        self.last = value
        if steps == 1:
            return "OK"
        if steps <= self.max_delta:
            self.lost_frames += steps - 1
            return "OK_SOME_LOST"
        return "WRONG_SEQUENCE"


class MessageCodec:
    """One mapped message: pack (counter, checksum) and check + unpack, with cantools."""

    def __init__(self, mapping: Mapping, mm: MessageMap, max_delta_counter: int = 3) -> None:
        self.map = mm
        self.name = mm.name
        self.frame_id = mm.frame_id
        self.message = mapping.database.get_message_by_name(mm.name)
        self.length = self.message.length
        self.counter = mm.counter
        self.checksum = mm.checksum
        self._next = 0  # the sender's next counter value
        self.checker = CounterChecker(mm.counter.modulo, mm.counter.increment, max_delta_counter) \
            if mm.counter is not None else None
        # unmapped signals: their initial value, else the value of raw 0 inside the DBC range
        self._defaults: dict[str, float] = {}
        for sig in self.message.signals:
            raw = sig.raw_initial if getattr(sig, "raw_initial", None) is not None else 0
            value = sig.conversion.raw_to_scaled(raw, decode_choices=False)
            if sig.minimum is not None:
                value = max(value, sig.minimum)
            if sig.maximum is not None:
                value = min(value, sig.maximum)
            self._defaults[sig.name] = value
        self._checksum_mask = 0
        self._checksum_bits: list[int] = []
        if self.checksum.kind != "none":
            zero = {s.name: 0 for s in self.message.signals}
            for bit in range(self.checksum.width):
                raw = dict(zero)
                raw[self.checksum.signal] = 1 << bit
                bits = int.from_bytes(self.message.encode(raw, scaling=False, strict=False), "little")
                self._checksum_bits.append(bits)
                self._checksum_mask |= bits

    def pack(self, values: dict[str, float]) -> bytes:
        """`values`: DBC physical values of the mapped signals (already saturated)."""
        data = dict(self._defaults)
        data.update(values)
        if self.counter is not None:
            data[self.counter.signal] = self._next
            self._next = (self._next + self.counter.increment) % self.counter.modulo
        if self.checksum.kind != "none":
            data[self.checksum.signal] = 0
        frame = self.message.encode(data, strict=False)
        if self.checksum.kind == "none":
            return frame
        value = checksum_value(self.checksum, frame, self.frame_id)
        acc = int.from_bytes(frame, "little")
        for bit, bits in enumerate(self._checksum_bits):
            if value >> bit & 1:
                acc |= bits
        return acc.to_bytes(len(frame), "little")

    def check(self, data: bytes) -> tuple[str, dict[str, Any] | None]:
        """(status, DBC physical values): status OK / INITIAL / OK_SOME_LOST (values given)
        or WRONG_LENGTH / WRONG_CRC / REPEATED / WRONG_SEQUENCE / MALFORMED (values None)."""
        if len(data) != self.length:
            return "WRONG_LENGTH", None
        if self.checksum.kind != "none":
            acc = int.from_bytes(data, "little")
            zeroed = (acc & ~self._checksum_mask).to_bytes(len(data), "little")
            got = 0
            for bit, bits in enumerate(self._checksum_bits):
                if acc & bits:
                    got |= 1 << bit
            if got != checksum_value(self.checksum, zeroed, self.frame_id):
                return "WRONG_CRC", None
        try:
            values = self.message.decode(bytes(data), decode_choices=False)
        except Exception:  # wire input never raises
            return "MALFORMED", None
        status = "OK"
        if self.checker is not None:
            status = self.checker.check(int(values[self.counter.signal]))
            if status not in ACCEPTED:
                return status, None
        return status, values


def _saturate(sm: SignalMap, value_si: float, limits: bool) -> float:
    """SI value -> DBC physical value inside what the signal carries (and, for outputs,
    the mapping's limits); non-finite -> 0 of the quantity."""
    if not math.isfinite(value_si):
        value_si = 0.0
    lo, hi = sm.range_si
    if limits and sm.limits_si is not None:
        lo, hi = max(lo, sm.limits_si[0]), min(hi, sm.limits_si[1])
    value_si = hi if value_si > hi else lo if value_si < lo else value_si
    return sm.from_si(value_si)


@dataclass(frozen=True, slots=True)
class InputFrame:
    """One received input frame, decoded (controller side)."""

    name: str
    status: str
    values: dict[str, float] | None  # SI quantities carried (position, p1, ...), None when rejected
    state: DriveState | None = None  # when the message carries the drive state
    fault_code: int | None = None
    reason: str | None = None

    @property
    def accepted(self) -> bool:
        return self.values is not None


@dataclass(frozen=True, slots=True)
class CommandFrame:
    """One received output frame, decoded (target side): the flags as our control word
    bits (ehs_hil.protocol.cia408.ControlBit) and the valve command in V."""

    name: str
    status: str
    word_bits: dict[int, bool] | None  # ControlBit -> set, for the flags this message carries
    valve_command_v: float | None = None
    reason: str | None = None

    @property
    def accepted(self) -> bool:
        return self.word_bits is not None


class _Side:
    def __init__(self, mapping: Mapping, max_delta_counter: int) -> None:
        self.mapping = mapping
        self.codecs = {name: MessageCodec(mapping, mm, max_delta_counter) for name, mm in mapping.messages.items()}
        self.by_id = {c.frame_id: c for c in self.codecs.values()}
        self._inputs_in: dict[str, list[SignalMap]] = {}
        for sm in mapping.inputs.values():
            self._inputs_in.setdefault(sm.message, []).append(sm)
        self._flags_in: dict[str, list] = {}
        for f in mapping.flags.values():
            self._flags_in.setdefault(f.message, []).append(f)
        self._signals = {(m.name, s.name): s for m in mapping.database.messages for s in m.signals}

    def _flag_raw_range(self, message: str, signal: str) -> tuple[int, int]:
        sig = self._signals[(message, signal)]
        lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
        hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        if sig.minimum is not None:
            lo = max(lo, math.ceil(sig.minimum))
        if sig.maximum is not None:
            hi = min(hi, math.floor(sig.maximum))
        return lo, hi


class ControllerCodec(_Side):
    """Controller side: input frames -> SI, (control word, valve V) -> output frames."""

    def __init__(self, mapping: Mapping, max_delta_counter: int = 3) -> None:
        super().__init__(mapping, max_delta_counter)
        self.output_names = [m.name for m in mapping.output_messages]
        self.input_ids = [mapping.messages[m.name].frame_id for m in mapping.input_messages]

    def decode(self, frame_id: int, data: bytes) -> InputFrame | None:
        """None for a frame that is not a mapped input."""
        codec = self.by_id.get(frame_id)
        if codec is None or codec.map.direction != "input":
            return None
        status, raw = codec.check(data)
        if raw is None:
            return InputFrame(codec.name, status, None, reason=f"{status}")
        m = self.mapping
        values: dict[str, float] = {}
        for sm in self._inputs_in.get(codec.name, ()):
            v = sm.to_si(float(raw[sm.signal]))
            if sm.limits_si is not None and not sm.limits_si[0] <= v <= sm.limits_si[1]:
                return InputFrame(codec.name, "MALFORMED", None,
                                  reason=f"{sm.quantity} {v:g} outside its limits {sm.limits_si[0]:g}..{sm.limits_si[1]:g}")
            values[sm.quantity] = v
        state = fault = None
        if m.state.message == codec.name:
            raw_state = int(raw[m.state.signal])
            state = m.state.values.get(raw_state)
            if state is None:
                return InputFrame(codec.name, "MALFORMED", None,
                                  reason=f"{m.state.message}.{m.state.signal}: raw value {raw_state} is no drive state")
        if m.fault_code is not None and m.fault_code[0] == codec.name:
            fault = int(raw[m.fault_code[1]])
        return InputFrame(codec.name, status, values, state, fault)

    def encode_command(self, word: int, valve_v: float) -> list[tuple[int, bytes]]:
        """The output frames for control word `word` (cia408 bits) and `valve_v`, in the
        mapping's message order."""
        m = self.mapping
        per_message: dict[str, dict[str, float]] = {name: {} for name in self.output_names}
        cmd = m.outputs["valve_command"]
        per_message[cmd.message][cmd.signal] = _saturate(cmd, valve_v, limits=True)
        shared: dict[tuple[str, str], int] = {}
        for f in m.flags.values():
            on = bool(word & FLAG_BITS[f.name])
            if f.bit is None:
                per_message[f.message][f.signal] = f.on if on else f.off
            else:
                shared[(f.message, f.signal)] = shared.get((f.message, f.signal), 0) | ((1 << f.bit) if on else 0)
        for (message, signal), raw in shared.items():
            lo, hi = self._flag_raw_range(message, signal)
            per_message[message][signal] = raw if lo <= raw <= hi else 0  # fail safe: every flag off
        return [(self.codecs[name].frame_id, self.codecs[name].pack(values)) for name, values in per_message.items()]


class DriveCodec(_Side):
    """The mirrored target: SI -> input frames, output frames -> control word and valve V."""

    def __init__(self, mapping: Mapping, max_delta_counter: int = 3) -> None:
        super().__init__(mapping, max_delta_counter)
        self.output_ids = [m.frame_id for m in mapping.output_messages]

    def encode_inputs(self, names, values_si: dict[str, float], state: DriveState,
                      fault_code: int = 0) -> list[tuple[int, bytes]]:
        """Frames of the input messages `names` (in that order) carrying `values_si`
        (position, p1, p2, ps, valve_actual; a missing optional one sends 0), the state and
        the fault code."""
        m = self.mapping
        out = []
        for name in names:
            values: dict[str, float] = {}
            for sm in self._inputs_in.get(name, ()):
                values[sm.signal] = _saturate(sm, values_si.get(sm.quantity, 0.0), limits=False)
            if m.state.message == name:
                values[m.state.signal] = m.state.raw_of(state)
            if m.fault_code is not None and m.fault_code[0] == name:
                lo, hi = self._flag_raw_range(*m.fault_code)
                values[m.fault_code[1]] = min(max(int(fault_code), lo), hi)
            codec = self.codecs[name]
            out.append((codec.frame_id, codec.pack(values)))
        return out

    def decode_command(self, frame_id: int, data: bytes) -> CommandFrame | None:
        codec = self.by_id.get(frame_id)
        if codec is None or codec.map.direction != "output":
            return None
        status, raw = codec.check(data)
        if raw is None:
            return CommandFrame(codec.name, status, None, reason=status)
        bits: dict[int, bool] = {}
        for f in self._flags_in.get(codec.name, ()):
            value = int(raw[f.signal])
            if f.bit is None:
                if value not in (f.on, f.off):
                    return CommandFrame(codec.name, "MALFORMED", None,
                                        reason=f"{f.message}.{f.signal}: {value} is neither on ({f.on}) nor off ({f.off})")
                bits[FLAG_BITS[f.name]] = value == f.on
            else:
                bits[FLAG_BITS[f.name]] = bool(value >> f.bit & 1)
        valve = None
        cmd = self.mapping.outputs["valve_command"]
        if cmd.message == codec.name:
            valve = cmd.to_si(float(raw[cmd.signal]))
            if cmd.limits_si is not None:
                valve = min(max(valve, cmd.limits_si[0]), cmd.limits_si[1])
        return CommandFrame(codec.name, status, bits, valve)
