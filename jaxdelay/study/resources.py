"""What a sweep needs, estimated before anything runs and checked against what the machine has.

A sweep that cannot fit is refused with one line giving the estimate (a ``ValueError``), before anything is
computed or written, instead of dying in XLA or in the kernel's out-of-memory killer halfway through.

Memory: the peak resident memory of the process, measured as ``ru_maxrss`` of ``run_sweep`` in a fresh
process on the 2-core development machine (float64; p from 5 to 1000, chunks of 64 to 4096 draws, one or two
devices, up to 2048 kept trajectories of 3000 steps; the measurements are in the issue 16 report). With
``n = p_max + 3``, ``h`` the plant's input history (``history_length``) and 8-byte floats:

    peak = BASE                                         jax and jaxdelay imported, the backend started
         + COMPILE_FIXED + COMPILE_PER_N * n            compiling the kernel (its graph grows with n)
         + (BLOCK_FIXED + BLOCK_PER_DEVICE * devices) * BLOCK * (n^2 + h) * 8
                                                        the blocks of 64 draws being run: P, P^-1, the
                                                        input history and XLA's temporaries
         + CALL_FACTOR * call_size * n^2 * 8            one call's inputs (P0, P0^-1), on the host and the device
         + kept trajectories (x, u, eta, eta_hat, V and theta_hat: n_steps * (n + 5) * 8 bytes each):
           those of TRAJECTORY_CHUNKS chunks, padded to whole blocks, or all of them if fewer (the memory
           of finished chunks is freed, but the allocator keeps some of it), and their kernel's compilation;
           without ``out``, IN_MEMORY_FACTOR times all of them instead (the chunks' and their concatenation)
         + rows * row_bytes                             the result columns (``column_dtypes``)

Least squares over the measurements gave the constants; re-measured in fresh processes by ``python
benchmarks/memory_model.py`` (19 sweeps, p 5 to 400, peaks 0.25 to 3.8 GB) the model is within 16 % of every
peak, which varies by about that much between runs of one sweep (the allocator, XLA's threads). The check
therefore allows the model ``MARGIN``: it refuses a sweep when ``MARGIN`` times the estimate exceeds the
caller's ``max_memory``, or ``MemAvailable`` of ``/proc/meminfo`` (what can be allocated without swapping;
``os.sysconf`` elsewhere) plus the part of BASE the process already holds.

Disk: every result row and kept trajectory is written twice (the chunk files, then ``results.npz`` or the
shard), plus ``CHUNK_FILE_BYTES`` per chunk file (zip and .npy headers, the spec, the checksums); checked
against the free space of the file system that holds ``out``, less the chunk files already there.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from jaxdelay.loop.batching import BLOCK
from jaxdelay.study.engine import Engine, column_dtypes
from jaxdelay.study.spec import SweepSpec

__all__ = [
    "BASE",
    "BLOCK_FIXED",
    "BLOCK_PER_DEVICE",
    "CALL_FACTOR",
    "CHUNK_FILE_BYTES",
    "COMPILE_FIXED",
    "COMPILE_PER_N",
    "IN_MEMORY_FACTOR",
    "MARGIN",
    "TRAJECTORY_CHUNKS",
    "available_memory",
    "check_resources",
    "estimate_disk",
    "estimate_memory",
]

_MB = 2**20
BASE = 190 * _MB
COMPILE_FIXED = 34 * _MB
COMPILE_PER_N = 1.25 * _MB
BLOCK_FIXED = 5.1
BLOCK_PER_DEVICE = 1.5
CALL_FACTOR = 4.05
IN_MEMORY_FACTOR = 2.0
TRAJECTORY_CHUNKS = 3.5
MARGIN = 1.2
CHUNK_FILE_BYTES = 16 * 1024


_ROW_BYTES: dict[tuple, int] = {}


def _row_bytes(spec: SweepSpec) -> int:
    """Bytes of one result row. Which columns a sweep has, and their dtypes, depend on which quantities it
    samples and on its kernel choices, never on their values: one trace per such layout and process, so that
    repeated sweeps (a benchmark, a falsifier's shrinking) pay nothing for it."""
    sampled = tuple(sorted([*spec.sources.axes, *spec.sources.dists]))
    layout = (spec.form, spec.scenario, spec.sensitivity_threshold is not None, sampled)
    if layout not in _ROW_BYTES:
        _ROW_BYTES[layout] = sum(dtype.itemsize for dtype in column_dtypes(spec).values())
    return _ROW_BYTES[layout]


def estimate_memory(spec: SweepSpec, engine: Engine, rows: int, kept_per_chunk: int, n_kept: int, out: bool) -> int:
    """Estimated peak resident bytes of a sweep of ``spec`` run by ``engine`` (the module docstring's model):
    ``rows`` result rows in this process, at most ``kept_per_chunk`` of its ``n_kept`` kept trajectories in
    one chunk, written to a directory (``out``) or all held in memory."""
    n, h = engine.n, engine.history_length
    compile_kernel = COMPILE_FIXED + COMPILE_PER_N * n
    trajectory = spec.n_steps * (n + 5) * 8
    if out:
        kept = min(n_kept, TRAJECTORY_CHUNKS * -(-kept_per_chunk // BLOCK) * BLOCK) * trajectory
    else:
        kept = IN_MEMORY_FACTOR * n_kept * trajectory
    return int(
        BASE
        + compile_kernel
        + (BLOCK_FIXED + BLOCK_PER_DEVICE * len(engine.devices)) * BLOCK * (n * n + h) * 8
        + CALL_FACTOR * engine.call_size * n * n * 8
        + (kept + compile_kernel if n_kept else 0)
        + rows * _row_bytes(spec)
    )


def estimate_disk(spec: SweepSpec, engine: Engine, rows: int, n_chunks: int, n_kept: int) -> int:
    """Estimated bytes a sweep writes: its chunk files and its results (the module docstring's model)."""
    data = rows * _row_bytes(spec) + n_kept * (spec.n_steps * (engine.n + 5) * 8 + 8)
    return int(2 * data + n_chunks * CHUNK_FILE_BYTES)


def available_memory() -> int | None:
    """Bytes this process can still allocate without swapping (``MemAvailable``), or ``None`` if unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _resident() -> int:
    """Bytes this process holds now."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError, AttributeError):
        return 0


def _gb(n_bytes: float) -> str:
    return f"{n_bytes / 2**30:.3g} GB" if n_bytes >= 2**30 else f"{n_bytes / _MB:.3g} MB"


def check_resources(
    spec: SweepSpec,
    engine: Engine,
    rows: int,
    n_chunks: int,
    kept_per_chunk: int,
    n_kept: int,
    out=None,
    max_memory: int | None = None,
) -> None:
    """Refuse (``ValueError``, one line with the estimate) a sweep whose estimated peak memory exceeds what
    is available or ``max_memory`` (bytes), or whose files exceed the free space where ``out`` is.

    Args:
        spec, engine: the sweep.
        rows, n_chunks: this process's result rows and chunks.
        kept_per_chunk, n_kept: the most kept trajectories in one of its chunks, and all of them.
        out: the sweep's directory (``None``: everything is kept in memory).
        max_memory: the caller's limit, in bytes.
    """
    if max_memory is not None and (isinstance(max_memory, bool) or not isinstance(max_memory, (int, np.integer))):
        raise ValueError(f"max_memory must be a whole number of bytes, got {max_memory!r}")
    if max_memory is not None and max_memory < 1:
        raise ValueError(f"max_memory must be >= 1 byte, got {max_memory!r}")
    memory = estimate_memory(spec, engine, rows, kept_per_chunk, n_kept, out is not None)
    what = (
        f"p_max = {spec.p_max}, {len(engine.devices)} device(s) x {engine.call_size // len(engine.devices)} draws "
        f"per call, {rows} result rows" + (f", {kept_per_chunk} kept trajectories per chunk" if kept_per_chunk else "")
    )
    what += f"; {MARGIN - 1:.0%} more allowed for the estimate's error"
    advice = "use a smaller chunk_size (--chunk-size), fewer devices, fewer kept trajectories or a smaller p"
    if max_memory is not None and MARGIN * memory > max_memory:
        raise ValueError(
            f"the sweep needs about {_gb(memory)} of memory ({what}), more than max_memory = {_gb(max_memory)}; "
            f"{advice}"
        )
    available = available_memory()
    # The estimate is a fresh process's peak, whose BASE this process already holds (or more, if it ran before).
    if available is not None and MARGIN * memory - min(_resident(), BASE) > available:
        raise ValueError(
            f"the sweep needs about {_gb(memory)} of memory ({what}), more than this machine has available "
            f"({_gb(available)} beyond what this process holds); {advice}"
        )
    if out is None:
        return
    out = Path(out)
    disk = estimate_disk(spec, engine, rows, n_chunks, n_kept)
    existing = out
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        return  # out is under a file: SweepDirectory says so
    written = sum(path.stat().st_size for path in (out / "chunks").glob("chunk_*.npz")) if out.is_dir() else 0
    free = shutil.disk_usage(existing).free
    if disk - written > free:
        raise ValueError(
            f"the sweep needs about {_gb(disk - written)} of disk in {out} (its chunk files and results), more than "
            f"the {_gb(free)} free there; free some space or choose another out"
        )
