#!/usr/bin/env python3
"""The figures of docs/canopen.md, in process (lock step, simulated clock); prints one JSON object.

    python3 tools/canopen_figures.py [--plants 6] [--seed 1]

- bus budget of the default axis (one 3-channel pressure module) and of the same axis with
  three separate pressure devices (INT32 values), with and without the SYNC counter byte;
- the compensated 1 mm step with the INT32 setpoint, for controller delay models
  d = 0, 0.5, 0.8, 0.95 (the link's), 0.99 periods (the synchronous RPDO acts one whole
  period after it is sent);
- the 0.01 mm/s ramp: INT32, INT16 with noise shaping, INT16 plain rounding, and the
  uncompensated controller (INT16 with shaping), RMS tracking error;
- the compensated step on --plants seeded random plants of tools/random_plants.py (the
  controller given each plant's parameters: matched), canopen link vs d = 0, and beside
  it `ehs_hil.simulation.simulate` with a 1 ms plant transport delay and the same
  controller model: the CANopen lock step is that loop, frame by frame.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ehs_hil import scenarios  # noqa: E402
from ehs_hil.links.canopen.axis import default_axis_path, eds_folder, parse_axis  # noqa: E402
from ehs_hil.links.canopen.budget import bus_budget  # noqa: E402
from ehs_hil.progress import Progress  # noqa: E402
from hil_testkit.canopen_inprocess import run_inprocess  # noqa: E402


def _metrics(session) -> dict:
    m = session.result()["metrics"]
    keep = ("settling_time_s", "overshoot_pct", "rms_tracking_error_m", "max_tracking_error_m")
    out = {k: (None if isinstance(m.get(k), float) and math.isnan(m[k]) else m.get(k)) for k in keep}
    out["phase"] = session.phase.value
    return out


def _axis_text(**repl) -> str:
    text = default_axis_path().read_text().replace('eds = "', f'eds = "{eds_folder()}/')
    for old, new in repl.items():
        text = text.replace(old, new)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plants", type=int, default=6)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="canopen-figures-"))
    module = parse_axis(_axis_text(), "module")
    separate_text = _axis_text().replace('name = "p2"\nnode_id = 3\nchannel = 2', 'name = "p2"\nnode_id = 4\nchannel = 1')
    separate_text = separate_text.replace('name = "ps"\nnode_id = 3\nchannel = 3', 'name = "ps"\nnode_id = 5\nchannel = 1')
    separate = parse_axis(separate_text.replace('object = "0x7130"', 'object = "0x9130"'), "separate")
    out = {"bus_load_pct": {
        "module_sync_counter": bus_budget(module).cyclic_load_pct,
        "module_sync_dlc0": bus_budget(module, sync_dlc=0).cyclic_load_pct,
        "separate_int32_sync_counter": bus_budget(separate).cyclic_load_pct,
        "separate_int32_sync_dlc0": bus_budget(separate, sync_dlc=0).cyclic_load_pct,
        "heartbeats_module": bus_budget(module).heartbeat_load_pct}}
    axis16 = tmp / "axis16.toml"
    axis16.write_text(_axis_text(**{'setpoint = "0x6308"': 'setpoint = "0x6300:01"'}))
    jobs = [("step_delay_model", f"{f:g}T", dict(controller_delay_s=f * 1e-3), "compensated", scenarios.step())
            for f in (0.0, 0.5, 0.8, 0.95, 0.99)]
    jobs += [("ramp", "int32_compensated", {}, "compensated", scenarios.ramp()),
             ("ramp", "int16_shaped_compensated", dict(axis=str(axis16)), "compensated", scenarios.ramp()),
             ("ramp", "int16_plain_compensated", dict(axis=str(axis16), noise_shaping=False), "compensated",
              scenarios.ramp()),
             ("ramp", "int16_shaped_uncompensated", dict(axis=str(axis16)), "uncompensated", scenarios.ramp())]
    spec = importlib.util.spec_from_file_location("random_plants", ROOT / "tools" / "random_plants.py")
    rp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rp)
    for i in range(args.plants):
        plant = rp.random_plant(args.seed, i)
        for label, kw in (("link_delay_model", {}), ("no_delay_model", dict(controller_delay_s=0.0))):
            jobs.append(("random_plants_step", f"plant_{i:02d}_{label}", dict(params=plant, **kw), "compensated",
                         scenarios.step()))
    sims = []
    for i in range(args.plants):
        sims.append((f"plant_{i:02d}", rp.random_plant(args.seed, i)))
    progress = Progress(len(jobs) + len(sims) + 1, "canopen figures", quiet=args.quiet)
    for group, name, kw, kind, scen in jobs:
        session, _ = run_inprocess(kind, scen, **kw)
        out.setdefault(group, {})[name] = _metrics(session)
        progress.advance()
    import dataclasses

    from ehs_hil.simulation import simulate

    for name, plant in [("default", None)] + sims:
        from ehs_hil.physics.params import SystemParams
        p = plant or SystemParams()
        p = dataclasses.replace(p, controller=dataclasses.replace(p.controller, command_delay_s=0.95e-3))
        m = simulate(scenarios.step(), "compensated", p, command_delay_s=1e-3).metrics
        out.setdefault("simulate_step_1ms_delay", {})[name] = {
            "settling_time_s": None if math.isnan(m["settling_time_s"]) else m["settling_time_s"],
            "overshoot_pct": m["overshoot_pct"]}
        progress.advance()
    progress.close()
    r = out["ramp"]
    r["int16_shaped_over_uncompensated"] = (r["int16_shaped_compensated"]["rms_tracking_error_m"]
                                            / r["int16_shaped_uncompensated"]["rms_tracking_error_m"])
    r["int16_plain_over_uncompensated"] = (r["int16_plain_compensated"]["rms_tracking_error_m"]
                                           / r["int16_shaped_uncompensated"]["rms_tracking_error_m"])
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
