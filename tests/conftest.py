"""Shared fixtures: small, cheap, and real (gymnax envs, JAX keys)."""

import _thread
import signal
import threading
import time

import evoac

# Two CPU devices on any machine, so that the runner's split of seeds over devices is tested,
# and evoac's XLA flags, as `evoac` runs: before anything imports JAX. The `evoac` processes
# the tests start inherit them (XLA_FLAGS), so they compile as this one does.
evoac.configure_jax(cpu_devices=2)

import jax  # noqa: E402
import pytest  # noqa: E402

from evoac.envs import make_env  # noqa: E402


@pytest.fixture(scope="session")
def cartpole():
    """`(env, env_params, spec)` of CartPole-v0, the paper's 200-step task."""
    return make_env("CartPole-v0")


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)


@pytest.fixture
def ctrl_c_after_first_checkpoint():
    """`interrupt(train_call, out)`: run `train_call()` and press Ctrl-C (a real
    KeyboardInterrupt in the main thread) as soon as `out` holds its first checkpoint."""
    from evoac.runner import CHECKPOINT_FILE

    def interrupt(train_call, out):
        # `interrupt_main` acts only through Python's SIGINT handler, which a process started
        # as a background job (`pytest ... &`) does not have: SIGINT comes in ignored.
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            press_ctrl_c(train_call, out)
        finally:
            signal.signal(signal.SIGINT, previous)

    def press_ctrl_c(train_call, out):
        caught = threading.Event()

        def watch():
            while not (out / CHECKPOINT_FILE).exists():
                time.sleep(0.002)
            # Python discards a KeyboardInterrupt that lands in a garbage-collection callback
            # (JAX registers one), as it can a real Ctrl-C: press again until one is caught.
            while not caught.is_set():
                _thread.interrupt_main()
                caught.wait(0.02)

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        with pytest.raises(KeyboardInterrupt):
            try:
                train_call()
                time.sleep(60)  # only reached if the run finished first; the caller's checks fail
            except KeyboardInterrupt:
                caught.set()
                raise
        watcher.join()

    return interrupt
