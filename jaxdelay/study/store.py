"""A sweep's directory on disk: one writer at a time, the manifest, verified chunk files, the shards, merging.

Layout (``out`` given to ``run_sweep``)::

    out/sweep.lock              the writers' lock (``fcntl.flock``); its holder's pid and host while held
    out/sweep.json              what is being run: the spec, chunk size, kept draws and the numerics (jax,
                                jaxlib and numpy versions, the package's source, the XLA setting); created first
    out/chunks/chunk_000042.npz draws [42 C, 43 C) as a Results file with a sha256 of each array, written atomically
    out/results.npz             every draw, once the sweep is complete (one process)
    out/shard_001.npz           one process's draws, in a multi-process run (``merge`` joins them)
    out/sweep.001.lock          process 1's own lock in a multi-process run
    out/*.png                   the figures ``jaxdelay sweep`` draws from the results (``figure_files``)
    out/report.html, report.md  ``jaxdelay report`` (and ``report_*.png``), ``jaxdelay export``'s results.csv /
                                .parquet, ``jaxdelay show --figures``'s study figures (``REPORT_FILES``)

What is promised, and how (tests/test_faults.py tries each):

* **One writer per directory.** ``SweepDirectory`` holds ``sweep.lock`` from before it reads anything to after
  the results are written: exclusively in a single-process sweep and in ``merge``; shared in a multi-process
  run, whose process ``r`` also holds ``sweep.00r.lock`` exclusively. A second writer is refused naming the
  holder's pid and host. The operating system releases the lock of a killed process, so a crash never leaves
  the directory blocked. ``flock`` locks are local to a machine, except on file systems that map them to
  their own locks (NFS since Linux 2.6.12).
* **Nothing it did not write is overwritten.** A directory without a manifest must hold nothing but what a
  sweep that stopped before writing its manifest leaves (its lock files, a temporary manifest, an empty
  ``chunks/``); anything else, a figure or a note of the user's, is named and refused, before the lock file is
  created (``foreign_files``). A lock file holds nothing but its holder's record, so one with other content is
  not ours and is refused, never truncated. The manifest is written whole under a temporary name and linked
  into place (a link fails if the name exists; renamed where the file system has no hard links), so it never
  exists half written, which processes 1.. of a multi-process run would read.
* **An overwrite removes only what a sweep wrote.** ``overwrite=True`` on a directory holding a sweep removes,
  under the lock, its manifest, chunks, results, shards, figures and their temporary files, and nothing else:
  a directory holding anything besides them is refused, naming it, before anything is removed. The manifest
  goes last, so an overwrite cut short leaves a directory that can still be overwritten.
* **Verified chunks.** A chunk file is written to a temporary file, fsynced and renamed, so after a SIGKILL
  each chunk is complete or absent. It records the sha256 of every array it holds (the list of arrays
  with them); a chunk that cannot be read, or whose arrays differ from the record, or that belongs to another
  sweep or chunk, is reported on one line and recomputed, never used.
* **No mixed numerics.** A resume must match the manifest in every key of ``RESUME_KEYS``; the first that
  differs is named. A manifest without them (an older jaxdelay's) is refused: it cannot be shown to match.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import re
import socket
import sys
import time
from pathlib import Path

import jax
import jaxlib
import numpy as np

from jaxdelay import _xla
from jaxdelay.study.results import Results, load_results, temporary_path
from jaxdelay.study.spec import SweepSpec

__all__ = [
    "LOCK",
    "MANIFEST",
    "REPORT_FILES",
    "RESUME_KEYS",
    "SweepDirectory",
    "array_hashes",
    "chunk_path",
    "figure_files",
    "foreign_files",
    "hash_sources",
    "lock_directory",
    "manifest_defaults",
    "merge",
    "numerics",
    "shard_path",
    "source_hash",
]

MANIFEST = "sweep.json"
LOCK = "sweep.lock"
_MANIFEST_FORMAT = "jaxdelay.sweep"
_MANIFEST_WAIT_S = 120  # how long processes 1.. wait for process 0 to create the manifest
_CHUNK_DIR = "chunks"
#: What a lock file may hold: nothing, or the record of its holder (``_take``), which a killed holder leaves.
_LOCK_RECORD = re.compile(rb"(pid \d+ on [^\n]*\n)?")
_LOCK_NAME = re.compile(r"sweep(\.\d{3})?\.lock")
_MAX_LOCK_RECORD = 4096
_PACKAGE = Path(__file__).resolve().parents[1]

#: What a resume must match, in the order it is checked: the spec, how it is cut into chunks, which draws keep
#: trajectories, and everything that decides a draw's rounding (``numerics``).
RESUME_KEYS = (
    "fingerprint",
    "chunk_size",
    "keep_trajectories",
    "jax_version",
    "jaxlib_version",
    "numpy_version",
    "source_hash",
    "xla_flags",
    "jaxdelay_xla_defaults",
)


#: What the commands that read a finished sweep write into its directory, so that an overwrite removes them
#: with it: ``jaxdelay report`` (``report.html``, ``report.md``, ``report_*.png``), ``jaxdelay export``'s default
#: files, ``jaxdelay compare``'s and ``jaxdelay sobol``'s (with ``--out`` the sweep's directory), and the figures
#: ``jaxdelay show --figures`` adds for a study without a grid.
REPORT_FILES = re.compile(
    r"report\.(html|md)|report_[\w.-]+\.png|results\.(csv|csv\.json|parquet)"
    r"|compare_\w+\.(json|png)|sobol\.(json|png)"
    r"|(settle_cdf|parameter_\w+|failure_map_\w+)\.png"
)


def chunk_path(out: Path, chunk: int) -> Path:
    """Where chunk ``chunk`` of the sweep in ``out`` is kept."""
    return Path(out) / _CHUNK_DIR / f"chunk_{chunk:06d}.npz"


def shard_path(out: Path, process: int) -> Path:
    """Where process ``process`` of a multi-process run writes its draws."""
    return Path(out) / f"shard_{process:03d}.npz"


@functools.cache
def source_hash() -> str:
    """``hash_sources`` of this jaxdelay, computed once per process. Any edit may change a draw's rounding, so
    a resume needs the same source."""
    return hash_sources(_PACKAGE)


def figure_files(variant_names, grid_axes) -> list[tuple[str, str | None, str | None]]:
    """``(file name, variant, heatmap metric)`` of each figure ``jaxdelay sweep`` draws from a sweep's results
    (metric ``None``: the outcome rates). With variants, each variant's rows are a sweep of their own: one set
    of figures each."""
    figures = []
    for name in variant_names or [None]:
        suffix = "" if name is None else f"_{name}"
        if len(grid_axes) >= 2:
            figures += [(f"settle_heatmap{suffix}.png", name, "settle_median")]
            figures += [(f"failure_heatmap{suffix}.png", name, "failure_rate")]
        figures.append((f"outcome_rates{suffix}.png", name, None))
    return figures


def hash_sources(package) -> str:
    """sha256 of a jaxdelay package folder's source: every ``**/*.py`` and ``study/default.toml``, each path
    and its bytes, in sorted order."""
    package = Path(package)
    digest = hashlib.sha256()
    for path in sorted([*package.rglob("*.py"), package / "study" / "default.toml"]):
        digest.update(path.relative_to(package).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


def numerics() -> dict:
    """The manifest keys that decide a draw's rounding in this process, beside the spec: draws come from
    ``jax.random`` (jax), the kernel is compiled by XLA (jaxlib, ``XLA_FLAGS``, ``JAXDELAY_XLA_DEFAULTS``),
    the host samples and prepares inputs with numpy, and any line of jaxdelay may change either."""
    xla = _xla.in_force()
    return {
        "jax_version": jax.__version__,
        "jaxlib_version": jaxlib.__version__,
        "numpy_version": np.__version__,
        "source_hash": source_hash(),
        "xla_flags": xla["XLA_FLAGS"],
        "jaxdelay_xla_defaults": xla["JAXDELAY_XLA_DEFAULTS"],
    }


# --- the lock ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def lock_directory(out, process_index: int = 0, process_count: int = 1):
    """Hold the writers' lock of the sweep directory ``out`` (which must exist) for the ``with`` block.

    One process (``process_count == 1``, and ``merge``) holds ``sweep.lock`` exclusively; the processes of a
    multi-process run hold it shared, each with its own ``sweep.NNN.lock`` exclusively. A lock that is taken
    is refused at once, with a ``ValueError`` naming its holder's pid and host (never waited for).
    """
    import fcntl  # POSIX; imported here so that the rest of jaxdelay runs without it

    out = Path(out)
    taken = []
    try:
        if process_count == 1:
            taken.append(_take(fcntl, out / LOCK, fcntl.LOCK_EX, out))
        else:
            taken.append(_take(fcntl, out / LOCK, fcntl.LOCK_SH, out))
            taken.append(_take(fcntl, out / f"sweep.{process_index:03d}.lock", fcntl.LOCK_EX, out))
        yield
    finally:
        for fd in reversed(taken):
            os.ftruncate(fd, 0)  # no record of a holder that is gone
            os.close(fd)  # releases the lock


def _take(fcntl, path: Path, mode: int, out: Path) -> int:
    """Open and lock ``path``; record this process in it (an exclusive lock) or clear it (a shared one: then no
    exclusive holder is alive, and a record there is a killed one's). So whenever a lock is refused, the
    record in its file names the live holder."""
    try:
        # Not through a symbolic link: the record would be written into whatever file it names.
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o666)
    except OSError as err:
        raise ValueError(f"cannot create the lock file {path}: {err.strerror or err}") from None
    try:
        fcntl.flock(fd, mode | fcntl.LOCK_NB)
        if not _is_lock_record(os.pread(fd, _MAX_LOCK_RECORD + 1, 0)):
            raise ValueError(
                f"{path} holds something jaxdelay did not write (its lock files hold only 'pid N on HOST'), which "
                "it will not overwrite; move it away, or choose another out"
            )
    except BlockingIOError:
        os.close(fd)
        raise ValueError(
            f"{out} is in use by another jaxdelay process ({_holders(path, out)}); wait for it to finish, or "
            "choose another out"
        ) from None
    except BaseException:
        os.close(fd)
        raise
    os.ftruncate(fd, 0)
    if mode == fcntl.LOCK_EX:
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
    return fd


def _is_lock_record(data: bytes) -> bool:
    """Whether ``data``, a lock file's first bytes, is what a lock file of jaxdelay holds (empty, or a record)."""
    return len(data) <= _MAX_LOCK_RECORD and _LOCK_RECORD.fullmatch(data) is not None


def foreign_files(out) -> list[str]:
    """What the directory ``out`` holds besides what a sweep that stopped before writing its manifest leaves there:
    lock files holding no more than a record (``_take``), a temporary manifest (``results.temporary_path``) and
    an empty ``chunks/``. Names in ``out``, sorted, a folder's with a trailing ``/``; ``[]`` if ``out`` is not
    a directory."""
    found = []
    try:
        entries = sorted(os.scandir(out), key=lambda entry: entry.name)
    except (FileNotFoundError, NotADirectoryError):
        return []
    for entry in entries:
        if not _left_by_a_stopped_sweep(entry):
            found.append(entry.name + "/" if entry.is_dir(follow_symlinks=False) else entry.name)
    return found


def _left_by_a_stopped_sweep(entry: os.DirEntry) -> bool:
    """Whether ``entry`` of a sweep directory is what a sweep that stopped before writing its manifest may leave
    (``foreign_files``)."""
    name, folder = entry.name, entry.is_dir(follow_symlinks=False)
    if _LOCK_NAME.fullmatch(name) and entry.is_file(follow_symlinks=False):
        with open(entry.path, "rb") as f:
            return _is_lock_record(f.read(_MAX_LOCK_RECORD + 1))
    if re.fullmatch(rf"\.{re.escape(MANIFEST)}\.[0-9a-f]+\.tmp", name):
        return not folder
    return name == _CHUNK_DIR and folder and not any(os.scandir(entry.path))


def _holders(path: Path, out: Path) -> str:
    def said(lock: Path) -> str:
        try:
            return " ".join(lock.read_text(errors="replace").split())
        except OSError:
            return ""

    if said(path):
        return said(path)
    if path.name == LOCK:  # held shared: the processes of a multi-process run, each named in its own lock file
        processes = [said(lock) for lock in sorted(out.glob("sweep.*.lock"))]
        if any(processes):
            return "a multi-process run: " + ", ".join(p for p in processes if p)
    return f"its pid is not recorded in {path}"


# --- the directory of one sweep -----------------------------------------------------------------------------


def manifest_defaults(out) -> dict:
    """``chunk_size`` and ``keep_trajectories`` of the sweep already in ``out`` (those it has and that are
    readable; ``{}`` if there is none): what a resume uses when it is not given them. ``SweepDirectory``
    checks the manifest itself, under the lock."""
    try:
        manifest = json.loads((Path(out) / MANIFEST).read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(manifest, dict):
        return {}
    found = {}
    if isinstance(manifest.get("chunk_size"), int) and manifest["chunk_size"] >= 1:
        found["chunk_size"] = manifest["chunk_size"]
    keep = manifest.get("keep_trajectories")
    if isinstance(keep, list) and all(isinstance(i, int) for i in keep):
        found["keep_trajectories"] = keep
    return found


class SweepDirectory:
    """The directory of one sweep, open for writing by this process: a context manager.

    Entering creates ``out``, takes the lock (``lock_directory``), refuses results, shards or chunks it did
    not write, creates the manifest (written whole under a temporary name, then linked into place) or checks it
    against this run (a resume, or processes 1.. of a multi-process run) and removes the temporary files that a
    killed run of this process's files left. Leaving releases the lock. Every refusal is a ``ValueError``, raised
    before anything is written.

    Args:
        out: the directory.
        spec, chunk_size: the sweep and its chunking.
        keep: the sorted draw indices whose trajectories are kept.
        resume: continue the sweep in ``out`` (else ``out`` must not hold one).
        overwrite: remove the sweep in ``out`` first, and only what it wrote (single-process runs; not with
            ``resume``).
        chunks: this process's chunk indices.
        process_index, process_count: this process's place in a multi-process run.
    """

    def __init__(
        self,
        out,
        spec: SweepSpec,
        chunk_size: int,
        keep: np.ndarray,
        resume: bool,
        chunks: range,
        process_index: int = 0,
        process_count: int = 1,
        overwrite: bool = False,
    ):
        if overwrite and (resume or process_count > 1):
            raise ValueError("overwrite cannot be combined with resume or with a multi-process run")
        self.out = Path(out)
        self.spec, self.chunk_size, self.keep, self.resume = spec, chunk_size, keep, resume
        self.overwrite = overwrite
        self.chunks, self.process_index, self.process_count = chunks, process_index, process_count
        self.fingerprint = spec.fingerprint()
        self._held = contextlib.ExitStack()

    def manifest(self) -> dict:
        """The manifest of this run (what ``sweep.json`` holds, or must hold for a resume)."""
        return {
            "format": _MANIFEST_FORMAT,
            "fingerprint": self.fingerprint,
            "chunk_size": self.chunk_size,
            "keep_trajectories": self.keep.tolist(),
            **numerics(),
            "spec": self.spec.to_dict(),
        }

    def __enter__(self) -> SweepDirectory:
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ValueError(f"cannot use out = {str(self.out)!r}: {err.strerror or err}") from None
        if self.process_index == 0 and not os.path.lexists(self.out / MANIFEST):
            self._refuse_foreign()  # before the lock file is created: a refused directory is left as it was
        with self._held:
            self._held.enter_context(lock_directory(self.out, self.process_index, self.process_count))
            if self.overwrite and os.path.lexists(self.out / MANIFEST):
                self._remove_sweep()
            self._open_manifest()
            try:
                (self.out / _CHUNK_DIR).mkdir(exist_ok=True)
            except FileExistsError:
                raise ValueError(f"{self.out / _CHUNK_DIR} is not a directory; move it away, then resume") from None
            self._remove_stale_temporaries()
            self._held = self._held.pop_all()  # keep the lock past this block
        return self

    def __exit__(self, *exc) -> None:
        self._held.close()

    def _open_manifest(self) -> None:
        path = self.out / MANIFEST
        if self.process_index > 0:  # process 0 writes it; the others wait for it and check they run the same sweep
            deadline = time.monotonic() + _MANIFEST_WAIT_S
            while not path.exists() and time.monotonic() < deadline:
                time.sleep(0.1)
            if not path.exists():
                raise ValueError(f"process 0 did not create {path} within {_MANIFEST_WAIT_S} s")
            self._check_manifest(path)
            return
        if os.path.lexists(path):
            if not self.resume:
                raise ValueError(
                    f"{self.out} already holds a sweep ({path}); pass resume=True (--resume) to continue it, "
                    "overwrite=True (--overwrite) to start it afresh, or choose another out"
                )
            self._check_manifest(path)
            return
        self._refuse_foreign()  # again, under the lock: what another process may have written meanwhile
        # Written whole under a temporary name, then linked into place: processes 1.. read the manifest as soon as
        # its name exists, so it must never exist half written (created first, a reader found it empty); and a
        # link, unlike a rename, fails if the name exists. The lock already makes a clash impossible, so where
        # the file system has no hard links (FAT, exFAT) the rename does.
        tmp = Path(temporary_path(path))
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(self.manifest(), f, indent=1, sort_keys=True)
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise
            except OSError:
                os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)

    def _refuse_foreign(self) -> None:
        foreign = foreign_files(self.out)
        if foreign:
            listed = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
            raise ValueError(
                f"{self.out} holds {listed} but no {MANIFEST}: files this sweep did not write, which it will not "
                "overwrite; choose another out (a new or empty directory), or move them away"
            )

    def _remove_sweep(self) -> None:
        """Remove the sweep in ``out`` (``overwrite``): refused, naming them, if ``out`` holds anything it did not
        write; the manifest last."""
        path = self.out / MANIFEST
        try:
            existing = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise ValueError(f"cannot read {path}, so what its sweep wrote is not known; move it away: {err}") from err
        if not isinstance(existing, dict) or existing.get("format") != _MANIFEST_FORMAT:
            raise ValueError(f"{path} is not a jaxdelay sweep manifest; it will not be overwritten")
        try:
            old = SweepSpec.from_dict(existing.get("spec"))
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"{path} holds a spec this jaxdelay cannot read, so the figures its sweep drew are not known; move "
                f"it away: {err}"
            ) from None
        figures = {file for file, _, _ in figure_files(old.variant_names, old.grid_axes)}
        ours = {MANIFEST, "results.npz", *figures}

        def written(name: str, folder: str = "") -> bool:
            match = re.fullmatch(r"\.(.+)\.[0-9a-f]+\.tmp", name)
            name = match.group(1) if match else name
            if folder:
                return re.fullmatch(r"chunk_\d{6}\.npz", name) is not None
            return (
                name in ours
                or re.fullmatch(r"shard_\d{3}\.npz", name) is not None
                or REPORT_FILES.fullmatch(name) is not None
            )

        remove, foreign = [], []
        for entry in sorted(os.scandir(self.out), key=lambda entry: entry.name):
            if entry.name == _CHUNK_DIR and entry.is_dir(follow_symlinks=False):
                for chunk in sorted(os.scandir(entry.path), key=lambda chunk: chunk.name):
                    ok = chunk.is_file(follow_symlinks=False) and written(chunk.name, _CHUNK_DIR)
                    (remove if ok else foreign).append(chunk.path)
            elif entry.is_file(follow_symlinks=False) and written(entry.name):
                if entry.name != MANIFEST:
                    remove.append(entry.path)
            elif not _left_by_a_stopped_sweep(entry):
                foreign.append(entry.path)
        if foreign:
            named = [os.path.relpath(f, self.out) for f in foreign]
            listed = ", ".join(named[:5]) + (f" and {len(named) - 5} more" if len(named) > 5 else "")
            raise ValueError(
                f"{self.out} holds {listed}, which its sweep did not write; --overwrite (overwrite=True) removes "
                "only what a sweep wrote, so nothing was removed: move them away, or choose another out"
            )
        for file in remove:
            os.unlink(file)
        os.unlink(path)

    def _check_manifest(self, path: Path) -> None:
        try:
            existing = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise ValueError(f"cannot read {path}: {err}") from err
        if not isinstance(existing, dict) or "fingerprint" not in existing:
            raise ValueError(f"{path} is not a jaxdelay sweep manifest; choose another out")
        missing = [key for key in RESUME_KEYS if key not in existing]
        if missing:
            raise ValueError(
                f"{self.out} cannot be resumed: {path} has no {', '.join(missing)} (an older jaxdelay wrote it), so "
                "its chunks cannot be shown to match this run; start a new out"
            )
        manifest = self.manifest()
        for key in RESUME_KEYS:
            if existing[key] != manifest[key]:
                raise ValueError(_mismatch(self.out, key, existing[key], manifest[key]))

    def _remove_stale_temporaries(self) -> None:
        """Remove what a killed run of this process's files left: their temporary files
        (``results.temporary_path``). Other processes' are theirs: they may be writing them now."""
        mine = {"results.npz" if self.process_count == 1 else shard_path(self.out, self.process_index).name}
        if self.process_index == 0:
            mine.add(MANIFEST)
        mine.update(chunk_path(self.out, chunk).name for chunk in self.chunks)
        for folder in (self.out, self.out / _CHUNK_DIR):
            for tmp in folder.glob(".*.tmp"):
                match = re.fullmatch(r"\.(.+)\.[0-9a-f]+\.tmp", tmp.name)
                if match and match.group(1) in mine:
                    tmp.unlink(missing_ok=True)

    def read_chunk(self, chunk: int, draws: np.ndarray) -> Results | None:
        """Finished chunk ``chunk`` (draws ``draws``) if its file holds it intact, else ``None`` (reported on
        one line on stderr, then recomputed)."""
        path = chunk_path(self.out, chunk)
        if not os.path.lexists(path):
            return None
        if not path.is_file():
            raise ValueError(f"{path} is not a file, and a chunk cannot be written over it; move it away, then resume")
        try:
            part = load_results(path)
        except ValueError as err:
            return _recompute(chunk, str(err))
        meta = part.metadata
        if meta.get("fingerprint") != self.fingerprint or meta.get("chunk") != chunk:
            return _recompute(chunk, f"{path} belongs to another sweep or chunk")
        if not np.array_equal(part.columns.get("draw"), draws):
            return _recompute(chunk, f"{path} does not hold the draws of chunk {chunk}")
        recorded, actual = meta.get("arrays"), array_hashes(part.columns, part.trajectories)
        if not isinstance(recorded, dict):
            return _recompute(chunk, f"{path} has no record of its arrays")
        for what, names in (
            ("lacks the arrays", sorted(set(recorded) - set(actual))),
            ("has arrays it has no record of:", sorted(set(actual) - set(recorded))),
            (
                "has arrays that differ from their recorded sha256:",
                sorted(n for n in actual if recorded.get(n) != actual[n]),
            ),
        ):
            if names:
                return _recompute(chunk, f"{path} {what} {', '.join(names)}")
        kept = self.keep[np.isin(self.keep, draws)]
        held = np.zeros(0, np.int64) if part.trajectories is None else part.trajectories["draw"]
        if not np.array_equal(held, kept):
            return _recompute(chunk, f"{path} holds the trajectories of draws {held.tolist()}, not {kept.tolist()}")
        return part

    def write_chunk(self, chunk: int, columns: dict, trajectories: dict | None) -> None:
        """Write one finished chunk's columns (and its kept draws' trajectories) atomically, with the sha256
        of each array."""
        Results(
            columns,
            spec=self.spec.to_dict(),
            grid_axes=self.spec.grid_axes,
            metadata={
                "fingerprint": self.fingerprint,
                "chunk": chunk,
                "chunk_size": self.chunk_size,
                "arrays": array_hashes(columns, trajectories),
            },
            trajectories=trajectories,
        ).save(chunk_path(self.out, chunk))

    def save(self, results: Results) -> Results:
        """Write this process's results (``results.npz``, or its shard) with the kept trajectories copied from
        the chunk files one at a time, and return them (trajectories mapped from the file: never all in
        memory)."""
        path = self.out / "results.npz" if self.process_count == 1 else shard_path(self.out, self.process_index)
        size = self.chunk_size
        with_kept = [c for c in self.chunks if np.any((self.keep >= c * size) & (self.keep < (c + 1) * size))]
        results.save(path, trajectories_from=[chunk_path(self.out, c) for c in with_kept])
        return load_results(path, mmap_trajectories=True) if with_kept else results


