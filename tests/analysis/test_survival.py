"""Per-seed times in each unit, read from results as a run writes them (built here by hand)."""

import pytest

from evoac.analysis import survival


def test_solved_is_read_at_common_marks_of_training_episodes(make_run):
    # A2C passes after its 93rd episode, an iteration of 51 episodes after its second (102),
    # one of 250 after its third: all are read on the grid of 50 episodes.
    runs = [make_run("a2c", 1, [1], [93], 200), make_run("vanilla-ea2c", 51, [1], [2], 4)]
    runs.append(make_run("ea2c", 250, [1, 1], [3, None], 4))
    assert [survival.solved_at_marks(run) for run in runs] == [[100], [150], [750, None]]
    assert survival.solved_at_marks(runs[0], marks=1) == [93]


def test_times_are_censored_where_training_ended_in_each_unit(make_run):
    run = make_run("ea2c", 250, [2, None], [3, None], 40)
    for unit, budget in (("episodes", 10_000), ("iterations", 40), ("steps", 100_000)):
        t = survival.times(run, "first_hit", unit)
        assert t.budget == budget and t.censored_at == [budget, budget]
        assert t.events[1] is None
    assert survival.times(run, "first_hit", "iterations").events[0] == 2
    assert survival.times(run, "solved", "episodes").events[0] == 750


def step_budgeted(run, max_steps, max_episodes=0):
    """`run` as a run with a step budget writes it: each seed's steps at its end passed it."""
    run.summary["max_steps"], run.summary["max_episodes"] = max_steps, max_episodes
    for i, seed in enumerate(run.summary["per_seed"]):
        seed["train_steps"] = max_steps + 7 * i
        seed["train_episodes"] -= 2 * i
        seed["iterations"] -= 2 * i
    return run


def test_a_step_budget_is_the_budget_in_steps_and_episodes_are_what_seeds_reached(make_run):
    run = step_budgeted(make_run("a2c", 1, [2, None], [None, None], 40), max_steps=5000)
    budgets = {unit: survival.budget(run, unit) for unit in survival.UNITS}
    assert budgets == {"steps": 5000, "episodes": 38, "iterations": 38}
    t = survival.times(run, "first_hit", "episodes")
    assert t.censored_at == [40, 38] and t.events == [2, None]


def test_an_episode_budget_that_ends_seeds_first_cuts_the_step_budget(make_run):
    run = step_budgeted(make_run("a2c", 1, [None] * 2, [None] * 2, 40), 5000, max_episodes=40)
    run.summary["per_seed"][0]["train_steps"] = 4000  # the episode budget came first
    assert survival.budget(run, "steps") == 4000
    assert survival.budget(run, "episodes") == 38  # the other seed: its step budget first


def test_what_a_seed_reached_past_a_step_budget_is_censored_at_it(make_run):
    run = step_budgeted(make_run("a2c", 1, [None] * 2, [None] * 2, 40), max_steps=5000)
    run.summary["per_seed"][0]["solved_steps"] = 4000
    run.summary["per_seed"][1]["solved_steps"] = 5003  # in the last iteration, past the budget
    t = survival.times(run, "solved", "steps")
    assert t.events == [4000, None] and t.censored_at == [5000, 5000] and t.budget == 5000


def test_source_shares_count_the_seeds_that_hit(make_run):
    run = make_run("vanilla-ea2c", 51, [1, 1, 2, None], [None] * 4, 5)
    for seed, source in zip(
        run.summary["per_seed"], ["es_candidate"] * 2 + ["a2c_episode"], strict=False
    ):
        seed["first_hit_source"] = source
    assert survival.source_shares(run) == pytest.approx(
        {"a2c_episode": 1 / 3, "es_candidate": 2 / 3}
    )
