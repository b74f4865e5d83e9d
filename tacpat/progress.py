"""Progress reporting for long work, on stderr so that --json output stays clean."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import TypeVar

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

T = TypeVar("T")
_console = Console(stderr=True)


#: On a stderr that is not a terminal (a log file, CI, cron), work that has run this long says how
#: far it is about every tenth of the way, in plain lines; shorter work stays silent there.
LOG_AFTER_S = 5.0


@contextmanager
def progress_bar(description: str, total: int | None, enabled: bool = True):
    """Context manager yielding ``advance(n=1)``: a bar on a terminal; on any other stderr a line
    such as ``evaluate default: 3000/10000 (30 %), 126 s, ~294 s left`` about every tenth of the
    work once it has run :data:`LOG_AFTER_S` (a 7-minute evaluation into a log said nothing until
    it ended); silent when disabled."""
    if not enabled:
        yield lambda n=1: None
        return
    if not sys.stderr.isatty():
        with _progress_lines(description, total) as advance:
            yield advance
        return
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=_console,
                  transient=False) as prog:
        task = prog.add_task(description, total=total)
        yield lambda n=1: prog.advance(task, n)


def track(items: Iterable[T], description: str, total: int | None = None,
          enabled: bool = True) -> Iterator[T]:
    """Iterate with a progress bar."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with progress_bar(description, total, enabled) as advance:
        for item in items:
            yield item
            advance()


@contextmanager
def _progress_lines(description: str, total: int | None):
    t0 = time.monotonic()
    done, said, next_tenth = 0, False, 1

    def line(prefix: str) -> str:
        elapsed = time.monotonic() - t0
        if not total:
            return f"{description}: {prefix}{done}, {elapsed:.0f} s"
        tail = f", ~{elapsed * (total - done) / done:.0f} s left" if done < total else ""  # done > 0 here
        return f"{description}: {prefix}{done}/{total} ({100 * done / total:.0f} %), {elapsed:.0f} s{tail}"

    def step_reached() -> bool:  # the next tenth of a known total, or the next hundred items
        return done * 10 >= next_tenth * total if total else done >= next_tenth * 100

    def advance(n: int = 1) -> None:
        nonlocal done, said, next_tenth
        done += n
        if not step_reached():
            return
        while step_reached():
            next_tenth += 1
        if time.monotonic() - t0 >= LOG_AFTER_S and (not total or done < total):
            print(line(""), file=sys.stderr, flush=True)
            said = True

    yield advance
    if said:
        print(line("done "), file=sys.stderr, flush=True)
