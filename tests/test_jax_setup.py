"""`import evoac` changes nothing global; `evoac.configure_jax()` sets the devices and flags.

JAX reads `XLA_FLAGS` once per process, so each behaviour runs in a fresh interpreter with
none of the settings this test process has (conftest configured it).
"""

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

import evoac
from evoac.jax_setup import (
    DEVICE_COUNT_FLAG,
    SPEED_FLAGS,
    _jaxlib_tested,
    cpu_device_count,
    xla_flags,
)

COUNT_3 = f"{DEVICE_COUNT_FLAG}=3"

# The facts a fresh process reports, as one JSON line, once its `setup` code has run.
REPORT = """
import json, os, sys, warnings
before = dict(os.environ)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
{setup}
import jax
key = jax.random.PRNGKey(0)
print(json.dumps({{
    "environ_unchanged": dict(os.environ) == before,
    "xla_flags": os.environ.get("XLA_FLAGS"),
    "devices": len(jax.devices()),
    "threefry_rolled": "while" in jax.jit(jax.random.normal).lower(key).as_text(),
    "warnings": [str(w.message) for w in caught],
}}))
"""


def report(setup: str, **environ: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "EVOAC_"))}
    code = REPORT.format(setup="\n".join("    " + line for line in setup.splitlines()))
    proc = subprocess.run(
        [sys.executable, "-c", code],
        env=env | {"JAX_PLATFORMS": "cpu"} | environ,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


def test_importing_evoac_sets_no_flag_and_patches_nothing():
    result = report("import evoac, evoac.cli, evoac.envs, evoac.algorithms.registry, evoac.runner")
    assert result["environ_unchanged"]
    assert result["xla_flags"] is None
    assert result["devices"] == 1
    assert result["threefry_rolled"]
    assert result["warnings"] == []


def test_dir_shows_only_the_public_api():
    public = [
        "EvoacError", "Run", "__version__", "configure_jax", "load_policy", "load_run",
        "register_env", "train",
    ]  # fmt: skip
    assert dir(evoac) == public and sorted(evoac.__all__) == public
    assert callable(evoac.load_policy) and callable(evoac.train)


@pytest.mark.parametrize(
    ("setup", "environ"),
    [
        ("import evoac; evoac.configure_jax(cpu_devices=3)", {}),
        ("import evoac; evoac.configure_jax()", {"EVOAC_CPU_DEVICES": "3"}),
    ],
    ids=["argument", "EVOAC_CPU_DEVICES"],
)
def test_configure_jax_sets_the_flags_and_the_cpu_devices(setup, environ):
    result = report(setup, **environ)
    assert result["xla_flags"] == xla_flags("", 3, speed=_jaxlib_tested())
    assert result["devices"] == 3
    assert not result["threefry_rolled"]
    assert result["warnings"] == []


def test_evoac_xla_flags_0_leaves_xla_flags_alone():
    result = report(
        "import evoac; evoac.configure_jax(cpu_devices=3)",
        EVOAC_XLA_FLAGS="0",
        XLA_FLAGS="--xla_cpu_use_fusion_emitters=true",
    )
    assert result["xla_flags"] == "--xla_cpu_use_fusion_emitters=true"
    assert result["devices"] == 1
    assert not result["threefry_rolled"]  # the patch is no XLA flag


def test_configure_jax_after_jax_started_warns_in_one_line_and_changes_nothing():
    result = report("import jax; jax.devices()\nimport evoac; evoac.configure_jax(cpu_devices=3)")
    assert result["devices"] == 1
    assert result["xla_flags"] is None
    (message,) = result["warnings"]
    assert "\n" not in message
    assert "with 1 CPU device;" in message and "before importing jax" in message


def test_configure_jax_again_with_the_same_settings_does_not_warn():
    flags = os.environ["XLA_FLAGS"]  # conftest's, in this process whose backend runs
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        evoac.configure_jax(cpu_devices=2)
        evoac.configure_jax()
    assert os.environ["XLA_FLAGS"] == flags


@pytest.mark.parametrize("bad", [0, -1, 2.0, True, "2"])
def test_configure_jax_rejects_a_bad_device_count(bad):
    with pytest.raises(ValueError, match="cpu_devices"):
        evoac.configure_jax(cpu_devices=bad)


GPU_CASES = """
import json, os
from evoac.jax_setup import _backend_started, configure_jax, gpu_visible
results = {}
for name, environ in json.loads(os.environ.pop("CASES")).items():
    for key in ("JAX_PLATFORMS", "EVOAC_CPU_DEVICES", "XLA_FLAGS"):
        os.environ.pop(key, None)
    os.environ.update(environ)
    visible = gpu_visible()
    configure_jax()
    results[name] = [visible, os.environ.get("XLA_FLAGS")]
print(json.dumps(results | {"backend_started": _backend_started()}))
"""


def test_configure_jax_leaves_the_flags_alone_where_jax_will_run_on_a_gpu():
    """Judged without starting a backend: JAX_PLATFORMS decides; this CPU machine has no GPU
    plugin or device, so without it the CPU devices are split as before."""
    cases = {
        "cuda": {"JAX_PLATFORMS": "cuda"},
        "cuda first": {"JAX_PLATFORMS": "cuda,cpu"},
        "cuda, cpu devices asked": {"JAX_PLATFORMS": "cuda", "EVOAC_CPU_DEVICES": "3"},
        "cpu": {"JAX_PLATFORMS": "cpu"},
        "this machine": {},
    }
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "EVOAC_", "JAX_"))}
    proc = subprocess.run(
        [sys.executable, "-c", GPU_CASES],
        env=env | {"CASES": json.dumps(cases)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    results = json.loads(proc.stdout.splitlines()[-1])
    assert results.pop("backend_started") is False  # none was started to find out
    assert results["cuda"] == results["cuda first"] == [True, None]
    visible, flags = results["cuda, cpu devices asked"]
    assert visible and COUNT_3 in flags
    for name in ("cpu", "this machine"):
        visible, flags = results[name]
        assert not visible and DEVICE_COUNT_FLAG in flags, name


def test_xla_flags_adds_only_what_is_not_set():
    assert xla_flags("", 3).split() == [COUNT_3, *SPEED_FLAGS]
    assert xla_flags("", 3, speed=False) == COUNT_3
    mine = "--xla_cpu_use_fusion_emitters=true --xla_dump_to=/tmp/x"
    assert xla_flags(mine, 3).split() == [*mine.split(), COUNT_3, *SPEED_FLAGS[1:]]
    assert xla_flags(f"{DEVICE_COUNT_FLAG}=5", None, speed=False) == f"{DEVICE_COUNT_FLAG}=5"
    assert xla_flags(f"--a {DEVICE_COUNT_FLAG}=5 --b", 3, speed=False) == f"--a {COUNT_3} --b"


def test_cpu_device_count_reads_evoac_cpu_devices(monkeypatch):
    monkeypatch.setenv("EVOAC_CPU_DEVICES", "7")
    assert cpu_device_count() == 7
    assert xla_flags("", speed=False) == f"{DEVICE_COUNT_FLAG}=7"
    monkeypatch.setenv("EVOAC_CPU_DEVICES", "none")
    assert cpu_device_count() == len(os.sched_getaffinity(0))


THREEFRY_BITS = """
import json, jax, jax.numpy as jnp
from evoac.jax_setup import _unroll_threefry_on_cpu

def draws():
    out = {}
    for name, key in [("raw", jax.random.PRNGKey(3)), ("typed", jax.random.key(3))]:
        a, b = jax.random.split(key)
        folded = jax.random.fold_in(key, 17)
        out[name] = {
            "split": jax.random.key_data(jax.random.split(key, 5)).tolist(),
            "fold_in": jax.random.key_data(folded).tolist(),
            "bits": jax.random.bits(a, (64,)).tolist(),
            "normal": jax.random.normal(b, (64,)).tolist(),
            "uniform": jax.random.uniform(folded, (8, 8)).tolist(),
            "categorical": jax.random.categorical(a, jnp.zeros((4, 3))).tolist(),
            "jit": jax.jit(lambda k: jax.random.normal(jax.random.split(k)[1], (9,)))(key).tolist(),
        }
    return out

def rolled():
    return "while" in jax.jit(jax.random.normal).lower(jax.random.PRNGKey(0)).as_text()

before, rolled_before = draws(), rolled()
_unroll_threefry_on_cpu()
jax.clear_caches()
print(json.dumps({"rolled": [rolled_before, rolled()], "before": before, "after": draws()}))
"""


def test_unrolled_threefry_gives_the_same_random_bits():
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "EVOAC_"))}
    proc = subprocess.run(
        [sys.executable, "-c", THREEFRY_BITS],
        env=env | {"JAX_PLATFORMS": "cpu"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.splitlines()[-1])
    assert result["rolled"] == [True, False]  # the patch took effect
    for name, before in result["before"].items():
        for draw, values in before.items():
            np.testing.assert_array_equal(result["after"][name][draw], values, err_msg=draw)


TRAIN = (
    "from evoac.runner import RunConfig, train\n"
    "run = RunConfig(algo='a2c', num_seeds=2, max_episodes=2, eval_every=2, eval_episodes=1)\n"
    "train(run, progress=False)"
)


@pytest.mark.skipif(cpu_device_count() < 2, reason="needs a process that may use 2 cores")
def test_training_on_one_cpu_device_of_several_cores_says_how_to_use_them():
    unset = report("import evoac\n" + TRAIN)
    assert unset["devices"] == 1
    assert len(unset["warnings"]) == 1 and "call evoac.configure_jax()" in unset["warnings"][0]
    configured = report("import evoac\nevoac.configure_jax()\n" + TRAIN)
    assert configured["devices"] > 1 and configured["warnings"] == []
