"""``run_sweep``: every draw of a spec through the engine, chunk by chunk, saved as it goes, resumable.

Data flows one way: spec -> draws (``SweepSpec.sample``, keyed by draw index) -> kernel (scan over time, in
blocks of draws, ``shard_map`` over devices; ``jaxdelay.study.engine``) -> per-draw metrics -> ``Results``.
With ``out`` every finished chunk is written as it completes (``jaxdelay.study.store``, which also locks the
directory for the whole sweep), so an interrupted sweep continues with ``resume=True``. What the sweep needs
(memory, disk) is checked before anything runs (``jaxdelay.study.resources``).
"""

from __future__ import annotations

import contextlib
import os
import platform
import sys
import time
from datetime import UTC, datetime

import jax
import numpy as np

from jaxdelay import _validate
from jaxdelay._version import __version__
from jaxdelay.loop.batching import BLOCK
from jaxdelay.study.devices import check_positive_int, local_devices
from jaxdelay.study.engine import Engine
from jaxdelay.study.resources import check_resources
from jaxdelay.study.results import Results
from jaxdelay.study.spec import SweepSpec
from jaxdelay.study.store import SweepDirectory, manifest_defaults, numerics

__all__ = ["DEFAULT_CHUNK", "default_chunk_size", "run_sweep"]

#: Draws per device per kernel call by default (``default_chunk_size``).
DEFAULT_CHUNK = 1024


