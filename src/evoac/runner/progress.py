"""Progress of runs on the terminal: one rich bar per run, over its training episodes (its
training steps where it has a step budget)."""

from __future__ import annotations

from typing import Any

import numpy as np

from evoac.runner.compile import Trainer
from evoac.runner.history import History
from evoac.runner.program import SeedCarry


class RunProgress:
    """A rich progress bar over training episodes, or steps with a step budget (a no-op when
    disabled).

    `enabled` may be a running `rich.progress.Progress`, to which this run adds its own task
    (how `reproduce` shows one bar per algorithm under the bar of the whole experiment).
    """

    def __init__(self, enabled: Any, trainer: Trainer):
        self.enabled = bool(enabled)
        self.shared = enabled if hasattr(enabled, "add_task") else None
        self.in_steps = trainer.run.max_steps > 0
        self.budget = trainer.run.max_steps if self.in_steps else trainer.run.max_episodes
        self.total = self.budget * trainer.run.num_seeds
        self.label = f"{trainer.run.algo} {trainer.run.env_id}"

    def __enter__(self):
        if self.shared is not None:
            self.progress = self.shared
        elif self.enabled:
            self.progress = make_progress()
            self.progress.start()
        if self.enabled:
            self.task = self.progress.add_task(self.label, total=self.total, stats="compiling")
        return self

    def update(self, trainer: Trainer, carries: SeedCarry, history: History) -> None:
        if not self.enabled:
            return
        episodes = np.asarray(carries.train_episodes)
        solved = int(np.asarray(carries.solved).sum())
        diverged = int(np.asarray(carries.diverged).sum())
        latest = history.latest(len(trainer.seeds) * trainer.iterations_per_block * 2)
        returns = [r["return_mean"] for r in latest.values()] or [float("nan")]
        maxima = [r["return_max"] for r in latest.values()] or [float("nan")]
        hits = sum(v is not None for v in history.first_hit.values())
        n = len(trainer.seeds)
        stats = (
            f"it {int(np.asarray(carries.iteration).max())} · eps {int(episodes.mean())}/seed · "
            f"return mean {np.mean(returns):.1f} max {np.max(maxima):.0f} · "
            f"hit {hits}/{n} · solved {solved}/{n}"
            + (f" · diverged {diverged}" if diverged else "")
        )
        # Seeds that stopped early count as done for the bar.
        spent = np.asarray(carries.train_steps) if self.in_steps else episodes
        spent = np.minimum(spent, self.budget)  # the last iteration may pass a step budget
        done = np.where(~trainer.training_on_host(carries), self.budget, spent)
        self.progress.update(self.task, completed=int(done.sum()), stats=stats)

    def __exit__(self, *exc):
        if self.shared is None and self.enabled:
            self.progress.stop()
        return False


def make_progress() -> Any:
    """The rich progress display used by every evoac command."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[stats]}"),
    )
