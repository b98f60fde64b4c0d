"""Closed loop over link `canopen`, lock step, in process (session + link + virtual
devices wired frame by frame, no bus): the compensated 1 mm step with the INT32 setpoint
meets the existing link's bounds, and on the 0.01 mm/s ramp the INT16 setpoint with noise
shaping stays within 1/5 of the uncompensated RMS error (issue 10). The same over
processes and a bus: tests/test_canopen_bus.py."""
from __future__ import annotations

from pathlib import Path

import pytest

from ehs_hil import scenarios
from ehs_hil.links.canopen.axis import default_axis_path, eds_folder
from ehs_hil.session import Phase
from hil_testkit.canopen_inprocess import run_inprocess as _run


def run_inprocess(kind: str, scenario, options: dict | None = None, controller_delay_s: float | None = None):
    options = options or {}
    session, target = _run(kind, scenario, axis=options.get("axis"), noise_shaping=options.get("noise_shaping"),
                           controller_delay_s=controller_delay_s)
    assert session.phase is Phase.DONE, session.fault
    return session, target


def int16_axis(tmp_path: Path) -> str:
    text = default_axis_path().read_text().replace('setpoint = "0x6308"', 'setpoint = "0x6300:01"')
    text = text.replace('eds = "', f'eds = "{eds_folder()}/')
    path = tmp_path / "axis16.toml"
    path.write_text(text)
    return str(path)


def test_compensated_step_int32_meets_the_existing_links_bounds():
    session, target = run_inprocess("compensated", scenarios.step())
    m = session.result()["metrics"]
    assert m["settling_time_s"] <= 0.04 and m["overshoot_pct"] <= 8.0, m
    assert target.counters["sync_counter_gaps"] == 0 and session.link.pairer.incomplete == 0


def test_without_the_delay_model_the_step_overshoots():
    """The one-period delay is real: a controller that ignores it overshoots far beyond 8 %."""
    session, _ = run_inprocess("compensated", scenarios.step(), controller_delay_s=0.0)
    assert session.result()["metrics"]["overshoot_pct"] > 20.0


def test_ramp_int16_with_noise_shaping_within_a_fifth_of_uncompensated(tmp_path):
    axis16 = int16_axis(tmp_path)
    shaped, _ = run_inprocess("compensated", scenarios.ramp(), {"axis": axis16})
    uncomp, _ = run_inprocess("uncompensated", scenarios.ramp(), {"axis": axis16})
    rms_shaped = shaped.result()["metrics"]["rms_tracking_error_m"]
    rms_uncomp = uncomp.result()["metrics"]["rms_tracking_error_m"]
    assert shaped.result()["canopen"]["noise_shaping"] is True
    assert rms_shaped <= rms_uncomp / 5.0, (rms_shaped, rms_uncomp)
