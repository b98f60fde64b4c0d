"""CAN frame length and bus load arithmetic (classic CAN, worst-case bit stuffing).

One implementation, used by `tools/bus_load.py` (the protocol's DBC) and by the DBC
mapping link's load-time check (a user's DBC at the chosen control period):

    standard ID:  47 + 8n + floor((34 + 8n - 1) / 4)  bits   (n = 8: 135)
    extended ID:  67 + 8n + floor((54 + 8n - 1) / 4)  bits   (n = 8: 160)

including the 3-bit intermission. Pure: no I/O.
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = ["frame_bits", "load_pct"]


def frame_bits(dlc: int, extended: bool = False, stuffing: bool = True) -> int:
    """Bits one classic CAN data frame of `dlc` bytes takes on the bus, worst case."""
    # fixed bits: SOF..CRC are stuffable (34 / 54 + 8n); CRC delimiter, ACK, EOF and
    # intermission (13 bits) are not
    stuffable = (54 if extended else 34) + 8 * dlc
    stuff = (stuffable - 1) // 4 if stuffing else 0
    return stuffable + 13 + stuff


def load_pct(frames: Iterable[tuple[int, bool, float]], bitrate_bps: float) -> float:
    """Worst-case bus load in percent of (dlc, extended, frames per second) streams."""
    bits_per_s = sum(frame_bits(dlc, extended) * rate for dlc, extended, rate in frames)
    return 100.0 * bits_per_s / float(bitrate_bps)
