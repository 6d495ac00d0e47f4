"""The paper's claims, judged from results files in each unit, variant and measure.

A claim is a list of pairs "A needs less than B". A pair holds when P(A < B) (censored at the
pair's common budget, `reproduce.comparisons`) has a 95% CI above 0.5 and a Mann-Whitney
p-value below `SIGNIFICANCE`, is reversed when the CI is below 0.5 (same p-value), and is
undecided otherwise. A claim holds when every pair holds, fails when any
pair is reversed, and is undecided otherwise. The same judgement on disjoint blocks of
`BLOCK_SEEDS` seeds says how stable the verdict is over seed sets.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from evoac import analysis
from evoac.algorithms.registry import VARIANTS, get_entry, variants
from evoac.analysis import RunResults, survival
from evoac.analysis.survival import MEASURES
from evoac.config import from_dict

BLOCK_SEEDS = 20
JUDGED_UNITS = ("episodes", "iterations")


@dataclass(frozen=True)
class Claim:
    name: str
    quote: str
    pairs: tuple[tuple[str, str], ...]  # (faster, slower) algorithm names


CLAIMS = (
    Claim(
        "ES is the slowest",
        "We expect the ES algorithm to take the longest time to reach a reward of 200 (3.1.1)",
        (("a2c", "es"), ("vanilla-ea2c", "es")),
    ),
    Claim(
        "Vanilla E-A2C beats both standalone methods",
        "it performs better than both the standalone algorithms (3.1.1)",
        (("vanilla-ea2c", "a2c"), ("vanilla-ea2c", "es")),
    ),
    Claim(
        "E-A2C converges quickest",
        "the evolutionary A2C is ... the quickest to converge (4)",
        (("ea2c", "a2c"), ("ea2c", "es"), ("ea2c", "vanilla-ea2c")),
    ),
)

COLUMNS = (
    "claim",
    "preset",
    "measure",
    "unit",
    "variant",
    "verdict",
    "weakest_pair",
    "p_improvement",
    "ci95_lo",
    "ci95_hi",
    "mannwhitney_p",
    "blocks",
    "blocks_agreeing",
)


SIGNIFICANCE = 0.05


def _pair_verdict(p: dict) -> str:
    if p["p_improvement"] is None or p["p_value"] >= SIGNIFICANCE:
        return "undecided"
    if p["ci95"][0] > 0.5:
        return "holds"
    return "reversed" if p["ci95"][1] < 0.5 else "undecided"


def _claim_verdict(pair_verdicts: Sequence[str]) -> str:
    if "reversed" in pair_verdicts:
        return "fails"
    return "holds" if all(v == "holds" for v in pair_verdicts) else "undecided"


def _pick(runs: Sequence[RunResults], algo: str, preset: str, variant: str) -> RunResults | None:
    """The run of `algo` with `preset` in `variant`, or in the only variant its settings have
    (A2C samples); None if there is no such run."""
    for run in runs:
        if run.algo != algo or run.summary.get("preset") != preset:
            continue
        if run.summary.get("variant") == variant or len(_variants(run)) == 1:
            return run
    return None


def _variants(run: RunResults) -> tuple[str, ...]:
    """The variants the run's settings can run (from its config where the summary is older)."""
    if "variants" in run.summary:
        return tuple(run.summary["variants"])
    config = from_dict(get_entry(run.algo).config_cls, run.config.get("algo_config"))
    return variants(run.algo, config)


def _judge(
    runs: dict[str, RunResults], claim: Claim, measure: str, unit: str, seeds: slice
) -> tuple[str, dict | None, str]:
    """`(verdict, weakest pair's statistic, its label)` of `claim` on the seeds in `seeds`."""
    verdicts, weakest, label = [], None, ""
    for faster, slower in claim.pairs:
        a = survival.times(runs[faster], measure, unit)
        b = survival.times(runs[slower], measure, unit)
        stat = analysis.probability_of_improvement(
            a.events[seeds], b.events[seeds], budget=min(a.budget, b.budget)
        )
        verdicts.append(_pair_verdict(stat))
        if weakest is None or (stat["p_improvement"] or 0) < (weakest["p_improvement"] or 0):
            weakest, label = stat, f"{faster} < {slower}"
    return _claim_verdict(verdicts), weakest, label


