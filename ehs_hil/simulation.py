"""In-process closed loop: the one composition module where controller and plant meet.

The loop is read (sample the sensors), update (controller), write (hold the command over
one period in the plant), as a drive would do it. The CAN target runs the same plant object
and the CAN controller the same controller object; only the transport differs.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .control.controller import Measurement, make_controller
from .metrics import scenario_metrics
from .physics.params import DEFAULT_PERIOD_S, SystemParams
from .quality import assess
from .scenarios import Scenario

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


class SimulationError(ArithmeticError):
    """The run produced a NaN or infinite value (plant state, controller output): it is
    stopped there, and no metrics are computed from it."""


class SimulationAborted(RuntimeError):
    """The run was stopped because the error passed `abort_error_m` (a runaway): it is
    unstable, and its truncated record gives no metrics."""

    def __init__(self, message: str, t_s: float, error_m: float) -> None:
        super().__init__(message)
        self.t_s, self.error_m = t_s, error_m


@dataclass
class SimulationResult:
    scenario: Scenario
    controller: str
    period_s: float
    trace: dict[str, np.ndarray]
    metrics: dict = field(default_factory=dict)
    quality: dict = field(default_factory=dict)  # ehs_hil.quality.QualityReport.to_dict()


class DelayLine:
    """Commands on their way to the valve: each computed at its sample time t_k is applied
    at t_k + delay + w_k, w_k uniform in [-jitter, +jitter] from a seeded generator, never
    before the previous command's application (order kept) nor before t_k.

    `advance(plant, t0, t1)` steps the plant over [t0, t1] through every application that
    falls in it. With no jitter and a delay d < period this is exactly "hold the previous
    command for d, then the new one", as before.
    """

    __slots__ = ("delay_s", "jitter_s", "_rng", "_queue", "_applied_v", "_last_apply_s")

    def __init__(self, delay_s: float, jitter_s: float = 0.0, seed: int = 0) -> None:
        if not (math.isfinite(delay_s) and delay_s >= 0.0 and math.isfinite(jitter_s) and jitter_s >= 0.0):
            raise ValueError(f"transport delay and jitter must be finite and >= 0, got {delay_s!r}, {jitter_s!r}")
        self.delay_s, self.jitter_s = float(delay_s), float(jitter_s)
        self._rng = random.Random(seed)
        self._queue: deque[tuple[float, float]] = deque()
        self._applied_v = 0.0
        self._last_apply_s = -math.inf

    def send(self, t_s: float, command_v: float) -> None:
        d = self.delay_s
        if self.jitter_s > 0.0:
            d += self._rng.uniform(-self.jitter_s, self.jitter_s)
        at = max(t_s + max(d, 0.0), self._last_apply_s)
        self._last_apply_s = at
        self._queue.append((at, command_v))

    def advance(self, plant, t0_s: float, t1_s: float) -> None:
        q = self._queue
        t = t0_s
        while q and q[0][0] <= t1_s:
            at, u = q.popleft()
            if at > t:
                plant.step(self._applied_v, at - t)
                t = at
            self._applied_v = u
        if t1_s > t:
            plant.step(self._applied_v, t1_s - t)


def simulate(
    scenario: Scenario,
    controller: str = "compensated",
    params: SystemParams | None = None,
    plant_params: SystemParams | None = None,
    period_s: float = DEFAULT_PERIOD_S,
    internal_dt_s: float | None = None,
    command_delay_s: float | None = None,
    delay_jitter_s: float | None = None,
    abort_error_m: float | None = None,
    progress=None,
) -> SimulationResult:
    """Run one scenario in process.

    `params` is the controller's model (its gains, its friction, valve and delay model);
    `plant_params` (default: `params`) is the plant that runs, so the two can differ for
    robustness tests. The transport delay between a sample and the valve applying the
    command computed from it is the plant side's: `command_delay_s` and `delay_jitter_s`,
    by default plant_params.delay (transport_delay_s, jitter_s, jitter_seed). Any delay is
    allowed, also longer than the period (DelayLine).

    A NaN or infinite value in the plant state or the controller's output raises
    SimulationError (never metrics of a broken trace). `abort_error_m`: stop with
    SimulationAborted as soon as |true position - setpoint| exceeds it (sweeps use it to
    cut runaways short: a diverging loop on a stiff seal costs hundreds of sub-steps a period).
    `progress(samples_done)`, if given, is called every 256 samples and at the end (e.g. an
    ehs_hil.progress.Progress).
    """
    # Local import keeps the dependency direction: ehs_hil's core never imports sim_target;
    # only this composition module does.
    from ehs_hil.physics.plant import DEFAULT_INTERNAL_DT_S, CylinderPlant, PlantDiverged

    params = params or SystemParams()
    pp = plant_params or params
    delay = pp.delay
    delay_s = delay.transport_delay_s if command_delay_s is None else float(command_delay_s)
    jitter_s = delay.jitter_s if delay_jitter_s is None else float(delay_jitter_s)
    if not (math.isfinite(delay_s) and delay_s >= 0.0):
        raise ValueError(f"command_delay_s must be >= 0, got {command_delay_s!r}")
    plant = CylinderPlant(pp, internal_dt_s=internal_dt_s or DEFAULT_INTERNAL_DT_S)
    ctl = make_controller(controller, params, period_s)
    line = DelayLine(delay_s, jitter_s, delay.jitter_seed) if (delay_s > 0.0 or jitter_s > 0.0) else None
    n = int(round(scenario.duration_s / period_s)) + 1
    cols = {name: np.empty(n) for name in TRACE_FIELDS}
    col_list = [cols[name] for name in TRACE_FIELDS]
    start = plant.state.position_m
    ctl.reset(plant.sample().position_m)
    isfinite = math.isfinite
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
        if not isfinite(sum(row)):
            bad = [name for name, value in zip(TRACE_FIELDS, row) if not isfinite(value)]
            raise SimulationError(f"{controller} / {scenario.name}: non-finite {', '.join(bad)} at t = {t:.6g} s; run stopped")
        for col, value in zip(col_list, row):
            col[k] = value
        if abort_error_m is not None and abs(st.position_m - r) > abort_error_m:
            raise SimulationAborted(
                f"{controller} / {scenario.name}: |x - r| = {abs(st.position_m - r):.3g} m > {abort_error_m:g} m at t = {t:.6g} s; "
                "run stopped (runaway)", t, abs(st.position_m - r))
        try:
            if line is None:
                plant.step(out.command_v, period_s)
            else:
                line.send(t, out.command_v)
                line.advance(plant, t, t + period_s)
        except PlantDiverged as exc:
            raise SimulationError(f"{controller} / {scenario.name}: {exc}; run stopped") from None
    if progress is not None:
        progress(n)
    metrics = scenario_metrics(scenario, cols["time_s"], cols["position_m"] - start, cols["setpoint_m"] - start, cols["command_v"])
    sens = pp.sensors
    quality = assess(
        cols["time_s"],
        cols["measured_position_m"] - start,
        cols["setpoint_m"] - start,
        cols["command_v"],
        saturation_v=pp.valve.saturation_v,
        quantum_m=sens.position_quantum_m,
        noise_std_m=sens.position_noise_std_m,
        ramp_rate_m_per_s=scenario.ramp_rate_m_per_s if scenario.name == "ramp" else 0.0,
    )
    return SimulationResult(scenario, controller, period_s, cols, metrics, quality.to_dict())


def simulate_batch(
    scenario: Scenario,
    controller_kind: str,
    params_list: Sequence[SystemParams],
    plant_params_list: Sequence[SystemParams] | None = None,
    period_s: float = DEFAULT_PERIOD_S,
    internal_dt_s: float | None = None,
    substeps: str = "max",
    noise_seed: int | None = None,
    trace_fields: Sequence[str] | None = None,
    with_metrics: bool = True,
    command_delay_s: float = 0.0,
) -> dict:
    """Closed loop for N members at once: the loop of `ehs_hil.simulation.simulate` over arrays.

    `params_list` configures the controllers, `plant_params_list` (default: the same) the
    plants, member by member. `trace_fields` chooses the recorded columns (default: all of
    TRACE_FIELDS; a long ramp with many members needs 8*N*steps bytes per column, so pass
    a few for big sweeps). `command_delay_s` as in `simulate` (previous command held that
    long into each period). Returns a dict:

        n_members, controller, period_s, scenario (describe()), steps,
        time_s (steps,), start_position_m (N,), max_substeps (most RK4 sub-steps in a call),
        trace {field: (N, steps)}, metrics [dict per member], metrics_table {key: (N,)}
    """
    from .control.batch import make_batch_controller
    from .physics.batch_plant import BatchPlant
    from .physics.plant import DEFAULT_INTERNAL_DT_S

    if not 0.0 <= command_delay_s < period_s:
        raise ValueError(f"command_delay_s must be in [0, period_s), got {command_delay_s!r}")

    params_list = list(params_list)
    plant_params_list = params_list if plant_params_list is None else list(plant_params_list)
    if len(plant_params_list) != len(params_list):
        raise ValueError("params_list and plant_params_list must have the same length")
    fields = tuple(TRACE_FIELDS) if trace_fields is None else tuple(trace_fields)
    unknown = [f for f in fields if f not in TRACE_FIELDS]
    if unknown:
        raise ValueError(f"unknown trace fields {unknown}: choose from {', '.join(TRACE_FIELDS)}")
    plant = BatchPlant(
        plant_params_list,
        internal_dt_s=internal_dt_s or DEFAULT_INTERNAL_DT_S,
        substeps=substeps,
        noise_seed=noise_seed,
    )
    ctl = make_batch_controller(controller_kind, params_list, period_s)
    nm = plant.n
    n = int(round(scenario.duration_s / period_s)) + 1
    record = set(fields) | {"setpoint_m", "position_m", "command_v"}
    bufs = {name: np.empty((n, nm)) for name in TRACE_FIELDS if name in record and name != "time_s"}
    start = plant.position_m
    ctl.reset(plant.sample().position_m)
    max_sub = 0
    previous_command = np.zeros(nm)
    need_truth = record & {"position_m", "velocity_m_per_s", "p1_pa", "p2_pa", "z_m"}
    for k in range(n):
        t = k * period_s
        s = plant.sample()
        r = start + scenario.setpoint(t)
        out = ctl.update(s.position_m, s.p1_pa, s.p2_pa, r, s.ps_pa)
        st = plant.state_rows if need_truth else None
        for name, buf in bufs.items():
            if name == "setpoint_m":
                buf[k] = r
            elif name == "position_m":
                buf[k] = st[0]
            elif name == "measured_position_m":
                buf[k] = s.position_m
            elif name == "velocity_m_per_s":
                buf[k] = st[1]
            elif name == "p1_pa":
                buf[k] = st[2]
            elif name == "p2_pa":
                buf[k] = st[3]
            elif name == "z_m":
                buf[k] = st[4]
            elif name == "hydraulic_force_n":
                buf[k] = plant.hydraulic_force_n()
            elif name == "friction_force_n":
                buf[k] = plant.friction_force_n()
            else:
                buf[k] = getattr(out, name)
        if command_delay_s > 0.0:
            plant.step(previous_command, command_delay_s)
            max_sub = max(max_sub, plant.last_substeps)
            plant.step(out.command_v, period_s - command_delay_s)
        else:
            plant.step(out.command_v, period_s)
        previous_command = out.command_v
        max_sub = max(max_sub, plant.last_substeps)
    time_s = np.arange(n) * period_s
    trace = {name: np.ascontiguousarray(bufs[name].T) for name in fields if name != "time_s"}
    if "time_s" in fields:
        trace["time_s"] = np.broadcast_to(time_s, (nm, n))
    result = {
        "n_members": nm,
        "controller": controller_kind,
        "period_s": period_s,
        "scenario": scenario.describe(),
        "steps": n,
        "time_s": time_s,
        "start_position_m": start,
        "max_substeps": max_sub,
        "trace": trace,
    }
    if with_metrics:
        pos = bufs["position_m"].T
        ref = bufs["setpoint_m"].T
        cmd = bufs["command_v"].T
        metrics = [
            scenario_metrics(scenario, time_s, pos[i] - start[i], ref[i] - start[i], cmd[i]) for i in range(nm)
        ]
        keys = list(metrics[0]) if metrics else []
        result["metrics"] = metrics
        result["metrics_table"] = {key: np.array([m[key] for m in metrics], dtype=float) for key in keys}
    return result