def array_hashes(columns: dict, trajectories: dict | None = None) -> dict[str, str]:
    """sha256 of each array (dtype, shape and bytes), under its name in a results file: what a chunk records."""

    def digest(arr) -> str:
        arr = np.ascontiguousarray(arr)  # a view, not a copy, for the arrays a sweep makes
        digest = hashlib.sha256(f"{arr.dtype.str}{arr.shape}".encode())
        digest.update(arr.reshape(-1).view(np.uint8) if arr.size else b"")
        return digest.hexdigest()

    hashes = {name: digest(arr) for name, arr in columns.items()}
    hashes.update({f"traj_{name}": digest(arr) for name, arr in (trajectories or {}).items()})
    return hashes


def _recompute(chunk: int, reason: str) -> None:
    print(f"jaxdelay: recomputing chunk {chunk}: {' '.join(reason.split())}", file=sys.stderr)
    return None


_ADVICE = {
    "chunk_size": "resume with the same chunk size (or none: the sweep's own is used)",
    "keep_trajectories": "resume with the same draws (or none: the sweep's own are kept)",
}


def _mismatch(out: Path, key: str, theirs, ours) -> str:
    if key == "fingerprint":
        return (
            f"{out} holds a sweep of a different spec; resume needs the same spec, or start it afresh with "
            "overwrite=True (--overwrite), or choose another out"
        )
    if key in _ADVICE:
        return f"{out} was run with {key} = {theirs}, not {ours}; {_ADVICE[key]}"
    if key == "source_hash":
        theirs, ours = theirs[:12], ours[:12]
    return (
        f"{out} cannot be resumed here: it was run with {key} = {theirs!r}, this process has {ours!r}, so its "
        "draws may differ in the last bits from those computed now and the two cannot be mixed; resume it "
        "with the same setting, or start a new out"
    )