def judge(runs: Sequence[RunResults]) -> list[dict[str, Any]]:
    """Every claim x preset x measure x unit x variant that the runs can decide."""
    rows = []
    presets = sorted({r.summary.get("preset", "") for r in runs})
    for claim in CLAIMS:
        algos = {name for pair in claim.pairs for name in pair}
        for preset in presets:
            for variant in VARIANTS:
                picked = {a: _pick(runs, a, preset, variant) for a in algos}
                if any(r is None for r in picked.values()):
                    continue
                num_seeds = min(len(r.summary["seeds"]) for r in picked.values())
                blocks = num_seeds // BLOCK_SEEDS if num_seeds >= 2 * BLOCK_SEEDS else 0
                for measure in MEASURES:
                    for unit in JUDGED_UNITS:
                        verdict, stat, label = _judge(picked, claim, measure, unit, slice(None))
                        agreeing = sum(
                            _judge(
                                picked,
                                claim,
                                measure,
                                unit,
                                slice(b * BLOCK_SEEDS, (b + 1) * BLOCK_SEEDS),
                            )[0]
                            == verdict
                            for b in range(blocks)
                        )
                        rows.append(
                            {
                                "claim": claim.name,
                                "preset": preset,
                                "measure": measure,
                                "unit": unit,
                                "variant": variant,
                                "verdict": verdict,
                                "weakest_pair": label,
                                "p_improvement": stat["p_improvement"],
                                "ci95_lo": stat["ci95"][0],
                                "ci95_hi": stat["ci95"][1],
                                "mannwhitney_p": stat["p_value"],
                                "blocks": blocks,
                                "blocks_agreeing": agreeing if blocks else None,
                            }
                        )
    return rows


def markdown(rows: Sequence[dict], num_seeds: int) -> str:
    """The verdict table: a row per claim, preset and measure; a column per unit and variant."""
    if not rows:
        return "No claim of the paper can be judged from these runs.\n"
    columns = [(u, v) for u in JUDGED_UNITS for v in VARIANTS]
    out = [
        f"## Do the paper's claims hold? ({num_seeds} seeds)\n",
        "Each cell: the verdict, then the weakest of the claim's pairs as P(A < B) [95% CI] "
        "(censored at the pair's common budget) and, where there are blocks of "
        f"{BLOCK_SEEDS} disjoint seeds, how many of them give the same verdict. Holds: every "
        f"pair's CI is above 0.5 with Mann-Whitney p < {SIGNIFICANCE}; fails: some pair's CI "
        "is below 0.5 with that p; undecided: neither. "
        "Variant: greedy or sampled ES candidates (A2C and E-A2C with its paper preset have "
        "one variant: their episodes sample).\n",
        "| claim | preset | measure | " + " | ".join(f"{u}, {v}" for u, v in columns) + " |",
        "|---|---|---|" + "---|" * len(columns),
    ]
    cells: dict[tuple, dict] = {}
    for r in rows:
        cells.setdefault((r["claim"], r["preset"], r["measure"]), {})[r["unit"], r["variant"]] = r
    for (claim, preset, measure), by_column in cells.items():
        texts = []
        for column in columns:
            r = by_column.get(column)
            if r is None or r["p_improvement"] is None:
                texts.append("–")
                continue
            text = (
                f"**{r['verdict']}**: {r['weakest_pair']} {r['p_improvement']:.2f} "
                f"[{r['ci95_lo']:.2f}, {r['ci95_hi']:.2f}]"
            )
            if r["blocks"]:
                text += f"; {r['blocks_agreeing']}/{r['blocks']} blocks"
            texts.append(text)
        out.append(f"| {claim} | {preset} | {measure} | " + " | ".join(texts) + " |")
    return "\n".join(out) + "\n"
