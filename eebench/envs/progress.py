"""A rich progress bar for episode work on stderr, with episodes/min and steps/s.

Rates count from the start of the first episode (a row's clock is set back by that episode's own
wall time when it reports), so the first update reads a real rate, not episodes over the few
milliseconds since the bar learned of them. The bar draws on stderr: piped stdout stays clean.

    >>> from eebench.envs.progress import episode_progress
    >>> with episode_progress() as bar:
    ...     job = bar.add_task("reach-v3", total=10, steps=0, note="")
    ...     bar.update(job, advance=1, steps=76)
"""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    TextColumn,
    TimeRemainingColumn,
)
from rich.text import Text


class RateColumn(ProgressColumn):
    """Episodes per minute and simulator steps per second since the row's first episode started."""

    def render(self, task) -> Text:
        elapsed = task.elapsed or 0.0
        if elapsed <= 0 or not task.completed:
            return Text("-- ep/min", style="progress.data.speed")
        steps = task.fields.get("steps", 0)
        rate = f"{task.completed / elapsed * 60:.1f} ep/min"
        if steps:
            rate += f" {steps / elapsed:.0f} st/s"
        return Text(rate, style="progress.data.speed", no_wrap=True)


def episode_progress(**kwargs) -> Progress:
    """A Progress on stderr: task, bar, done/total, note (success so far), rates, time left."""
    console = kwargs.setdefault("console", Console(stderr=True))
    if not console.is_terminal:  # piped or captured stderr: no frames of a bar in logs
        kwargs["disable"] = True
    return Progress(
        SpinnerColumn(),
        TextColumn("[bold]{task.description}"),
        BarColumn(bar_width=16),
        MofNCompleteColumn(),
        TextColumn("{task.fields[note]}"),
        RateColumn(),
        TimeRemainingColumn(),
        **kwargs,
    )


def start_at_first_episode(progress: Progress, row, wall_s: float) -> None:
    """Start ``row``'s clock when its first episode started: ``wall_s`` seconds before now."""
    task = progress.tasks[row]
    if task.start_time is None:
        progress.start_task(row)
        task.start_time = progress.get_time() - max(0.0, float(wall_s or 0.0))


class EpisodeBar:
    """A ``progress`` callback for episodes as they end (:func:`eebench.envs.rollout.run_task`, the
    episode pipeline): one row per task plus a total,
    with success so far, episodes/min and steps/s.

        >>> from eebench.envs.progress import EpisodeBar
        >>> with EpisodeBar(["reach-v3", "push-v3"], episodes_per_task=10) as bar:   # doctest: +SKIP
        ...     results = run_task(handle, "reach", 10, progress=bar)  # (skipped: rolls out in the simulator)
    """

    def __init__(self, tasks: list[str], episodes_per_task: int | dict[str, int], disable: bool = False):
        per_task = episodes_per_task if isinstance(episodes_per_task, dict) else dict.fromkeys(tasks, episodes_per_task)
        self.progress = episode_progress(disable=disable)
        total = sum(per_task[t] for t in tasks)
        self.total = self.progress.add_task("all tasks", total=total, steps=0, note="", start=False)
        self.rows = {t: self.progress.add_task(t, total=per_task[t], steps=0, note="", start=False) for t in tasks}
        self.ok = {t: 0 for t in tasks}
        self.done = {t: 0 for t in tasks}

    def __call__(self, result) -> None:
        task = result.task
        if task not in self.rows:  # a task the caller did not announce
            self.rows[task] = self.progress.add_task(task, total=None, steps=0, note="", start=False)
            self.ok[task] = self.done[task] = 0
        row = self.rows[task]
        wall_s = getattr(result, "wall_s", 0.0)
        start_at_first_episode(self.progress, row, wall_s)
        start_at_first_episode(self.progress, self.total, wall_s)
        self.done[task] += 1
        self.ok[task] += bool(result.success)
        note = f"ok {self.ok[task]}/{self.done[task]}"
        self.progress.update(row, advance=1, steps=self.progress.tasks[row].fields["steps"] + result.steps, note=note)
        all_ok, all_done = sum(self.ok.values()), sum(self.done.values())
        self.progress.update(
            self.total, advance=1, steps=self.progress.tasks[self.total].fields["steps"] + result.steps,
            note=f"ok {all_ok}/{all_done}",
        )

    def __enter__(self):
        self.progress.start()
        return self

    def __exit__(self, *exc):
        self.progress.stop()
        return False
