"""How evoac sets JAX up for its training programs: CPU devices, XLA flags, threefry lowering.

Nothing here runs at import. `configure_jax` applies it; the `evoac` command calls it first
thing, and a notebook or script calls it before importing jax:

    import evoac

    evoac.configure_jax()  # or configure_jax(cpu_devices=4)
    import jax

This module imports no JAX until `configure_jax` patches the lowering (importing jax starts no
backend; gymnax, evosax and evoac's modules do).
"""

from __future__ import annotations

import glob
import os
import re
import sys
import warnings
from importlib import metadata

CPU_DEVICES_ENV = "EVOAC_CPU_DEVICES"
"""How many CPU devices `configure_jax()` gives JAX when not told (default: one per core)."""

DISABLE_ENV = "EVOAC_XLA_FLAGS"
"""`EVOAC_XLA_FLAGS=0`: `configure_jax` leaves `XLA_FLAGS` alone, device count included."""

DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
"""One CPU device per core: XLA runs one device's program on about one core, so the runner
splits the seeds over the devices (`RunConfig.devices`) to use every core."""

SPEED_FLAGS = (
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_cpu_experimental_ynn_fusion_type=-reduce",
    "--xla_backend_extra_options=-disable-lsr",
)
"""XLA CPU flags that make evoac's programs compile or run faster (measured in
benchmarks/LOG.md; results bit for bit the same with or without them).

- The legacy loop emitters compile the training programs faster than the newer fusion
  emitters and run them about as fast; compile time is most of a short run.
- No LLVM loop strength reduction (`-disable-lsr`): it rewrites only the integer index
  arithmetic of XLA's loops, yet took much of the time of compiling ea2c's initialisation
  (its Threefry hashes are long chains of adds).
- No YNNPACK reduce fusions: over the two actions of a policy (log-softmax, entropy) they are
  slower than XLA's own loops.
"""

TESTED_JAXLIB = ((0, 10),)
"""jaxlib releases known to have `SPEED_FLAGS`: XLA aborts the process on a flag it does not
know, so on other releases only the device count is set."""


GPU_PLUGIN = re.compile(r"jax[-_.](cuda|rocm)\d*[-_.](plugin|pjrt)", re.IGNORECASE)
"""Distributions that give JAX a GPU backend (`pip install 'evoac[cuda]'` brings the CUDA 12
ones)."""


def gpu_visible() -> bool:
    """Whether JAX will run on a GPU, judged without starting a backend where none runs yet.

    `JAX_PLATFORMS` decides when set (any platform but cpu counts). Otherwise a GPU is seen
    when a JAX GPU plugin is installed and its device exists: `/dev/nvidia0`... for CUDA
    (unless `CUDA_VISIBLE_DEVICES` hides every device), `/dev/kfd` for ROCm. Once JAX's backend
    runs, its default backend decides.
    """
    if _backend_started():
        import jax

        return jax.default_backend() != "cpu"
    platforms = os.environ.get("JAX_PLATFORMS", "").strip().lower()
    if platforms:
        return any(name.strip() not in ("", "cpu") for name in platforms.split(","))
    hidden = os.environ.get("CUDA_VISIBLE_DEVICES", "unset").strip() in ("", "-1")
    devices = {"cuda": not hidden and bool(glob.glob("/dev/nvidia[0-9]*"))}
    devices["rocm"] = os.path.exists("/dev/kfd")
    if not any(devices.values()):  # most CPU machines: no need to read the installed packages
        return False
    kinds = {match.group(1).lower() for match in map(GPU_PLUGIN.match, _distributions()) if match}
    return any(devices[kind] for kind in kinds)


def _distributions() -> list[str]:
    return [dist.metadata["Name"] or "" for dist in metadata.distributions()]


def cpu_device_count() -> int:
    """`$EVOAC_CPU_DEVICES`, else the cores this process may run on."""
    setting = os.environ.get(CPU_DEVICES_ENV, "").strip()
    if setting.isdigit() and int(setting) > 0:
        return int(setting)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def xla_flags(current: str, cpu_devices: int | None = None, *, speed: bool = True) -> str:
    """`current` (an `XLA_FLAGS` value) with evoac's flags added where it does not set them.

    The device count is `cpu_devices`, which replaces a count in `current`, else the count in
    `current`, else `cpu_device_count()`. `speed` adds `SPEED_FLAGS` too.
    """
    tokens = current.split()
    given = {token.split("=")[0]: i for i, token in enumerate(tokens)}
    count = f"{DEVICE_COUNT_FLAG}={cpu_devices or cpu_device_count()}"
    for flag in (count, *(SPEED_FLAGS if speed else ())):
        name = flag.split("=")[0]
        if name not in given:
            tokens.append(flag)
        elif flag is count and cpu_devices is not None:
            tokens[given[name]] = flag
    return " ".join(tokens)


