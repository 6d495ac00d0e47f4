"""Shared fixtures: small, cheap, and real (gymnax envs, JAX keys)."""

import os

# Two CPU devices on any machine, so that the runner's split of seeds over devices is tested
# (set before evoac starts JAX's CPU backend).
os.environ.setdefault("EVOAC_CPU_DEVICES", "2")

import jax  # noqa: E402
import pytest

from evoac.envs import make_env  # noqa: E402


@pytest.fixture(scope="session")
def cartpole():
    """`(env, env_params, spec)` of CartPole-v0, the paper's 200-step task."""
    return make_env("CartPole-v0")


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)
