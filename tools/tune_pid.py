#!/usr/bin/env python3
"""Grid search of the PID baseline's gains on the 1 mm step (batch mode), JSON out.

A cross-check of the parallel PID form without pressure feedback (pid_auto_tune = false):
the shortest 2 % settling time (ties: lower overshoot) with realistic sensors. The
registered baseline tunes itself per plant instead (controller.design_pid).

    python3 tools/tune_pid.py [--top 10]
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ehs_hil import scenarios  # noqa: E402
from ehs_hil.simulation import simulate_batch  # noqa: E402
from ehs_hil.metrics import json_safe  # noqa: E402
from ehs_hil.physics.params import SensorParams, SystemParams  # noqa: E402

KP_V_PER_M = (3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
KI_V_PER_M_S = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0)
KD_V_S_PER_M = (0.0, 0.005, 0.01, 0.02, 0.04)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--top", type=int, default=10, help="how many of the best gain sets to print")
    args = ap.parse_args()
    # pid_auto_tune off: the members' pid_* gains are used as given (design_pid would ignore them)
    base = SystemParams(sensors=SensorParams.realistic()).replace(controller__pid_auto_tune=False)
    grid = list(itertools.product(KP_V_PER_M, KI_V_PER_M_S, KD_V_S_PER_M))
    members = [base.replace(controller__pid_kp_v_per_m=kp, controller__pid_ki_v_per_m_s=ki, controller__pid_kd_v_s_per_m=kd) for kp, ki, kd in grid]
    t0 = time.perf_counter()
    res = simulate_batch(scenarios.step(duration_s=1.0), "pid", members, trace_fields=["position_m"])
    wall = time.perf_counter() - t0
    table = res["metrics_table"]
    rows = []
    for i, (kp, ki, kd) in enumerate(grid):
        ts = float(table["settling_time_s"][i])
        rows.append(
            {
                "kp_v_per_m": kp,
                "ki_v_per_m_s": ki,
                "kd_v_s_per_m": kd,
                "settling_time_s": ts,
                "overshoot_pct": float(table["overshoot_pct"][i]),
                "steady_state_error_m": float(table["steady_state_error_m"][i]),
            }
        )
    rows.sort(key=lambda r: (r["settling_time_s"] if math.isfinite(r["settling_time_s"]) else math.inf, r["overshoot_pct"]))
    with_integral = [r for r in rows if r["ki_v_per_m_s"] > 0]
    print(
        json.dumps(
            json_safe(
                {
                    "scenario": "1 mm step, 1 s record, realistic sensors, 1 kHz",
                    "members": len(grid),
                    "wall_s": round(wall, 3),
                    "best": rows[: args.top],
                    "best_with_integral_action": with_integral[:3],
                }
            ),
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
