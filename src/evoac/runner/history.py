"""The host-side record of a run: rows of iterations and evaluations, first hits and solves,
and curves.csv written from them."""

from __future__ import annotations

import csv
import dataclasses
import io
from dataclasses import dataclass
from typing import Any

import numpy as np

_CURVE_INTS = ("seed", "iteration", "train_episodes", "train_steps")
_FLOAT_COLUMNS = ("return_mean", "return_max", "eval_return_mean", "confirm_return_mean")
CURVE_COLUMNS = _CURVE_INTS + _FLOAT_COLUMNS
"""The columns of curves.csv: one row per seed per training iteration; NaN where a row has no
evaluation (confirmation)."""
_DETAIL_COLUMNS = ("iteration_episodes", "iteration_steps", "hit_sources")
"""In the history (and checkpoint) only: what the iteration spent, and the bit mask of the
episode kinds (`Trainer.episode_sources`) that reached the first-hit threshold in it."""
_INT_COLUMNS = _CURVE_INTS + _DETAIL_COLUMNS
ROW_COLUMNS = CURVE_COLUMNS + _DETAIL_COLUMNS


def empty_columns() -> dict[str, np.ndarray]:
    """A history's columns (`ROW_COLUMNS`) with no rows, each of its column's dtype."""
    return {
        name: np.zeros(0, np.int64 if name in _INT_COLUMNS else np.float64) for name in ROW_COLUMNS
    }


@dataclass
class History:
    """Host-side record of a run: per-seed rows of iterations and evaluations.

    Rows are kept as columns (`ROW_COLUMNS`, numpy arrays in the order of the chunks) so
    that appending a chunk, checkpointing and finding the solve cost numpy time, not a Python
    loop per row: a 100-seed A2C run has 100,000 rows.
    """

    columns: dict[str, np.ndarray] = dataclasses.field(default_factory=empty_columns)
    first_hit: dict[int, int | None] = dataclasses.field(default_factory=dict)
    first_hit_iteration: dict[int, int | None] = dataclasses.field(default_factory=dict)
    first_hit_detail: dict[int, dict] = dataclasses.field(default_factory=dict)
    """Steps, lower bounds (the counts before the hit's iteration, plus one) and source."""
    solved: dict[int, int | None] = dataclasses.field(default_factory=dict)
    solved_detail: dict[int, dict] = dataclasses.field(default_factory=dict)
    """Iteration and steps at the solve."""
    final_eval: dict[int, float | None] = dataclasses.field(default_factory=dict)

    PER_SEED = (
        "first_hit",
        "first_hit_iteration",
        "first_hit_detail",
        "solved",
        "solved_detail",
        "final_eval",
    )

    @classmethod
    def from_rows(cls, rows: list[dict]) -> History:
        """A history of the given rows (a missing float is NaN, a missing int 0); for tests."""
        columns = {
            name: np.asarray(
                [row.get(name, np.nan if name in _FLOAT_COLUMNS else 0) for row in rows],
                dtype=np.int64 if name in _INT_COLUMNS else np.float64,
            )
            for name in ROW_COLUMNS
        }
        return cls(columns=columns)

    def __len__(self) -> int:
        return len(self.columns["seed"])

    def add_chunk(
        self, seeds: list[int], out: dict, threshold: float, sources: tuple[str, ...] = ()
    ) -> dict[str, np.ndarray]:
        """Append the records of one chunk (arrays `[blocks, seeds, iterations per block]`);
        return its new rows, with the algorithm's own metrics (`losses/...`) as columns too.

        `sources` names the bits of the `hit_sources` records (`Trainer.episode_sources`)."""
        its = {name: np.asarray(value) for name, value in out["iterations"].items()}
        active = its["active"]
        blocks, num_seeds, per_block = active.shape
        # A block's evaluation (and confirmation) goes on the seed's last active iteration.
        last = per_block - 1 - np.argmax(active[..., ::-1], axis=-1)
        on_last = np.arange(per_block) == last[..., None]
        evaluated = on_last & active & np.asarray(out["evaluated"])[..., None]
        full = (blocks, num_seeds, per_block)

        def on_rows(per_block_value: Any) -> np.ndarray:
            return np.where(evaluated, np.asarray(per_block_value)[..., None], np.nan)

        chunk = {
            "seed": np.broadcast_to(np.asarray(seeds, np.int64)[None, :, None], full),
            **{name: its[name] for name in ROW_COLUMNS if name in its},  # the iteration records
            "eval_return_mean": on_rows(out["eval_return"]),
            "confirm_return_mean": on_rows(out["confirm_return"]),
            **{name: value for name, value in its.items() if "/" in name},  # reported metrics
        }
        keep = active.ravel()
        new = {
            name: np.ravel(value)[keep].astype(
                self.columns[name].dtype if name in self.columns else np.float64
            )
            for name, value in chunk.items()
        }
        hit_rows = np.flatnonzero(new["return_max"] >= threshold)
        hit_seeds, first = np.unique(new["seed"][hit_rows], return_index=True)
        for seed, row in zip(hit_seeds.tolist(), hit_rows[first].tolist(), strict=True):
            if self.first_hit.get(seed) is None:
                episodes, steps = int(new["train_episodes"][row]), int(new["train_steps"][row])
                self.first_hit[seed] = episodes
                self.first_hit_iteration[seed] = int(new["iteration"][row])
                mask = int(new["hit_sources"][row])
                self.first_hit_detail[seed] = {
                    "steps": steps,
                    "episodes_lower": episodes - int(new["iteration_episodes"][row]) + 1,
                    "steps_lower": steps - int(new["iteration_steps"][row]) + 1,
                    "source": "+".join(s for i, s in enumerate(sources) if mask >> i & 1),
                }
        eval_rows = np.flatnonzero(~np.isnan(new["eval_return_mean"]))[::-1]
        eval_seeds, latest = np.unique(new["seed"][eval_rows], return_index=True)
        for seed, row in zip(eval_seeds.tolist(), eval_rows[latest].tolist(), strict=True):
            self.final_eval[seed] = float(new["eval_return_mean"][row])
        self.columns = {
            name: np.concatenate([self.columns[name], new[name]]) for name in ROW_COLUMNS
        }
        return new

    def mark_solved(self, seeds: int | list[int], solve_score: float) -> None:
        """Each of `seeds` (one or a list) solved at its first evaluation that reached
        `solve_score`, and its confirmation too (a NaN confirmation: none was asked for).

        One pass over the rows for all seeds: the runner marks them at every checkpoint."""
        c = self.columns
        confirm = c["confirm_return_mean"]
        passed = (
            np.isin(c["seed"], seeds)
            & (c["eval_return_mean"] >= solve_score)
            & (np.isnan(confirm) | (confirm >= solve_score))
        )
        rows = np.flatnonzero(passed)  # a seed's rows are in the order of its iterations
        passed_seeds, first = np.unique(c["seed"][rows], return_index=True)
        for seed, row in zip(passed_seeds.tolist(), rows[first].tolist(), strict=True):
            self.solved[seed] = int(c["train_episodes"][row])
            self.solved_detail[seed] = {
                "iteration": int(c["iteration"][row]),
                "steps": int(c["train_steps"][row]),
            }

    def latest(self, count: int) -> dict[int, dict[str, float]]:
        """Each seed's most recent row among the last `count` rows (for the progress bar)."""
        seeds = self.columns["seed"][-count:].tolist()
        means = self.columns["return_mean"][-count:].tolist()
        maxima = self.columns["return_max"][-count:].tolist()
        return {
            seed: {"return_mean": mean, "return_max": best}
            for seed, mean, best in zip(seeds, means, maxima, strict=True)
        }


