"""Shared pytest configuration for ehs-hil."""

import functools
import os
import socket

import pytest

# --- SocketCAN vcan0 (tests marked @pytest.mark.vcan) ---------------------------------

VCAN_CHANNEL = "vcan0"
VCAN_SKIP_REASON = "no SocketCAN vcan0 here: run through tools/with-vcan0 (see README)"


@functools.lru_cache(maxsize=None)
def vcan0_available(channel: str = VCAN_CHANNEL) -> bool:
    """True when `channel` exists and a raw AF_CAN socket can be bound to it."""
    if not os.path.exists(f"/sys/class/net/{channel}"):
        return False
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((channel,))
    except (OSError, AttributeError):  # errno 97 on kernels without CAN; no AF_CAN off Linux
        return False
    return True


def pytest_runtest_setup(item):
    if item.get_closest_marker("vcan") is None or vcan0_available():
        return
    # Under tools/with-vcan0 a missing vcan0 is a failure, never a silent skip.
    if os.environ.get("EHS_HIL_REQUIRE_VCAN0") == "1":
        pytest.fail(f"{VCAN_CHANNEL} is not usable although tools/with-vcan0 set it up", pytrace=False)
    pytest.skip(VCAN_SKIP_REASON)


# --- opt-in suites: long fuzz and soak runs (deselected unless -m names them) -----------

OPT_IN_MARKERS = {
    "fuzz": "one million fuzzed frames through every receive path (opt in: pytest -m fuzz)",
    "soak": "bounded long real-time runs with light faults (opt in: pytest -m soak)",
    "realtime": "control bounds of 1 kHz real-time runs over udp_multicast: they hold only where the host "
                "keeps the timing (opt in: pytest -m realtime; .ci/run runs them with up to 3 attempts, reported)",
    "guest": "tools/with-vcan0 with a virtualenv under /tmp (opt in: pytest -m guest)",
    "wheel": "build the wheel, install it in a fresh venv, run simulate and demo from it (opt in: pytest -m wheel)",
}


def pytest_configure(config):
    for name, text in OPT_IN_MARKERS.items():
        config.addinivalue_line("markers", f"{name}: {text}")


def pytest_collection_modifyitems(config, items):
    expr = config.getoption("markexpr", "") or ""
    keep, drop = [], []
    for item in items:
        markers = [m for m in OPT_IN_MARKERS if item.get_closest_marker(m) is not None]
        (drop if markers and not any(m in expr for m in markers) else keep).append(item)
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep
