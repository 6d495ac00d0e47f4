"""Environments: specs (id, factory, action space, horizon, thresholds, Gymnasium twin) and
whole-episode rollouts.

An `EnvSpec` builds its env (`spec.make()`, gymnax-interface) and says whether a Gymnasium
twin exists; the built-in ids are Gymnasium's, so a policy trained here can be checked there.
`CartPole-v0` is gymnax CartPole with a 200-step limit: the paper's task.

A rollout steps one episode in a `while_loop` that stops as soon as the episode, or under
`vmap` every episode of the batch, has ended: the masked tail after the longest episode is
never computed. Two small `custom_vmap` helpers keep that loop cheap when batched (an
unbatched loop condition and step counter, plain update-slices for the trajectory buffers),
and a few process-wide settings at the end of this module make the CPU programs compile and
run faster (see benchmarks/README.md). Where only returns are needed, many episodes can instead
take turns on a few lanes (`queued_episode_returns`, ES generations), the same episodes step
for step.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import math
import sys
import types
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple


class _ImportOnFirstUse(types.ModuleType):
    """Stands in for a module until an attribute of it is asked for, then imports it."""

    def __getattr__(self, attribute: str) -> Any:
        if sys.modules.get(self.__name__) is self:
            del sys.modules[self.__name__]
        module = importlib.import_module(self.__name__)
        self.__dict__.update(module.__dict__)  # later look-ups through this name are plain
        return getattr(module, attribute)


def _import_lazily(name: str) -> None:
    """Put off importing `name` until something uses it.

    gymnax imports seaborn at start-up only to render Pong; loading it (and the scipy.stats
    it pulls in) took a third of every evoac process's imports. A stand-in takes its
    place until first use; an `import seaborn` after that gets the real module.
    """
    if name not in sys.modules and importlib.util.find_spec(name) is not None:
        sys.modules[name] = _ImportOnFirstUse(name)


_import_lazily("seaborn")

import gymnax  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import custom_batching  # noqa: E402


class EvoacError(ValueError):
    """Bad user input; the CLI prints its message on one line and exits 2."""


ACTION_SPACES = ("discrete", "continuous")
"""Action spaces an `EnvSpec` may declare: discrete (a categorical policy) or continuous (a
box of `action_dims` reals, a diagonal Gaussian policy; see `evoac.distributions`)."""

EnvFactory = Callable[[], tuple[Any, Any]]
"""`factory() -> (env, env_params)`: a gymnax-interface env and its default parameters."""


@dataclass(frozen=True)
class EnvSpec:
    """What the rest of evoac needs to know about one environment id, and how to build it."""

    id: str
    gymnax_id: str | None
    """What `gymnax.make` builds, unless `factory` is given (then None is allowed)."""
    horizon: int
    threshold: float
    """First-hit threshold: a training episode return at or above it counts as a hit."""
    solve_score: float
    """Solved: the 100-episode evaluation mean of the current policy reaches this."""
    description: str
    confirm_episodes: int = 0
    """Default of `RunConfig.confirm_episodes`: fresh episodes that must confirm a passing
    evaluation. MountainCar's returns spread widely (std about 15), so a policy that passes
    one 100-episode evaluation is often only lucky on it: its mean on other start states is
    below the solve score (benchmarks of the mountaincar presets, README)."""
    action_space: str = "discrete"
    """One of `ACTION_SPACES`."""
    num_actions: int | None = None
    """Number of actions of a discrete action space (required there)."""
    action_dims: int | None = None
    """Size of a continuous action space's box (required there; its bounds are the env's)."""
    gymnasium_id: str | None = None
    """The id to `gymnasium.make` for the same environment with the same horizon, or None
    where no Gymnasium twin exists (no host evaluation, no parity test)."""
    factory: EnvFactory | None = field(default=None, compare=False, repr=False)
    """Builds the env instead of `gymnax.make(gymnax_id)` (a user's own JAX env)."""

    def __post_init__(self) -> None:
        if self.action_space not in ACTION_SPACES:
            raise EvoacError(
                f"environment {self.id!r}: action space {self.action_space!r} is not one of "
                f"{', '.join(ACTION_SPACES)}"
            )
        if self.action_space == "discrete" and not (self.num_actions or 0) > 0:
            raise EvoacError(f"environment {self.id!r}: a discrete action space needs num_actions")
        if self.action_space == "continuous" and not (self.action_dims or 0) > 0:
            raise EvoacError(
                f"environment {self.id!r}: a continuous action space needs action_dims"
            )
        if self.factory is None and self.gymnax_id is None:
            raise EvoacError(f"environment {self.id!r}: give a gymnax_id or a factory")

    def make(self) -> tuple[Any, Any]:
        """Return `(env, env_params)` with this spec's horizon applied; a continuous env is
        wrapped so that its actions are clipped to the box (`ClipActions`)."""
        env, params = self.factory() if self.factory is not None else gymnax.make(self.gymnax_id)
        if self.action_space == "continuous":
            env = ClipActions(env)
            dims = env_dims(env, params)[1]
            if dims != self.action_dims:
                raise EvoacError(
                    f"environment {self.id!r}: action_dims={self.action_dims}, but the env's "
                    f"action box has {dims}"
                )
        return env, params.replace(max_steps_in_episode=self.horizon)


class ClipActions:
    """A gymnax env whose `step_env` / `step` first clip the action to the action box.

    A Gaussian policy's actions are unbounded; the env sees them clipped, while the learner
    keeps (and scores) the unclipped sample. Some envs clip themselves (Pendulum) but not
    everywhere (MountainCarContinuous charges its energy cost on the unclipped action, as
    Gymnasium's does), so the clip is made here, once, for every path that steps an env.
    Everything else is the wrapped env's.
    """

    def __init__(self, env: Any):
        self._env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    @property
    def unwrapped(self) -> Any:
        return self._env

    def _clip(self, action: jax.Array, params: Any) -> jax.Array:
        space = self._env.action_space(params)  # its bounds may be traced env parameters
        return jnp.clip(action, space.low, space.high)

    def step_env(self, key: jax.Array, state: Any, action: jax.Array, params: Any) -> tuple:
        return self._env.step_env(key, state, self._clip(action, params), params)

    def step(self, key: jax.Array, state: Any, action: jax.Array, params: Any = None) -> tuple:
        params = self._env.default_params if params is None else params
        return self._env.step(key, state, self._clip(action, params), params)


ENV_SPECS: dict[str, EnvSpec] = {
    spec.id: spec
    for spec in (
        EnvSpec(
            "CartPole-v0",
            "CartPole-v1",
            200,
            200.0,
            195.0,
            "CartPole, 200-step limit (the paper's)",
            num_actions=2,
            gymnasium_id="CartPole-v0",
        ),
        EnvSpec(
            "CartPole-v1",
            "CartPole-v1",
            500,
            500.0,
            475.0,
            "CartPole, 500-step limit",
            num_actions=2,
            gymnasium_id="CartPole-v1",
        ),
        EnvSpec(
            "MountainCar-v0",
            "MountainCar-v0",
            200,
            -110.0,
            -110.0,
            "MountainCar, sparse reward",
            confirm_episodes=500,
            num_actions=3,
            gymnasium_id="MountainCar-v0",
        ),
        EnvSpec(
            "Acrobot-v1",
            "Acrobot-v1",
            500,
            -100.0,
            -100.0,
            "Acrobot, swing-up",
            num_actions=3,
            gymnasium_id="Acrobot-v1",
        ),
        EnvSpec(
            "Pendulum-v1",
            "Pendulum-v1",
            200,
            -200.0,
            -200.0,
            "Pendulum swing-up, continuous torque (solve score -200 by evoac's convention, "
            "no official one)",
            action_space="continuous",
            action_dims=1,
            gymnasium_id="Pendulum-v1",
        ),
        EnvSpec(
            "MountainCarContinuous-v0",
            "MountainCarContinuous-v0",
            999,
            90.0,
            90.0,
            "MountainCar with a continuous force, energy cost (Gymnasium's solve score 90)",
            action_space="continuous",
            action_dims=1,
            gymnasium_id="MountainCarContinuous-v0",
        ),
    )
}


def register_env(spec: EnvSpec, *, replace: bool = False) -> EnvSpec:
    """Add `spec` to `ENV_SPECS` under `spec.id` (an existing id only with `replace`)."""
    if spec.id in ENV_SPECS and not replace:
        raise EvoacError(f"environment {spec.id!r} is already registered")
    ENV_SPECS[spec.id] = spec
    return spec


def gymnasium_twins() -> list[EnvSpec]:
    """The registered specs that have a Gymnasium twin (`gymnasium_id` set)."""
    return [spec for spec in ENV_SPECS.values() if spec.gymnasium_id is not None]


def get_env_spec(env_id: str) -> EnvSpec:
    """Return the spec of `env_id`, or raise a one-line EvoacError listing the valid ids."""
    if env_id not in ENV_SPECS:
        raise EvoacError(f"unknown environment {env_id!r}; valid ids: {', '.join(ENV_SPECS)}")
    return ENV_SPECS[env_id]


def make_env(env_id: str) -> tuple[Any, Any, EnvSpec]:
    """Return `(env, env_params, spec)`: `spec.make()` of `env_id`, its horizon applied."""
    spec = get_env_spec(env_id)
    return (*spec.make(), spec)


def is_continuous(space: Any) -> bool:
    """Whether a gymnax action space is a box of reals (else it has `n` discrete actions)."""
    return not hasattr(space, "n") and hasattr(space, "low") and hasattr(space, "high")


def env_dims(env: Any, env_params: Any) -> tuple[int, int]:
    """Observation size, and the number of discrete actions or the size of the action box."""
    obs_dim = int(env.observation_space(env_params).shape[0])
    space = env.action_space(env_params)
    if is_continuous(space):
        return obs_dim, int(math.prod(space.shape))
    return obs_dim, int(space.n)


def action_bounds(env: Any, env_params: Any) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """`(low, high)` of a continuous action space, one float per action dimension."""
    return box_bounds(env.action_space(env_params))


def box_bounds(space: Any) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """`(low, high)` of a gymnax `Box`, broadcast to its shape and flattened."""
    shape = tuple(space.shape)
    low, high = (
        tuple(float(v) for v in np.broadcast_to(np.asarray(b, np.float64), shape).ravel())
        for b in (space.low, space.high)
    )
    return low, high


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
