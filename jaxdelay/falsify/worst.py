"""Worst-case search: gradient ascent through the closed-loop scan finds the plants that break the regulator.

``worst_case(spec, objective, budget)`` answers "what is the worst plant in my uncertainty box" (the question
of ``wcgain`` / ``robstab`` in MATLAB's Robust Control Toolbox) for a spec's region. It runs a random batch of
the spec's draws through the sweep engine, takes the ``n_starts`` worst as starting points and climbs the
objective from each by projected gradient ascent (optax's Adam, projected onto the box of the spec's supports),
all starts at once through the sweep's own kernel (``jaxdelay.loop.kernel.batch_metrics``) and its own input
path (``jaxdelay.study.engine.Engine.inputs``). Every plant it reports is re-run from its own single-draw spec
(``jaxdelay.falsify.shrink.fixed_spec``, which carries every setting of the spec) through the engine and,
where the plain-numpy oracle ``jaxdelay.reference.simulate`` runs that loop, through it too.

What runs. Every controller (``paper`` with its options ``projection``, ``rls``, ``project_theta0``;
``oracle``; ``fixed_delay_rls`` with any ``d_hat``; ``multi_model`` with ``forgetting`` and ``hysteresis``),
every ``theta0`` (the paper's, a vector, ``{ nominal = ... }``), the stresses ``u_max`` (saturation),
``drift`` and ``delay_change_step`` / ``d_after``, and ``[metrics]``' ``settle_tol`` and
``divergence_bound``, as the sweep runs them. Refused before anything runs, each a ``ValueError`` naming
the key: ``stress.noise_std`` (a noisy draw's objective belongs to its own noise stream, which the gradient
holds fixed and which no single-draw spec can reproduce: its draw 0 has another stream) and
``[[variants]]`` (one controller per draw; choose one with ``SweepSpec.variant_spec``); ``stress.jitter_lo``
/ ``jitter_hi`` and ``stress.disturbance_random`` are refused for the same reason as noise (their own random
streams). The delay ramp and the constant and sinusoidal disturbance run, their values held at each start's.
The ascent leaves V (24) and the rate columns out of its kernel (they rank nothing); the confirming re-runs
report them.

What is searched. Every real quantity the spec draws from a ``uniform`` or ``log_uniform`` range (``a``,
``b``, ``tau`` or ``delay_fraction``, or ``phi``, ``gamma1``, ``gamma2``; ``phi_min``, ``gamma_min``,
``P0``; the stresses ``u_max`` and ``drift``), within that range, in coordinates where the range is
``[0, 1]`` (log coordinates for ``log_uniform``), so one learning rate fits quantities of every scale.
Whole numbers (``d``, ``p``, ``k0``, ``delay_change_step``, ``d_after``), ``choice`` quantities and grid
axes are held at each start's value: the delay ``d`` stays whole, so a searched ``tau`` moves within
``[d T, (d + 1) T)`` (the sub-sample delay fraction of (5)) and the start's ``d`` is kept. The path from the
searched values to the kernel's inputs is the sampler's own (``jaxdelay.study.sampler.derived``: ZOH
sampling (5) of (4)), ``jaxdelay.loop.inputs.with_values`` (bitwise equal to the sweep's ``draw_inputs``)
and, for the stresses, the engine's ``StressParams`` with the searched ``a``, ``b``, ``tau``, ``u_max`` and
``drift`` put in (drift re-samples the plant from ``a``, ``b``, ``tau`` at every step).

x0 is not searched: every plant runs at the spec's magnitude. The regulator is not scale invariant, but
``(c x0, P0)`` runs exactly the loop of ``(x0, c^2 P0)`` scaled by ``c`` (``shrink.x0_scale``): what ``|x0|``
changes is ``P0 x0^2``, the adaptation gain measured against the signal. Searched within its range, ``x0``
went to the range's zero crossing (x0 = 4.5e-6 in one result), where ``P0 x0^2`` is a vanishing gain that
no ``P0`` the spec draws gives at the magnitude of its states. So a spec whose ``x0`` is a distribution is
searched with ``x0`` fixed at the end of its range of largest magnitude (``x0 = { uniform = [-2, 2] }``: -2),
the random batch included (each draw keeps its other values: every quantity has its own subkey); the
part of ``P0 x0^2`` the spec means to vary is searched through ``P0`` where ``P0`` is a range. The sign is
no loss: the loop is odd in ``x0`` (``-x0`` runs ``-x``, ``-u``, ``-eta`` and the same ``theta_hat`` bit for
bit, saturation, drift and a delay change included), so every metric is even in it. A fixed ``x0`` or an
``x0`` grid axis (each cell's own, chosen by hand) is run as given.

The objectives (``OBJECTIVES``), each ranked so that larger is worse:

* ``log_peak_ratio``: ``log(peak |x| / |x0|)``.
* ``final_abs_x``: ``|x|`` at the horizon; ascended as ``log |x|``, which has the same maximisers and a
  gradient of a usable scale over the 1e-70 to 1e12 that ``|x|`` spans.
* ``settle_step``: the settling step, a draw that does not settle (or diverges) counting as ``n_steps``.
  It is piecewise constant in every parameter, so its gradient is zero almost everywhere; the direction
  climbed is that of ``log(final |x| / |x0|)``: a loop whose state is larger at the horizon, relative to where
  it started, settles later or not at all.

What the gradient means. The metrics are piecewise smooth in the searched values: the peak is a maximum over
steps, L of (19) and (21) clips components and (22) resets psi_hat when all are non-positive, and a draw's
metrics freeze at its divergence step. ``jax.grad`` returns the derivative of the piece the trajectory lies
on: where L clips a component, the clipped value (``phi_min``, 0, ``gamma_min / (p + 2)``) does not depend
on the estimate, so no derivative flows through that component at that step, while it does flow into
``phi_min`` and ``gamma_min``. The other controllers and the stresses are piecewise smooth the same way:
``fixed_delay_rls``' and ``multi_model``'s guards are such clips; a saturated step's input is ``u_max``,
whose derivative flows into ``u_max`` and not into the commanded input; ``multi_model``'s choice of model
(an argmin with hysteresis) is a piecewise-constant index, so its gradient is that of the loop with the
switching sequence held; the oracle is smooth. The jumps of the objective where (22) or a guard switches on
or off, where another model is chosen, or where another step becomes the peak, are invisible to it; Adam's
bounded steps cross them, and each start keeps the best point it visited. Between such switches the
gradient equals central finite differences (tests/test_worst.py). A start whose draw has diverged is a
failure already: it is not moved further (its gradient past the divergence step would be the derivative of
an overflow).

Reverse mode, with ``jax.checkpoint`` on the scan body: the gradient keeps one carry per step, not every
intermediate of every step. ``projection = "metric"`` solves its projection with a ``lax.while_loop``, which
reverse mode cannot differentiate: there the gradient is computed in forward mode instead, one
Jacobian-vector product per searched quantity (the same derivative, at about ``1 + m`` forward runs for
``m`` searched quantities; tests/test_worst.py checks both modes agree on the paper's L).

Confirmation. ``jaxdelay.reference.simulate`` is an independent loop of the paper's regulator, with every
option it has (``projection``, ``rls``, ``project_theta0``; ``theta0`` as a vector or ``nominal = (a, b, T)``),
and without stresses. For such a spec a plant is ``confirmed`` when the engine's re-run of its single-draw
spec and the reference agree (``confirmed_by = ("engine", "reference")``). No independent loop exists for the
other controllers or for a stress, and confirming them through the reference would run another loop: there
the reference is not run (``reference_value`` and ``reference`` are None) and ``confirmed`` means that the
engine's re-run of the single-draw spec agrees with the search's own evaluation (``confirmed_by =
("engine",)``): the reproducing spec reproduces the plant, through the same equations compiled twice. The
report says which. Agreement is the same outcome class and, unless both failed, the objective within
``CONFIRM_RTOL`` (a settling step exactly).

Budget. ``budget`` counts closed-loop simulations: each draw of the random batch is one, and each evaluation
of a start with its gradient is one (a gradient costs a few forward runs in time: ``benchmarks/worst_case.py``
measures it). The confirming re-runs are not counted.

``WorstCaseResult.save(out_dir)`` writes the worst plant's single-draw spec (``worst.toml``) and every plant
found with the search's account (``worst.json``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdelay import reference
from jaxdelay.falsify.shrink import fixed_names, fixed_spec, plant_names, sample_region
from jaxdelay.loop import kernel, metrics
from jaxdelay.loop.accumulate import CONVERGED, DIVERGED, MetricSettings
from jaxdelay.loop.inputs import with_values
from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.model.config import NominalTheta0
from jaxdelay.options import CONTROLLER_OPTIONS
from jaxdelay.study.columns import censored_values
from jaxdelay.study.engine import Engine, outcome_class
from jaxdelay.study.results import write_atomic
from jaxdelay.study.sampler import derived
from jaxdelay.study.spec import SweepSpec
from jaxdelay.study.sweep import run_sweep

__all__ = [
    "CONFIRM_RTOL",
    "OBJECTIVES",
    "SEARCHED",
    "WorstCaseResult",
    "WorstPlant",
    "objective_gradient",
    "objective_scores",
    "reference_metrics",
    "worst_case",
]

#: The real quantities the search moves when the spec draws them from a ``uniform`` or ``log_uniform`` range
#: (not ``x0``: module docstring).
SEARCHED = (
    *("a", "b", "tau", "delay_fraction", "phi", "gamma1", "gamma2"),
    *("phi_min", "gamma_min", "P0"),
    *("u_max", "drift"),
)

#: The objectives: the column each ranks by and what it means (module docstring).
OBJECTIVES = {
    "log_peak_ratio": "log(peak |x| / |x0|)",
    "final_abs_x": "|x| at the horizon",
    "settle_step": "the settling step (not settled or diverged: n_steps)",
}

#: How close the engine's re-run and the reference must agree to confirm a plant: the same outcome class and,
#: unless both failed, the objective to this relative difference (a settling step exactly). The kernel agrees
#: with the reference to 1e-10 where the reference agrees with itself under one-ulp nudges; past a large
#: transient a one-ulp change moves trajectories by 1e-6 relative within 100 steps (README, "Precision").
CONFIRM_RTOL = 1e-6

# A delay fraction this close to 1 would make zoh's floor (which snaps a quotient within a few ulps of a
# whole number onto it) take the next whole delay: the search keeps d, so it stays this far below.
_HOLD_MARGIN = 1e-9
# The columns the kernel's inputs are built from (``draw_inputs``, ``with_values``), besides the plant's own.
_INPUT_COLUMNS = ("phi", "gamma1", "gamma2", "d", "x0", "p", "phi_min", "gamma_min", "P0", "k0")
# The StressParams fields that are values of the searched plant or stress (the rest are whole numbers, held).
_STRESS_VALUES = ("u_max", "drift", "a", "b", "tau")
# log of zero guards: below the smallest normal float the log's argument is clipped (zero gradient there).
_TINY = float(np.finfo(np.float64).tiny)
# The files ``WorstCaseResult.save`` writes, and the temporaries a killed save of them leaves
# (``jaxdelay.study.results.temporary_path``).
_SAVED = ("worst.toml", "worst.json")
_SAVED_TEMPORARY = re.compile(r"\.worst\.(toml|json)\.[0-9a-f]{12}\.tmp")


def objective_scores(objective: str, columns: Mapping, n_steps: int) -> np.ndarray:
    """The objective of each draw, larger is worse, from its metric columns (``peak_ratio``, ``final_abs_x``,
    ``settle_step``): ``log(peak_ratio)``, ``final_abs_x``, or ``settle_step`` with -1 (not settled) as
    ``n_steps``, as the columns' declaration reads it (``jaxdelay.study.columns.censored_values``)."""
    if objective == "log_peak_ratio":
        with np.errstate(divide="ignore"):
            return np.log(np.asarray(columns["peak_ratio"], np.float64))
    if objective == "final_abs_x":
        return np.asarray(columns["final_abs_x"], np.float64)
    return censored_values(columns, "settle_step", n_steps=n_steps)[0]


