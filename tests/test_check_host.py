"""`ehs-hil check-host`, the start-up host check of `run`/`target` and host stalls named in
a fault (ehs_hil.hostcheck, ehs_hil.cli.check_host). The statistics and the verdicts run
on a made-up clock; only structure and consistency are asserted of real measurements."""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import pytest

from ehs_hil import hostcheck
from ehs_hil.cli.check_host import startup_check
from ehs_hil.hostcheck import default_timeouts
from ehs_hil.cli.main import CliError, main
from ehs_hil.hostcheck import StallTracker, judge, measure_ticks, stall_near, tick_stats

T = 1e-3
TIMEOUTS = {"sensor timeout": 3e-3, "command timeout": 5e-3}


class FakeHost:
    """A clock that advances 1 us per read; sleep(d) advances d plus the lateness the
    schedule gives for that moment (a stall)."""

    def __init__(self, late_s=lambda t: 0.0) -> None:
        self.t = 100.0
        self.late_s = late_s

    def clock(self) -> float:
        self.t += 1e-6
        return self.t

    def sleep(self, d: float) -> None:
        self.t += d + self.late_s(self.t - 100.0)


def measure(host: FakeHost, duration_s: float = 1.0, spin_s: float = 0.0):
    d, w = measure_ticks(T, duration_s, spin_s, clock=host.clock, sleep=host.sleep)
    return tick_stats(d, w, T, TIMEOUTS, duration_s)


def test_a_quiet_host_holds_period_and_timeouts():
    for spin in (0.0, 200e-6):
        stats = measure(FakeHost(), spin_s=spin)
        assert abs(stats.ticks - 1000) <= 1
        assert stats.lateness_max_us < 10  # a few clock reads
        assert stats.gap_max_us < 1.02 * T * 1e6 and stats.skipped_ticks == 0
        assert stats.gaps_over_us == {"sensor timeout": 0, "command timeout": 0}
        v = judge(stats, TIMEOUTS)
        assert v.level == "ok" and v.period_held and all(v.timeouts_held.values())
        assert "holds the period" in v.lines[-1]


def test_one_17_ms_stall_trips_both_timeouts_and_is_located():
    stalled = []

    def late(t):
        if 0.5 <= t and not stalled:
            stalled.append(t)
            return 17e-3
        return 0.0

    stats = measure(FakeHost(late))
    assert 17e3 < stats.gap_max_us < 19e3
    assert abs(stats.gap_max_at_s - 0.518) < 2e-3
    assert stats.gaps_over_us == {"sensor timeout": 1, "command timeout": 1}
    assert 15 <= stats.skipped_ticks <= 18  # the deadlines that passed during the stall
    assert stats.lateness_max_us > 16e3 and stats.lateness_p99_us < 100  # one tick in a thousand
    v = judge(stats, TIMEOUTS)
    assert v.level == "marginal" and v.period_held
    assert v.timeouts_held == {"sensor timeout": False, "command timeout": False}
    assert any("sensor timeout" in ln and "cannot be held" in ln for ln in v.lines)


def test_every_wake_up_a_period_late_cannot_hold_the_period():
    stats = measure(FakeHost(lambda t: 1.5 * T))
    assert stats.lateness_p50_us > T * 1e6
    v = judge(stats, TIMEOUTS)
    assert v.level == "cannot" and not v.period_held
    assert "cannot hold the period" in v.lines[-1]


def test_percentiles_are_ordered_and_the_json_has_every_field():
    stats = measure(FakeHost(lambda t: 4e-4 if int(t * 1000) % 7 == 0 else 0.0))
    assert stats.lateness_p50_us <= stats.lateness_p99_us <= stats.lateness_p999_us <= stats.lateness_max_us
    d = stats.to_dict()
    json.dumps(d, allow_nan=False)
    for key in ("lateness_p50_us", "lateness_p99_us", "lateness_p999_us", "lateness_max_us", "gap_max_us",
                "gaps_over_us", "skipped_ticks", "ticks"):
        assert key in d


def test_bad_period_or_duration_is_refused():
    with pytest.raises(ValueError):
        measure_ticks(0.0, 1.0)
    with pytest.raises(ValueError):
        measure_ticks(T, float("nan"))


