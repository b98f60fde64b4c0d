"""Who made a file and when: library versions and the UTC time stamp, written into result
files and log sidecars alike (so ehs_hil.logs and ehs_hil.report share them without one
importing the other)."""

from __future__ import annotations

import datetime as _dt
import platform

import numpy as np

from . import __version__


def library_versions() -> dict[str, str | None]:
    """Versions of what produced a result (None for a library that is not installed)."""
    from importlib import metadata

    def dist(name: str) -> str | None:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    return {
        "ehs-hil": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "python-can": dist("python-can"),
        "cantools": dist("cantools"),
    }


def utc_now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")
