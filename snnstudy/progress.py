"""Progress of long loops: a tqdm bar on a terminal, plain lines everywhere else.

A bar redrawn with ``\\r`` is unreadable in a log file, a pipe or CI output, so when stderr is
not a terminal (nor a notebook) a loop reports one line per step instead (``lines`` caps how many
for long loops), and a transient inner bar (``leave=False``) reports nothing.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable


def interactive(stream=None) -> bool:
    """Whether ``stream`` (stderr by default) shows a live bar: a terminal or a notebook."""
    stream = sys.stderr if stream is None else stream
    try:
        if stream.isatty():
            return True
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False
    return "ipykernel" in sys.modules and stream in (sys.stderr, sys.stdout)


class Lines:
    """tqdm's loop interface (iterate, ``update``, ``set_postfix``, ``close``) written as plain
    lines: ``desc: n/total unit, T s in all (t s/unit), about R s left, key=value ...`` after each
    counted step (the time left is the mean so far times the steps still to come)."""

    def __init__(self, iterable: Iterable | None = None, desc: str = "", total: int | None = None,
                 unit: str = "it", leave: bool = True, disable: bool = False, lines: int | None = None,
                 stream=None):
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.desc, self.total, self.unit = desc, total, unit
        self.silent = disable or not leave
        self.every = 1 if not lines or not total else max(1, -(-total // int(lines)))
        self.stream = sys.stderr if stream is None else stream
        self.n = 0
        self.postfix: dict[str, str] = {}
        self.start = time.perf_counter()
        self._printed = 0

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update()

    def __len__(self) -> int:
        return self.total or 0

    def __enter__(self) -> Lines:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set_postfix(self, **kwargs) -> None:
        self.postfix = {k: str(v) for k, v in kwargs.items()}

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.n - self._printed >= self.every or (self.total is not None and self.n >= self.total):
            self._print()

    def close(self) -> None:
        if self.n > self._printed and self.total is None:
            self._print()

    def line(self) -> str:
        count = f"{self.n}/{self.total}" if self.total is not None else str(self.n)
        elapsed = time.perf_counter() - self.start
        parts = [f"{self.desc}: {count} {self.unit}",
                 f"{elapsed:.1f} s in all" + (f" ({elapsed / self.n:.1f} s/{self.unit})" if self.n else "")]
        if self.n and self.total is not None and self.n < self.total:
            parts.append(f"about {_duration(elapsed / self.n * (self.total - self.n))} left")
        if self.postfix:
            parts.append(" ".join(f"{k}={v}" for k, v in self.postfix.items()))
        return ", ".join(parts)

    def _print(self) -> None:
        self._printed = self.n
        if not self.silent:
            print(self.line(), file=self.stream, flush=True)


def _duration(seconds: float) -> str:
    if seconds < 0.5:
        return "under 1 s"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def bar(iterable: Iterable | None = None, desc: str = "", total: int | None = None, unit: str = "it",
        leave: bool = True, disable: bool = False, lines: int | None = None, stream=None):
    """A progress bar over ``iterable`` (or one advanced by ``update``): tqdm when the output is
    interactive, ``Lines`` otherwise (at most ``lines`` lines; every step when None)."""
    if disable or not interactive(stream):
        return Lines(iterable, desc=desc, total=total, unit=unit, leave=leave, disable=disable, lines=lines,
                     stream=stream)
    from tqdm.auto import tqdm

    return tqdm(iterable, desc=desc, total=total, unit=unit, leave=leave, file=stream)
