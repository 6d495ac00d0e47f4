"""Trained policies as plain numpy callables (`evoac.load_policy`)."""

import math

import numpy as np
import pytest

import evoac
from evoac.errors import EvoacError


def test_load_policy_is_a_plain_numpy_callable(trained):
    policy = evoac.load_policy(trained, seed=1)
    obs = np.array([0.01, -0.02, 0.03, 0.0], dtype=np.float32)
    action = policy(obs)
    assert type(action) is int and action in (0, 1)
    assert policy(obs.astype(np.float64).tolist()) == action  # lists and float64 are fine
    batch = policy(np.stack([obs, -obs, 2 * obs]))
    assert batch.shape == (3,) and batch.dtype == np.int64 and batch[0] == action
    assert np.isclose(policy.probabilities(obs).sum(), 1.0)

    draws = [evoac.load_policy(trained, 1, stochastic=True, rng=7)(obs) for _ in range(2)]
    assert draws[0] == draws[1]  # seeded sampling repeats
    sampler = evoac.load_policy(trained, 1, stochastic=True, rng=0)
    p_right = policy.probabilities(obs)[1]
    frequency = np.mean([sampler(obs) for _ in range(400)])
    assert abs(frequency - p_right) < 4 * math.sqrt(p_right * (1 - p_right) / 400) + 0.01

    assert evoac.load_policy(trained).seed == 0  # default: the run's first seed
    with pytest.raises(EvoacError, match="seed 9 is not in the run"):
        evoac.load_policy(trained, seed=9)
    with pytest.raises(ValueError, match="expected \\(4,\\)"):
        policy(np.zeros(3))
