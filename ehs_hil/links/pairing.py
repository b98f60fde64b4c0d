"""The sample pairing of link `ehs` (docs/protocol.md): one rule, used by the link and
by the log trace (`ehs_hil.logs.trace.trace_from_log`).

A sample is an accepted PositionFeedback completed by the next accepted
PressureFeedback. A PositionFeedback that follows another one without a PressureFeedback
between them replaces it (the first is unpaired); a PressureFeedback with no
PositionFeedback before it, or after a rejected one, is unpaired; a rejected
PressureFeedback drops the waiting PositionFeedback (the sample is not received).

A paired sample is new when its SampleIndex advanced (modulo the wire's 16 bits) by 1
to half the modulo; a repeated or older index is stale (the drive's re-send, or a frame
from the past); an advance by d > 1 means d - 1 samples were lost (`index_advance`).

Pure: no I/O, no clock. The items paired are the caller's (decoded records for the
link, row numbers of decoded log columns for the trace); out comes a `PairedSample`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

from ..protocol.messages import SAMPLE_INDEX_MODULO

__all__ = ["PairedSample", "SamplePairer", "index_advance"]

P = TypeVar("P")
Q = TypeVar("Q")


@dataclass(slots=True)  # not frozen: a frozen init costs ~0.4 us per sample on the hot path
class PairedSample(Generic[P, Q]):
    """A PositionFeedback item completed by a PressureFeedback item, with their arrivals."""

    position: P
    pressure: Q
    position_arrival_s: float
    pressure_arrival_s: float


def index_advance(last_index: int | None, index: int, modulo: int = SAMPLE_INDEX_MODULO) -> int | None:
    """How far `index` advanced past `last_index` (1 = the next sample), or None when it
    is stale (a repeat or older: 0 or more than half the modulo back). The first index
    (`last_index` None) advances by 1."""
    if last_index is None:
        return 1
    delta = (index - last_index) % modulo
    if delta == 0 or delta > modulo // 2:
        return None
    return delta


class SamplePairer(Generic[P, Q]):
    """Pairs PositionFeedback + PressureFeedback items into samples (module docstring).

    `position(item, t)`, `pressure(item, t) -> PairedSample | None`, `pressure_rejected()`
    feed it frame by frame; `advance(index, count_lost)` applies the new-index rule to a
    paired sample (for a consumer that keeps the sequence itself, as the trace does);
    `reset()` forgets the waiting item and the last index (a new session).
    Counters: `unpaired_frames`, `stale_samples`, `lost_samples`.
    """

    __slots__ = ("modulo", "unpaired_frames", "stale_samples", "lost_samples", "last_index", "_pending",
                 "_pending_s")

    def __init__(self, modulo: int = SAMPLE_INDEX_MODULO) -> None:
        self.modulo = int(modulo)
        self.unpaired_frames = 0
        self.stale_samples = 0
        self.lost_samples = 0
        self.last_index: int | None = None
        self._pending: P | None = None
        self._pending_s = 0.0

    @property
    def waiting(self) -> bool:
        """A PositionFeedback waits for its PressureFeedback."""
        return self._pending is not None

    def position(self, item: P, arrival_s: float = 0.0) -> None:
        """An accepted PositionFeedback: it waits for the next PressureFeedback."""
        if self._pending is not None:
            self.unpaired_frames += 1
        self._pending = item
        self._pending_s = arrival_s

    def pressure(self, item: Q, arrival_s: float = 0.0) -> PairedSample[P, Q] | None:
        """An accepted PressureFeedback: the sample it completes, or None (unpaired)."""
        pending, self._pending = self._pending, None
        if pending is None:
            self.unpaired_frames += 1
            return None
        return PairedSample(pending, item, self._pending_s, arrival_s)

    def pressure_rejected(self) -> None:
        """A PressureFeedback failed its checks: the waiting sample is not received."""
        self._pending = None

    def advance(self, index: int, count_lost: bool = True) -> int | None:
        """The new-index rule on a paired sample's SampleIndex: None (stale, counted) or
        how far it advanced (then it is the last index; d - 1 lost, counted when
        `count_lost`)."""
        delta = index_advance(self.last_index, index, self.modulo)
        if delta is None:
            self.stale_samples += 1
            return None
        if count_lost and delta > 1:
            self.lost_samples += delta - 1
        self.last_index = index
        return delta

    def reset(self) -> None:
        """A new session: the waiting item and the last index are forgotten (counters kept)."""
        self._pending = None
        self.last_index = None
