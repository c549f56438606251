"""The sweep engine: a spec's draws sampled, turned into the kernel's inputs, and run sharded over devices.

``Engine(spec, chunk_size, devices)`` holds the compiled pieces of one sweep (the sampler, the metrics kernel
of the spec's ``Scenario`` sharded over the devices, and the kernels of the rounding-sensitivity re-runs) and
runs one kernel call of ``call_size`` draws at a time: ``run(indices)`` returns the draws' parameter and
metric columns. ``jaxdelay.study.sweep.run_sweep`` drives it chunk by chunk.

Draws are independent: each device runs its slice with no communication (``jax.shard_map`` over a 1-D mesh).
"""

from __future__ import annotations

import dataclasses
import functools
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from jaxdelay.loop import kernel
from jaxdelay.loop.accumulate import DIVERGED, MetricSettings
from jaxdelay.loop.batching import BLOCK
from jaxdelay.loop.inputs import draw_inputs
from jaxdelay.loop.stresses import noise_keys, stress_params
from jaxdelay.options import Scenario
from jaxdelay.study.sampler import compiled_overrides, sampled_plant
from jaxdelay.study.schema import MODEL_QUANTITIES, QUANTITY_ID
from jaxdelay.study.spec import SweepSpec

__all__ = [
    "TRAJECTORY_FIELDS",
    "X0_NUDGE",
    "Engine",
    "assumption_broken",
    "column_dtypes",
    "outcome_class",
    "settle_time",
    "sharded_metrics",
]

#: The relative change of x0 in the rounding-sensitivity re-run: far below any physical meaning.
X0_NUDGE = 1e-12
_OTHER_RLS = {"covariance": "ud", "ud": "covariance"}
#: The columns that go into ``StressParams`` under their own names.
_STRESS_COLUMNS = (
    "noise_std",
    "u_max",
    "drift",
    "d_after",
    "a",
    "b",
    "tau",
    "jitter_lo",
    "jitter_hi",
    "ramp_from",
    "ramp_to",
    "disturbance_const",
    "disturbance_sine",
    "disturbance_freq",
    "disturbance_random",
)
#: The trajectory fields kept for ``keep_trajectories``.
TRAJECTORY_FIELDS = ("x", "u", "eta", "eta_hat", "theta_hat", "V")


def outcome_class(outcome: np.ndarray) -> np.ndarray:
    """The coarse outcome a rounding-sensitivity check compares: converged 0, not settled 1, failed 2
    (diverged and non-finite are one class: which of them a divergence is depends only on how far one
    step overshoots the bound)."""
    return np.minimum(np.asarray(outcome), DIVERGED)


def assumption_broken(columns: dict, metric_columns: dict, n_steps: int) -> np.ndarray:
    """Whether a draw leaves the paper's assumptions (documented rule, README "Stresses"):

    ``d > p`` at any step (the initial delay, or ``d_after`` when the change happens within the horizon;
    Assumption 1), a delay that changes within the horizon (the plant (4) has a constant delay),
    ``phi < phi_min`` (Assumption 2), ``gamma1 + gamma2 < gamma_min`` (Assumption 3), ``noise_std > 0``
    (the regulator sees x exactly), ``drift != 0`` (constant a), a saturated input at some step
    (``n_saturated > 0``: the plant gets the commanded u), packet delays that vary (``jitter_lo !=
    jitter_hi``, ``ramp_from != ramp_to``: a time-varying delay), any disturbance (the plant (5) has none) or a
    plant of higher order than (4) (``plant.model`` ``"actuator_lag"``, or ``"state_space"`` with an extra pole).
    With jitter or a ramp the packets' delays replace d (``jaxdelay.loop.stresses``), all of them within
    ``[0, p]`` (the spec checks it), so ``d > p`` is not a broken assumption there.
    """
    c = columns
    if "jitter_lo" in c or "ramp_from" in c:
        lo, hi = (c["jitter_lo"], c["jitter_hi"]) if "jitter_lo" in c else (c["ramp_from"], c["ramp_to"])
        broken = (lo != hi) | (np.maximum(lo, hi) > c["p"])
    else:
        broken = c["d"] > c["p"]
    broken = broken | (c["phi"] < c["phi_min"]) | (c["gamma1"] + c["gamma2"] < c["gamma_min"])
    if "delay_change_step" in c:
        changes = (c["delay_change_step"] < n_steps) & (c["d_after"] != c["d"])
        broken |= changes | ((c["delay_change_step"] < n_steps) & (c["d_after"] > c["p"]))
    if "noise_std" in c:
        broken |= c["noise_std"] > 0
    if "drift" in c:
        broken |= c["drift"] != 0
    if "n_saturated" in metric_columns:
        broken |= metric_columns["n_saturated"] > 0
    for name in ("disturbance_const", "disturbance_sine", "disturbance_random"):
        if name in c:
            broken |= c[name] != 0
    if any(name in c for model in MODEL_QUANTITIES.values() for name in model):
        broken |= True
    return np.asarray(broken, bool)


