"""Move/rest schedule of the compensated law for coarse encoders (docs/controller.md, change 22).

With an encoder so coarse that the velocity observer runs at most COARSE_OBSERVER_RATIO of its
nominal bandwidth (controller.coarse_velocity_observer: 1 um with the defaults), the law designed
for the true quantum (slow observer, change 17 and 19 paths) is quiet at rest but slow on steps;
the same law designed for a fine quantum (velocity_reference_quantum_m: the nominal observer
bandwidth) is fast on steps but turns the quantisation into 56-127 mV of command at rest.
`MoveRestController` holds both and runs

- the fine ("move") law while a step is under way: the reference faster than q w_v (w_v the
  coarse law's observer bandwidth: the speed the quantised readings resolve in one observer
  time constant) or the raw setpoint more than MOVE_BAND_QUANTA quanta from it, or while the
  error is beyond MOVE_BAND_QUANTA quanta (a disturbance);
- the coarse ("rest") law once the reference has stopped, the error has stayed within
  REST_BAND_QUANTA quanta and the readings within REST_STILL_QUANTA for REST_HOLD_PERIODS
  periods (or, still readings, REST_TIMEOUT_PERIODS after the reference stopped), and on ramps
  of the raw setpoint (the law before change 22 there). Between the two bands neither switches
  (hysteresis: 3 in, 25 out; plus the hold time).

Hand-over: the two laws share the prefilter, the valve-timing model and the spool lead; the
integral, the LuGre observers and estimates and the force estimate's state are copied, and the
observer's position. Starting a move the observer's velocity is copied and its disturbance
shifted by the force the two observers' inputs differ by (the same prediction), and the integral
is moved so the move law asks the force demand the rest law would have asked in that period
(bumpless in Fd; one trial update on a copy). Coming to rest the observer starts at rest
(v = 0, the disturbance balancing the held force; after a timeout with the error beyond the rest
band, this period's measured force) and the integral is moved so the rest law asks
the mean measured force of the hold (less the part of the friction feedforward beyond the Coulomb
force where the error has settled into the rest band, at most the force that moves a stuck axis
by the rest band on the model's presliding stiffness; an entry by the timeout holds the measured
force as it is): the move law's noisy demand is dropped on purpose.

Pure object, no I/O. Other encoders never get this wrapper (the registry builds it only where
coarse_velocity_observer holds), so their laws are bit for bit the ones before.
"""

from __future__ import annotations

import copy
import math
from typing import Any

from ..physics.params import SystemParams
from .filters import ramp_increment
from .controller import (OBSERVER_INTEGRAL_FRACTION, STUCK_WINDOW, AdaptiveLuGreController, ControlOutput,
                         Measurement)

REST_BAND_QUANTA = 3.0
MOVE_BAND_QUANTA = 25.0
REST_HOLD_PERIODS = 20
# ... and the readings moved at most REST_STILL_QUANTA quanta over the hold
REST_STILL_QUANTA = 1.0
# the rest design also once the reference has stopped this long (the error within the move band)
REST_TIMEOUT_PERIODS = 100
# a ramp of the raw setpoint (two equal increments): the rest design, for this long after
RAMP_HOLD_PERIODS = 20


def fine_params(params: SystemParams) -> SystemParams:
    """The parameters the move design is made for: the encoder's quantum lowered to
    velocity_reference_quantum_m (the coarsest quantum that keeps the nominal observer bandwidth)."""
    q = min(params.sensors.position_quantum_m, params.controller.velocity_reference_quantum_m)
    return params.replace(sensors__position_quantum_m=q)


def _observer_input_offset(c: AdaptiveLuGreController) -> float:
    """What c's velocity observer leaves out of the measured force Fg in its input (changes 17
    and 19), as of its last update: its input is Fg minus this."""
    if not c._obs_wo_i:
        return 0.0
    off = OBSERVER_INTEGRAL_FRACTION * (c.integral_n - c._i_latched)
    if c._obs_ff:
        off += c._ff_prev
    if c._stuck_c > 0.0 and c._stuck_f0 is not None:
        off += c._stuck_left
    return off


