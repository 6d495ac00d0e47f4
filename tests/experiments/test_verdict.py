"""The paper's claims judged per unit, variant and seed block, on runs built by hand."""

import numpy as np

from evoac.experiments import verdict


def paper_runs(make_run, ea2c_hits):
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


def test_verdict_judges_each_claim_per_unit_and_seed_block(make_run):
    rows = verdict.judge(paper_runs(make_run, [2] * 40))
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


def test_a_claim_fails_on_a_reversed_pair_and_holds_only_when_every_pair_does(make_run):
    runs = paper_runs(make_run, [None] * 40)  # E-A2C never hits in its 40 iterations
    rows = verdict.judge(runs)
    cell = {(r["claim"], r["measure"], r["unit"]): r for r in rows}
    # Against ES (hits at 20-60 iterations, cut at E-A2C's 40): ties and hits, but E-A2C loses.
    assert cell["E-A2C converges quickest", "first_hit", "iterations"]["verdict"] == "fails"
    assert verdict._claim_verdict(["holds", "undecided"]) == "undecided"
    assert verdict._claim_verdict(["holds", "reversed"]) == "fails"
    assert verdict._pair_verdict({"p_improvement": 0.9, "ci95": [0.8, 1.0], "p_value": 0.2}) == (
        "undecided"
    )
