"""Whole-episode rollouts.

A rollout steps one episode in a `while_loop` that stops as soon as the episode, or under
`vmap` every episode of the batch, has ended: the masked tail after the longest episode is
never computed. Two small `custom_vmap` helpers keep that loop cheap when batched (an
unbatched loop condition and step counter, plain update-slices for the trajectory buffers),
and a few process-wide settings (`evoac.jax_setup`) make the CPU programs compile and
run faster (see benchmarks/README.md). Where only returns are needed, many episodes can instead
take turns on a few lanes (`queued_episode_returns`, ES generations), the same episodes step
for step.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import custom_batching


class Trajectory(NamedTuple):
    """One episode padded to the horizon; `valid[t]` is False after the episode ended.

    Rows after the end are zero (the reward included), so they add nothing to any sum.
    """

    obs: jax.Array  # [T, obs_dim]
    actions: jax.Array  # [T]
    rewards: jax.Array  # [T], zero where not valid
    valid: jax.Array  # [T] bool
    terminated: jax.Array  # [T] bool: natural end at step t
    truncated: jax.Array  # [T] bool: time limit at step t (and not terminated)
    next_obs: jax.Array  # [T, obs_dim]: observation after step t, before any reset

    @property
    def episode_return(self) -> jax.Array:
        return self.rewards.sum(-1)

    @property
    def length(self) -> jax.Array:
        return self.valid.sum(-1).astype(jnp.int32)


PolicyFn = Callable[[jax.Array, jax.Array], jax.Array]
"""`policy(obs, key) -> action` for a single observation."""


@custom_batching.custom_vmap
def _any_lane(x: jax.Array) -> jax.Array:
    """`x` for one episode; under `vmap`, whether it holds in *any* lane (an unbatched value).

    Used only as the loop condition of a rollout: the loop runs while some episode of the
    batch is still going, and each lane masks the steps after its own end, so every lane's
    result is exactly what it would be alone. Keeping the condition unbatched keeps the step
    counter unbatched too: the buffers are written with plain dynamic-update-slices, and JAX
    adds no per-lane select of the whole loop state at every iteration.
    """
    return x


@_any_lane.def_vmap
def _any_lane_vmap(axis_size: int, in_batched: list[bool], x: jax.Array) -> tuple[jax.Array, bool]:
    (batched,) = in_batched
    # Call back in, so that an enclosing vmap (seeds around episodes) reduces its axis too.
    return _any_lane(jnp.any(x, axis=0) if batched else x), False


@functools.cache
def _write_row(axis: int) -> Callable[[jax.Array, jax.Array, jax.Array], jax.Array]:
    """`buffer` with `row` written at index `t` of `axis`, batched as a plain update-slice.

    JAX batches `dynamic_update_slice` as a scatter, even for an index shared by every lane;
    inside a rollout loop the index (the step counter) is shared, so the batched write stays a
    single dynamic-update-slice over all lanes, one axis further in per enclosing vmap.
    """

    @custom_batching.custom_vmap
    def write(buffer: jax.Array, row: jax.Array, t: jax.Array) -> jax.Array:
        return jax.lax.dynamic_update_index_in_dim(buffer, row, t, axis)

    @write.def_vmap
    def _write_vmap(axis_size, in_batched, buffer, row, t):
        buffer_batched, row_batched, t_batched = in_batched
        if t_batched:  # lanes at different steps: JAX's own (scatter) batching
            return jax.vmap(write.fun)(
                *(
                    x if b else jnp.broadcast_to(x, (axis_size, *jnp.shape(x)))
                    for x, b in zip((buffer, row, t), in_batched, strict=True)
                )
            ), True
        if not buffer_batched:
            buffer = jnp.broadcast_to(buffer, (axis_size, *buffer.shape))
        if not row_batched:
            row = jnp.broadcast_to(row, (axis_size, *row.shape))
        return _write_row(axis + 1)(buffer, row, t), True

    return write


def _episode_keys(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """An episode's reset, policy and environment keys (one place, so that a queued episode
    is the episode `_episode_loop` runs)."""
    reset_key, run_key = jax.random.split(key)
    return (reset_key, *jax.random.split(run_key))


def _episode_loop(
    env: Any,
    env_params: Any,
    policy: PolicyFn,
    key: jax.Array,
    horizon: int,
    record: Callable[..., Any],
    init_acc: Any,
) -> Any:
    """Step one episode in a `while_loop` that stops when it (under vmap: every lane) ended.

    Step `t` draws the policy key `fold_in(policy_key, t)` and the environment key
    `fold_in(env_key, t)`, so a lane's episode does not depend on when the loop stops.
    `record(acc, t, valid, obs, action, reward, terminated, truncated, next_obs)` folds each
    step into the accumulator; it must ignore the steps that are not `valid`. A finished lane
    keeps stepping (lock-step work that is masked away) rather than paying for a select of its
    whole environment state at every step.
    """
    reset_key, policy_key, env_key = _episode_keys(key)
    obs, state = env.reset_env(reset_key, env_params)

    def cond(carry):
        t, _, _, done, _ = carry
        return _any_lane(~done) & (t < horizon)

    def body(carry):
        t, obs, state, done, acc = carry
        action = policy(obs, jax.random.fold_in(policy_key, t))
        next_obs, state, reward, terminated, _ = env.step_env(
            jax.random.fold_in(env_key, t), state, action, env_params
        )
        truncated = env.is_truncated(state, env_params) & ~terminated
        acc = record(acc, t, ~done, obs, action, reward, terminated, truncated, next_obs)
        return t + 1, next_obs, state, done | terminated | truncated, acc

    carry = (jnp.int32(0), obs, state, jnp.bool_(False), init_acc)
    return jax.lax.while_loop(cond, body, carry)[-1]


def rollout(
    env: Any, env_params: Any, policy: PolicyFn, key: jax.Array, horizon: int
) -> Trajectory:
    """Run one whole episode of `policy`, padded to `horizon` steps.

    The environment is stepped without auto-reset; steps after the episode ended are masked:
    zero everywhere, `valid` False, never counted. The loop stops once the episode (under
    vmap: every episode of the batch) has ended, so the masked tail costs nothing.
    """
    obs, state = jax.eval_shape(env.reset_env, key, env_params)
    action = jax.eval_shape(policy, obs, key)
    reward = jax.eval_shape(lambda s, a: env.step_env(key, s, a, env_params), state, action)[2]
    buffers = tuple(jnp.zeros((horizon, *x.shape), x.dtype) for x in (obs, action, reward))
    # Only what varies along the episode is written per step; the flags and next_obs follow
    # from the length, how the episode ended, and its last observation.
    init = (buffers, jnp.int32(0), jnp.bool_(False), jnp.bool_(False), jnp.zeros_like(obs))

    def record(acc, t, valid, obs, action, reward, terminated, truncated, next_obs):
        buffers, length, term_end, trunc_end, last_obs = acc
        rows = (obs, action, reward)
        buffers = tuple(
            _write_row(0)(buf, jnp.where(valid, x, jnp.zeros_like(x)), t)
            for buf, x in zip(buffers, rows, strict=True)
        )
        return (
            buffers,
            length + valid,
            term_end | (valid & terminated),
            trunc_end | (valid & truncated),
            jnp.where(valid, next_obs, last_obs),
        )

    acc = _episode_loop(env, env_params, policy, key, horizon, record, init)
    (obs_buf, action_buf, reward_buf), length, term_end, trunc_end, last_obs = acc
    steps = jnp.arange(horizon)
    valid = steps < length
    last = steps == length - 1

    def rows(mask):  # [T] -> broadcastable against [T, *obs_shape]
        return mask.reshape(mask.shape + (1,) * (obs_buf.ndim - 1))

    shifted = jnp.concatenate([obs_buf[1:], jnp.zeros_like(obs_buf[:1])])
    next_obs = jnp.where(rows(last), last_obs, jnp.where(rows(valid & ~last), shifted, 0))
    return Trajectory(
        obs=obs_buf,
        actions=action_buf,
        rewards=reward_buf,
        valid=valid,
        terminated=last & term_end,
        truncated=last & trunc_end,
        next_obs=next_obs,
    )


def episode_returns(
    env: Any, env_params: Any, policy: PolicyFn, key: jax.Array, horizon: int, num_episodes: int
) -> tuple[jax.Array, jax.Array]:
    """Run `num_episodes` independent episodes in parallel; return `(returns, lengths)`.

    Episode `i` is exactly `rollout(..., jax.random.split(key, num_episodes)[i], horizon)`,
    without storing its trajectory.
    """

    def record(acc, t, valid, obs, action, reward, *_):
        ret, length = acc
        return ret + jnp.where(valid, reward, jnp.zeros_like(reward)), length + valid

    def one(k):
        init = (jnp.float32(0.0), jnp.int32(0))
        return _episode_loop(env, env_params, policy, k, horizon, record, init)

    return jax.vmap(one)(jax.random.split(key, num_episodes))


QUEUE_BLOCK = 8
"""Steps a queue's lanes run between two hand-overs (see `queued_episode_returns`)."""
QUEUE_MIN_LANES = 16
"""Fewest lanes a queue runs on (at most one per episode)."""


