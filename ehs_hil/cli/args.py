"""Argument groups shared by the subcommands (one definition each):

    add_session_arguments(p, ...)   --mode, --period-s, --params, and --link with each
                                    registered link's own options (run, target, demo, replay)
    link_choice(args, target=False) the chosen link and its options from the parsed arguments
"""

from __future__ import annotations

import argparse

from .main import CliError

__all__ = ["add_session_arguments", "link_choice", "loop_params", "MODES"]

MODES = ("realtime", "lockstep")


class _LinkAction(argparse.Action):
    """--link NAME; `--link list` prints the registered links of this side and exits 0."""

    def __init__(self, *args, target: bool = False, **kwargs) -> None:
        self.target = target
        super().__init__(*args, **kwargs)

    def __call__(self, parser, namespace, value, option_string=None) -> None:
        if value == "list":
            for name, text in _link_help(self.target).items():
                print(f"{name:10s} {text}")
            parser.exit(0)
        setattr(namespace, self.dest, value)


def _link_help(target: bool) -> dict[str, str]:
    from ..links import link_help

    if target:
        import sim_target.links  # noqa: F401  (composition point: registers the virtual drives)
    return link_help(target)


def _link_options(target: bool):
    from ..links import link_options

    if target:
        import sim_target.links  # noqa: F401
    return link_options(target)


def add_session_arguments(p: argparse.ArgumentParser, *, mode_default: str | None = "realtime",
                          mode_help: str = "timing mode (default realtime); the other side must use the same",
                          period_default: float | None = None,
                          period_help: str = "control period (default: the parameter file's [loop] period_s, "
                                             "0.001 = 1 kHz); the other side must use the same",
                          params_help: str = "parameter file (TOML), as for simulate",
                          params_metavar: str = "FILE.toml",
                          link: str | None = None) -> argparse._ArgumentGroup:
    """The session's arguments in one group; `link`: "controller" or "target" adds --link
    (default ehs, `--link list` lists) and the registered links' own options."""
    g = p.add_argument_group("session")
    g.add_argument("--mode", choices=MODES, default=mode_default, help=mode_help)
    g.add_argument("--period-s", type=float, default=period_default, metavar="S", help=period_help)
    g.add_argument("--params", metavar=params_metavar, help=params_help)
    if link is not None:
        from ..links import DEFAULT_LINK

        target = link == "target"
        g.add_argument("--link", action=_LinkAction, target=target, default=DEFAULT_LINK, metavar="NAME",
                       help=f"drive link (protocol), default {DEFAULT_LINK}; `--link list` lists them")
        seen: set[str] = set()
        for name, options in _link_options(target).items():
            for opt in options:
                if opt.flag in seen:
                    continue
                seen.add(opt.flag)
                g.add_argument(opt.flag, dest=f"link_opt_{opt.dest}", type=opt.type, default=None,
                               metavar=opt.metavar, help=f"link {name}: {opt.help}")
    return g


def loop_params(args: argparse.Namespace, params):
    """The parameter set with `--period-s` applied (given, it overrides the file's [loop]
    period_s); `args.period_s` becomes the period in force. One rule for every command."""
    from ..physics.params import check_period_s

    if getattr(args, "period_s", None) is not None:
        params = params.replace(loop__period_s=check_period_s(args.period_s))
    args.period_s = params.loop.period_s
    return params


def link_choice(args: argparse.Namespace, target: bool = False) -> tuple[str, dict]:
    """(link name, its options) from the parsed arguments; an option of another link is
    refused (one line, exit 2)."""
    from ..links import link_names

    name = getattr(args, "link", None) or "ehs"
    table = _link_options(target)
    names = list(table) if target else link_names()
    if name not in names:
        raise CliError(f"unknown link {name!r}: choose one of {', '.join(names)} (--link list)")
    mine = {opt.dest for opt in table.get(name, ())}
    options: dict = {}
    for other, opts in table.items():
        for opt in opts:
            value = getattr(args, f"link_opt_{opt.dest}", None)
            if value is None:
                continue
            if opt.dest not in mine:
                raise CliError(f"{opt.flag} is an option of link {other}, not of link {name}")
            options[opt.dest] = value
    return name, options


def adapt_to_link(tool: str, link, params, auto_delay: bool, command_delay_s: float | None):
    """`run` and `demo`: the controller's model as the link needs it (ehs_hil.links.params_for_link)
    and the link's startup warnings (what its configuration costs) on stderr.
    Returns (params, auto_delay): a link's fixed delay turns the delay measurement off."""
    import sys

    from ..links import params_for_link

    params, fixed = params_for_link(link, params, command_delay_given=command_delay_s is not None)
    for text in getattr(link, "startup_warnings", ()):
        print(f"ehs-hil {tool}: warning: {text}", file=sys.stderr)
    return params, (False if fixed else auto_delay)