def default_chunk_size(n_draws: int, n_devices: int = 1) -> int:
    """Draws per device per kernel call when none is given: at most ``DEFAULT_CHUNK``, whole blocks.

    The kernel runs a call's draws in blocks of ``BLOCK``, so the chunk only sets how often the
    host steps in (sampling, results, the chunk file, the progress bar). Measured on this project's
    2-core machine (benchmarks/README.md): at 1024 draws per device the host's share of a sweep is about
    15 % at p = 5, and a call takes 0.03 s (p = 5) to 0.2 s (p = 20). The calls a sweep needs at that
    size share its draws evenly, in whole blocks, so the last call is not mostly padding (3000 draws on
    two devices: two calls of 768 per device, not 1024). The chunk size never changes a result, only
    the speed.
    """
    per_device = -(-check_positive_int("n_draws", n_draws) // check_positive_int("n_devices", n_devices))
    calls = -(-per_device // DEFAULT_CHUNK)
    return int(-(-per_device // (calls * BLOCK)) * BLOCK)


def _my_chunks(n_chunks: int, process_index: int, process_count: int) -> range:
    """Process ``process_index``'s contiguous, disjoint share of the chunks."""
    return range(n_chunks * process_index // process_count, n_chunks * (process_index + 1) // process_count)


def run_sweep(
    spec: SweepSpec,
    out=None,
    *,
    chunk_size: int | None = None,
    devices: int | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    keep_trajectories=None,
    process_index: int | None = None,
    process_count: int | None = None,
    max_memory: int | None = None,
) -> Results:
    """Run every draw of ``spec`` and return its per-draw parameters and metrics.

    Args:
        spec: the study.
        out: directory for crash-safe chunk files and the results (``None``: keep everything in memory).
        chunk_size: draws per device per kernel call (the last chunk is padded, so nothing recompiles);
            default: the resumed sweep's, else ``default_chunk_size``; one above ``spec.n_draws`` is taken as
            ``n_draws`` (nothing more could fill it). It changes the speed, never a result.
        devices: how many local JAX devices to shard over (default all). On CPU, one XLA device uses one
            core: see ``use_cpu_devices``.
        resume: continue the sweep already in ``out`` (same spec, chunk size, kept draws and numerics:
            ``jaxdelay.study.store.RESUME_KEYS``), computing only the chunks that are missing or fail
            verification. Without a sweep in ``out`` it starts one.
        overwrite: start afresh in an ``out`` that holds a sweep, removing first what that sweep wrote (its
            manifest, chunks, results, shards and figures) and nothing else: an ``out`` that also holds other
            files is refused, naming them, with nothing removed. Not with ``resume``, nor in a multi-process run.
        progress: show a progress bar (draws, draws/s, time left) on stderr.
        keep_trajectories: draw indices whose full trajectories to keep (``Results.trajectories``); default
            none, or on a resume the sweep's own. They are computed and written chunk by chunk, and with
            ``out`` the returned ones are mapped from ``results.npz``, so memory stays bounded by a chunk.
        process_index, process_count: this process's share of a multi-process run (default: JAX's
            ``jax.process_index()`` and ``jax.process_count()``, set by ``jax.distributed.initialize``).
        max_memory: refuse the sweep if its estimated peak memory (bytes) exceeds this, as it is refused
            when it exceeds what the machine has available (``jaxdelay.study.resources``).

    Returns:
        ``Results`` with this process's draws: all of them in a single-process run. With ``out`` it is
        also saved, as ``out/results.npz`` (one process) or ``out/shard_NNN.npz`` (several).

    Raises:
        ValueError: bad arguments, a sweep this machine cannot hold, a directory that is in use or holds
            data this sweep (or, with ``overwrite``, the sweep it replaces) did not write, or a resume that does
            not match what ``out`` holds; before any compute and before anything is written.
        OSError: a failure to write (a full disk): the chunks written before it are kept, for a resume.
    """
    from tqdm.auto import tqdm

    if not isinstance(spec, SweepSpec):
        raise ValueError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    process_index = jax.process_index() if process_index is None else process_index
    process_count = jax.process_count() if process_count is None else check_positive_int("process_count", process_count)
    if overwrite and resume:
        raise ValueError("overwrite and resume cannot be combined: one starts the sweep afresh, the other continues it")
    if overwrite and process_count > 1:
        raise ValueError("overwrite is for a single-process sweep: remove the sweep's files before a multi-process run")
    devices_ = local_devices(devices)
    defaults = manifest_defaults(out) if out is not None and resume else {}
    if chunk_size is None:
        chunk_size = defaults.get("chunk_size") or default_chunk_size(spec.n_draws, len(devices_) * process_count)
    chunk_size = min(check_positive_int("chunk_size", chunk_size), spec.n_draws)
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index must be in [0, {process_count - 1}], got {process_index}")
    if keep_trajectories is None:
        keep_trajectories = defaults.get("keep_trajectories", ())
    bad = f"keep_trajectories must be draw indices in [0, {spec.n_draws - 1}]"
    try:
        keep = np.unique(np.asarray(keep_trajectories, dtype=np.int64))
    except (OverflowError, TypeError, ValueError):  # an index beyond int64, or not a whole number at all
        raise ValueError(f"{bad}, got {_validate.shown(keep_trajectories)}") from None
    if keep.size and (keep[0] < 0 or keep[-1] >= spec.n_draws):
        raise ValueError(bad)
    if keep.size and spec.parsed_variants:
        raise ValueError(
            "keep_trajectories is not available for a spec with [[variants]] (not implemented): keep them from a "
            "spec of the variant's settings alone"
        )
    n_chunks = -(-spec.n_draws // chunk_size)
    mine = _my_chunks(n_chunks, process_index, process_count)
    if not mine:
        raise ValueError(f"process {process_index} has no chunks: {n_chunks} chunks for {process_count} processes")
    engine = Engine(spec, chunk_size, devices_)
    n_variants = len(engine.runs)  # one row per draw and variant
    draws_here = min(mine.stop * chunk_size, spec.n_draws) - mine.start * chunk_size
    rows = draws_here * n_variants
    kept_chunks = keep[(keep >= mine.start * chunk_size) & (keep < mine.stop * chunk_size)] // chunk_size
    kept_per_chunk = np.unique(kept_chunks, return_counts=True)[1].tolist()  # of the chunks that keep any
    check_resources(spec, engine, rows, len(mine), kept_per_chunk, out, max_memory)

    with contextlib.ExitStack() as held:
        directory = None
        if out is not None:
            directory = held.enter_context(
                SweepDirectory(out, spec, chunk_size, keep, resume, mine, process_index, process_count, overwrite)
            )
        start = time.perf_counter()
        columns = _ColumnStore(_chunk_draws(mine[0], chunk_size, spec.n_draws)[0], draws_here, n_variants)
        kept: list[dict] = []  # without out: the kept trajectories, chunk by chunk
        todo = []
        for chunk in mine:
            part = None
            if directory is not None and resume:
                part = directory.read_chunk(chunk, np.tile(_chunk_draws(chunk, chunk_size, spec.n_draws), n_variants))
            if part is None:
                todo.append(chunk)
            else:
                columns.place(part.columns)
        # To a log file (stderr not a terminal), every redraw would be a line: one every 30 s there.
        interactive = sys.stderr.isatty()
        bar = held.enter_context(
            tqdm(
                mininterval=0.1 if interactive else 30.0,
                total=draws_here,
                unit="draw",
                disable=not progress,
                smoothing=0.1,
                dynamic_ncols=True,
                initial=draws_here - sum(_chunk_draws(c, chunk_size, spec.n_draws).size for c in todo),
            )
        )
        per_call = len(engine.devices)
        for first in range(0, len(todo), per_call):
            group = todo[first : first + per_call]
            wanted = [_chunk_draws(c, chunk_size, spec.n_draws) for c in group]
            indices = np.concatenate(wanted)
            # Pad the last call with copies of a real draw: the shapes never change, so nothing recompiles.
            padded = np.concatenate([indices, np.full(engine.call_size - indices.size, indices[-1])])
            computed = engine.run(padded)
            offset = 0
            for chunk, draws in zip(group, wanted, strict=True):
                # Each variant's rows of this chunk (computed is variant-major, call_size rows per variant).
                rows_of = np.concatenate(
                    [v * engine.call_size + offset + np.arange(draws.size) for v in range(n_variants)]
                )
                part = {name: col[rows_of] for name, col in computed.items()}
                offset += draws.size
                trajectories = _trajectories(engine, keep[np.isin(keep, draws)])
                if directory is not None:
                    directory.write_chunk(chunk, part, trajectories)
                elif trajectories is not None:
                    kept.append(trajectories)
                columns.place(part)
                bar.update(draws.size)
        bar.close()

        metadata = _metadata(spec, engine, chunk_size, process_count, time.perf_counter() - start)
        results = Results(
            columns.columns,
            spec=spec.to_dict(),
            metadata=metadata,
            grid_axes=spec.grid_axes,
            trajectories={name: np.concatenate([t[name] for t in kept]) for name in kept[0]} if kept else None,
        )
        return results if directory is None else directory.save(results)


def _trajectories(engine: Engine, draws: np.ndarray) -> dict[str, np.ndarray] | None:
    """The full trajectories of ``draws`` (``None`` for none), run in whole blocks so that every number of
    kept draws up to ``BLOCK`` shares one compiled kernel."""
    if not draws.size:
        return None
    padded = np.concatenate([draws, np.full(-draws.size % BLOCK, draws[0])])
    return {name: value[: draws.size] for name, value in engine.trajectories(padded).items()}


class _ColumnStore:
    """This process's result columns, allocated once and filled chunk by chunk in draw order (with variants:
    by variant, then draw).

    Keeping every chunk's columns and joining them at the end held the results two to three times over
    (the chunks, the joined copy, and its sort by draw): 0.66 KB per draw at 10^6 draws where the columns
    themselves take 0.19 KB (benchmarks/scaling.py).
    """

    def __init__(self, first_draw: int, n_draws: int, n_variants: int = 1):
        self.first_draw, self.n_draws = first_draw, n_draws
        self.size = n_draws * n_variants
        self.columns: dict[str, np.ndarray] | None = None

    def place(self, part: dict[str, np.ndarray]) -> None:
        """Copy one chunk's columns (with their ``draw`` and any ``variant`` column) to where its rows belong."""
        if self.columns is None:
            self.columns = {name: np.empty((self.size, *col.shape[1:]), col.dtype) for name, col in part.items()}
        at = np.asarray(part["draw"]) - self.first_draw
        if "variant" in part:
            at = at + np.asarray(part["variant"]) * self.n_draws
        for name, column in self.columns.items():
            column[at] = part[name]


def _chunk_draws(chunk: int, chunk_size: int, n_draws: int) -> np.ndarray:
    return np.arange(chunk * chunk_size, min((chunk + 1) * chunk_size, n_draws), dtype=np.int64)


def _metadata(spec: SweepSpec, engine: Engine, chunk_size: int, process_count: int, wall_time: float) -> dict:
    return {
        "seed": spec.seed,
        "n_draws": spec.n_draws,
        "n_steps": spec.n_steps,
        "fingerprint": spec.fingerprint(),
        "jaxdelay_version": __version__,
        **numerics(),  # which jax, jaxlib, numpy, source and XLA setting made these numbers
        "precision": "float64",
        "devices": [str(d) for d in engine.devices],
        "chunk_size": chunk_size,
        "process_count": process_count,
        "wall_time_s": round(wall_time, 3),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        # The machine that ran it (no host name): what a report says the numbers and timings come from.
        "machine": {
            "platform": platform.platform(),
            "processor": platform.machine(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
        },
    }
