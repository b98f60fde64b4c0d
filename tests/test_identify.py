"""ehs-hil identify: the pure fits, the safety rules, the bus run and --from-log.

Short plans on an easy plant keep this file cheap; the 20-plant table is
tools/identify_table.py (docs/identify.md).
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ehs_hil.control.controller import Measurement
from ehs_hil.physics.friction import LuGre
from ehs_hil.physics.hydraulics import regularised_sqrt
from ehs_hil.identify.fit import _rsqrt_vec, fit_identification, lugre_blocks, spool_average
from ehs_hil.identify.inprocess import run_in_process
from ehs_hil.identify.output import params_toml
from ehs_hil.identify.plan import QUICK, IdentifyLimits, PlanError, build_plan
from ehs_hil.identify.sequencer import ExperimentSequencer
from ehs_hil.identify.session import IdentifySession
from ehs_hil.physics.params import FrictionParams, SystemParams, load_params
from ehs_hil.protocol import Codec, Command, DriveState, FaultCode, control_word
from sim_target.node import DriveNode

from test_bridge import Observer, env, start_target, stop_process, unique_group

ROOT = Path(__file__).resolve().parents[1]
CODEC = Codec()
ACTIVE = control_word(Command.ENABLE_ACTIVE)

# a short plan: 6 speeds, 0.3 s segments (about 7 s of axis time)
SHORT = IdentifyLimits(speeds=6, segment_max_s=0.3, min_velocity_m_per_s=5e-4, mass_sines=((3.0, 2e-3, 0.6),),
                       presliding_cycles=1, breakaway_ramps_s=(1.5, 0.4))
# the tiny plan of `--quick` for the safety and bus tests (every kind of experiment, 4.5 s)
TINY = IdentifyLimits(**QUICK)
# an easy plant: stiff-ish bristles (short presliding), moderate friction, a spool lag
EASY = SystemParams().replace(friction__sigma0_n_per_m=2e6, friction__coulomb_n=300.0, friction__static_n=420.0,
                              friction__stribeck_velocity_m_per_s=0.01, friction__sigma2_ns_per_m=100.0,
                              valve__spool_time_constant_s=2e-3, cylinder__mass_kg=60.0,
                              valve__ksv_m3_per_s_a=0.02625 * 1.2)




def load_params_text(text: str) -> SystemParams:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "p.toml"
        path.write_text(text)
        return load_params(path)


# --- pure pieces -------------------------------------------------------------------------

def test_spool_average_is_the_identity_without_lag_and_a_first_order_step_with_it():
    u = np.r_[np.zeros(5), np.ones(50)]
    assert np.allclose(spool_average(u, 1e-3, 0.0, 0.0), u)
    # half a period of delay: the first period of the step is half open
    assert spool_average(u, 1e-3, 0.0, 0.5e-3)[5] == pytest.approx(0.5)
    tau = 3e-3
    avg = spool_average(u, 1e-3, tau, 0.0)
    # exact average of 1 - exp(-t/tau) over [k, k+1] ms after the step
    k = np.arange(50)
    exact = 1 - tau / 1e-3 * (np.exp(-k * 1e-3 / tau) - np.exp(-(k + 1) * 1e-3 / tau))
    assert np.allclose(avg[5:], exact, atol=1e-12)


def test_vectorised_orifice_law_equals_the_shared_one():
    dp = np.array([-2e6, -1e4, -5e3, -1.0, 0.0, 3.0, 9e3, 1e4, 4e6])
    expect = [regularised_sqrt(float(v), 1e4, 1 / math.sqrt(1e4)) for v in dp]
    assert np.allclose(_rsqrt_vec(dp, 1e4), expect, rtol=1e-12)


@pytest.mark.parametrize("k_neg", [1.0, 0.7])
def test_lugre_blocks_reach_the_stribeck_curve_in_steady_sliding(k_neg):
    f = FrictionParams(sigma0_n_per_m=1e6, coulomb_n=200.0, static_n=300.0, stribeck_velocity_m_per_s=0.005,
                       negative_direction_factor=k_neg)
    lug = LuGre(f)
    for v in (1e-4, 3e-3, 0.05, -0.02, -1e-4):
        n = int(20 * f.static_n / f.sigma0_n_per_m / abs(v) / 1e-3)  # 20 presliding lengths of travel
        out = lugre_blocks(np.full(n, v), 1e-3, f.sigma0_n_per_m, f.sigma1_ns_per_m, f.sigma2_ns_per_m,
                           f.coulomb_n, f.static_n, f.stribeck_velocity_m_per_s, k_neg=k_neg)
        assert out[-1] == pytest.approx(lug.steady_state_force(v), rel=1e-7)
        # the shared model's levels: k_neg times the positive direction's for v < 0
        level = f.coulomb_n + (f.static_n - f.coulomb_n) * math.exp(-(v / f.stribeck_velocity_m_per_s) ** 2)
        assert lug.steady_state_force(v) == pytest.approx(math.copysign(level * (k_neg if v < 0 else 1.0), v)
                                                          + f.sigma2_ns_per_m * v, rel=1e-12)


def test_the_plant_uses_the_per_direction_friction_levels():
    """sim_target's plant (its inlined LuGre): the bristle state is at rest exactly at the
    per-direction steady deflection k_neg g(v) for v < 0, and its friction force there is the
    shared model's steady-state force."""
    from ehs_hil.physics.plant import CylinderPlant

    p = EASY.replace(friction__negative_direction_factor=0.75)
    plant = CylinderPlant(p)
    lug = LuGre(p.friction)
    p1, p2 = p.cylinder.rest_pressures_pa()
    for v in (0.004, 0.05, -0.004, -0.05):
        z_ss = math.copysign(lug.g(v), v)
        d = plant._derivs(0.0, v, p1, p2, z_ss, 0.0, 0.0, 0.0)
        assert abs(d[4]) < 1e-12 * abs(v)  # dz/dt = 0 at k_neg g(v) (v < 0)
        plant.set_state(plant.state.__class__(0.0, v, p1, p2, z_ss, 0.0))
        assert plant.friction_force_n() == pytest.approx(lug.steady_state_force(v), rel=1e-12)
        if v < 0:  # and not at the symmetric deflection
            assert abs(plant._derivs(0.0, v, p1, p2, z_ss / 0.75, 0.0, 0.0, 0.0)[4]) > 0.1 * abs(v)
    assert lug.steady_state_force(-0.05) == pytest.approx(-0.75 * (p.friction.coulomb_n + (p.friction.static_n - p.friction.coulomb_n) * math.exp(-25)) - 0.05 * p.friction.sigma2_ns_per_m, rel=1e-9)


