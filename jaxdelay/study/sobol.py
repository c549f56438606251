"""Global sensitivity indices of a spec's outcomes: Sobol' first-order and total indices, computed with SALib.

The pipeline, one function each:

* ``problem(spec)``: the spec's random quantities (those with a distribution) become SALib's problem, in
  ``jaxdelay.study.schema.QUANTITIES`` order, with bounds from their distributions: ``uniform [lo, hi]`` as
  it is, ``log_uniform`` as ``[ln lo, ln hi]`` (uniform in the log, as the sampler draws it), ``integers
  [lo, hi]`` as ``[lo - 1/2, hi + 1/2]`` rounded to the nearest whole number, ``choice`` as an index in
  ``[0, n)`` rounded down: each value then has the weight it has in the spec.
* ``draws_from_sample(spec, X)``: SALib's sample matrix ``X`` as per-draw values of those quantities.
* ``spec_model(spec)``: the model, ``X -> outputs``: the values through the sweep engine (``run_values``:
  ``jaxdelay.study.sampler.compiled_given`` fills in the spec's fixed quantities and samples the plant,
  ``Engine.run_columns`` runs the kernel), and the outputs ``SPEC_OUTPUTS`` of the metric columns.
* ``analyze(problem, model, n)``: Saltelli's sample (``SALib.sample.sobol``, ``n (D + 2)`` runs, no second
  order), the model, and ``SALib.analyze.sobol`` with bootstrap intervals, for each output. The tests run
  the same function on the Ishigami function, whose indices are known.

``sobol(spec, n)`` is all of it (``jaxdelay sobol CONFIG.toml`` on the command line), after
``check_resources(spec, n)``: the memory of ``n (D + 2)`` runs (the sweep's model, ``jaxdelay.study.resources``),
the sample and SALib's bootstrap, checked against what the machine has before anything runs. SALib is an
optional extra: ``pip install 'jaxdelay[gsa]'``.

The outputs: ``failure`` (1 where the outcome is not converged) and ``log10_settle``, ``log10(1 + settle
step)``. Saltelli's estimators need an output at every sample point, so a draw that does not converge has
its settling step censored at the horizon ``n_steps``, as the columns' declaration reads it
(``jaxdelay.study.columns.censored_values``: a ``settle_step`` of -1 is ``n_steps``): read
``log10_settle``'s indices as those of the speed of convergence alone only when few draws are censored (the
mean of ``failure`` is that fraction); where many are, they mix speed with failure, which ``failure``'s
indices measure by themselves.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from jaxdelay import _validate
from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study import resources
from jaxdelay.study.columns import censored_values
from jaxdelay.study.devices import check_positive_int, local_devices
from jaxdelay.study.engine import Engine
from jaxdelay.study.sampler import compiled_given
from jaxdelay.study.schema import MAX_DRAWS
from jaxdelay.study.spec import SweepSpec
from jaxdelay.study.sweep import default_chunk_size
from jaxdelay.study.warnings import StudyWarning, sobol_warnings

__all__ = [
    "CONF_LEVEL",
    "RESAMPLES",
    "SPEC_OUTPUTS",
    "SobolResult",
    "SALIB_ARRAYS",
    "analyze",
    "check_resources",
    "draws_from_sample",
    "problem",
    "run_values",
    "sobol",
    "spec_model",
]

#: Bootstrap resamples of each index, and the level of its interval (SALib's defaults).
RESAMPLES = 100
CONF_LEVEL = 0.95
#: SALib's analysis of one output holds about this many arrays of ``n x RESAMPLES`` float64s at its peak (the
#: bootstrap's indices and the resampled outputs; measured 8.1 at n = 2^16 and 2^18 with 3 and 8 factors).
SALIB_ARRAYS = 8.2
_CONVERGED = OUTCOMES.index("converged")


def _failure(columns: dict, spec: SweepSpec) -> np.ndarray:
    return (columns["outcome"] != _CONVERGED).astype(np.float64)


def _log10_settle(columns: dict, spec: SweepSpec) -> np.ndarray:
    settle, _ = censored_values(columns, "settle_step", n_steps=spec.n_steps)  # defined on every draw
    return np.log10(1.0 + settle)


#: The outputs of a spec's model, by name: ``(metric columns, spec) -> one value per draw``; the text says
#: what each is (module docstring).
SPEC_OUTPUTS: dict[str, tuple[Callable, str]] = {
    "failure": (_failure, "1 where the outcome is not converged"),
    "log10_settle": (_log10_settle, "log10(1 + settle step), censored at n_steps where not converged"),
}


def _salib():
    try:
        from SALib.analyze import sobol as analyze_sobol
        from SALib.sample import sobol as sample_sobol
    except ImportError as err:
        raise ModuleNotFoundError(
            "Sobol' indices need SALib, an optional extra: pip install 'jaxdelay[gsa]'", name="SALib"
        ) from err
    return sample_sobol, analyze_sobol


def _check_spec(spec: SweepSpec) -> list[str]:
    """The random quantities of a spec the indices can be computed for; a ``ValueError`` otherwise."""
    if not isinstance(spec, SweepSpec):
        raise ValueError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    spec.refuse_variants("sobol")
    if spec.grid_axes:
        raise ValueError(
            "grid: Sobol' indices need distributions, not a grid design; give each axis as { choice = [...] } "
            "in its own section"
        )
    if spec.sensitivity_threshold is not None:
        raise ValueError("sensitivity: the rounding-sensitivity re-runs are not part of Sobol' indices; remove it")
    names = [name for name, dist in spec.sources.dists.items() if dist.random]
    if not names:
        raise ValueError("the spec has no quantity with a distribution: nothing to apportion variance to")
    return names


def problem(spec: SweepSpec) -> dict:
    """SALib's problem of ``spec``'s random quantities: ``{"num_vars", "names", "bounds"}`` (module docstring)."""
    names = _check_spec(spec)
    bounds = []
    for name in names:
        dist = spec.sources.dists[name]
        if dist.kind == "uniform":
            bounds.append([float(dist.params[0]), float(dist.params[1])])
        elif dist.kind == "log_uniform":
            bounds.append([math.log(dist.params[0]), math.log(dist.params[1])])
        elif dist.kind == "integers":
            bounds.append([dist.params[0] - 0.5, dist.params[1] + 0.5])
        else:  # choice: an index
            bounds.append([0.0, float(len(dist.params))])
    return {"num_vars": len(names), "names": names, "bounds": bounds}


def draws_from_sample(spec: SweepSpec, X: np.ndarray) -> dict[str, np.ndarray]:
    """The rows of SALib's sample matrix ``X`` (columns in ``problem(spec)`` order) as values of the spec's
    random quantities, each inside its distribution's support and in its dtype (int64 or float64)."""
    names = _check_spec(spec)
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != len(names):
        raise ValueError(f"X must have one column per random quantity ({len(names)}: {names}), got {X.shape}")
    out = {}
    for name, x in zip(names, X.T, strict=True):
        dist = spec.sources.dists[name]
        if dist.kind == "choice":
            index = np.clip(np.floor(x), 0, len(dist.params) - 1).astype(np.int64)
            out[name] = np.asarray(dist.params, np.int64 if dist.integer else np.float64)[index]
        elif dist.kind == "integers":
            out[name] = np.clip(np.rint(x), *dist.params).astype(np.int64)
        else:
            lo, hi = dist.params
            real = np.exp(x) if dist.kind == "log_uniform" else x
            out[name] = np.clip(real, lo, np.nextafter(hi, lo))  # [lo, hi), as the sampler draws
    return out


