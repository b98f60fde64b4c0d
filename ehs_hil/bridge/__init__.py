"""The bridge: the loops and process shells that put a pure core on a bus.

    shell.py       process pieces shared by controller and target: Stop (signals),
                   prepare_process (gc.freeze, switch interval), set_realtime_priority,
                   FrameSender (send, count errors, record)
    delay.py       TransportDelayEstimator (real time: the drive's delay reports)
    controller.py  run_session (the controller's read/update/write loop over any drive
                   link), execute_run (bus, recording, result files), the log sidecar
    target.py      run_target_node (the virtual drive's shell: fixed-rate real-time loop
                   or lock-step loop, recording, stats) for any `links.TargetNode`
    console.py     the console lines of a run (timing, link health)

Library code: it never imports `ehs_hil.cli` nor `sim_target`.
"""


class BridgeError(Exception):
    """A configuration the bridge refuses (bad input: the CLI prints one line, exit 2)."""
