"""One home for the rich progress bars of every long stage (scene builds, collection, pretraining,
training, evaluation): title, bar, done/total, one free text field, elapsed and remaining time."""

from __future__ import annotations

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


def progress_bar(
    title: str = "{task.description}",
    field: str | None = None,
    *,
    elapsed: bool = True,
    remaining: bool = True,
    **progress_kwargs,
) -> Progress:
    """A `rich.progress.Progress` with the project's columns.

    `title` is a rich markup template (e.g. "[bold]houses" or "{task.description}"); `field` names a
    task field shown after the count (`bar.add_task(..., rate="...")`). `progress_kwargs` go to
    `Progress` (e.g. `disable=`, `console=`)."""
    columns = [TextColumn(title), BarColumn(), MofNCompleteColumn()]
    if field is not None:
        columns.append(TextColumn(f"{{task.fields[{field}]}}"))
    if elapsed:
        columns.append(TimeElapsedColumn())
    if remaining:
        columns.append(TimeRemainingColumn())
    return Progress(*columns, **progress_kwargs)