def test_a_too_small_stroke_window_is_refused_before_anything_moves(monkeypatch, capsys):
    with pytest.raises(PlanError, match="stroke window"):
        build_plan(IdentifyLimits(stroke_m=0.004))
    import ehs_hil.transport as transport

    def no_bus(**kw):
        raise AssertionError("the bus was opened")

    monkeypatch.setattr(transport, "open_bus", no_bus)
    from ehs_hil.cli.main import main

    assert main(["identify", "--stroke-m", "0.004", "--out", "/tmp/never.toml"]) == 2
    err = capsys.readouterr().err
    assert "stroke window" in err and err.count("\n") == 1
    assert not Path("/tmp/never.toml").exists()


def test_dry_run_prints_the_plan_and_sends_no_frame():
    group = unique_group()
    obs = Observer(channel=group)
    try:
        proc = subprocess.run([sys.executable, "-m", "ehs_hil", "identify", "-c", group, "--dry-run"],
                              capture_output=True, text=True, env=env(), cwd=ROOT, timeout=60)
        obs.poll(0.3)  # whatever it sent is queued in the observer's socket
    finally:
        obs.close()
    assert proc.returncode == 0, proc.stderr
    assert "stroke used" in proc.stdout and "axis time" in proc.stdout and "no frame sent" in proc.stdout
    assert "breakaway" in proc.stdout and proc.stdout.count("force ramp +") == 2 and proc.stdout.count("force ramp -") == 2
    plan = build_plan()
    assert f"{plan.duration_s:.1f} s of axis time" in proc.stdout
    assert plan.duration_s <= 60.0
    lo, hi = plan.stroke_used_m()
    assert max(-lo, hi) <= 0.05
    assert not obs.frames


