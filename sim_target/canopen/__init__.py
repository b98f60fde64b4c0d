"""Virtual CANopen devices around the one plant: a CiA 408 valve, a CiA 406 encoder and
CiA 404 pressure sensors (`sim_target.canopen.node.CanopenTargetNode`), registered as the
target side of link `canopen` by `make_canopen_target` (sim_target.links imports it)."""
from __future__ import annotations

__all__ = ["make_canopen_target", "AXIS_OPTION"]

from ehs_hil.links import LinkError, LinkOption, TargetConfig, register_target_link

AXIS_OPTION = LinkOption("--axis", "axis", "CANopen axis file (TOML), default: the shipped one (eds/axis.toml)",
                         "FILE.toml")


def make_canopen_target(params, config: TargetConfig):
    from ehs_hil.links.canopen.axis import AxisError, load_axis

    from .node import CanopenTargetNode

    try:
        axis = load_axis(config.options.get("axis"))
    except AxisError as exc:
        raise LinkError(str(exc)) from None
    if abs(axis.sync_period_s - config.period_s) > 1e-9:
        raise LinkError(f"{axis.path}: SYNC period {axis.sync_period_s:g} s, but --period-s {config.period_s:g}: "
                        f"one plant period per SYNC needs them equal")
    return CanopenTargetNode(params, axis, period_s=config.period_s, mode=config.mode)


register_target_link("canopen", make_canopen_target, options=(AXIS_OPTION,),
                     help="virtual CANopen axis: CiA 408 valve, CiA 406 encoder, CiA 404 pressures on one plant "
                          "(docs/canopen.md)")
