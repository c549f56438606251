"""Monte-Carlo sweeps: draw plants from a ``SweepSpec``, run them in chunks on every device, save, resume.

Data flows one way: spec -> draws (``spec.sample``, keyed by draw index) -> kernel (scan over time, vmap
over draws, ``shard_map`` over devices) -> per-draw metrics -> ``Results``.

Layout on disk (``out`` given)::

    out/sweep.json             what is being run: spec fingerprint, spec, chunk size (written first)
    out/chunks/chunk_000042.npz draws [42 C, 43 C) as a Results file, written atomically
    out/results.npz            every draw, once the sweep is complete (one process)
    out/shard_001.npz          one process's draws, in a multi-process run (``jaxdelay merge`` joins them)

A chunk file is the unit of crash safety: it is written to a temporary file, fsynced and renamed, so
after a SIGKILL each chunk is either complete or absent. ``resume=True`` re-reads the valid chunk files
(a corrupt or foreign one is recomputed, never used) and computes only the rest.
"""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from datetime import datetime, timezone
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from jaxdelay import __version__, harness, kernel, scan_metrics
from jaxdelay.config import RegulatorConfig
from jaxdelay.plant import DiscretePlant
from jaxdelay.results import Results, load_results
from jaxdelay.simulation import build_draws
from jaxdelay.spec import QUANTITY_ID, SweepSpec

#: Draws per device per kernel call by default (``default_chunk_size``).
DEFAULT_CHUNK = 1024