def run_values(spec: SweepSpec, draws: dict[str, np.ndarray], *, devices=None, chunk_size=None) -> dict:
    """Every draw of ``draws`` (one column per random quantity of ``spec``, e.g. ``draws_from_sample``) through
    the sweep engine: the parameter and metric columns, as a sweep of the same draws would give them.

    The draws are numbered ``0 .. n - 1`` (their ``draw`` column and noise streams); ``devices`` and
    ``chunk_size`` as in ``run_sweep``, and, as there, neither changes a result.
    """
    names = _check_spec(spec)
    if sorted(draws) != sorted(names):
        raise ValueError(f"draws must give exactly the random quantities {names}, got {sorted(draws)}")
    draws = {
        n: np.asarray(draws[n], np.int64 if spec.sources.dists[n].integer else np.float64).reshape(-1) for n in names
    }
    n_draws = check_positive_int("the number of draws", _validate.common_length(draws, "quantities"))
    for name, v in draws.items():  # inside the spec's distributions, so every check the spec made holds
        dist = spec.sources.dists[name]
        lo, hi, _ = dist.bounds()
        inside = np.isin(v, dist.params) if dist.kind == "choice" else np.isfinite(v) & (v >= lo) & (v <= hi)
        if not np.all(inside):
            raise ValueError(f"draws[{name!r}] must lie in the spec's {dist.to_value()}, got {v[~inside][0].item()!r}")
    engine = _engine(spec, n_draws, devices, chunk_size)
    given = compiled_given(spec)
    parts = []
    for first in range(0, n_draws, engine.call_size):
        indices = np.arange(first, min(first + engine.call_size, n_draws))
        # Pad with copies of the last draw so that every call has the compiled shape.
        padded = np.concatenate([indices, np.full(engine.call_size - indices.size, indices[-1])])
        columns = {name: np.asarray(c) for name, c in given({n: draws[n][padded] for n in names}).items()}
        computed = engine.run_columns(columns, padded)
        parts.append({name: column[: indices.size] for name, column in computed.items()})
    return {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}


