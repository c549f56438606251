"""Shared helpers of the benchmarks: machine and version report, peak-memory probes, JAX compile timing.

Peak memory. Linux keeps one high-water mark of a process's resident set (``VmHWM``, which is also what
``getrusage(RUSAGE_SELF).ru_maxrss`` reports). Writing ``5`` to ``/proc/self/clear_refs`` resets it to the
current RSS, so ``PeakRSS`` can measure the peak of one stage of a process: the largest RSS the whole
process reached during the stage (Python, JAX/XLA, numba runtimes, compiled code and buffers included),
and its increase over the RSS when the stage started. Where the reset is not permitted, the stage peak is
the process peak so far, and ``PeakRSS.resettable`` says so.
"""

from __future__ import annotations

import contextlib
import os
import platform
import resource
import sys
import time
from pathlib import Path

_CLEAR_REFS = "/proc/self/clear_refs"


def _status_kb(field: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def rss_mb() -> float:
    """The current resident set size, MB."""
    kb = _status_kb("VmRSS")
    return float("nan") if kb is None else kb / 1024


def maxrss_mb() -> float:
    """``getrusage(RUSAGE_SELF).ru_maxrss``: the process's peak RSS (since the last reset), MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def reset_peak_rss() -> bool:
    """Reset the process's RSS high-water mark to its current RSS; whether that worked."""
    try:
        with open(_CLEAR_REFS, "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


class PeakRSS:
    """``with PeakRSS() as m: ...`` then ``m.peak_mb`` (process peak RSS during the block) and ``m.increase_mb``."""

    def __enter__(self):
        self.resettable = reset_peak_rss()
        self.start_mb = rss_mb()
        return self

    def __exit__(self, *exc):
        hwm = _status_kb("VmHWM")
        self.peak_mb = maxrss_mb() if hwm is None else hwm / 1024
        self.end_mb = rss_mb()
        self.increase_mb = self.peak_mb - self.start_mb
        return False


class CompileTimer:
    """Sums JAX's compile-duration events (trace to jaxpr, lower to MLIR, XLA backend compile) while active."""

    EVENTS = {
        "/jax/core/compile/jaxpr_trace_duration": "trace_s",
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
        "/jax/core/compile/backend_compile_duration": "xla_compile_s",
    }

    def __init__(self):
        self.totals = dict.fromkeys(self.EVENTS.values(), 0.0)
        self._active = False
        from jax import monitoring

        monitoring.register_event_duration_secs_listener(self._listen)

    def _listen(self, event, duration, **_):
        if self._active and event in self.EVENTS:
            self.totals[self.EVENTS[event]] += duration

    @contextlib.contextmanager
    def measure(self):
        """Yields a dict that holds, after the block, the compile durations inside it and their ``total_s``."""
        self.totals = dict.fromkeys(self.EVENTS.values(), 0.0)
        result = {}
        self._active = True
        try:
            yield result
        finally:
            self._active = False
            result.update(self.totals)
            result["total_s"] = sum(self.totals.values())


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict:
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    mem_gb = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    mem_gb = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "usable_cpus": usable,
        "memory_gb": mem_gb,
        "platform": platform.platform(),
        "load_average_at_start": [round(v, 2) for v in os.getloadavg()],
    }


def versions() -> dict:
    import jax
    import jaxlib
    import numpy as np

    import jaxdelay

    out = {
        "jaxdelay_git": jaxdelay_git(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": np.__version__,
        "jaxdelay": jaxdelay.__version__,
    }
    try:
        import numba

        out["numba"] = numba.__version__
    except ImportError:
        out["numba"] = None
    return out


def jaxdelay_git() -> str | None:
    """The commit of the jaxdelay checkout being measured, and the files of jaxdelay/ that differ from it."""
    import subprocess

    import jaxdelay

    root = Path(jaxdelay.__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--", "jaxdelay"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    changed = sorted({line[3:].strip() for line in dirty.splitlines() if line.strip()})
    return head + (f" + uncommitted changes to {', '.join(changed)}" if changed else "")


def precision() -> str:
    import jax
    import jax.numpy as jnp

    return "float64" if jax.config.jax_enable_x64 and jnp.zeros(()).dtype == jnp.float64 else "float32"


def timed(fn, *args, **kwargs):
    """``(result, wall seconds)`` of one call."""
    t = time.perf_counter()
    result = fn(*args, **kwargs)
    return result, time.perf_counter() - t


def print_header(info: dict) -> None:
    m, v = info["machine"], info["versions"]
    print(
        f"machine: {m['cpu_model']}, {m['cpu_count']} cores ({m['usable_cpus']} usable), {m['memory_gb']} GB, "
        f"load average at start {m['load_average_at_start']}"
    )
    print("versions: " + ", ".join(f"{k} {val}" for k, val in v.items()) + f"; precision {info['precision']}")
