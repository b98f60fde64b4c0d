"""python-can's SocketCAN backend on a real vcan0.

These need a SocketCAN vcan0: run them as
    tools/with-vcan0 python3 -m pytest -q -m vcan tests/test_vcan_socketcan.py
(natively where the kernel has vcan, else inside a User-Mode Linux guest). Without
vcan0 they are skipped by tests/conftest.py.
"""

import os
import socket
import statistics
import struct
import subprocess
import sys
import textwrap
import time

import pytest

can = pytest.importorskip("can")

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
CAN_EFF_FLAG = 0x80000000


def open_bus(**kwargs):
    return can.Bus(interface="socketcan", channel=CHANNEL, **kwargs)


def recv_all(bus, timeout=0.2):
    """All frames that arrive until `timeout` passes without one."""
    frames = []
    while (msg := bus.recv(timeout=timeout)) is not None:
        frames.append(msg)
    return frames


def test_send_receive_between_two_buses():
    sent = [
        can.Message(arbitration_id=0x123, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDEF, data=b"\xde\xad\xbe\xef", is_extended_id=True),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x42, is_remote_frame=True, dlc=2, is_extended_id=False),
    ]
    with open_bus() as tx, open_bus() as rx:
        for msg in sent:
            tx.send(msg)
        got = recv_all(rx, timeout=1.0)
        # The sender does not see its own frames (receive_own_messages defaults to False).
        assert tx.recv(timeout=0.1) is None

    assert len(got) == len(sent)
    for want, msg in zip(sent, got):
        assert msg.channel == CHANNEL
        assert msg.arbitration_id == want.arbitration_id
        assert msg.is_extended_id == want.is_extended_id
        assert msg.is_remote_frame == want.is_remote_frame
        assert msg.dlc == want.dlc
        if not want.is_remote_frame:
            assert bytes(msg.data) == bytes(want.data)
        assert msg.timestamp > 0


def test_kernel_receive_filters():
    filters = [
        {"can_id": 0x120, "can_mask": 0x7F0, "extended": False},  # 0x120..0x12F, 11-bit only
        {"can_id": 0x18FF0000, "can_mask": 0x1FFF0000, "extended": True},
    ]
    with open_bus() as tx, open_bus(can_filters=filters) as rx:
        # python-can handed the filters to the kernel (CAN_RAW_FILTER), not to Python.
        assert rx._is_filtered
        raw = rx.socket.getsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, 8 * len(filters))
        assert struct.unpack(f"={2 * len(filters)}I", raw) == (
            0x120, 0x7F0 | CAN_EFF_FLAG,
            0x18FF0000 | CAN_EFF_FLAG, 0x1FFF0000 | CAN_EFF_FLAG,
        )

        ids = [
            (0x100, False), (0x123, False), (0x12F, False), (0x130, False),
            (0x123, True),  # same number, 29-bit: must not pass the 11-bit filter
            (0x18FF1234, True), (0x18FE1234, True),
        ]
        for arb, ext in ids:
            tx.send(can.Message(arbitration_id=arb, is_extended_id=ext, data=b"\x01"))

        # Read the socket itself, bypassing python-can: rejected frames never reach it.
        rx.socket.settimeout(0.5)
        seen = []
        while True:
            try:
                frame = rx.socket.recv(72)
            except socket.timeout:
                break
            (can_id,) = struct.unpack_from("=I", frame)
            seen.append((can_id & 0x1FFFFFFF, bool(can_id & CAN_EFF_FLAG)))
        assert seen == [(0x123, False), (0x12F, False), (0x18FF1234, True)]

        # Filters can be changed on an open bus.
        rx.set_filters([{"can_id": 0x130, "can_mask": 0x7FF, "extended": False}])
        for arb, ext in ids:
            tx.send(can.Message(arbitration_id=arb, is_extended_id=ext, data=b"\x02"))
        got = recv_all(rx, timeout=0.5)
        assert [(m.arbitration_id, m.is_extended_id) for m in got] == [(0x130, False)]


