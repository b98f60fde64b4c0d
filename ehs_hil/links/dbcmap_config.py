"""The DBC mapping file (`--link dbcmap --map AXIS.toml`): model, loader, load-time checks.

A mapping names the user's own DBC and says, for each controller input and output, which
message and signal carries it, in which unit, with which sign and offset, and how each
message is protected. cantools does every DBC factor and offset (the signal's physical
value is what cantools decodes); the mapping only converts that physical value to SI:

    value_si  = factor_si * (sign * dbc_value + offset)          (inputs and outputs)
    dbc_value = sign * (value_si / factor_si - offset)

`factor_si` is the unit's size in SI (mm: 1e-3 m, bar: 1e5 Pa, ...); `offset` is in the
mapping's unit (a gauge transmitter read as absolute pressure: offset = 1.01325 bar).
`percent` and `mA` are "of full scale": `full_scale = "10 V"` says what 100 % (or
`full_scale_ma` mA) stands for.

Everything is checked at load, before anything is sent, and every failure is one line
(`MappingError`, exit 2 at the CLI): the file's keys, the DBC, every message and signal,
the senders (inputs are sent by the drive node, outputs by the controller node), the
units, the required inputs, the width of every output against its command range, the
protection signals, the receive timeouts, the sample trigger. What the mapping costs the
controller is said as warnings with the expected cost (position resolution: hunting and
ramp error; pressure: force uncertainty; valve command: piston speed per step), and the
bus load at the chosen period (`ehs_hil.busload`). Pure: reads two files, no bus.
docs/dbcmap.md explains the file with the two example axes in `axes/`.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import cantools

from ..busload import load_pct
from . import LinkError
from ..physics.params import DEFAULT_PERIOD_S, SystemParams
from ..protocol.messages import DriveState

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

__all__ = [
    "MappingError",
    "Unit",
    "UNITS",
    "SignalMap",
    "FlagMap",
    "StateMap",
    "CounterSpec",
    "ChecksumSpec",
    "MessageMap",
    "Mapping",
    "load_mapping",
    "INPUTS",
    "OUTPUTS",
    "REQUIRED_INPUTS",
    "REQUIRED_OUTPUTS",
    "FLAGS",
    "examples_dir",
    "resolve_map_path",
]


class MappingError(LinkError):
    """A mapping file that cannot be used; the message is one line (a LinkError: the CLI
    prints it and exits 2, before anything is sent)."""


# -- units ------------------------------------------------------------------------

@dataclass(frozen=True)
class Unit:
    name: str
    dimension: str  # length, pressure, voltage; "full_scale" for percent and mA
    factor_si: float | None  # SI per unit; None: from the full-scale value


UNITS: dict[str, Unit] = {u.name: u for u in (
    Unit("m", "length", 1.0),
    Unit("mm", "length", 1e-3),
    Unit("um", "length", 1e-6),
    Unit("Pa", "pressure", 1.0),
    Unit("kPa", "pressure", 1e3),
    Unit("bar", "pressure", 1e5),
    Unit("psi", "pressure", 6894.757293168361),
    Unit("V", "voltage", 1.0),
    Unit("mA", "full_scale", None),
    Unit("percent", "full_scale", None),
)}
_UNIT_ALIASES = {"%": "percent", "µm": "um", "μm": "um"}

# quantity -> its dimension (SI unit: m, Pa, V)
INPUTS = {"position": "length", "p1": "pressure", "p2": "pressure", "ps": "pressure", "valve_actual": "voltage"}
OUTPUTS = {"valve_command": "voltage"}
REQUIRED_INPUTS = ("position", "p1", "p2", "ps", "drive_state")
REQUIRED_OUTPUTS = ("valve_command", "enable", "hold", "active")
FLAGS = ("enable", "hold", "active", "fault_reset")  # CiA 408-style control levels (ehs_hil.protocol.cia408)
_SI_NAME = {"length": "m", "pressure": "Pa", "voltage": "V"}
CHECKSUM_KINDS = ("crc8_j1850", "sum", "xor", "none")


# -- model --------------------------------------------------------------------------

@dataclass(frozen=True)
class SignalMap:
    """One physical quantity in one DBC signal (module docstring for the conversion)."""

    quantity: str  # position, p1, ..., valve_command
    message: str
    signal: str
    unit: str
    factor_si: float
    sign: int
    offset: float  # in `unit`
    limits_si: tuple[float, float] | None  # inputs: plausible range; outputs: clamp range
    lsb_si: float  # one raw step of the signal, in SI
    range_si: tuple[float, float]  # what the signal can carry, in SI

    def to_si(self, dbc_value: float) -> float:
        return self.factor_si * (self.sign * dbc_value + self.offset)

    def from_si(self, value_si: float) -> float:
        return self.sign * (value_si / self.factor_si - self.offset)


@dataclass(frozen=True)
class FlagMap:
    """One control level (enable, hold, active, fault reset): bit `bit` of an integer
    signal (several flags may share the signal), or the whole signal with `on` / `off`."""

    name: str
    message: str
    signal: str
    bit: int | None
    on: int = 1
    off: int = 0


@dataclass(frozen=True)
class StateMap:
    """The drive state: raw value of `signal` -> DriveState (any other value: the frame
    is malformed). `fault_code_signal`: optional raw fault code in the same message."""

    message: str
    signal: str
    values: dict[int, DriveState]

    def raw_of(self, state: DriveState) -> int:
        """Raw value the mirrored drive sends for `state`; a state the map lacks (INIT
        in many PLCs) is sent as DISABLED: never a state that claims more than it is."""
        for raw, s in self.values.items():
            if s is state:
                return raw
        for raw, s in self.values.items():
            if s is DriveState.DISABLED:
                return raw
        raise MappingError("drive_state: no DISABLED value")  # checked at load


@dataclass(frozen=True)
class CounterSpec:
    signal: str
    modulo: int
    increment: int = 1


@dataclass(frozen=True)
class ChecksumSpec:
    kind: str  # crc8_j1850, sum, xor, none, or "user"
    signal: str | None
    data_id: int | None = None  # crc8_j1850: 16-bit data ID, low byte then high byte first
    function: Callable[..., int] | None = None  # user: f(data_with_checksum_zeroed, frame_id, data_id) -> int
    function_name: str | None = None
    width: int = 8


@dataclass(frozen=True)
class MessageMap:
    name: str
    frame_id: int
    extended: bool
    length: int
    direction: str  # "input" (drive -> controller) or "output" (controller -> drive)
    counter: CounterSpec | None
    checksum: ChecksumSpec
    cycle_s: float | None  # the DBC's GenMsgCycleTime
    timeout_s: float | None  # receive timeout (inputs): set, or timeout_cycles * cycle_s
    rate_hz: float  # frames per second at the chosen period (bus load)
    signals: tuple[str, ...]  # mapped signals (quantities, flags, state, protection)

    @property
    def protected(self) -> bool:
        return self.counter is not None or self.checksum.kind != "none"


@dataclass
class Mapping:
    path: Path
    dbc_path: Path
    database: Any  # cantools Database
    controller_node: str
    drive_node: str
    period_s: float
    bitrate_bps: float
    inputs: dict[str, SignalMap]
    outputs: dict[str, SignalMap]
    flags: dict[str, FlagMap]
    state: StateMap
    fault_code: tuple[str, str] | None  # (message, signal) of an optional raw fault code
    messages: dict[str, MessageMap]
    sample_trigger: tuple[str, ...]
    bus_load_pct: float
    warnings: list[str] = field(default_factory=list)
    predictions: dict[str, Any] = field(default_factory=dict)
    text: str = ""  # the mapping file as read (for the log's sidecar)

    @property
    def input_messages(self) -> list[MessageMap]:
        return [m for m in self.messages.values() if m.direction == "input"]

    @property
    def output_messages(self) -> list[MessageMap]:
        return [m for m in self.messages.values() if m.direction == "output"]

    def describe(self) -> dict[str, Any]:
        """JSON-ready summary (result files, sidecars)."""
        return {
            "map": str(self.path), "dbc": str(self.dbc_path), "period_s": self.period_s,
            "controller_node": self.controller_node, "drive_node": self.drive_node,
            "sample_trigger": list(self.sample_trigger), "bus_load_pct": round(self.bus_load_pct, 3),
            "messages": {m.name: {"id": m.frame_id, "direction": m.direction,
                                  "counter": None if m.counter is None else vars(m.counter),
                                  "checksum": m.checksum.function_name or m.checksum.kind,
                                  "timeout_s": m.timeout_s} for m in self.messages.values()},
            "resolution": {q: s.lsb_si for q, s in {**self.inputs, **self.outputs}.items()},
            "warnings": list(self.warnings), "predictions": dict(self.predictions),
        }


def examples_dir() -> Path:
    """The example axes: `ehs_hil/data/axes` in an installed wheel (pyproject.toml maps the
    repo's `axes/` folder there), else `axes/` of the source tree."""
    here = Path(__file__).resolve()
    installed = here.parents[1] / "data" / "axes"
    return installed if installed.is_dir() else here.parents[2] / "axes"


def resolve_map_path(name: str | Path) -> Path:
    """A mapping file by path; a name that is no file but an example axis (`plc_gateway`,
    `bare_drive.toml`) is that example."""
    path = Path(name)
    if path.exists():
        return path
    example = examples_dir() / (path.name if path.suffix == ".toml" else f"{path.name}.toml")
    return example if path.parent == Path(".") and example.is_file() else path


# -- loader -------------------------------------------------------------------------

_TOP_KEYS = {"dbc", "controller_node", "drive_node", "period_s", "bitrate", "timeout_cycles", "sample",
             "inputs", "outputs", "messages"}
_SIGNAL_KEYS = {"message", "signal", "unit", "sign", "offset", "limits", "full_scale", "full_scale_ma"}
_FLAG_KEYS = {"message", "signal", "bit", "on", "off"}
_STATE_KEYS = {"message", "signal", "values"}
_MESSAGE_KEYS = {"counter", "checksum", "timeout_s"}


def load_mapping(path: str | Path, params: SystemParams | None = None, period_s: float | None = None) -> Mapping:
    """Read and check a mapping file; raise MappingError (one line) on anything unusable.
    `params`: the controller's model (command range, stroke, what resolution costs);
    `period_s`: the control period (default: the file's `period_s`, else the sample
    trigger's GenMsgCycleTime, else 1 ms)."""
    return _Loader(Path(path), params or SystemParams(), period_s).load()


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


class _Loader:
    def __init__(self, path: Path, params: SystemParams, period_s: float | None) -> None:
        self.path = path
        self.params = params
        self.period_arg = period_s
        self.where = f"mapping {path.name}"
        self.warnings: list[str] = []
        self.predictions: dict[str, Any] = {}
        self.used: dict[str, set[str]] = {}  # message -> mapped signals
        self.direction: dict[str, str] = {}

    def fail(self, text: str) -> MappingError:
        return MappingError(_one_line(f"{self.where}: {text}"))

    # top level ----------------------------------------------------------------
    def load(self) -> Mapping:
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise MappingError(f"mapping file not found: {self.path}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise MappingError(_one_line(f"cannot read mapping {self.path}: {exc}")) from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise self.fail(f"not valid TOML: {exc}") from None
        self._keys(data, _TOP_KEYS, "the file")
        dbc = data.get("dbc")
        if not isinstance(dbc, str) or not dbc:
            raise self.fail("`dbc` (the DBC file, relative to the mapping file) is missing")
        dbc_path = (self.path.parent / dbc).resolve()
        try:
            self.db = cantools.database.load_file(str(dbc_path))
        except FileNotFoundError:
            raise self.fail(f"DBC file not found: {dbc_path}") from None
        except Exception as exc:  # cantools raises many types for a broken file
            raise self.fail(f"cannot load DBC {dbc_path.name}: {exc}") from None
        self.dbc_name = dbc_path.name
        nodes = {n.name for n in self.db.nodes}
        self.controller_node = self._str(data, "controller_node", "the file")
        self.drive_node = self._str(data, "drive_node", "the file")
        for role, node in (("controller_node", self.controller_node), ("drive_node", self.drive_node)):
            if nodes and node not in nodes:
                raise self.fail(f"{role} {node!r} is not a node of {self.dbc_name} (nodes: {', '.join(sorted(nodes))})")
        if self.controller_node == self.drive_node:
            raise self.fail("controller_node and drive_node must differ")

        inputs_t = self._table(data, "inputs", "the file")
        outputs_t = self._table(data, "outputs", "the file")
        for name in inputs_t:
            if name not in INPUTS and name not in ("drive_state", "fault_code"):
                raise self.fail(f"inputs.{name}: unknown input (known: {', '.join([*INPUTS, 'drive_state', 'fault_code'])})")
        for name in outputs_t:
            if name not in OUTPUTS and name not in FLAGS:
                raise self.fail(f"outputs.{name}: unknown output (known: {', '.join([*OUTPUTS, *FLAGS])})")
        for name in REQUIRED_INPUTS:
            if name not in inputs_t:
                raise self.fail(f"required input inputs.{name} is missing")
        for name in REQUIRED_OUTPUTS:
            if name not in outputs_t:
                raise self.fail(f"required output outputs.{name} is missing")

        inputs = {q: self._signal_map(f"inputs.{q}", q, INPUTS[q], self._table(inputs_t, q, "inputs"), "input")
                  for q in INPUTS if q in inputs_t}
        outputs = {q: self._signal_map(f"outputs.{q}", q, OUTPUTS[q], self._table(outputs_t, q, "outputs"), "output")
                   for q in OUTPUTS if q in outputs_t}
        flags = {f: self._flag_map(f, self._table(outputs_t, f, "outputs")) for f in FLAGS if f in outputs_t}
        self._check_flag_sharing(flags)
        self._check_flag_words(flags)
        state = self._state_map(self._table(inputs_t, "drive_state", "inputs"))
        fault_code = None
        if "fault_code" in inputs_t:
            t = self._table(inputs_t, "fault_code", "inputs")
            self._keys(t, {"message", "signal"}, "inputs.fault_code")
            msg, sig = self._message_signal("inputs.fault_code", t, "input")
            self._integer_signal("inputs.fault_code", msg, sig)
            fault_code = (msg.name, sig.name)
        if "fault_reset" not in flags:
            self.warnings.append("outputs.fault_reset is not mapped: a drive in FAULT must be reset at the drive")

        period_s = self._period(data, inputs)
        self._check_command_range(outputs["valve_command"])
        self._check_input_ranges(inputs)
        messages_t = self._table(data, "messages", "the file", required=False)
        for name in messages_t:
            if name not in self.used:
                raise self.fail(f"messages.{name}: no mapped signal uses this message")
        trigger = self._trigger(data, inputs)
        timeout_cycles = data.get("timeout_cycles", 3)
        if not isinstance(timeout_cycles, (int, float)) or isinstance(timeout_cycles, bool) or timeout_cycles <= 0:
            raise self.fail("timeout_cycles must be a number > 0")
        messages = {name: self._message_map(name, self._table(messages_t, name, "messages", required=False),
                                            period_s, trigger, float(timeout_cycles))
                    for name in self.used}
        for m in messages.values():
            if not m.protected:
                self.warnings.append(
                    f"UNPROTECTED message {m.name} ({m.direction}): no alive counter and no checksum, so a "
                    f"corrupted, repeated or stuck frame is taken as good data")
        bitrate = data.get("bitrate")
        if bitrate is None:
            attribute = self.db.dbc.attributes.get("Baudrate") if self.db.dbc else None
            bitrate = attribute.value if attribute is not None else 1e6
        if not isinstance(bitrate, (int, float)) or isinstance(bitrate, bool) or bitrate <= 0:
            raise self.fail("bitrate must be a number of bit/s > 0")
        bus = load_pct(((m.length, m.extended, m.rate_hz) for m in messages.values()), float(bitrate))
        self.predictions["bus_load_pct"] = round(bus, 3)
        if bus > 100.0:
            raise self.fail(f"the mapped messages need {bus:.1f} % of the {bitrate:g} bit/s bus at "
                            f"{period_s * 1e3:g} ms: they cannot be sent")
        if bus > 50.0:
            self.warnings.append(f"bus load {bus:.1f} % at {period_s * 1e3:g} ms (worst case, mapped messages "
                                 f"only): above 50 %, frames will queue behind other traffic")
        self._resolution(inputs, outputs, period_s)
        return Mapping(
            path=self.path, dbc_path=dbc_path, database=self.db, controller_node=self.controller_node,
            drive_node=self.drive_node, period_s=period_s, bitrate_bps=float(bitrate), inputs=inputs,
            outputs=outputs, flags=flags, state=state, fault_code=fault_code, messages=messages,
            sample_trigger=trigger, bus_load_pct=bus, warnings=self.warnings, predictions=self.predictions,
            text=text)

    # helpers ------------------------------------------------------------------
    def _keys(self, table: dict, allowed: set[str], where: str) -> None:
        for key in table:
            if key not in allowed:
                raise self.fail(f"{where}: unknown key {key!r} (known: {', '.join(sorted(allowed))})")

    def _table(self, data: dict, key: str, where: str, required: bool = True) -> dict:
        value = data.get(key)
        if value is None:
            if required:
                raise self.fail(f"{where}: [{key}] is missing")
            return {}
        if not isinstance(value, dict):
            raise self.fail(f"{where}: {key} must be a table")
        return value

    def _str(self, data: dict, key: str, where: str) -> str:
        value = data.get(key)
        if not isinstance(value, str) or not value:
            raise self.fail(f"{where}: `{key}` (a name) is missing")
        return value

    def _number(self, table: dict, key: str, where: str, default: float | None = None) -> float | None:
        value = table.get(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(f"{where}.{key} must be a finite number, not {value!r}")
        return float(value)

    def _message_signal(self, where: str, table: dict, direction: str):
        msg_name = self._str(table, "message", where)
        sig_name = self._str(table, "signal", where)
        try:
            msg = self.db.get_message_by_name(msg_name)
        except KeyError:
            raise self.fail(f"{where}: message {msg_name!r} is not in {self.dbc_name}") from None
        try:
            sig = msg.get_signal_by_name(sig_name)
        except KeyError:
            raise self.fail(f"{where}: signal {sig_name!r} is not in message {msg_name} of {self.dbc_name}") from None
        node = self.drive_node if direction == "input" else self.controller_node
        if node not in msg.senders:
            who = "the drive" if direction == "input" else "the controller"
            senders = ", ".join(msg.senders) or "none"
            raise self.fail(f"{where}: message {msg_name} is sent by {senders}, not by {who} ({node}); "
                            f"an {direction} must be sent by {node}")
        other = self.direction.setdefault(msg.name, direction)
        if other != direction:
            raise self.fail(f"{where}: message {msg_name} carries both inputs and outputs")
        if msg.length > 8:
            raise self.fail(f"{where}: message {msg_name} is {msg.length} bytes: classic CAN carries at most 8")
        if sig.multiplexer_ids is not None or sig.is_multiplexer:
            raise self.fail(f"{where}: signal {sig_name} is multiplexed: not supported")
        self.used.setdefault(msg.name, set()).add(sig.name)
        return msg, sig

    def _integer_signal(self, where: str, msg, sig) -> None:
        conv = sig.conversion
        if sig.is_float or conv.scale != 1 or conv.offset != 0:
            raise self.fail(f"{where}: signal {msg.name}.{sig.name} must be a plain integer (factor 1, offset 0)")

    def _unit(self, where: str, table: dict, dimension: str) -> tuple[str, float]:
        unit = table.get("unit")
        if not isinstance(unit, str):
            raise self.fail(f"{where}.unit is missing (one of {', '.join(UNITS)})")
        unit = _UNIT_ALIASES.get(unit, unit)
        spec = UNITS.get(unit)
        if spec is None:
            raise self.fail(f"{where}: unknown unit {table['unit']!r} (known: {', '.join(UNITS)})")
        if spec.dimension == "full_scale":
            fs = table.get("full_scale")
            if not isinstance(fs, str) or len(fs.split()) != 2:
                raise self.fail(f"{where}: unit {unit} needs full_scale = \"<number> <unit>\" (e.g. \"10 V\")")
            number, fs_unit = fs.split()
            fs_unit = _UNIT_ALIASES.get(fs_unit, fs_unit)
            fs_spec = UNITS.get(fs_unit)
            try:
                value = float(number)
            except ValueError:
                raise self.fail(f"{where}.full_scale: {number!r} is not a number") from None
            if fs_spec is None or fs_spec.dimension != dimension:
                raise self.fail(f"{where}.full_scale: unit {fs_unit!r} is not a unit of {dimension} "
                                f"({', '.join(u.name for u in UNITS.values() if u.dimension == dimension)})")
            if not (value > 0 and math.isfinite(value)):
                raise self.fail(f"{where}.full_scale must be > 0")
            span = 100.0
            if unit == "mA":
                span = self._number(table, "full_scale_ma", where)
                if span is None or span <= 0:
                    raise self.fail(f"{where}: unit mA needs full_scale_ma (the current at full_scale) > 0")
            return unit, value * fs_spec.factor_si / span
        if "full_scale" in table or "full_scale_ma" in table:
            raise self.fail(f"{where}: full_scale is only for percent and mA, not {unit}")
        if spec.dimension != dimension:
            raise self.fail(f"{where}: unit {unit} is not a unit of {dimension} "
                            f"({', '.join(u.name for u in UNITS.values() if u.dimension in (dimension, 'full_scale'))})")
        return unit, spec.factor_si

    def _signal_range(self, sig) -> tuple[float, float, float]:
        """(lo, hi, lsb) the signal carries, in its DBC physical value (cantools' scaling)."""
        conv = sig.conversion
        scale, offset = float(conv.scale), float(conv.offset)
        if sig.is_float:
            big = 3.4e38 if sig.length == 32 else 1.7e308
            lo, hi = -big, big
            lsb = abs(scale) * (2.0 ** -23 if sig.length == 32 else 2.0 ** -52)  # relative; near 1.0
        else:
            if sig.is_signed:
                rlo, rhi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
            else:
                rlo, rhi = 0, (1 << sig.length) - 1
            a, b = rlo * scale + offset, rhi * scale + offset
            lo, hi = min(a, b), max(a, b)
            lsb = abs(scale)
        if sig.minimum is not None:
            lo = max(lo, float(sig.minimum))
        if sig.maximum is not None:
            hi = min(hi, float(sig.maximum))
        if lo > hi:
            raise self.fail(f"signal {sig.name}: its DBC range [{sig.minimum}|{sig.maximum}] is empty for its bit width")
        return lo, hi, lsb

    def _signal_map(self, where: str, quantity: str, dimension: str, table: dict, direction: str) -> SignalMap:
        self._keys(table, _SIGNAL_KEYS, where)
        msg, sig = self._message_signal(where, table, direction)
        unit, factor = self._unit(where, table, dimension)
        sign = table.get("sign", 1)
        if sign not in (1, -1) or isinstance(sign, bool):
            raise self.fail(f"{where}.sign must be 1 or -1, not {sign!r}")
        offset = self._number(table, "offset", where, 0.0)
        lo, hi, lsb = self._signal_range(sig)
        ends = sorted((factor * (sign * lo + offset), factor * (sign * hi + offset)))
        limits = table.get("limits")
        limits_si = None
        if limits is not None:
            if (not isinstance(limits, list) or len(limits) != 2
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in limits)
                    or not limits[0] < limits[1]):
                raise self.fail(f"{where}.limits must be [low, high] in {unit} with low < high")
            limits_si = (limits[0] * factor, limits[1] * factor)
        return SignalMap(quantity, msg.name, sig.name, unit, factor, int(sign), offset, limits_si,
                         lsb * factor, (ends[0], ends[1]))

    def _flag_map(self, name: str, table: dict) -> FlagMap:
        where = f"outputs.{name}"
        self._keys(table, _FLAG_KEYS, where)
        msg, sig = self._message_signal(where, table, "output")
        self._integer_signal(where, msg, sig)
        lo, hi, _ = self._signal_range(sig)
        bit = table.get("bit")
        if bit is not None:
            if "on" in table or "off" in table:
                raise self.fail(f"{where}: give either bit or on/off, not both")
            if not isinstance(bit, int) or isinstance(bit, bool) or not 0 <= bit < sig.length:
                raise self.fail(f"{where}.bit must be 0..{sig.length - 1} (signal {sig.name} is {sig.length} bits)")
            return FlagMap(name, msg.name, sig.name, bit)
        on, off = table.get("on", 1), table.get("off", 0)
        for key, value in (("on", on), ("off", off)):
            if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
                raise self.fail(f"{where}.{key} must be an integer in {lo:g}..{hi:g} (signal {sig.name})")
        if on == off:
            raise self.fail(f"{where}: on and off must differ")
        return FlagMap(name, msg.name, sig.name, None, on, off)

    def _check_flag_sharing(self, flags: dict[str, FlagMap]) -> None:
        by_signal: dict[tuple[str, str], list[FlagMap]] = {}
        for f in flags.values():
            by_signal.setdefault((f.message, f.signal), []).append(f)
        for (msg, sig), group in by_signal.items():
            if len(group) > 1:
                if any(f.bit is None for f in group):
                    raise self.fail(f"outputs.{group[1].name}: signal {msg}.{sig} is shared by "
                                    f"{', '.join(f.name for f in group)}: shared signals need `bit`")
                bits = [f.bit for f in group]
                if len(set(bits)) != len(bits):
                    raise self.fail(f"outputs: {', '.join(f.name for f in group)} use the same bit of {msg}.{sig}")

    def _check_flag_words(self, flags: dict[str, FlagMap]) -> None:
        """Bits sharing a signal compose one raw value; one the signal cannot carry is sent as
        0 (every flag off: fail safe). The words the controller needs must fit: ACTIVE
        (enable|hold|active) or the axis can never run (error), FAULT_RESET alone (warning)."""
        words = {"ACTIVE": ("enable", "hold", "active"), "FAULT_RESET": ("fault_reset",)}
        for word, names in words.items():
            raws: dict[tuple[str, str], int] = {}
            for f in flags.values():
                if f.bit is not None and f.name in names:
                    raws[(f.message, f.signal)] = raws.get((f.message, f.signal), 0) | (1 << f.bit)
            for (msg, sig), raw in raws.items():
                signal = self.db.get_message_by_name(msg).get_signal_by_name(sig)
                lo, hi, _ = self._signal_range(signal)
                if not lo <= raw <= hi:
                    text = (f"outputs: the {word} word sets {msg}.{sig} to {raw}, outside its DBC range "
                            f"{lo:g}..{hi:g}: it would be sent as 0 (every flag off)")
                    if word == "ACTIVE":
                        raise self.fail(text + ", so the drive could never be armed")
                    self.warnings.append(text + ", so a fault can never be reset from here")

    def _state_map(self, table: dict) -> StateMap:
        where = "inputs.drive_state"
        self._keys(table, _STATE_KEYS, where)
        msg, sig = self._message_signal(where, table, "input")
        self._integer_signal(where, msg, sig)
        values_t = table.get("values")
        mapping: dict[int, DriveState] = {}
        if values_t is None:
            # the DBC's value table, by name (INIT, DISABLED, HOLD, ACTIVE, FAULT)
            for raw, name in (sig.choices or {}).items():
                state = DriveState.__members__.get(str(name).upper())
                if state is not None:
                    mapping[int(raw)] = state
        else:
            if not isinstance(values_t, dict):
                raise self.fail(f"{where}.values must be a table STATE = raw value")
            for name, raw in values_t.items():
                state = DriveState.__members__.get(str(name).upper())
                if state is None:
                    raise self.fail(f"{where}.values: unknown state {name!r} (known: {', '.join(DriveState.__members__)})")
                if not isinstance(raw, int) or isinstance(raw, bool):
                    raise self.fail(f"{where}.values.{name} must be an integer")
                if raw in mapping:
                    raise self.fail(f"{where}.values: raw value {raw} is given to two states")
                mapping[raw] = state
        lo, hi, _ = self._signal_range(sig)
        for raw in mapping:
            if not lo <= raw <= hi:
                raise self.fail(f"{where}: raw value {raw} is outside signal {sig.name}'s range {lo:g}..{hi:g}")
        missing = [s.name for s in (DriveState.DISABLED, DriveState.HOLD, DriveState.ACTIVE, DriveState.FAULT)
                   if s not in mapping.values()]
        if missing:
            raise self.fail(f"{where}: no value for {', '.join(missing)} (give values = {{ DISABLED = 1, ... }} "
                            f"or name them in the DBC's value table)")
        return StateMap(msg.name, sig.name, mapping)

    def _period(self, data: dict, inputs: dict[str, SignalMap]) -> float:
        if self.period_arg is not None:
            period = float(self.period_arg)
        elif "period_s" in data:
            period = self._number(data, "period_s", "the file")
        else:
            msg = self.db.get_message_by_name(inputs["position"].message)
            period = msg.cycle_time / 1000.0 if msg.cycle_time else DEFAULT_PERIOD_S
        if not 1e-4 <= period <= 0.1:
            raise self.fail(f"period_s {period:g} s is outside [0.0001, 0.1] s")
        return period

    def _check_command_range(self, cmd: SignalMap) -> None:
        usat = self.params.valve.saturation_v
        lo, hi = cmd.limits_si if cmd.limits_si is not None else (-usat, usat)
        lo, hi = max(lo, -usat), min(hi, usat)
        if lo > -usat or hi < usat:
            self.warnings.append(f"outputs.valve_command: limits {lo:g}..{hi:g} V are narrower than the controller's "
                                 f"saturation +-{usat:g} V: commands beyond are clamped")
        rlo, rhi = cmd.range_si
        tol = 0.5 * cmd.lsb_si
        if rlo > lo + tol or rhi < hi - tol:
            raise self.fail(
                f"outputs.valve_command: signal {cmd.message}.{cmd.signal} carries {rlo:g}..{rhi:g} V, "
                f"too narrow for the command range {lo:g}..{hi:g} V (widen the signal, change its factor, "
                f"or set limits)")

    def _check_input_ranges(self, inputs: dict[str, SignalMap]) -> None:
        cyl = self.params.cylinder
        pos = inputs["position"]
        stroke = cyl.stroke_half_m
        if pos.range_si[0] > -stroke or pos.range_si[1] < stroke:
            self.warnings.append(
                f"inputs.position: signal {pos.message}.{pos.signal} carries {pos.range_si[0] * 1e3:+.3f}.."
                f"{pos.range_si[1] * 1e3:+.3f} mm, less than the stroke +-{stroke * 1e3:g} mm: keep the axis "
                f"inside it (a position at the end of the signal's range reads as that end)")
        for q in ("p1", "p2", "ps"):
            p = inputs[q]
            if p.range_si[1] < cyl.supply_pressure_pa:
                self.warnings.append(f"inputs.{q}: signal {p.message}.{p.signal} reaches only "
                                     f"{p.range_si[1] / 1e5:g} bar, below the supply {cyl.supply_pressure_pa / 1e5:g} bar")

    def _trigger(self, data: dict, inputs: dict[str, SignalMap]) -> tuple[str, ...]:
        value = data.get("sample")
        if value is None:
            names = []
            for q in ("position", "p1", "p2", "ps"):
                if inputs[q].message not in names:
                    names.append(inputs[q].message)
            if len(names) > 2:
                raise self.fail(f"position and pressures come in {len(names)} messages ({', '.join(names)}): "
                                f"say which one or two complete a sample with sample = [...]")
            return tuple(names)
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list) or not 1 <= len(value) <= 2 or not all(isinstance(v, str) for v in value):
            raise self.fail("sample must be one message name or a list of two (the pair that completes a sample)")
        if len(set(value)) != len(value):
            raise self.fail("sample names the same message twice")
        for name in value:
            if self.direction.get(name) != "input":
                raise self.fail(f"sample: {name!r} is not a mapped input message")
        if inputs["position"].message not in value:
            raise self.fail(f"sample: the position's message {inputs['position'].message} must be part of the sample")
        return tuple(value)

    def _message_map(self, name: str, table: dict, period_s: float, trigger: tuple[str, ...],
                     timeout_cycles: float) -> MessageMap:
        where = f"messages.{name}"
        self._keys(table, _MESSAGE_KEYS, where)
        msg = self.db.get_message_by_name(name)
        direction = self.direction[name]
        counter = None
        ct = table.get("counter")
        signals = set(self.used[name])
        if ct is not None:
            if not isinstance(ct, dict):
                raise self.fail(f"{where}.counter must be a table {{ signal = ..., modulo = ..., increment = ... }}")
            self._keys(ct, {"signal", "modulo", "increment"}, f"{where}.counter")
            sig = self._own_signal(where + ".counter", msg, ct, signals)
            self._integer_signal(where + ".counter", msg, sig)
            lo, hi, _ = self._signal_range(sig)
            if lo != 0:
                raise self.fail(f"{where}.counter: signal {sig.name} must be unsigned from 0")
            modulo = ct.get("modulo", int(hi) + 1)
            increment = ct.get("increment", 1)
            if not isinstance(modulo, int) or isinstance(modulo, bool) or not 2 <= modulo <= int(hi) + 1:
                raise self.fail(f"{where}.counter.modulo must be an integer in 2..{int(hi) + 1} (signal {sig.name})")
            if not isinstance(increment, int) or isinstance(increment, bool) or not 1 <= increment < modulo \
                    or math.gcd(increment, modulo) != 1:
                raise self.fail(f"{where}.counter.increment must be 1..{modulo - 1} and share no factor with the "
                                f"modulo {modulo} (so the counter visits every value)")
            counter = CounterSpec(sig.name, modulo, increment)
        checksum = ChecksumSpec("none", None)
        cs = table.get("checksum")
        if cs is not None:
            if not isinstance(cs, dict):
                raise self.fail(f"{where}.checksum must be a table {{ kind = ..., signal = ... }}")
            self._keys(cs, {"kind", "signal", "data_id"}, f"{where}.checksum")
            kind = cs.get("kind")
            if not isinstance(kind, str):
                raise self.fail(f"{where}.checksum.kind is missing ({', '.join(CHECKSUM_KINDS)} or module:function)")
            if kind != "none":
                sig = self._own_signal(where + ".checksum", msg, cs, signals)
                self._integer_signal(where + ".checksum", msg, sig)
                if sig.is_signed:
                    raise self.fail(f"{where}.checksum: signal {sig.name} must be unsigned")
                data_id = cs.get("data_id")
                if kind == "crc8_j1850":
                    if sig.length != 8:
                        raise self.fail(f"{where}.checksum: crc8_j1850 needs an 8-bit signal, {sig.name} is {sig.length}")
                    if data_id is None and self.db.dbc is not None:
                        attribute = msg.dbc.attributes.get("E2EDataID") if msg.dbc else None
                        data_id = attribute.value if attribute is not None else None
                    if not isinstance(data_id, int) or isinstance(data_id, bool) or not 0 <= data_id <= 0xFFFF:
                        raise self.fail(f"{where}.checksum: crc8_j1850 needs data_id (0..65535), in the file or the "
                                        f"DBC attribute E2EDataID")
                    checksum = ChecksumSpec(kind, sig.name, data_id, width=8)
                elif kind in ("sum", "xor"):
                    if data_id is not None:
                        raise self.fail(f"{where}.checksum: data_id is only for crc8_j1850")
                    checksum = ChecksumSpec(kind, sig.name, width=sig.length)
                elif ":" in kind:
                    checksum = ChecksumSpec("user", sig.name, data_id, self._user_function(where, kind),
                                            kind, width=sig.length)
                else:
                    raise self.fail(f"{where}.checksum.kind {kind!r} is unknown ({', '.join(CHECKSUM_KINDS)} or "
                                    f"module:function)")
        cycle_s = msg.cycle_time / 1000.0 if msg.cycle_time else None
        in_sample = name in trigger or direction == "output"
        rate_hz = 1.0 / period_s if in_sample else (1.0 / cycle_s if cycle_s else 1.0 / period_s)
        if in_sample and cycle_s is not None and abs(cycle_s - period_s) > 1e-9:
            self.warnings.append(f"message {name}: GenMsgCycleTime {cycle_s * 1e3:g} ms, but it goes once per "
                                 f"sample at the {period_s * 1e3:g} ms period")
        timeout_s = self._number(table, "timeout_s", where)
        if timeout_s is not None and timeout_s <= 0:
            raise self.fail(f"{where}.timeout_s must be > 0")
        if direction == "input" and timeout_s is None:
            cycle = period_s if in_sample else cycle_s
            if cycle is None:
                raise self.fail(f"message {name} has no GenMsgCycleTime in {self.dbc_name} and no {where}.timeout_s: "
                                f"its receive timeout is unknown")
            timeout_s = timeout_cycles * cycle
        return MessageMap(name, msg.frame_id, bool(msg.is_extended_frame), msg.length, direction, counter, checksum,
                          cycle_s, timeout_s, rate_hz, tuple(sorted(signals)))

    def _own_signal(self, where: str, msg, table: dict, used: set[str]):
        name = table.get("signal")
        if not isinstance(name, str):
            raise self.fail(f"{where}.signal is missing")
        try:
            sig = msg.get_signal_by_name(name)
        except KeyError:
            raise self.fail(f"{where}: signal {name!r} is not in message {msg.name} of {self.dbc_name}") from None
        if name in used:
            raise self.fail(f"{where}: signal {name} is already mapped")
        used.add(name)
        self.used[msg.name].add(name)
        return sig

    def _user_function(self, where: str, spec: str):
        module_name, _, func_name = spec.partition(":")
        try:
            module = importlib.import_module(module_name)
        except Exception as exc:
            raise self.fail(f"{where}.checksum: cannot import {module_name!r}: {exc}") from None
        func = getattr(module, func_name, None)
        if not callable(func):
            raise self.fail(f"{where}.checksum: {module_name} has no function {func_name!r}")
        return func

    # what the resolution costs ------------------------------------------------------
    def _resolution(self, inputs: dict[str, SignalMap], outputs: dict[str, SignalMap], period_s: float) -> None:
        from ..scenarios import RAMP_RATE_M_PER_S, STEP_AMPLITUDE_M

        p = self.params
        cyl, val, fr = p.cylinder, p.valve, p.friction
        q = inputs["position"].lsb_si
        reference_q = p.controller.velocity_reference_quantum_m
        ramp = RAMP_RATE_M_PER_S
        self.predictions["position_step_m"] = q
        if q > reference_q:
            self.predictions.update({
                "hunting_m": q,
                "ramp_quantisation_error_max_m": q / 2, "ramp_quantisation_error_rms_m": q / math.sqrt(12.0),
                "ramp_s_per_step": q / ramp,
            })
            text = (f"position step {_length(q)}: expect hunting of about {_length(q)}")
            if q > ramp * period_s:
                text += (f"; it cannot carry the {ramp * 1e3:g} mm/s ramp, which crosses one step every "
                         f"{q / ramp:.3g} s ({q / ramp / period_s:.0f} samples): expect a ramp tracking error of about "
                         f"+-{_length(q / 2)} (RMS {_length(q / math.sqrt(12.0))}) from the quantisation alone")
            if q > 0.02 * STEP_AMPLITUDE_M / 2:
                text += f"; the 2 % band of the {STEP_AMPLITUDE_M * 1e3:g} mm step is only {0.02 * STEP_AMPLITUDE_M / q:.3g} steps wide"
            self.warnings.append(text)
        area = cyl.area_cap_m2
        for name in ("p1", "p2", "ps"):
            lsb = inputs[name].lsb_si
            force = lsb * area
            if force > 0.01 * fr.coulomb_n:
                self.predictions[f"{name}_force_uncertainty_n"] = force
                self.warnings.append(f"{name} step {lsb / 1e5:g} bar: the hydraulic force is known to about "
                                     f"+-{force / 2:.3g} N ({100 * force / 2 / fr.coulomb_n:.2g} % of the "
                                     f"{fr.coulomb_n:g} N Coulomb friction)")
        u_lsb = outputs["valve_command"].lsb_si
        p1_rest, _ = cyl.rest_pressures_pa()
        gain = val.orifice_coefficient(cyl) * math.sqrt(max(cyl.supply_pressure_pa - p1_rest, 0.0)) / area
        u_ramp = ramp / gain if gain > 0 else math.inf
        self.predictions["valve_step_v"] = u_lsb
        self.predictions["valve_step_speed_m_per_s"] = u_lsb * gain
        if u_lsb > u_ramp:
            self.warnings.append(
                f"valve command step {u_lsb:.3g} V moves the free piston about {u_lsb * gain * 1e3:.3g} mm/s, "
                f"{u_lsb / u_ramp:.3g} times the {ramp * 1e3:g} mm/s ramp (which needs {u_ramp:.2g} V): slow "
                f"motion is made by toggling between codes")


def _length(m: float) -> str:
    if m >= 1e-3:
        return f"{m * 1e3:.3g} mm"
    if m >= 1e-6:
        return f"{m * 1e6:.3g} um"
    return f"{m * 1e9:.3g} nm"
