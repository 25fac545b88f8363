"""A rich progress bar for episode work, with episodes/min and steps/s.

    >>> from eebench.envs.progress import episode_progress
    >>> with episode_progress() as bar:                  # doctest: +SKIP
    ...     job = bar.add_task("reach-v3", total=10, steps=0)
    ...     bar.update(job, advance=1, steps=76)
"""

from __future__ import annotations


from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text


class RateColumn(ProgressColumn):
    """Episodes per minute and simulator steps per second since the task started."""

    def render(self, task) -> Text:
        elapsed = task.elapsed or 0.0
        if elapsed <= 0 or not task.completed:
            return Text("-- ep/min", style="progress.data.speed")
        steps = task.fields.get("steps", 0)
        rate = f"{task.completed / elapsed * 60:.1f} ep/min"
        if steps:
            rate += f" {steps / elapsed:.0f} steps/s"
        return Text(rate, style="progress.data.speed")


def episode_progress(**kwargs) -> Progress:
    return Progress(
        SpinnerColumn(),
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[note]}"),
        RateColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        **kwargs,
    )


__all__ = ["RateColumn", "episode_progress"]