def test_stall_tracker_counts_only_the_time_beyond_the_wait_asked():
    tr = StallTracker(min_gap_s=1e-3, keep=3)
    # (time, wait asked next): waiting 3 ms for a frame that does not come is no stall;
    # a wait of 1 ms that took 18 ms is a 17 ms stall
    for t, wait in ((0.0, 1e-3), (0.001, 3e-3), (0.004, 1e-3), (0.022, 1e-3), (0.023, 0.0),
                    (0.5, 1e-3), (0.5035, 0.0)):
        tr.note(t, wait)
    assert [(e, round(g, 6)) for e, g in tr.gaps] == [(0.022, 0.017), (0.5, 0.477), (0.5035, 0.0025)]
    assert tr.max_gap_s == pytest.approx(0.477)
    tr2 = StallTracker(min_gap_s=1e-3, keep=1)
    for t in (0.0, 0.003, 0.006):
        tr2.note(t, 3e-3)
    assert tr2.gaps == [] and tr2.max_gap_s < 1e-9
    # the 17 ms stall overlaps a fault at 23 ms; a fault at 0.3 s lies inside the 477 ms one
    assert stall_near([(0.022, 0.017)], 0.023, 4e-3) == (0.022, 0.017)
    assert stall_near([(0.022, 0.017)], 0.2, 4e-3) is None
    assert stall_near(tr.gaps, 0.3, 4e-3)[1] == pytest.approx(0.477)


def _session(kind: str):
    from ehs_hil.session import Phase, SessionFault

    return SimpleNamespace(fault=SessionFault(kind, "no PositionFeedback for 3 cycles (3.1 ms)", Phase.RUNNING, 0.2),
                           sensor_timeout_s=3e-3, status_timeout_s=30e-3, period_s=1e-3)


def test_a_sensor_timeout_during_a_stall_of_this_process_is_named_a_host_stall():
    from ehs_hil.bridge.controller import name_host_stall

    s = _session("SENSOR_TIMEOUT")
    info = name_host_stall(s, {"fault_wall_s": 10.0, "loop_gaps": [[9.0, 0.004], [10.0, 0.017]], "loop_max_gap_s": 0.017})
    assert info["named_host_stall"] and info["loop_gap_s"] == 0.017
    assert info["text"].startswith("host stall of 17.0 ms") and "not the bus or the drive" in info["text"]
    # this loop ran on time: not a stall of this process, and the text says where the frames stopped
    info = name_host_stall(s, {"fault_wall_s": 10.0, "loop_gaps": [[5.0, 0.017]], "loop_max_gap_s": 0.017})
    assert not info["named_host_stall"] and not info["text"].startswith("host stall")
    assert "stopped at the sender" in info["text"]
    # a stall shorter than half the timeout is not the cause
    info = name_host_stall(s, {"fault_wall_s": 10.0, "loop_gaps": [[10.0, 0.0012]]})
    assert not info["named_host_stall"]
    # other faults are left alone
    assert name_host_stall(_session("E2E_CRC"), {"fault_wall_s": 10.0, "loop_gaps": [[10.0, 0.017]]}) is None


class _StallingBus:
    """recv: one 25 ms stall of this process, otherwise nothing (no drive)."""

    def __init__(self):
        self.calls = 0

    def recv(self, timeout=None):
        self.calls += 1
        if self.calls == 20:
            time.sleep(0.025)
        elif timeout:
            time.sleep(min(timeout, 1e-3))
        return None

    def send(self, msg):
        pass

    def fileno(self):
        return -1


def test_run_session_records_its_own_gaps_in_real_time():
    from ehs_hil import scenarios
    from ehs_hil.bridge.controller import run_session
    from ehs_hil.physics.params import SystemParams
    from ehs_hil.protocol import Codec
    from ehs_hil.session import ControllerSession, SessionLimits

    session = ControllerSession(SystemParams(), "compensated", scenarios.step(duration_s=0.1), T, "realtime", Codec(),
                                SessionLimits(connect_timeout_s=0.15))
    stats = run_session(session, _StallingBus())
    assert session.fault is not None and session.fault.kind == "CONNECT_TIMEOUT"
    # 25 ms in a recv asked to wait at most one period: at least 24 ms beyond the wait
    assert stats["loop_max_gap_s"] >= 0.024
    assert any(gap >= 0.024 for _end, gap in stats["loop_gaps"])
    assert "fault_wall_s" in stats


def _fake_check(level_late_s):
    def check(period_s, seconds, timeouts, spin_s):
        host = FakeHost(lambda t: level_late_s)
        d, w = measure_ticks(period_s, seconds, spin_s, clock=host.clock, sleep=host.sleep)
        stats = tick_stats(d, w, period_s, timeouts, seconds)
        return stats, judge(stats, timeouts)
    return check


