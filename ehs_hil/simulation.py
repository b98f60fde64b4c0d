"""In-process closed loop: the one composition module where controller and plant meet.

The loop is read (sample the sensors), update (controller), write (hold the command over
one period in the plant), as a drive would do it. The CAN target runs the same plant object
and the CAN controller the same controller object; only the transport differs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .controller import Measurement, make_controller
from .metrics import scenario_metrics
from .params import SystemParams
from .scenarios import Scenario

DEFAULT_PERIOD_S = 1e-3  # 1 kHz: a rate a CAN loop can keep (docs/controller.md)

# Columns of a recorded trajectory (docs/metrics.md).
TRACE_FIELDS = (
    "time_s",
    "setpoint_m",
    "reference_m",
    "position_m",
    "measured_position_m",
    "velocity_m_per_s",
    "velocity_estimate_m_per_s",
    "command_v",
    "p1_pa",
    "p2_pa",
    "hydraulic_force_n",
    "friction_force_n",
    "friction_estimate_n",
    "z_m",
    "z0_hat_m",
    "z1_hat_m",
    "sigma0_hat",
    "sigma1_hat",
    "beta_hat",
)


@dataclass
class SimulationResult:
    scenario: Scenario
    controller: str
    period_s: float
    trace: dict[str, np.ndarray]
    metrics: dict = field(default_factory=dict)


def simulate(
    scenario: Scenario,
    controller: str = "compensated",
    params: SystemParams | None = None,
    plant_params: SystemParams | None = None,
    period_s: float = DEFAULT_PERIOD_S,
    internal_dt_s: float | None = None,
    command_delay_s: float = 0.0,
    progress=None,
) -> SimulationResult:
    """Run one scenario in process. `plant_params` (default: `params`) lets the plant differ
    from the controller's model, for robustness tests. `command_delay_s` (< period) holds
    the previous command that long into each period, as the transport latency of a real-time
    CAN loop does (the drive applies a command when it arrives). `progress(samples_done)`,
    if given, is called every 256 samples and at the end (e.g. an ehs_hil.progress.Progress).
    """
    if not 0.0 <= command_delay_s < period_s:
        raise ValueError(f"command_delay_s must be in [0, period_s), got {command_delay_s!r}")
    # Local import keeps the dependency direction: ehs_hil's core never imports sim_target;
    # only this composition module does.
    from sim_target.plant import DEFAULT_INTERNAL_DT_S, CylinderPlant

    params = params or SystemParams()
    plant = CylinderPlant(plant_params or params, internal_dt_s=internal_dt_s or DEFAULT_INTERNAL_DT_S)
    ctl = make_controller(controller, params, period_s)
    n = int(round(scenario.duration_s / period_s)) + 1
    cols = {name: np.empty(n) for name in TRACE_FIELDS}
    start = plant.state.position_m
    ctl.reset(plant.sample().position_m)
    previous_command = 0.0
    for k in range(n):
        if progress is not None and not k & 255:
            progress(k)
        t = k * period_s
        s = plant.sample()
        r = start + scenario.setpoint(t)
        out = ctl.update(Measurement(s.position_m, s.p1_pa, s.p2_pa, s.ps_pa), r)
        st = plant.state
        row = (
            t,
            r,
            out.reference_m,
            st.position_m,
            s.position_m,
            st.velocity_m_per_s,
            out.velocity_estimate_m_per_s,
            out.command_v,
            st.p1_pa,
            st.p2_pa,
            plant.hydraulic_force_n(),
            plant.friction_force_n(),
            out.friction_estimate_n,
            st.z_m,
            out.z0_hat_m,
            out.z1_hat_m,
            out.sigma0_hat,
            out.sigma1_hat,
            out.beta_hat,
        )
        for name, value in zip(TRACE_FIELDS, row):
            cols[name][k] = value
        if command_delay_s > 0.0:
            plant.step(previous_command, command_delay_s)
            plant.step(out.command_v, period_s - command_delay_s)
        else:
            plant.step(out.command_v, period_s)
        previous_command = out.command_v
    if progress is not None:
        progress(n)
    metrics = scenario_metrics(scenario, cols["time_s"], cols["position_m"] - start, cols["setpoint_m"] - start, cols["command_v"])
    return SimulationResult(scenario, controller, period_s, cols, metrics)
