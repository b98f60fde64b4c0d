"""The sidecar writers build typed records (ehs_hil.logs.sidecar), serialised only when the
recorder writes the file: a written record -> JSON -> Sidecar.from_doc gives the same fields."""

from __future__ import annotations

import dataclasses
import json

from ehs_hil import scenarios
from ehs_hil.bridge.controller import log_sidecar, log_sidecar_final
from ehs_hil.logs.recording import FrameRecorder
from ehs_hil.logs.sidecar import (
    SIDECAR_SCHEMA,
    ControllerSidecarEnd,
    ControllerSidecarStart,
    SidecarEndError,
    SidecarHeader,
    TargetSidecarStart,
    read_sidecar,
    sidecar_path,
)
from ehs_hil.physics.params import SystemParams
from ehs_hil.protocol import Codec
from ehs_hil.session import ControllerSession, SessionLimits
from sim_target.node import DriveNode

CODEC = Codec()
T = 1e-3
BUS_KWARGS = {"interface": "virtual", "channel": "sidecar-test", "bitrate": None}
SHELL = {"rx_frames_before_start": 7, "stop": {"signal": "SIGTERM", "at_frame": 12}, "loop_max_gap_s": 0.0021}


def _as_written(value):
    """`value` as the recorder writes it (strict JSON: NaN and infinities as null)."""
    return json.loads(json.dumps(value), parse_constant=lambda _: None)


def _session(mode: str = "realtime") -> ControllerSession:
    return ControllerSession(SystemParams(), "compensated", scenarios.ramp(), T, mode, CODEC,
                             SessionLimits(sensor_timeout_cycles=5))


def test_controller_sidecar_record_round_trips_through_json(tmp_path):
    session = _session()
    start = log_sidecar(session, "virtual sidecar-test", BUS_KWARGS, "p.toml", auto_delay=True)
    assert isinstance(start, ControllerSidecarStart)
    end = log_sidecar_final(session, SHELL)
    assert isinstance(end, ControllerSidecarEnd)

    path = tmp_path / "run.log"
    rec = FrameRecorder(path, sidecar=start)
    rec.close(final=end)
    doc = json.loads(sidecar_path(path).read_text())
    side = read_sidecar(path)

    # the start: the same document as the record's, plus the recorder's log section
    assert doc["schema"] == SIDECAR_SCHEMA
    assert list(doc)[:5] == ["schema", "role", "created_utc", "versions", "argv"]
    assert side.role == "controller" == start.header.role
    assert side.created_utc == start.header.created_utc
    assert side.versions == dict(start.header.versions)
    assert doc["argv"] == list(start.header.argv)
    assert side.scenario == start.scenario == session.scenario.describe()
    assert side.controller == start.controller == "compensated"
    assert side.mode == start.mode == "realtime"
    assert side.period_s == start.period_s == T
    assert side.params == dict(start.params) == session.params.to_dict()
    assert side.limits == dict(start.limits) == dataclasses.asdict(session.limits)
    assert side.link == start.link["link"] == session.link.name
    for key, value in start.link.items():  # the link's describe() at the top level, as before
        assert doc[key] == value
    assert side.bus == "virtual sidecar-test"
    assert doc["bus_config"] == {"interface": "virtual", "channel": "sidecar-test"}  # None values dropped
    assert doc["params_file"] == "p.toml"
    assert side.auto_delay is True

    # the end: every field of the record, as read back
    assert side.t0_sample_index == end.t0_sample_index
    assert doc["start_position_m"] == end.start_position_m
    assert side.rx_frames_before_start == 7 == end.rx_frames_before_start
    assert side.stop == {"signal": "SIGTERM", "at_frame": 12} == end.stop
    assert doc["shell"] == {"rx_frames_before_start": 7, "loop_max_gap_s": 0.0021}  # stop is its own key
    assert doc["exit"] == _as_written(dict(end.exit))
    assert side.exit.status == end.exit["status"] and side.exit.samples_run == end.exit["samples_run"]
    for key in ("metrics", "timing", "e2e", "counters", "session"):
        assert doc[key] == _as_written(getattr(end, key)), key
    assert side.log.complete is True and side.log.frames_written == 0


def test_record_to_doc_equals_the_json_read_back():
    session = _session("lockstep")
    for record in (log_sidecar(session, "bus", BUS_KWARGS), log_sidecar_final(session, SHELL)):
        doc = record.to_doc()
        assert isinstance(doc, dict) and doc == record.to_doc()
        json.dumps(doc)  # nothing but JSON types in the record's document (TypeError otherwise)


def test_target_sidecar_record_round_trips_through_json(tmp_path):
    node = DriveNode(SystemParams(), T, "lockstep", CODEC)
    start = TargetSidecarStart(header=SidecarHeader.now("target"), node=node.describe(), bus="virtual x",
                               bus_config={"interface": "virtual"}, params_file=None)
    path = tmp_path / "drive.log"
    FrameRecorder(path, sidecar=start).close()
    doc = json.loads(sidecar_path(path).read_text())
    side = read_sidecar(path)
    assert side.role == "target" and side.link == "ehs" and side.mode == "lockstep" and side.period_s == T
    assert side.params == node.params.to_dict() and side.bus == "virtual x"
    assert doc["protocol"] == node.describe()["protocol"] and doc["params_file"] is None
    assert side.exit.status is None  # a target writes no exit section


def test_end_error_record_marks_the_exit_unknown(tmp_path):
    path = tmp_path / "run.log"
    rec = FrameRecorder(path, sidecar=log_sidecar(_session(), "bus", BUS_KWARGS))
    rec.close(final=SidecarEndError("KeyError: 'metrics'"))
    side = read_sidecar(path)
    assert side.exit.status == "unknown" and side.doc["exit"]["error"] == "KeyError: 'metrics'"
