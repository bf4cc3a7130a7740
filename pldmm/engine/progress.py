"""Progress on stderr for long stages; results never go to this stream.

On a terminal, rich progress bars. Elsewhere (batch jobs, CI logs) a plain line at most every
``log_interval`` seconds, so that a log shows a long stage moving without filling up.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


class Bar:
    """One unit of progress; ``advance`` and ``update`` are all a stage calls."""

    def __init__(self, progress: Progress | None = None, task_id=None) -> None:
        self._progress, self._task = progress, task_id

    def advance(self, n: float = 1.0) -> None:
        if self._progress is not None:
            self._progress.advance(self._task, n)

    def update(self, completed: float) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=completed)


class LogBar(Bar):
    """A bar for non-terminals: prints ``description done/total (pct) elapsed`` now and then."""

    def __init__(self, console: Console, description: str, total: float, interval: float):
        super().__init__()
        self.console, self.description, self.total, self.interval = (
            console,
            description,
            total,
            interval,
        )
        self.done = 0.0
        self.emitted: float | None = None  # the count of the last line printed
        self.start = self.last = time.monotonic()

    def advance(self, n: float = 1.0) -> None:
        self.update(self.done + n)

    def update(self, completed: float) -> None:
        self.done = completed
        now = time.monotonic()
        if now - self.last >= self.interval:
            self.last = now
            self.emit()

    def emit(self) -> None:
        self.emitted = self.done
        pct = 100.0 * self.done / self.total if self.total else 100.0
        self.console.print(
            f"{self.description}: {self.done:g}/{self.total:g} ({pct:.0f}%) "
            f"{time.monotonic() - self.start:.0f}s",
            highlight=False,
            markup=False,
            soft_wrap=True,
        )


class Reporter:
    """Hands out progress bars; ``enabled=False`` makes every bar a no-op."""

    def __init__(self, enabled: bool = True, log_interval: float = 30.0) -> None:
        self.enabled = enabled
        self.log_interval = log_interval
        self.console = Console(stderr=True)

    @contextlib.contextmanager
    def bar(self, description: str, total: float) -> Iterator[Bar]:
        if not self.enabled:
            yield Bar()
            return
        if not self.console.is_terminal:
            bar = LogBar(self.console, description, total, self.log_interval)
            yield bar
            if bar.emitted != bar.done:  # the last line, unless it was just printed
                bar.emit()
            return
        progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self.console,
            transient=False,
        )
        with progress:
            yield Bar(progress, progress.add_task(description, total=total))

    def log(self, message: str) -> None:
        if self.enabled:
            # one line per message, however long (a batch job's log is read with grep)
            self.console.print(message, highlight=False, markup=False, soft_wrap=True)
