"""Quality supervision (ehs_hil.quality) on synthetic traces, the delay line, NaN stops,
and the CLI's --plant-params / --allow-poor-quality / exit status."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ehs_hil import scenarios
from ehs_hil.metrics import scenario_metrics, stick_slip_events
from ehs_hil.physics.params import SystemParams
from ehs_hil.quality import LIMIT_CYCLE_COMMAND_RMS_V, assess
from ehs_hil.scenarios import Scenario
from ehs_hil.simulation import DelayLine, SimulationError, simulate

P = SystemParams()
T = np.arange(0, 0.501, 1e-3)  # a 0.5 s record at 1 kHz
AMP = 1e-3


def _settled_step(tail=None, creep_m=0.0):
    """A step that settles at t = 0.05 s, plus an optional signal after settling."""
    x = AMP * (1.0 - np.exp(-T / 0.01)) - creep_m * np.exp(-T / 0.1)
    if tail is not None:
        x = x + np.where(T > 0.1, tail, 0.0)
    return x


def _judge(x, u=None, q=1e-9, **kw):
    u = np.zeros_like(T) if u is None else u
    return assess(T, x, np.full_like(T, AMP), u, saturation_v=10.0, quantum_m=q, **kw)


def test_a_settled_step_is_ok_and_a_slow_monotone_creep_is_not_an_oscillation():
    assert _judge(_settled_step()).ok
    creep = _judge(_settled_step(creep_m=5e-6))  # 5 um decaying towards the setpoint
    assert creep.ok and not creep.limit_cycle
    assert creep.position_pp_quanta > 4  # large, but monotone: no swing


@pytest.mark.parametrize("pp_quanta, expect", [(3.0, False), (6.0, True), (100.0, True)])
def test_a_position_oscillation_after_settling_is_a_limit_cycle_above_4_quanta(pp_quanta, expect):
    q = 1e-7
    tail = 0.5 * pp_quanta * q * np.sin(2 * np.pi * 124.0 * T)
    r = _judge(_settled_step(tail), q=q)
    assert r.limit_cycle is expect
    assert r.ok is (not expect)
    assert r.position_pp_quanta == pytest.approx(pp_quanta, rel=0.05)
    if expect:
        assert "limit_cycle" in r.problems and "limit cycle" in r.summary


@pytest.mark.parametrize("rms_v, expect", [(0.03, False), (0.08, True)])
def test_command_rms_above_50_mV_over_the_window_is_a_limit_cycle(rms_v, expect):
    u = np.where(T > 0.1, rms_v * math.sqrt(2) * np.sin(2 * np.pi * 130.0 * T), 0.0)
    r = _judge(_settled_step(), u=u)
    assert r.limit_cycle is expect
    assert r.command_rms_v == pytest.approx(rms_v, rel=0.05)
    assert (r.command_rms_v > LIMIT_CYCLE_COMMAND_RMS_V) is expect


def test_bang_bang_is_limit_cycle_and_sustained_saturation():
    u = np.where(T > 0.1, 10.0 * np.sign(np.sin(2 * np.pi * 50.0 * T)), 0.0)
    tail = 20e-6 * np.sin(2 * np.pi * 50.0 * T)
    r = _judge(_settled_step(tail), u=u)
    assert r.limit_cycle and r.sustained_saturation and not r.ok
    assert r.saturated_fraction > 0.9
    # a constant command held at the limit (piston against a stop) is saturation, not a cycle
    stuck = _judge(_settled_step(), u=np.where(T > 0.1, 10.0, 0.0))
    assert stuck.sustained_saturation and not stuck.limit_cycle


def test_a_runaway_is_diverged():
    x = np.where(T > 0.1, AMP + 0.02 * (T - 0.1), AMP * T / 0.1)
    r = _judge(x)
    assert r.diverged and not r.ok and "diverged" in r.problems


def test_noise_floor_raises_the_bound():
    rng = np.random.default_rng(1)
    x = _settled_step() + rng.normal(0.0, 2e-9, T.size)
    assert not _judge(x).ok  # 2 nm noise against a 4 nm bound: swings
    assert _judge(x, noise_std_m=2e-9).ok  # the bound knows the noise


def test_non_finite_trace_is_never_judged_nor_given_metrics():
    x = _settled_step()
    x[300] = np.nan
    r = _judge(x)
    assert not r.finite and r.problems == ("not_finite",) and not r.stable
    with pytest.raises(ValueError, match="non-finite"):
        scenario_metrics(scenarios.step(AMP, 0.5), T, x, np.full_like(T, AMP), np.zeros_like(T))


def test_too_short_a_record_is_not_judged():
    r = assess(T[:150], _settled_step()[:150], np.full(150, AMP), np.zeros(150), saturation_v=10.0)
    assert r.ok and not r.judged and r.problems == () and "not judged" in r.summary


# --- stop-go versus sub-quantum hunting --------------------------------------------------

RATE = 1e-5  # the paper's 0.01 mm/s ramp
TR = np.arange(0, 10.0001, 1e-3)


def test_a_smooth_ramp_on_a_coarse_encoder_has_no_stop_go_events():
    q = 1e-6
    x = np.round(RATE * TR / q) * q  # a code change every 0.1 s
    # A fixed 100 ms window would read the code steps as stop, go, stop, go ...
    assert stick_slip_events(TR, x, RATE, window_s=0.1) > 10
    # ... the window sized for the quantum does not.
    assert stick_slip_events(TR, x, RATE, quantum_m=q) == 0
    r = assess(TR, x, RATE * TR, np.zeros_like(TR), saturation_v=10.0, quantum_m=q, ramp_rate_m_per_s=RATE)
    assert r.ok and r.stop_go_events == 0


def test_real_stop_go_motion_is_counted_on_a_coarse_encoder():
    q = 1e-6
    # Stick for 0.8 s, then slip 16 um in 0.8 s: the axis stops and goes 5 times over 10 s.
    phase = np.mod(TR, 1.6)
    per_cycle = 16e-6
    x_true = per_cycle * np.floor(TR / 1.6) + np.where(phase < 0.8, 0.0, per_cycle * (phase - 0.8) / 0.8)
    x = np.round(x_true / q) * q
    n = stick_slip_events(TR, x, RATE, quantum_m=q)
    assert 4 <= n <= 6
    r = assess(TR, x, RATE * TR, np.zeros_like(TR), saturation_v=10.0, quantum_m=q, ramp_rate_m_per_s=RATE)
    assert r.stop_go_events == n


def test_sub_quantum_hunting_at_rest_is_hunting_not_a_limit_cycle():
    q = 1e-6
    # The true position dithers +-0.4 um around a code edge: the encoder toggles between
    # two adjacent codes; the command stays quiet.
    x_true = AMP + 0.5 * q + 0.4e-6 * np.sin(2 * np.pi * 20.0 * T)
    x = np.round(x_true / q) * q
    r = _judge(x, q=q, u=0.005 * np.sin(2 * np.pi * 20.0 * T))
    assert r.hunting and not r.limit_cycle and r.ok
    assert r.position_pp_quanta <= 2.0 + 1e-9
    assert "hunting" in r.summary


# --- the delay line ----------------------------------------------------------------------

class _Recorder:
    """Stands in for the plant: records (command, duration) of every step call."""

    def __init__(self):
        self.calls = []

    def step(self, u, dt):
        self.calls.append((u, dt))


def _applied(line, n=12, period=1e-3):
    rec = _Recorder()
    for k in range(n):
        line.send(k * period, float(k + 1))
        line.advance(rec, k * period, (k + 1) * period)
    # Rebuild the piecewise-constant input: (start time, command)
    t, out = 0.0, []
    for u, dt in rec.calls:
        out.append((t, u))
        t += dt
    assert t == pytest.approx(n * period, abs=1e-12)
    return out


def _first_starts(segments):
    """command -> the time it first reached the plant."""
    out = {}
    for t, u in segments:
        if u > 0:
            out.setdefault(u, t)
    return out


def test_delay_longer_than_the_period_applies_each_command_delay_after_its_sample():
    seg = _applied(DelayLine(2.5e-3))
    starts = _first_starts(seg)
    for k in range(1, 9):
        assert starts[float(k)] == pytest.approx((k - 1) * 1e-3 + 2.5e-3, abs=1e-12)
    assert all(u == 0.0 for t, u in seg if t < 2.5e-3 - 1e-12)  # nothing before the first arrival


def test_jitter_is_seeded_bounded_and_keeps_the_order():
    a = _applied(DelayLine(0.5e-3, 0.2e-3, seed=3), n=200)
    b = _applied(DelayLine(0.5e-3, 0.2e-3, seed=3), n=200)
    c = _applied(DelayLine(0.5e-3, 0.2e-3, seed=4), n=200)
    assert a == b and a != c
    starts = _first_starts(a)
    delays = [starts[float(k + 1)] - k * 1e-3 for k in range(190) if float(k + 1) in starts]
    assert min(delays) >= 0.3e-3 - 1e-12 and max(delays) <= 0.7e-3 + 1e-12
    assert max(delays) - min(delays) > 0.3e-3  # it really jitters
    order = [u for t, u in a if u > 0]
    assert order == sorted(order)


def test_simulate_takes_the_delay_from_the_plant_params_and_matches_the_explicit_argument():
    sc = scenarios.step(duration_s=0.15)
    plant = P.replace(delay__transport_delay_s=3e-4)
    a = simulate(sc, "uncompensated", P, plant_params=plant)
    b = simulate(sc, "uncompensated", P, command_delay_s=3e-4)
    c = simulate(sc, "uncompensated", P)
    assert np.array_equal(a.trace["position_m"], b.trace["position_m"])
    assert not np.array_equal(a.trace["position_m"], c.trace["position_m"])
    jit = simulate(sc, "uncompensated", P, plant_params=plant.replace(delay__jitter_s=2e-4, delay__jitter_seed=1))
    assert not np.array_equal(jit.trace["position_m"], a.trace["position_m"])
    long = simulate(sc, "uncompensated", P, plant_params=P.replace(delay__transport_delay_s=1.5e-3))
    assert np.isfinite(long.trace["position_m"]).all()


def test_a_nan_in_the_loop_stops_the_simulation_with_an_error():
    sc = Scenario("trajectory", 0.3, times_s=(0.0, 0.1, 0.2, 0.3), positions_m=(0.0, 1e-4, math.nan, 0.0), source="nan")
    with pytest.raises(SimulationError, match="non-finite setpoint_m"):
        simulate(sc, "uncompensated", P)


def test_simulation_result_carries_quality():
    res = simulate(scenarios.step(duration_s=0.4), "uncompensated", P)
    assert set(("ok", "problems", "limit_cycle", "stable", "summary")) <= set(res.quality)


# --- CLI -----------------------------------------------------------------------------------

def test_cli_plant_params_mismatch_in_process(tmp_path, capsys):
    from ehs_hil.cli.main import main

    plant_file = tmp_path / "plant.toml"
    plant_file.write_text("[friction]\ncoulomb_n = 390.0\nstatic_n = 585.0\n[delay]\ntransport_delay_s = 0.0002\n")
    out = tmp_path / "mis.json"
    rc = main(["simulate", "--scenario", "step", "--duration-s", "0.3", "--controller", "uncompensated",
               "--plant-params", str(plant_file), "--json", str(out), "--allow-poor-quality"])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["params"]["friction"]["coulomb_n"] == 300.0  # the controller's model
    assert doc["extra"]["plant_params"]["friction"]["coulomb_n"] == 390.0
    assert doc["extra"]["plant_params"]["delay"]["transport_delay_s"] == 0.0002
    assert "quality" in doc and "summary" in doc["quality"]
    ref = simulate(scenarios.step(duration_s=0.3), "uncompensated", P,
                   plant_params=P.replace(friction__coulomb_n=390.0, friction__static_n=585.0,
                                          delay__transport_delay_s=2e-4))
    assert doc["metrics"]["overshoot_pct"] == pytest.approx(ref.metrics["overshoot_pct"], rel=1e-12, abs=1e-12)
    assert "quality" in capsys.readouterr().out.splitlines()[0].lower()
    bad = tmp_path / "bad.toml"
    bad.write_text("[delay]\njitter_s = -1.0\n")
    assert main(["simulate", "--scenario", "step", "--plant-params", str(bad)]) == 2
    assert "delay.jitter_s" in capsys.readouterr().err


def test_cli_poor_quality_exits_3_unless_allowed(tmp_path, capsys):
    from ehs_hil.cli.main import main

    # A load the cylinder cannot hold (Ap*ps = 6.5 kN): against the stop, saturated.
    plant_file = tmp_path / "heavy.toml"
    plant_file.write_text("[cylinder]\nexternal_load_n = -50000.0\n")
    args = ["simulate", "--scenario", "step", "--duration-s", "0.4", "--controller", "uncompensated",
            "--plant-params", str(plant_file)]
    assert main(args) == 3
    first = capsys.readouterr().out.splitlines()[0]
    assert "POOR QUALITY" in first and "saturation" in first
    assert main(args + ["--allow-poor-quality", "-q"]) == 0
    assert main(args + ["-q"]) == 3
    assert "poor control quality" in capsys.readouterr().err


def test_cli_nan_stops_with_exit_1_and_no_result(tmp_path, capsys, monkeypatch):
    """A value that turns NaN inside the loop (here a controller whose velocity estimate
    does after 100 samples, registered like any other) stops `simulate` with exit 1 and
    writes no result; a NaN in the scenario file is refused before anything runs (exit 2,
    with its line)."""
    import dataclasses

    from ehs_hil.control import registry as control_registry
    from ehs_hil.cli.main import main
    from ehs_hil.control.controller import make_controller

    class TurnsNaN:
        def __init__(self, params, period_s):
            self.inner, self.k = make_controller("uncompensated", params, period_s), 0

        def reset(self, position_m):
            self.inner.reset(position_m)

        def diagnostics(self):
            return self.inner.diagnostics()

        def update(self, meas, setpoint_m):
            self.k += 1
            out = self.inner.update(meas, setpoint_m)
            return dataclasses.replace(out, velocity_estimate_m_per_s=math.nan) if self.k > 100 else out

    monkeypatch.setitem(control_registry._REGISTRY, "turns_nan",
                        control_registry.ControllerEntry("turns_nan", "test only", TurnsNaN))
    out = tmp_path / "nan.json"
    assert main(["simulate", "--scenario", "step", "--controller", "turns_nan", "--json", str(out)]) == 1
    assert "non-finite velocity_estimate_m_per_s" in capsys.readouterr().err
    assert not out.exists()

    traj = tmp_path / "nan.csv"
    traj.write_text("time_s,position_m\n0,0\n0.1,0.0001\n0.2,nan\n0.3,0\n")
    assert main(["simulate", "--scenario", str(traj), "--json", str(out)]) == 2
    assert "line 4" in capsys.readouterr().err
    assert not out.exists()


def test_run_over_the_bus_reports_quality_and_exits_3(tmp_path):
    # The bus path (ehs-hil run, lock step, against ehs-hil target): a drive whose valve has
    # a 0.5 ms spool lag the paper's law does not model limit-cycles at about 130 Hz (issue 8),
    # bounded well inside the soft limits.
    from test_bridge import start_run, start_target, stop_process, unique_group

    from ehs_hil.report.results import read_result

    heavy = tmp_path / "slow_valve.toml"
    heavy.write_text("[valve]\nspool_time_constant_s = 0.0005\n")
    group = unique_group()
    target, log = start_target(["-c", group, "--mode", "lockstep", "--params", str(heavy)], tmp_path)
    try:
        common = ["--mode", "lockstep", "--scenario", "step", "--duration-s", "0.4", "--controller", "paper"]
        run = start_run(["-c", group], tmp_path, *common, "--json", str(tmp_path / "run.json"))
        out, err = run.communicate(timeout=60)
        assert run.returncode == 3, (out, err, log.read_text())
        assert "POOR QUALITY" in out.splitlines()[0] and "poor control quality" in err
        res = read_result(tmp_path / "run.json")
        assert res.quality["limit_cycle"] and not res.quality["ok"]
        assert res.extra["status"] == "completed"
        run = start_run(["-c", group], tmp_path, *common, "--allow-poor-quality", "-q")
        out, err = run.communicate(timeout=60)
        assert run.returncode == 0, (out, err)
    finally:
        assert stop_process(target) == 0, log.read_text()


def test_abort_error_stops_a_runaway_early():
    from ehs_hil.simulation import SimulationAborted

    sc = scenarios.step(duration_s=0.3)
    with pytest.raises(SimulationAborted) as info:
        simulate(sc, "uncompensated", P, abort_error_m=0.5e-3)  # the 1 mm step's own error at t = 0
    assert info.value.t_s == 0.0 and info.value.error_m == pytest.approx(1e-3)
    assert simulate(sc, "uncompensated", P, abort_error_m=5e-3).metrics  # a sound run is not cut


def test_a_slow_monotone_creep_is_not_a_limit_cycle():
    """An error still decaying exponentially in the window (a slow loop, not settled) is
    no oscillation, even though its straight-line residual is U-shaped and far above 4
    quanta; the same decay with a 30 Hz ripple on top that reverses the error's direction
    (10 um p-p against at most 4.5 um of creep per half period) is one."""
    from ehs_hil.quality import assess

    t = np.arange(0.0, 0.5, 1e-3)
    r = np.full_like(t, 1e-3)
    creep = r - 300e-6 * np.exp(-t / 0.15)
    u = np.full_like(t, 0.01)
    slow = assess(t, creep, r, u, saturation_v=10.0, quantum_m=1e-9)
    assert not slow.limit_cycle and slow.ok
    ripple = creep + 5e-6 * np.sin(2 * np.pi * 30 * t)
    assert assess(t, ripple, r, u, saturation_v=10.0, quantum_m=1e-9).limit_cycle


def test_ringing_that_dies_out_is_not_a_limit_cycle_but_a_steady_one_is():
    """A lightly damped 9 Hz ring decaying with a 0.1 s time constant (a PID baseline after
    its move) is said so and passes; the same ring at constant amplitude is a limit cycle."""
    t = np.arange(0.0, 0.5, 1e-3)
    r = np.full_like(t, 1e-3)
    u = np.full_like(t, 0.01)
    ring = 40e-6 * np.sin(2 * np.pi * 9 * t)
    start = np.where(t < 1e-3, 0.0, 1.0)  # the move: from 0 to the setpoint, so the excursion is 1 mm
    dying = assess(t, start * (r + ring * np.exp(-t / 0.1)), r, u, saturation_v=10.0, quantum_m=1e-9)
    assert dying.ok and not dying.limit_cycle and "ringing" in dying.summary
    steady = assess(t, start * (r + ring), r, u, saturation_v=10.0, quantum_m=1e-9)
    assert steady.limit_cycle and not steady.ok


def test_a_step_that_stops_short_or_walks_away_is_off_setpoint():
    # stopped 10 % short (stiction holding it there): sound in every other sense, not a good end
    short = _judge(_settled_step() - np.where(T > 0.05, 0.1 * AMP, 0.0))
    assert not short.ok and short.problems == ("off_setpoint",) and short.off_setpoint
    assert short.stable  # no oscillation, saturation or divergence: `stable` keeps its meaning
    assert short.final_error_m == pytest.approx(-0.1 * AMP, rel=1e-6)
    assert "off setpoint" in short.summary
    # walking away from the setpoint after reaching it (a friction estimate holding it wrong)
    away = _judge(_settled_step() - np.where(T > 0.1, 0.5e-3 * (T - 0.1), 0.0))
    assert away.off_setpoint and not away.diverged


def test_a_step_still_closing_in_or_inside_the_band_is_not_off_setpoint():
    # a slow tail (0.3 s time constant): 13 % off at the window's start, 7 % at its end,
    # outside the band all along but converging
    closing = _judge(_settled_step() - np.where(T > 0.05, 0.3 * AMP * np.exp(-(T - 0.05) / 0.3), 0.0))
    assert closing.final_error_m < -0.05 * AMP
    assert not closing.off_setpoint and closing.ok
    # 1 % off and staying: inside the 2 % settling band
    assert _judge(_settled_step() - np.where(T > 0.05, 0.01 * AMP, 0.0)).ok
    # a ramp lagging its reference by a constant: a tracking metric, not an unfinished move
    ref = 1e-5 * T
    lag = assess(T, ref - 5e-6, ref, np.zeros_like(T), saturation_v=10.0, quantum_m=1e-9, ramp_rate_m_per_s=1e-5)
    assert not lag.off_setpoint
