"""`ehs-hil` entry point: assembles the subcommand modules, nothing else.

Each module in SUBCOMMANDS defines `register(subparsers)`, which adds its parser and sets
`func` (a callable taking the parsed args and returning an exit status). Errors a user can
fix (bad file, bad parameter, unknown interface) are raised as `CliError` or one of the
domain errors below and reported as one line on stderr with exit status 2; a fault at run
time returns its own non-zero status.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from .. import __version__

SUBCOMMANDS = ("simulate", "report", "target", "run", "demo", "decode", "plot", "replay", "faultbridge", "check_host",
               "identify")


class CliError(Exception):
    """A problem with the user's input: printed as one line, exit status 2."""


def _user_errors() -> tuple[type[BaseException], ...]:
    from ..logs.decode import LogError
    from ..physics.params import ParameterError
    from ..scenarios import ScenarioError

    errors: list[type[BaseException]] = [CliError, LogError, ParameterError, ScenarioError, FileNotFoundError,
                                         IsADirectoryError, PermissionError]
    try:
        from ..protocol import ProtocolError

        errors.append(ProtocolError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errors)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ehs-hil",
        description=(
            "Hardware-in-the-loop bridge over CAN for an electro-hydraulic servo axis: the "
            "dual-observer adaptive LuGre friction compensator (Cheng & Wang 2011), a virtual "
            "servo-valve drive, and tools for logs."
        ),
    )
    parser.add_argument("--version", action="version", version=f"ehs-hil {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f".{name}", __package__)
        except ModuleNotFoundError as exc:
            if exc.name == f"{__package__}.{name}":
                continue  # subcommand not built yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        status = int(args.func(args) or 0)
        sys.stdout.flush()  # a reader that left early shows here at the latest
        return status
    except BrokenPipeError:
        return _stdout_closed()
    except _user_errors() as exc:
        print(f"ehs-hil {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ehs-hil {args.command}: interrupted", file=sys.stderr)
        return 130


def _one_line(exc: BaseException) -> str:
    """The error's text on one line (some library messages span several)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def _stdout_closed() -> int:
    """stdout was closed by its reader (`ehs-hil decode ... | head`): not an error. Exit 0
    quietly, with stdout pointed at /dev/null so the interpreter's final flush cannot fail
    again (the recipe of Python's signal documentation, "Note on SIGPIPE")."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
