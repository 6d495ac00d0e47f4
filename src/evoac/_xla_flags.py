"""XLA CPU flags evoac sets for speed, before JAX starts its CPU backend.

Imported by `evoac/__init__.py`, so it runs before any evoac module imports JAX (gymnax and
evosax start the backend as soon as they are imported). It imports nothing heavy.
"""

from __future__ import annotations

import os
import sys

XLA_CPU_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
"""Flags added to `XLA_FLAGS` unless that flag is already set there: the legacy loop emitters
compile the training programs in about half the time of the newer fusion emitters and run them
about as fast (benchmarks/README.md); compile time is most of a short run."""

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
    """Add `XLA_CPU_FLAGS` to `XLA_FLAGS`, which JAX reads when it starts its CPU backend.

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
    added = [flag for flag in XLA_CPU_FLAGS if flag.split("=")[0] not in current]
    if not added:
        return
    if _backend_started():
        os.environ[DISABLE_ENV] = "0"
        return
    os.environ["XLA_FLAGS"] = " ".join([current, *added]).strip()
