"""The falsifier: run a spec's region through the sweep engine, find the draws that break a requirement, and
shrink the first to a simpler one that still breaks it.

``falsify(spec, predicate)`` evaluates the predicate (a requirement every draw must meet) on the per-draw
columns (a safe expression such as ``"settle_step >= 0 and peak_ratio < 1e3"``, see
``jaxdelay.falsify.predicate.parse_predicate``, or a callable), returns the draws that violate it, and shrinks
the first violation (smaller ``d`` and ``p``, ``x0`` and the parameters with fewer significant digits, ``|x0|``
kept at the spec's magnitude: ``x0_scale``) by re-running
small fixed-value specs through the same engine. A fixed-value spec (``fixed_spec``) is the region's spec
derived by ``SweepSpec.evolve`` with its drawn quantities set: the controller, ``d_hat``, the regulator options,
``theta0``, the stresses, ``[metrics]`` and ``[sensitivity]`` stay the region's, so the shrinking runs the loop
the region ran, and with measurement noise, jitter or a random disturbance every run replays the first
failure's random streams (``stress.noise_draw``). Candidates stay inside the region (``_in_region``), so every
setting the region's spec accepted (a whole-number ``d_hat`` at most the smallest p) holds for them too.

The single-draw spec of the counterexample is run once more before it is reported, and the columns reported
are that run's: ``reproduced`` says whether it still violates the requirement; where it does not, the same spec
with ``x0`` one ulp either way tells whether that is rounding (``rounding_sensitive``) or a failure to replay the
case, and the report says which. ``SweepSpec.to_toml`` writes it. ``jaxdelay falsify CONFIG.toml --require
EXPR`` is the command line (exit code 1 when a counterexample exists, 0 when none does, 2 for a bad spec or
requirement).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping

import numpy as np

from jaxdelay.falsify.predicate import parse_predicate
from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.model import paper
from jaxdelay.study.engine import column_dtypes, outcome_class
from jaxdelay.study.parse import STREAM_STRESSES
from jaxdelay.study.results import Results
from jaxdelay.study.schema import MODEL_QUANTITIES, QUANTITIES, STRESS_QUANTITIES
from jaxdelay.study.spec import SweepSpec
from jaxdelay.study.sweep import run_sweep

__all__ = [
    "REGULATOR_NAMES",
    "FalsifyResult",
    "falsify",
    "fixed_names",
    "fixed_spec",
    "plant_names",
    "sample_region",
    "x0_scale",
]


#: The per-draw regulator settings a fixed-value spec fixes (its other regulator settings are the region's).
REGULATOR_NAMES = ("p", "phi_min", "gamma_min", "P0", "k0")


def plant_names(spec: SweepSpec) -> tuple[str, ...]:
    """The plant quantities a fixed-value spec of ``spec``'s plant form gives: discrete ``phi, gamma1, gamma2,
    d``, continuous ``a, b, tau`` or ``a, b, d, delay_fraction``, and a higher-order plant's own (``t_a``,
    ``pole_i``, ``zero_i``; ``plant.model`` itself is carried)."""
    if spec.form == "discrete":
        return ("phi", "gamma1", "gamma2", "d")
    own = tuple(n for n in MODEL_QUANTITIES[spec.plant_model] if n in spec.sources)
    if "tau" in spec.sources:  # in [plant] or a grid axis
        return ("a", "b", "tau", *own)
    return ("a", "b", "d", "delay_fraction", *own)


def _run(spec: SweepSpec, devices: int) -> Results:
    return run_sweep(spec, None, devices=devices, progress=False)


def _row(columns: Mapping[str, np.ndarray], i: int) -> dict:
    return {name: col[i].item() for name, col in columns.items()}


def fixed_names(spec: SweepSpec) -> tuple[str, ...]:
    """Every quantity a fixed-value spec of ``spec`` fixes: ``plant_names``, ``x0``, ``REGULATOR_NAMES`` and the
    spec's ``[stress]`` quantities (a stress drawn from a distribution is fixed at the draw's value)."""
    return (*plant_names(spec), "x0", *REGULATOR_NAMES, *(n for n in STRESS_QUANTITIES if n in spec.sources))


def fixed_spec(base: SweepSpec, values: Mapping, axes: Mapping[str, list] | None = None) -> SweepSpec:
    """``base`` with every quantity it draws (``fixed_names``) fixed at ``values``, except ``axes`` (name ->
    candidate list), which become its grid, one replicate per cell; one draw without ``axes``.

    Derived with ``SweepSpec.evolve``, so everything else is ``base``'s: horizon, seed, controller, ``d_hat``,
    every regulator option and ``theta0``, ``[stress]`` (``noise_draw`` included), ``[metrics]`` and
    ``[sensitivity]``. ``p`` is given as ``regulator.p`` (``tau_p`` is dropped: the bound is the value).
    A value the spec does not accept with the rest (a whole-number ``d_hat`` above ``p``) is a ``ValueError``
    naming its key."""
    axes = dict(axes or {})
    names = fixed_names(base)
    missing = [n for n in names if n not in values and n not in axes]
    if missing:
        raise ValueError(f"a fixed-value spec of this spec needs values of {', '.join(missing)}")
    changes = {QUANTITIES[n].key: None if n in axes else values[n] for n in names}
    changes["regulator.tau_p"] = None
    return base.evolve(changes, grid={"replicates": 1, **axes} if axes else None, n_draws=None if axes else 1)


def _sig_digits(v: float) -> int:
    """How many significant decimal digits ``v`` needs to be written exactly (0 for 0)."""
    if v == 0 or not math.isfinite(v):
        return 0
    return next(digits for digits in range(1, 18) if float(f"{v:.{digits - 1}e}") == v)


def _rounded(v: float, max_digits: int = 6) -> list[float]:
    out = []
    for digits in range(1, max_digits + 1):
        r = float(f"{v:.{digits - 1}e}")
        if r != v and r not in out:
            out.append(r)
    return out


def _admits(name: str, v) -> bool:
    q = QUANTITIES[name]
    if not math.isfinite(float(v)):
        return False
    return q.support.admits(float(v), float(v), True)


#: Settings whose paper default counts as simpler than any other value while shrinking.
_DEFAULTS = {
    "phi_min": paper.PHI_MIN,
    "gamma_min": paper.GAMMA_MIN,
    "P0": paper.P0,
    "gamma2": 0.0,
    "delay_fraction": 0.0,
}


def _float_candidates(name: str, v: float) -> list[float]:
    """Simpler values for one real parameter, simplest first: its default or zero, then fewer digits."""
    out = [v]
    if name in _DEFAULTS and _DEFAULTS[name] != v:
        out.append(_DEFAULTS[name])
    out += [r for r in _rounded(v) if r not in out]
    return [c for c in out if _admits(name, c)]


def _int_candidates(v: int, limit: int = 12) -> list[int]:
    """Whole numbers 0..v, thinned to about ``limit`` (always 0, 1, 2, v - 1 and v)."""
    if v + 1 <= limit:
        return list(range(v + 1))
    keep = {0, 1, 2, 3, v // 4, v // 2, (3 * v) // 4, v - 2, v - 1, v}
    return sorted(k for k in keep if 0 <= k <= v)


def x0_scale(spec: SweepSpec) -> float:
    """The magnitude of the initial states a spec draws: the largest ``|x0|`` it can draw.

    Shrinking keeps ``|x0|`` at this scale because the regulator is not scale invariant on its own: scaling
    ``x0`` by ``c`` gives the same closed loop, scaled by ``c``, as keeping ``x0`` and multiplying ``P0`` by
    ``c^2`` (u, eta and zeta of (6)-(9) scale by ``c``, so (17)-(18) are unchanged with ``P0 / c^2``;
    tests/test_falsify.py checks it). A failure "shrunk" to ``x0 = 1e-3`` on a spec of unit states is a failure
    with ``P0`` a millionth of the spec's (an adaptation gain a million times smaller), which the spec never draws.
    """
    sources = spec.sources
    return float(max(abs(sources.smallest("x0")), abs(sources.largest("x0"))))


def _x0_candidates(v: float, scale: float) -> list[float]:
    """Rounder initial states of the same sign at the spec's magnitude, and v itself: v to one or two
    significant digits, and 1, 2 or 5 times a power of ten between |v| and ``scale``; never a smaller state
    (see ``x0_scale``)."""
    sign = -1.0 if v < 0 else 1.0
    out = {v, *_rounded(v, 2)}
    if scale > abs(v) > 0:
        for exponent in range(math.floor(math.log10(abs(v))), math.floor(math.log10(scale)) + 1):
            out.update(sign * m * 10.0**exponent for m in (1.0, 2.0, 5.0) if abs(v) < m * 10.0**exponent <= scale)
    return sorted(out, key=lambda c: (_sig_digits(c), _scale_distance(c, scale)))


def _scale_distance(x0: float, scale: float) -> float:
    """How far ``|x0|`` is from the spec's magnitude, in decades (0 at the scale; ``inf`` for ``x0 = 0``)."""
    return abs(math.log10(abs(x0) / scale)) if x0 != 0 and scale > 0 else math.inf


