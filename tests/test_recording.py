"""Recording (`--log`) across processes on udp_multicast: the logs hold every frame that
crossed the bus, counted independently by a third bus in this process, whether the run
ends normally, by SIGINT, or because its peer was SIGKILLed; the sidecar explains the log;
rotation loses nothing; python-can's and cantools' own tools read our logs, and ehs-hil
reads `python -m can.logger`'s.

Counting: udp_multicast delivers every frame to every member of the group, so the
observer sees the drive's frames (PositionFeedback, PressureFeedback, DriveStatus) and the
controller's (DriveCommand, ControllerDiag*); each node's receive filter keeps only the
other side's IDs. So per arbitration ID, a node's log must hold, in order and byte for
byte: as sent (tx) the observer's frames of its own IDs, as received (rx) the observer's
frames of the peer's IDs while it listened. Every test starts the observer first and the
controller before the drive, so nothing crosses the bus before both are listening.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

can = pytest.importorskip("can")

from ehs_hil.cli.main import main  # noqa: E402
from ehs_hil.logs.decode import decode_log
from ehs_hil.report.from_log import result_from_log  # noqa: E402
from ehs_hil.report.results import read_result  # noqa: E402
from ehs_hil.transport import open_bus  # noqa: E402
from test_bridge import CODEC, ID, ROOT, env, start_run, start_target, stop_process, unique_group  # noqa: E402
from test_logs import assert_cantools_decode_matches  # noqa: E402

DRIVE_IDS = {ID[n] for n in ("PositionFeedback", "PressureFeedback", "DriveStatus")}
CONTROLLER_IDS = {ID[n] for n in ("DriveCommand", "ControllerDiagTracking", "ControllerDiagObserver",
                                  "ControllerDiagAdaptation", "ControllerDiagTiming")}
NAME = {v: k for k, v in ID.items()}


class RawObserver:
    """A third node: every frame on the group, raw, with its kernel receive timestamp."""

    def __init__(self, **bus_kwargs) -> None:
        self.bus = open_bus(**bus_kwargs)
        try:  # a 4 MB socket buffer: the test process may stall while it starts processes
            sock = self.bus._multicast._socket
            sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 4 << 20)
        except (AttributeError, OSError):
            pass
        self.frames: list[tuple[float, int, bytes]] = []

    def poll(self, duration_s: float, until=None) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            msg = self.bus.recv(0.005)
            if msg is not None:
                self.frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))
            if until is not None and until():
                return

    def data(self, ids) -> dict[int, list[bytes]]:
        out: dict[int, list[bytes]] = {i: [] for i in ids}
        for _t, aid, data in self.frames:
            if aid in out:
                out[aid].append(data)
        return out

    def close(self) -> None:
        self.bus.shutdown()


def log_frames(path: Path) -> list[can.Message]:
    kwargs = {"relative_timestamp": False} if path.suffix == ".asc" else {}
    return list(can.LogReader(str(path), **kwargs))


def by_id(msgs, ids, rx: bool | None) -> dict[int, list[bytes]]:
    out: dict[int, list[bytes]] = {i: [] for i in ids}
    for m in msgs:
        if m.arbitration_id in out and (rx is None or m.is_rx == rx):
            out[m.arbitration_id].append(bytes(m.data))
    return out


def counts(d: dict[int, list[bytes]]) -> dict[str, int]:
    return {NAME[i]: len(v) for i, v in sorted(d.items())}


def sidecar(log: Path) -> dict:
    return json.loads(log.with_name(log.name + ".json").read_text())


def wait_for(path: Path, observer: RawObserver, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while not path.exists():
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else "process ended"
        assert time.monotonic() < end, f"{path} did not appear"
        observer.poll(0.02)


def drive_state(data: bytes):
    rec = CODEC.decode(ID["DriveStatus"], data).record
    return None if rec is None else rec.drive_state.name


def active_seen(observer: RawObserver):
    return lambda: any(aid == ID["DriveStatus"] and drive_state(d) == "ACTIVE" for _t, aid, d in observer.frames[-20:])


def assert_controller_log_complete(log: Path, observer: RawObserver, *, all_rx: bool) -> dict:
    """The controller's log against the observer (module docstring); returns its sidecar."""
    msgs = log_frames(log)
    side = sidecar(log)
    frames = side["log"]["frames"]
    assert side["log"]["complete"] is True
    assert frames["dropped"] == 0 and frames["write_errors"] == 0
    assert frames["written"] == frames["sent"] + frames["received"] == len(msgs)
    # sent: exactly what the observer saw of the controller's IDs, in order
    tx = by_id(msgs, CONTROLLER_IDS, rx=False)
    seen_tx = observer.data(CONTROLLER_IDS)
    assert counts(tx) == counts(seen_tx)
    assert tx == seen_tx
    # received: the drive's frames, in order, from the drive's first frame (the controller
    # listened before the drive started) to the last the controller read
    rx = by_id(msgs, DRIVE_IDS, rx=True)
    seen_rx = observer.data(DRIVE_IDS)
    for aid in DRIVE_IDS:
        assert rx[aid] == seen_rx[aid][:len(rx[aid])], NAME[aid]
        if all_rx:
            assert len(rx[aid]) == len(seen_rx[aid]), NAME[aid]
    if not all_rx:  # what the controller did not read came after its last logged frame
        last = max(m.timestamp for m in msgs)
        for aid in DRIVE_IDS:
            later = [t for t, a, _ in observer.frames if a == aid][len(rx[aid]):]
            assert all(t > last - 1e-3 for t in later), NAME[aid]
    assert side["rx_frames_before_start"] == 0
    print(f"{log.name}: {len(msgs)} frames = observer: tx {counts(tx)}, rx {counts(rx)}")
    return side