def _engine(spec: SweepSpec, n_draws: int, devices, chunk_size) -> Engine:
    """The engine ``run_values`` runs ``n_draws`` draws with."""
    devices_ = local_devices(devices)
    chunk_size = default_chunk_size(n_draws, len(devices_)) if chunk_size is None else chunk_size
    return Engine(spec, check_positive_int("chunk_size", chunk_size), devices_)


def check_resources(spec: SweepSpec, n: int, *, devices=None, chunk_size=None) -> None:
    """Refuse (``ValueError``, one line with the estimate, before anything runs) ``n`` base samples of ``spec``
    that this machine cannot hold: the ``n (D + 2)`` runs (``jaxdelay.study.resources.check_resources``, as a
    sweep of them in memory), the sample and its outputs, and SALib's bootstrap (``SALIB_ARRAYS``); or that are
    more than ``MAX_DRAWS`` runs (each run's draw index goes into its noise key as a uint32)."""
    names = _check_spec(spec)
    _check_n(n)
    n_runs = n * (len(names) + 2)
    if n_runs > MAX_DRAWS:
        raise ValueError(f"n = {n} gives n (D + 2) = {n_runs} runs of {len(names)} factors, more than {MAX_DRAWS}")
    engine = _engine(spec, n_runs, devices, chunk_size)
    extra = {
        "the sample and its outputs": n_runs * 8 * (2 * len(names) + 2) + n_runs * resources.row_bytes(spec),
        "SALib's bootstrap": int(SALIB_ARRAYS * n * RESAMPLES * 8),
    }
    resources.check_resources(spec, engine, n_runs, 1, extra=extra, task=f"the Sobol' sample of {n_runs} runs")


def spec_model(spec: SweepSpec, *, devices=None, chunk_size=None) -> Callable[[np.ndarray], dict[str, np.ndarray]]:
    """The model ``X -> {output: values}`` of ``spec`` for ``analyze``: SALib's rows as draws
    (``draws_from_sample``), run by the sweep engine (``run_values``), reduced to ``SPEC_OUTPUTS``."""
    _check_spec(spec)

    def model(X: np.ndarray) -> dict[str, np.ndarray]:
        columns = run_values(spec, draws_from_sample(spec, X), devices=devices, chunk_size=chunk_size)
        return {name: output(columns, spec) for name, (output, _) in SPEC_OUTPUTS.items()}

    return model


@dataclasses.dataclass(frozen=True)
class SobolResult:
    """Sobol' indices of each output with respect to each factor (``analyze``).

    Attributes:
        names: the factors, in ``problem`` order.
        n: SALib's base sample size; the model ran ``n_runs = n (len(names) + 2)`` times.
        seed: the seed of the sample (the bootstrap uses ``seed + 1``: SALib treats a seed of 0 as none).
        indices: ``{output: {"S1", "S1_conf", "ST", "ST_conf"}}``, arrays in factor order; a ``*_conf`` is the
            half-width of the bootstrap interval (``CONF_LEVEL``, ``RESAMPLES``; the normal approximation,
            as SALib computes it). An output that is the same at every run has no variance to apportion, and
            is in ``constant`` instead.
        constant: ``{output: its value}`` for those outputs.
        means: ``{output: mean over the runs}`` (for ``failure``, the failure rate, which is also the
            fraction of runs whose ``log10_settle`` is censored).
        outputs: ``{output: what it is}``.
        warnings: ``StudyWarning`` s about the indices (``jaxdelay.study.warnings.sobol_warnings``: a
            ``failure`` output with too few failures, or successes, for its indices to mean anything).
    """

    names: tuple[str, ...]
    n: int
    n_runs: int
    seed: int
    indices: dict
    constant: dict
    means: dict
    outputs: dict
    warnings: tuple[StudyWarning, ...] = ()

    def to_dict(self) -> dict:
        """A JSON-able dict (lists of floats)."""
        return {
            "names": list(self.names),
            "n": self.n,
            "n_runs": self.n_runs,
            "seed": self.seed,
            "resamples": RESAMPLES,
            "conf_level": CONF_LEVEL,
            "indices": {out: {k: [float(v) for v in s[k]] for k in s} for out, s in self.indices.items()},
            "constant": {k: float(v) for k, v in self.constant.items()},
            "means": {k: float(v) for k, v in self.means.items()},
            "outputs": dict(self.outputs),
            "warnings": [w._asdict() for w in self.warnings],
        }

    def table(self) -> str:
        """The indices as text, one block per output, one row per factor."""
        width = max(len(name) for name in self.names)
        lines = [
            f"Sobol' indices: n = {self.n} base samples, {self.n_runs} runs, seed {self.seed}; +- is the half-width "
            f"of the {100 * CONF_LEVEL:g}% bootstrap interval ({RESAMPLES} resamples)"
        ]
        for out, text in self.outputs.items():
            lines += ["", f"{out} ({text}): mean {self.means[out]:.4g}"]
            if out in self.constant:
                lines.append(f"  constant ({self.constant[out]:g}) at every run: no variance to apportion")
                continue
            s = self.indices[out]
            lines.append(f"  {'factor':<{width}}  {'S1':>16}  {'ST':>16}")
            for j, name in enumerate(self.names):
                lines.append(
                    f"  {name:<{width}}  {s['S1'][j]:>7.3f} +- {s['S1_conf'][j]:<5.3f}  "
                    f"{s['ST'][j]:>7.3f} +- {s['ST_conf'][j]:<5.3f}"
                )
        return "\n".join(lines)


