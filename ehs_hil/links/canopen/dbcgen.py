"""A DBC for a CANopen axis, generated from its PDO mapping with cantools. Pure.

    text = axis_dbc(axis, scales)          # scales: what the master read at startup
    Path("axis.dbc").write_text(text)      # `cantools decode axis.dbc < candump.log` reads the log

Messages: SYNC (0x80, the counter byte), the valve's RPDO (control word, setpoint in % of
spool), every TPDO of one SYNC (status word and spool actual, position in metres from the
measuring step, pressures in Pa from unit and decimals), EMCY (0x80 + node) and the
heartbeats (0x700 + node) of every device and the master. Cycle times (GenMsgCycleTime)
are the SYNC period.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import BaseConversion

from .axis import UNITS, AxisConfig, Pdo

__all__ = ["Scales", "default_scales", "axis_database", "axis_dbc"]


@dataclass(frozen=True)
class Scales:
    position_m_per_count: float
    pressure_pa_per_count: dict[str, float] = field(default_factory=dict)  # by channel name
    setpoint_pct_per_count: float = 100.0 / 16384


def default_scales(axis: AxisConfig) -> Scales:
    """The scales the axis file's virtual devices use (a master reads them from the devices)."""
    pressure = {p.name: UNITS[p.unit][1] * 10.0 ** -p.decimals for p in axis.pressures}
    return Scales(axis.encoder.step_nm * 1e-9, pressure, 100.0 / axis.valve.setpoint_full_scale)


def _signal(name: str, start: int, bits: int, signed: bool, scale: float = 1.0, unit: str | None = None,
            is_float: bool = False) -> Signal:
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    return Signal(name=name, start=start, length=bits, byte_order="little_endian", is_signed=signed,
                  conversion=BaseConversion.factory(scale=scale, offset=0, is_float=is_float),
                  minimum=None if is_float else lo * scale, maximum=None if is_float else hi * scale, unit=unit)


def _pdo_message(pdo: Pdo, axis: AxisConfig, scales: Scales) -> Message:
    by_ref = {p.value: p for p in axis.pressures if p.node_id == pdo.node_id}
    signals, start = [], 0
    for e in pdo.entries:
        signed = e.dtype.startswith("INT")
        if e.name == "Position":
            s = _signal("Position", start, e.bits, True, scales.position_m_per_count, "m")
        elif e.name == "SpoolSetpoint":
            s = _signal("SpoolSetpoint", start, e.bits, True, scales.setpoint_pct_per_count, "%")
        elif e.name == "SpoolActual":
            full = 16384 if e.bits == 16 else axis.valve.setpoint_full_scale
            s = _signal("SpoolActual", start, e.bits, True, 100.0 / full, "%")
        elif e.name.startswith("Pressure_"):
            ch = by_ref[e.ref]
            s = _signal(f"P_{ch.name}", start, e.bits, e.dtype != "REAL32" and signed,
                        scales.pressure_pa_per_count.get(ch.name, 1.0) if e.dtype != "REAL32" else UNITS[ch.unit][1],
                        "Pa", is_float=e.dtype == "REAL32")
        else:
            s = _signal(e.name, start, e.bits, signed)
        signals.append(s)
        start += e.bits
    return Message(frame_id=pdo.cob_id, name=pdo.name, length=pdo.length, signals=signals,
                   senders=["Master" if pdo.kind == "RPDO" else f"Node{pdo.node_id}"],
                   cycle_time=round(axis.sync_period_s * 1e3) or 1)


def axis_database(axis: AxisConfig, scales: Scales | None = None) -> Database:
    scales = scales or default_scales(axis)
    period_ms = round(axis.sync_period_s * 1e3) or 1
    messages = [Message(frame_id=0x80, name="SYNC", length=1 if axis.sync_counter_overflow else 0,
                        signals=[_signal("SyncCounter", 0, 8, False)] if axis.sync_counter_overflow else [],
                        senders=["Master"], cycle_time=period_ms)]
    messages += [_pdo_message(p, axis, scales) for p in axis.pdos()]
    for node in axis.node_ids:
        messages.append(Message(frame_id=0x80 + node, name=f"EMCY_node{node}", length=8, signals=[
            _signal("ErrorCode", 0, 16, False), _signal("ErrorRegister", 16, 8, False),
            _signal("ManufacturerError", 24, 40, False)], senders=[f"Node{node}"]))
    for node in (*axis.node_ids, axis.master_node_id):
        messages.append(Message(frame_id=0x700 + node, name=f"Heartbeat_node{node}", length=1,
                                signals=[_signal("NmtState", 0, 7, False)],
                                senders=["Master" if node == axis.master_node_id else f"Node{node}"],
                                cycle_time=axis.heartbeat_ms or None))
    return Database(messages=messages)


def axis_dbc(axis: AxisConfig, scales: Scales | None = None) -> str:
    return axis_database(axis, scales).as_dbc_string()


def main(argv: list[str] | None = None) -> int:
    """`python3 -m ehs_hil.links.canopen.dbcgen [--axis FILE] -o axis.dbc`: the DBC of an
    axis (with the scales its axis file gives the virtual devices)."""
    import argparse
    import sys
    from pathlib import Path

    from .axis import AxisError, load_axis

    ap = argparse.ArgumentParser(prog="python3 -m ehs_hil.links.canopen.dbcgen", description=main.__doc__.split("\n")[0])
    ap.add_argument("--axis", help="axis file (default: the shipped one)")
    ap.add_argument("-o", "--out", required=True, help="DBC file to write")
    args = ap.parse_args(argv)
    try:
        axis = load_axis(args.axis)
    except AxisError as exc:
        print(f"dbcgen: {exc}", file=sys.stderr)
        return 2
    Path(args.out).write_text(axis_dbc(axis))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