def _ascent(objective: str, out: Mapping, x0):
    """The smooth quantity climbed for ``objective`` (traced; one value per draw)."""
    if objective == "log_peak_ratio":
        return jnp.log(jnp.maximum(out["peak_ratio"], _TINY))
    log_final = jnp.log(jnp.maximum(out["final_abs_x"], _TINY))
    if objective == "final_abs_x":
        return log_final
    return log_final - jnp.log(jnp.maximum(jnp.abs(x0), _TINY))


def reference_metrics(
    run: Mapping, x0: float, n_steps: int, settle_tol: float | None, divergence_bound: float, settle_abs=None
) -> dict:
    """``peak_ratio``, ``final_abs_x``, ``settle_step`` and ``outcome`` of a ``jaxdelay.reference.simulate`` run,
    by the sweep's rules (README, "Per-draw columns"): the draw diverges at the first step whose ``x`` passes the
    bound or whose ``x``, ``u`` or ``theta_hat`` is not finite, and its metrics stop there (a finite ``x`` at that
    step still counts for peak and final)."""
    x = np.asarray(run["x"], np.float64)
    finite = np.isfinite(x) & np.isfinite(run["u"]) & np.all(np.isfinite(run["theta_hat"]), axis=1)
    with np.errstate(invalid="ignore"):
        bad = ~finite | (np.abs(x) > divergence_bound)
    if bad.any():
        K = int(np.argmax(bad))
        shown = np.abs(x[: K + 1] if np.isfinite(x[K]) else x[:K])
        outcome = "diverged" if finite[K] else "non_finite"
        settle = -1
    else:
        shown = np.abs(x)
        settle = int(metrics.settle_step(x, settle_tol, settle_abs))
        outcome = "converged" if settle >= 0 else "not_settled"
    peak = shown.max(initial=0.0)
    return {
        "peak_ratio": peak / abs(x0) if x0 != 0 else 0.0,
        "final_abs_x": shown[-1] if shown.size else 0.0,
        "settle_step": settle,
        "outcome": OUTCOMES.index(outcome),
    }


