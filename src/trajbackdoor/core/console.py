"""The consoles and progress displays every command uses: live bars on a terminal, plain lines elsewhere.

Why one place: when the output is not a terminal (a pipe, a log file, CI), rich draws no live bar
(nothing at all for minutes of training) and lays tables out for 80 columns, cutting names short
(``activation-cluster…``). Here:

- :func:`make_console` is rich's console on a terminal (or with ``COLUMNS`` set), and otherwise one
  wide enough (:data:`PLAIN_WIDTH`) that tables print whole and lines are not wrapped;
- :func:`make_progress` is rich's :class:`~rich.progress.Progress` on a terminal, and otherwise a
  :class:`PlainProgress` with the same methods that prints one line per task every
  :data:`PLAIN_STEP` of its total (and when it ends);
- :func:`show_value` writes a value for a person: a mapping as ``key=value, ...``, a missing default
  as ``required``, never a Python repr.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any, TypeVar

from rich.console import Console
from rich.markup import escape
from rich.progress import Progress, ProgressColumn, TaskID

#: the width of a console that is not a terminal: no table is cut, no line wrapped
PLAIN_WIDTH = 1000
#: the width of a rule (a section title) on such a console
RULE_WIDTH = 100
#: a plain progress line every this share of a task's total
PLAIN_STEP = 0.1

T = TypeVar("T")


def make_console(stderr: bool = False, soft_wrap: bool = False) -> Console:
    """A console for ``stdout`` (or ``stderr``): rich's own on a terminal (``soft_wrap``: lines not wrapped),
    a wide plain one elsewhere."""
    console = Console(stderr=stderr, soft_wrap=soft_wrap)
    if not wide_layout(stderr):
        return console
    return PlainConsole(stderr=stderr, width=PLAIN_WIDTH, soft_wrap=True)


class PlainConsole(Console):
    """A console that is not a terminal: :data:`PLAIN_WIDTH` wide for tables, but rules of :data:`RULE_WIDTH`
    (a rule fills its console's width)."""

    def rule(self, title: Any = "", *, characters: str = "─", style: Any = "rule.line", align: Any = "center") -> None:
        from rich.rule import Rule

        self.print(Rule(title=title, characters=characters, style=style, align=align), width=RULE_WIDTH)


def is_terminal(stderr: bool = False) -> bool:
    return Console(stderr=stderr).is_terminal


def wide_layout(stderr: bool = False) -> bool:
    """Whether to lay out for :data:`PLAIN_WIDTH`: not a terminal, and no width asked for with ``COLUMNS``."""
    return not is_terminal(stderr) and not os.environ.get("COLUMNS", "").isdigit()


class PlainProgress:
    """:class:`rich.progress.Progress`'s methods as plain lines: ``description: 40/100 (40 %), 0:01:23``.

    A task prints when it passes each :data:`PLAIN_STEP` of its total, when its description changes
    (the grid's node being run), and when it completes; a task without a total prints each update.
    """

    def __init__(self, console: Console, step: float = PLAIN_STEP):
        self.console = console
        self.step = step
        self._tasks: dict[int, dict[str, Any]] = {}
        self._started = time.monotonic()

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def add_task(self, description: str, total: float | None = 100.0, completed: float = 0, **_: Any) -> TaskID:
        task = TaskID(len(self._tasks))
        self._tasks[task] = {"description": description, "total": total, "completed": completed, "printed": -1}
        return task

    def update(
        self,
        task_id: TaskID,
        *,
        total: float | None = None,
        completed: float | None = None,
        advance: float | None = None,
        description: str | None = None,
        **_: Any,
    ) -> None:
        task = self._tasks[task_id]
        renamed = description is not None and description != task["description"]
        if description is not None:
            task["description"] = description
        if total is not None:
            task["total"] = total
        if completed is not None:
            task["completed"] = completed
        if advance is not None:
            task["completed"] += advance
        self._maybe_print(task, force=renamed)

    def advance(self, task_id: TaskID, advance: float = 1) -> None:
        self.update(task_id, advance=advance)

    def track(
        self, sequence: Iterable[T], total: float | None = None, description: str = "working", **_: Any
    ) -> Iterator[T]:
        if total is None and isinstance(sequence, Sequence):
            total = len(sequence)
        task = self.add_task(description, total=total)
        for item in sequence:
            yield item
            self.advance(task)

    def _maybe_print(self, task: dict[str, Any], force: bool = False) -> None:
        total, done = task["total"], task["completed"]
        if total:
            level = math.floor(min(done / total, 1.0) / self.step + 1e-9)
            if level == task["printed"] and not force:
                return
            task["printed"] = level
            share = f"{done:g}/{total:g} ({100 * done / total:.0f} %)"
        else:
            share = f"{done:g}"
        elapsed = time.strftime("%H:%M:%S", time.gmtime(time.monotonic() - self._started))
        self.console.print(f"{escape(task['description'])}: {share}, {elapsed}", highlight=False, soft_wrap=True)


def make_progress(*columns: str | ProgressColumn, console: Console | None = None, **options: Any) -> Any:
    """A progress display on ``console`` (default: stderr): rich's bar on a terminal, :class:`PlainProgress`
    lines elsewhere. ``columns`` and ``options`` are rich's (``transient``, ...)."""
    console = console or make_console(stderr=True)
    if console.is_terminal:
        return Progress(*columns, console=console, **options)
    return PlainProgress(console)


def plain_track(
    sequence: Iterable[T], description: str, total: float | None = None, transient: bool = True
) -> Iterable[T]:
    """:func:`rich.progress.track` on a terminal (stderr); plain lines every :data:`PLAIN_STEP` elsewhere."""
    console = make_console(stderr=True)
    if console.is_terminal:
        from rich.progress import track

        return track(sequence, total=total, description=description, transient=transient, console=console)
    return PlainProgress(console).track(sequence, total=total, description=description)


def show_value(value: Any) -> str:
    """A value for a person: a mapping as ``key=value, ...``, a sequence as ``a, b``, a float in 4 digits,
    pydantic's missing default as ``required``."""
    if type(value).__name__ == "PydanticUndefinedType":
        return "required"
    if isinstance(value, Mapping):
        return ", ".join(f"{key}={show_value(item)}" for key, item in value.items()) or "-"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(show_value(item) for item in value) + "]"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)
