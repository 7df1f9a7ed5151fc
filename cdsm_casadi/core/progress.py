"""Progress lines for slow steps (fits, compiles): what ``cdsm fit`` prints, for library calls too.

    steps = Steps(progress_sink(progress, "fit_curves"))
    curve = steps.run("fitting curve 1 of 3", fit_curve, ...)   # "fitting curve 1 of 3 …", "  done in 4.21 s"
    steps.say("wrote …")

``progress`` is what a caller passes: ``"auto"`` (the default of the slow library calls:
lines to ``sys.stderr`` when it is a terminal, where a person waits at a prompt or in a
notebook's console, and nothing in a pipe, a log file or a test run), True (lines to
``sys.stderr`` always, prefixed with the caller's name, flushed; stdout stays the program's),
None or False (quiet) or a callable taking one line (a logger's ``info``, a GUI, a test's list
``append``). The CLI passes its own callable (``cdsm fit: …``).

Layer 0 (foundation): the standard library only.
"""
from __future__ import annotations

import sys
import time
from typing import Callable, Union

__all__ = ["Progress", "Steps", "progress_sink"]

#: what a ``progress`` argument may be
Progress = Union[None, bool, str, Callable[[str], None]]


def progress_sink(progress: Progress, who: str) -> Callable[[str], None] | None:
    """The callable behind a ``progress`` argument (see the module): None for None/False, a
    ``sys.stderr`` printer prefixed ``"<who>: "`` for True (and for ``"auto"`` where stderr is a
    terminal, None elsewhere), the callable itself otherwise. Raises ValueError for anything else."""
    if progress is None or progress is False:
        return None
    if isinstance(progress, str) and progress == "auto":
        isatty = getattr(sys.stderr, "isatty", None)
        progress = bool(isatty is not None and isatty())
        if not progress:
            return None
    if progress is True:
        def to_stderr(line: str) -> None:
            print(f"{who}: {line}", file=sys.stderr, flush=True)     # sys.stderr at call time
        return to_stderr
    if callable(progress):
        return progress
    raise ValueError(f"{who}: progress must be 'auto', None, True/False or a callable taking one line, "
                     f"got {type(progress).__name__}")


class Steps:
    """Progress lines for the slow steps: ``what …`` before, ``  done in 1.23 s`` after
    (``progress=None``: silent, and nothing is timed but the call itself)."""

    def __init__(self, progress: Callable[[str], None] | None):
        self.progress = progress

    def run(self, what: str, fn, *args, **kw):
        """``fn(*args, **kw)`` between the two lines; an exception propagates (no "done" line)."""
        if self.progress is not None:
            self.progress(f"{what} …")
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        if self.progress is not None:
            self.progress(f"  done in {time.perf_counter() - t0:.2f} s")
        return out

    def say(self, line: str):
        if self.progress is not None:
            self.progress(line)
