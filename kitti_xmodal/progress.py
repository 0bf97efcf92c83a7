"""Progress bars on stderr, so that stdout carries results only (``xmodal-prep ... > file``)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.progress import Progress


class Bars:
    """Rich progress bars (description, bar, done/total, elapsed, remaining, and with ``postfix``
    a live text after them, such as the training loss); all calls are no-ops when ``enabled`` is
    False, so library code can report progress unconditionally."""

    def __init__(self, enabled: bool, postfix: bool = False):
        self.enabled = enabled
        self.postfix = postfix
        self._p: Progress | None = None

    def __enter__(self):
        if self.enabled:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            columns = [
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
            ]
            if self.postfix:
                columns.append(TextColumn("{task.fields[postfix]}"))
            self._p = Progress(*columns, console=Console(stderr=True))
            self._p.__enter__()
        return self

    def add(self, description: str, total: int, completed: int = 0):
        if self._p is None:
            return None
        extra: dict[str, Any] = {"postfix": ""} if self.postfix else {}
        return self._p.add_task(description, total=total, completed=completed, **extra)

    def advance(self, task, n: int = 1):
        if self._p is not None and task is not None:
            self._p.advance(task, n)

    def update(self, task, completed: int, postfix: str = ""):
        """Set a bar's count (and, with ``postfix``, its text)."""
        if self._p is not None and task is not None:
            extra: dict[str, Any] = {"postfix": postfix} if self.postfix else {}
            self._p.update(task, completed=completed, **extra)

    def __exit__(self, *exc):
        if self._p is not None:
            self._p.__exit__(*exc)


def track(items, description: str, enabled: bool):
    """Yield ``items`` (a sized collection), one bar step each."""
    with Bars(enabled) as bars:
        task = bars.add(description, len(items))
        for item in items:
            yield item
            bars.advance(task)
