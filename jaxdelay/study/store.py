"""A sweep's directory on disk: the manifest, the chunk files, the shards, and merging them.

Layout (``out`` given to ``run_sweep``)::

    out/sweep.json              what is being run: spec fingerprint, spec, chunk size (written first)
    out/chunks/chunk_000042.npz draws [42 C, 43 C) as a Results file, written atomically
    out/results.npz             every draw, once the sweep is complete (one process)
    out/shard_001.npz           one process's draws, in a multi-process run (``merge`` joins them)

A chunk file is the unit of crash safety: it is written to a temporary file, fsynced and renamed, so after
a SIGKILL each chunk is either complete or absent. A resume re-reads the valid chunk files (a corrupt or
foreign one is recomputed, never used) and computes only the rest.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

from jaxdelay.study.results import Results, load_results
from jaxdelay.study.spec import SweepSpec

__all__ = [
    "MANIFEST",
    "chunk_path",
    "manifest_chunk_size",
    "merge",
    "open_manifest",
    "read_chunk",
    "shard_path",
    "write_chunk",
]

MANIFEST = "sweep.json"
_MANIFEST_WAIT_S = 120  # how long processes 1.. wait for process 0 to create the manifest
_CHUNK_DIR = "chunks"


def chunk_path(out: Path, chunk: int) -> Path:
    """Where chunk ``chunk`` of the sweep in ``out`` is kept."""
    return Path(out) / _CHUNK_DIR / f"chunk_{chunk:06d}.npz"


def shard_path(out: Path, process: int) -> Path:
    """Where process ``process`` of a multi-process run writes its draws."""
    return Path(out) / f"shard_{process:03d}.npz"


def open_manifest(out: Path, spec: SweepSpec, chunk_size: int, resume: bool, process_index: int) -> None:
    """Create ``out/sweep.json`` (process 0), or check it against this run (resume, other processes)."""
    # Draws come from jax.random: a different jax could draw differently, so a resume must use the same one.
    manifest = {
        "fingerprint": spec.fingerprint(),
        "chunk_size": chunk_size,
        "jax_version": jax.__version__,
        "spec": spec.to_dict(),
    }
    path = out / MANIFEST
    if process_index > 0:  # process 0 writes it; the others wait for it and check they run the same sweep
        deadline = time.monotonic() + _MANIFEST_WAIT_S
        while not path.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        if not path.exists():
            raise ValueError(f"process 0 did not create {path} within {_MANIFEST_WAIT_S} s")
        _check_manifest(path, manifest)
        return
    if path.exists():
        if not resume:
            raise ValueError(f"{out} already holds a sweep ({path}); pass resume=True (--resume) or choose another out")
        _check_manifest(path, manifest)
        return
    (out / _CHUNK_DIR).mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{MANIFEST}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(manifest, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def manifest_chunk_size(out: Path) -> int | None:
    """The chunk size of the sweep already in ``out`` (``None`` if there is none or it is unreadable)."""
    try:
        chunk_size = json.loads((Path(out) / MANIFEST).read_text()).get("chunk_size")
    except (OSError, ValueError, AttributeError):
        return None  # _check_manifest reports what is wrong with it
    return chunk_size if isinstance(chunk_size, int) and chunk_size >= 1 else None


def _check_manifest(path: Path, manifest: dict) -> None:
    try:
        existing = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read {path}: {err}") from err
    out = path.parent
    if existing.get("fingerprint") != manifest["fingerprint"]:
        raise ValueError(f"{out} holds a sweep of a different spec; resume needs the same spec (or another out)")
    if existing.get("jax_version") != manifest["jax_version"]:
        raise ValueError(
            f"{out} was run with jax {existing.get('jax_version')}, this is jax {jax.__version__}: its random "
            "draws may differ, so it cannot be resumed; start a new out"
        )
    if existing.get("chunk_size") != manifest["chunk_size"]:
        raise ValueError(
            f"{out} was run with chunk_size = {existing.get('chunk_size')}; resume with the same chunk size"
        )


def read_chunk(path: Path, chunk: int, draws: np.ndarray, fingerprint: str) -> Results | None:
    """A finished chunk file, or ``None`` if it is absent, unreadable or not this chunk of this sweep."""
    if not path.exists():
        return None
    try:
        part = load_results(path)
    except ValueError as err:
        print(f"jaxdelay: recomputing chunk {chunk}: {err}", file=sys.stderr)
        return None
    if (
        part.metadata.get("fingerprint") != fingerprint
        or part.metadata.get("chunk") != chunk
        or not np.array_equal(part.columns.get("draw"), draws)
    ):
        print(f"jaxdelay: recomputing chunk {chunk}: {path} belongs to another sweep or chunk", file=sys.stderr)
        return None
    return part


def write_chunk(out: Path, spec: SweepSpec, chunk: int, chunk_size: int, columns: dict) -> None:
    """Write one finished chunk's columns atomically (``Results.save``)."""
    Results(
        columns,
        spec=spec.to_dict(),
        grid_axes=spec.grid_axes,
        metadata={"fingerprint": spec.fingerprint(), "chunk": chunk, "chunk_size": chunk_size},
    ).save(chunk_path(out, chunk))


def merge(out) -> Results:
    """Join the shards of a multi-process sweep in ``out`` into ``out/results.npz`` and return them.

    Every draw ``0 .. n_draws-1`` must be present exactly once.
    """
    out = Path(out)
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{out} does not hold a jaxdelay sweep ({out / MANIFEST}: {err})") from err
    shards = sorted(out.glob("shard_*.npz"))
    if not shards:
        raise ValueError(f"no shard_*.npz files in {out}")
    parts = [load_results(path) for path in shards]
    for path, part in zip(shards, parts, strict=True):
        if part.metadata.get("fingerprint") != manifest["fingerprint"]:
            raise ValueError(f"{path} belongs to a different sweep than {out / MANIFEST}")
    merged = Results.concat(parts)  # refuses a draw present twice
    n_draws = merged.metadata["n_draws"]
    missing = np.setdiff1d(np.arange(n_draws), merged.columns["draw"])
    if missing.size:
        raise ValueError(
            f"{missing.size} of {n_draws} draws are missing from the shards (first: {missing[:5].tolist()})"
        )
    merged.save(out / "results.npz")
    return merged
