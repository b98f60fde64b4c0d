"""A pure SDO client (CiA 301 expedited transfers): frames out, frames in, no I/O.

The link's startup is a list of `SdoStep`s run one at a time; the canopen library's own
SDO client needs a live network and threads, which the seam's pure links do not have.
Every object ehs-hil reads or writes is 1..4 bytes, so expedited transfers suffice; a
device that answers an upload segmented, or aborts, fails the step with the abort code's
meaning (`canopen.sdo.exceptions.SdoAbortedError` supplies the texts).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Callable

__all__ = ["SdoStep", "SdoClient", "SdoFailure", "upload_request", "download_request"]


@dataclass(frozen=True)
class SdoStep:
    node_id: int
    index: int
    subindex: int
    write: bytes | None = None  # None: upload (read)
    check: Callable[[bytes], str | None] | None = None  # -> error text, or None when fine
    why: str = ""

    def describe(self) -> str:
        what = f"download 0x{self.index:04X}:{self.subindex:02X}={self.write.hex()}" if self.write is not None \
            else f"upload 0x{self.index:04X}:{self.subindex:02X}"
        return f"node {self.node_id}: {what}" + (f" ({self.why})" if self.why else "")


@dataclass(frozen=True)
class SdoFailure:
    step: SdoStep
    text: str
    timeout: bool = False


def upload_request(index: int, subindex: int) -> bytes:
    return struct.pack("<BHB4x", 0x40, index, subindex)


def download_request(index: int, subindex: int, data: bytes) -> bytes:
    n = len(data)
    if not 1 <= n <= 4:
        raise ValueError("expedited download holds 1..4 bytes")
    return struct.pack("<BHB", 0x23 | ((4 - n) << 2), index, subindex) + data + bytes(4 - n)


class SdoClient:
    """Runs steps in order. `start(now)` / `on_frame` / `on_tick` return request frames; a
    step's answer goes to `results[(node, index, sub)]` (raw bytes); the first failure
    stops the run (`failure`)."""

    def __init__(self, steps: list[SdoStep], timeout_s: float) -> None:
        self.steps = list(steps)
        self.timeout_s = timeout_s
        self.position = 0
        self.results: dict[tuple[int, int, int], bytes] = {}
        self.failure: SdoFailure | None = None
        self._sent_s: float | None = None

    @property
    def done(self) -> bool:
        return self.failure is None and self.position >= len(self.steps)

    @property
    def current(self) -> SdoStep | None:
        return self.steps[self.position] if self.position < len(self.steps) and self.failure is None else None

    def _request(self, now_s: float) -> list[tuple[int, bytes]]:
        step = self.current
        if step is None:
            return []
        self._sent_s = now_s
        data = upload_request(step.index, step.subindex) if step.write is None else \
            download_request(step.index, step.subindex, step.write)
        return [(0x600 + step.node_id, data)]

    def start(self, now_s: float) -> list[tuple[int, bytes]]:
        return self._request(now_s)

    def on_tick(self, now_s: float) -> list[tuple[int, bytes]]:
        step = self.current
        if step is not None and self._sent_s is not None and now_s - self._sent_s > self.timeout_s:
            self.failure = SdoFailure(step, f"{step.describe()}: no SDO answer within {self.timeout_s:g} s "
                                            f"(wrong node ID, or the device is not on the bus)", timeout=True)
        return []

    def on_frame(self, arbitration_id: int, data: bytes, now_s: float) -> list[tuple[int, bytes]]:
        step = self.current
        if step is None or arbitration_id != 0x580 + step.node_id or len(data) < 8:
            return []
        cmd, index, sub = struct.unpack_from("<BHB", data)
        if (index, sub) != (step.index, step.subindex):
            return []  # an answer to something else (another master?): not ours
        if cmd == 0x80:
            from canopen.sdo.exceptions import SdoAbortedError  # the abort codes' texts

            code = struct.unpack_from("<I", data, 4)[0]
            self.failure = SdoFailure(step, f"{step.describe()}: aborted: {SdoAbortedError(code)}")
            return []
        if step.write is not None:
            if cmd != 0x60:
                self.failure = SdoFailure(step, f"{step.describe()}: unexpected answer 0x{cmd:02X}")
                return []
            value = step.write
        else:
            if cmd & 0xE0 != 0x40 or not cmd & 0x02:
                self.failure = SdoFailure(step, f"{step.describe()}: answered with a segmented transfer "
                                                f"(ehs-hil reads objects of at most 4 bytes)")
                return []
            n = 4 - ((cmd >> 2) & 3) if cmd & 0x01 else 4
            value = bytes(data[4:4 + n])
        if step.check is not None:
            problem = step.check(value)
            if problem:
                self.failure = SdoFailure(step, f"{step.describe()}: {problem}")
                return []
        self.results[step.node_id, step.index, step.subindex] = value
        self.position += 1
        return self._request(now_s)
