"""The training progress bar: rich's, on a console, or none (``progress=False``, non-zero ranks)."""

from __future__ import annotations

from typing import Any


class NoBar:
    """A bar that shows nothing."""

    def update(self, step: int, loss: float, sps: float) -> None:
        pass

    def close(self) -> None:
        pass


class RichBar(NoBar):
    """Steps done, the loss, samples per second, elapsed and remaining time."""

    def __init__(self, console: Any, total: int, start: int, run_id: str) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        columns = (
            TextColumn(f"training {run_id}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]}"),
            TextColumn("{task.fields[sps]} samples/s"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
        )
        self.progress = Progress(*columns, console=console, transient=False)
        self.task = self.progress.add_task("steps", total=total, completed=start, loss="-", sps="-")
        self.progress.start()

    def update(self, step: int, loss: float, sps: float) -> None:
        self.progress.update(self.task, completed=step, loss=f"{loss:.4f}", sps=f"{sps:.0f}")

    def close(self) -> None:
        self.progress.stop()


def progress_bar(show: bool, console: Any, total: int, start: int, run_id: str) -> NoBar:
    """A rich bar when ``show``, else one that shows nothing."""
    return RichBar(console, total, start, run_id) if show else NoBar()
