"""Resolving an env id to its spec and making the env: `get_env_spec` (every `--env` goes
through it) and `make_env`. Above `specs`, `host` and `brax`, whose prefixes it dispatches
to, so that none of them imports another in a circle."""

from __future__ import annotations

import importlib
from typing import Any

from evoac.envs import brax, host, specs
from evoac.envs.specs import USER_ENV_SETTINGS, EnvSpec, register_env, user_env_spec
from evoac.errors import EvoacError


def get_env_spec(env_id: str) -> EnvSpec:
    """The spec of `env_id`: every `--env` is resolved here.

    A registered id (the `brax/NAME` ones among them); else `gymnasium/ID`, Gymnasium's `ID`
    stepped on the host (`evoac.envs.host`); else `brax/NAME@BACKEND`, a Brax env on another
    physics backend (`evoac.envs.brax`); else `package.module:make`, whose module is imported
    and whose `make` is registered under that id on first use (its `USER_ENV_SETTINGS` read
    from attributes of `make`); else a one-line EvoacError listing the valid ids.
    """
    spec = specs.ENV_SPECS.get(env_id)
    if spec is None and isinstance(env_id, str) and env_id.startswith(host.PREFIX):
        return host.gymnasium_spec(env_id)
    if spec is None and isinstance(env_id, str) and env_id.startswith(brax.PREFIX):
        return brax.brax_spec(env_id)
    if spec is None and isinstance(env_id, str) and ":" in env_id:
        spec = _register_from_module(env_id)
    if spec is None:
        raise EvoacError(
            f"unknown environment {env_id!r}; valid ids: {', '.join(specs.ENV_SPECS)}, "
            "gymnasium/ID for any Gymnasium env stepped on the host, brax/NAME@BACKEND, or "
            "package.module:make for your own JAX env"
        )
    return spec


def _register_from_module(env_id: str) -> EnvSpec:
    """Import `package.module`, take its `make`, register it as `env_id`."""
    where = f"--env {env_id!r}"
    module_name, _, attribute = env_id.partition(":")
    if not module_name or not attribute.isidentifier():
        raise EvoacError(f"{where} is not of the form package.module:make")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        raise EvoacError(
            f"{where}: no module {err.name!r}; is the directory holding it on PYTHONPATH?"
        ) from None
    except Exception as err:  # the user's code: one line, naming it
        raise EvoacError(
            f"{where}: importing {module_name} raised {type(err).__name__}: {err}"
        ) from None
    make = getattr(module, attribute, None)
    if make is None:
        raise EvoacError(f"{where}: module {module_name} has no {attribute!r}")
    if getattr(make, "solve_score", None) is None:
        raise EvoacError(
            f"{where}: set {attribute}.solve_score (the evaluation mean that counts as "
            f"solved) in {module_name}, or register the env with evoac.register_env"
        )
    settings = {name: getattr(make, name, None) for name in USER_ENV_SETTINGS}
    settings["confirm_episodes"] = settings["confirm_episodes"] or 0
    settings["description"] = settings["description"] or f"{env_id}, a user's JAX env"
    return register_env(user_env_spec(env_id, make, settings, where))


def make_env(env_id: str, vector_mode: str = "sync") -> tuple[Any, Any, EnvSpec]:
    """Return `(env, env_params, spec)`: `spec.make()` of `env_id`, its horizon applied;
    `vector_mode` `async` steps a `gymnasium/ID` env in worker processes (`evoac.envs.host`)."""
    spec = get_env_spec(env_id)
    if vector_mode != "sync":
        if not env_id.startswith(host.PREFIX):
            raise EvoacError(
                f"--vector-mode {vector_mode} applies to gymnasium/ID envs; --env {env_id} "
                "is stepped in JAX"
            )
        spec = host.gymnasium_spec(env_id, vector_mode)
    return (*spec.make(), spec)
