"""What a sweep needs, estimated before anything runs and checked against what the machine has.

A sweep that cannot fit is refused with one line giving the estimate (a ``ValueError``), before anything is
computed or written, instead of dying in XLA or in the kernel's out-of-memory killer halfway through.

Memory: the peak resident memory of the process, measured as ``ru_maxrss`` of ``run_sweep`` in a fresh
process on the 2-core development machine (float64; p from 5 to 1000, chunks of 64 to 4096 draws, one or two
devices, up to 2048 kept trajectories of 3000 to 100000 steps). With ``n = p_max + 3``, ``h`` the plant's
input history (``history_length``) and 8-byte floats:

    peak = BASE                                         jax and jaxdelay imported, the backend started
         + COMPILE_FIXED + COMPILE_PER_N * n            compiling the kernel (its graph grows with n)
         + (BLOCK_FIXED + BLOCK_PER_DEVICE * devices) * BLOCK * (n^2 + h) * 8
                                                        the blocks of 64 draws being run: P, P^-1, the
                                                        input history and XLA's temporaries
         + CALL_FACTOR * call_size * n^2 * 8            one call's inputs (P0, P0^-1), on the host and the device
         + kept trajectories (x, u, eta, eta_hat, V and theta_hat: n_steps * (n + 5) * 8 bytes each), counted
           as the kernel computes them: a chunk's kept draws in whole blocks of BLOCK (one kept draw is a block
           of 64, padded with copies), plus KEPT_SCRATCH blocks of XLA's temporaries, and their kernel's
           compilation. With ``out`` the blocks of at most TRAJECTORY_CHUNKS chunks (a written chunk's memory is
           freed, but the allocator keeps some of it); without, every chunk's blocks stay held (its kept draws
           are views of them) and their concatenation besides
         + rows * row_bytes                             the result columns (``column_dtypes``)

Least squares over the measurements gave the constants; re-measured in fresh processes by ``python
benchmarks/memory_model.py`` (19 sweeps, p 5 to 400, peaks 0.25 to 3.8 GB) the model is within 16 % of every
peak, which varies by about that much between runs of one sweep (the allocator, XLA's threads). Kept
trajectories, measured on their own (1 to 2048 kept draws, 1 to 8 chunks with kept draws, 3000 to 100000
steps, p = 5): the model is within 5 % of one chunk's peak and up to 30 % above where several chunks keep a
few draws each (what the allocator keeps of a written chunk varies). The check therefore allows the model
``MARGIN``: it refuses a sweep when ``MARGIN`` times the estimate exceeds the caller's ``max_memory``, or
``MemAvailable`` of ``/proc/meminfo`` (what can be allocated without swapping; ``os.sysconf`` elsewhere) plus
the part of BASE the process already holds. A caller that holds more (``jaxdelay.study.sobol``: the sample and
SALib's bootstrap) adds it as ``extra``.

Disk: every result row and kept trajectory is written twice (the chunk files, then ``results.npz`` or the
shard), each file with its zip and ``.npy`` headers and its text members: the spec, which every file holds
(as a numpy unicode array, 4 bytes per character: a spec with a long ``choice`` list is mostly text), the
metadata (a chunk's holds the sha256 of every array) and the grid; and the manifest, the spec once more.
Checked against the free space of the file system that holds ``out``, less the chunk files already there;
within 10 % of what a sweep writes (tests/test_faults.py measures it).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from jaxdelay.loop.batching import BLOCK
from jaxdelay.study.engine import TRAJECTORY_FIELDS as FIELDS
from jaxdelay.study.engine import Engine, column_dtypes
from jaxdelay.study.spec import SweepSpec

__all__ = [
    "BASE",
    "BLOCK_FIXED",
    "BLOCK_PER_DEVICE",
    "CALL_FACTOR",
    "COMPILE_FIXED",
    "COMPILE_PER_N",
    "KEPT_SCRATCH",
    "MARGIN",
    "TRAJECTORY_CHUNKS",
    "available_memory",
    "check_resources",
    "estimate_disk",
    "estimate_memory",
    "row_bytes",
    "sweep_columns",
]

_MB = 2**20
BASE = 190 * _MB
COMPILE_FIXED = 34 * _MB
COMPILE_PER_N = 1.25 * _MB
BLOCK_FIXED = 5.1
BLOCK_PER_DEVICE = 1.5
CALL_FACTOR = 4.05
KEPT_SCRATCH = 0.7
TRAJECTORY_CHUNKS = 3.0
MARGIN = 1.2

# The files' parts beside their arrays' data, as ``Results.save`` writes them: a ``.npy`` header, and the zip
# entry's local and central headers (zip64) with the member's name in each; characters of the small texts (the
# format, a sweep's metadata: versions, devices, times) and of a chunk's metadata per array (its name and sha256).
_NPY_HEADER = 128
_ZIP_ENTRY = 96
_ZIP_END = 100
_FORMAT_CHARS = 50
_METADATA_CHARS = 800
_DEVICE_CHARS = 16
_HASH_CHARS = 72


_COLUMNS: dict[tuple, dict] = {}


def sweep_columns(spec: SweepSpec) -> dict[str, np.dtype]:
    """The columns of a sweep of ``spec`` and their dtypes (``column_dtypes``). They depend on which quantities
    it samples and on its kernel choices, never on their values: one trace per such layout and process, so
    that repeated sweeps (a benchmark, a falsifier's shrinking) pay nothing for it."""
    sampled = tuple(sorted([*spec.sources.axes, *spec.sources.dists]))
    variants = tuple(v.scenario for v in spec.parsed_variants)
    layout = (spec.form, spec.scenario, spec.sensitivity_threshold is not None, sampled, variants)
    if layout not in _COLUMNS:
        _COLUMNS[layout] = column_dtypes(spec)
    return dict(_COLUMNS[layout])


def row_bytes(spec: SweepSpec) -> int:
    """Bytes of one result row."""
    return sum(dtype.itemsize for dtype in sweep_columns(spec).values())


def _trajectory_bytes(spec: SweepSpec, engine: Engine) -> int:
    """Bytes of one kept draw's trajectories (``engine.TRAJECTORY_FIELDS``: theta_hat n floats a step, the
    other five one)."""
    return spec.n_steps * (engine.n + 5) * 8


def _blocks(count: int) -> int:
    """``count`` kept draws as the kernel computes them: in whole blocks."""
    return -(-count // BLOCK) * BLOCK


def estimate_memory(spec: SweepSpec, engine: Engine, rows: int, kept: Sequence[int], out: bool) -> int:
    """Estimated peak resident bytes of a sweep of ``spec`` run by ``engine`` (the module docstring's model):
    ``rows`` result rows in this process, ``kept`` the number of kept trajectories in each of its chunks that
    keeps any, written to a directory (``out``) or all held in memory."""
    n, h = engine.n, engine.history_length
    compile_kernel = COMPILE_FIXED + COMPILE_PER_N * n
    held = 0.0
    if kept:
        scratch = KEPT_SCRATCH * BLOCK
        if out:
            held = min(len(kept), TRAJECTORY_CHUNKS) * _blocks(max(kept)) + scratch
        else:
            held = sum(_blocks(k) for k in kept) + sum(kept) + scratch
        held = held * _trajectory_bytes(spec, engine) + compile_kernel
    return int(
        BASE
        + compile_kernel
        + (BLOCK_FIXED + BLOCK_PER_DEVICE * len(engine.devices)) * BLOCK * (n * n + h) * 8
        + CALL_FACTOR * engine.call_size * n * n * 8
        + held
        + rows * row_bytes(spec)
    )


def _npz_bytes(arrays: Mapping[str, float]) -> float:
    """Bytes of a results file whose arrays hold these many bytes of data each (name -> bytes)."""
    return _ZIP_END + sum(_NPY_HEADER + _ZIP_ENTRY + 2 * len(name + ".npy") + size for name, size in arrays.items())


def estimate_disk(spec: SweepSpec, engine: Engine, rows: int, n_chunks: int, kept: Sequence[int]) -> int:
    """Estimated bytes a sweep writes (the module docstring's model): its ``n_chunks`` chunk files holding
    ``rows`` result rows, ``kept`` the number of kept trajectories in each chunk that keeps any, its results
    and its manifest."""
    columns = {name: rows * dtype.itemsize for name, dtype in sweep_columns(spec).items()}  # over all of its files

    def trajectories(count: int) -> dict:  # as _trajectory_bytes: theta_hat n floats a step, the others one
        steps = {name: count * spec.n_steps * 8 * (engine.n if name == "theta_hat" else 1) for name in FIELDS}
        return {"traj_draw": 8 * count, **{f"traj_{name}": size for name, size in steps.items()}}

    grid = [[name, list(values)] for name, values in spec.grid_axes]
    texts = {
        "__format__": _FORMAT_CHARS,
        "__spec__": len(json.dumps(spec.to_dict())),
        "__grid__": len(json.dumps(grid)),
    }
    hashes = _HASH_CHARS * (len(columns) + (len(FIELDS) + 1 if kept else 0)) + sum(map(len, columns))
    chunk_texts = {**texts, "__metadata__": _FORMAT_CHARS + hashes}
    result_texts = {**texts, "__metadata__": _METADATA_CHARS + _DEVICE_CHARS * len(engine.devices)}
    # The columns' data is split over the chunk files: their members' headers are counted once per file.
    chunk_file = _npz_bytes({**dict.fromkeys(columns, 0), **{k: 4 * v for k, v in chunk_texts.items()}})
    chunks = n_chunks * chunk_file + sum(_npz_bytes(trajectories(k)) - _ZIP_END for k in kept)
    results = _npz_bytes({**columns, **trajectories(sum(kept)), **{k: 4 * v for k, v in result_texts.items()}})
    manifest = len(json.dumps({"spec": spec.to_dict()}, indent=1)) + _METADATA_CHARS
    return int(sum(columns.values()) + chunks + results + manifest)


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
    kept: Sequence[int] = (),
    out=None,
    max_memory: int | None = None,
    *,
    extra: Mapping[str, int] | None = None,
    task: str = "the sweep",
) -> None:
    """Refuse (``ValueError``, one line with the estimate) a sweep whose estimated peak memory exceeds what
    is available or ``max_memory`` (bytes), or whose files exceed the free space where ``out`` is.

    Args:
        spec, engine: the sweep.
        rows, n_chunks: this process's result rows and chunks.
        kept: the number of kept trajectories in each of its chunks that keeps any.
        out: the sweep's directory (``None``: everything is kept in memory).
        max_memory: the caller's limit, in bytes.
        extra: what the caller holds besides the sweep (what -> bytes), added to the estimate and named.
        task: what the message says needs the memory.
    """
    if max_memory is not None and (isinstance(max_memory, bool) or not isinstance(max_memory, (int, np.integer))):
        raise ValueError(f"max_memory must be a whole number of bytes, got {max_memory!r}")
    if max_memory is not None and max_memory < 1:
        raise ValueError(f"max_memory must be >= 1 byte, got {max_memory!r}")
    kept = [int(k) for k in kept]
    extra = dict(extra or {})
    memory = estimate_memory(spec, engine, rows, kept, out is not None) + sum(extra.values())
    what = (
        f"p_max = {spec.p_max}, {len(engine.devices)} device(s) x {engine.call_size // len(engine.devices)} draws "
        f"per call, {rows} result rows" + (f", {max(kept)} kept trajectories per chunk" if kept else "")
    )
    what += "".join(f", {_gb(size)} for {name}" for name, size in extra.items())
    what += f"; {MARGIN - 1:.0%} more allowed for the estimate's error"
    advice = "use a smaller chunk_size (--chunk-size), fewer devices, fewer kept trajectories or a smaller p"
    if extra:
        advice = "use a smaller sample, fewer devices or a smaller p"
    if max_memory is not None and MARGIN * memory > max_memory:
        raise ValueError(
            f"{task} needs about {_gb(memory)} of memory ({what}), more than max_memory = {_gb(max_memory)}; {advice}"
        )
    available = available_memory()
    # The estimate is a fresh process's peak, whose BASE this process already holds (or more, if it ran before).
    if available is not None and MARGIN * memory - min(_resident(), BASE) > available:
        raise ValueError(
            f"{task} needs about {_gb(memory)} of memory ({what}), more than this machine has available "
            f"({_gb(available)} beyond what this process holds); {advice}"
        )
    if out is None:
        return
    out = Path(out)
    disk = estimate_disk(spec, engine, rows, n_chunks, kept)
    existing = out
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        return  # out is under a file: SweepDirectory says so
    written = sum(path.stat().st_size for path in (out / "chunks").glob("chunk_*.npz")) if out.is_dir() else 0
    free = shutil.disk_usage(existing).free
    if disk - written > free:
        raise ValueError(
            f"{task} needs about {_gb(disk - written)} of disk in {out} (its chunk files and results), more than "
            f"the {_gb(free)} free there; free some space or choose another out"
        )
