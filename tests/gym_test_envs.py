"""Gymnasium envs for the host-path tests that a worker process imports: Gymnasium and the
standard library only, so that an async worker starts without JAX."""

import os

from gymnasium.envs.classic_control import CartPoleEnv


class FlakyCartPole(CartPoleEnv):
    """Gymnasium's CartPole that raises in `step` while the file named by the environment
    variable `EVOAC_TEST_FAIL_FILE` exists (looked at every step, so that a test breaks and
    fixes the env of every worker process at once)."""

    def step(self, action):
        fail_file = os.environ.get("EVOAC_TEST_FAIL_FILE")
        if fail_file and os.path.exists(fail_file):
            raise RuntimeError("sensor unplugged")
        return super().step(action)
