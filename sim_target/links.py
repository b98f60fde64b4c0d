"""The target sides of the drive links (ehs_hil.links registry): importing this module
registers them. `ehs-hil target --link NAME` builds its virtual drive here."""

from __future__ import annotations

from ehs_hil.links import TargetConfig, register_target_link

__all__ = ["make_ehs_target"]


def make_ehs_target(params, config: TargetConfig):
    """Link `ehs`: the virtual drive of our DBC (sim_target.node.DriveNode)."""
    from ehs_hil.protocol import Codec

    from .node import DriveNode

    return DriveNode(params, config.period_s, config.mode, Codec(config.options.get("dbc")), config.command_timeout_s,
                     max_late_commands=config.max_late_commands, keep_plant_state=config.keep_plant_state)


register_target_link("ehs", make_ehs_target,
                     help="the ehs-hil DBC's virtual drive: plant + CiA 408-style state machine (docs/protocol.md)")
