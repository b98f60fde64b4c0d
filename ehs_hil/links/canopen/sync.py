"""SYNC with the CiA 301 counter, and pairing of one SYNC's TPDOs into a sample. Pure.

CiA 301: with a synchronous counter overflow value (0x1019) of 2..240 the SYNC carries one
byte, the counter, 1 after boot-up or a restart of the producer, +1 per SYNC, back to 1
after the overflow value; 0 means SYNC without data (DLC 0). 1 is reserved.
"""
from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["SyncCounter", "SyncSample", "SamplePairer"]


class SyncCounter:
    def __init__(self, overflow: int) -> None:
        if overflow == 1 or not 0 <= overflow <= 240:
            raise ValueError("sync counter overflow must be 0 or 2..240 (CiA 301)")
        self.overflow = overflow
        self.reset()

    def reset(self) -> None:
        self._next = 1

    def next_data(self) -> bytes:
        """The data of the next SYNC frame."""
        if not self.overflow:
            return b""
        value = self._next
        self._next = 1 if value >= self.overflow else value + 1
        return bytes((value,))

    @staticmethod
    def follows(previous: int, current: int, overflow: int) -> bool:
        """True when `current` is the counter after `previous`."""
        return current == (1 if previous >= overflow else previous + 1)


@dataclass
class SyncSample:
    """The TPDOs that answered one SYNC."""

    sync_index: int  # SYNCs sent since start (not wrapped)
    counter: int | None
    sync_time_s: float
    frames: dict[int, bytes] = field(default_factory=dict)
    arrival_s: dict[int, float] = field(default_factory=dict)


class SamplePairer:
    """Collects the TPDOs (by COB-ID) that follow each SYNC into one sample.

    `on_sync(counter, t)` opens sample n (the previous one, complete or not, is closed:
    `incomplete` counts those with a TPDO missing); `on_frame(cob_id, data, t)` files a
    TPDO under the open sample (a second copy of one COB-ID before the next SYNC counts as
    `duplicates` and is dropped); a sample is returned once every expected COB-ID is in.
    """

    def __init__(self, expected_cob_ids) -> None:
        self.expected = frozenset(expected_cob_ids)
        if not self.expected:
            raise ValueError("no TPDOs to pair")
        self._open: SyncSample | None = None
        self._done = True
        self.sync_index = -1
        self.incomplete = 0
        self.duplicates = 0
        self.orphans = 0

    def on_sync(self, counter: int | None, t_s: float) -> None:
        if self._open is not None and not self._done:
            self.incomplete += 1
        self.sync_index += 1
        self._open = SyncSample(self.sync_index, counter, t_s)
        self._done = False

    def on_frame(self, cob_id: int, data: bytes, t_s: float) -> SyncSample | None:
        if cob_id not in self.expected:
            return None
        s = self._open
        if s is None or self._done and cob_id in s.frames:
            self.orphans += 1
            return None
        if cob_id in s.frames:
            self.duplicates += 1
            return None
        s.frames[cob_id] = bytes(data)
        s.arrival_s[cob_id] = t_s
        if len(s.frames) == len(self.expected):
            self._done = True
            return s
        return None

    @property
    def waiting_for(self) -> frozenset[int]:
        if self._open is None:
            return self.expected
        return self.expected - self._open.frames.keys()