def _agree(objective: str, one: tuple, other: tuple) -> bool:
    """Whether two evaluations ``(objective value, outcome code)`` of one plant agree: the same outcome class
    and, unless both failed, the objective within ``CONFIRM_RTOL`` (a settling step exactly)."""
    (value, outcome), (value_other, outcome_other) = one, other
    if outcome_class(outcome) != outcome_class(outcome_other):
        return False
    if outcome_class(outcome) == outcome_class(DIVERGED):
        return True
    if objective == "settle_step":
        return value == value_other
    return abs(value - value_other) <= CONFIRM_RTOL * max(abs(value), abs(value_other))


@dataclasses.dataclass(frozen=True)
class WorstPlant:
    """One plant the search found (the best point one start visited), confirmed by re-runs (module docstring,
    "Confirmation").

    Attributes:
        parameters: its values (``jaxdelay.falsify.shrink.fixed_names``): the spec's plant form, ``x0``,
            ``p, phi_min, gamma_min, P0, k0`` and the spec's ``[stress]`` quantities.
        spec: the single-draw ``SweepSpec`` that reproduces it (``toml`` is its text).
        value: the objective as the search evaluated it.
        engine_value: the objective of ``spec`` run through the sweep engine; ``engine`` its metric row.
        reference_value: the objective of the same plant run through ``jaxdelay.reference.simulate`` with the
            same options; ``reference`` its metrics (``reference_metrics``). Both None where the reference does
            not run this loop (another controller, a stress).
        confirmed: the re-runs agree (``CONFIRM_RTOL``): the engine's with the reference's, or, where there is no
            reference, with the search's own evaluation.
        confirmed_by: ``("engine", "reference")`` or ``("engine",)``: what ``confirmed`` rests on.
        start_draw, start_value: the random draw it started from and that draw's objective.
    """

    parameters: dict
    spec: SweepSpec
    value: float
    engine_value: float
    reference_value: float | None
    engine: dict
    reference: dict | None
    confirmed: bool
    confirmed_by: tuple
    start_draw: int
    start_value: float

    @property
    def outcome(self) -> str:
        """The engine re-run's outcome name."""
        return OUTCOMES[int(self.engine["outcome"])]

    @property
    def failed(self) -> bool:
        """Whether the engine re-run did not converge."""
        return int(self.engine["outcome"]) != CONVERGED

    @property
    def toml(self) -> str:
        """``spec`` as TOML text (``SweepSpec.to_toml``)."""
        return self.spec.to_toml()

    def record(self) -> dict:
        """What ``worst.json`` holds of this plant (``WorstCaseResult.save``), before non-finite floats are
        written as strings."""
        return {
            "parameters": self.parameters,
            "value": self.value,
            "engine_value": self.engine_value,
            "reference_value": self.reference_value,
            "outcome": self.outcome,
            "reference_outcome": None if self.reference is None else OUTCOMES[int(self.reference["outcome"])],
            "confirmed": self.confirmed,
            "confirmed_by": list(self.confirmed_by),
            "start_draw": self.start_draw,
            "start_value": self.start_value,
            "engine": self.engine,
            "reference": self.reference,
            "toml": self.toml,
        }