@dataclasses.dataclass(frozen=True)
class FalsifyResult:
    """What ``falsify`` found.

    Attributes:
        predicate: the requirement's text (or the callable's name).
        n_draws: draws run; ``n_failures`` of them violate the requirement.
        results: every draw run (a ``Results``); ``failures`` is its selection of the violating draws.
        first_failure: parameters and metrics of the lowest-index violating draw, or ``None``.
        counterexample: the shrunk, simplest violating case found: a dict of its parameters (``fixed_names``:
            the spec's own plant form, ``x0``, ``p``, ``phi_min``, ``gamma_min``, ``P0``, ``k0`` and its
            stresses) followed by its metrics; ``None`` when nothing fails. Without shrinking it is
            ``first_failure``.
        counterexample_spec: the single-draw ``SweepSpec`` with those fixed values, everything else the
            region's (controller, options, ``theta0``, ``[stress]``, ``[metrics]``, ``[sensitivity]``); with
            measurement noise it replays the noise the failing draw saw (``stress.noise_draw``).
        shrink_runs: engine runs spent shrinking.
        reproduced: whether ``counterexample_spec``, run on its own before it is reported, violates the
            requirement; ``counterexample``'s metrics are then that run's, so the printed spec's sweep gives
            them bit for bit. True when nothing failed.
        replay: the columns of that run (``None`` when nothing failed).
        rounding_sensitive: ``None`` when reproduced. Otherwise whether ``counterexample_spec`` with ``x0`` one
            ulp lower or higher (``np.nextafter``) ends in another outcome class than without, or violates the
            requirement: the case hinges on the last bit, which the way a run computes it can decide (the
            shrink grid's plant comes from grid values, the single-draw spec's from constants, and XLA may
            round the ZOH (5) of the two differently). ``False``: the spec does not replay the case and no
            rounding explains it, a bug; the report says so.
    """

    predicate: str
    n_draws: int
    results: Results
    failures: Results
    first_failure: dict | None
    counterexample: dict | None
    counterexample_spec: SweepSpec | None
    shrink_runs: int
    reproduced: bool
    replay: dict | None = None
    rounding_sensitive: bool | None = None

    @property
    def found(self) -> bool:
        """Whether any draw violates the requirement."""
        return self.first_failure is not None

    @property
    def n_failures(self) -> int:
        return len(self.failures)

    def parameters(self) -> dict | None:
        """The counterexample's parameters alone (what ``counterexample_spec`` fixes)."""
        if self.counterexample_spec is None:
            return None
        return {k: self.counterexample[k] for k in fixed_names(self.counterexample_spec)}

    def report(self) -> str:
        """A human-readable account: how many draws fail, the minimal counterexample and the spec that replays
        it (or, where that spec did not, what it gave instead and why)."""
        if not self.found:
            return f"no counterexample: all {self.n_draws} draws satisfy {self.predicate!r}"
        lines = [f"{self.n_failures} of {self.n_draws} draws violate {self.predicate!r}"]
        params = self.parameters()
        replayed = "; re-run from its single-draw spec" if self.reproduced else ""
        lines.append(f"minimal counterexample ({self.shrink_runs} shrink runs{replayed}):")
        lines.append("  " + ", ".join(f"{k} = {v!r}" for k, v in params.items()))
        metrics = {k: v for k, v in self.counterexample.items() if k not in params}
        lines.append("  " + ", ".join(f"{k} = {_short(v)}" for k, v in metrics.items()))
        if self.reproduced:
            lines.append("reproduce it with this spec:")
        else:
            differ = [k for k in metrics if k in self.replay and not _same(self.replay[k], metrics[k])]
            lines.append(
                "NOT reproduced: the single-draw spec below, run on its own, satisfies the requirement with "
                + ", ".join(f"{k} = {_short(self.replay[k])}" for k in differ)
                + (
                    "; it is rounding-sensitive: x0 moved by one ulp changes its outcome class or violates the "
                    "requirement"
                    if self.rounding_sensitive
                    else "; x0 moved by one ulp changes neither its outcome class nor the verdict, so no rounding "
                    "explains it: the spec does not replay the case (a bug in jaxdelay)"
                )
            )
            lines.append("the single-draw spec:")
        lines.extend(("  " + line).rstrip() for line in self.counterexample_spec.to_toml().splitlines())
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.report()


