"""A sweep's results in files other tools read: CSV (always), Parquet (pyarrow) and an xarray ``Dataset`` of the
per-cell summaries (xarray), each carrying what its columns mean and their units.

* **CSV** (``write_csv``): one row per draw (and variant), every column of the results plus ``outcome_name``
  (and ``variant_name`` with variants); floats written exactly (``repr``), booleans ``true``/``false``. A
  plain header row, no comment lines, so any CSV reader takes it as it is; the meaning, units and dtype of
  each column, and the spec, metadata and grid, go into the sidecar ``FILE.json`` (``sidecar_path``).
  ``read_csv`` reads both back into the same ``Results``.
* **Parquet** (``write_parquet``): the same columns, with the meaning and units of each in its field's
  metadata (``meaning``, ``units``, ``reading``) and the sidecar's content in the schema's metadata under
  ``jaxdelay``. ``read_parquet`` reads it back. Needs pyarrow: ``pip install 'jaxdelay[export]'``.
* **xarray** (``to_xarray``, ``Results.to_xarray``): the summary of every grid cell (``summarize``) on the
  grid's axes, and the variant, as dimensions; every summary value a variable with its meaning and units in
  its ``attrs``. Needs xarray: ``pip install 'jaxdelay[export]'``.

The meaning of a column is its declaration in ``jaxdelay.study.columns.COLUMNS`` (so a column declared there
is described here too), its units ``units``'s rule.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study.columns import COLUMNS
from jaxdelay.study.results import Results, write_atomic

__all__ = [
    "EXTRA",
    "FORMATS",
    "column_info",
    "export",
    "read_csv",
    "read_parquet",
    "require_pyarrow",
    "sidecar_path",
    "to_xarray",
    "units",
    "write_csv",
    "write_parquet",
]

#: The formats ``export`` writes, with their file suffixes.
FORMATS = {"csv": ".csv", "parquet": ".parquet"}
#: The optional extra that installs pyarrow and xarray.
EXTRA = "export"
_FORMAT = {"format": "jaxdelay.results.table", "version": 1}
#: Columns written beside the results' own, derived from them (``read_csv`` drops them).
_DERIVED = ("outcome_name", "variant_name")

#: Units of the columns whose units their name does not say (``units``).
_UNITS = {
    "a": "1/s",
    "b": "state units per input unit per s",
    "tau": "s",
    "T": "s",
    "d": "steps",
    "d_after": "steps",
    "p": "steps",
    "k0": "steps",
    "delay_change_step": "steps",
    "jitter_lo": "steps",
    "jitter_hi": "steps",
    "ramp_from": "steps",
    "ramp_to": "steps",
    "disturbance_freq": "rad/s",
    "residual_x": "state units",
    "excess_settle": "steps",
    "settle_time": "s",
    "x0": "state units",
    "peak_abs_x": "state units",
    "final_abs_x": "state units",
    "peak_abs_u": "input units",
    "control_effort": "input units^2",
    "decay_rate": "decades per step",
    "outcome": "index into OUTCOMES",
    "outcome_name": "one of OUTCOMES",
    "after_bound": "index into AFTER_BOUND",
    "variant": "index into the spec's [[variants]]",
    "variant_name": "a [[variants]] name",
    "draw": "index",
    "cell": "index",
    "psi_argmax": "index",
}


def units(name: str, dtype=None) -> str:
    """The units of column ``name``: from ``_UNITS``, else by its name (``*_step``: steps, ``*_time``: s,
    ``n_*``: a count of steps) or dtype (a flag), else ``"1"`` (dimensionless)."""
    if name in _UNITS:
        return _UNITS[name]
    if name.endswith("_step"):
        return "steps"
    if name.endswith("_time"):
        return "s"
    if name.startswith("n_"):
        return "count of steps"
    if dtype is not None and np.dtype(dtype) == np.bool_:
        return "flag"
    return "1"


def _meaning(name: str) -> tuple[str, str]:
    if name == "outcome_name":
        return "the outcome as a name: " + ", ".join(OUTCOMES), "no direction"
    if name == "variant_name":
        return "the name of the row's [[variants]] entry", "no direction"
    if name in COLUMNS:
        return COLUMNS[name].text, COLUMNS[name].reading
    return "not declared in jaxdelay.study.columns.COLUMNS", "unknown"


def column_info(results: Results) -> dict[str, dict]:
    """``{column: {"meaning", "units", "reading", "dtype"}}`` for every column the exports write (the results'
    own and the derived ``outcome_name``, ``variant_name``), in their order."""
    info = {}
    for name, arr in _table(results).items():
        meaning, reading = _meaning(name)
        info[name] = {"meaning": meaning, "units": units(name, arr.dtype), "reading": reading, "dtype": str(arr.dtype)}
    return info


def _table(results: Results) -> dict[str, np.ndarray]:
    columns = dict(results.columns)
    columns["outcome_name"] = np.asarray(OUTCOMES)[results.columns["outcome"]]
    if results.variant_names and "variant" in results.columns:
        columns["variant_name"] = np.asarray(results.variant_names)[results.columns["variant"]]
    return columns


def _description(results: Results) -> dict:
    """What the sidecar JSON (and the Parquet schema's ``jaxdelay`` entry) holds."""
    return {
        **_FORMAT,
        "rows": len(results),
        "derived": [name for name in _DERIVED if name in _table(results)],
        "columns": column_info(results),
        "outcomes": list(OUTCOMES),
        "grid_axes": [[name, list(values)] for name, values in results.grid_axes],
        "spec": results.spec,
        "metadata": results.metadata,
    }


def sidecar_path(path) -> Path:
    """Where ``write_csv`` writes the description of ``path``'s columns: ``path`` + ``.json``."""
    path = Path(path)
    return path.with_name(path.name + ".json")


def _cell(value, kind: str) -> str:
    if kind == "b":
        return "true" if value else "false"
    if kind == "f":
        return repr(float(value))
    return str(value)


def write_csv(results: Results, path) -> list[Path]:
    """Write ``results`` as CSV at ``path`` and its description at ``sidecar_path(path)`` (module docstring);
    both atomically. Returns the two paths."""
    table = _table(results)
    kinds = {name: arr.dtype.kind for name, arr in table.items()}

    def fill(f) -> None:
        import io

        text = io.TextIOWrapper(f, encoding="utf-8", newline="")
        writer = csv.writer(text, lineterminator="\n")
        writer.writerow(list(table))
        arrays = [(arr.tolist(), kinds[name]) for name, arr in table.items()]
        for i in range(len(results)):
            writer.writerow([_cell(values[i], kind) for values, kind in arrays])
        text.flush()
        text.detach()

    path = Path(path)
    side = sidecar_path(path)
    description = json.dumps(_description(results), indent=1, allow_nan=False) + "\n"
    write_atomic(path, fill)
    write_atomic(side, lambda f: f.write(description.encode()))
    return [path, side]


def _results_from(columns: dict, description: dict, where: str) -> Results:
    if not isinstance(description, dict) or description.get("format") != _FORMAT["format"]:
        raise ValueError(f"{where} is not a jaxdelay results table description")
    derived = set(description.get("derived", ()))
    kept = {name: arr for name, arr in columns.items() if name not in derived}
    try:
        return Results(kept, description["spec"], description["metadata"], description["grid_axes"])
    except (KeyError, ValueError) as err:
        raise ValueError(f"{where} holds invalid results: {err}") from err


def read_csv(path) -> Results:
    """The ``Results`` that ``write_csv`` wrote at ``path`` (with its sidecar): the same columns, dtypes and
    values, spec, metadata and grid (no trajectories)."""
    path = Path(path)
    side = sidecar_path(path)
    try:
        description = json.loads(side.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read the column description {side} of {path}: {err}") from err
    info = description.get("columns", {}) if isinstance(description, dict) else {}
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        rows = list(reader)
    if header is None or list(header) != list(info):
        raise ValueError(f"{path}: its header does not list the columns its description {side} names")
    columns = {}
    for j, name in enumerate(header):
        dtype = np.dtype(info[name]["dtype"])
        texts = [row[j] for row in rows]
        if dtype == np.bool_:
            columns[name] = np.array([t == "true" for t in texts], dtype=bool)
        elif dtype.kind == "U":
            columns[name] = np.array(texts, dtype=dtype)
        else:
            columns[name] = np.array([float(t) if dtype.kind == "f" else int(t) for t in texts], dtype=dtype)
    return _results_from(columns, description, str(path))


def require_pyarrow() -> None:
    """An ``ImportError`` naming the extra to install when pyarrow is not installed (what Parquet needs)."""
    _pyarrow()


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as err:
        raise ImportError(
            f"Parquet export needs pyarrow, which is not installed: pip install 'jaxdelay[{EXTRA}]' (or pip "
            "install pyarrow)"
        ) from err
    return pa, pq


def write_parquet(results: Results, path) -> list[Path]:
    """Write ``results`` as a Parquet file at ``path`` (module docstring), atomically; returns ``[path]``."""
    pa, pq = _pyarrow()
    info = column_info(results)
    fields, arrays = [], []
    for name, arr in _table(results).items():
        array = pa.array(arr.tolist() if arr.dtype.kind == "U" else arr)
        meta = {key: info[name][key] for key in ("meaning", "units", "reading")}
        fields.append(pa.field(name, array.type, metadata={k: v.encode() for k, v in meta.items()}))
        arrays.append(array)
    description = json.dumps(_description(results), allow_nan=False)
    schema = pa.schema(fields, metadata={"jaxdelay": description.encode()})
    table = pa.Table.from_arrays(arrays, schema=schema)

    def fill(f) -> None:
        pq.write_table(table, f)

    write_atomic(path, fill)
    return [Path(path)]


def read_parquet(path) -> Results:
    """The ``Results`` that ``write_parquet`` wrote at ``path``."""
    pa, pq = _pyarrow()
    try:
        table = pq.read_table(os.fspath(path))
        description = json.loads((table.schema.metadata or {})[b"jaxdelay"])
    except (OSError, KeyError, ValueError, pa.ArrowException) as err:
        raise ValueError(f"cannot read jaxdelay results from {path}: {type(err).__name__}: {err}") from err
    info = description.get("columns", {})
    columns = {}
    for name in table.column_names:
        dtype = np.dtype(info.get(name, {}).get("dtype", "float64"))
        values = table.column(name).to_numpy(zero_copy_only=False)
        columns[name] = np.asarray(values.tolist(), dtype=dtype) if dtype.kind == "U" else values.astype(dtype)
    return _results_from(columns, description, str(path))


def export(results: Results, path, format: str) -> list[Path]:
    """Write ``results`` in ``format`` (``"csv"`` or ``"parquet"``, ``FORMATS``) at ``path``; returns the
    paths written (CSV: the file and its sidecar)."""
    if format not in FORMATS:
        raise ValueError(f"format must be one of {list(FORMATS)}, got {format!r}")
    return write_csv(results, path) if format == "csv" else write_parquet(results, path)


# --- xarray ------------------------------------------------------------------------------------------------

#: Units of the summary values (``to_xarray``): a rate or bound of one, a count, or the column's.
_SUMMARY_UNITS = {"settle": "steps", "peak_ratio": "1", "decay_rate": "decades per step", "excess_settle": "steps"}


def _summary_units(key: str) -> str:
    if key == "n" or key.endswith("_count"):
        return "draws"
    if key.endswith(("_rate", "_low", "_high")) and not key.startswith("decay_rate"):
        return "fraction of draws"
    for prefix, unit in _SUMMARY_UNITS.items():
        if key.startswith(prefix):
            return unit
    return "1"


def _summary_meaning(key: str, confidence: float) -> str:
    for suffix, text in (
        ("_count", "draws with outcome {}"),
        ("_rate", "fraction of draws with outcome {}"),
        ("_low", f"Wilson {100 * confidence:g}% interval's lower end of the {{}} rate"),
        ("_high", f"Wilson {100 * confidence:g}% interval's upper end of the {{}} rate"),
    ):
        if key.endswith(suffix):
            return text.format(key[: -len(suffix)])
    quantiles = {
        "settle_median": "median settling step over the converged draws (censored: biased low where some did not)",
        "settle_p90": "90th-percentile settling step over the converged draws",
        "peak_ratio_median": "median peak |x| / |x0|",
        "peak_ratio_p90": "90th-percentile peak |x| / |x0|",
        "decay_rate_median": "median decay rate over the draws with decay_defined",
        "excess_settle_median": "median settling step beyond the oracle's over the converged draws",
        "n": "draws in the cell",
    }
    return quantiles.get(key, key)


def to_xarray(results: Results, confidence: float = 0.95):
    """The per-cell summaries of ``results`` as an ``xarray.Dataset`` (module docstring): dimensions the grid's
    axes (coordinates their values) and ``variant`` (with ``[[variants]]``; coordinate the names), one variable
    per numeric summary value (NaN where it has none), each with ``meaning`` and ``units`` in its ``attrs``;
    the dataset's ``attrs`` hold the spec and metadata as JSON text. Without a grid the cells are the single
    summary over all draws."""
    try:
        import xarray as xr
    except ImportError as err:
        raise ImportError(
            f"Results.to_xarray() needs xarray, which is not installed: pip install 'jaxdelay[{EXTRA}]' (or pip "
            "install xarray)"
        ) from err
    axes = list(results.grid_axes)
    shape = tuple(len(values) for _, values in axes)
    names = results.variant_names or (None,)
    summaries = [results.summary(confidence, variant=name) for name in names]
    cells = [s.rows[1:] if axes else s.rows[:1] for s in summaries]
    keys = [k for k, v in cells[0][0].items() if k != "cell" and k not in dict(axes) and _is_number(v)]
    dims = [name for name, _ in axes]
    coords = {name: list(values) for name, values in axes}
    if results.variant_names:
        dims, coords = ["variant", *dims], {"variant": list(results.variant_names), **coords}
    data = {}
    for key in keys:
        grid = np.array(
            [[np.nan if row[key] is None else float(row[key]) for row in rows] for rows in cells], np.float64
        ).reshape((len(names), *shape))
        if not results.variant_names:
            grid = grid[0]
        if np.all(np.isfinite(grid)) and np.all(grid == np.round(grid)) and key.endswith(("_count", "n")):
            grid = grid.astype(np.int64)  # a count, never missing
        attrs = {"meaning": _summary_meaning(key, confidence), "units": _summary_units(key)}
        data[key] = (dims, grid, attrs)
    attrs = {
        "title": "jaxdelay sweep: per-cell summaries",
        "confidence": float(confidence),
        "outcomes": ", ".join(OUTCOMES),
        "spec": json.dumps(results.spec),
        "metadata": json.dumps(results.metadata),
    }
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _is_number(value) -> bool:
    return value is None or (isinstance(value, (int, float)) and not isinstance(value, bool))
