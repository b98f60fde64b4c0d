"""The virtual drive in real time applies a command when it arrives (no retroactive effect)."""

import pytest

from ehs_hil.params import SystemParams
from ehs_hil.protocol import Codec, Command, DriveCommand, DriveState, E2ESession, control_word
from sim_target.node import DriveNode
from sim_target.plant import CylinderPlant

T = 1e-3


def _armed_node():
    node = DriveNode(SystemParams(), period_s=T, mode="realtime")
    ctl = E2ESession.controller(Codec())
    now = 0.0
    node.on_tick(now)
    for cmd in (Command.DISABLE, Command.DISABLE, Command.HOLD, Command.ENABLE_ACTIVE):
        node.on_frame(*ctl.encode(DriveCommand(control_word(cmd), 0.0)), now + 0.1 * T)
        now += T
        node.on_tick(now)
    assert node.state is DriveState.ACTIVE
    return node, ctl, now


@pytest.mark.parametrize("arrival_fraction", [0.0, 0.3, 0.75])
def test_command_acts_from_its_arrival_inside_the_period(arrival_fraction):
    node, ctl, now = _armed_node()
    reference = CylinderPlant(SystemParams())
    reference.set_state(node.plant.state)
    u = 0.05
    node.on_frame(*ctl.encode(DriveCommand(control_word(Command.ENABLE_ACTIVE), u)), now + arrival_fraction * T)
    node.on_tick(now + T)
    if arrival_fraction > 0:
        reference.step(0.0, arrival_fraction * T)
    reference.step(round(u / 1e-8) * 1e-8, (1 - arrival_fraction) * T)
    assert node.plant.state.position_m == pytest.approx(reference.state.position_m, rel=1e-9, abs=1e-15)
    assert node.plant.state.p1_pa == pytest.approx(reference.state.p1_pa, rel=1e-12)


def test_a_late_command_acts_only_in_the_next_period():
    node, ctl, now = _armed_node()
    start = node.plant.state
    node.on_tick(now + T)  # no command this period: the null setpoint is held, at rest
    assert node.plant.state.position_m == start.position_m
    before = node.plant.state.position_m
    node.on_frame(*ctl.encode(DriveCommand(control_word(Command.ENABLE_ACTIVE), 0.05)), now + 1.5 * T)
    assert node.plant.state.position_m == before  # nothing moved yet at the instant of arrival
    node.on_tick(now + 2 * T)
    assert node.plant.state.position_m > before
