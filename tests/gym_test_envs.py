"""Gymnasium envs for the host-path tests that a worker process imports: Gymnasium and the
standard library only, so that an async worker starts without JAX."""

import os

from gymnasium.envs.classic_control import CartPoleEnv


class FlakyCartPole(CartPoleEnv):
    """Gymnasium's CartPole that raises at its process's `fail_after`-th step while the file
    `fail_file` exists (`os.environ["EVOAC_TEST_FAIL_FILE"]`, read at each step: a test removes
    it to fix the env, and every process of the run sees that)."""

    steps = 0
    fail_after = 300

    def step(self, action):
        FlakyCartPole.steps += 1
        fail_file = os.environ.get("EVOAC_TEST_FAIL_FILE")
        if FlakyCartPole.steps >= self.fail_after and fail_file and os.path.exists(fail_file):
            raise RuntimeError("sensor unplugged")
        return super().step(action)
