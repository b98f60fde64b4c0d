"""In-process identification run: the sequencer against a plant object, read-update-write
once per period as `ehs_hil.simulation.simulate` does (a lock-step-equivalent loop without
the bus; tools/identify_table.py uses it for speed). Composition module: the only place
of ehs_hil.identify that imports sim_target.
"""

from __future__ import annotations

from ..control.controller import Measurement
from ..physics.params import SystemParams
from .plan import Plan
from .sequencer import ExperimentSequencer, Recording

# What the wire carries (docs/protocol.md): the in-process loop rounds to it too, so it
# sees what the bus would show.
WIRE_POSITION_M = 1e-9
WIRE_PRESSURE_PA = 125.0
WIRE_SUPPLY_PA = 500.0


def _q(value: float, quantum: float) -> float:
    return round(value / quantum) * quantum


def run_in_process(plant_params: SystemParams, start_params: SystemParams, plan: Plan,
                   on_experiment=None, plant=None) -> Recording:
    """Play `plan` on a plant built from `plant_params` (or the given plant object); the
    sequencer only knows `start_params`. Stops at an abort (the valve then stays at null)."""
    if plant is None:
        from ehs_hil.physics.plant import CylinderPlant

        plant = CylinderPlant(plant_params)
    seq = ExperimentSequencer(start_params, plan, on_experiment=on_experiment)
    period = plan.period_s
    first = True
    for _ in range(seq.n_samples):
        s = plant.sample()
        m = Measurement(_q(s.position_m, WIRE_POSITION_M), _q(s.p1_pa, WIRE_PRESSURE_PA),
                        _q(s.p2_pa, WIRE_PRESSURE_PA), _q(s.ps_pa, WIRE_SUPPLY_PA))
        if first:
            seq.reset(m.position_m)
            first = False
        out = seq.update(m, m.position_m)
        if seq.abort_reason is not None:
            break
        plant.step(out.command_v, period)
    return seq.recording()