def test_startup_check_refuses_a_host_that_cannot_hold_the_period(capsys):
    with pytest.raises(CliError, match="cannot be held.*--ignore-host-check"):
        startup_check("run", T, TIMEOUTS, 0.0, 0.2, ignore=False, check=_fake_check(1.5 * T))
    got = startup_check("run", T, TIMEOUTS, 0.0, 0.2, ignore=True, check=_fake_check(1.5 * T))
    assert got["level"] == "cannot"
    assert "warning: host check" in capsys.readouterr().err
    assert startup_check("run", T, TIMEOUTS, 0.0, 0.0, ignore=False) is None  # skipped
    assert startup_check("run", T, TIMEOUTS, 0.0, 0.2, ignore=False, check=_fake_check(0.0))["level"] == "ok"
    assert capsys.readouterr().err == ""  # a good host: silent


def test_run_realtime_refuses_before_anything_is_sent(monkeypatch, capsys):
    monkeypatch.setattr(hostcheck, "check", _fake_check(1.5 * T))
    opened = []
    import ehs_hil.cli.run as run_mod

    monkeypatch.setattr(run_mod, "execute_run", lambda *a, **k: opened.append(1))
    rc = main(["run", "--scenario", "step", "--controller", "pid", "--mode", "realtime", "--host-check-s", "0.1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and not opened
    assert len(err) == 1 and "host check" in err[0] and "--ignore-host-check" in err[0]


def test_target_realtime_refuses_before_the_bus_opens(monkeypatch, capsys):
    monkeypatch.setattr(hostcheck, "check", _fake_check(1.5 * T))
    import ehs_hil.bridge.target

    monkeypatch.setattr(ehs_hil.bridge.target, "run_target_node", lambda *a, **k: pytest.fail("the drive started"))
    rc = main(["target", "--mode", "realtime", "--host-check-s", "0.1"])
    assert rc == 2 and "host check" in capsys.readouterr().err


def test_check_host_command_json_structure(capsys):
    rc = main(["check-host", "--period-s", "0.002", "--seconds", "0.1", "--cpu", "all", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc in (0, 1) and (rc == 0) == (doc["level"] == "ok")
    assert doc["schema"] == "ehs-hil/check-host/1"
    assert set(doc["timeouts_s"]) == set(default_timeouts(0.002))
    import os

    assert [c["cpu"] for c in doc["configurations"]] == sorted(os.sched_getaffinity(0))
    for c in doc["configurations"]:
        s = c["stats"]
        assert s["lateness_p50_us"] <= s["lateness_p99_us"] <= s["lateness_p999_us"] <= s["lateness_max_us"]
        assert s["gap_max_us"] >= 0.5 * 2000  # at least about one period between ticks
        assert c["level"] == c["verdict"]["level"] in ("ok", "marginal", "cannot")


def test_check_host_text_and_bad_options(capsys):
    rc = main(["check-host", "--period-s", "0.002", "--seconds", "0.05"])
    out = capsys.readouterr().out
    assert rc in (0, 1) and "verdict:" in out and "wake-up lateness p50" in out
    for bad in (["--period-s", "0"], ["--period-s", "0.001", "--seconds", "-1"], ["--period-s", "0.001", "--cpu", "x"]):
        assert main(["check-host", *bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "error" in err[0]


def test_one_wake_up_in_fifty_a_period_late_is_marginal_not_cannot():
    stats = measure(FakeHost(lambda t: 1.2 * T if int(t * 1000) % 50 == 0 else 0.0))
    assert stats.lateness_p99_us >= T * 1e6 > stats.lateness_p50_us
    v = judge(stats, {"long timeout": 1.0})
    assert v.level == "marginal" and v.period_held and any("more than 1 %" in ln for ln in v.lines)



class _StallingDriveBus:
    """The virtual drive (DriveNode, real time) behind a bus in this process, ticking on
    the wall clock inside recv. Once the drive has been ACTIVE for `stall_after_s`, one
    recv freezes for `stall_s` (a host stall of both sides) and the drive wakes after
    this process, so the controller's supervision sees the gap first."""

    channel_info = "virtual drive in this process"
    # (a stall of both sides: frames stop, and this process itself is not running)

    def __init__(self, stall_after_s: float, stall_s: float) -> None:
        from sim_target.node import DriveNode

        # the drive's own supervision is not under test here: a generous command timeout
        self.node = DriveNode(None, T, "realtime", command_timeout_s=1.0)
        self.queue: list = []
        self.next_tick = None
        self.last_tick = None
        self.stall_after_s, self.stall_s = stall_after_s, stall_s
        self.active_since = None
        self.stalled = False

    def _push(self, frames, stamp=None):
        import can

        stamp = time.time() if stamp is None else stamp
        self.queue += [can.Message(arbitration_id=a, data=d, is_extended_id=False, timestamp=stamp)
                       for a, d in frames]

    def _tick(self):
        # Ticks on an exact schedule, stamped with their deadline (as a kernel timestamps a
        # frame when it arrives): a late recv of this loaded machine delays the frames but
        # not their times, so only the stall below trips the supervision.
        now = time.time()
        if self.next_tick is None:
            self.next_tick = now
        while now >= self.next_tick:
            self.last_tick = self.next_tick
            self._push(self.node.on_tick(self.next_tick), self.next_tick)
            self.next_tick += T

    def recv(self, timeout=None):
        end = time.time() + (timeout or 0.0)
        while True:
            self._tick()
            if self.queue:
                return self.queue.pop(0)
            if self.node.state.name == "ACTIVE" and self.active_since is None:
                self.active_since = time.time()
            if (not self.stalled and self.active_since is not None
                    and time.time() - self.active_since > self.stall_after_s):
                self.stalled = True
                time.sleep(self.stall_s)
                self.next_tick = time.time() + T  # the drive wakes after us
                return None
            now = time.time()
            if now >= end:
                return None
            time.sleep(min(end - now, max(0.0, self.next_tick - now), 2e-4))

    def send(self, msg):  # on the drive's clock: just after its last tick
        t = (self.last_tick if self.last_tick is not None else time.time()) + 1e-5
        self._push(self.node.on_frame(msg.arbitration_id, bytes(msg.data), t), t)

    def fileno(self):
        raise NotImplementedError

    def shutdown(self):
        pass


def test_a_sensor_timeout_in_a_host_stall_is_named_in_the_result(monkeypatch, tmp_path):
    """End to end through execute_run: a 25 ms stall of both sides during a real-time
    run faults SENSOR_TIMEOUT, and the result names the host stall as its cause."""
    import ehs_hil.transport as transport
    from ehs_hil import scenarios
    from ehs_hil.bridge.controller import execute_run
    from ehs_hil.physics.params import SystemParams
    from ehs_hil.protocol import Codec
    from ehs_hil.report.results import read_result
    from ehs_hil.session import ControllerSession, SessionLimits

    bus = _StallingDriveBus(stall_after_s=0.1, stall_s=0.025)
    monkeypatch.setattr(transport, "open_bus", lambda **kw: bus)
    session = ControllerSession(SystemParams(), "compensated", scenarios.step(duration_s=0.3), T, "realtime",
                                Codec(), SessionLimits(sensor_timeout_cycles=3, status_timeout_cycles=10))
    res = execute_run(session, SystemParams(), {}, json_path=tmp_path / "run.json", handle_signals=False)
    assert session.fault is not None, "the run completed: the stall did not trip the sensor timeout"
    # a stall of this machine before ours may end the run first; whichever it was, it is a timeout
    assert session.fault.kind in ("SENSOR_TIMEOUT", "STATUS_TIMEOUT"), session.fault.message
    stall = res.extra["host_stall"]
    assert stall["named_host_stall"] and stall["loop_gap_s"] >= 0.5 * stall["timeout_s"], stall
    assert res.extra["fault"]["cause"].startswith("host stall of")
    if bus.stalled and session.fault.kind == "SENSOR_TIMEOUT":
        assert stall["loop_gap_s"] >= 0.02  # ours: 25 ms in a wait asked for at most a period
    saved = read_result(tmp_path / "run.json")
    assert saved.extra["fault"]["cause"] == res.extra["fault"]["cause"]
    assert "host stall of" not in session.fault.message  # the fault's own text is unchanged


def test_without_a_stall_the_same_run_completes(monkeypatch, tmp_path):
    """The control for the test above: the in-process drive itself is sound."""
    import ehs_hil.transport as transport
    from ehs_hil import scenarios
    from ehs_hil.bridge.controller import execute_run
    from ehs_hil.physics.params import SystemParams
    from ehs_hil.protocol import Codec
    from ehs_hil.session import ControllerSession, SessionLimits

    for attempt in range(3):  # a stall of this machine is a legitimate timeout: retried, reported
        bus = _StallingDriveBus(stall_after_s=1e9, stall_s=0.0)
        monkeypatch.setattr(transport, "open_bus", lambda **kw: bus)
        session = ControllerSession(SystemParams(), "compensated", scenarios.step(duration_s=0.2), T, "realtime",
                                    Codec(), SessionLimits(sensor_timeout_cycles=20, status_timeout_cycles=10))
        res = execute_run(session, SystemParams(), {}, handle_signals=False)
        if session.completed:
            break
        print(f"attempt {attempt}: {session.fault.message}; {res.extra.get('host_stall')}")
    assert session.completed and "host_stall" not in res.extra