class CurvesFile:
    """curves.csv of a growing history, each row formatted once: the run rewrites the file at
    every checkpoint, and formatting all of a 100-seed run's rows each time would cost more
    than the chunk (about half a second per 100,000 rows).

    Rows added to the history between two `text` calls must come after the earlier rows of
    their seed, in iterations, as the runner's chunks do."""

    def __init__(self, generational: bool = False):
        self.columns = CURVE_COLUMNS
        if generational:  # one iteration is one generation
            self.columns = (*CURVE_COLUMNS[:2], "generation", *CURVE_COLUMNS[2:])
        self.rows_done = 0
        self.seed_lines: dict[int, str] = {}  # each seed's formatted rows, in iterations

    def text(self, history: History) -> str:
        """curves.csv: one row per seed and iteration, sorted; empty where no evaluation was."""
        c = history.columns
        if len(history) < self.rows_done:
            raise ValueError("the history lost rows since curves.csv was last written")
        new = np.arange(self.rows_done, len(history))
        new = new[np.lexsort((c["iteration"][new], c["seed"][new]))]
        self.rows_done = len(history)

        def cells(name: str) -> list:
            values = c["iteration" if name == "generation" else name][new].tolist()
            if name in _FLOAT_COLUMNS:
                return ["" if v != v else v for v in values]
            return values

        buffer = io.StringIO()
        csv.writer(buffer, lineterminator="\n").writerows(
            zip(*(cells(name) for name in self.columns), strict=True)
        )
        lines = buffer.getvalue().splitlines(keepends=True)
        seeds, starts = np.unique(c["seed"][new], return_index=True)
        ends = [*starts[1:].tolist(), len(lines)][: len(starts)]
        for seed, start, end in zip(seeds.tolist(), starts.tolist(), ends, strict=True):
            self.seed_lines[seed] = self.seed_lines.get(seed, "") + "".join(lines[start:end])
        body = "".join(self.seed_lines[seed] for seed in sorted(self.seed_lines))
        return ",".join(self.columns) + "\n" + body


def curves_csv(history: History, generational: bool = False) -> str:
    """curves.csv of `history` (see `CurvesFile`)."""
    return CurvesFile(generational).text(history)