@dataclasses.dataclass(frozen=True)
class WorstCaseResult:
    """What ``worst_case`` found.

    Attributes:
        objective: the objective's name (``OBJECTIVES``).
        plants: the best point of each start, worst first (by the engine's re-run), each a ``WorstPlant``.
        searched: the quantities the ascent moved (the rest were held at each start's value).
        x0: the initial state every plant ran at (module docstring: the spec's ``x0`` at its magnitude), or None
            where ``x0`` is a grid axis (each cell's own).
        budget, simulations: the simulations allowed and spent (random batch plus start evaluations).
        n_random, n_starts, n_iterations: the random batch, the starts, the ascent steps of each.
        random_best: the worst objective of the random batch; ``random_failures`` how many of it failed.
        first_failure_at: simulations spent when the first failing plant (random or searched) was evaluated,
            or None.
        history: the worst objective found so far after the random batch and after each ascent step.
    """

    objective: str
    plants: tuple
    searched: tuple
    x0: float | None
    budget: int
    simulations: int
    n_random: int
    n_starts: int
    n_iterations: int
    random_best: float
    random_failures: int
    first_failure_at: int | None
    history: np.ndarray

    @property
    def worst(self) -> WorstPlant:
        return self.plants[0]

    def report(self) -> str:
        """A human-readable account: the search, and each plant with its confirming re-runs."""
        lines = [
            f"worst {self.objective} ({OBJECTIVES[self.objective]}) over {self.simulations} simulations: "
            f"{self.n_random} random draws ({self.random_failures} failed, worst {self.random_best:.6g}), then "
            f"{self.n_starts} starts x {self.n_iterations} ascent steps on {', '.join(self.searched) or 'nothing'}",
            ("x0 as each grid cell gives it" if self.x0 is None else f"x0 = {self.x0!r} for every plant")
            + " (x0 is not searched: a smaller |x0| acts as a smaller P0)",
            "first failing plant after "
            + (f"{self.first_failure_at} simulations" if self.first_failure_at is not None else "none found"),
        ]
        for rank, plant in enumerate(self.plants, 1):
            if plant.reference_value is None:
                values = f"{plant.engine_value:.6g} (engine), {plant.value:.6g} (search)"
                check = (
                    "confirmed by the engine alone (no reference runs this controller or stress)"
                    if plant.confirmed
                    else "NOT confirmed: its spec's engine run and the search disagree (rounding-sensitive)"
                )
            else:
                values = (
                    f"{plant.engine_value:.6g} (engine), {plant.reference_value:.6g} (reference), "
                    f"{plant.value:.6g} (search)"
                )
                check = (
                    "confirmed by the engine and the reference"
                    if plant.confirmed
                    else "NOT confirmed: engine and reference disagree (rounding-sensitive)"
                )
            lines.append(
                f"#{rank}: {self.objective} = {values}; {plant.outcome}; {check}; "
                f"from draw {plant.start_draw} at {plant.start_value:.6g}"
            )
            lines.append("  " + ", ".join(f"{k} = {v!r}" for k, v in plant.parameters.items()))
        lines.append("reproduce the worst with this spec:")
        lines.extend(("  " + line).rstrip() for line in self.worst.toml.splitlines())
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.report()

    def save(self, out_dir) -> list[Path]:
        """Write ``worst.toml`` and ``worst.json`` into ``out_dir`` (created if missing).

        ``worst.toml`` is the worst plant's single-draw spec (``WorstPlant.toml``): ``SweepSpec.from_toml`` of
        it sweeps that plant. ``worst.json`` holds the search (objective, budget, simulations, random batch,
        starts, ascent steps, searched quantities, x0, history) and every plant found, worst first
        (``WorstPlant.record``: parameters, the search's, engine's and reference's values and metrics, outcome,
        confirmation, start draw, reproducing TOML). JSON has no NaN or infinity: a float that is not finite
        is written as the string ``"nan"``, ``"inf"`` or ``"-inf"``; None (no reference, no failure) as null.

        Each file is written under a temporary name beside it and renamed into place, so a reader finds the
        old file or the new one, never a part. An ``out_dir`` that holds anything else (besides the
        temporaries a killed save left, which are removed) is refused before anything is written: the
        files there are not this method's to replace.

        Returns:
            The paths written: ``[out_dir / "worst.toml", out_dir / "worst.json"]``.

        Raises:
            ValueError: ``out_dir`` is not a directory, or holds other files (naming the first).
        """
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise ValueError(f"out_dir {out} exists and is not a directory")
        if out.is_dir():
            for entry in sorted(out.iterdir()):
                if entry.name not in _SAVED and not _SAVED_TEMPORARY.fullmatch(entry.name):
                    raise ValueError(
                        f"out_dir {out} holds {entry}, which WorstCaseResult.save did not write; choose an empty "
                        "or new directory"
                    )
        out.mkdir(parents=True, exist_ok=True)
        for entry in out.iterdir():
            if _SAVED_TEMPORARY.fullmatch(entry.name):
                entry.unlink()
        record = {
            "objective": self.objective,
            "objective_meaning": OBJECTIVES[self.objective],
            "non_finite": 'a float that is not finite is written as the string "nan", "inf" or "-inf"',
            "budget": self.budget,
            "simulations": self.simulations,
            "n_random": self.n_random,
            "n_starts": self.n_starts,
            "n_iterations": self.n_iterations,
            "searched": list(self.searched),
            "x0": self.x0,
            "random_best": self.random_best,
            "random_failures": self.random_failures,
            "first_failure_at": self.first_failure_at,
            "history": self.history,
            "plants": [plant.record() for plant in self.plants],
        }
        paths = [out / name for name in _SAVED]
        write_atomic(paths[0], lambda f: f.write(self.worst.toml.encode()))
        text = json.dumps(_json_safe(record), indent=1, allow_nan=False) + "\n"
        write_atomic(paths[1], lambda f: f.write(text.encode()))
        return paths


