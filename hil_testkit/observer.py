"""A third node on the bus, for tests, the fault table and bench tools (not shipped)."""

from __future__ import annotations

import time

from ehs_hil.protocol import Codec
from ehs_hil.transport import open_bus


class BusObserver:
    """A third node on the bus: decodes (CRC and layout only, no E2E state) what drive and
    controller send, with arrival times. For tests, the fault table and bench tools."""

    def __init__(self, codec=None, **bus_kwargs) -> None:
        self.codec = codec or Codec()
        self.bus = open_bus(**bus_kwargs)
        self.frames: list[tuple[float, str, object]] = []

    def poll(self, duration_s: float, until=None) -> None:
        """Collect frames for `duration_s` (monotonic clock), or until `until(name, record)`."""
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            msg = self.bus.recv(0.005)
            if msg is None:
                continue
            d = self.codec.decode(msg.arbitration_id, msg.data)
            if d.record is not None:
                self.frames.append((time.monotonic(), d.name, d.record))
                if until is not None and until(d.name, d.record):
                    return

    def of(self, name: str):
        """(time, record) of every frame of message `name` seen so far."""
        return [(t, r) for t, n, r in self.frames if n == name]

    def close(self) -> None:
        self.bus.shutdown()