def configure_jax(cpu_devices: int | None = None) -> None:
    """Set JAX up as the `evoac` command runs it; call it before importing jax.

    Adds to `os.environ["XLA_FLAGS"]` (which JAX reads once, when it starts its backend, and
    which the processes started from this one inherit) the flags it does not set already:

    - `--xla_force_host_platform_device_count=N`: N CPU devices, which the runner splits the
      seeds over. N is `cpu_devices` (replacing a count already in `XLA_FLAGS`), else the count
      already there, else `$EVOAC_CPU_DEVICES`, else one per core this process may use.
    - `SPEED_FLAGS`, on the jaxlib releases they were tested on.

    Where JAX will run on a GPU (`gpu_visible`), the seeds go over the GPUs, so it sets
    neither (the CPU flags were measured on CPUs only), unless `cpu_devices` or
    `$EVOAC_CPU_DEVICES` asks for CPU devices. `EVOAC_XLA_FLAGS=0` leaves `XLA_FLAGS` alone.
    Called once JAX's backend runs, it cannot change the device count or the flags: it warns
    in one line and leaves `XLA_FLAGS` alone.
    Either way, JAX then lowers its threefry hash unrolled on CPU: the same random bits,
    cheaper steps, for the programs compiled from then on.
    """
    if cpu_devices is not None and (
        not isinstance(cpu_devices, int) or isinstance(cpu_devices, bool) or cpu_devices < 1
    ):
        raise ValueError(f"cpu_devices={cpu_devices!r}; expected an int >= 1 or None")
    _set_xla_flags(cpu_devices)
    _unroll_threefry_on_cpu()


def unsplit_cpu_hint() -> str | None:
    """A one-line hint where JAX runs on one CPU device though this process may use more
    cores and nothing chose that count (`configure_jax` was not called before JAX started);
    else None. Imports jax."""
    import jax

    if jax.default_backend() != "cpu" or len(jax.devices()) > 1:
        return None
    if DEVICE_COUNT_FLAG in os.environ.get("XLA_FLAGS", "") or _flags_disabled():
        return None
    cores = cpu_device_count()
    if cores < 2:
        return None
    return (
        f"evoac: training on 1 CPU device though this process may use {cores} cores; call "
        f"evoac.configure_jax() before importing jax to split the seeds over {cores} devices "
        "(the evoac command does)"
    )


def _flags_disabled() -> bool:
    return os.environ.get(DISABLE_ENV, "").strip().lower() in ("0", "off", "false", "no")


def _set_xla_flags(cpu_devices: int | None) -> None:
    if _flags_disabled():
        return
    asked = cpu_devices is not None or os.environ.get(CPU_DEVICES_ENV, "").strip()
    if not asked and gpu_visible():
        return
    current = os.environ.get("XLA_FLAGS", "")
    wanted = xla_flags(current, cpu_devices, speed=_jaxlib_tested())
    if wanted.split() == current.split():
        return
    if _backend_started():
        warnings.warn(
            f"evoac.configure_jax(): JAX's backend already runs, with {_cpu_devices_now()}; "
            "its device count and XLA flags cannot change now: call evoac.configure_jax() "
            "before importing jax (in a notebook: restart the kernel)",
            stacklevel=3,
        )
        return
    os.environ["XLA_FLAGS"] = wanted


def _jaxlib_tested() -> bool:
    try:
        from jaxlib.version import __version__  # 30 ms; starts no backend
    except ImportError:  # pragma: no cover
        return False
    major_minor = tuple(int(part) for part in __version__.split(".")[:2] if part.isdigit())
    return major_minor in TESTED_JAXLIB


def _backend_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):  # pragma: no cover - depends on the JAX version
        return True


def _cpu_devices_now() -> str:
    import jax

    try:
        count = len(jax.devices("cpu"))
    except RuntimeError:  # pragma: no cover - no CPU backend (JAX_PLATFORMS)
        count = 0
    return f"{count} CPU device{'' if count == 1 else 's'}"


def _unroll_threefry_on_cpu() -> None:
    """Lower JAX's threefry hash without its rolled 5-iteration loop on CPU too.

    JAX rolls the hash into a `fori_loop` on CPU to save compile time, but inside an
    environment loop that adds a nested while loop (with its own thunks and copies) to every
    random draw of every step. Unrolled, the same bits come out, each step is cheaper and the
    programs here even compile faster. A no-op if JAX's internals have moved.
    """
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as threefry
    except ImportError:  # pragma: no cover - depends on the JAX version
        return
    rule = getattr(threefry, "_threefry2x32_lowering_rule", None)
    if rule is not None:
        mlir.register_lowering(threefry.threefry2x32_p, rule, platform="cpu")