def _json_safe(value):
    """``value`` with numpy scalars and arrays as Python values, tuples as lists and non-finite floats as the
    strings ``"nan"``, ``"inf"``, ``"-inf"``."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


class _Box(NamedTuple):
    """Per-start bounds of the searched quantities, shape ``(K, m)``, and which are log coordinates (static)."""

    lo: np.ndarray
    hi: np.ndarray
    log: tuple = ()


def _searched(spec: SweepSpec) -> tuple[str, ...]:
    dists = spec.sources.dists
    return tuple(n for n in SEARCHED if n in dists and dists[n].kind in ("uniform", "log_uniform"))


def _box(spec: SweepSpec, names, columns) -> _Box:
    """The box of each start: the spec's range of each quantity (its excluded upper end stepped inside, as the
    sampler does), a searched ``tau`` or ``delay_fraction`` also inside the start's whole delay ``d``."""
    n_starts = len(columns["x0"])
    lo, hi = np.empty((n_starts, len(names))), np.empty((n_starts, len(names)))
    for j, name in enumerate(names):
        low, high = spec.sources.dists[name].params
        lo[:, j], hi[:, j] = low, np.nextafter(high, low)
        if name == "tau":
            d = columns["d"].astype(np.float64)
            lo[:, j] = np.maximum(lo[:, j], d * spec.T)
            hi[:, j] = np.minimum(hi[:, j], (d + 1.0 - _HOLD_MARGIN) * spec.T)
        elif name == "delay_fraction":
            hi[:, j] = np.minimum(hi[:, j], 1.0 - _HOLD_MARGIN)
    return _Box(lo, hi, tuple(spec.sources.dists[n].kind == "log_uniform" for n in names))


def _decode(z, lo, hi, log: tuple):
    """Values from unit coordinates ``z`` (traced; the inverse of ``_encode``), inside the box ``[lo, hi]``."""
    linear = lo + z * (hi - lo)
    if any(log):
        logarithmic = jnp.asarray(log)
        # The log branch of a linear range (whose lo may be <= 0) would be NaN, and the derivative of the where
        # below multiplies the unselected branch's by zero: 0 * NaN poisoned every gradient, so no start moved.
        lo_log, hi_log = jnp.where(logarithmic, lo, 1.0), jnp.where(logarithmic, hi, 1.0)
        logged = jnp.exp(jnp.log(lo_log) + z * (jnp.log(hi_log) - jnp.log(lo_log)))
        linear = jnp.where(logarithmic, logged, linear)
    return jnp.clip(linear, lo, hi)