def assert_fault_exit_leaves_complete_logs(run, err: str, log: Path, observer: RawObserver,
                                           drive_log: Path | None) -> None:
    """A run its supervision stopped (exit 1, one FAULT line) left a complete, closed log
    with every frame that crossed the bus, and a sidecar saying `fault`; and the drive's
    log (closed by SIGTERM) is complete too, when there is one."""
    assert run.returncode == 1, err
    assert re.search(r"^ehs-hil run: FAULT (SENSOR_TIMEOUT|STATUS_TIMEOUT|MODE_MISMATCH|DRIVE_FAULT): ", err,
                     re.M), err
    side = assert_controller_log_complete(log, observer, all_rx=False)
    assert side["exit"]["status"] == "fault"
    if drive_log is not None:
        assert_drive_log_complete(drive_log, observer)
    print("the host stalled past the supervision before every attempt's event: the fault exit path, checked")


def assert_drive_log_complete(log: Path, observer: RawObserver) -> None:
    msgs = log_frames(log)
    side = sidecar(log)
    assert side["role"] == "target" and side["log"]["complete"] is True
    assert side["log"]["frames"]["written"] == len(msgs)
    assert by_id(msgs, DRIVE_IDS, rx=False) == observer.data(DRIVE_IDS)
    assert by_id(msgs, {ID["DriveCommand"]}, rx=True) == observer.data({ID["DriveCommand"]})


