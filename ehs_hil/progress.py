"""Progress on long work: a one-line bar with elapsed and remaining time on a terminal.

A small helper of our own instead of tqdm: it is thirty lines, needs no dependency, and
does exactly the three things we want (quiet when stderr is not a terminal or the user
asked for -q, throttled redraws so a 1 kHz loop pays one time check per call, a final
line that stays). Library code may create one; only the shell decides `quiet`.

    with Progress(total=n, label="ramp compensated", quiet=args.quiet) as bar:
        for k in range(n):
            ...
            bar.update(k + 1)
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

_REDRAW_S = 0.2  # at most five redraws a second
_WIDTH = 24


def _clock(seconds: float) -> str:
    seconds = max(0, int(seconds + 0.5))
    minutes, s = divmod(seconds, 60)
    return f"{minutes}:{s:02d}"


class Progress:
    """Progress of `total` units of work (samples, frames, runs); `update(done)` sets the
    count reached. Draws nothing unless `stream` is a terminal and `quiet` is false."""

    def __init__(self, total: float, label: str = "", quiet: bool = False, stream: TextIO | None = None,
                 keep: bool = True) -> None:
        self.total = float(total) if total and total > 0 else 0.0
        self.label = label
        self.keep = keep  # False: close() erases the bar (a caller prints its own result line)
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.enabled = not quiet and bool(isatty and isatty())
        self.done = 0.0
        self._t0 = time.monotonic()
        self._next_draw = self._t0
        self._drawn = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, done: float) -> None:
        self.done = done
        if not self.enabled:
            return
        now = time.monotonic()
        if now >= self._next_draw:
            self._next_draw = now + _REDRAW_S
            self._draw(now)

    def advance(self, n: float = 1) -> None:
        self.update(self.done + n)

    def _draw(self, now: float) -> None:
        elapsed = now - self._t0
        if self.total:
            frac = min(1.0, max(0.0, self.done / self.total))
            filled = int(frac * _WIDTH)
            bar = "#" * filled + "." * (_WIDTH - filled)
            remaining = elapsed * (1.0 - frac) / frac if frac > 0 else float("nan")
            rest = _clock(remaining) if remaining == remaining else "?"
            text = f"{self.label} [{bar}] {100 * frac:5.1f} % {_clock(elapsed)} elapsed, {rest} left"
        else:
            text = f"{self.label} {self.done:g} done, {_clock(elapsed)} elapsed"
        self.stream.write("\r" + text[:120].ljust(80))
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        """Draw the final state and end the line, or with keep=False erase the bar (only if
        anything was drawn)."""
        if self.enabled and self._drawn:
            if self.keep:
                self._draw(time.monotonic())
                self.stream.write("\n")
            else:
                self.stream.write("\r" + " " * 80 + "\r")
            self.stream.flush()
            self._drawn = False

    def __call__(self, done: float) -> None:
        """A Progress is also the `progress(done)` callback the library loops take."""
        self.update(done)
