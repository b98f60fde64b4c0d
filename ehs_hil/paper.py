"""What the seed paper claims, as data: the one place `report` and the plots take it from.

Cheng & Wang, "Analysis and Compensation for Friction in Electro-hydraulic Servo System",
CECNet 2011, Figures 1-4 (read off the figures and the text; the numbers are the paper's
"about" values). The paper's own parameter
list cannot reproduce them exactly, so the report shows them side by side with what our
plant and controller do, never as a target the code is tuned to.

PAPER_CLAIMS[scenario][controller][metric] is a number in the metric's SI unit (the names
of ehs_hil.metrics) or, where the paper is only qualitative, a string.
"""

from __future__ import annotations

PAPER_SOURCE = "Cheng & Wang, CECNet 2011, Figures 1-4"

PAPER_CLAIMS: dict[str, dict[str, dict[str, float | str]]] = {
    "step": {
        "uncompensated": {
            "settling_time_s": 0.18,  # Fig. 1: "settles in about 0.18 s"
            "overshoot_pct": 13.5,  # Fig. 1: "about 13.5 %"
            "rise_time_s": 0.02,  # Figs. 1-2: "about 0.02 s in both"
        },
        "compensated": {
            "settling_time_s": 0.04,  # Fig. 2
            "overshoot_pct": 8.0,  # Fig. 2
            "rise_time_s": 0.02,  # Figs. 1-2
        },
    },
    "ramp": {
        # 0.01 mm/s ramp; the paper gives no number, only the shape of Figures 3-4.
        "uncompensated": {"stick_slip_events": "stick-slip"},  # Fig. 3
        "compensated": {"stick_slip_events": "smooth"},  # Fig. 4
    },
}

PAPER_NOTES = {
    "step": "unit step (we read it as 1 mm); the paper does not say how it measures rise or settling time",
    "ramp": "0.01 mm/s ramp; qualitative only: stick-slip without compensation, smooth with it",
}


def paper_value(scenario: str, controller: str, metric: str) -> float | str | None:
    """The paper's claim for one metric, or None where the paper says nothing."""
    return PAPER_CLAIMS.get(scenario, {}).get(controller, {}).get(metric)