def queued_episode_returns(
    env: Any,
    env_params: Any,
    policy: Callable[[Any, jax.Array, jax.Array], jax.Array],
    params: Any,
    keys: jax.Array,
    horizon: int,
    lanes: int,
) -> tuple[jax.Array, jax.Array]:
    """`(returns, lengths)` of one episode per key, run on a few lanes that take turns.

    Episode `i` acts with `policy(params_i, obs, key)`, where `params_i` is row `i` of every
    leaf of `params`, and is exactly episode `i` of `episode_returns` with `keys[i]` (same
    keys, same steps). Side by side, a batch of episodes lasts as long as its longest: an ES
    generation whose candidates mostly fall early still runs the horizon wide. Here each lane
    runs one episode at a time and, every `QUEUE_BLOCK` steps, the lanes whose episode has
    ended record it and start the next episodes nobody has started, until all have ended.

    Under `vmap` the batch shares one queue (its episodes on `lanes` lanes per member of the
    batch, at least `QUEUE_MIN_LANES`): a group of seeds keeps its lanes busy until all its
    episodes are done, rather than each seed waiting for its own longest episode.
    """
    return _queue(env, env_params, policy, horizon, lanes)(params, keys)


def _queue(env: Any, env_params: Any, policy: Callable, horizon: int, lanes: int) -> Callable:
    @custom_batching.custom_vmap
    def run(params, keys):
        return _run_queue(env, env_params, policy, params, keys, horizon, lanes)

    @run.def_vmap
    def _run_vmap(axis_size, in_batched, params, keys):
        params_batched, keys_batched = in_batched

        def merge(x, batched):  # the batch axis into the episode axis
            x = x if batched else jnp.broadcast_to(x, (axis_size, *x.shape))
            return x.reshape(-1, *x.shape[2:])

        per_member = keys.shape[1] if keys_batched else keys.shape[0]
        # Calls back in, so that an enclosing vmap merges its axis too.
        returns, lengths = _queue(env, env_params, policy, horizon, lanes * axis_size)(
            jax.tree.map(merge, params, params_batched), merge(keys, keys_batched)
        )
        shape = (axis_size, per_member)
        return (returns.reshape(shape), lengths.reshape(shape)), (True, True)

    return run


