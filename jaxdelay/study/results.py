"""The outcome of a Monte-Carlo sweep as columns (one value per draw), plus its spec and provenance.

A :class:`Results` is a table: one 1-D numpy column per sampled parameter and per metric, all indexed by
row. A draw's identity is its ``"draw"`` column value when that column exists (the sweep's global draw
index, which lets per-process shards be merged with :meth:`Results.concat`), else its row position.

On disk it is ONE ``.npz`` that plain ``numpy.load(path)`` reads with ``allow_pickle=False``: every
column under its own name, trajectories under ``traj_<name>``, and the spec, metadata and grid axes as
JSON text in 0-d unicode arrays under the reserved ``__...__`` names.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import struct
import zipfile
from typing import NamedTuple

import numpy as np

from jaxdelay._validate import common_length
from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study.compare import DEFAULT_METRIC, compare
from jaxdelay.study.summary import SUMMARY_KEYS, Summary, summarize

__all__ = ["Results", "load_results", "temporary_path", "write_atomic"]

_FORMAT = {"format": "jaxdelay.results", "version": 1}
_RESERVED = ("__format__", "__spec__", "__metadata__", "__grid__")
_TRAJ_PREFIX = "traj_"
_REQUIRED = ("outcome", "settle_step")


# --- validation helpers ---------------------------------------------------------------------------------


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def _canonical(name: str, value):
    """``value`` after a JSON round trip, so what is held in memory is exactly what a load gives back."""
    try:
        return json.loads(json.dumps(value, allow_nan=False, default=_json_default))
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"{name} must be JSON-able (nested dicts, lists, strings, finite numbers, booleans), got: {err}"
        ) from err


def _is_int(arr: np.ndarray) -> bool:
    return np.issubdtype(arr.dtype, np.integer)


def _check_array(name: str, arr: np.ndarray) -> None:
    if arr.dtype.hasobject:
        raise ValueError(f"{name} must have a plain (non-object) dtype so it can be saved without pickle")


def _check_unique(name: str, values: np.ndarray) -> None:
    uniq, counts = np.unique(values, return_counts=True)
    if np.any(counts > 1):
        raise ValueError(f"{name} must be unique, got duplicates {uniq[counts > 1][:10].tolist()}")


def _grid_shape(grid_axes) -> tuple[int, ...]:
    return tuple(len(values) for _, values in grid_axes)


# --- Results ---------------------------------------------------------------------------------------------


class Results:
    """Per-draw columns of a sweep with its spec, metadata, grid axes and optional trajectories.

    Args:
        columns: name -> 1-D array, all of one length (the number of draws, which may be 0). Required:
            ``"outcome"`` (integer index into :data:`jaxdelay.loop.metrics.OUTCOMES`) and ``"settle_step"``
            (integer, ``-1`` = not settled; ``>= 0`` wherever the outcome is ``converged``). Checked when
            present: ``"draw"`` (integer, unique), ``"cell"`` (integer index into the row-major grid; 0
            without a grid), ``"peak_ratio"`` (finite).
        spec, metadata: JSON-able dicts. Held after a JSON round trip (tuples become lists, numpy scalars
            Python numbers), which is what makes save/load exact.
        grid_axes: ``[(name, values), ...]``; cell index = row-major over them. Empty without a grid.
        trajectories: ``None`` or name -> array whose first axis runs over the K recorded draws, including
            ``"draw"`` (K,), the identities of those draws (each must be a draw of ``columns``).

    Arrays are held as given (not copied). Every check raises ``ValueError``.
    """

    def __init__(self, columns, spec=None, metadata=None, grid_axes=(), trajectories=None):
        spec = {} if spec is None else spec
        metadata = {} if metadata is None else metadata
        if not isinstance(spec, dict) or not isinstance(metadata, dict):
            raise ValueError(f"spec and metadata must be dicts, got {type(spec).__name__}, {type(metadata).__name__}")
        self.columns = self._check_columns(columns)
        self.spec = _canonical("spec", spec)
        self.metadata = _canonical("metadata", metadata)
        self.grid_axes = self._check_grid(grid_axes)
        self._check_cross()
        self.trajectories = self._check_trajectories(trajectories)

    @staticmethod
    def _check_columns(columns) -> dict[str, np.ndarray]:
        if not isinstance(columns, dict):
            raise ValueError(f"columns must be a dict of name -> 1-D array, got {type(columns).__name__}")
        out = {}
        for name, col in columns.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"column names must be non-empty strings, got {name!r}")
            if name.startswith("__") or name.startswith(_TRAJ_PREFIX):
                raise ValueError(f"column name {name!r} is reserved (names starting with '__' or {_TRAJ_PREFIX!r})")
            arr = np.asarray(col)
            _check_array(f"column {name!r}", arr)
            if arr.ndim != 1:
                raise ValueError(f"column {name!r} must be 1-D (one value per draw), got shape {arr.shape}")
            out[name] = arr
        common_length({f"column {name!r}": arr for name, arr in out.items()}, "columns")
        missing = [name for name in _REQUIRED if name not in out]
        if missing:
            raise ValueError(f"columns must include {list(_REQUIRED)}, missing {missing}")
        for name in ("outcome", "settle_step", "draw", "cell"):
            if name in out and not _is_int(out[name]):
                raise ValueError(f"column {name!r} must have an integer dtype, got {out[name].dtype}")
        outcome = out["outcome"]
        if np.any((outcome < 0) | (outcome >= len(OUTCOMES))):
            bad = np.unique(outcome[(outcome < 0) | (outcome >= len(OUTCOMES))])[:10].tolist()
            raise ValueError(f"column 'outcome' must hold indices 0..{len(OUTCOMES) - 1} into {OUTCOMES}, got {bad}")
        settle = out["settle_step"]
        if np.any(settle < -1):
            raise ValueError("column 'settle_step' must be >= -1 (-1 = not settled)")
        # The summary's settling quantiles are over converged draws; a -1 among them would be silently wrong.
        if np.any((outcome == OUTCOMES.index("converged")) & (settle < 0)):
            raise ValueError("column 'settle_step' must be >= 0 wherever the outcome is 'converged'")
        if "draw" in out and "variant" in out:  # one row per draw and variant
            pairs = np.stack([out["variant"], out["draw"]], axis=1)
            if np.unique(pairs, axis=0).shape[0] != pairs.shape[0]:
                raise ValueError("columns 'variant' and 'draw' must be unique together (one row per draw and variant)")
        elif "draw" in out:
            _check_unique("column 'draw'", out["draw"])
        if "peak_ratio" in out and not np.all(np.isfinite(out["peak_ratio"])):
            raise ValueError("column 'peak_ratio' must be finite")
        return out

    @staticmethod
    def _check_grid(grid_axes) -> list[tuple[str, tuple]]:
        try:
            pairs = [(name, values) for name, values in grid_axes]
        except (TypeError, ValueError) as err:
            raise ValueError(f"grid_axes must be a list of (name, values) pairs, got {grid_axes!r}") from err
        out = []
        for name, values in pairs:
            if not isinstance(name, str) or not name:
                raise ValueError(f"grid axis names must be non-empty strings, got {name!r}")
            if name in SUMMARY_KEYS:
                raise ValueError(f"grid axis name {name!r} clashes with a summary column; rename the axis")
            if isinstance(values, str) or not hasattr(values, "__iter__"):
                raise ValueError(f"grid axis {name!r} values must be a sequence, got {values!r}")
            values = _canonical(f"grid axis {name!r}", list(values))
            if not values:
                raise ValueError(f"grid axis {name!r} must have at least one value")
            out.append((name, tuple(values)))
        names = [name for name, _ in out]
        if len(set(names)) != len(names):
            raise ValueError(f"grid axis names must be unique, got {names}")
        return out

    def _check_cross(self) -> None:
        if self.grid_axes and "cell" not in self.columns:
            raise ValueError("results on a grid need the 'cell' column")
        if "cell" in self.columns:
            n_cells = int(np.prod(_grid_shape(self.grid_axes)))
            cell = self.columns["cell"]
            if np.any((cell < 0) | (cell >= n_cells)):
                raise ValueError(
                    f"column 'cell' must be in 0..{n_cells - 1} for grid shape {_grid_shape(self.grid_axes)}"
                )

    def _check_trajectories(self, trajectories):
        if trajectories is None:
            return None
        if not isinstance(trajectories, dict) or "draw" not in trajectories:
            raise ValueError("trajectories must be None or a dict of name -> array including 'draw'")
        out = {}
        for name, value in trajectories.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"trajectory names must be non-empty strings, got {name!r}")
            arr = np.asarray(value)
            _check_array(f"trajectory {name!r}", arr)
            if arr.ndim == 0:
                raise ValueError(f"trajectory {name!r} must have a leading draw axis, got a scalar")
            out[name] = arr
        common_length({f"trajectory {name!r}": arr for name, arr in out.items()}, "trajectories")
        draw = out["draw"]
        if draw.ndim != 1 or not _is_int(draw):
            raise ValueError(f"trajectory 'draw' must be a 1-D integer array, got {draw.dtype} of shape {draw.shape}")
        _check_unique("trajectory 'draw'", draw)
        known = self.columns["draw"] if "draw" in self.columns else np.arange(len(self))
        if not np.all(np.isin(draw, known)):
            raise ValueError(
                f"trajectory 'draw' names draws not in the columns: {np.setdiff1d(draw, known)[:10].tolist()}"
            )
        return out

    # --- basic access ---------------------------------------------------------------------------------

    def __len__(self) -> int:
        return int(self.columns["outcome"].shape[0])

    def __repr__(self) -> str:
        k = "none" if self.trajectories is None else len(self.trajectories["draw"])
        return (
            f"Results({len(self)} draws, columns={list(self.columns)}, grid={_grid_shape(self.grid_axes)}, "
            f"trajectories={k})"
        )

    def outcome_names(self) -> np.ndarray:
        """The outcome of each draw as a string from :data:`~jaxdelay.loop.metrics.OUTCOMES`."""
        return np.asarray(OUTCOMES)[self.columns["outcome"]]

    def equals(self, other) -> bool:
        """Exact equality of everything: columns (names, dtypes, values; NaN == NaN), spec, metadata,
        grid axes and trajectories."""
        if not isinstance(other, Results):
            return False
        return (
            _arrays_equal(self.columns, other.columns)
            and self.spec == other.spec
            and self.metadata == other.metadata
            and self.grid_axes == other.grid_axes
            and (
                (self.trajectories is None and other.trajectories is None)
                or (
                    self.trajectories is not None
                    and other.trajectories is not None
                    and _arrays_equal(self.trajectories, other.trajectories)
                )
            )
        )

    # --- subsets and merges ---------------------------------------------------------------------------

    def select(self, mask_or_indices) -> Results:
        """The draws picked by a boolean mask (length ``len(self)``) or by unique row indices (in that order).

        Spec, metadata and grid are kept; trajectories of dropped draws are dropped. Without a ``"draw"``
        column a draw's identity is its row, so the kept trajectories' ``"draw"`` is renumbered to the new rows.
        """
        sel = np.asarray(mask_or_indices)
        n = len(self)
        if sel.dtype == np.bool_:
            if sel.shape != (n,):
                raise ValueError(f"a boolean mask must have shape ({n},), got {sel.shape}")
            idx = np.flatnonzero(sel)
        elif sel.size == 0:
            idx = np.zeros(0, dtype=np.int64)
        elif _is_int(sel) and sel.ndim == 1:
            idx = sel.astype(np.int64)
            if np.any((idx < 0) | (idx >= n)):
                raise ValueError(f"row indices must be in 0..{n - 1}, got {mask_or_indices!r}")
            _check_unique("row indices", idx)
        else:
            raise ValueError(
                f"select needs a boolean mask or 1-D integer row indices, got {sel.dtype} of shape {sel.shape}"
            )

        columns = {name: col[idx] for name, col in self.columns.items()}
        trajectories = None
        if self.trajectories is not None:
            draw = self.trajectories["draw"]
            if "draw" in self.columns:
                keep = np.isin(draw, columns["draw"])
                new_draw = draw[keep]
            else:
                new_row = np.full(n, -1, dtype=np.int64)
                new_row[idx] = np.arange(idx.size)
                keep = new_row[draw] >= 0
                new_draw = new_row[draw[keep]].astype(draw.dtype)
            trajectories = {name: arr[keep] for name, arr in self.trajectories.items()}
            trajectories["draw"] = new_draw
        return Results(columns, self.spec, self.metadata, self.grid_axes, trajectories)

    @classmethod
    def concat(cls, parts, metadata=None) -> Results:
        """Merge results of the same sweep (e.g. per-process shards) into one.

        All parts must have equal spec, grid axes and column names and dtypes; parts with trajectories must
        agree on their names, dtypes and trailing shapes (parts without any are skipped). With a ``"draw"``
        column the merged rows (and trajectories) are sorted by it and it must stay unique; without one the
        parts are stacked in order. ``metadata`` defaults to that of the first part.
        """
        parts = list(parts)
        if not parts:
            raise ValueError("concat needs at least one Results")
        first = parts[0]
        for i, part in enumerate(parts):
            if not isinstance(part, Results):
                raise ValueError(f"parts[{i}] is a {type(part).__name__}, not a Results")
            if part.spec != first.spec:
                raise ValueError(f"parts[{i}] has a different spec from parts[0]")
            if part.grid_axes != first.grid_axes:
                raise ValueError(f"parts[{i}] has different grid axes from parts[0]")
            if _layout(part.columns) != _layout(first.columns):
                raise ValueError(
                    f"parts[{i}] has columns {_layout(part.columns)}, parts[0] has {_layout(first.columns)}"
                )
        columns = {name: np.concatenate([p.columns[name] for p in parts]) for name in first.columns}

        trajectories = None
        with_traj = [(i, p) for i, p in enumerate(parts) if p.trajectories is not None]
        if with_traj:
            ref = _layout(with_traj[0][1].trajectories, trailing=True)
            for i, p in with_traj:
                if _layout(p.trajectories, trailing=True) != ref:
                    raise ValueError(
                        f"parts[{i}] has trajectories {_layout(p.trajectories, trailing=True)}, expected {ref}"
                    )
            offsets = np.cumsum([0] + [len(p) for p in parts])
            trajectories = {name: np.concatenate([p.trajectories[name] for _, p in with_traj]) for name in ref}
            if "draw" not in columns:  # identity = row, which moves by the rows of the parts before
                trajectories["draw"] = np.concatenate(
                    [p.trajectories["draw"] + offsets[i] for i, p in with_traj]
                ).astype(trajectories["draw"].dtype)

        if "draw" in columns:
            key = (columns["draw"], columns["variant"]) if "variant" in columns else (columns["draw"],)
            order = np.lexsort(key)
            columns = {name: col[order] for name, col in columns.items()}
            if trajectories is not None:
                t_order = np.argsort(trajectories["draw"], kind="stable")
                trajectories = {name: arr[t_order] for name, arr in trajectories.items()}
        return cls(columns, first.spec, first.metadata if metadata is None else metadata, first.grid_axes, trajectories)

    # --- persistence ----------------------------------------------------------------------------------

    def save(self, path, trajectories_from=()) -> None:
        """Write ONE ``.npz`` at exactly ``path`` (no suffix is added), atomically.

        The data go to a temporary file in the same directory, which is flushed and fsynced, then renamed
        over ``path`` and the directory fsynced: a crash or error leaves either the old file or the new one,
        never a partial one, and the temporary file is removed on error.

        Args:
            path: where to write.
            trajectories_from: results files (``Results.save``'s) whose trajectories to write in place of
                ``self.trajectories`` (which must then be ``None``): joined in the order given, which must be
                the order of their draws, and copied one array of one file at a time, so memory stays bounded
                by that array however many draws were kept (``run_sweep`` passes its chunk files).
        """
        arrays: dict = dict(self.columns)
        if self.trajectories is not None:
            if trajectories_from:
                raise ValueError("trajectories_from replaces the trajectories; these results already hold some")
            arrays.update({_TRAJ_PREFIX + name: arr for name, arr in self.trajectories.items()})
        elif trajectories_from:
            arrays.update(self._joined_trajectories([os.fspath(f) for f in trajectories_from]))
        texts = (_FORMAT, self.spec, self.metadata, [[name, list(values)] for name, values in self.grid_axes])
        arrays.update(
            {key: np.array(json.dumps(obj, allow_nan=False)) for key, obj in zip(_RESERVED, texts, strict=True)}
        )
        _write_npz(os.fspath(path), arrays)

    def _joined_trajectories(self, files: list[str]) -> dict[str, _Joined]:
        """The trajectory members of ``files`` as arrays to join, checked as ``Results`` checks trajectories."""
        layouts, draws = [], []
        for path in files:
            try:
                with zipfile.ZipFile(path) as zf:
                    layout = {
                        info.filename[len(_TRAJ_PREFIX) : -len(".npy")]: _member_header(zf, info.filename)
                        for info in zf.infolist()
                        if info.filename.startswith(_TRAJ_PREFIX)
                    }
                    with zf.open(_TRAJ_PREFIX + "draw.npy") as f:
                        draws.append(np.load(f, allow_pickle=False))
            except Exception as err:  # a damaged file can fail anywhere in zipfile or numpy
                raise ValueError(f"cannot read the trajectories of {path}: {type(err).__name__}: {err}") from err
            if any(shape[:1] != draws[-1].shape[:1] for shape, _ in layout.values()):
                raise ValueError(f"{path} has trajectories of different lengths")
            layouts.append(layout)
        reference = {name: (dtype, shape[1:]) for name, (shape, dtype) in layouts[0].items()}
        for path, layout in zip(files, layouts, strict=True):
            if {name: (dtype, shape[1:]) for name, (shape, dtype) in layout.items()} != reference:
                raise ValueError(f"{path} has trajectories of another layout than {files[0]}")
        draw = np.concatenate(draws)
        known = self.columns["draw"] if "draw" in self.columns else np.arange(len(self))
        if draw.ndim != 1 or not _is_int(draw) or np.any(np.diff(draw) <= 0) or not np.all(np.isin(draw, known)):
            raise ValueError(f"the trajectories of {files} must name increasing draws of these results")
        return {
            _TRAJ_PREFIX + name: _Joined(name, (draw.size, *trailing), dtype, tuple(files))
            for name, (dtype, trailing) in reference.items()
        }

    # --- views ----------------------------------------------------------------------------------------

    def to_pandas(self):
        """The columns as a pandas DataFrame, plus ``"outcome_name"`` (categorical over all of OUTCOMES).

        pandas is not a jaxdelay dependency; ``ImportError`` if it is not installed.
        """
        try:
            import pandas as pd
        except ImportError as err:
            raise ImportError(
                "Results.to_pandas() needs pandas, which is not a jaxdelay dependency; install it with "
                "`pip install pandas`"
            ) from err
        frame = pd.DataFrame(dict(self.columns))
        frame["outcome_name"] = pd.Categorical.from_codes(self.columns["outcome"], categories=list(OUTCOMES))
        return frame

    def to_xarray(self, confidence: float = 0.95):
        """The per-cell summaries as an ``xarray.Dataset``: the grid's axes and the variant as dimensions, each
        summary value a variable with its meaning and units in its attrs (``jaxdelay.study.export.to_xarray``).

        xarray is not a jaxdelay dependency (``pip install 'jaxdelay[export]'``); ``ImportError`` if it is not
        installed.
        """
        from jaxdelay.study.export import to_xarray

        return to_xarray(self, confidence)

    @property
    def variant_names(self) -> tuple[str, ...]:
        """The names of the spec's ``[[variants]]`` (the ``variant`` column indexes them); empty without."""
        return tuple(v["name"] for v in self.spec.get("variants") or ())

    def variant(self, name: str) -> Results:
        """The rows of variant ``name`` (one per draw); ``ValueError`` for a name the spec does not list."""
        names = self.variant_names
        if name not in names:
            raise ValueError(f"variant must be one of {list(names)}, got {name!r}")
        return self.select(self.columns["variant"] == names.index(name))

    def compare(self, metric: str = DEFAULT_METRIC, baseline: str | None = None, confidence: float = 0.95):
        """Paired comparisons of the variants against ``baseline`` (default: the first) on common draws:
        ``jaxdelay.study.compare.compare``."""
        return compare(self, metric, baseline, confidence)

    def summary(self, confidence: float = 0.95, variant: str | None = None) -> Summary:
        """Outcome rates with Wilson intervals and settling / peak-ratio quantiles, overall and per grid cell
        (``jaxdelay.study.summary.summarize``). Results with variants need ``variant``: each one's rows are a
        sweep of their own (a summary pooling them would count every draw once per variant)."""
        if variant is not None or self.variant_names:
            if variant is None:
                raise ValueError(f"these results have variants {list(self.variant_names)}: pass variant=NAME")
            return summarize(self.variant(variant).columns, self.grid_axes, confidence)
        return summarize(self.columns, self.grid_axes, confidence)


def _arrays_equal(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for name in a:
        x, y = a[name], b[name]
        if x.dtype != y.dtype or x.shape != y.shape:
            return False
        if not np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"):
            return False
    return True


def _layout(arrays: dict, trailing: bool = False) -> dict:
    """Names and dtypes (and, for trajectories, shapes past the draw axis) that must agree to concatenate."""
    return {name: (str(arr.dtype), arr.shape[1:]) if trailing else str(arr.dtype) for name, arr in arrays.items()}


def load_results(path, *, mmap_trajectories: bool = False) -> Results:
    """Read a file written by :meth:`Results.save` (trajectories included).

    Args:
        path: the file.
        mmap_trajectories: map the trajectories from the file (read-only ``numpy.memmap``) instead of reading
            them: for kept trajectories larger than memory. Their bytes are then not checked against the
            file's checksums (the columns are).

    Raises:
        ValueError: naming ``path``, if it is missing, unreadable, truncated or corrupt, is not a jaxdelay
            results file, or holds results that fail :class:`Results` validation.
    """
    path = os.fspath(path)
    try:
        loaded = np.load(path, allow_pickle=False)
        if not isinstance(loaded, np.lib.npyio.NpzFile):  # a plain .npy gives an ndarray
            raise _NotResults()
        with loaded as npz:
            names = list(npz.files)
            if any(key not in names for key in _RESERVED):
                raise _NotResults()
            # Reading every member now, inside the try: a bad CRC only shows when a member is read.
            data = {
                name: _mapped(path, npz.zip.getinfo(name + ".npy"))
                if mmap_trajectories and name.startswith(_TRAJ_PREFIX)
                else npz[name]
                for name in names
            }
        texts = {}
        for key in _RESERVED:
            arr = data.pop(key)
            if arr.shape != () or arr.dtype.kind != "U":
                raise _NotResults()
            texts[key] = json.loads(str(arr[()]))
    except _NotResults:
        raise ValueError(f"{path} is not a jaxdelay results file (no {'/'.join(_RESERVED)} entries)") from None
    except Exception as err:
        # A damaged file can fail anywhere in zipfile, numpy's .npy parser or json, with any exception: single-bit
        # flips of a chunk file also raise NotImplementedError (a flipped compression method) and RuntimeError
        # (a flipped encryption flag). Each means "this file cannot be read".
        raise ValueError(f"cannot read results from {path}: {type(err).__name__}: {err}") from err
    if texts["__format__"] != _FORMAT:
        raise ValueError(f"{path} has results format {texts['__format__']!r}; this jaxdelay reads {_FORMAT!r}")
    trajectories = {name[len(_TRAJ_PREFIX) :]: arr for name, arr in data.items() if name.startswith(_TRAJ_PREFIX)}
    columns = {name: arr for name, arr in data.items() if not name.startswith(_TRAJ_PREFIX)}
    try:
        return Results(columns, texts["__spec__"], texts["__metadata__"], texts["__grid__"], trajectories or None)
    except ValueError as err:
        raise ValueError(f"{path} holds invalid results: {err}") from err


class _NotResults(Exception):
    pass


# --- the .npz file ---------------------------------------------------------------------------------------


class _Joined(NamedTuple):
    """An array written as the concatenation, along its first axis, of one trajectory of several files."""

    name: str  # the trajectory's name (without the ``traj_`` prefix)
    shape: tuple
    dtype: np.dtype
    files: tuple


def temporary_path(path) -> str:
    """Where a file is written before it is moved to ``path``: ``.<name>.<12 hex digits>.tmp`` beside it, the
    pattern by which a sweep directory finds and removes what a killed run left (``store.SweepDirectory``)."""
    directory, name = os.path.split(os.path.abspath(path))
    return os.path.join(directory, f".{name}.{secrets.token_hex(6)}.tmp")


def _write_npz(path: str, arrays: dict) -> None:
    """Write ``arrays`` (name -> array or ``_Joined``) as an uncompressed ``.npz`` at ``path``, atomically."""

    def fill(f) -> None:
        # What np.savez writes (stored .npy members, zip64 so members may pass 4 GB), one member at a time.
        with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, value in arrays.items():
                with zf.open(name + ".npy", "w", force_zip64=True) as member:
                    if isinstance(value, _Joined):
                        _write_joined(member, value)
                    else:
                        np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)

    write_atomic(path, fill)


def write_atomic(path, fill) -> None:
    """Write the file ``path`` whole or not at all: ``fill(f)`` writes its bytes into a binary file object, a
    temporary beside ``path`` (``temporary_path``) that is fsynced, renamed over ``path`` and its directory
    fsynced, so a crash or an error leaves the old file or the new one, never a part. A failed write is an
    ``OSError`` naming ``path``, not the temporary."""
    directory = os.path.dirname(os.path.abspath(path))
    tmp = temporary_path(path)
    try:
        # os.open with O_EXCL, not mkstemp: the file gets the umask's usual mode rather than 0600.
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "wb") as f:
            fill(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        try:
            os.unlink(tmp)
        except OSError:  # never created, or not removable (a sweep directory's next run removes it): the error is err
            pass
        # A failed write names no file, and a failed create or rename names the temporary one, which the reader
        # never asked for: say which file could not be written.
        if isinstance(err, OSError) and err.errno is not None and err.filename in (None, tmp):
            raise OSError(err.errno, err.strerror, path) from err
        raise
    if os.name == "posix":  # make the rename itself durable; directories cannot be opened on Windows
        dir_fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def _write_joined(member, joined: _Joined) -> None:
    header = {"descr": np.lib.format.dtype_to_descr(joined.dtype), "fortran_order": False, "shape": joined.shape}
    np.lib.format.write_array_header_1_0(member, header)
    for path in joined.files:
        with zipfile.ZipFile(path) as zf, zf.open(_TRAJ_PREFIX + joined.name + ".npy") as source:
            shape, dtype = _npy_header(source)
            left = math.prod(shape) * dtype.itemsize
            while left:  # copied in pieces; reading a member to its end also checks its CRC
                piece = source.read(min(left, 1 << 20))
                if not piece:
                    raise ValueError(f"{path}: trajectory {joined.name!r} is truncated")
                member.write(piece)
                left -= len(piece)


def _npy_header(f) -> tuple[tuple, np.dtype]:
    """``(shape, dtype)`` of the ``.npy`` data that ``f`` is positioned at (C order only, as we write)."""
    version = np.lib.format.read_magic(f)
    read = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}.get(version)
    if read is None:
        raise ValueError(f"unsupported .npy version {version}")
    shape, fortran, dtype = read(f)
    if fortran or dtype.hasobject:
        raise ValueError("only C-ordered plain arrays are read")
    return tuple(shape), dtype


def _member_header(zf: zipfile.ZipFile, member: str) -> tuple[tuple, np.dtype]:
    with zf.open(member) as f:
        return _npy_header(f)


def _mapped(path: str, info: zipfile.ZipInfo) -> np.ndarray:
    """The array of an uncompressed ``.npy`` member of the zip file at ``path``, memory-mapped read-only."""
    if info.compress_type != zipfile.ZIP_STORED:
        raise ValueError(f"member {info.filename} is compressed and cannot be mapped")
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        local = f.read(30)  # the local file header; its name and extra field lengths end it
        if len(local) != 30 or local[:4] != b"PK\x03\x04":
            raise ValueError(f"member {info.filename} has no local header")
        name_length, extra_length = struct.unpack("<HH", local[26:30])
        start = info.header_offset + 30 + name_length + extra_length
        f.seek(start)
        shape, dtype = _npy_header(f)
        offset = f.tell()
    nbytes = math.prod(shape) * dtype.itemsize
    if offset - start + nbytes != info.file_size:
        raise ValueError(
            f"member {info.filename} holds {info.file_size} bytes, its header says {offset - start + nbytes}"
        )
    if nbytes == 0:
        return np.empty(shape, dtype)
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape)
