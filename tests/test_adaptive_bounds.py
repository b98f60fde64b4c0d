"""Adaptive-law protection: estimates and observer states stay inside their stated
projection bounds under faults and noise, and nothing integrates while the drive is not
ACTIVE.

Stated bounds (docs/controller.md, ControllerParams): sigma0^, sigma1^, beta^ in
[param_lower_factor, param_upper_factor] x nominal = [0.2, 5] x nominal, the bristle
observers |z0^|, |z1^| <= z_bound_factor * Fs / sigma0 = 3 * 450 / 1.2e5 = 11.25 mm. The
bounds here are computed from the parameters, not read from the controller.
"""

from __future__ import annotations

import logging
import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehs_hil import scenarios
from ehs_hil.control.controller import AdaptiveLuGreController, Measurement, PIDController
from ehs_hil.physics.params import SensorParams, SystemParams
from ehs_hil.protocol import SessionAnswer, Codec, DriveState, DriveStatus, E2ESession, PositionFeedback, PressureFeedback
from ehs_hil.session import ControllerSession, Phase
from hil_testkit.faultlab import run_lab

CODEC = Codec()
T = 1e-3
P = SystemParams()
F, C = P.friction, P.controller
NOMINAL = (F.sigma0_n_per_m, F.sigma1_ns_per_m, F.sigma1_ns_per_m + F.sigma2_ns_per_m)
# The robust law's projection box (ControllerParams.robust_lower/upper_factor).
LO = tuple(C.robust_lower_factor * n for n in NOMINAL)
HI = tuple(C.robust_upper_factor * n for n in NOMINAL)
Z_MAX = C.z_bound_factor * F.static_n / F.sigma0_n_per_m
PS_MAX = 32_767_875.0  # the wire's pressure range (P1, P2: 18 bits x 125 Pa)


@pytest.fixture(autouse=True)
def _quiet(caplog):
    caplog.set_level(logging.ERROR)


def assert_in_bounds(s0, s1, b, z0, z1, where=""):
    for value, lo, hi, name in zip((s0, s1, b), LO, HI, ("sigma0", "sigma1", "beta")):
        assert lo - 1e-9 * abs(lo) <= value <= hi + 1e-9 * abs(hi), f"{name} {value} outside [{lo}, {hi}] {where}"
    assert abs(z0) <= Z_MAX * (1 + 1e-12) and abs(z1) <= Z_MAX * (1 + 1e-12), (z0, z1, Z_MAX, where)


def test_the_stated_bounds():
    assert Z_MAX == pytest.approx(11.25e-3)
    assert LO[0] == pytest.approx(0.5 * 1.2e5) and HI[0] == pytest.approx(2 * 1.2e5)


def test_bounds_hold_under_adversarial_measurements():
    """20000 updates with everything a corrupted-but-CRC-valid stream could carry: position
    jumps over the whole soft-limit range, pressures anywhere in the wire's range (supply
    included), noise, random setpoint steps. The projection keeps every estimate in its box;
    the command stays finite and saturated."""
    rng = random.Random(5)
    ctl = AdaptiveLuGreController(P, T)
    x = 0.0
    reached = False
    for k in range(20_000):
        r = rng.random()
        if r < 0.01:
            x = rng.uniform(-0.09, 0.09)  # a jump
        else:
            x += rng.gauss(0.0, 2e-6)
        p1 = rng.choice((0.0, PS_MAX, rng.uniform(0.0, PS_MAX), 1e7 + rng.gauss(0, 5e4)))
        p2 = rng.choice((0.0, PS_MAX, rng.uniform(0.0, PS_MAX), 1e7 + rng.gauss(0, 5e4)))
        ps = rng.choice((21e6, rng.uniform(0.0, PS_MAX)))
        setpoint = rng.choice((0.0, 1e-3, -1e-3, rng.uniform(-0.05, 0.05)))
        out = ctl.update(Measurement(x, p1, p2, ps), setpoint)
        assert math.isfinite(out.command_v) and abs(out.command_v) <= P.valve.saturation_v
        assert math.isfinite(out.velocity_estimate_m_per_s)
        assert_in_bounds(ctl.sigma0_hat, ctl.sigma1_hat, ctl.beta_hat, ctl.z0_hat, ctl.z1_hat, f"at {k}")
        reached = reached or ctl.sigma0_hat in (LO[0], HI[0]) or Z_MAX in (abs(ctl.z0_hat), abs(ctl.z1_hat))
    # the box was reached at some point (the test exercises the projection, not just the
    # nominal region; the sigma-modification leaks the estimates back afterwards)
    assert reached


WIRE = st.tuples(st.floats(-0.09, 0.09), st.floats(0.0, PS_MAX), st.floats(0.0, PS_MAX), st.floats(0.0, PS_MAX),
                 st.floats(-0.05, 0.05))


@settings(max_examples=60, deadline=None)
@given(st.lists(WIRE, min_size=1, max_size=400))
def test_hypothesis_bounds_hold_for_any_wire_values(samples):
    ctl = AdaptiveLuGreController(P, T)
    for x, p1, p2, ps, sp in samples:
        out = ctl.update(Measurement(x, p1, p2, ps), sp)
        assert math.isfinite(out.command_v)
        assert_in_bounds(ctl.sigma0_hat, ctl.sigma1_hat, ctl.beta_hat, ctl.z0_hat, ctl.z1_hat)