def _encode(values: np.ndarray, box: _Box) -> np.ndarray:
    """Unit coordinates of ``values`` (shape ``(K, m)``) in the box."""
    log = np.asarray(box.log, bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = np.where(log, np.log(box.lo), box.lo)
        span = np.where(log, np.log(box.hi), box.hi) - lo
        z = (np.where(log, np.log(values), values) - lo) / np.where(span > 0, span, 1.0)
    return np.clip(z, 0.0, 1.0)


class _Problem(NamedTuple):
    """The static description of one search: hashable, so its compiled functions are cached."""

    objective: str
    names: tuple
    log: tuple
    form: str
    T: float
    n_steps: int
    history_length: int
    settings: MetricSettings
    scenario: object
    forward: bool
    checkpoint: bool


class _Setup(NamedTuple):
    """One search's static problem and its per-start arrays: held values, the kernel inputs' structure
    ``(DrawParams, Start, StressParams or None)``."""

    problem: _Problem
    held: dict
    structure: tuple


def _setup(spec: SweepSpec, objective: str, columns: Mapping, box_log: tuple, checkpoint: bool) -> _Setup:
    """The problem and the held inputs for the draws ``columns`` (one row per start, any draws of ``spec``)."""
    held_names = {*plant_names(spec), *_INPUT_COLUMNS}
    problem = _Problem(
        objective=objective,
        names=_searched(spec),
        log=box_log,
        form=spec.form,
        T=spec.T,
        n_steps=spec.n_steps,
        history_length=spec.history_length,
        # Neither the rate columns nor V (24) rank anything here; the re-runs report them.
        settings=MetricSettings(spec.settle_tol, spec.divergence_bound, rates=False, settle_abs=spec.settle_abs),
        scenario=spec.scenario.replace(lyapunov=False),
        forward=spec.options.projection == "metric",
        checkpoint=bool(checkpoint),
    )
    held = {k: jnp.asarray(v) for k, v in columns.items() if k in held_names}
    # The sweep's own input path (padded length, theta0, fixed_delay_rls' d_hat, the stresses); the draw
    # indices only number noise streams, which the search refuses.
    engine = Engine(spec, 1, jax.local_devices()[:1])
    indices = columns.get("draw", np.arange(len(columns["x0"])))
    structure = engine.inputs(columns, indices, spec.scenario)
    return _Setup(problem, held, structure)


def _evaluate(problem: _Problem, values, held: dict, structure):
    """The climbed quantity of every draw at the searched ``values`` (shape ``(K, m)``) and what to keep:
    ``(ascent (K,), (metrics, columns))``."""
    v = dict(held)
    v.update({name: values[:, j] for j, name in enumerate(problem.names)})
    columns = derived(v, form=problem.form, T=problem.T)
    params, start, stress = structure
    params, start = with_values(params, start, columns)
    if stress is not None:  # drift re-samples the plant from a, b, tau at every step: the searched ones
        stress = stress._replace(**{name: columns[name] for name in _STRESS_VALUES if name in columns})
    out = kernel.batch_metrics(
        params,
        start,
        stress,
        n_steps=problem.n_steps,
        history_length=problem.history_length,
        settings=problem.settings,
        scenario=problem.scenario,
        checkpoint=problem.checkpoint,
    )
    kept = {name: out[name] for name in ("peak_ratio", "final_abs_x", "settle_step", "outcome")}
    return _ascent(problem.objective, out, start.x0), (kept, {name: columns[name] for name in problem.names})


def _value_and_gradient(forward: bool, f, x):
    """``(f(x)[0], d f(x)[0]_k / d x_k, f(x)[1])`` for ``f: (K, m) -> ((K,), aux)`` whose row k depends on ``x[k]``
    alone: reverse mode, or forward mode (one Jacobian-vector product per column, for every row at once)."""
    if not forward:

        def total(x):
            value, aux = f(x)
            return value.sum(), (value, aux)  # the rows are independent: d(sum)/dx_k is row k's gradient

        (_, (value, aux)), grad = jax.value_and_grad(total, has_aux=True)(x)
        return value, grad, aux
    value, aux = f(x)
    basis = jnp.broadcast_to(jnp.eye(x.shape[1])[:, None, :], (x.shape[1], *x.shape))
    tangents = jax.vmap(lambda t: jax.jvp(lambda w: f(w)[0], (x,), (t,))[1])(basis)
    return value, tangents.T, aux


@functools.lru_cache(maxsize=16)
def _compiled_gradient(problem: _Problem):
    """The climbed quantity and its gradient in the searched values themselves, compiled once per problem."""

    def gradient(values, held, structure):
        value, grad, _ = _value_and_gradient(
            problem.forward, partial(_evaluate, problem, held=held, structure=structure), values
        )
        return value, grad

    return jax.jit(gradient)


def _optax():
    """The optax module, or an ImportError that says where it comes from (it is not a jaxdelay dependency)."""
    try:
        import optax
    except ImportError as err:  # pragma: no cover - exercised only without the search extra
        raise ImportError(
            "jaxdelay.worst_case needs optax, which is not a jaxdelay dependency: install the search extra, "
            "`pip install 'jaxdelay[search]'` (the rest of jaxdelay works without it)"
        ) from err
    return optax


@functools.lru_cache(maxsize=16)
def _compiled_step(problem: _Problem, learning_rate: float):
    """One ascent step of every start, compiled once per problem: evaluate, differentiate, move and project."""
    optax = _optax()
    optimizer = optax.adam(learning_rate)

    def step(z, opt_state, bounds, held, structure):
        def f(z):
            return _evaluate(problem, _decode(z, *bounds, problem.log), held, structure)

        _, grad, (kept, columns) = _value_and_gradient(problem.forward, f, z)
        moving = (kept["outcome"] < DIVERGED)[:, None] & jnp.all(jnp.isfinite(grad), axis=1, keepdims=True)
        updates, opt_state = optimizer.update(jnp.where(moving, -grad, 0.0), opt_state, z)  # optax minimises -J
        z_next = optax.projections.projection_box(optax.apply_updates(z, jnp.where(moving, updates, 0.0)), 0.0, 1.0)
        return z_next, opt_state, kept, columns

    return optimizer, jax.jit(step)


def objective_gradient(
    spec: SweepSpec, objective: str, columns: Mapping, *, forward: bool | None = None, checkpoint: bool = True
):
    """The quantity ``worst_case`` climbs for ``objective`` at draws of ``spec``, and its gradient in every
    searched quantity (``SEARCHED`` drawn from a range), through the sweep's kernel.

    Args:
        spec: the region (its form, horizon, regulator options and which quantities are searched).
        objective: a name of ``OBJECTIVES``; the climbed quantity is ``log(peak_ratio)``, ``log(final_abs_x)``
            or ``log(final_abs_x / |x0|)`` (``settle_step``).
        columns: per-draw columns as ``spec.sample`` or a sweep's results give them (one row per point).
        forward: forward mode instead of reverse; default forward only with ``projection = "metric"``.
        checkpoint: ``jax.checkpoint`` on the scan body.

    Returns:
        ``(value, gradient)``: numpy arrays of shape ``(K,)`` and a dict ``name -> (K,)`` of derivatives.
        ``tau`` (or ``delay_fraction``) moves within its whole delay ``d``, so its derivative is the one
        with ``d`` held.
    """
    _check_objective(spec, objective)
    columns = {k: np.atleast_1d(np.asarray(v)) for k, v in columns.items()}
    setup = _setup(spec, objective, columns, (), checkpoint)
    problem = setup.problem if forward is None else setup.problem._replace(forward=bool(forward))
    if not problem.names:
        raise ValueError(_NOTHING_TO_SEARCH)
    if not problem.forward and spec.options.projection == "metric":
        raise ValueError(
            "forward=False with projection = 'metric': its lax.while_loop has no reverse-mode derivative; use "
            "forward mode (forward=None or True)"
        )
    values = jnp.asarray(np.stack([columns[n].astype(np.float64) for n in problem.names], axis=1))
    value, grad = jax.device_get(_compiled_gradient(problem)(values, setup.held, setup.structure))
    return value, {name: grad[:, j] for j, name in enumerate(problem.names)}


_NOTHING_TO_SEARCH = (
    "nothing to search: the spec draws none of " + ", ".join(SEARCHED) + " from a uniform or log_uniform range "
    "(whole numbers, choices and grid axes are held; x0 runs at the spec's magnitude)"
)


def _check_objective(spec, objective) -> None:
    if not isinstance(spec, SweepSpec):
        raise ValueError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    spec.refuse_variants("the worst-case search")
    if spec.plant_model != "first_order":
        raise ValueError(
            f"plant.model = {spec.plant_model!r}: the worst-case search differentiates the first-order plant's "
            "sampling (5); search a first-order plant, or run falsify on this one"
        )
    if not spec.scenario.control.differentiable:
        raise ValueError(
            f"controller {spec.scenario.controller!r} declares differentiable=False: the worst-case search ascends "
            "gradients through the loop; run falsify on it instead"
        )
    if spec.scenario.noise:
        raise ValueError(
            "stress.noise_std: worst_case searches deterministic loops; with measurement noise a plant's objective "
            "belongs to its draw's noise stream, which the gradient holds fixed and no single-draw spec reproduces "
            "(its draw 0 has another); remove noise_std from [stress] (falsify runs noisy draws)"
        )
    for name, what in (("jitter_lo", "each packet's delay"), ("disturbance_random", "the random disturbance")):
        if name in spec.sources:
            raise ValueError(
                f"stress.{name}: worst_case searches deterministic loops; {what} is drawn from the draw's own random "
                f"stream, which the gradient holds fixed and no single-draw spec reproduces; remove {name} from "
                "[stress] (falsify runs such draws)"
            )


def _check_args(spec, objective, budget, n_starts, n_random, learning_rate) -> int:
    _check_objective(spec, objective)
    for name, value, low in (("n_starts", n_starts, 1), ("budget", budget, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name} must be a whole number >= {low}, got {value!r}")
    if n_random is None:
        n_random = max(int(n_starts), int(budget) // 2)
    elif isinstance(n_random, bool) or not isinstance(n_random, (int, np.integer)) or n_random < n_starts:
        raise ValueError(f"n_random must be a whole number >= n_starts = {n_starts}, got {n_random!r}")
    if budget < n_random + n_starts:
        raise ValueError(
            f"budget must be at least n_random + n_starts = {n_random + n_starts} (the random batch and one ascent "
            f"step of every start), got {budget}"
        )
    if isinstance(learning_rate, bool) or not (
        isinstance(learning_rate, (int, float)) and math.isfinite(learning_rate) and learning_rate > 0
    ):
        raise ValueError(f"learning_rate must be a finite number > 0, got {learning_rate!r}")
    if not _searched(spec):
        raise ValueError(_NOTHING_TO_SEARCH)
    return int(n_random)


def _region(spec: SweepSpec) -> SweepSpec:
    """The spec the search runs: ``x0`` drawn from a distribution fixed at the end of its range of largest
    magnitude (module docstring; every other quantity keeps its draws, each from its own subkey), and no
    ``[sensitivity]`` (its re-runs rank nothing and would compile another kernel)."""
    mapping = spec.to_dict()
    mapping.pop("sensitivity", None)
    if "x0" in spec.sources.dists and spec.sources.dists["x0"].random:
        low, high = spec.sources.smallest("x0"), spec.sources.largest("x0")
        mapping["x0"] = low if abs(low) >= abs(high) else high
    return SweepSpec.from_dict(mapping)


def worst_case(
    spec: SweepSpec,
    objective: str = "log_peak_ratio",
    budget: int = 2000,
    *,
    n_starts: int = 16,
    n_random: int | None = None,
    learning_rate: float = 0.05,
    n_report: int = 5,
    devices: int = 1,
    checkpoint: bool = True,
    progress=None,
) -> WorstCaseResult:
    """Search a spec's region for the plants with the worst ``objective`` by multi-start gradient ascent.

    Args:
        spec: the uncertainty box: any controller and its options, any ``theta0``, the stresses but
            ``noise_std`` (module docstring, "What runs"); ``x0`` runs at its magnitude ("x0 is not searched").
        objective: ``"log_peak_ratio"``, ``"final_abs_x"`` or ``"settle_step"`` (``OBJECTIVES``; module
            docstring).
        budget: simulations in all: ``n_random`` random draws, then ``(budget - n_random) // n_starts`` ascent
            steps of every start (each step one simulation per start).
        n_starts: how many of the worst random draws to climb from.
        n_random: the random batch (the spec's first draws, or replicates of each grid cell, with ``x0`` at
            its magnitude); default half the budget, at least ``n_starts``.
        learning_rate: Adam's step in unit coordinates of each searched range.
        n_report: how many plants (the best point of each of the best starts, duplicates dropped) to re-run,
            confirm and return.
        devices: local JAX devices for the random batch and the confirming engine runs.
        checkpoint: ``jax.checkpoint`` on the scan body (memory of one carry per step); off, the gradient keeps
            every step's intermediates (faster, more memory).
        progress: called as ``progress(iteration, n_iterations, worst_so_far)`` after each ascent step.

    Returns:
        A ``WorstCaseResult``: the plants worst first, each with a reproducing spec, the engine's value of the
        objective and the reference's where the reference runs that loop (module docstring, "Confirmation").

    Raises:
        ValueError: a bad argument, ``stress.noise_std``, ``[[variants]]``, nothing to search, or a budget too
            small for one step of every start, before anything runs.
    """
    n_random = _check_args(spec, objective, budget, n_starts, n_random, learning_rate)
    _optax()  # before anything runs
    region = _region(spec)
    batch = run_sweep(sample_region(region, n_random, "n_random"), None, devices=devices, progress=False)
    columns = batch.columns
    n_random = len(batch)  # a grid rounds it down to whole replicates of every cell
    n_iterations = (budget - n_random) // n_starts
    random_scores = objective_scores(objective, columns, region.n_steps)
    failed = columns["outcome"] != CONVERGED
    first_failure_at = int(np.argmax(failed)) + 1 if failed.any() else None
    starts = np.argsort(-random_scores, kind="stable")[:n_starts]
    start_columns = {k: np.asarray(v)[starts] for k, v in columns.items()}
    n_starts = len(starts)

    names = _searched(region)
    box = _box(region, names, start_columns)
    setup = _setup(region, objective, start_columns, box.log, checkpoint)
    optimizer, step = _compiled_step(setup.problem, float(learning_rate))
    z = jnp.asarray(_encode(np.stack([start_columns[n] for n in names], axis=1), box))
    opt_state = optimizer.init(z)
    bounds = (jnp.asarray(box.lo), jnp.asarray(box.hi))
    best = random_scores[starts].copy()
    best_outcome = start_columns["outcome"].copy()
    best_values = {n: start_columns[n].astype(np.float64) for n in names}
    history = [float(random_scores.max())]
    spent = n_random
    for iteration in range(n_iterations):
        z, opt_state, kept, values = step(z, opt_state, bounds, setup.held, setup.structure)
        kept, values = jax.device_get((kept, values))
        scores = objective_scores(objective, kept, region.n_steps)
        if first_failure_at is None and np.any(kept["outcome"] != CONVERGED):
            first_failure_at = spent + int(np.argmax(kept["outcome"] != CONVERGED)) + 1
        spent += n_starts
        better = scores > best
        best = np.where(better, scores, best)
        best_outcome = np.where(better, kept["outcome"], best_outcome)
        for name in names:
            best_values[name] = np.where(better, values[name], best_values[name])
        history.append(max(history[-1], float(best.max())))
        if progress is not None:
            progress(iteration + 1, n_iterations, history[-1])

    plants, seen = [], set()
    for i in np.argsort(-best, kind="stable"):
        row = {k: start_columns[k][i].item() for k in start_columns}
        row.update({n: float(best_values[n][i]) for n in names})
        parameters = {k: row[k] for k in fixed_names(region)}
        key = tuple(parameters.values())
        if key in seen:
            continue
        seen.add(key)
        searched = (float(best[i]), int(best_outcome[i]))
        start = (int(start_columns["draw"][i]), float(random_scores[starts][i]))
        plants.append(_confirm(region, objective, parameters, searched, start, devices))
        if len(plants) == max(1, int(n_report)):
            break
    plants.sort(key=lambda plant: -plant.engine_value)
    return WorstCaseResult(
        objective=objective,
        plants=tuple(plants),
        searched=names,
        x0=None if "x0" in region.sources.axes else float(region.sources.dists["x0"].params[0]),
        budget=int(budget),
        simulations=spent,
        n_random=n_random,
        n_starts=n_starts,
        n_iterations=n_iterations,
        random_best=history[0],
        random_failures=int(failed.sum()),
        first_failure_at=first_failure_at,
        history=np.asarray(history),
    )


def _reference_runs(scenario) -> bool:
    """Whether ``jaxdelay.reference.simulate`` runs the loop of ``scenario``: the paper's regulator, no stress."""
    return scenario.controller == "paper" and not scenario.stresses


def _reference_run(single: SweepSpec, engine: Mapping) -> dict:
    """The reference's run of the one plant of ``single`` (its columns ``engine``), with ``single``'s options:
    every option the paper's regulator has (``CONTROLLER_OPTIONS``, the reference's keywords of the same names)
    and its ``theta0`` (a ``NominalTheta0`` as ``nominal = (a, b, T)``, a vector, or the paper's)."""
    theta0 = single.theta0
    if isinstance(theta0, NominalTheta0):
        start = {"nominal": (theta0.a, theta0.b, theta0.T)}
    else:
        start = {"theta0": None if theta0 is None else list(theta0)}
    options = {name: getattr(single.options, name) for name in CONTROLLER_OPTIONS["paper"]}
    with np.errstate(all="ignore"):
        return reference.simulate(
            engine["phi"],
            engine["gamma1"],
            engine["gamma2"],
            int(engine["d"]),
            int(engine["p"]),
            engine["x0"],
            single.n_steps,
            phi_min=engine["phi_min"],
            gamma_min=engine["gamma_min"],
            P0=engine["P0"],
            k0=int(engine["k0"]),
            **start,
            **options,
        )


def _confirm(region: SweepSpec, objective: str, parameters: dict, searched: tuple, start: tuple, devices: int):
    """Re-run one found plant from its own single-draw spec through the engine and, where it runs that loop,
    the reference; ``searched`` is the search's ``(value, outcome)``, ``start`` its ``(draw, value)``."""
    single = fixed_spec(region, parameters)
    engine = {k: v[0].item() for k, v in run_sweep(single, None, devices=devices, progress=False).columns.items()}
    n_steps = single.n_steps
    engine_value = float(objective_scores(objective, {k: [v] for k, v in engine.items()}, n_steps)[0])
    ref = reference_value = None
    if _reference_runs(single.scenario):
        run = _reference_run(single, engine)
        ref = reference_metrics(
            run, engine["x0"], n_steps, single.settle_tol, single.divergence_bound, single.settle_abs
        )
        reference_value = float(objective_scores(objective, {k: [v] for k, v in ref.items()}, n_steps)[0])
        other, confirmed_by = (reference_value, ref["outcome"]), ("engine", "reference")
    else:
        other, confirmed_by = searched, ("engine",)
    return WorstPlant(
        parameters=parameters,
        spec=single,
        value=searched[0],
        engine_value=engine_value,
        reference_value=reference_value,
        engine=engine,
        reference=ref,
        confirmed=_agree(objective, (engine_value, engine["outcome"]), other),
        confirmed_by=confirmed_by,
        start_draw=start[0],
        start_value=start[1],
    )
