"""Each seed's time to first hit and to solved, in each unit, censored where it never got there.

A seed that did not reach a criterion is right-censored where its training ended: at the
budget, or earlier if it diverged. Times are read from results files only (`RunResults`):

- episodes: cumulative training episodes. First hit at the end of the iteration that made
  it; solved at the first of the marks every `SOLVED_MARKS` training episodes, the same for
  every algorithm, by which an evaluation had passed.
- iterations: iterations done, every algorithm evaluated after every iteration (where the run
  was; `iterations_per_evaluation` in its summary says so).
- steps: cumulative training env steps, at the same iteration as the iterations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from evoac.analysis import RunResults

UNITS = ("episodes", "iterations", "steps")
MEASURES = ("first_hit", "solved")
SOLVED_MARKS = 50
"""Training episodes between the common marks at which solved is read in episodes."""

_PER_SEED_KEY = {
    ("first_hit", "episodes"): "first_hit_episodes",
    ("first_hit", "iterations"): "first_hit_iteration",
    ("first_hit", "steps"): "first_hit_steps",
    ("solved", "iterations"): "solved_iteration",
    ("solved", "steps"): "solved_steps",
}
_FOLLOW_UP_KEY = {"episodes": "train_episodes", "iterations": "iterations", "steps": "train_steps"}


@dataclass(frozen=True)
class Times:
    """Per-seed times of one measure in one unit: `events[i]` None where seed i was censored
    at `censored_at[i]`; `budget` is where the run's comparisons in this unit are cut."""

    events: list[float | None]
    censored_at: list[float]
    budget: float


def solved_at_marks(run: RunResults, marks: int = SOLVED_MARKS) -> list[int | None]:
    """Per seed, the first multiple of `marks` training episodes by which an evaluation of
    the seed's policy had passed (its solve, `solved_episodes`, rounded up), else None.

    Read so, every algorithm is solved on the same grid of episodes, though its evaluations
    come at the ends of its own iterations (1 episode apart for A2C, 250 for E-A2C).
    """
    solved = [p["solved_episodes"] for p in run.summary["per_seed"]]
    return [None if v is None else int(math.ceil(v / marks) * marks) for v in solved]


def times(run: RunResults, measure: str, unit: str, marks: int = SOLVED_MARKS) -> Times:
    """The per-seed `Times` of `measure` (first_hit, solved) in `unit` for one run."""
    per_seed = run.summary["per_seed"]
    if (measure, unit) == ("solved", "episodes"):
        events = solved_at_marks(run, marks)
    else:
        events = [p.get(_PER_SEED_KEY[measure, unit]) for p in per_seed]
    censored_at = [float(p[_FOLLOW_UP_KEY[unit]]) for p in per_seed]
    cut = budget(run, unit)
    if unit == "steps" and run.summary.get("max_steps", 0):
        # A seed's last iteration may overshoot a step budget: what it reached past the
        # budget is not within it, so such a seed is censored there like one that never got.
        late = [e is not None and e > cut for e in events]
        events = [None if past else e for e, past in zip(events, late, strict=True)]
        censored_at = [
            min(c, cut) if past else c for c, past in zip(censored_at, late, strict=True)
        ]
    return Times(events, censored_at, cut)


def budget(run: RunResults, unit: str) -> float:
    """How far every seed of the run was followed in `unit`, had it not stopped early.

    Episodes: the training-episode budget; iterations: the iterations that budget holds;
    steps: the step budget (`max_steps`) where the run had one, else the fewest steps a seed
    that trained to the end took (the most of any seed if none did), since steps per episode
    vary. A unit whose budget the run did not set (episodes or iterations of a run with a
    step budget alone), and a step budget that the episode budget cut first, are read the
    same way as steps without a budget: from what the seeds that trained to the end reached.
    """
    summary = run.summary
    max_episodes, max_steps = summary["max_episodes"], summary.get("max_steps", 0)
    if unit == "episodes" and max_episodes and not max_steps:
        return float(max_episodes)
    if unit == "iterations" and max_episodes and not max_steps:
        return float(max_episodes // summary["episodes_per_iteration"])
    per_seed = summary["per_seed"]
    reached = [p[_FOLLOW_UP_KEY[unit]] for p in per_seed if p["status"] == "budget"]
    if unit == "steps" and max_steps:
        return float(min([max_steps, *reached]))
    return float(min(reached) if reached else max(p[_FOLLOW_UP_KEY[unit]] for p in per_seed))


def source_shares(run: RunResults) -> dict[str, float]:
    """Share of the seeds' first hits made by each kind of training episode (summary's
    `episode_sources`; 'a+b' when both hit in the same iteration)."""
    sources = [p.get("first_hit_source") for p in run.summary["per_seed"]]
    hits = [s for s in sources if s]
    return {s: hits.count(s) / len(hits) for s in sorted(set(hits))} if hits else {}