def report_works(log: Path, tmp_path: Path, capsys) -> None:
    rc = main(["report", str(log), "--out", str(tmp_path / f"report_{log.stem}"), "--no-plots"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "ours compensated (CAN)" in out


# --- SIGINT, peer killed ----------------------------------------------------------------


# A fixed transport-delay correction: the commands are then a function of the sensor
# frames alone, and the real-time log replays bit-exactly too (docs/logs.md, Replay).
FIXED_DELAY = ("--command-delay-s", "0.00025")


def replays_exactly(log: Path, capsys) -> None:
    rc = main(["replay", str(log)])
    out = capsys.readouterr().out
    assert rc == 0, out


def start_observed_run(tmp_path: Path, log_name: str, *run_args: str):
    group = unique_group()
    observer = RawObserver(channel=group)
    log = tmp_path / log_name
    run = start_run(["-c", group], tmp_path, "--scenario", "ramp", "--controller", "compensated",
                    "--connect-timeout-s", "30", "--log", str(log), *run_args)
    wait_for(log.with_name(log.name + ".json"), observer, run)  # bus open, recording
    return group, observer, run, log


def test_sigint_leaves_complete_logs_with_every_frame_that_crossed_the_bus(tmp_path_factory, capsys):
    # A scheduler stall on a loaded machine can fault the real-time run (its supervision,
    # safely) before the SIGINT this test is about: such an attempt is repeated, at most
    # three in all, and reported.
    for attempt in range(3):
        tmp_path = tmp_path_factory.mktemp(f"sigint{attempt}")
        group, observer, run, log = start_observed_run(tmp_path, "run.log", "--sensor-timeout-cycles", "50",
                                                        "--json", str(tmp_path / "run.json"), *FIXED_DELAY)
        target, tlog = start_target(["-c", group, "--command-timeout-s", "0.05", "--log",
                                     str(tmp_path / "drive.blf")], tmp_path)
        try:
            observer.poll(30.0, until=active_seen(observer))
            observer.poll(0.6)
            alive = run.poll() is None
            if alive:
                run.send_signal(signal.SIGINT)
                observer.poll(10.0, until=lambda: run.poll() is not None)
                observer.poll(0.1)
            target.send_signal(signal.SIGTERM)
            observer.poll(10.0, until=lambda: target.poll() is not None)
            observer.poll(0.1)
        finally:
            observer.close()
            stop_process(run)
            stop_process(target)
        err = run.stderr.read()
        # ended on its own by a supervision fault (safe), before or as the signal came
        faulted = run.returncode != 130 and re.search(r"^ehs-hil run: FAULT [A-Z_]+: ", err, re.M) is not None
        if alive and not faulted:
            break
        print(f"attempt {attempt}: the run ended before the SIGINT: {err.strip()}")
    if not (alive and not faulted):
        # a host that stalls past the supervision before every SIGINT: the run stopped by
        # its own FAULT each time. That exit path must close complete logs too.
        assert_fault_exit_leaves_complete_logs(run, err, log, observer, tmp_path / "drive.blf")
        return
    assert run.returncode == 130, err
    side = assert_controller_log_complete(log, observer, all_rx=False)
    assert side["exit"]["status"] == "stopped" and side["exit"]["stop_signal"] == "SIGINT"
    assert side["stop"]["signal"] == "SIGINT" and side["stop"]["at_frame"] > 0
    assert side["t0_sample_index"] == read_result(tmp_path / "run.json").extra["t0_sample_index"]
    assert_drive_log_complete(tmp_path / "drive.blf", observer)
    assert sidecar(tmp_path / "drive.blf")["exit"]["stopped_by"] == "SIGTERM"
    res = result_from_log(log)
    assert res.extra["ended_by"] == "command word" and res.extra["run_complete"] is False
    assert res.extra["log_complete"] is True
    report_works(log, tmp_path, capsys)
    replays_exactly(log, capsys)  # the stop applied where it came


def test_killed_peer_leaves_a_complete_controller_log(tmp_path_factory, capsys):
    """The drive is SIGKILLed mid-run: the controller faults (SENSOR_TIMEOUT) and its log
    has every frame; the drive's own log cannot be closed, and its sidecar says so. An
    attempt that a scheduler stall ended before the kill is repeated (at most three)."""
    for attempt in range(3):
        tmp_path = tmp_path_factory.mktemp(f"killed{attempt}")
        group, observer, run, log = start_observed_run(tmp_path, "run.blf", "--sensor-timeout-cycles", "20",
                                                        *FIXED_DELAY)
        target, _ = start_target(["-c", group, "--command-timeout-s", "0.05", "--log", str(tmp_path / "drive.log")],
                                 tmp_path)
        try:
            observer.poll(30.0, until=active_seen(observer))
            observer.poll(0.5)
            alive = run.poll() is None
            target.kill()
            target.wait()
            observer.poll(10.0, until=lambda: run.poll() is not None)
            observer.poll(0.1)
        finally:
            observer.close()
            stop_process(run)
            stop_process(target)
        err = run.stderr.read()
        if alive:
            break
        print(f"attempt {attempt}: the run ended before the kill: {err.strip()}")
    if not alive:  # the same fault path as the kill's, earlier: the controller's log is complete
        assert_fault_exit_leaves_complete_logs(run, err, log, observer, None)
        return
    assert run.returncode == 1 and "FAULT SENSOR_TIMEOUT" in err, err
    side = assert_controller_log_complete(log, observer, all_rx=True)
    assert side["exit"]["status"] == "fault" and side["exit"]["fault"]["kind"] == "SENSOR_TIMEOUT"
    # SIGKILL: no process can close its log; the sidecar still says "not closed"
    drive_side = sidecar(tmp_path / "drive.log")
    assert drive_side["log"]["complete"] is False and "exit" not in drive_side
    # ... but the text log was flushed while idle: all but its last half second is there
    drive_tx = [m for m in log_frames(tmp_path / "drive.log") if not m.is_rx]
    assert len(drive_tx) > 0.5 * sum(len(v) for v in observer.data(DRIVE_IDS).values())
    report_works(log, tmp_path, capsys)
    replays_exactly(log, capsys)  # the sensor timeout and its null command where they came


# --- a lock-step run recorded three ways: our two logs and python-can's can.logger -------


@pytest.fixture(scope="module")
def lockstep_logs(tmp_path_factory):
    """Lock-step step run on its own group *and port* (python-can's own udp_multicast bus,
    used by can.logger, hears every group on its port): can.logger -> .asc, the
    controller -> run.blf, the drive -> drive.log rotated at 20 kB."""
    tmp = tmp_path_factory.mktemp("lockstep")
    group = unique_group()
    port = 44000 + random.Random(os.getpid() ^ time.time_ns()).randrange(0, 10000)
    config = tmp / "bus.conf"
    config.write_text(f"[default]\ninterface = udp_multicast\nchannel = {group}\nport = {port}\n")
    bus = ["--bus-config", str(config)]
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "udp_multicast", "-c", group,
                               "--bus-kwargs", f"port={port}", "-f", str(tmp / "canlogger.asc")],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                              env={**env(), "PYTHONUNBUFFERED": "1"}, cwd=ROOT, text=True)
    try:
        assert "Connected to" in logger.stdout.readline() + logger.stdout.readline(), "can.logger did not start"
        run = start_run(bus, tmp, "--mode", "lockstep", "--scenario", "step", "--controller", "compensated",
                        "--log", str(tmp / "run.blf"), "--json", str(tmp / "run.json"), "-q")
        end = time.monotonic() + 30
        while not (tmp / "run.blf.json").exists():
            assert run.poll() is None and time.monotonic() < end, run.stderr.read()
            time.sleep(0.01)
        target, tlog = start_target(bus, tmp, "--mode", "lockstep", "--log", str(tmp / "drive.log"),
                                    "--log-max-bytes", "20000")
        try:
            assert run.wait(60) == 0, run.stderr.read()
        finally:
            stop_process(run)
            assert stop_process(target) == 0, tlog.read_text()
        time.sleep(0.2)
    finally:
        stop_process(logger, signal.SIGINT)
    assert logger.returncode == 0, logger.stdout.read()
    return tmp