@functools.lru_cache(maxsize=32)
def sharded_metrics(n_steps: int, history_length: int, settings: MetricSettings, devices: tuple, scenario: Scenario):
    """The metrics kernel of ``scenario``, jitted and sharded over ``devices``; one per static configuration,
    so repeated sweeps with the same shapes (a falsifier's shrinking, a benchmark's repeats) do not trace
    again. Its arguments are ``(DrawParams, Start, StressParams or None)`` with a leading draw axis."""
    per_device = partial(
        kernel.batch_metrics, n_steps=n_steps, history_length=history_length, settings=settings, scenario=scenario
    )
    mesh = Mesh(np.array(devices), ("draws",))
    # No collectives, so the varying-across-devices type check (which trips over the scan's constant initial
    # carry) is off.
    return jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=P("draws"), out_specs=P("draws"), check_vma=False))


class _Run(NamedTuple):
    """One kernel of a sweep: the spec itself, or one of its ``[[variants]]``."""

    scenario: Scenario
    d_hat: object  # fixed_delay_rls's d_hat: "p", "d" or a whole number (None for other controllers)
    p: object  # None (the draws' p), "d" (their true delay) or a whole number
    theta0: object  # the initial estimate (``jaxdelay.study.parse.initial_estimate``)
    sampled: tuple  # ((name, Distribution), ...): a variant's P0 and [stress] overrides, () for none
    n: int  # the padded length of theta for this kernel, p_max + 3
    metrics: object  # the compiled, sharded metrics kernel
    other_rls: Scenario | None  # the sensitivity re-run with the other form of (18); None without one
    metrics_other_rls: object  # its compiled kernel (None without)