def test_send_periodic_uses_kernel_bcm():
    period = 0.01
    with open_bus() as tx, open_bus(can_filters=[{"can_id": 0x555, "can_mask": 0x7FF}]) as rx:
        task = tx.send_periodic(can.Message(arbitration_id=0x555, data=b"\xaa\x55",
                                            is_extended_id=False), period)
        try:
            assert type(task).__name__ == "CyclicSendTask"  # the SocketCAN BCM task
            first = rx.recv(timeout=2.0)
            assert first is not None
            deadline = time.monotonic() + 0.5
            frames = [first]
            while time.monotonic() < deadline:
                msg = rx.recv(timeout=0.5)
                if msg is not None:
                    frames.append(msg)
        finally:
            task.stop()
    assert all(bytes(m.data) == b"\xaa\x55" for m in frames)
    assert len(frames) >= 20  # about 50 expected in 0.5 s
    gaps = [b.timestamp - a.timestamp for a, b in zip(frames, frames[1:])]
    assert 0.5 * period < statistics.median(gaps) < 2 * period


def test_can_fd_frames():
    try:
        with open(f"/sys/class/net/{CHANNEL}/mtu") as f:
            mtu = int(f.read())
    except OSError:
        mtu = 0
    if mtu != 72:
        pytest.skip(f"{CHANNEL} has MTU {mtu}, not the CAN FD MTU 72")
    payload = bytes(range(64))
    with open_bus(fd=True) as tx, open_bus(fd=True) as rx:
        tx.send(can.Message(arbitration_id=0x321, data=payload, is_fd=True,
                            bitrate_switch=True, is_extended_id=False))
        msg = rx.recv(timeout=1.0)
    assert msg is not None and msg.is_fd and msg.bitrate_switch
    assert bytes(msg.data) == payload


PING, PONG, READY, STOP = 0x601, 0x602, 0x603, 0x604

ECHO_SCRIPT = textwrap.dedent(f"""
    import can
    only = lambda i: {{"can_id": i, "can_mask": 0x7FF, "extended": False}}
    with can.Bus(interface="socketcan", channel="{CHANNEL}",
                 can_filters=[only({PING}), only({STOP})]) as bus:
        bus.send(can.Message(arbitration_id={READY}, is_extended_id=False))
        while True:
            msg = bus.recv(timeout=60)
            if msg is None or msg.arbitration_id == {STOP}:
                break
            bus.send(can.Message(arbitration_id={PONG}, data=msg.data, is_extended_id=False))
""")


def test_two_process_ping_pong(record_property, capsys):
    n = 500
    only = lambda i: {"can_id": i, "can_mask": 0x7FF, "extended": False}  # noqa: E731
    with open_bus(can_filters=[only(PONG), only(READY)]) as bus:
        echo = subprocess.Popen([sys.executable, "-c", ECHO_SCRIPT])
        try:
            ready = bus.recv(timeout=60)
            assert ready is not None and ready.arbitration_id == READY, "echo process did not start"
            rtts = []
            for i in range(n):
                data = struct.pack("<IHH", i, 0xCAFE, i & 0xFFFF)
                t0 = time.perf_counter()
                bus.send(can.Message(arbitration_id=PING, data=data, is_extended_id=False))
                reply = bus.recv(timeout=5)
                rtts.append(time.perf_counter() - t0)
                assert reply is not None, f"no echo for ping {i}"
                assert reply.arbitration_id == PONG and bytes(reply.data) == data
            bus.send(can.Message(arbitration_id=STOP, is_extended_id=False))
            assert echo.wait(timeout=30) == 0
        finally:
            if echo.poll() is None:
                echo.kill()
                echo.wait()

    rtts.sort()
    us = lambda s: round(s * 1e6, 1)  # noqa: E731
    stats = {
        "n": n,
        "min_us": us(rtts[0]),
        "median_us": us(statistics.median(rtts)),
        "p99_us": us(rtts[int(0.99 * (n - 1))]),
        "max_us": us(rtts[-1]),
        "backend": os.environ.get("EHS_HIL_VCAN_BACKEND", "?"),
    }
    for key, value in stats.items():
        record_property(f"rtt_{key}", value)
    with capsys.disabled():
        print(f"\npython-can socketcan ping-pong over {CHANNEL} (2 processes): {stats}")
    assert statistics.median(rtts) < 0.1  # sanity only; tools/bench_vcan_roundtrip.py measures