def test_can_logger_log_decodes_and_reports_with_the_runs_metrics(lockstep_logs, capsys):
    tmp = lockstep_logs
    own = read_result(tmp / "run.json")
    theirs = result_from_log(tmp / "canlogger.asc", "step", "compensated", period_s=1e-3)
    assert theirs.extra["samples"] == own.extra["samples_run"] == 501
    assert theirs.extra["t0_sample_index"] == own.extra["t0_sample_index"]
    assert set(theirs.metrics) == set(own.metrics)
    for name, value in own.metrics.items():
        # everything is on the wire; the command at its 1e-8 V resolution
        assert theirs.metrics[name] == pytest.approx(value, rel=1e-9, abs=1e-8), name
    assert main(["decode", str(tmp / "canlogger.asc"), "-q"]) == 0
    rc = main(["report", str(tmp / "canlogger.asc"), "--scenario", "step", "--controller", "compensated",
               "--out", str(tmp / "report_canlogger"), "--no-plots"])
    assert rc == 0, capsys.readouterr().out
    # and the controller's own log gives the same
    ours = result_from_log(tmp / "run.blf")
    assert ours.metrics == theirs.metrics


def test_our_blf_reads_in_can_logconvert_and_cantools_decode(lockstep_logs):
    tmp = lockstep_logs
    blf = tmp / "run.blf"
    for out in ("converted.log", "converted.asc"):
        r = subprocess.run([sys.executable, "-m", "can.logconvert", str(blf), str(tmp / out)],
                           capture_output=True, text=True, env=env(), cwd=ROOT, timeout=60)
        assert r.returncode == 0, r.stderr
    ours = log_frames(blf)
    for out in ("converted.log", "converted.asc"):
        theirs = log_frames(tmp / out)
        assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in theirs] == \
            [(m.arbitration_id, bytes(m.data), m.is_rx) for m in ours]
        # relative times to the microsecond (an ASC header holds the start to the millisecond only)
        assert max(abs((a.timestamp - ours[0].timestamp) - (b.timestamp - theirs[0].timestamp))
                   for a, b in zip(ours, theirs)) < 2e-6
    # cantools decode of the candump log: every signal of every frame as ehs-hil decodes the BLF
    with (tmp / "converted.log").open() as fh:
        r = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", "--no-decode-choices",
                            str(ROOT / "dbc" / "ehs_hil.dbc")], stdin=fh, capture_output=True, text=True,
                           env=env(), cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr
    rows, checked = assert_cantools_decode_matches(r.stdout, decode_log(blf))
    assert sum(rows.values()) == len(ours) and rows["DriveCommand"] > 500
    print(f"cantools decode: {len(ours)} frames, {checked} signal values equal to ehs-hil decode")