@pytest.mark.parametrize("faults", [
    ["light"],
    ["drop:rate=0.05", "reorder:rate=0.02", "duplicate:rate=0.02", "delay:rate=0.05,delay_s=0.0004"],
    ["bitflip:rate=0.02,bits=3"],  # some 3-bit flips pass the CRC: corrupted values reach the law
], ids=["light", "loss-and-disorder", "undetectable-corruption"])
def test_bounds_hold_in_the_closed_loop_with_faults_and_sensor_noise(faults):
    params = SystemParams(sensors=SensorParams.realistic())
    run = run_lab(faults, params=params, seed=4, scenario=scenarios.step(duration_s=0.4))
    tr = run.session.trace()
    assert tr["time_s"].size > 50
    for i in range(tr["time_s"].size):
        assert_in_bounds(tr["sigma0_hat"][i], tr["sigma1_hat"][i], tr["beta_hat"][i], tr["z0_hat_m"][i],
                         tr["z1_hat_m"][i], f"sample {i}")


# --- nothing integrates while the drive is not ACTIVE ------------------------------------


class _Spy:
    def __init__(self, controller) -> None:
        self.calls = 0
        self.resets: list[float] = []
        real_update, real_reset = controller.update, controller.reset

        def update(*a, **k):
            self.calls += 1
            return real_update(*a, **k)

        def reset(x):
            self.resets.append(x)
            return real_reset(x)

        controller.update, controller.reset = update, reset


def _snap(obj) -> str:
    """Every attribute of an object (slotted or not), as text: the filters' internal state."""
    names = [s for cls in type(obj).__mro__ for s in getattr(cls, "__slots__", ())]
    values = {n: getattr(obj, n, None) for n in names}
    values.update(getattr(obj, "__dict__", {}))
    return repr(sorted((k, repr(v)) for k, v in values.items()))


def _state(ctl: AdaptiveLuGreController):
    return (ctl.z0_hat, ctl.z1_hat, ctl.sigma0_hat, ctl.sigma1_hat, ctl.beta_hat, _snap(ctl.prefilter),
            _snap(ctl.velocity), _snap(ctl._valve))


def _feed(session, drv, k, state, x, t):
    # a drive that opens the session the controller asks for (SessionRequest -> SessionAnswer)
    sid = session.session_id if session.session_answer is not None else 0
    frames = [drv.encode(DriveStatus(_word(state), 0, state, 0.0, 0, sid))] if k % 10 == 0 else []
    frames += [drv.encode(PositionFeedback(x, k % 65536)), drv.encode(PressureFeedback(1e7, 1e7, 2.1e7))]
    out = []
    for f in frames:
        out += session.on_frame(*f, t)
    out += session.on_tick(t)
    for aid, data in out:
        if aid == CODEC.frame_id("SessionRequest"):
            req = CODEC.decode(aid, data).record
            session.on_frame(*drv.encode(SessionAnswer(req.session_id, 0, 0, req.fingerprint, req.identity_kind)), t)
    return out


def _word(state):
    from ehs_hil.protocol import status_word

    return status_word(state, supervised=state is not DriveState.INIT)


@pytest.mark.parametrize("state", [DriveState.DISABLED, DriveState.HOLD, DriveState.FAULT])
def test_nothing_integrates_while_the_drive_is_not_active(state):
    """A drive that stays DISABLED, HOLD or FAULT with the piston 50 mm off: the session keeps
    arming (and gives up at its arm timeout); the controller's update is never called, so no
    observer, estimate or filter moves."""
    session = ControllerSession(P, "compensated", scenarios.step(), T, "realtime", CODEC)
    spy = _Spy(session.controller)
    before = _state(session.controller)
    drv = E2ESession.drive(CODEC)
    for k in range(3000):
        _feed(session, drv, k, state, 0.05, k * T)
        if session.finished:
            break
    assert spy.calls == 0 and spy.resets == []
    assert _state(session.controller) == before
    assert session.phase is Phase.FAULT and session.fault.kind in ("ARM_TIMEOUT", "DRIVE_FAULT")


def test_integrators_reset_on_entering_active_and_stop_when_the_drive_leaves_it():
    session = ControllerSession(P, "compensated", scenarios.step(), T, "realtime", CODEC)
    spy = _Spy(session.controller)
    drv = E2ESession.drive(CODEC)
    k = 0
    for state, n in ((DriveState.HOLD, 40), (DriveState.ACTIVE, 300)):
        for _ in range(n):
            _feed(session, drv, k, state, 0.02, k * T)
            k += 1
    assert session.phase is Phase.RUNNING
    assert spy.resets == [0.02]  # reset at the measured position when RUNNING began
    calls = spy.calls
    assert calls > 250
    fresh = AdaptiveLuGreController(P, T)
    fresh.reset(0.02)
    # the drive drops to HOLD: the session faults at once and never updates again
    for _ in range(200):
        _feed(session, drv, k, DriveState.HOLD, 0.02, k * T)
        k += 1
    assert session.fault.kind == "DRIVE_STATE" and spy.calls <= calls + 10  # until the status arrives
    frozen = spy.calls
    for _ in range(200):
        _feed(session, drv, k, DriveState.ACTIVE, 0.02, k * T)
        k += 1
    assert spy.calls == frozen  # a drive back in ACTIVE does not restart a terminal session


def test_pid_integral_is_frozen_while_saturated():
    params = P.replace(controller__pid_ki_v_per_m_s=50.0, controller__pid_kp_v_per_m=1000.0, controller__pid_auto_tune=False)
    pid = PIDController(params, T)
    pid.reset(0.0)
    frozen = None
    for _ in range(500):  # 80 mm of error (the piston does not move here): 80 V asked, 10 V given
        out = pid.update(Measurement(0.0, 1e7, 1e7), 0.08)
        if out.saturated:
            if frozen is None:
                frozen = pid._integral
            assert pid._integral == frozen
    assert frozen is not None and out.saturated