def _run_queue(
    env: Any,
    env_params: Any,
    policy: Callable,
    params: Any,
    keys: jax.Array,
    horizon: int,
    lanes: int,
) -> tuple[jax.Array, jax.Array]:
    num_episodes = keys.shape[0]
    lanes = min(max(lanes, QUEUE_MIN_LANES), num_episodes)
    idle = num_episodes  # the episode index of a lane with nothing left to run

    reset_keys, policy_keys, env_keys = jax.vmap(_episode_keys)(keys)
    start_obs, start_state = jax.vmap(env.reset_env, in_axes=(0, None))(reset_keys, env_params)

    def episode_start(index):  # what a lane needs to run episode `index` from its first step
        rows = jnp.minimum(index, num_episodes - 1)
        take = lambda tree: jax.tree.map(lambda x: x[rows], tree)  # noqa: E731
        return {
            "params": take(params),
            "policy_key": policy_keys[rows],
            "env_key": env_keys[rows],
            "obs": start_obs[rows],
            "state": take(start_state),
        }

    def lane_step(lane, t):
        action = policy(lane["params"], lane["obs"], jax.random.fold_in(lane["policy_key"], t))
        obs, state, reward, terminated, _ = env.step_env(
            jax.random.fold_in(lane["env_key"], t), lane["state"], action, env_params
        )
        ended = terminated | env.is_truncated(state, env_params) | (t + 1 >= horizon)
        return lane | {"obs": obs, "state": state}, reward, ended

    # Jitted, so that the block's unrolled steps trace and lower it once (shorter start-up);
    # XLA inlines the calls, so the program is the same.
    lanes_step = jax.jit(jax.vmap(lane_step))

    def cond(carry):
        return _any_lane(carry["finished"] < num_episodes)

    def body(carry):
        lane, t, ret, running = carry["lane"], carry["t"], carry["ret"], carry["running"]
        for _ in range(QUEUE_BLOCK):  # an ended episode's lane steps on, masked, till the end
            lane, reward, ended = lanes_step(lane, t)
            ret = jnp.where(running, ret + reward, ret)
            t = jnp.where(running, t + 1, t)
            running = running & ~ended
        done = ~running & (carry["index"] < idle)
        # Return and length in one scatter: XLA's CPU scatter is a loop over the lanes.
        slot = jnp.where(done, carry["index"], idle)  # out of bounds: dropped
        row = jnp.stack([ret, t.astype(ret.dtype)], -1)  # lengths <= horizon: exact as floats
        results = carry["results"].at[slot].set(row, mode="drop")
        next_index = carry["waiting"] + jnp.cumsum(done) - 1
        index = jnp.where(done, jnp.minimum(next_index, idle), carry["index"])

        def restart(fresh, old):
            return jnp.where(done.reshape(done.shape + (1,) * (fresh.ndim - 1)), fresh, old)

        count = done.sum(dtype=jnp.int32)
        return {
            "lane": jax.tree.map(restart, episode_start(index), lane),
            "index": index,
            "running": running | (done & (index < idle)),
            "t": jnp.where(done, 0, t),
            "ret": jnp.where(done, jnp.zeros_like(ret), ret),
            "waiting": carry["waiting"] + count,
            "results": results,
            "finished": carry["finished"] + count,
        }

    index = jnp.arange(lanes)
    lane = episode_start(index)
    one_lane = jax.tree.map(lambda x: x[0], lane)
    reward = jax.eval_shape(lambda lane: lane_step(lane, jnp.int32(0))[1], one_lane)
    carry = {
        "lane": lane,
        "index": index,
        "running": jnp.ones(lanes, bool),
        "t": jnp.zeros(lanes, jnp.int32),
        "ret": jnp.zeros(lanes, reward.dtype),
        "waiting": jnp.int32(lanes),
        "results": jnp.zeros((num_episodes, 2), reward.dtype),
        "finished": jnp.int32(0),
    }
    carry = jax.lax.while_loop(cond, body, carry)
    results = carry["results"]
    return results[:, 0], results[:, 1].astype(jnp.int32)