def _check_n(n) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or n < 4 or n & (n - 1):
        raise ValueError(f"n must be a power of 2 >= 4 (the Sobol' sequence's balance needs one), got {n!r}")


def analyze(
    problem: dict,
    model: Callable[[np.ndarray], dict[str, np.ndarray]],
    n: int,
    *,
    seed: int = 0,
    outputs: dict[str, str] | None = None,
) -> SobolResult:
    """Sobol' first-order and total indices of each output of ``model`` over ``problem``'s factors.

    Args:
        problem: SALib's problem (``{"num_vars", "names", "bounds"}``), e.g. ``problem(spec)``.
        model: ``X (n_runs, D) -> {output: (n_runs,) values}``, e.g. ``spec_model(spec)``.
        n: base sample size, a power of 2 (the Sobol' sequence's balance needs one), ``>= 4``.
        seed: seed of the scrambled Sobol' sequence (and, plus one, of the bootstrap).
        outputs: ``{output: description}`` for the table (default: the output names).

    Returns:
        ``SobolResult``, with ``sobol_warnings`` of an output named ``failure``. Non-finite outputs are a
        ``ValueError`` (a model's outputs are data: it must classify failures, never return NaN).
    """
    _check_n(n)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a whole number >= 0, got {seed!r}")
    sample_sobol, analyze_sobol = _salib()
    problem = dict(problem)  # SALib writes a flag into it
    X = sample_sobol.sample(problem, n, calc_second_order=False, seed=seed)
    results = model(X)
    indices, constant, means = {}, {}, {}
    for out, y in results.items():
        y = np.asarray(y, dtype=np.float64)
        if y.shape != (X.shape[0],) or not np.all(np.isfinite(y)):
            raise ValueError(f"model output {out!r} must be {X.shape[0]} finite values, got shape {y.shape}")
        means[out] = float(y.mean())
        if np.ptp(y) == 0:
            constant[out] = float(y[0])
            continue
        S = analyze_sobol.analyze(
            problem, y, calc_second_order=False, num_resamples=RESAMPLES, conf_level=CONF_LEVEL, seed=seed + 1
        )
        indices[out] = {k: np.asarray(S[k], dtype=np.float64) for k in ("S1", "S1_conf", "ST", "ST_conf")}
    return SobolResult(
        names=tuple(problem["names"]),
        n=n,
        n_runs=int(X.shape[0]),
        seed=seed,
        indices=indices,
        constant=constant,
        means=means,
        outputs=outputs or {out: out for out in results},
        warnings=tuple(sobol_warnings(int(X.shape[0]), means["failure"])) if "failure" in means else (),
    )


def sobol(spec: SweepSpec, n: int = 1024, *, seed: int | None = None, devices=None, chunk_size=None) -> SobolResult:
    """Sobol' indices of ``SPEC_OUTPUTS`` with respect to every random quantity of ``spec`` (module docstring).

    ``n`` is SALib's base sample size (a power of 2; ``n (D + 2)`` runs of ``spec.n_steps`` steps for ``D``
    random quantities; the spec's ``n_draws`` is not used); ``seed`` defaults to the spec's. A spec with a
    ``[grid]`` or ``[sensitivity]``, or without a random quantity, and a sample this machine cannot hold
    (``check_resources``) are a ``ValueError``, before anything runs.
    """
    check_resources(spec, n, devices=devices, chunk_size=chunk_size)
    return analyze(
        problem(spec),
        spec_model(spec, devices=devices, chunk_size=chunk_size),
        n,
        seed=spec.seed if seed is None else seed,
        outputs={name: text for name, (_, text) in SPEC_OUTPUTS.items()},
    )
