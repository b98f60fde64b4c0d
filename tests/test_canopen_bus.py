"""Link `canopen` over a bus, two processes (`ehs-hil target --link canopen` and `ehs-hil
run --link canopen`, default axis file) in lock step over udp_multicast: the compensated
1 mm step with the INT32 setpoint within the existing link's bounds, bit for bit the
in-process loop; the target's candump log decodes with the generated DBC through plain
`cantools decode`. The same over SocketCAN vcan0 (marker `vcan`, tools/with-vcan0)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from test_bridge import ROOT, env, start_target, stop_process, unique_group


def test_lockstep_step_over_udp_multicast_and_the_log_decodes_with_the_generated_dbc(tmp_path):
    _lockstep_step_and_decode(tmp_path, ["-c", unique_group()])


@pytest.mark.vcan
def test_lockstep_step_over_vcan0_and_the_log_decodes_with_the_generated_dbc(tmp_path):
    """tools/with-vcan0 python3 -m pytest -m vcan tests/test_canopen_bus.py"""
    _lockstep_step_and_decode(tmp_path, ["-i", "socketcan", "-c", "vcan0"])


def _lockstep_step_and_decode(tmp_path, bus: list[str]) -> None:
    log = tmp_path / "target.log"  # candump -L format
    target, stderr = start_target([*bus, "--mode", "lockstep", "--link", "canopen", "--log", str(log)], tmp_path)
    try:
        run = subprocess.run([sys.executable, "-m", "ehs_hil", "run", *bus, "--mode", "lockstep", "--link",
                              "canopen", "--scenario", "step", "--controller", "compensated", "--json",
                              str(tmp_path / "run.json"), "--log", str(tmp_path / "run.log"), "-q"], capture_output=True, text=True, env=env(), cwd=ROOT,
                             timeout=120)
    finally:
        assert stop_process(target) == 0, stderr.read_text()
    result = json.loads((tmp_path / "run.json").read_text())
    m = result["metrics"]
    assert m["settling_time_s"] <= 0.04 and m["overshoot_pct"] <= 8.0, (m, run.stderr)
    # the quality verdict decides the exit status (3: poor quality, named on stderr)
    assert run.returncode == (0 if result["quality"]["ok"] else 3), run.stderr
    # deterministic lock step: the same numbers as the in-process loop
    from hil_testkit.canopen_inprocess import run_inprocess
    from ehs_hil import scenarios

    session, _ = run_inprocess("compensated", scenarios.step())
    assert session.result()["metrics"]["rms_tracking_error_m"] == pytest.approx(m["rms_tracking_error_m"], rel=1e-9)
    # the generated DBC decodes the candump log with plain cantools
    dbc = tmp_path / "axis.dbc"
    subprocess.run([sys.executable, "-m", "ehs_hil.links.canopen.dbcgen", "-o", str(dbc)], check=True, env=env(),
                   cwd=ROOT)
    text = "\n".join(log.read_text().splitlines()[:4000])
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", str(dbc)], input=text, capture_output=True,
                             text=True, timeout=120).stdout
    assert "EncoderTPDO1(" in decoded and "Position:" in decoded and "SYNC(" in decoded
    assert "ValveRPDO1(" in decoded and "StatusWord: 15" in decoded  # ACTIVE = 1111
    assert "Heartbeat_node1(" in decoded
    # `ehs-hil decode` reads the controller's CANopen log with the DBC generated from the
    # axis file its sidecar names: the same physical values as plain cantools with that DBC
    csv_path = tmp_path / "run.csv"
    dec = subprocess.run([sys.executable, "-m", "ehs_hil", "decode", str(tmp_path / "run.log"), "-o", str(csv_path)],
                         capture_output=True, text=True, env=env(), cwd=ROOT, timeout=120)
    assert dec.returncode == 0, dec.stderr
    import can
    import cantools
    import csv

    db = cantools.database.load_file(str(dbc))
    theirs = [db.decode_message(m.arbitration_id, m.data)["Position"] for m in can.LogReader(str(tmp_path / "run.log"))
              if m.arbitration_id == db.get_message_by_name("EncoderTPDO1").frame_id]
    with csv_path.open() as fh:
        ours = [float(r["EncoderTPDO1.Position"]) for r in csv.DictReader(fh) if r["message"] == "EncoderTPDO1"]
    assert len(ours) == len(theirs) > 400 and ours == pytest.approx(theirs, abs=1e-12)
    assert max(ours) - min(ours) == pytest.approx(1e-3, rel=0.1)  # the 1 mm step is in it

