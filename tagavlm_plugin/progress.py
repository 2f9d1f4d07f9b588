"""Progress as plain log lines, for output that is not a terminal (a file, ``| tee``, a scheduler's log).

A tqdm bar redraws one line with carriage returns and is drawn only on a terminal, so a run whose
output goes to a file shows nothing for minutes. :class:`ProgressLines` prints whole lines instead::

    train: step 10/600 | loss 2.3187 | lr 1.00e-05 | samples/s 3.2 | 0.2 steps/s | ETA 0:49:00

at most one per ``every_s`` seconds (``update(force=True)`` always prints, and so does the last
item), and only where it is wanted: by default when ``stream`` is not a terminal, so a terminal
keeps its bar and gets no duplicate lines.
"""
from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

DEFAULT_EVERY_S = 15.0
"""Seconds between two lines of a long loop (frequent enough to see it move, sparse enough for a log)."""


def is_terminal(stream: TextIO | None) -> bool:
    """Whether ``stream`` is an interactive terminal (False for files, pipes and closed streams)."""
    try:
        return bool(stream is not None and stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


def format_duration(seconds: float) -> str:
    """``h:mm:ss`` (what tqdm's ETA field shows, so both read alike)."""
    total = max(0, int(round(seconds)))
    return f"{total // 3600}:{total % 3600 // 60:02d}:{total % 60:02d}"


class ProgressLines:
    """``{desc}: {unit} {done}/{total} | field value | ... | {rate} {unit}s/s | ETA h:mm:ss`` lines.

    ``initial``: items already done before this process started (a resumed run); the rate and ETA
    count only the items done here. ``enabled=None``: print only when ``stream`` is not a terminal.
    ``stream=None`` means ``sys.stdout`` at the time of each line (so a redirect in tests applies);
    ``emit``, when given, receives each line instead (a caller's own log, e.g. the demo's ``[demo]`` lines).
    """

    def __init__(self, desc: str, total: int, unit: str = "item", initial: int = 0,
                 every_s: float = DEFAULT_EVERY_S, stream: TextIO | None = None, enabled: bool | None = None,
                 emit: Callable[[str], None] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.desc, self.total, self.unit = desc, total, unit
        self.every_s = every_s
        self._stream = stream
        self._emit = emit
        self.enabled = not is_terminal(self.stream) if enabled is None else enabled
        self._clock = clock
        self._start = clock()
        self._initial = initial
        self._last_line: float | None = None

    @property
    def stream(self) -> TextIO:
        return self._stream if self._stream is not None else sys.stdout

    def line(self, done: int, fields: dict[str, str] | None = None) -> str:
        """The line for ``done`` items (``fields``: extra ``name value`` cells, already formatted)."""
        cells = [f"{self.desc}: {self.unit} {done}/{self.total}"]
        cells += [f"{name} {value}" for name, value in (fields or {}).items()]
        elapsed = self._clock() - self._start
        here = done - self._initial
        if here > 0 and elapsed > 0:
            rate = here / elapsed
            cells.append(f"{rate:.3g} {self.unit}s/s")
            cells.append(f"ETA {format_duration((self.total - done) / rate)}")
        return " | ".join(cells)

    def update(self, done: int, fields: dict[str, str] | None = None, force: bool = False) -> bool:
        """Print the line for ``done`` if enabled and due (``force``, the last item, or ``every_s``
        since the previous line); returns whether it printed."""
        if not self.enabled:
            return False
        now = self._clock()
        since = now - (self._last_line if self._last_line is not None else self._start)
        if not (force or done >= self.total or since >= self.every_s):
            return False
        self._last_line = now
        text = self.line(done, fields)
        if self._emit is not None:
            self._emit(text)
        else:
            print(text, file=self.stream, flush=True)
        return True


__all__ = ["DEFAULT_EVERY_S", "ProgressLines", "format_duration", "is_terminal"]
