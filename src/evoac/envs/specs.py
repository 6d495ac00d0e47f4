"""Environment specs: id, factory, action space, horizon, thresholds, Gymnasium twin.

An `EnvSpec` builds its env (`spec.make()`, gymnax-interface) and says whether a Gymnasium
twin exists; the built-in ids are Gymnasium's, so a policy trained here can be checked there.
`CartPole-v0` is gymnax CartPole with a 200-step limit: the paper's task. A user's own
gymnax-interface env is registered with `register_env(env_id, make, solve_score=...)`, or
named as `package.module:make`; `get_env_spec` is where every `--env` is resolved.

The registry `ENV_SPECS` is read only through this module's global (`register_env`,
`gymnasium_twins`, `get_env_spec`), so patching `evoac.envs.specs.ENV_SPECS` isolates a test.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import sys
import types
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from evoac.errors import EvoacError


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


USER_ENV_SETTINGS = (
    "solve_score",
    "first_hit_threshold",
    "horizon",
    "description",
    "confirm_episodes",
    "gymnasium_id",
)
"""The keywords of `register_env` that a `package.module:make` env gives as attributes of
`make` (`make.solve_score = 0.9`); `solve_score` is required."""


def register_env(
    env_id: str | EnvSpec,
    make: EnvFactory | None = None,
    *,
    solve_score: float | None = None,
    first_hit_threshold: float | None = None,
    horizon: int | None = None,
    description: str | None = None,
    confirm_episodes: int = 0,
    gymnasium_id: str | None = None,
    replace: bool = False,
) -> EnvSpec:
    """Register a user's JAX environment under `env_id`, so that every algorithm trains on
    it (`evoac.train(..., env=env_id)`, `evoac train ALGO --env ID`) and `evoac list` shows
    it; return its spec.

    `make()` returns `(env, env_params)` of any gymnax-interface `Environment` (`reset_env`,
    `step_env`, `is_truncated`, the spaces; params with `max_steps_in_episode`). It is
    called once here to read the action space (discrete: `Discrete(n)`; continuous: a `Box`)
    and the observation size, and to trace one reset and step, so that a broken env fails
    here in one line. `solve_score` is what the 100-episode evaluation mean must reach for
    a seed to count as solved; `first_hit_threshold` (default: the solve score) what one
    training episode must return to count as a hit; `horizon` (default: the params'
    `max_steps_in_episode`) the time limit evoac applies; `gymnasium_id` a Gymnasium twin
    for `evoac eval --backend gymnasium`, if one exists.

    An `EnvSpec` may be given instead of `env_id` and `make` (no other keyword but
    `replace`). An id already registered is refused unless `replace`.
    """
    if isinstance(env_id, EnvSpec):
        spec = env_id
    else:
        settings = {
            "solve_score": solve_score,
            "first_hit_threshold": first_hit_threshold,
            "horizon": horizon,
            "description": description,
            "confirm_episodes": confirm_episodes,
            "gymnasium_id": gymnasium_id,
        }
        spec = user_env_spec(env_id, make, settings, f"register_env({env_id!r})")
    if spec.id in ENV_SPECS and not replace:
        raise EvoacError(
            f"environment {spec.id!r} is already registered; pass replace=True to replace it"
        )
    ENV_SPECS[spec.id] = spec
    return spec


def user_env_spec(env_id: Any, make: Any, settings: dict, where: str) -> EnvSpec:
    """The spec of a user's `make() -> (env, env_params)`, checked; errors start `where`."""
    if not isinstance(env_id, str) or not env_id.strip() or env_id != env_id.strip():
        raise EvoacError(f"{where}: the env id must be a non-empty string without spaces")
    if not callable(make):
        raise EvoacError(f"{where}: make must be a callable returning (env, env_params)")
    solve_score = _number(settings["solve_score"], "solve_score", where, required=True)
    threshold = _number(settings["first_hit_threshold"], "first_hit_threshold", where)
    try:
        built = make()
    except Exception as err:  # the user's code: one line, naming it
        raise EvoacError(f"{where}: make() raised {type(err).__name__}: {err}") from None
    if not (isinstance(built, tuple) and len(built) == 2):
        raise EvoacError(f"{where}: make() must return (env, env_params), not {built!r:.60}")
    env, params = built
    missing = [
        name
        for name in ("reset_env", "step_env", "is_truncated", "observation_space", "action_space")
        if not callable(getattr(env, name, None))
    ]
    if missing:
        raise EvoacError(
            f"{where}: the env lacks {', '.join(missing)}; expected a gymnax Environment"
        )
    if not hasattr(params, "max_steps_in_episode") or not hasattr(params, "replace"):
        raise EvoacError(
            f"{where}: env_params must be gymnax EnvParams (a flax struct with "
            "max_steps_in_episode)"
        )
    horizon = settings["horizon"]
    horizon = int(params.max_steps_in_episode) if horizon is None else horizon
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise EvoacError(f"{where}: horizon={horizon!r} is out of range; expected an int >= 1")
    confirm = settings["confirm_episodes"]
    if isinstance(confirm, bool) or not isinstance(confirm, int) or confirm < 0:
        raise EvoacError(
            f"{where}: confirm_episodes={confirm!r} is out of range; expected an int >= 0"
        )
    try:
        obs_shape = tuple(env.observation_space(params).shape)
        space = env.action_space(params)
        continuous = is_continuous(space)
        actions = int(math.prod(space.shape)) if continuous else int(space.n)
        key = jax.random.PRNGKey(0)
        obs, state = jax.eval_shape(env.reset_env, key, params)
        action = jnp.zeros(space.shape, jnp.float32) if continuous else jnp.int32(0)
        jax.eval_shape(env.step_env, key, state, action, params)
    except Exception as err:  # the user's env: one line, naming it
        raise EvoacError(
            f"{where}: the env's spaces, reset_env or step_env failed: "
            f"{type(err).__name__}: {err}".splitlines()[0]
        ) from None
    if len(obs_shape) != 1 or tuple(obs.shape) != obs_shape:
        raise EvoacError(
            f"{where}: observations must be flat vectors matching observation_space; "
            f"the space has shape {obs_shape}, reset_env gives {tuple(obs.shape)}"
        )
    gymnasium_id = settings["gymnasium_id"]
    if gymnasium_id is not None and not isinstance(gymnasium_id, str):
        raise EvoacError(f"{where}: gymnasium_id must be a string or None")
    return EnvSpec(
        id=env_id,
        gymnax_id=None,
        horizon=horizon,
        threshold=solve_score if threshold is None else threshold,
        solve_score=solve_score,
        description=settings["description"] or f"{type(env).__name__}, a user's JAX env",
        confirm_episodes=confirm,
        action_space="continuous" if continuous else "discrete",
        num_actions=None if continuous else actions,
        action_dims=actions if continuous else None,
        gymnasium_id=gymnasium_id,
        factory=make,
    )


def _number(value: Any, name: str, where: str, required: bool = False) -> float | None:
    if value is None and not required:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        given = "missing" if value is None else f"{value!r} is not a finite number"
        raise EvoacError(f"{where}: {name} {given}; give the {_MEANING[name]}")
    return float(value)


_MEANING = {
    "solve_score": "evaluation mean that counts as solved, e.g. solve_score=195",
    "first_hit_threshold": "training-episode return that counts as a first hit",
}


def gymnasium_twins() -> list[EnvSpec]:
    """The registered specs that have a Gymnasium twin (`gymnasium_id` set)."""
    return [spec for spec in ENV_SPECS.values() if spec.gymnasium_id is not None]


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