def _hand_over(src: AdaptiveLuGreController, dst: AdaptiveLuGreController, rest_force_n: float | None,
               observer_force_n: float | None = None) -> None:
    """Copy src's states into dst (both built for the same axis; prefilter, valve timing and
    spool lead are shared objects already). rest_force_n not None: dst takes over a resting axis
    held with that force, so its velocity observer starts at rest (v = 0, the disturbance
    balancing that force in its input, or observer_force_n where given)."""
    at_rest = rest_force_n is not None
    off_src = _observer_input_offset(src)
    for name in ("integral_n", "_u_prev", "_f_pred", "_fbias", "_kq_now", "_ff_prev", "last_output",
                 "z0_hat", "z1_hat", "sigma0_hat", "sigma1_hat", "beta_hat", "_vr_armed", "_vr_inside", "_vr_out"):
        setattr(dst, name, getattr(src, name))
    # change 17's latch: what the integral adds from here on; change 19's stuck regime: anew
    dst._i_latched = dst.integral_n
    dst._stuck_f0 = None
    dst._stuck_left = 0.0
    # at rest the readings have stayed within REST_BAND_QUANTA quanta for the hold time: the
    # stuck regime may start at once; moving: not until the window has refilled
    x_last = src.last_output.tracking_error_m + src.last_output.reference_m if src.last_output is not None else 0.0
    dst._xs = [x_last if at_rest else math.inf] * (STUCK_WINDOW + 1)
    dst._xi = 0
    # change 20's slow-ramp schedule starts anew on the main design
    if dst._slow_on:
        dst._apply_design(dst._design_main)
    dst._slow_on, dst._slow_hold, dst._sp1, dst._sp2 = False, 0, None, None
    vs, vt = src.velocity, dst.velocity
    off_dst = _observer_input_offset(dst)
    vt.x = vs.x
    if at_rest:
        fo = rest_force_n if observer_force_n is None else observer_force_n
        vt.v, vt.d = 0.0, -(fo - off_dst) / dst._m
    else:
        # the same prediction: F_src/m + d_src = F_dst/m + d_dst
        vt.v, vt.d = vs.v, vs.d + (off_dst - off_src) / dst._m


