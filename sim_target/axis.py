"""The protocol-free half of a virtual drive: the plant on the drive's period.

    axis = VirtualAxis(params, params.loop.period_s)
    axis.integrate_to(offset_s, valve_v)   # real time: a command arrives `offset_s` into the period
    axis.finish_period(valve_v)            # the rest of the period; cycle += 1; a new sample
    axis.sample                            # sensors at the last sample instant (PlantSample)
    axis.reset()                           # a fresh plant (a new session)

Every virtual device set behind a drive link (our DBC's `DriveNode`, the CiA 408 / 406 /
404 devices of a CANopen link, a mapped user DBC) steps the same plant this way, so the
physics and the zero-order hold exist once. A plant that turns NaN/inf stops: `diverged`
says why, `on_diverged(text)` is called once (the device faults itself), no sample is taken
after it.
"""

from __future__ import annotations

import logging
from typing import Callable

from ehs_hil.physics.params import SystemParams

from ehs_hil.physics.plant import DEFAULT_INTERNAL_DT_S, CylinderPlant, PlantDiverged

__all__ = ["VirtualAxis"]

log = logging.getLogger(__name__)


class VirtualAxis:
    def __init__(self, params: SystemParams, period_s: float, internal_dt_s: float | None = None,
                 on_diverged: Callable[[str], None] | None = None) -> None:
        self.params = params
        self.period_s = float(period_s)
        self.internal_dt_s = internal_dt_s or DEFAULT_INTERNAL_DT_S
        self.on_diverged = on_diverged
        self.plant = CylinderPlant(params, self.internal_dt_s)
        self.diverged: str | None = None
        self.cycle = 0  # plant periods so far
        self.integrated_s = 0.0  # plant time integrated into the current period
        self.sample = self.plant.sample()

    def reset(self) -> None:
        """A fresh plant in its initial state, cycle 0."""
        self.plant = CylinderPlant(self.params, self.internal_dt_s)
        self.diverged = None
        self.cycle = 0
        self.integrated_s = 0.0
        self.sample = self.plant.sample()

    def step(self, valve_v: float, dt: float) -> None:
        """Advance the plant by `dt` with `valve_v` held (nothing once diverged)."""
        if self.diverged is not None:
            return
        try:
            self.plant.step(valve_v, dt)
        except PlantDiverged as exc:
            self.diverged = str(exc)
            if self.on_diverged is not None:
                self.on_diverged(self.diverged)

    def integrate_to(self, offset_s: float, valve_v: float) -> None:
        """Real time: advance to `offset_s` into the current period (clamped to it) with the
        setpoint held so far, so that what arrives now acts from now on."""
        target = min(max(offset_s, 0.0), self.period_s)
        dt = target - self.integrated_s
        if dt > 0.0:
            self.step(valve_v, dt)
            self.integrated_s = target

    def finish_period(self, valve_v: float) -> bool:
        """The rest of the period with `valve_v`; cycle += 1; a new sample unless the plant
        diverged (returns whether a sample was taken)."""
        rest = self.period_s - self.integrated_s
        if rest > 0.0:
            self.step(valve_v, rest)
        self.integrated_s = 0.0
        self.cycle += 1
        if self.diverged is not None:
            return False
        self.sample = self.plant.sample()
        return True
