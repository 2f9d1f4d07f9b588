"""Progress lines for output that is not a terminal (``tagavlm_plugin.progress``)."""
from __future__ import annotations

import io

from tagavlm_plugin.progress import ProgressLines, format_duration, is_terminal


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


class _Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_lines_at_the_interval_the_last_item_and_when_forced():
    clock, out = _Clock(), io.StringIO()
    lines = ProgressLines("world", 10, unit="house", every_s=15.0, stream=out, clock=clock)
    printed = []
    for done, seconds in enumerate([5, 5, 6, 5, 20, 1, 1, 1, 1, 1], start=1):
        clock.now += seconds
        printed.append(lines.update(done))
    assert printed == [False, False, True, False, True, False, False, False, False, True]
    text = out.getvalue().splitlines()
    assert text[0] == "world: house 3/10 | 0.188 houses/s | ETA 0:00:37"  # 3 houses in 16 s
    assert text[-1].startswith("world: house 10/10 |") and text[-1].endswith("ETA 0:00:00")
    assert lines.update(4, {"loss": "1.2500"}, force=True)
    assert out.getvalue().splitlines()[-1].startswith("world: house 4/10 | loss 1.2500 |")


def test_a_resumed_loop_rates_only_what_this_process_did():
    clock, out = _Clock(), io.StringIO()
    lines = ProgressLines("train", 100, unit="step", initial=90, stream=out, clock=clock)
    clock.now += 10.0
    lines.update(95, force=True)
    assert out.getvalue().strip() == "train: step 95/100 | 0.5 steps/s | ETA 0:00:10"


def test_silent_on_a_terminal_unless_asked_and_emit_replaces_the_stream():
    terminal = _Terminal()
    assert is_terminal(terminal) and not is_terminal(io.StringIO())
    assert not ProgressLines("x", 1, stream=terminal).update(1, force=True)
    assert terminal.getvalue() == ""
    got: list[str] = []
    assert ProgressLines("x", 1, stream=terminal, enabled=True, emit=got.append, clock=_Clock()).update(1)
    assert got == ["x: item 1/1"]  # no time has passed: no rate, no ETA
    assert terminal.getvalue() == ""


def test_format_duration():
    assert [format_duration(s) for s in (0, 59.4, 61, 3600 * 2 + 5, -3)] == ["0:00:00", "0:00:59", "0:01:01",
                                                                            "2:00:05", "0:00:00"]
