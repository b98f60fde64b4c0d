"""Identification of an axis: experiments over the bus, pure fits, a parameter file.

    plan = build_plan(IdentifyLimits(stroke_m=0.05))       # plan.py: what moves, how long, how far
    seq = ExperimentSequencer(start_params, plan)           # sequencer.py: a controller object
    ...  run it like any controller (ehs-hil identify, or run_in_process for tools)
    fit = fit_identification(seq.recording(), start_params) # fit.py: pure, no I/O
    text = params_toml(fit, start_params)                   # output.py

docs/identify.md describes the experiments, the fits and the safety rules.
"""
