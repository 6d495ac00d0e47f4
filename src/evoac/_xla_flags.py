"""XLA CPU flags evoac sets for speed, before JAX starts its CPU backend.

Imported by `evoac/__init__.py`, so it runs before any evoac module imports JAX (gymnax and
evosax start the backend as soon as they are imported). It imports nothing heavy.
"""

from __future__ import annotations

import os
import sys

CPU_DEVICES_ENV = "EVOAC_CPU_DEVICES"
"""How many CPU devices JAX gets (default: one per core this process may use)."""


def cpu_device_count() -> int:
    """`$EVOAC_CPU_DEVICES`, else the cores this process may run on."""
    setting = os.environ.get(CPU_DEVICES_ENV, "").strip()
    if setting.isdigit() and int(setting) > 0:
        return int(setting)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def xla_cpu_flags() -> tuple[str, ...]:
    """Flags added to `XLA_FLAGS` unless that flag is already set there.

    - The legacy loop emitters compile the training programs in about half the time of the
      newer fusion emitters and run them about as fast (benchmarks/README.md); compile time
      is most of a short run.
    - One CPU device per core: XLA runs one device's program on about one core, so the runner
      splits the seeds over the devices (`RunConfig.devices`) to use every core.
    - No LLVM loop strength reduction (`-disable-lsr`): it rewrites only the integer index
      arithmetic of XLA's loops, yet took a quarter of the CPU time of compiling ea2c's
      initialisation (its Threefry hashes are long chains of adds) and 7% of its chunk's.
      Cold start-up 0.4 to 0.8 s shorter for the hybrids, the results bit for bit the same,
      training as fast (benchmarks/README.md).
    - No YNNPACK reduce fusions: over the two actions of a policy (log-softmax, entropy) they
      are slower than XLA's own loops; without them A2C trains 11% faster at 100 seeds and
      ea2c 14%, the others the same (benchmarks/README.md).
    """
    return (
        "--xla_cpu_use_fusion_emitters=false",
        "--xla_cpu_experimental_ynn_fusion_type=-reduce",
        "--xla_backend_extra_options=-disable-lsr",
        f"--xla_force_host_platform_device_count={cpu_device_count()}",
    )


TESTED_JAXLIB = ((0, 10),)
"""jaxlib releases known to have those flags: XLA aborts the process on a flag it does not know."""

DISABLE_ENV = "EVOAC_XLA_FLAGS"
"""`EVOAC_XLA_FLAGS=0` leaves `XLA_FLAGS` alone."""


def _backend_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):  # pragma: no cover - depends on the JAX version
        return True


def add_xla_cpu_flags() -> None:
    """Add `xla_cpu_flags()` to `XLA_FLAGS`, which JAX reads when it starts its CPU backend.

    If the backend already runs (JAX computed before evoac was imported), it is too late for
    this process; then `EVOAC_XLA_FLAGS=0` is set instead, so that the evoac processes it
    starts compile as it does and give the same numbers.
    """
    if os.environ.get(DISABLE_ENV, "").strip().lower() in ("0", "off", "false", "no"):
        return
    try:
        from jaxlib.version import __version__  # 30 ms; starts no backend

        version = tuple(int(part) for part in __version__.split(".")[:2])
    except (ImportError, ValueError):  # pragma: no cover
        return
    if version not in TESTED_JAXLIB:
        return
    current = os.environ.get("XLA_FLAGS", "")
    added = [flag for flag in xla_cpu_flags() if flag.split("=")[0] not in current]
    if not added:
        return
    if _backend_started():
        os.environ[DISABLE_ENV] = "0"
        return
    os.environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
