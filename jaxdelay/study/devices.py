"""Process-wide settings for running sweeps: CPU devices and the persistent compilation cache.

Both must be decided before JAX starts its backend (its first computation): the CLI applies them first thing.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np

__all__ = [
    "available_cores",
    "check_positive_int",
    "cpu_device_limit",
    "enable_compilation_cache",
    "local_devices",
    "use_cpu_devices",
]


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, where the system has one): the most CPU devices
    worth splitting the CPU into (``use_cpu_devices``), one core each."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def cpu_device_limit() -> int:
    """The most CPU devices this process can have usefully: ``available_cores``, or the count it already set
    with ``use_cpu_devices`` if that is more (a process that split its CPU before, as the test suite does). More
    devices than cores only pad every kernel call (999 devices on 2 cores: each call 999 blocks of draws)."""
    return max(available_cores(), jax.config.jax_num_cpu_devices)


def check_positive_int(name: str, value) -> int:
    """``value`` as an int, which must be a whole number >= 1 (a ``ValueError`` naming ``name`` otherwise)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a whole number >= 1, got {value!r}")
    return int(value)


def local_devices(devices=None) -> list:
    """This process's first ``devices`` JAX devices (default all), checked against what JAX has."""
    available = jax.local_devices()
    if devices is None:
        return available
    count = check_positive_int("devices", devices)
    if count > len(available):
        raise ValueError(
            f"devices = {count} but JAX has {len(available)} local device(s); on CPU set the count before JAX "
            "starts (jaxdelay.use_cpu_devices, or the CLI's --devices)"
        )
    return available[:count]


def use_cpu_devices(n: int) -> None:
    """Split the CPU into ``n`` XLA devices (one core each) so a sweep can use ``n`` cores.

    Must run before JAX starts its backend (before the first computation); raises ``ValueError`` after.
    """
    n = check_positive_int("n", n)
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError as err:  # the backend is already up
        if len(jax.local_devices()) != n:
            raise ValueError(
                f"cannot set {n} CPU devices: JAX has already started with {len(jax.local_devices())}"
            ) from err


def enable_compilation_cache(path=None) -> Path:
    """Keep compiled kernels on disk, so a new process with the same shapes does not compile them again.

    ``path`` defaults to ``$JAXDELAY_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxdelay/xla`` (``~/.cache/...``).
    Every compiled program is kept, however quick its compile (JAX's defaults skip those under 1 s, and a
    sweep compiles several). The cache is JAX's persistent compilation cache: keyed by the program, the
    jax/XLA version and the machine, so a stale entry is never used. Like any compiled-code cache it must
    not be writable by people you do not trust. Call it before the first compilation. Returns the path.
    """
    if path is None:
        path = os.environ.get("JAXDELAY_CACHE_DIR") or (
            Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "jaxdelay" / "xla"
        )
    path = Path(path).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(
            f"cannot create the compilation cache directory {str(path)!r}: {err.strerror or err}"
        ) from None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path
