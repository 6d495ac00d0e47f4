"""Where one A2C step of ea2c's population goes, against the ceiling's rollout at that shape.

    python benchmarks/ea2c_step.py                    # paper preset, 50 learners
    python benchmarks/ea2c_step.py --generations 0,12 # untrained, and 12 generations on

ea2c's ratio to its ceiling (`throughput.py`) is set by one A2C step of its population, run
several times a generation on every device: a rollout of every learner's episode side by side
(to the longest of them) and one vmapped update. For each of `--generations`, this script
trains one seed for that many generations (the episodes lengthen as it learns), then times,
with a copy of that work on every CPU device at once (as a run keeps them all busy), each the
fastest of 5 repeats of `--calls` calls of a program that runs it 20 times in a loop:

- `rollout`: `A2C.sample_episodes` of every learner (what the step records);
- `ceiling`: the benchmark's ceiling lane (`throughput.ceiling_lane`) for the whole horizon
  with the same learners' actors;
- `update`: `A2C.update` of every learner on that batch;
- `step`: `A2C.step` of every learner (rollout and update, as training runs it).

and prints the ratio a run of such steps would have to its ceiling, what it would be with no
update at all, and the update's time that would make it 40%. A whole run mixes the short
episodes of its first generations with long ones, and its steps wait for the longest of their
episodes, so a run's ratio is below that of a late step (`LOG.md`, eighth pass, measures how
far). Timings move between runs on a shared machine: compare within a run.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from throughput import ceiling_lane

import evoac

# The devices and flags of `evoac train` (a CPU device per core), before evoac's modules start
# JAX's backend; importing jax alone does not.
evoac.configure_jax()

from evoac import distributions  # noqa: E402
from evoac.algorithms.hybrids import EvolutionaryHybrid  # noqa: E402
from evoac.algorithms.registry import build_config, get_entry  # noqa: E402
from evoac.envs import make_env  # noqa: E402


def on_every_device(fn: Callable, *args: Any) -> tuple[Callable, tuple]:
    """`fn` jitted to run one copy of `args` on every CPU device at once, and those copies."""
    devices = jax.devices()
    mesh = Mesh(np.array(devices), ("devices",))
    spread = jax.shard_map(
        jax.vmap(fn), mesh=mesh, in_specs=P("devices"), out_specs=P("devices"), check_vma=False
    )
    copies = jax.tree.map(lambda x: jnp.stack([x] * len(devices)), args)
    return jax.jit(spread), jax.device_put(copies, NamedSharding(mesh, P("devices")))


INNER = 20
"""Times a timed program runs its part (a call's dispatch is then a small share)."""


def fastest_call_s(fn: Callable, *args: Any, calls: int) -> float:
    """Seconds per call of `fn(*args)` on every device at once (compiled first), the fastest
    of 5 repeats."""
    fn, args = on_every_device(fn, *args)
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(calls):
            out = fn(*args)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - start) / calls)
    return best


def trained_population(algo: EvolutionaryHybrid, generations: int, key: jax.Array) -> Any:
    """The learners one seed trains in generation `generations` (0: the first population)."""
    init_key, loop_key = jax.random.split(key)

    def run(key):
        keys = jax.random.split(loop_key, generations)
        return jax.lax.scan(lambda state, k: (algo.step(state, k)[0], None), algo.init(key), keys)[
            0
        ]

    return algo.population(jax.jit(run)(init_key))


def report(algo: EvolutionaryHybrid, generations: int, calls: int) -> None:
    """Time one A2C step of the population after `generations` generations and print it."""
    a2c, size, horizon = algo.a2c, algo.config.population_size, algo.horizon
    members = trained_population(algo, generations, jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(1), size)

    sample = jax.vmap(lambda member, key: a2c.sample_episodes(member.actor_params, key, 1))
    batch = jax.jit(sample)(members, keys)

    def choose(params, obs, key):
        return distributions.act(a2c.actor, params, obs, key, greedy=False)

    ceiling = jax.vmap(ceiling_lane(algo.env, algo.env_params, choose, horizon))
    update, step = jax.vmap(a2c.update), jax.vmap(a2c.step)

    # Each timed program runs its part INNER times in a loop, as a run's chunk does, with
    # fresh keys (or the updated learners) every time so that nothing is loop-invariant,
    # and every output used.
    def fresh(keys, i):
        return jax.vmap(jax.random.fold_in, (0, None))(keys, i)

    def rollouts(members, keys):
        def body(total, i):
            return total + sum(
                x.sum() for x in jax.tree.leaves(sample(members, fresh(keys, i)))
            ), None

        return jax.lax.scan(body, 0.0, jnp.arange(INNER))[0]

    def ceilings(params, keys):
        def body(total, i):
            return total + ceiling(params, fresh(keys, i)).sum(), None

        return jax.lax.scan(body, 0.0, jnp.arange(INNER))[0]

    def updates(members, batch):
        return jax.lax.scan(lambda m, _: (update(m, batch)[0], None), members, None, INNER)[0]

    def steps_of(members, keys):
        def body(members, i):
            return step(members, fresh(keys, i))[0], None

        return jax.lax.scan(body, members, jnp.arange(INNER))[0]

    timings = {
        "rollout": fastest_call_s(rollouts, members, keys, calls=calls) / INNER,
        "ceiling": fastest_call_s(ceilings, members.actor_params, keys, calls=calls) / INNER,
        "update": fastest_call_s(updates, members, batch, calls=calls) / INNER,
        "step": fastest_call_s(steps_of, members, keys, calls=calls) / INNER,
    }
    lengths = batch.valid.sum(-1)
    steps, longest = int(lengths.sum()), int(lengths.max())
    print(
        f"{size} learners per device ({jax.device_count()} at once) after {generations} "
        f"generations: episodes of {steps / size:.0f} steps on average, the longest {longest} "
        f"of {horizon}"
    )
    for name, seconds in timings.items():
        print(f"  {name:8s} {seconds * 1e3:6.3f} ms")
    ceiling_rate = size * horizon / timings["ceiling"]
    ratio = steps / timings["step"] / ceiling_rate
    without_update = steps / timings["rollout"] / ceiling_rate
    needed = steps / (0.4 * ceiling_rate) - timings["rollout"]
    print(f"  ours / ceiling {ratio:.0%}; with a free update {without_update:.0%}")
    if needed > 0:
        print(f"  40% needs the update at {needed * 1e3:.3f} ms (the rollout as measured)")
    else:
        print("  40% is out of reach here even with a free update (the episodes' lengths differ)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--generations", default="0,3,12", help="comma-separated training lengths to time after"
    )
    parser.add_argument("--calls", type=int, default=10, help="calls per timed repeat")
    opts = parser.parse_args()
    try:
        counts = [int(part) for part in opts.generations.split(",")]
    except ValueError:
        parser.error(f"--generations {opts.generations!r}: expected integers like 0,3,12")
    if opts.calls < 1:
        parser.error(f"--calls {opts.calls}: expected 1 or more")
    if any(count < 0 for count in counts):
        parser.error(f"--generations {opts.generations!r}: counts must be 0 or more")

    env, env_params, spec = make_env("CartPole-v0")
    algo = get_entry("ea2c").build(build_config("ea2c", "paper"), env, env_params, spec.horizon)
    for count in counts:
        report(algo, count, opts.calls)


if __name__ == "__main__":
    main()