def test_sidecar_says_what_the_log_is(lockstep_logs):
    tmp = lockstep_logs
    side = sidecar(tmp / "run.blf")
    res = read_result(tmp / "run.json")
    assert side["schema"] == "ehs-hil/log-sidecar/1" and side["role"] == "controller"
    assert side["scenario"] == res.scenario and side["controller"] == "compensated"
    assert side["period_s"] == 1e-3 and side["mode"] == "lockstep"
    assert side["params"]["controller"] == res.params["controller"]
    assert side["limits"]["rate_limit_v_per_s"] == 2e4
    assert set(side["versions"]) >= {"ehs-hil", "python", "python-can", "cantools", "numpy"}
    assert side["versions"]["python-can"] == can.__version__
    assert "udp_multicast" in side["bus"] and side["bus_config"]["config_file"].endswith("bus.conf")
    assert side["t0_sample_index"] == res.extra["t0_sample_index"]
    assert side["exit"]["status"] == "completed" and side["exit"]["exit_status"] == 0
    assert side["exit"]["fault"] is None and side["stop"] is None
    assert side["metrics"] == pytest.approx(res.metrics)
    assert side["log"]["complete"] is True and side["log"]["files"] == ["run.blf"]
    n = len(log_frames(tmp / "run.blf"))
    assert side["log"]["frames"]["written"] == n == side["log"]["frames"]["sent"] + side["log"]["frames"]["received"]
    assert side["created_utc"].endswith("Z") and side["log"]["closed_unix"] >= side["log"]["started_unix"]
    assert res.extra["log"]["sidecar"].endswith("run.blf.json") and res.extra["log"]["complete"] is True
    # what ehs_hil.logs reads from it
    assert decode_log(tmp / "run.blf").complete
    drive = sidecar(tmp / "drive.log")
    assert drive["role"] == "target" and drive["mode"] == "lockstep" and drive["exit"]["stopped_by"] == "SIGTERM"
    commands = sum(1 for m in log_frames(tmp / "run.blf") if m.arbitration_id == ID["DriveCommand"])
    assert drive["exit"]["commands_applied"] == commands and drive["exit"]["commands_rejected"] == 0


