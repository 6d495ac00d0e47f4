"""Progress of runs on stderr, over training episodes (training steps where a run has a step
budget): a rich bar on a terminal (or in a notebook), plain periodic lines elsewhere (a log
file, a pipe, CI), so that no line is cut at the width of a terminal that is not there.

Both show the compiling phase first, a clock that counts it, and an ETA from the rate of
training since compiling ended.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np

from evoac.runner.compile import Trainer
from evoac.runner.history import History
from evoac.runner.program import SeedCarry

LINE_EVERY_FRACTION = 0.1
"""Without a terminal, a line each time another tenth of the budget is done..."""
LINE_EVERY_S = 30.0
"""...or this many seconds after the last line, whichever comes first."""


class RunProgress:
    """The progress of one run on stderr (a no-op when disabled): `compiled` when its program
    is ready, `update` after each chunk.

    `enabled` may be a running `rich.progress.Progress` (from `make_progress`), to which this
    run adds its own task (how `reproduce` shows one bar per algorithm under the bar of the
    whole experiment); without a terminal that display draws nothing and the run writes its
    own lines too.
    """

    def __init__(self, enabled: Any, trainer: Trainer):
        self.enabled = bool(enabled)
        self.shared = enabled if hasattr(enabled, "add_task") else None
        self.trainer = trainer
        self.in_steps = trainer.run.max_steps > 0
        self.budget = trainer.run.max_steps if self.in_steps else trainer.run.max_episodes
        self.total = self.budget * trainer.run.num_seeds
        self.label = f"{trainer.run.algo} {trainer.run.env_id}"
        console = self.shared.console if self.shared is not None else None
        self.as_lines = self.enabled and not interactive(console)
        self.progress: Any = None  # the rich display this run has a task in, if any
        self.started = self.training_since = self.last_line_at = time.perf_counter()
        self.done_before = 0  # done when training started (a resumed run starts partway)
        self.done, self.stats, self.last_line_fraction = 0, "compiling", 0.0

    def __enter__(self) -> RunProgress:
        self.started = self.last_line_at = time.perf_counter()
        if self.as_lines:
            unit = "steps" if self.in_steps else "episodes"
            seeds = self.trainer.run.num_seeds
            self._line(f"compiling ({seeds} seeds x {self.budget:,} training {unit})")
        if self.shared is not None:
            self.progress = self.shared
        elif self.enabled and not self.as_lines:
            self.progress = make_progress()
            self.progress.start()
        if self.progress is not None:
            self.task = self.progress.add_task(
                self.label, total=self.total, stats="compiling ...", eta="-"
            )
        return self

    def compiled(self, carries: SeedCarry) -> None:
        """The program is ready and training starts from `carries`: the ETA counts from here."""
        self.training_since = time.perf_counter()
        self.done = self.done_before = self._done(carries)
        if self.as_lines:
            seconds = self.training_since - self.started
            took = f"compiling took {seconds:.1f} s" if seconds >= 0.05 else "compiled before"
            self._line(f"training ({took})")
        if self.progress is not None:
            self.progress.update(self.task, completed=self.done, stats="training")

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
        self.stats = (
            f"it {int(np.asarray(carries.iteration).max())} · eps {int(episodes.mean())}/seed · "
            f"return mean {np.mean(returns):.1f} max {np.max(maxima):.0f} · "
            f"hit {hits}/{n} · solved {solved}/{n}"
            + (f" · diverged {diverged}" if diverged else "")
        )
        self.done = self._done(carries)
        if self.as_lines:
            fraction = self.done / max(self.total, 1)
            now = time.perf_counter()
            if (
                fraction >= self.last_line_fraction + LINE_EVERY_FRACTION
                or now - self.last_line_at >= LINE_EVERY_S
            ):
                self._progress_line()
        if self.progress is not None:
            self.progress.update(self.task, completed=self.done, stats=self.stats, eta=self.eta())

    def eta(self) -> str:
        """The time left at the rate of training so far ("-" before any)."""
        trained = self.done - self.done_before
        if trained <= 0:
            return "-"
        rate = trained / max(time.perf_counter() - self.training_since, 1e-9)
        return clock((self.total - self.done) / rate)

    def _done(self, carries: SeedCarry) -> int:
        """Episodes (steps) spent over all seeds; seeds that stopped early count as done."""
        spent = np.asarray(carries.train_steps if self.in_steps else carries.train_episodes)
        spent = np.minimum(spent, self.budget)  # the last iteration may pass a step budget
        return int(np.where(~self.trainer.training_on_host(carries), self.budget, spent).sum())

    def _progress_line(self) -> None:
        fraction = self.done / max(self.total, 1)
        elapsed = time.perf_counter() - self.started
        self._line(f"{fraction:4.0%} · {clock(elapsed)} elapsed, ETA {self.eta()} · {self.stats}")
        self.last_line_fraction = fraction

    def _line(self, text: str) -> None:
        print(f"{self.label}: {text}", file=sys.stderr, flush=True)
        self.last_line_at = time.perf_counter()

    def __exit__(self, *exc: Any) -> bool:
        if self.as_lines and exc[0] is None and self.last_line_fraction < 1.0 and self.done:
            self._progress_line()  # the state at the end, whatever the cadence left out
        if self.progress is not None and self.shared is None:
            self.progress.stop()
        return False


def clock(seconds: float) -> str:
    """`H:MM:SS`, as rich's elapsed-time column writes it."""
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}"


def interactive(console: Any | None = None) -> bool:
    """Whether `console` (default: a rich console on stderr) can redraw a bar in place."""
    if console is None:
        from rich.console import Console

        console = Console(stderr=True)
    return console.is_terminal or console.is_jupyter


def make_progress() -> Any:
    """The rich progress display on stderr used by every evoac command (disabled, drawing
    nothing, when stderr is not a terminal: each run then writes lines of its own)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn
    from rich.text import Text

    class EtaColumn(ProgressColumn):
        """`ETA M:SS` of the tasks that set an `eta` field (a run's; not reproduce's total)."""

        def render(self, task: Any) -> Text:
            eta = task.fields.get("eta")
            return Text(f"ETA {eta}" if eta else "", style="progress.remaining")

    console = Console(stderr=True)
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TimeElapsedColumn(),
        EtaColumn(),
        TextColumn("{task.fields[stats]}"),
        console=console,
        disable=not interactive(console),
    )
