"""The progress helper: silent off a terminal or with quiet, a bar with times on one."""

import io

from ehs_hil.progress import Progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_silent_when_not_a_terminal():
    out = io.StringIO()
    with Progress(10, "work", stream=out) as bar:
        for k in range(10):
            bar.update(k + 1)
    assert out.getvalue() == ""


def test_silent_when_quiet_even_on_a_terminal():
    out = _Tty()
    with Progress(10, "work", quiet=True, stream=out) as bar:
        bar.update(5)
    assert out.getvalue() == ""


def test_bar_on_a_terminal_ends_with_the_final_state_and_a_newline():
    out = _Tty()
    with Progress(4, "ramp", stream=out) as bar:
        bar.update(1)
        bar.update(4)
    text = out.getvalue()
    assert "ramp [" in text and "elapsed" in text and "left" in text
    assert "100.0 %" in text.rsplit("\r", 1)[-1]
    assert text.endswith("\n")