# --- safety: abort within one cycle ------------------------------------------------------

def _pump(node: DriveNode, session: IdentifySession, inject_at: int | None = None, inject=None,
          before_step: bool = False, max_rounds: int = 200000) -> tuple[list[tuple[int, int, float]], int]:
    """Frames between the cores (lock step, simulated time). Returns the DriveCommands as
    (running sample count when sent, control word, valve V) and how many were sent before
    the injection."""
    now = 0.0
    to_ctl = node.on_tick(now)
    commands = []
    done = False
    injected = -1
    for _ in range(max_rounds):
        if session.finished:
            return commands, injected
        now += 1e-3
        to_drive = []
        for fid, data in to_ctl:
            for f in session.on_frame(fid, data, now):
                to_drive.append(f)
                if f[0] == session.command_id:
                    session.command_sent(now)
                    rec = CODEC.decode(f[0], f[1]).record
                    commands.append((session.controller._k, rec.control_word, rec.valve_command_v))
        to_drive += session.on_tick(now)
        event = not done and inject_at is not None and session.controller._k >= inject_at
        extra = []
        if event and before_step:  # between the command and the plant step it drives
            done, injected = True, len(commands)
            extra = inject(node) or []
        to_ctl = [f for fid, data in to_drive for f in node.on_frame(fid, data, now)] + node.on_tick(now)
        if event and not before_step:  # after the sample went out
            done, injected = True, len(commands)
            extra = inject(node) or []
        to_ctl = extra + to_ctl
    raise AssertionError("session did not finish")


def _drive_fault(node):
    node.machine.fault(FaultCode.COMMAND_TIMEOUT)
    node._note_state()
    return node._status(force=True)


def _push_out_of_window(node):
    import dataclasses

    st = node.plant.state
    node.plant.set_state(dataclasses.replace(st, position_m=st.position_m + 1.5 * TINY.stroke_m))
    return []


@pytest.mark.parametrize("inject,kind,before_step", [(_drive_fault, "DRIVE_FAULT", False),
                                                     (_push_out_of_window, "IDENTIFY_LIMIT", True)])