def default_chunk_size(n_draws: int, n_devices: int = 1) -> int:
    """Draws per device per kernel call when none is given: at most ``DEFAULT_CHUNK``, whole blocks.

    The kernel runs a call's draws in blocks of ``kernel.BLOCK``, so the chunk only sets how often the
    host steps in (sampling, results, the chunk file, the progress bar). Measured on this project's
    2-core machine (benchmarks/README.md): at 1024 draws per device the host's share of a sweep is about
    15 % at p = 5, and a call takes 0.03 s (p = 5) to 0.2 s (p = 20). The calls a sweep needs at that
    size share its draws evenly, in whole blocks, so the last call is not mostly padding (3000 draws on
    two devices: two calls of 768 per device, not 1024). The chunk size never changes a result, only
    the speed.
    """
    per_device = -(-_check_positive_int("n_draws", n_draws) // _check_positive_int("n_devices", n_devices))
    calls = -(-per_device // DEFAULT_CHUNK)
    return int(-(-per_device // (calls * kernel.BLOCK)) * kernel.BLOCK)


_MANIFEST = "sweep.json"
_MANIFEST_WAIT_S = 120  # how long processes 1.. wait for process 0 to create the manifest
_CHUNK_DIR = "chunks"

#: The trajectory fields kept for ``keep_trajectories``.
_TRAJECTORY_FIELDS = ("x", "u", "eta", "eta_hat", "theta_hat", "V")


def _chunk_path(out: Path, chunk: int) -> Path:
    return out / _CHUNK_DIR / f"chunk_{chunk:06d}.npz"


def shard_path(out: Path, process: int) -> Path:
    """Where process ``process`` of a multi-process run writes its draws."""
    return Path(out) / f"shard_{process:03d}.npz"


def _check_positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a whole number >= 1, got {value!r}")
    return int(value)


class _Engine:
    """The compiled pieces of one sweep: sampler, and the metrics kernel sharded over devices."""

    def __init__(self, spec: SweepSpec, chunk_size: int, devices):
        self.spec = spec
        self.devices = list(devices)
        # Draws per kernel call: each device's chunk padded on the host to whole blocks (kernel.BLOCK), so
        # chunk sizes that need the same number of blocks share one compiled kernel (1 to 64 all do).
        self.call_size = -(-chunk_size // kernel.BLOCK) * kernel.BLOCK * len(self.devices)
        self.n = spec.p_max + 3
        self.history_length = spec.d_max + 2
        self.sample = spec.sample  # jitted and cached by spec.py
        settings = scan_metrics.MetricSettings(spec.settle_tol, spec.divergence_bound)
        self.options = spec.options
        self.scenario = spec.scenario  # issue 8: another controller or stresses; None: the paper's kernel
        if self.scenario is not None:
            if self.options != kernel.Options() or spec.sensitivity_threshold is not None:
                raise ValueError("a controller or [stress] run uses the paper's default regulator.projection and "
                                 "regulator.rls and no [sensitivity] (combining them is not implemented)")
            self.history_length = spec.history_length
        self.metrics = _sharded_metrics(spec.n_steps, self.history_length, settings, tuple(self.devices), self.options,
                                        self.scenario)
        if spec.sensitivity_threshold is not None:
            # The re-run with the other form of (18): an exact-arithmetic twin of the draw.
            self.other_rls = self.options._replace(rls=_OTHER_RLS[self.options.rls])
            self.metrics_other_rls = _sharded_metrics(
                spec.n_steps, self.history_length, settings, tuple(self.devices), self.other_rls)

    def draws(self, indices: np.ndarray):
        """Sampled columns (numpy) and the kernel's padded inputs for these draw indices."""
        columns = jax.device_get(self.sample(jnp.asarray(indices, dtype=jnp.int64)))
        return columns, self.inputs(columns, self.options)

    def inputs(self, columns: dict, options: kernel.Options):
        """The kernel's padded inputs ``(params, start)`` for sampled columns, for the kernel of ``options``."""
        plant = DiscretePlant(columns["phi"], columns["gamma1"], columns["gamma2"], columns["d"])
        fixed_p = self.spec.theta0 is not None  # a theta0 vector implies one p for every draw
        config = RegulatorConfig(
            p=int(columns["p"][0]) if fixed_p else columns["p"],
            phi_min=columns["phi_min"],
            gamma_min=columns["gamma_min"],
            P0=columns["P0"],
            theta0=self.spec.theta0,
            k0=columns["k0"],
            projection=options.projection,
            rls=options.rls,
        )
        params, start, _, _ = build_draws(plant, config, columns["x0"], n=self.n, history_length=self.history_length)
        return params, start

    def run(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        """Columns (parameters and metrics) for ``len(indices) == self.call_size`` draws."""
        columns, inputs = self.draws(indices)
        if self.scenario is not None:
            inputs = (*inputs, self.scenario_params(columns, indices))
        metric_columns = jax.device_get(self.metrics(*inputs))
        if self.scenario is not None:
            metric_columns["assumption_broken"] = harness.assumption_broken(columns, metric_columns, self.spec.n_steps)
        if self.spec.sensitivity_threshold is not None:
            metric_columns.update(self.sensitivity(indices, metric_columns))
        return {"draw": np.asarray(indices, dtype=np.int64), **columns, **metric_columns}

    def sensitivity(self, indices: np.ndarray, metric_columns: dict) -> dict[str, np.ndarray]:
        """``sensitivity_checked`` (peak_ratio above the setting) and ``sensitive`` for these draws.

        A checked draw is re-run twice with a change that should not matter, ``x0 (1 + X0_NUDGE)`` and the
        other form of (18); it is sensitive when either re-run lands in another outcome class
        (``outcome_class``). The re-runs use the same ``call_size`` kernel calls as the sweep (checked draws
        first, padded with copies of the first), so nothing recompiles and a draw's re-runs do not depend
        on the chunk it is in.
        """
        checked = metric_columns["peak_ratio"] > self.spec.sensitivity_threshold
        sensitive = np.zeros(checked.shape, bool)
        chosen = np.flatnonzero(checked)
        if chosen.size:
            padded = np.concatenate([chosen, np.full(self.call_size - chosen.size, chosen[0])])
            original = outcome_class(metric_columns["outcome"][chosen])
            columns, (params, start) = self.draws(indices[padded])  # sampled once for both re-runs
            nudged = start._replace(x0=start.x0 * (1.0 + X0_NUDGE))
            other_inputs = self.inputs(columns, self.other_rls)
            for rerun in (self.metrics(params, nudged), self.metrics_other_rls(*other_inputs)):
                outcome = jax.device_get(rerun["outcome"])[: chosen.size]
                sensitive[chosen] |= outcome_class(outcome) != original
        return {"sensitivity_checked": checked, "sensitive": sensitive}

    def trajectories(self, indices) -> dict[str, np.ndarray]:
        """Full trajectories of a few draws, re-run from their keys (the same draws the sweep ran)."""
        columns, (params, start) = self.draws(np.asarray(indices))
        if self.scenario is not None:
            info = jax.device_get(harness.rollout_batch(
                params, start, self.scenario_params(columns, np.asarray(indices)), n_steps=self.spec.n_steps,
                history_length=self.history_length, scenario=self.scenario))
        else:
            info = jax.device_get(
                kernel.rollout_batch(params, start, n_steps=self.spec.n_steps, history_length=self.history_length,
                                     options=self.options)
            )
        return {"draw": np.asarray(indices, dtype=np.int64), **{name: getattr(info, name) for name in _TRAJECTORY_FIELDS}}

    def scenario_params(self, columns: dict, indices) -> harness.ScenarioParams:
        """The per-draw ``harness.ScenarioParams`` of these draws (stress columns absent: off)."""
        spec, c = self.spec, columns
        d_hat = self.spec.d_hat
        values = {"d_hat": c["p"] if d_hat in (None, "p") else d_hat, "T": spec.T}
        values.update({name: c[name] for name in ("noise_std", "u_max", "drift", "d_after", "a", "b", "tau") if name in c})
        if "delay_change_step" in c:
            values["change_step"] = c["delay_change_step"]
        if "noise_std" in c:
            values["noise_key"] = harness.noise_keys(spec.seed, QUANTITY_ID["noise_stream"], indices)
        return harness.scenario_params(len(indices), **values)


#: The relative change of x0 in the rounding-sensitivity re-run: far below any physical meaning.
X0_NUDGE = 1e-12
_OTHER_RLS = {"covariance": "ud", "ud": "covariance"}


def outcome_class(outcome: np.ndarray) -> np.ndarray:
    """The coarse outcome a rounding-sensitivity check compares: converged 0, not settled 1, failed 2
    (diverged and non-finite are one class: which of them a divergence is depends only on how far one
    step overshoots the bound)."""
    return np.minimum(np.asarray(outcome), scan_metrics.DIVERGED)


@functools.lru_cache(maxsize=32)
def _sharded_metrics(n_steps: int, history_length: int, settings: scan_metrics.MetricSettings, devices: tuple,
                     options: kernel.Options = kernel.Options(), scenario: harness.Scenario | None = None):
    """The metrics kernel, jitted and sharded over ``devices``; one per static configuration (``options``
    and the issue-8 ``scenario`` included), so repeated sweeps with the same shapes (a falsifier's
    shrinking, a benchmark's repeats) do not trace again."""
    if scenario is None:
        per_device = partial(scan_metrics.batch_metrics, n_steps=n_steps, history_length=history_length,
                             settings=settings, options=options)
    else:
        per_device = partial(harness.batch_metrics, n_steps=n_steps, history_length=history_length, settings=settings,
                             scenario=scenario)
    mesh = Mesh(np.array(devices), ("draws",))
    # Draws are independent: each device runs its slice with no communication. No collectives, so
    # the varying-across-devices type check (which trips over the scan's constant initial carry) is off.
    return jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=P("draws"), out_specs=P("draws"), check_vma=False))


def _local_devices(devices):
    available = jax.local_devices()
    if devices is None:
        return available
    count = _check_positive_int("devices", devices)
    if count > len(available):
        raise ValueError(
            f"devices = {count} but JAX has {len(available)} local device(s); on CPU set the count before JAX "
            "starts (jaxdelay.use_cpu_devices, or the CLI's --devices)"
        )
    return available[:count]


def _open_manifest(out: Path, spec: SweepSpec, chunk_size: int, resume: bool, process_index: int) -> None:
    """Create ``out/sweep.json`` (process 0), or check it against this run (resume, other processes)."""
    # Draws come from jax.random: a different jax could draw differently, so a resume must use the same one.
    manifest = {"fingerprint": spec.fingerprint(), "chunk_size": chunk_size, "jax_version": jax.__version__,
                "spec": spec.to_dict()}
    path = out / _MANIFEST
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
    tmp = path.with_name(f".{_MANIFEST}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(manifest, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _manifest_chunk_size(out: Path) -> int | None:
    """The chunk size of the sweep already in ``out`` (``None`` if there is none or it is unreadable)."""
    try:
        chunk_size = json.loads((out / _MANIFEST).read_text()).get("chunk_size")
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
        raise ValueError(f"{out} was run with chunk_size = {existing.get('chunk_size')}; resume with the same chunk size")


def _read_chunk(path: Path, chunk: int, draws: np.ndarray, fingerprint: str) -> Results | None:
    """A finished chunk file, or ``None`` if it is absent, unreadable or not this chunk of this sweep."""
    if not path.exists():
        return None
    try:
        part = load_results(path)
    except ValueError as err:
        print(f"jaxdelay: recomputing chunk {chunk}: {err}", file=sys.stderr)
        return None
    if (part.metadata.get("fingerprint") != fingerprint or part.metadata.get("chunk") != chunk
            or not np.array_equal(part.columns.get("draw"), draws)):
        print(f"jaxdelay: recomputing chunk {chunk}: {path} belongs to another sweep or chunk", file=sys.stderr)
        return None
    return part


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
    progress: bool = True,
    keep_trajectories=(),
    process_index: int | None = None,
    process_count: int | None = None,
) -> Results:
    """Run every draw of ``spec`` and return its per-draw parameters and metrics.

    Args:
        spec: the study.
        out: directory for crash-safe chunk files and the results (``None``: keep everything in memory).
        chunk_size: draws per device per kernel call (the last chunk is padded, so nothing recompiles);
            default: the resumed sweep's, else ``default_chunk_size``. It changes the speed, never a result.
        devices: how many local JAX devices to shard over (default all). On CPU, one XLA device uses one
            core: see ``use_cpu_devices``.
        resume: continue the sweep already in ``out`` (same spec and chunk size), computing only the
            chunks that are missing or fail verification.
        progress: show a progress bar (draws, draws/s, time left) on stderr.
        keep_trajectories: draw indices whose full trajectories to keep (``Results.trajectories``).
        process_index, process_count: this process's share of a multi-process run (default: JAX's
            ``jax.process_index()`` and ``jax.process_count()``, set by ``jax.distributed.initialize``).

    Returns:
        ``Results`` with this process's draws: all of them in a single-process run. With ``out`` it is
        also saved, as ``out/results.npz`` (one process) or ``out/shard_NNN.npz`` (several).

    Raises:
        ValueError: bad arguments, or a resume that does not match what ``out`` holds; before any compute.
    """
    from tqdm.auto import tqdm

    if not isinstance(spec, SweepSpec):
        raise ValueError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    process_index = jax.process_index() if process_index is None else process_index
    process_count = jax.process_count() if process_count is None else _check_positive_int("process_count", process_count)
    local_devices = _local_devices(devices)
    if chunk_size is None:
        chunk_size = (_manifest_chunk_size(Path(out)) if out is not None and resume else None) or default_chunk_size(
            spec.n_draws, len(local_devices) * process_count)
    chunk_size = _check_positive_int("chunk_size", chunk_size)
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index must be in [0, {process_count - 1}], got {process_index}")
    keep = np.unique(np.asarray(keep_trajectories, dtype=np.int64))
    if keep.size and (keep[0] < 0 or keep[-1] >= spec.n_draws):
        raise ValueError(f"keep_trajectories must be draw indices in [0, {spec.n_draws - 1}]")
    n_chunks = -(-spec.n_draws // chunk_size)
    mine = _my_chunks(n_chunks, process_index, process_count)
    if not mine:
        raise ValueError(f"process {process_index} has no chunks: {n_chunks} chunks for {process_count} processes")
    engine = _Engine(spec, chunk_size, local_devices)
    fingerprint = spec.fingerprint()
    if out is not None:
        out = Path(out)
        _open_manifest(out, spec, chunk_size, resume, process_index)

    start = time.perf_counter()
    columns = _ColumnStore(_chunk_draws(mine[0], chunk_size, spec.n_draws)[0],
                           sum(_chunk_draws(c, chunk_size, spec.n_draws).size for c in mine))
    todo = []
    for chunk in mine:
        part = None
        if out is not None and resume:
            part = _read_chunk(_chunk_path(out, chunk), chunk, _chunk_draws(chunk, chunk_size, spec.n_draws), fingerprint)
        if part is None:
            todo.append(chunk)
        else:
            columns.place(part.columns)
    bar = tqdm(total=columns.size, unit="draw", disable=not progress, smoothing=0.1, dynamic_ncols=True,
               initial=columns.size - sum(_chunk_draws(c, chunk_size, spec.n_draws).size for c in todo))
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
            part = {name: col[offset : offset + draws.size] for name, col in computed.items()}
            offset += draws.size
            if out is not None:
                Results(part, spec=spec.to_dict(), grid_axes=spec.grid_axes,
                        metadata={"fingerprint": fingerprint, "chunk": chunk, "chunk_size": chunk_size},
                        ).save(_chunk_path(out, chunk))
            columns.place(part)
            bar.update(draws.size)
    bar.close()

    metadata = _metadata(spec, engine, chunk_size, process_count, time.perf_counter() - start)
    results = Results(columns.columns, spec=spec.to_dict(), metadata=metadata, grid_axes=spec.grid_axes)
    if keep.size:
        mine_keep = keep[np.isin(keep, results.columns["draw"])]
        if mine_keep.size:
            results = Results(results.columns, results.spec, results.metadata, results.grid_axes,
                              engine.trajectories(mine_keep))
    if out is not None:
        results.save(out / "results.npz" if process_count == 1 else shard_path(out, process_index))
    return results


class _ColumnStore:
    """This process's result columns, allocated once and filled chunk by chunk in draw order.

    Keeping every chunk's columns and joining them at the end held the results two to three times over
    (the chunks, the joined copy, and its sort by draw): 0.66 KB per draw at 10^6 draws where the columns
    themselves take 0.19 KB (benchmarks/scaling.py).
    """

    def __init__(self, first_draw: int, size: int):
        self.first_draw, self.size = first_draw, size
        self.columns: dict[str, np.ndarray] | None = None

    def place(self, part: dict[str, np.ndarray]) -> None:
        """Copy one chunk's columns (with their ``draw`` column) to where its draws belong."""
        if self.columns is None:
            self.columns = {name: np.empty((self.size, *col.shape[1:]), col.dtype) for name, col in part.items()}
        at = int(part["draw"][0]) - self.first_draw
        for name, column in self.columns.items():
            column[at : at + part["draw"].size] = part[name]


def _chunk_draws(chunk: int, chunk_size: int, n_draws: int) -> np.ndarray:
    return np.arange(chunk * chunk_size, min((chunk + 1) * chunk_size, n_draws), dtype=np.int64)


def _metadata(spec: SweepSpec, engine: _Engine, chunk_size: int, process_count: int, wall_time: float) -> dict:
    return {
        "seed": spec.seed,
        "n_draws": spec.n_draws,
        "n_steps": spec.n_steps,
        "fingerprint": spec.fingerprint(),
        "jaxdelay_version": __version__,
        "jax_version": jax.__version__,
        "numpy_version": np.__version__,
        "precision": "float64",
        "devices": [str(d) for d in engine.devices],
        "chunk_size": chunk_size,
        "process_count": process_count,
        "wall_time_s": round(wall_time, 3),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def merge(out) -> Results:
    """Join the shards of a multi-process sweep in ``out`` into ``out/results.npz`` and return them.

    Every draw ``0 .. n_draws-1`` must be present exactly once.
    """
    out = Path(out)
    try:
        manifest = json.loads((out / _MANIFEST).read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{out} does not hold a jaxdelay sweep ({out / _MANIFEST}: {err})") from err
    shards = sorted(out.glob("shard_*.npz"))
    if not shards:
        raise ValueError(f"no shard_*.npz files in {out}")
    parts = [load_results(path) for path in shards]
    for path, part in zip(shards, parts, strict=True):
        if part.metadata.get("fingerprint") != manifest["fingerprint"]:
            raise ValueError(f"{path} belongs to a different sweep than {out / _MANIFEST}")
    merged = Results.concat(parts)  # refuses a draw present twice
    n_draws = merged.metadata["n_draws"]
    missing = np.setdiff1d(np.arange(n_draws), merged.columns["draw"])
    if missing.size:
        raise ValueError(f"{missing.size} of {n_draws} draws are missing from the shards (first: {missing[:5].tolist()})")
    merged.save(out / "results.npz")
    return merged


def use_cpu_devices(n: int) -> None:
    """Split the CPU into ``n`` XLA devices (one core each) so a sweep can use ``n`` cores.

    Must run before JAX starts its backend (before the first computation); raises ``ValueError`` after.
    """
    n = _check_positive_int("n", n)
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError as err:  # the backend is already up
        if len(jax.local_devices()) != n:
            raise ValueError(f"cannot set {n} CPU devices: JAX has already started with {len(jax.local_devices())}") from err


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
            Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "jaxdelay" / "xla")
    path = Path(path).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot create the compilation cache directory {str(path)!r}: {err.strerror or err}") from None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path
