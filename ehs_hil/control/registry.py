"""Controller registry: name -> factory and a one-line description.

Adding a controller is one module: define a class with the controller protocol
(`update(Measurement, setpoint_m) -> ControlOutput`, `reset(position_m)`,
`diagnostics() -> dict`) and register it:

    from ehs_hil.control.registry import register_controller

    @register_controller("mine", "what it is, in one line")
    def _make(params, period_s):
        return MyController(params, period_s)

`make_controller(name, params, period_s)` builds one; `controller_names()` lists them in
registration order; `describe_controllers()` gives (name, description) pairs (the CLI's
`--controller list`). The built-in controllers register in `ehs_hil.control.controller`, which
every user of the registry imports first.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

Factory = Callable[[Any, float], Any]


@dataclass(frozen=True)
class ControllerEntry:
    name: str
    description: str
    factory: Factory


_REGISTRY: dict[str, ControllerEntry] = {}


def register_controller(name: str, description: str) -> Callable[[Factory], Factory]:
    """Decorator: register `factory(params, period_s)` under `name` (unique)."""
    if not name or any(c.isspace() for c in name) or name == "list":
        raise ValueError(f"controller name must be a non-empty word other than 'list', got {name!r}")

    def deco(factory: Factory) -> Factory:
        if name in _REGISTRY and _REGISTRY[name].factory is not factory:
            raise ValueError(f"controller {name!r} is registered already")
        _REGISTRY[name] = ControllerEntry(name, description, factory)
        return factory

    return deco


def _ensure_builtins() -> None:
    from . import controller


def controller_names() -> tuple[str, ...]:
    _ensure_builtins()
    return tuple(_REGISTRY)


def describe_controllers() -> list[tuple[str, str]]:
    _ensure_builtins()
    return [(e.name, e.description) for e in _REGISTRY.values()]


def controller_entry(name: str) -> ControllerEntry:
    _ensure_builtins()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}: choose one of {', '.join(_REGISTRY)}") from None


def make_controller(name: str, params: Any, period_s: float) -> Any:
    return controller_entry(name).factory(params, period_s)
