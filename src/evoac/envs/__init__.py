"""Environments: specs (id, factory, action space, horizon, thresholds, Gymnasium twin) and
whole-episode rollouts.

- `evoac.envs.specs`: `EnvSpec`, `ACTION_SPACES`, the `ENV_SPECS` registry
  (`register_env`, `gymnasium_twins`), `env_dims` and the bounds
  helpers, the `ClipActions` wrapper, and the lazy import of seaborn (before gymnax's).
- `evoac.envs.brax`: the `brax/NAME` specs (registered here) and `BraxEnv`, Brax behind
  gymnax's interface; Brax itself is imported only when such an env is built.
- `evoac.envs.host`: Gymnasium envs stepped on the host (`gymnasium/ID`), and
  `evoac.envs.gym_vector` their async worker processes (no JAX).
- `evoac.envs.resolve`: `get_env_spec` (every `--env`: a registered id, `gymnasium/ID`,
  `brax/NAME@BACKEND` or `package.module:make`) and `make_env`.
- `evoac.envs.rollouts`: `Trajectory`, `rollout`, `episode_returns` and the queue of
  `queued_episode_returns`, with their `custom_vmap` helpers (`_any_lane`, `_write_row`).

Every public name is re-exported here. `ENV_SPECS` here is the same dict as
`evoac.envs.specs.ENV_SPECS`; to swap the registry out (a test), patch it on `specs`.
"""

from evoac.envs.specs import (
    ACTION_SPACES,
    ENV_SPECS,
    ClipActions,
    EnvFactory,
    EnvSpec,
    action_bounds,
    box_bounds,
    env_dims,
    gymnasium_twins,
    is_continuous,
    register_env,
)

# isort: split
# specs first: it defers seaborn's import before anything imports gymnax.
from evoac.envs.brax import BRAX_SPECS
from evoac.envs.resolve import get_env_spec, make_env
from evoac.envs.rollouts import (
    QUEUE_BLOCK,
    QUEUE_MIN_LANES,
    PolicyFn,
    Trajectory,
    episode_returns,
    queued_episode_returns,
    rollout,
)

ENV_SPECS.update(BRAX_SPECS)  # listed and resolved like the built-in ids; Brax loads on use

__all__ = [
    "ACTION_SPACES",
    "ENV_SPECS",
    "QUEUE_BLOCK",
    "QUEUE_MIN_LANES",
    "ClipActions",
    "EnvFactory",
    "EnvSpec",
    "PolicyFn",
    "Trajectory",
    "action_bounds",
    "box_bounds",
    "env_dims",
    "episode_returns",
    "get_env_spec",
    "gymnasium_twins",
    "is_continuous",
    "make_env",
    "queued_episode_returns",
    "register_env",
    "rollout",
]