def _short(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else repr(v)


def _same(a, b) -> bool:
    """Whether two column values are equal bit for bit (as their column's numpy values)."""
    return np.asarray(a).dtype == np.asarray(b).dtype and np.asarray(a).tobytes() == np.asarray(b).tobytes()


def _as_predicate(requirement, column_types: Mapping[str, np.dtype]) -> tuple[Callable, str]:
    if isinstance(requirement, str):
        predicate = parse_predicate(requirement, column_types)
        return predicate, predicate.text
    if callable(requirement):
        name = getattr(requirement, "__name__", type(requirement).__name__)

        def checked(columns):
            value = np.asarray(requirement(dict(columns)))
            n = len(next(iter(columns.values())))
            if value.shape not in ((n,), ()) or value.dtype != np.bool_:
                raise ValueError(
                    f"requirement {name} must return a boolean array of shape ({n},), got "
                    f"{value.dtype} of shape {value.shape}"
                )
            return np.broadcast_to(value, (n,))

        # A first check on empty columns of the right names and dtypes, before anything runs; a callable
        # that cannot take empty columns (np.max, say) is checked on the real ones only.
        try:
            with np.errstate(all="ignore"):
                empty = requirement({k: np.zeros(0, dtype) for k, dtype in column_types.items()})
        except Exception:  # noqa: BLE001 - any failure here is deferred to the real columns
            empty = None
        if empty is not None:
            checked({k: np.zeros(0, dtype) for k, dtype in column_types.items()})
        return checked, name
    raise ValueError(f"requirement must be a string expression or a callable, got {type(requirement).__name__}")


def sample_region(spec: SweepSpec, n_draws: int, name: str = "max_draws") -> SweepSpec:
    """``n_draws`` draws of ``spec``'s region: without a grid its first ``n_draws`` draws (draw i depends only on
    the seed and i, so they are the same draws, however many the spec has), with a grid ``n_draws // n_cells``
    replicates of every cell (``name`` is the argument a too small ``n_draws`` is reported as)."""
    if not spec.grid_axes:
        return spec.evolve(n_draws=n_draws)
    replicates = n_draws // spec.n_cells
    if replicates < 1:
        raise ValueError(f"{name} = {n_draws} is smaller than the spec's {spec.n_cells} grid cells")
    return spec.evolve({"grid.replicates": replicates})


class _Shrinker:
    """Greedy shrinking by grids of fixed-value candidates, one engine run per group of parameters."""

    def __init__(self, spec: SweepSpec, predicate, devices: int, max_runs: int):
        self.spec, self.predicate, self.devices, self.max_runs = spec, predicate, devices, max_runs
        self.runs = 0
        self.plant_names = plant_names(spec)
        self.x0_scale = x0_scale(spec)

    def _try(self, values: dict, axes: dict, score) -> tuple[dict, dict] | None:
        """Run the grid of ``axes`` around ``values``; the best-scoring violating candidate, or None."""
        if self.runs >= self.max_runs:
            return None
        self.runs += 1
        results = _run(fixed_spec(self.spec, values, axes), self.devices)
        failing = np.flatnonzero(~self.predicate(results.columns))
        if failing.size == 0:
            return None
        rows = [_row(results.columns, int(i)) for i in failing]
        for row in rows:  # the candidate's own values, as set in the grid
            row["_values"] = {**values, **{name: row[name] for name in axes}}
        best = min(rows, key=score)
        return best.pop("_values"), best

    def _group(self, group: str, values: dict, row: dict):
        """The candidate axes of one group of parameters, and the score (lower is simpler) of a case."""
        if group == "delay":  # delay and bound jointly (d + p smallest), with x0 rounder at the spec's magnitude
            axes = {"x0": _x0_candidates(values["x0"], self.x0_scale)}
            if "d" in values:
                axes["d"] = _int_candidates(int(values["d"]))
            else:  # tau: the same sub-sample fraction, fewer whole steps
                steps = _int_candidates(int(row["d"]))
                axes["tau"] = sorted({max(0.0, values["tau"] - k * self.spec.T) for k in steps})
            if not isinstance(self.spec.theta0, tuple):  # a fixed theta0 vector fixes p
                axes["p"] = _int_candidates(int(values["p"]))

            def score(case):
                x0 = case["x0"]
                return (case["d"] + case["p"], case["p"], _sig_digits(x0), _scale_distance(x0, self.x0_scale))
        else:
            if group == "plant":  # the plant's real parameters (and k0): defaults, zero, fewer digits
                names = [n for n in self.plant_names if n != "d"]
            else:  # the regulator's real settings
                names = ["phi_min", "gamma_min", "P0"]
            axes = {name: _float_candidates(name, float(values[name])) for name in names}
            if group == "plant" and int(values["k0"]) > 0:
                axes["k0"] = sorted({0, 1, int(values["k0"]) // 2, int(values["k0"])})

            def score(case, names=tuple(names)):
                return (sum(_simplicity(name, case[name]) for name in names), case["k0"])

        axes = {name: [c for c in candidates if _in_region(self.spec, name, c)] for name, candidates in axes.items()}
        return {k: v for k, v in axes.items() if len(v) > 1}, score

    def shrink(self, values: dict, row: dict) -> tuple[dict, dict]:
        """Shrink to a fixed point: a group is retried only after another group changed the case."""
        groups = ("delay", "plant", "regulator")
        dirty = set(groups)
        while dirty and self.runs < self.max_runs:
            for group in groups:
                if group not in dirty or self.runs >= self.max_runs:
                    continue
                dirty.discard(group)
                axes, score = self._group(group, values, row)
                found = self._try(values, axes, score) if axes else None
                if found is not None and score({**found[1], **found[0]}) < score({**row, **values}):
                    values, row = found
                    dirty = set(groups) - {group}
        return values, row


def _in_region(spec: SweepSpec, name: str, value) -> bool:
    """Whether ``value`` of quantity ``name`` is one the spec itself could draw: a counterexample outside the
    searched region (a smaller p than the spec's fixed one, say) would answer another question."""
    data = spec.to_dict()
    grid = data.get("grid") or {}
    if name in grid:
        return value in grid[name]
    regulator = data.get("regulator", {})
    if name == "p" and "tau_p" in regulator:  # p follows from tau_p (Assumption 1): no other value
        return value == spec.p_max
    table = data if name == "x0" else data["plant"] if name in data.get("plant", {}) else regulator
    if name not in table:  # derived (d from tau): its own source quantity is checked
        return True
    setting = table[name]
    if not isinstance(setting, Mapping):
        return value == setting
    ((kind, args),) = setting.items()
    if kind == "choice":
        return value in args
    return args[0] <= value <= args[1]


def _simplicity(name: str, v) -> float:
    """Lower is simpler: a default or zero counts 0, otherwise the number of significant digits."""
    if name in _DEFAULTS and v == _DEFAULTS[name]:
        return 0.0
    return float(_sig_digits(float(v)))


def falsify(
    spec: SweepSpec,
    predicate,
    *,
    max_draws: int = 10_000,
    shrink: bool = True,
    max_shrink_runs: int = 8,
    devices: int = 1,
) -> FalsifyResult:
    """Search a spec's region for draws that violate ``predicate``, and shrink the first one found.

    Args:
        spec: the region: every draw of the ``SweepSpec`` (plants, regulators, initial states).
        predicate: what every draw must satisfy: an expression over the per-draw columns (parameters such
            as ``d``, ``p``, ``x0``, ``phi`` and metrics such as ``settle_step``, ``outcome``, ``peak_ratio``;
            see ``parse_predicate``), e.g. ``"outcome == converged and settle_step <= 300"``, or a callable
            taking the columns dict and returning a boolean array (True where the draw is acceptable).
        max_draws: at most this many draws are run: without a grid the spec's first ``max_draws`` draws
            (the same draws, since draw i depends only on the seed and i); with a grid,
            ``max_draws // n_cells`` replicates of every cell.
        shrink: shrink the lowest-index violating draw: fixed-value specs with grids of simpler candidates
            (``d`` and ``p`` down to 0 jointly with ``x0`` rounder at the spec's magnitude, never smaller: see
            ``x0_scale``; then the plant's
            and the regulator's real parameters toward the paper's defaults and fewer significant digits)
            are run through the same engine, keeping the simplest candidate that still violates, until a
            pass changes nothing or ``max_shrink_runs`` runs are spent. Every run has the spec's controller,
            options and stresses (``fixed_spec``). The counterexample's own single-draw spec is then run
            once more, its columns reported (``reproduced``, ``rounding_sensitive``).
        devices: local JAX devices for each run.

    Returns:
        A ``FalsifyResult``; ``result.found`` says whether anything violated the requirement.

    Raises:
        ValueError: a bad spec, an unsafe or unknown-name expression (before anything runs), or a callable
            that does not return one boolean per draw.
    """
    if not isinstance(spec, SweepSpec):
        raise ValueError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    spec.refuse_variants("falsify")
    if isinstance(max_draws, bool) or not isinstance(max_draws, (int, np.integer)) or max_draws < 1:
        raise ValueError(f"max_draws must be a whole number >= 1, got {max_draws!r}")
    if isinstance(max_shrink_runs, bool) or not isinstance(max_shrink_runs, (int, np.integer)) or max_shrink_runs < 0:
        raise ValueError(f"max_shrink_runs must be a whole number >= 0, got {max_shrink_runs!r}")
    predicate, text = _as_predicate(predicate, column_dtypes(spec))
    region = spec if spec.n_draws <= max_draws else sample_region(spec, int(max_draws))
    results = _run(region, devices)
    holds = predicate(results.columns)
    failures = results.select(~holds)
    if len(failures) == 0:
        return FalsifyResult(text, len(results), results, failures, None, None, None, 0, True)
    first = _row(failures.columns, int(np.argmin(failures.columns["draw"])))
    # Every run replays the first failure's random streams (noise, jitter, a random disturbance).
    if any(n in region.sources for n in STREAM_STRESSES) and region.noise_draw is None:
        region = region.evolve({"stress.noise_draw": first["draw"]})
    values = {k: first[k] for k in fixed_names(region)}
    row, runs = first, 0
    if shrink and max_shrink_runs > 0:
        shrinker = _Shrinker(region, predicate, devices, int(max_shrink_runs))
        values, row = shrinker.shrink(values, first)
        runs = shrinker.runs
    counterexample_spec = fixed_spec(region, values)
    check = _run(counterexample_spec, devices)
    replay = _row(check.columns, 0)
    reproduced = not bool(predicate(check.columns)[0])
    rounding_sensitive = None
    if reproduced:
        row = replay
    else:  # the same spec with x0 one ulp lower and higher: does the case hinge on the last bit?
        x0 = values["x0"]
        nudges = {"x0": [float(np.nextafter(x0, -np.inf)), float(np.nextafter(x0, np.inf))]}
        nudged = _run(fixed_spec(region, values, nudges), devices).columns
        other_class = outcome_class(nudged["outcome"]) != outcome_class(replay["outcome"])
        rounding_sensitive = bool(np.any(other_class | ~predicate(nudged)))
    metric_names = [k for k in row if k not in values and k not in ("draw", "cell")]
    counterexample = {**values, **{k: row[k] for k in metric_names}}
    counterexample["outcome_name"] = OUTCOMES[int(row["outcome"])]
    return FalsifyResult(
        text,
        len(results),
        results,
        failures,
        first,
        counterexample,
        counterexample_spec,
        runs,
        reproduced,
        replay,
        rounding_sensitive,
    )
