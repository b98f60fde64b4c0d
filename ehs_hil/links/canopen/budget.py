"""Bus budget of a CANopen axis, pure: PDOs fit 8 bytes, cyclic load at the SYNC period.

Frame length with worst-case bit stuffing, classic CAN, standard ID (as tools/bus_load.py,
whose `frame_bits` this equals; tests/test_canopen_core.py checks it):

    bits(n) = 47 + 8n + floor((34 + 8n - 1) / 4)     (3-bit intermission included)

Per SYNC period: the SYNC (DLC 1 with the counter byte, 0 without), the valve's RPDO and
every TPDO of the axis. EMCY, heartbeats and SDO are event or slow traffic and listed
apart (heartbeats: one frame per device and the master per heartbeat period).
"""
from __future__ import annotations

from dataclasses import dataclass

from .axis import AxisConfig, AxisError, Pdo

__all__ = ["frame_bits", "BudgetRow", "Budget", "bus_budget", "check_budget", "BudgetError"]


class BudgetError(AxisError):
    """The axis does not fit the bus: a PDO over 8 bytes or a load over the limit."""


def frame_bits(dlc: int, extended: bool = False, stuffing: bool = True) -> int:
    stuffable = (54 if extended else 34) + 8 * dlc
    return stuffable + 13 + ((stuffable - 1) // 4 if stuffing else 0)


@dataclass(frozen=True)
class BudgetRow:
    name: str
    cob_id: int
    dlc: int
    bits: int
    frames_per_s: float
    load_pct: float


@dataclass(frozen=True)
class Budget:
    rows: tuple[BudgetRow, ...]
    cyclic_load_pct: float
    heartbeat_load_pct: float
    limit_pct: float

    @property
    def within_limit(self) -> bool:
        return self.cyclic_load_pct + self.heartbeat_load_pct <= self.limit_pct

    def as_dict(self) -> dict:
        return {"rows": [r.__dict__ for r in self.rows], "cyclic_load_pct": self.cyclic_load_pct,
                "heartbeat_load_pct": self.heartbeat_load_pct, "limit_pct": self.limit_pct,
                "within_limit": self.within_limit}


def _check_pdo(pdo: Pdo, axis: AxisConfig) -> None:
    if pdo.length > 8:
        raise BudgetError(f"{axis.path}: {pdo.name} (node {pdo.node_id}) maps {pdo.length} bytes: a PDO holds 8 "
                          f"({', '.join(f'{e.name} {e.dtype}' for e in pdo.entries)})")


def bus_budget(axis: AxisConfig, *, sync_dlc: int | None = None) -> Budget:
    """The load of one SYNC period's frames (and of the heartbeats) at the axis's bitrate."""
    rate = 1.0 / axis.sync_period_s
    dlc = (1 if axis.sync_counter_overflow else 0) if sync_dlc is None else sync_dlc
    rows = [BudgetRow("SYNC", 0x80, dlc, frame_bits(dlc), rate, 0.0)]
    for pdo in axis.pdos():
        _check_pdo(pdo, axis)
        rows.append(BudgetRow(pdo.name, pdo.cob_id, pdo.length, frame_bits(pdo.length), rate, 0.0))
    bitrate = float(axis.bitrate_bps)
    rows = [BudgetRow(r.name, r.cob_id, r.dlc, r.bits, r.frames_per_s, round(100.0 * r.bits * r.frames_per_s / bitrate, 3))
            for r in rows]
    cyclic = sum(r.bits * r.frames_per_s for r in rows)
    hb = 0.0
    if axis.heartbeat_ms:
        hb = (len(axis.node_ids) + 1) * frame_bits(1) * 1000.0 / axis.heartbeat_ms
    return Budget(tuple(rows), round(100.0 * cyclic / bitrate, 3), round(100.0 * hb / bitrate, 3), axis.max_load_pct)


def check_budget(axis: AxisConfig) -> Budget:
    """The budget, or BudgetError when over the limit and the axis file does not allow it."""
    budget = bus_budget(axis)
    if not budget.within_limit and not axis.allow_over_budget:
        raise BudgetError(
            f"{axis.path}: bus load {budget.cyclic_load_pct + budget.heartbeat_load_pct:.1f} % at SYNC period "
            f"{axis.sync_period_s * 1e3:g} ms and {axis.bitrate_bps / 1e3:g} kbit/s is over the {axis.max_load_pct:g} % "
            f"limit (worst-case bit stuffing); lengthen the SYNC period, merge PDOs, or set bus.allow_over_budget = true")
    return budget
