"""The virtual CANopen devices judged by a third party: a plain `canopen.Network` /
`RemoteNode` master (the library's own SDO client, PDO and EMCY consumers, not our link)
over python-can's `virtual` interface reads the valve's identity, status and PDO mapping
and arms it through the CiA 408 state machine; RPDO timeout gives FAULT + EMCY."""
from __future__ import annotations

import threading
import time
import uuid

import can
import canopen
import pytest

from ehs_hil.links.canopen.axis import eds_folder, load_axis
from ehs_hil.links.canopen.cia408 import STATUS_PATTERN, State
from sim_target.canopen.node import EMCY_RPDO_TIMEOUT, CanopenTargetNode


class _Served:
    """The target node on a virtual bus, in a thread (the role of the target shell)."""

    def __init__(self, node: CanopenTargetNode, channel: str) -> None:
        self.node, self.stop = node, threading.Event()
        self.lock = threading.Lock()
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            msg = self.bus.recv(0.001)
            with self.lock:
                out = self.node.on_frame(msg.arbitration_id, bytes(msg.data), time.monotonic()) if msg else []
                out += self.node.on_tick(time.monotonic())
            for cid, data in out:
                self.bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.bus.shutdown()


@pytest.fixture
def bus_pair():
    channel = f"canopen-{uuid.uuid4().hex[:8]}"
    node = CanopenTargetNode(mode="lockstep")
    served = _Served(node, channel)
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    try:
        yield node, network
    finally:
        network.disconnect()
        served.close()


def test_an_independent_master_reads_and_arms_the_virtual_valve(bus_pair):
    target, network = bus_pair
    axis = load_axis()
    valve = network.add_node(axis.valve.node_id, str(eds_folder() / "ehs_valve_cia408.eds"))
    valve.sdo.RESPONSE_TIMEOUT = 1.0
    # identity and status by SDO, in PRE-OPERATIONAL, no master heartbeat needed
    assert valve.sdo[0x1000].raw & 0xFFFF == 408
    assert valve.sdo[0x6041].raw & 0xF == STATUS_PATTERN[State.INIT]
    assert valve.sdo[0x1008].raw.startswith("ehs-hil virtual servo valve")  # segmented upload
    # the PDO mapping, read by the library's PDO module (SDO uploads of 0x1400.. / 0x1600..)
    valve.rpdo.read()
    valve.tpdo.read()
    assert [v.index for v in valve.rpdo[1].map] == [0x6040, 0x6308]
    assert [(v.index, v.subindex) for v in valve.tpdo[1].map] == [(0x6041, 0), (0x6301, 1)]
    assert valve.tpdo[1].cob_id == 0x180 + axis.valve.node_id
    # arm through the CiA 408 state machine by SDO writes of the control word
    seen = []
    for word in (0b0001, 0b0011, 0b0111):
        valve.sdo[0x6040].raw = word
        seen.append(valve.sdo[0x6041].raw & 0xF)
    assert seen == [0b1001, 0b1011, 0b1111]
    assert target.valve_state is State.ACTIVE
    # operational: SYNC -> the TPDO carries the status word; the RPDO holds the valve
    valve.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    received = threading.Event()
    valve.tpdo[1].add_callback(lambda _m: received.set())
    network.sync.transmit(1)
    assert received.wait(2.0)
    assert valve.tpdo[1]["Status word"].raw & 0xF == 0b1111
    valve.rpdo[1]["Control word"].raw = 0b0111
    valve.rpdo[1]["Spool position setpoint 32 bit"].raw = 1 << 28  # 25 %
    valve.rpdo[1].transmit()
    time.sleep(0.05)
    network.sync.transmit(2)
    time.sleep(0.05)
    assert target.valve_output_v == pytest.approx(2.5)


def test_rpdo_timeout_faults_the_valve_with_an_emcy_the_library_decodes(bus_pair):
    target, network = bus_pair
    axis = load_axis()
    valve = network.add_node(axis.valve.node_id, str(eds_folder() / "ehs_valve_cia408.eds"))
    valve.sdo.RESPONSE_TIMEOUT = 1.0
    valve.sdo[0x1400][5].raw = 5  # ms
    valve.rpdo.read()
    valve.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    for word in (1, 3, 7):
        valve.rpdo[1]["Control word"].raw = word
        valve.rpdo[1].transmit()
        time.sleep(0.01)
        network.sync.transmit()
        time.sleep(0.01)
    assert target.valve_state is State.ACTIVE
    for _ in range(8):  # SYNC goes on, the RPDO has stopped: 8 periods > 5 ms
        network.sync.transmit()
        time.sleep(0.005)
    time.sleep(0.05)
    assert target.valve_state in (State.FAULT_REACTION, State.FAULT_HOLD)
    assert target.valve_output_v == 0.0
    assert [e.code for e in valve.emcy.log] == [EMCY_RPDO_TIMEOUT]
    assert valve.sdo[0x6041].raw & 0xF in (0b0111, 0b0011)