class MoveRestController:
    """The compensated law for a coarse encoder: the fine design while moving, the coarse one
    at rest, with a bumpless hand-over (module docstring)."""

    kind = "compensated"

    def __init__(self, params: SystemParams, period_s: float) -> None:
        self.params = params
        self.period_s = float(period_s)
        self.rest = AdaptiveLuGreController(params, period_s)
        self.move = AdaptiveLuGreController(fine_params(params), period_s)
        # one reference, one valve model, one spool lead (the move design's reference)
        self.rest.prefilter = self.move.prefilter
        self.rest._valve = self.move._valve
        self.rest._lead = self.move._lead
        q = params.sensors.position_quantum_m
        self._q = q
        self._v_rest = q * self.rest.design.velocity_rad_per_s
        self._rest_band = REST_BAND_QUANTA * q * (1.0 + 1e-9)
        self._move_band = MOVE_BAND_QUANTA * q
        self._still_band = REST_STILL_QUANTA * q * (1.0 + 1e-9)
        self.switches = 0
        self.reset(0.0)

    # the protocol ---------------------------------------------------------------------
    def reset(self, position_m: float) -> None:
        self.move.reset(position_m)
        self.rest.reset(position_m)
        self.active = self.rest  # the axis starts at rest
        self._inside = REST_HOLD_PERIODS
        self._stopped = REST_TIMEOUT_PERIODS
        self._fgs = [0.0] * REST_HOLD_PERIODS
        self._xs = [position_m] * REST_HOLD_PERIODS
        self._fgi = 0
        self._sp1 = self._sp2 = None
        self._ramp_hold = 0
        self._rest_entry = False
        self._in_band_entry = False
        self.last_output: ControlOutput | None = None

    def update(self, meas: Measurement, setpoint_m: float) -> ControlOutput:
        want = self._wanted(meas, setpoint_m)
        if want is not self.active:
            self._switch(want, meas, setpoint_m)
        out = self.active.update(meas, setpoint_m)
        self.last_output = out
        return out

    def diagnostics(self) -> dict[str, Any]:
        d = self.active.diagnostics()
        d.update(move_rest_design="move" if self.active is self.move else "rest", move_rest_switches=self.switches)
        return d

    def set_command_delay(self, delay_s: float) -> None:
        self.move.set_command_delay(delay_s)
        self.rest.set_command_delay(delay_s)

    def __getattr__(self, name: str) -> Any:
        # everything else (design, velocity, estimates, ...) is the active law's
        if name in ("active", "move", "rest"):
            raise AttributeError(name)
        return getattr(self.active, name)

    # the schedule ---------------------------------------------------------------------
    def _wanted(self, meas: Measurement, setpoint_m: float) -> AdaptiveLuGreController:
        pf = self.move.prefilter  # last period's reference
        sp1, sp2 = self._sp1, self._sp2
        if sp1 is not None and sp2 is not None:
            if ramp_increment(setpoint_m, sp1, sp2) != 0.0:
                self._ramp_hold = RAMP_HOLD_PERIODS  # the raw setpoint moves as a ramp
            elif self._ramp_hold > 0:
                self._ramp_hold -= 1
        self._sp2, self._sp1 = sp1, setpoint_m
        fg = self.move._ap * meas.p1_pa - self.move._ah * meas.p2_pa
        self._fgs[self._fgi] = fg
        self._xs[self._fgi] = meas.position_m
        self._fgi = (self._fgi + 1) % REST_HOLD_PERIODS
        self._rest_entry = False
        if self._ramp_hold > 0:
            self._inside = self._stopped = 0
            return self.rest  # ramps: the rest design (the law before change 22)
        e1 = meas.position_m - pf.xd
        if abs(pf.vd) > self._v_rest or abs(setpoint_m - pf.xd) > self._move_band or abs(e1) > self._move_band:
            self._inside = self._stopped = 0
            return self.move  # a step under way, or a disturbance
        self._stopped += 1
        self._inside = self._inside + 1 if abs(e1) <= self._rest_band else 0
        still = max(self._xs) - min(self._xs) <= self._still_band
        if self.active is self.rest:
            return self.rest  # between the bands: stay
        if (self._inside >= REST_HOLD_PERIODS or self._stopped >= REST_TIMEOUT_PERIODS) and still:
            self._rest_entry = self._stopped >= REST_HOLD_PERIODS
            self._in_band_entry = self._inside >= REST_HOLD_PERIODS
            return self.rest
        return self.move

    def _switch(self, new: AdaptiveLuGreController, meas: Measurement, setpoint_m: float) -> None:
        old = self.active
        if old.last_output is None:  # nothing computed yet: nothing to carry over
            self.active = new
            self.switches += 1
            return
        if new is self.rest and self._rest_entry:
            # at rest: the force the axis has been held with (the mean measured force over the
            # hold; the move design's demand carries its quantisation noise)
            rest = sum(self._fgs) / len(self._fgs)
            # ... less the part of the law's friction feedforward beyond the Coulomb level: held
            # above it, a stuck LuGre axis creeps (measured: 10 mm step on 1e8 / 600-900 N held at
            # -892 N walked 26 um and limit-cycled); the rest of the force (a load) is kept
            # -- only where the error has settled into the rest band: an entry by the timeout
            # (error between the bands, the axis maybe still creeping) holds the measured force
            # as it is (measured: random plant 79/1, Fs = 1.9 Fc, 4.2 ms spool, 1 um: the
            # friction part taken off kicked the axis 20-170 um back into the move law, a
            # 156 um, 0.5 V limit cycle; holding the force, 0.051 s / 1.2 %)
            # ... and at most the force that moves a stuck axis REST_BAND_QUANTA quanta on the
            # model's presliding stiffness sigma0 (the cut, a step in the held force, walked the
            # bristles of compliant seals out of the rest band: random plant 79/3, sigma0 7.2e6,
            # 86 N cut, the axis went 20 um out and stuck there, not settled; bounded, 0.031 s)
            if self._in_band_entry:
                rest -= self._friction_cut(old._ff_prev)
            target = rest
        else:
            target, rest = self._trial(old, meas, setpoint_m, 0.0).force_demand_n, None
        fo = None
        if rest is not None and not self._in_band_entry and \
                abs(meas.position_m - self.move.prefilter.xd) > self._rest_band:
            # an entry by the timeout with the error beyond the rest band: the observer balances
            # this period's measured force, not the mean of the hold (the law still asks the
            # mean). Balancing the mean, the difference (the move law's force noise, 20-40 N) made
            # the slow observer predict an acceleration of a still axis: random plant 84/1 read
            # -1 mm/s within 5 periods and the law pushed the axis 7 um further out. Balancing this
            # period's force: 82/1 0.171 -> 0.030 s, 88/1 not settled -> 0.044 s; 84/1 still ends
            # 22 um off (the rest law's creep, docs/controller.md change 22)
            fo = self._fgs[self._fgi - 1]
        _hand_over(old, new, rest, fo)
        self.active = new
        self.switches += 1
        # bumpless: move the integral so the new law asks the force the old one would have
        # (the force demand is linear in the integral: one trial)
        miss = self._trial(new, meas, setpoint_m, 0.0).force_demand_n - target
        lim = new._ilim
        new.integral_n = min(lim, max(-lim, new.integral_n - miss))
        new._i_latched = new.integral_n

    def _friction_cut(self, ff_n: float) -> float:
        """The force an entry from the rest band takes off the held force: the part of the friction
        feedforward ff_n beyond the Coulomb force, bounded by sigma0 REST_BAND_QUANTA q (the force
        that moves a stuck axis by the rest band on the model's presliding stiffness)."""
        fr = self.params.friction
        c = fr.coulomb_n
        cut = ff_n - min(c, max(-c, ff_n))
        b = fr.sigma0_n_per_m * self._rest_band
        return min(b, max(-b, cut))

    def _trial(self, c: AdaptiveLuGreController, meas: Measurement, setpoint_m: float, di: float) -> ControlOutput:
        """c's output for this sample with its integral moved by di, on a copy."""
        t = object.__new__(type(c))  # (AdaptiveLuGreController.__new__ takes the constructor's arguments)
        # what an update never changes is shared, not copied (parameters, designs, the friction
        # model, the prefilter's matrices and their cache): the copy costs a third
        pf = c.prefilter
        keep = (self.params, c.params, c.design, c._design_main, c._design_slow, c.friction, pf._cache, pf._ad,
                pf._bd, pf._a_last, pf._gain)
        t.__dict__.update(copy.deepcopy(c.__dict__, {id(o): o for o in keep}))
        if "update" in c.__dict__:  # the valve lands' wrapper is a closure over c: rebuild it on t
            val = c.params.valve
            t.update = t._with_valve_lands(type(t).update.__get__(t), val.null_offset_v, val.dead_band_v)
        t.integral_n += di
        t._i_latched += di
        return t.update(meas, setpoint_m)