class Engine:
    """The compiled pieces of one sweep: the sampler, the metrics kernel sharded over ``devices`` (one per
    ``[[variants]]`` entry, each run on the same sampled draws) and the kernels of the rounding-sensitivity
    re-runs (per variant).

    Args:
        spec: the study.
        chunk_size: draws per device per kernel call. Each device's share is padded on the host to whole
            blocks (``jaxdelay.loop.batching.BLOCK``), so chunk sizes that need the same number of blocks
            share one compiled kernel (1 to 64 all do).
        devices: the JAX devices to shard each call over.
    """

    def __init__(self, spec: SweepSpec, chunk_size: int, devices):
        self.spec = spec
        self.devices = list(devices)
        #: Draws per kernel call (every device's chunk padded to whole blocks).
        self.call_size = -(-chunk_size // BLOCK) * BLOCK * len(self.devices)
        self.history_length = spec.history_length
        self.scenario = spec.scenario
        self.settings = MetricSettings(
            spec.settle_tol, spec.divergence_bound, settle_abs=spec.settle_abs, after_bound=spec.after_bound
        )
        variants = spec.parsed_variants
        #: The kernels: one per variant, or the spec's own (no ``variant`` column then).
        self.runs = [self._run(v.scenario, v.d_hat, v.p, v.theta0, v.sampled) for v in variants] or [
            self._run(spec.scenario, spec.d_hat, None, spec.theta0, ())
        ]
        self.has_variants = bool(variants)
        self.n = max(run.n for run in self.runs)
        self.metrics = self.runs[0].metrics

    def _compiled(self, scenario: Scenario):
        return sharded_metrics(self.spec.n_steps, self.history_length, self.settings, tuple(self.devices), scenario)

    def _run(self, scenario: Scenario, d_hat, p, theta0, sampled: tuple) -> _Run:
        spec = self.spec
        p_max = spec.p_max if p is None else (spec.d_max if p == "d" else p)
        if d_hat == "d":  # theta0 must hold psi_{d+1} for fixed_delay_rls's initial guess
            p_max = max(p_max, spec.d_max)
        # The sensitivity re-runs: x0 nudged (same kernel) and, for a controller that runs (18), its other form.
        other = None
        if spec.sensitivity_threshold is not None and scenario.uses_rls:
            options = scenario.options
            other = scenario.replace(options=dataclasses.replace(options, rls=_OTHER_RLS[options.rls]))
        compiled = self._compiled(scenario)
        return _Run(scenario, d_hat, p, theta0, sampled, p_max + 3, compiled, other, other and self._compiled(other))

    @property
    def labels_assumptions(self) -> bool:
        """Whether results get ``assumption_broken``: with a controller other than the paper's, any stress
        (in any variant) or a plant model other than (4)."""
        return self.spec.plant_model != "first_order" or any(
            run.scenario.controller != "paper" or bool(run.scenario.stresses) for run in self.runs
        )

    def sample(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        """The sampled columns (numpy) of these draw indices."""
        return jax.device_get(self.spec.sample(jnp.asarray(indices, dtype=jnp.int64)))

    def draws(self, indices: np.ndarray, run: _Run | None = None):
        """Sampled columns (numpy) as ``run`` (default the first kernel) sees them (``run_draws``) and its
        inputs ``(params, start, stress)`` for these draw indices."""
        run = self.runs[0] if run is None else run
        columns = self.run_draws(self.sample(indices), indices, run)
        return columns, self.inputs(columns, indices, run.scenario, run)

    def run_draws(self, columns: dict, indices, run: _Run) -> dict:
        """Sampled columns as ``run``'s variant sees them: its ``p`` in the ``p`` column and its ``P0`` and
        ``[stress]`` overrides drawn (``jaxdelay.study.sampler.compiled_overrides``); the rest common to every
        variant."""
        if run.p is not None:
            p = columns["d"] if run.p == "d" else np.full_like(columns["p"], run.p)
            columns = {**columns, "p": np.asarray(p, columns["p"].dtype)}
        if run.sampled:
            drawn = compiled_overrides(self.spec.seed, run.sampled)(jnp.asarray(indices, jnp.int64))
            columns = {**columns, **jax.device_get(drawn)}
        return columns

    def inputs(self, columns: dict, indices, scenario: Scenario, run: _Run | None = None):
        """The kernel's padded inputs ``(params, start, stress)`` for sampled columns, for ``scenario``'s kernel
        (``stress`` is None when it needs none), with ``run``'s width, ``d_hat`` and initial estimate (default
        the first kernel's)."""
        run = self.runs[0] if run is None else run
        plant = sampled_plant(columns, self.spec.plant_model, self.spec.T)
        params, start = draw_inputs(columns, n=run.n, rls=scenario.options.rls, theta0=run.theta0, plant=plant)
        stress = self.stress_params(columns, indices, run.d_hat) if scenario.needs_stress_params else None
        return params, start, stress

    def run(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        """Columns (parameters and metrics) for ``len(indices) == self.call_size`` draws; with variants, every
        variant's rows one after another (variant-major) with a ``variant`` column."""
        columns = self.sample(indices)
        parts = []
        for v, run in enumerate(self.runs):
            part = self.run_columns(columns, indices, run)
            if self.spec.sensitivity_threshold is not None:
                part.update(self.sensitivity(indices, part, run))
            if self.has_variants:
                part["variant"] = np.full(len(indices), v, np.int64)
            parts.append(part)
        return parts[0] if len(parts) == 1 else {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}

    def run_columns(self, columns: dict, indices: np.ndarray, run: _Run | None = None) -> dict[str, np.ndarray]:
        """Columns (parameters and metrics) for ``self.call_size`` draws whose sampled columns are given: the
        spec's own draws (``run``) or draws chosen elsewhere (``jaxdelay.study.sobol``, through
        ``jaxdelay.study.sampler.compiled_given``). ``indices`` number them (the ``draw`` column, noise
        streams); no rounding-sensitivity re-runs here (they re-sample by index). ``run``: which kernel
        (default the first), whose variant's overrides replace their columns (``run_draws``)."""
        run = self.runs[0] if run is None else run
        columns = self.run_draws(columns, indices, run)
        inputs = self.inputs(columns, indices, run.scenario, run)
        metric_columns = jax.device_get(run.metrics(*inputs))
        metric_columns["settle_time"] = settle_time(metric_columns["settle_step"], self.spec.T)
        if self.labels_assumptions:
            metric_columns["assumption_broken"] = assumption_broken(columns, metric_columns, self.spec.n_steps)
        return {"draw": np.asarray(indices, dtype=np.int64), **columns, **metric_columns}

    def sensitivity(self, indices: np.ndarray, metric_columns: dict, run: _Run | None = None) -> dict[str, np.ndarray]:
        """``sensitivity_checked`` (peak_ratio above the setting) and ``sensitive`` for these draws under
        ``run`` (default the first kernel; with variants each variant checks its own rows).

        A checked draw is re-run with changes that should not matter: ``x0 (1 + X0_NUDGE)`` and, for a
        controller that runs (18), the other form of (18); it is sensitive when a re-run lands in another
        outcome class (``outcome_class``). The re-runs use the same ``call_size`` kernel calls as the sweep
        (checked draws first, padded with copies of the first), so nothing recompiles and a draw's re-runs
        do not depend on the chunk it is in.
        """
        run = self.runs[0] if run is None else run
        checked = metric_columns["peak_ratio"] > self.spec.sensitivity_threshold
        sensitive = np.zeros(checked.shape, bool)
        chosen = np.flatnonzero(checked)
        if chosen.size:
            padded = np.concatenate([chosen, np.full(self.call_size - chosen.size, chosen[0])])
            original = outcome_class(metric_columns["outcome"][chosen])
            columns, (params, start, stress) = self.draws(indices[padded], run)  # sampled once for every re-run
            reruns = [run.metrics(params, start._replace(x0=start.x0 * (1.0 + X0_NUDGE)), stress)]
            if run.other_rls is not None:
                other = self.inputs(columns, indices[padded], run.other_rls, run)
                reruns.append(run.metrics_other_rls(*other))
            for rerun in reruns:
                outcome = jax.device_get(rerun["outcome"])[: chosen.size]
                sensitive[chosen] |= outcome_class(outcome) != original
        return {"sensitivity_checked": checked, "sensitive": sensitive}

    def trajectories(self, indices) -> dict[str, np.ndarray]:
        """Full trajectories of a few draws, re-run from their keys (the same draws the sweep ran)."""
        indices = np.asarray(indices)
        _, inputs = self.draws(indices)
        info = jax.device_get(
            kernel.rollout_batch(
                *inputs, n_steps=self.spec.n_steps, history_length=self.history_length, scenario=self.scenario
            )
        )
        return {"draw": indices.astype(np.int64), **{name: getattr(info, name) for name in TRAJECTORY_FIELDS}}

    def stress_params(self, columns: dict, indices, d_hat="p"):
        """The per-draw ``StressParams`` of these draws (stress columns absent: off); ``d_hat``: ``"p"``,
        ``"d"`` or a whole number."""
        spec, c = self.spec, columns
        values = {"d_hat": c[d_hat] if d_hat in ("p", "d") else (c["p"] if d_hat is None else d_hat), "T": spec.T}
        values.update({name: c[name] for name in _STRESS_COLUMNS if name in c})
        if "delay_change_step" in c:
            values["change_step"] = c["delay_change_step"]
        # stress.noise_draw: every draw sees that draw's random streams (the falsifier's replay), else its own.
        streams = indices if spec.noise_draw is None else np.full(len(indices), spec.noise_draw)
        for key, stream, present in (
            ("noise_key", "noise_stream", "noise_std" in c),
            ("jitter_key", "jitter_stream", "jitter_lo" in c),
            ("disturbance_key", "disturbance_stream", "disturbance_random" in c),
        ):
            if present:
                values[key] = noise_keys(spec.seed, QUANTITY_ID[stream], streams)
        if spec.stress is not None and spec.stress.get("disturbance_kind") == "state":
            values["disturbance_state"] = True
        return stress_params(len(indices), **values)


def settle_time(settle_step: np.ndarray, T: float) -> np.ndarray:
    """``settle_step T`` in seconds (the spec's sampling period), -1.0 where the draw did not settle."""
    settle_step = np.asarray(settle_step)
    return np.where(settle_step >= 0, settle_step * float(T), -1.0)


def column_dtypes(spec: SweepSpec) -> dict[str, np.dtype]:
    """Every column a sweep of ``spec`` produces (``draw``, the sampled parameters, the metrics and the labels)
    and its dtype, found by tracing (``jax.eval_shape``) without compiling or running anything."""
    engine = Engine(spec, 1, jax.local_devices()[:1])
    indices = np.zeros(1, np.int64)
    columns = jax.eval_shape(spec.sample, jax.ShapeDtypeStruct((1,), np.int64))
    example = {name: np.ones(1, c.dtype) for name, c in columns.items()}  # values only shape the trace
    inputs = engine.inputs(example, indices, engine.scenario)
    metrics = jax.eval_shape(
        partial(
            kernel.batch_metrics,
            n_steps=1,
            history_length=engine.history_length,
            settings=engine.settings,
            scenario=engine.scenario,
        ),
        *inputs,
    )
    dtypes = {"draw": np.dtype(np.int64), **{k: np.dtype(v.dtype) for k, v in {**columns, **metrics}.items()}}
    dtypes["settle_time"] = np.dtype(np.float64)
    if engine.has_variants:
        dtypes["variant"] = np.dtype(np.int64)
    if engine.labels_assumptions:
        dtypes["assumption_broken"] = np.dtype(bool)
    if spec.sensitivity_threshold is not None:
        dtypes.update(sensitivity_checked=np.dtype(bool), sensitive=np.dtype(bool))
    return dtypes