def test_rotation_splits_the_drives_log_and_loses_nothing(lockstep_logs):
    tmp = lockstep_logs
    side = sidecar(tmp / "drive.log")
    files = side["log"]["files"]
    assert len(files) >= 3 and files[-1] == "drive.log" and side["log"]["max_bytes"] == 20000
    assert all(f.startswith("drive_") and f.endswith(f"_#{i:03d}.log") for i, f in enumerate(files[:-1]))
    parts = [log_frames(tmp / f) for f in files]
    assert all(parts)
    for f in files[:-1]:  # python-can rolls over at the first frame past the limit
        assert 20000 <= (tmp / f).stat().st_size < 20000 + 200
    msgs = [m for part in parts for m in part]
    assert len(msgs) == side["log"]["frames"]["written"]
    # the parts are consecutive: in each direction the times only grow. (Not across both:
    # a received frame keeps its kernel arrival stamp, which on a loaded host can be older
    # than the stamp of a frame the drive sent before it got round to reading that one.)
    for rx in (False, True):
        times = [m.timestamp for m in msgs if m.is_rx is rx]
        assert times and times == sorted(times), "rx" if rx else "tx"
    # every frame the drive sent or received, as python-can's can.logger saw the bus
    logger = log_frames(tmp / "canlogger.asc")
    assert by_id(msgs, DRIVE_IDS, rx=False) == by_id(logger, DRIVE_IDS, rx=None)
    assert by_id(msgs, {ID["DriveCommand"]}, rx=True) == by_id(logger, {ID["DriveCommand"]}, rx=None)


# --- the recorder in process ------------------------------------------------------------


def _frames(n: int):
    from ehs_hil.protocol import DriveCommand, E2ESession

    e2e = E2ESession.controller(CODEC)
    for i in range(n):
        aid, data = e2e.encode(DriveCommand(7, i * 1e-3))
        yield can.Message(timestamp=1.7e9 + i * 1e-3, arbitration_id=aid, data=data, is_extended_id=False,
                          is_rx=bool(i % 2))


def test_recorder_errors_are_one_line(tmp_path):
    from ehs_hil.logs.recording import FrameRecorder, RecorderError

    cases = [(tmp_path / "x.xyz", {}, "use .log, .asc, .blf"), (tmp_path / "x.trc", {"max_bytes": 1000}, "cannot rotate"),
             (tmp_path / "x.log", {"max_bytes": -1}, "must be >= 0")]
    try:
        import asammdf  # noqa: F401
    except ImportError:
        cases.append((tmp_path / "x.mf4", {}, "pip install 'ehs-hil\\[mf4\\]'"))
    for path, kwargs, text in cases:
        with pytest.raises(RecorderError, match=text) as info:
            FrameRecorder(path, **kwargs)
        assert "\n" not in str(info.value)


@pytest.mark.parametrize("ext", ["log", "blf", "log.gz", "mf4"])
def test_recorder_writes_every_frame_and_completes_the_sidecar(tmp_path, ext):
    if ext == "mf4":
        pytest.importorskip("asammdf")
    from ehs_hil.logs.recording import FrameRecorder

    path = tmp_path / f"x.{ext}"
    rec = FrameRecorder(path, sidecar={"role": "controller", "mode": "lockstep"})
    started = sidecar(path)
    assert started["log"]["complete"] is False and started["mode"] == "lockstep"
    frames = list(_frames(300))
    for m in frames:
        rec.record(m)
    rec.close(final={"exit": {"status": "completed"}})
    rec.close()  # twice is fine
    back = list(can.LogReader(str(path)))
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in back] == \
        [(m.arbitration_id, bytes(m.data), m.is_rx) for m in frames]
    done = sidecar(path)
    assert done["log"]["complete"] is True and done["exit"]["status"] == "completed"
    assert done["log"]["frames"] == {"sent": 150, "received": 150, "written": 300, "dropped": 0, "write_errors": 0}
