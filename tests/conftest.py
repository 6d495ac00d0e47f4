"""Shared fixtures: small, cheap, and real (gymnax envs, JAX keys)."""

import jax
import pytest

from evoac.envs import make_env


@pytest.fixture(scope="session")
def cartpole():
    """`(env, env_params, spec)` of CartPole-v0, the paper's 200-step task."""
    return make_env("CartPole-v0")


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)