def test_a_fault_in_the_middle_of_each_experiment_stops_the_valve_within_one_cycle(inject, kind, before_step):
    """A drive FAULT (its DriveStatus) or a jump out of the stroke window (the plant moved
    under the drive, seen in the next sample) in the middle of every experiment: the next
    command is DISABLE with 0 V and nothing is commanded afterwards."""
    plan = build_plan(TINY)
    k = 0
    middles = []
    for e in plan.experiments:
        n = int(round(e.duration_s / plan.period_s))
        middles.append(k + n // 2)
        k += n
    # and the middle of each breakaway ramp (the experiment's middle is a hold between them)
    k = 0
    for e in plan.experiments:
        for s in e.segments:
            n = int(round(s.duration_s / plan.period_s))
            if s.kind == "breakaway":
                middles.append(k + n // 2)
            k += n
    for mid in middles:
        node = DriveNode(EASY, 1e-3, "lockstep", CODEC)
        session = IdentifySession(SystemParams(), plan, "lockstep", CODEC)
        cmds, injected = _pump(node, session, mid, inject, before_step)
        assert session.fault is not None and session.fault.kind == kind, (mid, session.fault)
        assert cmds[injected - 1][1] == ACTIVE  # it was running when the fault came
        # the very next command (the answer to the next sample, or the fault's own) is the
        # null command, and nothing active follows
        after = cmds[injected:]
        assert after, "no command after the event"
        assert after[0][1] != ACTIVE and after[0][2] == 0.0, after[0]
        assert after[0][0] <= cmds[injected - 1][0] + 1  # within one cycle
        assert all(c[1] != ACTIVE and c[2] == 0.0 for c in after)
        assert node.machine.valve_setpoint_v == 0.0


def test_leaving_the_window_aborts_the_sequencer_on_that_sample():
    plan = build_plan(SHORT)
    seq = ExperimentSequencer(SystemParams(), plan)
    seq.reset(0.01)
    p1, p2 = SystemParams().cylinder.rest_pressures_pa()
    out = seq.update(Measurement(0.01, p1, p2, 21e6), 0.0)
    assert seq.abort_reason is None
    out = seq.update(Measurement(0.01 + SHORT.stroke_m * 1.01, p1, p2, 21e6), 0.0)
    assert seq.abort_reason and "stroke window" in seq.abort_reason and out.command_v == 0.0
    out = seq.update(Measurement(0.01, p1, p2, 21e6), 0.0)
    assert out.command_v == 0.0  # stays at null


def test_the_force_cap_aborts_on_that_sample():
    plan = build_plan(IdentifyLimits(**{**QUICK, "max_force_n": 1000.0}))
    seq = ExperimentSequencer(SystemParams(), plan)
    seq.reset(0.0)
    p1, p2 = SystemParams().cylinder.rest_pressures_pa()
    seq.update(Measurement(0.0, p1, p2, 21e6), 0.0)
    assert seq.abort_reason is None
    dp = 1100.0 / SystemParams().cylinder.area_cap_m2  # +1100 N on the cap side
    out = seq.update(Measurement(0.0, p1 + dp, p2, 21e6), 0.0)
    assert seq.abort_reason and "force" in seq.abort_reason and out.command_v == 0.0


# --- the fits on a short run ---------------------------------------------------------------

# the short in-process identification runs on the easy plant with friction 20 % lower in
# the negative direction (seals that rub less one way) and an internal leakage (about
# 8 mm/s of piston speed at the rest pressures); the bus test's plant has neither
EASY_ASYM = EASY.replace(friction__negative_direction_factor=0.8, cylinder__internal_leakage_m3_per_s_pa=5e-13,
                         valve__null_offset_v=8e-4, valve__dead_band_v=6e-4)  # and a valve off null, with lands


@pytest.fixture(scope="module")
def short_fit():
    start = SystemParams()
    rec = run_in_process(EASY_ASYM, start, build_plan(SHORT))
    return rec, fit_identification(rec, start, delay_s=0.0)


def test_short_identification_recovers_the_plant(short_fit):
    rec, fit = short_fit
    assert rec.aborted is None
    f, v = fit.friction, fit.valve
    t = EASY_ASYM
    # per direction: the factor, and the file carries it (identified, not the symmetric default)
    assert f.negative_direction_factor.value == pytest.approx(0.8, rel=0.02)
    assert abs(f.negative_direction_factor.value - 0.8) < max(4 * f.negative_direction_factor.ci95, 0.004)
    text = params_toml(fit, SystemParams())
    assert "negative_direction_factor = 0.7" in text or "negative_direction_factor = 0.8" in text
    # the leakage, a key of the file: identified and written
    assert v.leakage_m3_per_s_pa.value == pytest.approx(5e-13, rel=0.05)
    assert load_params_text(text).cylinder.internal_leakage_m3_per_s_pa == pytest.approx(5e-13, rel=0.05)
    # the valve's null offset and dead band: fitted within 0.05 mV and written to the file
    assert v.null_offset_v.value == pytest.approx(8e-4, abs=5e-5)
    assert v.dead_band_v.value == pytest.approx(6e-4, abs=5e-5)
    back = load_params_text(text).valve
    assert back.null_offset_v == pytest.approx(8e-4, abs=5e-5) and back.dead_band_v == pytest.approx(6e-4, abs=5e-5)
    assert f.coulomb_n.value == pytest.approx(t.friction.coulomb_n, rel=0.05)
    assert f.static_n.value == pytest.approx(t.friction.static_n, rel=0.05)
    assert v.flow_gain_m3_per_s_v.value == pytest.approx(t.valve.flow_gain_m3_per_s_v, rel=0.05)
    assert f.mass_kg.value == pytest.approx(t.cylinder.mass_kg, rel=0.1)
    assert v.spool_time_constant_s.value == pytest.approx(t.valve.spool_time_constant_s, abs=2e-4)
    assert 1 / 1.5 < f.sigma0_n_per_m.value / t.friction.sigma0_n_per_m < 1.5
    # the confidence intervals are finite and cover the truth for the well-determined ones
    assert abs(f.coulomb_n.value - t.friction.coulomb_n) < max(4 * f.coulomb_n.ci95, 0.02 * t.friction.coulomb_n)


def test_the_file_is_read_by_the_loader_and_marks_every_key(short_fit, tmp_path):
    rec, fit = short_fit
    text = params_toml(fit, SystemParams())
    path = tmp_path / "axis.toml"
    path.write_text(text)
    p = load_params(path)
    assert p.friction.coulomb_n == pytest.approx(fit.friction.coulomb_n.value)
    assert p.valve.flow_gain_m3_per_s_v == pytest.approx(fit.valve.flow_gain_m3_per_s_v.value)
    for line in text.splitlines():
        if "=" in line and not line.startswith("#"):
            assert "# identified" in line or "# default" in line, line
    assert "# identified" in text and "# default" in text


def test_report_has_the_table_with_the_truth(short_fit):
    """The report's text (its figures: the bus test's `ehs-hil report` of the log)."""
    from ehs_hil.identify.output import report_markdown

    rec, fit = short_fit
    md = report_markdown(fit, SystemParams(), build_plan(SHORT).describe(), ["stribeck.png"], truth=EASY_ASYM)
    assert "| Coulomb friction Fc |" in md and "![stribeck.png](stribeck.png)" in md and "true" in md
    row = next(line for line in md.splitlines() if line.startswith("| friction direction factor"))
    assert "| identified |" in row and "0.8" in row


# --- over the bus, lock step; --from-log gives the same file -----------------------------

def test_identify_over_the_bus_and_from_log_give_the_same_file(tmp_path):
    group = unique_group()
    plant = tmp_path / "plant.toml"
    from ehs_hil.identify.output import toml_text

    plant.write_text(toml_text(EASY))
    target, tlog = start_target(["-c", group, "--mode", "lockstep", "--params", str(plant)], tmp_path)
    try:
        live = tmp_path / "live.toml"
        log = tmp_path / "identify.blf"
        proc = subprocess.run([sys.executable, "-m", "ehs_hil", "identify", "-c", group, "--mode", "lockstep",
                               "--quick", "--out", str(live), "--log", str(log)],
                              capture_output=True, text=True, env=env(), cwd=ROOT, timeout=300)
    finally:
        stop_process(target)
    assert proc.returncode == 0, proc.stderr + tlog.read_text()
    from ehs_hil.cli.main import main as cli_main

    refit = tmp_path / "refit.toml"  # in process: the same command, without a second interpreter's start-up
    assert cli_main(["identify", "--from-log", str(log), "--out", str(refit), "-q"]) == 0
    assert live.read_text() == refit.read_text()
    load_params(live)  # `run --params` / `simulate --params` read it (accuracy: the in-process tests)
    # a symmetric plant without leakage: the file stays symmetric and leak-free (defaults)
    assert "negative_direction_factor = 1.0  # default: symmetric" in live.read_text()
    assert "internal_leakage_m3_per_s_pa = 0.0  # default: not identified" in live.read_text()
    assert "experiment 6 of 6" in proc.stderr  # progress, one line per experiment off a terminal
    # `plot` and `report` take the identification log (its sidecar names it): the traces, the fits
    png = tmp_path / "traces.png"
    assert cli_main(["plot", str(log), "-o", str(png), "-q"]) == 0
    assert png.stat().st_size > 10_000
    rep = tmp_path / "rep"
    assert cli_main(["report", str(log), "--out", str(rep), "-q"]) == 0
    md = (rep / "report.md").read_text()
    assert "| Coulomb friction Fc |" in md
    for name in ("stribeck.png", "presliding.png", "valve_step.png", "residuals.png"):
        assert f"![{name}]({name})" in md and (rep / name).stat().st_size > 5000, name
    # beside a run's result: refused (exit 2) before anything is fitted or written
    assert cli_main(["report", str(log), str(tmp_path / "run.json"), "--out", str(tmp_path / "rep3"), "-q"]) == 2
    assert not (tmp_path / "rep3").exists()


def test_random_plant_files_round_trip_through_the_loader(tmp_path):
    """Every parameter tools/random_plants.py varies is a key `target --params` reads."""
    sys.path.insert(0, str(ROOT / "tools"))
    from random_plants import random_plant

    from ehs_hil.identify.output import toml_text

    for i in range(4):
        p = random_plant(7, i)
        path = tmp_path / f"p{i}.toml"
        path.write_text(toml_text(p))
        assert load_params(path) == p
    a, b = random_plant(7, 0), random_plant(7, 1)
    assert a != b and random_plant(7, 0) == a  # seeded
    assert a.sensors.position_quantum_m == 1e-9 and b.sensors.position_quantum_m == 1e-6


def test_identify_takes_the_period_from_the_params_file(tmp_path, capsys):
    """Without --period-s the plan runs at the --params file's [loop] period_s: a file period
    above identification's own limit (10 ms) is refused (one line, exit 2), --period-s wins."""
    from ehs_hil.cli.main import main

    f = tmp_path / "p.toml"
    f.write_text("[loop]\nperiod_s = 0.05\n")
    assert main(["identify", "--dry-run", "--params", str(f)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "at most 0.01 s" in err[0] and "0.05" in err[0]
    assert main(["identify", "--dry-run", "--params", str(f), "--period-s", "0.002"]) == 0
    assert "dry run: no frame sent" in capsys.readouterr().out


def test_sigma2_and_the_curve_from_steady_windows_recover_a_known_curve():
    from ehs_hil.identify.fit import StribeckPoint, sigma2_from_steady, steady_curve_fit, stribeck_curve

    fc, fs, vs, s2, k, load, m = 400.0, 600.0, 5e-3, 40.0, 1.0, 3.0, 50.0
    speeds = [2e-3, 4e-3, 6e-3, 1e-2, 2e-2, 5e-2, 1e-1]
    pts = []
    for j, v in enumerate(speeds):
        for sgn in (1.0, -1.0):
            # per direction: the negative one has a steeper slope (60 N s/m) above the dip
            slope = s2 if sgn > 0 else 60.0
            f = float(stribeck_curve([sgn * v], fc, fs, vs, 0.0, k)[0]) + slope * sgn * v + load
            a = 0.01 * j  # a window's mean acceleration is taken out with the mass
            pts.append(StribeckPoint(sgn * v, f + m * a, 1.5, 0.03, 0.02, a, 300))
    (common, ci), pos, neg = sigma2_from_steady(pts, m, fc, fs, vs, k)
    assert pos.value == pytest.approx(40.0, rel=1e-6) and neg.value == pytest.approx(60.0, rel=1e-6)
    assert 40.0 < common < 60.0 and ci > 0
    # a symmetric curve: the whole of it from the windows, starting away from the truth
    sym = [StribeckPoint(p.velocity_m_per_s, float(stribeck_curve([p.velocity_m_per_s], fc, fs, vs, s2, k)[0]) + load
                         + m * p.accel_m_per_s2, 1.5, 0.03, 0.02, p.accel_m_per_s2, 300) for p in pts]
    got = steady_curve_fit(sym, [m, 300.0, 100.0, 8e-3, 10.0, 0.0, 0.0, 0.0, 1.1])
    assert got is not None
    vals = got[0]
    assert vals == pytest.approx([fc, fs - fc, vs, s2, load, k], rel=1e-4, abs=1e-3)
    # windows that never see the dip (all above 3 vs) leave Fs and vs free: refused
    high = [p for p in sym if abs(p.velocity_m_per_s) >= 2e-2]
    assert steady_curve_fit(high, [m, 300.0, 100.0, 8e-3, 10.0, 0.0, 0.0, 0.0, 1.1]) is None


# --- the breakaway experiment ----------------------------------------------------------------

def test_the_default_plan_has_breakaway_ramps_both_ways_at_two_rates_within_the_limits():
    plan = build_plan()
    ramps = [s for e in plan.experiments for s in e.segments if s.kind == "breakaway"]
    assert {math.copysign(1.0, s.value) for s in ramps} == {1.0, -1.0}
    assert len({round(s.duration_s, 6) for s in ramps}) >= 2  # two force rates
    for sign in (1.0, -1.0):  # each rate in both directions
        assert len({round(s.duration_s, 6) for s in ramps if s.value * sign > 0}) >= 2
    assert plan.duration_s <= 60.0
    lo, hi = plan.stroke_used_m()
    assert max(-lo, hi) <= 0.05
    # the return to the start stays last
    assert plan.experiments[-1].name.startswith("return")


def test_levels_from_breakaway_solve_the_four_equations():
    from ehs_hil.identify.fit import levels_from_breakaway

    for fc, fs, k, load in ((300.0, 420.0, 0.8, 12.0), (150.0, 170.0, 1.0, -40.0), (800.0, 1500.0, 1.3, 0.0)):
        h = (load + fc, load - k * fc)
        got = levels_from_breakaway(h, load + fs, load - k * fs)
        assert got == pytest.approx((fc, fs, k, load), rel=1e-9, abs=1e-9)
    # Fs - Fc not resolved in a direction: no answer (the whole-run fit's levels stand)
    assert levels_from_breakaway((300.0, -300.0), 301.0, -340.0) is None


# a low-vs axis (the case the ramps are for: every speed window below 2 vs stick-slips),
# seals 15 % weaker one way, bristles damped as the random plants' (0.25), 5 kPa pressure noise
LOW_VS = SystemParams().replace(friction__sigma0_n_per_m=4e6, friction__coulomb_n=300.0, friction__static_n=480.0,
                                friction__stribeck_velocity_m_per_s=2.5e-3, friction__sigma2_ns_per_m=40.0,
                                friction__sigma1_ns_per_m=2 * 0.25 * math.sqrt(4e6 * 60.0),
                                friction__negative_direction_factor=0.85, cylinder__mass_kg=60.0,
                                valve__spool_time_constant_s=1e-3, sensors__pressure_noise_std_pa=5000.0,
                                sensors__pressure_quantum_pa=125.0, sensors__position_quantum_m=1e-9)


def test_the_breakaway_ramps_give_fs_per_direction_on_a_known_plant():
    """On a plant with known Fs (480 N, 0.85 of it the other way) the ramps broke away both
    ways at both rates, every peak lies below Fs (the bristles yield before they reach
    Fs / sigma0, more so at the faster rate here: sigma0 vs = 1e4 N/s), and the fit of the
    ramps, which carries that rate effect, gives Fs within 3 % in each direction, and with
    the fast sliding the direction factor and Fc."""
    start = SystemParams()
    rec = run_in_process(LOW_VS, start, build_plan(SHORT))
    assert rec.aborted is None
    fit = fit_identification(rec, start, delay_s=0.0)
    f = fit.friction
    bk = f.breakaway
    assert bk is not None and f.static_from_breakaway and bk.method == "lugre"
    fs, k = LOW_VS.friction.static_n, LOW_VS.friction.negative_direction_factor
    assert len(bk.peaks) == 4
    for d, fs_dir in ((1.0, fs), (-1.0, k * fs)):
        group = sorted((p for p in bk.peaks if p.direction == d), key=lambda p: p.rate_n_per_s)
        assert len(group) == 2 and group[1].rate_n_per_s > 1.2 * group[0].rate_n_per_s
        assert group[1].force_n < group[0].force_n < fs_dir
    assert bk.static_pos.value == pytest.approx(fs, rel=0.03)
    assert bk.static_neg.value == pytest.approx(k * fs, rel=0.03)
    assert f.static_n.value == pytest.approx(fs, rel=0.03)
    assert f.negative_direction_factor.value == pytest.approx(k, rel=0.03)
    assert f.coulomb_n.value == pytest.approx(LOW_VS.friction.coulomb_n, rel=0.03)


# --- what the file writes where a fit is not trusted (docs/identify.md, "The closed loop") --

def _with(fit, friction=None, valve=None):
    import dataclasses

    return dataclasses.replace(fit, friction=dataclasses.replace(fit.friction, **(friction or {})),
                               valve=dataclasses.replace(fit.valve, **(valve or {})))


def test_an_untrusted_sigma1_is_written_from_the_damping_ratio_at_the_files_sigma0_and_mass(short_fit):
    from ehs_hil.identify.fit import Estimate
    from ehs_hil.identify.output import SIGMA1_DEFAULT_DAMPING_RATIO, identified_params

    _, fit = short_fit
    start = SystemParams()
    # set 1 plant 0's fit: sigma1 at its bound 0 with a wide interval, sigma0 and mass trusted
    bad = _with(fit, friction={"sigma1_ns_per_m": Estimate(1.9e-5, 0.55), "sigma0_n_per_m": Estimate(8.8e7, 1.2e7),
                               "mass_kg": Estimate(87.0, 2.0)})
    params, notes, _ = identified_params(bad, start)
    want = 2.0 * SIGMA1_DEFAULT_DAMPING_RATIO * math.sqrt(8.8e7 * 87.0)
    assert params.friction.sigma1_ns_per_m == pytest.approx(want)
    assert params.friction.sigma1_ns_per_m > 20 * start.friction.sigma1_ns_per_m  # not the paper's 759.3
    note = notes[("friction", "sigma1_ns_per_m")]
    assert note.startswith("default: not identified") and "damping ratio" in note
    text = params_toml(bad, start)
    assert load_params_text(text).friction.sigma1_ns_per_m == pytest.approx(want)
    # an untrusted mass: the start mass goes into the ratio
    bad_m = _with(bad, friction={"mass_kg": Estimate(87.0, 50.0)})
    p2, _, _ = identified_params(bad_m, start)
    assert p2.cylinder.mass_kg == start.cylinder.mass_kg
    assert p2.friction.sigma1_ns_per_m == pytest.approx(2 * SIGMA1_DEFAULT_DAMPING_RATIO * math.sqrt(8.8e7 * 52.0))
    # nothing about the bristles or the mass trusted: the start parameters' sigma1 stands
    none = _with(bad, friction={"sigma0_n_per_m": Estimate(8.8e7, 9e7), "mass_kg": Estimate(87.0, 50.0)})
    p3, _, _ = identified_params(none, start)
    assert p3.friction.sigma1_ns_per_m == start.friction.sigma1_ns_per_m
    # a trusted sigma1 is written as fitted
    good = _with(bad, friction={"sigma1_ns_per_m": Estimate(6.0e4, 1e3)})
    p4, n4, _ = identified_params(good, start)
    assert p4.friction.sigma1_ns_per_m == pytest.approx(6.0e4) and n4[("friction", "sigma1_ns_per_m")].startswith("identified")


@pytest.mark.parametrize("tau, ci, written", [(0.479e-3, 0.282e-3, True),   # set 1 plant 10: wide, above 0
                                               (2.0e-3, 0.17e-3, True),     # tight
                                               (0.1e-3, 0.3e-3, False),     # wide, 0 within it: ideal valve
                                               (1.0e-3, 1.5e-3, False)])    # wide and 0 within it
def test_a_spool_lag_whose_interval_excludes_zero_is_written(short_fit, tau, ci, written):
    from ehs_hil.identify.fit import Estimate
    from ehs_hil.identify.output import identified_params

    _, fit = short_fit
    params, notes, _ = identified_params(_with(fit, valve={"spool_time_constant_s": Estimate(tau, ci)}), SystemParams())
    note = notes[("valve", "spool_time_constant_s")]
    if written:
        assert params.valve.spool_time_constant_s == pytest.approx(tau) and note.startswith("identified")
    else:
        assert params.valve.spool_time_constant_s == 0.0 and note.startswith("default")


def test_a_sigma1_at_its_bound_is_not_trusted_however_narrow_its_interval(short_fit):
    from ehs_hil.identify.fit import Estimate
    from ehs_hil.identify.output import SIGMA1_DEFAULT_DAMPING_RATIO, identified_params

    _, fit = short_fit
    # set 3 plant 6's fit: sigma1 0.01 +- 0.0034 N s/m (a damping ratio of 6e-8)
    bad = _with(fit, friction={"sigma1_ns_per_m": Estimate(0.01, 0.0034), "sigma0_n_per_m": Estimate(2.5e7, 1e5),
                               "mass_kg": Estimate(90.0, 0.5)})
    params, notes, _ = identified_params(bad, SystemParams())
    assert params.friction.sigma1_ns_per_m == pytest.approx(2 * SIGMA1_DEFAULT_DAMPING_RATIO * math.sqrt(2.5e7 * 90.0))
    assert notes[("friction", "sigma1_ns_per_m")].startswith("default: not identified")