def merge(out) -> Results:
    """Join the shards of a multi-process sweep in ``out`` into ``out/results.npz`` and return them.

    Every draw ``0 .. n_draws-1`` must be present exactly once. The directory is locked meanwhile (no process
    of the run may still be writing), and kept trajectories are copied one shard at a time.
    """
    out = Path(out)
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{out} does not hold a jaxdelay sweep ({out / MANIFEST}: {err})") from err
    if not isinstance(manifest, dict) or "fingerprint" not in manifest:
        raise ValueError(f"{out / MANIFEST} is not a jaxdelay sweep manifest")
    with lock_directory(out):
        shards = sorted(out.glob("shard_*.npz"))
        if not shards:
            raise ValueError(f"no shard_*.npz files in {out}")
        parts = [load_results(path, mmap_trajectories=True) for path in shards]
        for path, part in zip(shards, parts, strict=True):
            if part.metadata.get("fingerprint") != manifest["fingerprint"]:
                raise ValueError(f"{path} belongs to a different sweep than {out / MANIFEST}")
        merged = Results.concat([Results(p.columns, p.spec, p.metadata, p.grid_axes) for p in parts])
        n_draws = merged.metadata["n_draws"]
        missing = np.setdiff1d(np.arange(n_draws), merged.columns["draw"])
        if missing.size:
            raise ValueError(
                f"{missing.size} of {n_draws} draws are missing from the shards (first: {missing[:5].tolist()})"
            )
        with_kept = [path for path, part in zip(shards, parts, strict=True) if part.trajectories is not None]
        del parts  # their mapped trajectories
        merged.save(out / "results.npz", trajectories_from=with_kept)
        return load_results(out / "results.npz", mmap_trajectories=True) if with_kept else merged
