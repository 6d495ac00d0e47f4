"""Per-seed times in each unit, read from results as a run writes them (built here by hand)."""

import numpy as np
import pytest

from evoac import survival, verdict
from evoac.analysis import RunResults


def make_run(algo, per_iteration, hits, solves, budget_iterations, variant="", steps=10):
    """A finished run whose seed i first hits at iteration hits[i] and passes its evaluations
    from iteration solves[i] on (None: never); every seed trains its whole budget."""
    num_seeds, its = len(hits), budget_iterations
    iteration = np.arange(1, its + 1, dtype=float)
    episodes = np.tile(iteration * per_iteration, (num_seeds, 1))
    evaluation = np.array(
        [np.where(iteration >= (s or its + 1), 200.0, 100.0) for s in solves], dtype=float
    )
    per_seed = [
        {
            "seed": i,
            "first_hit_episodes": None if h is None else h * per_iteration,
            "first_hit_iteration": h,
            "first_hit_steps": None if h is None else h * per_iteration * steps,
            "solved_episodes": None if s is None else s * per_iteration,
            "solved_iteration": s,
            "solved_steps": None if s is None else s * per_iteration * steps,
            "train_episodes": its * per_iteration,
            "iterations": its,
            "train_steps": its * per_iteration * steps,
            "status": "budget",
        }
        for i, (h, s) in enumerate(zip(hits, solves, strict=True))
    ]
    summary = {
        "algo": algo,
        "preset": "paper",
        "variant": variant or "sampled",
        "variants": ["greedy", "sampled"] if variant else ["sampled"],
        "env": "CartPole-v0",
        "seeds": list(range(num_seeds)),
        "solve_score": 195.0,
        "max_episodes": its * per_iteration,
        "episodes_per_iteration": per_iteration,
        "per_seed": per_seed,
    }
    curves = {
        "train_episodes": episodes,
        "train_steps": episodes * steps,
        "eval_return_mean": evaluation,
        "confirm_return_mean": np.full_like(evaluation, np.nan),
    }
    return RunResults(None, summary, {}, iteration.astype(int), curves)


def test_solved_is_read_at_common_marks_of_training_episodes():
    # A2C passes after its 93rd episode, an iteration of 51 episodes after its second (102),
    # one of 250 after its third: all are read on the grid of 50 episodes.
    runs = [make_run("a2c", 1, [1], [93], 200), make_run("vanilla-ea2c", 51, [1], [2], 4)]
    runs.append(make_run("ea2c", 250, [1, 1], [3, None], 4))
    assert [survival.solved_at_marks(run) for run in runs] == [[100], [150], [750, None]]
    assert survival.solved_at_marks(runs[0], marks=1) == [93]


def test_times_are_censored_where_training_ended_in_each_unit():
    run = make_run("ea2c", 250, [2, None], [3, None], 40)
    for unit, budget in (("episodes", 10_000), ("iterations", 40), ("steps", 100_000)):
        t = survival.times(run, "first_hit", unit)
        assert t.budget == budget and t.censored_at == [budget, budget]
        assert t.events[1] is None
    assert survival.times(run, "first_hit", "iterations").events[0] == 2
    assert survival.times(run, "solved", "episodes").events[0] == 750


def test_source_shares_count_the_seeds_that_hit():
    run = make_run("vanilla-ea2c", 51, [1, 1, 2, None], [None] * 4, 5)
    for seed, source in zip(
        run.summary["per_seed"], ["es_candidate"] * 2 + ["a2c_episode"], strict=False
    ):
        seed["first_hit_source"] = source
    assert survival.source_shares(run) == pytest.approx(
        {"a2c_episode": 1 / 3, "es_candidate": 2 / 3}
    )


def paper_runs(ea2c_hits):
    """40 seeds of the paper's four systems: A2C hits in 90-110 iterations, ES and Vanilla
    E-A2C hit and solve late, E-A2C as given (episodes per iteration as in the paper)."""
    rng = np.random.default_rng(0)
    n = 40

    def draw(lo, hi):
        return [int(v) for v in rng.integers(lo, hi, n)]

    return [
        make_run("a2c", 1, draw(90, 110), draw(120, 160), 10_000),
        make_run("es", 50, draw(20, 60), [None] * n, 200, "greedy"),
        make_run("vanilla-ea2c", 51, draw(5, 15), draw(80, 150), 196, "greedy"),
        make_run("ea2c", 250, ea2c_hits, draw(6, 9), 40),
    ]


def test_verdict_judges_each_claim_per_unit_and_seed_block():
    rows = verdict.judge(paper_runs([2] * 40))
    cell = {(r["claim"], r["measure"], r["unit"], r["variant"]): r for r in rows}
    # In episodes A2C (100) beats Vanilla E-A2C (about 500): the claim fails...
    vanilla = cell["Vanilla E-A2C beats both standalone methods", "first_hit", "episodes", "greedy"]
    assert vanilla["verdict"] == "fails" and vanilla["weakest_pair"] == "vanilla-ea2c < a2c"
    # ...and in iterations (10 against 100) it holds, in both blocks of 20 seeds.
    vanilla = cell[
        "Vanilla E-A2C beats both standalone methods", "first_hit", "iterations", "greedy"
    ]
    assert vanilla["verdict"] == "holds" and (vanilla["blocks"], vanilla["blocks_agreeing"]) == (
        2,
        2,
    )
    # ES never solves: slower than both on solved, in either unit.
    for unit in ("episodes", "iterations"):
        assert cell["ES is the slowest", "solved", unit, "greedy"]["verdict"] == "holds"
    # Only greedy ES runs here: no sampled verdicts.
    assert {r["variant"] for r in rows} == {"greedy"}


def test_a_claim_fails_on_a_reversed_pair_and_holds_only_when_every_pair_does():
    runs = paper_runs([None] * 40)  # E-A2C never hits in its 40 iterations
    rows = verdict.judge(runs)
    cell = {(r["claim"], r["measure"], r["unit"]): r for r in rows}
    # Against ES (hits at 20-60 iterations, cut at E-A2C's 40): ties and hits, but E-A2C loses.
    assert cell["E-A2C converges quickest", "first_hit", "iterations"]["verdict"] == "fails"
    assert verdict._claim_verdict(["holds", "undecided"]) == "undecided"
    assert verdict._claim_verdict(["holds", "reversed"]) == "fails"
    assert verdict._pair_verdict({"p_improvement": 0.9, "ci95": [0.8, 1.0], "p_value": 0.2}) == (
        "undecided"
    )
