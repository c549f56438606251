"""The sweep specification: which plants, regulators and initial states a Monte-Carlo study draws.

A spec is a TOML file (``SweepSpec.from_toml``), the same nested structure as a Python mapping
(``SweepSpec.from_dict``) or keyword arguments (``SweepSpec(seed=0, T=0.1, plant={...}, ...)``).
It is checked completely when it is built: every mistake is a ``ValueError`` naming the dotted key
(``plant.tau``, ``grid.p``, ``regulator.tau_p``) and the allowed range, before anything is computed.

Sampled quantities
    ``x0`` (top level); ``a, b, tau, d, delay_fraction, phi, gamma1, gamma2`` and the plant models' ``t_a,
    pole_1 .. pole_5, zero_1 .. zero_5`` in ``[plant]``;
    ``p, phi_min, gamma_min, P0, k0`` in ``[regulator]``. Each is a fixed number or a distribution::

        { uniform = [lo, hi] }       lo < hi; draws in [lo, hi)
        { log_uniform = [lo, hi] }   0 < lo < hi; exp(uniform(log lo, log hi)), draws in [lo, hi)
        { integers = [lo, hi] }      whole numbers, lo <= hi; uniform over lo, lo + 1, ..., hi
        { choice = [v1, v2, ...] }   non-empty; uniform over the list

    The integer quantities ``d, p, k0`` take only whole numbers, ``integers`` or ``choice``. A
    distribution that can leave the quantity's support (``jaxdelay.study.schema.QUANTITIES``) is an error.

Plant forms
    continuous: ``a, b`` and either ``tau`` or ``d`` (+ ``delay_fraction``, default 0, giving
    ``tau = (d + delay_fraction) T``), sampled by ``jaxdelay.model.plant.zoh``; discrete: ``phi, gamma1,
    gamma2, d``. The regulator's ``p`` is given directly or as ``tau_p`` (``p = delay_bound_steps(tau_p,
    T)``, Assumption 1), in which case no delay may exceed ``tau_p``.

Plant models (``[plant] model``, a fixed string)
    ``"first_order"`` (the default, and absent from the canonical form): the paper's plant (4) as above.
    ``"actuator_lag"``: (4) behind an unmodelled first-order actuator, ``x' = a x + b v``, ``t_a v' = -v +
    u(t - tau)``, with ``t_a`` (seconds, > 0, at least ``T / 1e6``) sampled like ``a``. ``"state_space"``: (4)
    behind up to five extra real poles, ``G(s) = b / (s - a) prod_i (1 - s / zero_i) / (1 - s / pole_i)``,
    order ``1 + m <= 6``: ``pole_1 .. pole_m`` (< 0, numbered without gaps, each at least ``-1e6 / T``) and
    an optional ``zero_i`` beside ``pole_i`` (non-zero; > 0 is a right-half-plane zero), each a number or a
    distribution. Poles and zeros rather than A, B, C entries: every draw's plant is then its own (4) behind
    stable sections of unit DC gain, sampled per draw like ``a`` and ``b``, and no draw can be unobservable
    or improper. Complex pole pairs (a lightly damped mode) are not offered yet; each would be a two-state
    section of the cascade. Both models need the continuous form; each draw is sampled once by exact ZOH with
    the fractional delay (Van Loan's augmented matrix exponential, ``jaxdelay.model.plant.van_loan``). The
    regulator measures ``x``, the output of (4), and so do the metrics; the columns ``phi, gamma1, gamma2``
    hold (4)'s own sampling, the plant the regulator's model (6) describes. Such a plant has no theta of (6):
    no draw is ``representable`` (the metrics that need the true theta read "undefined") and every draw is
    ``assumption_broken``, except a ``state_space`` plant with no extra pole, which is (4) itself.
    ``stress.drift`` (it re-samples (4) each step) and an oracle controller (told the true plant (5)) are
    refused with them, and so is the worst-case search (it differentiates (4)'s sampling).

Regulator options (fixed, not sampled; the same for every draw)
    ``projection = "paper" | "metric"``, ``rls = "covariance" | "ud"`` and ``project_theta0 = true | false``
    in ``[regulator]``, as in ``RegulatorConfig`` (``jaxdelay.options``). Canonical form and fingerprint hold
    them only when they differ from the defaults ``"paper"``, ``"covariance"`` and ``true``, so the specs
    written before they existed keep their fingerprints (and their sweeps stay resumable). ``forgetting``
    (in ``(0, 1]``, default 0.9) and ``hysteresis`` (``>= 0``, default 0.1) are ``multi_model``'s switching
    options (``jaxdelay.options.Options``), held likewise only when not the defaults. ``initial_gain =
    "entries" | "total"`` is how the 3-parameter controllers (``fixed_delay_rls``, ``adaptive_predictor``,
    ``multi_model``, ``switching``) read theta0: its psi entries at their delay (the default), or each half the
    sum of its psi entries, the paper's regulator's initial gain (``jaxdelay.options.INITIAL_GAINS``).

Initial estimate
    ``regulator.theta0``: absent (the paper's ``[0.1, 0.4, ..., 0.4]``, which fits only its own example's
    scale), a list of ``p + 3`` numbers (a fixed p), or ``{ nominal = { a = A, b = B } }``: ``phi_hat_0 =
    exp(A T)`` and the nominal ``gamma1 + gamma2`` (exact ZOH, no delay) spread evenly over each draw's own
    ``p + 2`` psi entries (``jaxdelay.model.config.NominalTheta0``).

Metrics
    ``[metrics]``: one settling band, ``settle_tol`` (in (0, 1), default 1e-3: ``|x| <= settle_tol |x0|``),
    ``settle_pct`` (in (0, 100): percent of ``|x0|``, read as ``settle_tol = settle_pct / 100``) or ``settle_abs``
    (> 0: ``|x| <= settle_abs``); ``divergence_bound`` (> 0, default 1e12) and
    ``lyapunov`` (default true): false leaves P^-1 and V (24) out of the kernel (``Scenario.lyapunov``), so
    ``n_lyapunov_increase`` / ``max_lyapunov_increase`` read -1 / 0 and every other column is unchanged, bit
    for bit. The canonical form holds ``lyapunov`` only when false. ``after_bound`` (default false): true adds
    the columns ``after_bound`` and ``overflow_step`` (what the loop did after passing the divergence bound,
    ``jaxdelay.loop.accumulate``), every other column unchanged, bit for bit; held only when true.

Rounding sensitivity
    ``[sensitivity]`` with ``peak_ratio_above = r`` (> 0): draws whose ``peak_ratio`` exceeds ``r`` are
    re-run twice, with ``x0 (1 + 1e-12)`` and with the other ``rls`` form, and marked ``sensitive`` where
    either re-run ends in another outcome class (``jaxdelay.study.engine``); for the ``oracle``, which runs
    no (18), only the first. Absent: off.

Grid
    ``[grid]`` lists values of any sampled quantities (the axes, in TOML order) and ``replicates``.
    Cell ``c`` is the row-major cell of the cartesian product of the axes (the last axis varies
    fastest); draw ``i`` belongs to cell ``i // replicates``, so ``n_draws = n_cells * replicates``.

Controllers and stresses (``jaxdelay.loop.controllers``, ``jaxdelay.loop.stresses``)
    Top-level ``controller``: a built-in (``"paper"``, the default, ``"oracle"``, ``"fixed_delay_rls"``,
    ``"multi_model"``, ``"adaptive_predictor"``, ``"switching"``) or any controller
    ``jaxdelay.protocol.resolve_controller`` names (``"module:attribute"``, a registered name, an entry point); as a
    table (``[controller]`` or inline) ``name`` and the controller's own options. For a controller told an assumed
    delay (``fixed_delay_rls``, ``adaptive_predictor``) only, ``d_hat = "p"`` (default: each draw's p), ``"d"``
    (each draw's true delay: the known-delay adaptive regulator) or a whole number in ``[0, smallest p]``.
    ``[stress]`` takes sampled quantities: ``noise_std`` (>= 0), ``u_max`` (> 0), ``drift`` (da/dt, continuous form
    only), ``delay_change_step`` and ``d_after`` (whole, together); per-packet network jitter ``jitter_lo`` and
    ``jitter_hi`` (whole, together, ``0 <= jitter_lo <= jitter_hi <= p`` for every draw: each command's packet
    delay is drawn per step, uniform on ``jitter_lo .. jitter_hi``, from the draw's own stream); a delay ramp
    ``ramp_from`` and ``ramp_to`` (whole, together, each in ``[0, p]``: the packet delay moves in a straight line
    from ``ramp_from`` at step 0 to ``ramp_to`` at the last); at most one of the delay change, jitter and the
    ramp; a disturbance ``e_k = disturbance_const + disturbance_sine sin(disturbance_freq k T) +
    disturbance_random r_k`` (``disturbance_const`` any real, the others >= 0, ``disturbance_freq`` in rad/s
    with ``disturbance_sine``, ``r_k`` uniform on ``[-1, 1)`` per step from the draw's own stream). Jitter's range
    is two quantities, not one ``{ integers = [lo, hi] }``: a distribution in a spec is drawn once per draw, so
    the per-step draw gets keys of its own, and each end can itself be drawn per draw, a grid axis or a
    variant's. ``jaxdelay.loop.stresses`` states the receiver (the newest packet received is held, an older
    one arriving later is dropped) and the plant's equations. Fixed: ``disturbance_kind = "input"`` (the
    default: a load disturbance at the plant input, through the ZOH gain ``gamma1 + gamma2``) or ``"state"``
    (added to ``x_{k+1}``); ``noise_draw`` (a draw index, with ``noise_std``, jitter or ``disturbance_random``):
    every draw then sees the random streams of that draw instead of its own, so that a single-draw spec replays
    the noise, packet delays and disturbance a draw of another spec saw (the falsifier's shrinking). A stress
    that is absent is off and not compiled in; with a disturbance use ``metrics.settle_abs`` as the settling
    band (a disturbed draw settles into a band, not to 0; the column ``residual_x`` is the band the run's last
    quarter holds). Like the other quantities they may be grid axes. Every controller runs with every stress,
    ``[sensitivity]`` and the regulator options it has: ``projection`` is the paper's regulator's alone, ``rls``
    also ``fixed_delay_rls``'s (``jaxdelay.options.CONTROLLER_OPTIONS``); another combination is a ``ValueError``
    naming both keys.

Variants on common draws
    ``[[variants]]`` tables (at most ``parse.MAX_VARIANTS``), each a ``name`` and overrides of ``controller``,
    ``d_hat`` (as above), ``p`` (``"d"``: the regulator told each draw's true delay, or a whole number), the
    regulator options ``projection``, ``rls``, ``project_theta0``, ``initial_gain``, the initial estimate
    ``theta0`` and covariance ``P0`` (in the forms ``[regulator]`` takes: ``theta0`` as ``{ nominal = ... }``
    for any p, or ``p + 3`` numbers for the one p the variant runs with, its own whole-number ``p`` or the
    spec's fixed p; ``P0`` a number or a distribution, not where it is a grid axis) and the values of the spec's
    ``[stress]`` quantities (numbers or distributions; only a stress the spec has, and not a grid axis: every
    variant compiles the same stresses, and ``noise_std = 0`` in ``[stress]`` is off for the variants that keep
    it); what a variant does not override is the spec's (a variant that changes ``p`` under the spec's
    ``theta0`` vector gives its own). Every draw runs under every variant with the same sampled plant, x0 and
    noise stream (common random numbers; an overridden ``P0`` or stress quantity is drawn from the subkey the
    spec's own would use), so paired draws compare initial estimates; the results have one row per draw and
    variant, with a ``variant`` column indexing ``SweepSpec.variant_names``, ordered by variant, then draw. The
    ``p`` column holds the bound the variant's regulator was given; ``cell`` stays the draw's cell. Each variant
    compiles one kernel; with ``[sensitivity]`` each variant re-runs its own checked rows. Not with kept
    trajectories (not implemented). ``variant_spec(name)`` is one variant as a spec of its own (for the
    falsifier, the worst-case search and Sobol' indices, which refuse ``[[variants]]``).

Deriving and writing specs
    ``spec.evolve({"plant.a": 1.0, "regulator.tau_p": None}, n_draws=1, grid=None)`` is a spec derived from
    another: its canonical form with the named (dotted) keys set or removed, everything else carried, checked
    anew. Every place in the package that makes a spec from a spec goes through it. ``spec.to_toml()`` writes
    every table the spec has; ``SweepSpec.from_toml_text(spec.to_toml()) == spec`` for every spec.

Reproducibility
    Draw ``i`` uses only ``draw_key = fold_in(key(seed), i)``, and each random quantity its own
    ``fold_in(draw_key, QUANTITY_ID[name])``. A draw's value of one quantity therefore does not
    depend on the chunk it is computed in, nor on which other quantities are random. The ids are
    part of the file format: never renumber them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from collections.abc import Mapping
from importlib import resources

import jax
import jax.numpy as jnp
import tomli_w

from jaxdelay.model.config import NominalTheta0
from jaxdelay.model.plant import delay_bound_steps
from jaxdelay.options import Options, Scenario
from jaxdelay.study.parse import Draws, freeze, initial_estimate, parse_spec, table, thaw
from jaxdelay.study.sampler import compiled_sampler
from jaxdelay.study.schema import QUANTITIES

__all__ = ["DEFAULT_SPEC_TOML", "SweepSpec", "default_spec"]


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False, repr=False)
class SweepSpec:
    """A sweep specification, validated and canonicalised when built (see the module docstring).

    The fields mirror the TOML file; after construction they hold the canonical, fully-defaulted form
    (read-only mappings and tuples). Two specs are equal when their fingerprints are.

    Defaults: ``seed = 0``, ``n_steps = 500``, ``T = 0.1``; ``regulator.phi_min / gamma_min / P0 / k0``
    from ``jaxdelay.paper``; ``metrics.settle_tol = 1e-3``, ``metrics.divergence_bound = 1e12``.
    ``plant`` and ``x0`` (unless a grid axis) are required, as are ``regulator.p`` or ``regulator.tau_p``,
    and ``n_draws`` unless there is a ``[grid]``.
    """

    seed: object = None
    n_steps: object = None
    T: object = None
    n_draws: object = None
    x0: object = None
    plant: object = None
    regulator: object = None
    metrics: object = None
    sensitivity: object = None
    grid: object = None
    controller: object = None
    d_hat: object = None
    stress: object = None
    variants: object = None

    def __post_init__(self):
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        parsed = parse_spec(**fields)
        for name, value in parsed.canonical.items():
            object.__setattr__(self, name, freeze(value))
        object.__setattr__(self, "_parsed", parsed)
        object.__setattr__(self, "_fingerprint", self._hash_canonical())

    # -- construction -------------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, mapping: Mapping) -> SweepSpec:
        """A spec from the nested mapping of the TOML structure (e.g. ``to_dict()``'s output)."""
        return cls(**table("", mapping))

    @classmethod
    def from_toml_text(cls, text: str, name: str = "<string>") -> SweepSpec:
        """A spec from TOML text; errors (syntax or content) are ValueErrors prefixed with ``name``.

        Tables or arrays nested thousands deep make the TOML parser and the checks recurse past Python's limit;
        no spec nests more than a few levels, so that too is a ``ValueError``, not a ``RecursionError``."""
        try:
            data = tomllib.loads(text)
            return cls.from_dict(data)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{name}: invalid TOML: {err}") from err
        except RecursionError:
            raise ValueError(
                f"{name}: nested too deeply to read (tables or arrays nested thousands deep); a sweep spec nests "
                "at most a few levels"
            ) from None
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from err

    @classmethod
    def from_toml(cls, path) -> SweepSpec:
        """A spec from a TOML file; a missing, unreadable or non-UTF-8 file is a ``ValueError``."""
        try:
            with open(path, "rb") as f:
                text = f.read().decode("utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise ValueError(f"cannot read the sweep spec {path}: {err}") from err
        return cls.from_toml_text(text, str(path))

    def evolve(self, changes: Mapping[str, object] | None = None, /, **fields) -> SweepSpec:
        """The spec derived from this one by setting keys of its canonical form (``to_dict``), validated anew.

        Every key is a dotted path into the nested structure of the TOML file: a top-level field
        (``n_draws``, ``grid``, ``controller``) or a key of a table (``plant.a``, ``regulator.theta0``,
        ``stress.noise_std``, ``grid.replicates``); ``changes`` takes the dotted ones, ``fields`` top-level
        ones as keywords (``spec.evolve({"plant.a": 1.0, "regulator.tau_p": None}, n_draws=1, grid=None)``).
        A value replaces whatever is at its key (a mapping replaces that table whole); ``None`` removes the
        key (an absent key stays absent). A key whose table is absent creates the table. Keys are applied in
        order, ``changes`` first. What is not named is carried as it is: the controller, ``d_hat``, every
        regulator option, ``theta0``, ``[stress]``, ``[metrics]``, ``[sensitivity]``, the grid and the
        variants; with a grid, ``n_draws`` follows from it (cells times replicates) unless given. This is the
        one way the package derives a spec from another (the falsifier's fixed-value specs, ``sample_region``,
        ``variant_spec``): a spec edited by copying chosen fields loses the others.

        Raises:
            ValueError: a key that is not a string, one named twice, one whose path runs through a value that
                is not a table (naming the key), or anything ``from_dict`` rejects in the result (naming its
                dotted key).
        """
        changes = dict(changes or {})
        twice = sorted(set(changes) & set(fields))
        if twice:
            raise ValueError(f"{twice[0]} is given twice, in changes and as a keyword")
        data = self.to_dict()
        if self.grid is not None:  # derived from the grid, which the changes may change
            del data["n_draws"]
        for key, value in {**changes, **fields}.items():
            if not isinstance(key, str) or not key:
                raise ValueError(f"a key to change must be a dotted name such as 'plant.a', got {key!r}")
            *path, last = key.split(".")
            where = data
            for depth, name in enumerate(path):
                if where.get(name) is None:
                    if value is None:
                        break
                    where[name] = {}
                where = where[name]
                if not isinstance(where, dict):
                    raise ValueError(f"{key}: {'.'.join(path[: depth + 1])} is {where!r}, not a table")
            else:
                if value is None:
                    where.pop(last, None)
                else:
                    where[last] = thaw(value)
        return SweepSpec.from_dict(data)

    def replace(self, **changes) -> SweepSpec:
        """A copy with top-level fields replaced (``spec.replace(seed=1)``): ``evolve`` with keywords."""
        return self.evolve(**changes)

    # -- canonical form -----------------------------------------------------------------------------

    def to_dict(self) -> dict:
        """The canonical, fully-defaulted, JSON-serialisable nested dict; ``from_dict`` round-trips it."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {name: thaw(value) for name, value in fields.items() if value is not None}

    def to_toml(self) -> str:
        """The spec as TOML text (every table it has, the grid's axes in order; tomli-w's writer: floats as
        their exact repr, booleans as true / false, strings escaped as TOML requires), which
        ``from_toml_text`` reads back to an equal spec (the same fingerprint)."""
        return tomli_w.dumps(self.to_dict())

    def fingerprint(self) -> str:
        """sha256 hex of the canonical JSON (sorted keys). Sorting loses the order of the grid axes, which
        decides the cell numbering, so the axis names in order are hashed along."""
        return self._fingerprint

    def _hash_canonical(self) -> str:
        canonical = [self.to_dict(), list(self.sources.axes)]
        return hashlib.sha256(json.dumps(canonical, sort_keys=True, separators=(",", ":")).encode()).hexdigest()

    def __eq__(self, other):
        return isinstance(other, SweepSpec) and self.fingerprint() == other.fingerprint()

    def __hash__(self):
        return hash(self.fingerprint())

    def __repr__(self):
        return f"SweepSpec.from_dict({self.to_dict()!r})"

    # -- static properties for the engine ------------------------------------------------------------

    @property
    def form(self) -> str:
        """``"continuous"`` (a, b, tau or d) or ``"discrete"`` (phi, gamma1, gamma2, d)."""
        return self._parsed.form

    @property
    def plant_model(self) -> str:
        """``plant.model``: ``"first_order"`` (4), the default, ``"actuator_lag"`` or ``"state_space"``."""
        return self._parsed.model

    @property
    def sources(self) -> Draws:
        """Where each sampled quantity comes from: ``sources.axes`` (grid axes, in TOML order) and
        ``sources.dists`` (distributions and fixed values)."""
        return self._parsed.draws

    @property
    def grid_axes(self) -> tuple[tuple[str, tuple], ...]:
        """``((name, values), ...)`` in TOML order; empty without a grid."""
        return tuple((name, axis.params) for name, axis in self.sources.axes.items())

    @property
    def n_cells(self) -> int:
        return math.prod(len(values) for _, values in self.grid_axes)

    @property
    def replicates(self) -> int:
        """Draws per grid cell (``n_draws`` without a grid)."""
        return self._parsed.replicates

    @property
    def p_max(self) -> int:
        """The largest p any draw can have."""
        return int(self.sources.largest("p"))

    @property
    def d_max(self) -> int:
        """An upper bound on the plant delay d of every draw (exact, or one too large when the largest
        delay is an excluded upper end of a uniform range)."""
        largest = self.sources.largest
        if self.form == "discrete":
            return int(largest("d"))
        if "tau" in self.sources:
            tau_max = largest("tau")
        else:
            tau_max = (largest("d") + largest("delay_fraction")) * self.T
        return int(delay_bound_steps(tau_max, self.T))

    @property
    def theta0(self) -> tuple[float, ...] | NominalTheta0 | None:
        """The initial estimate: a fixed vector, a ``NominalTheta0`` (``regulator.theta0 = { nominal = {...} }``
        with the spec's T), or None for the paper's ``[0.1, 0.4, ..., 0.4]``."""
        return initial_estimate(self.regulator.get("theta0"), self.T)

    @property
    def scenario(self) -> Scenario:
        """The static kernel choices: controller, regulator options, which stresses (``jaxdelay.options``)."""
        return self._parsed.scenario

    @property
    def parsed_variants(self) -> tuple:
        """The ``jaxdelay.study.parse.Variant`` s of ``[[variants]]``, in order; empty without."""
        return self._parsed.variants

    def refuse_variants(self, what: str) -> None:
        """``ValueError`` if the spec has ``[[variants]]``: ``what`` runs one controller per draw."""
        if self.parsed_variants:
            raise ValueError(
                f"{what} takes a spec without [[variants]] (one row per draw): choose one of "
                f"{list(self.variant_names)} with --variant NAME (SweepSpec.variant_spec(NAME))"
            )

    def variant_spec(self, name: str) -> SweepSpec:
        """The spec without ``[[variants]]`` that runs variant ``name`` alone: the same draws with its
        controller, ``d_hat``, regulator options, ``theta0``, ``P0`` and ``[stress]`` values, and a whole-number
        ``p`` as ``regulator.p``; the sweep of it gives that variant's rows of this spec's sweep.

        ``ValueError`` for a name the spec does not list, and for a variant whose bound is the draw's own
        delay (``p = "d"``) or that changes ``p`` where ``p`` is a grid axis: no spec without variants says so.
        """
        if name not in self.variant_names:
            raise ValueError(f"variant must be one of {list(self.variant_names)}, got {name!r}")
        variant = thaw(self.variants[self.variant_names.index(name)])
        if variant.get("p") == "d" or ("p" in variant and "p" in self.sources.axes):
            why = 'p = "d", the draw\'s own delay' if variant.get("p") == "d" else "a p of its own on a grid axis p"
            raise ValueError(
                f"variant {name!r} has {why}: only a sweep with [[variants]] runs it; choose another variant"
            )
        del variant["name"]
        changes = {"variants": None, "controller": variant.pop("controller"), "d_hat": variant.pop("d_hat", None)}
        if "p" in variant:
            changes["regulator.tau_p"] = None
        # The rest are the regulator options, theta0, P0 and the stress values it overrides, each at its own key.
        changes.update({QUANTITIES[k].key if k in QUANTITIES else f"regulator.{k}": v for k, v in variant.items()})
        return self.evolve(changes)

    @property
    def variant_names(self) -> tuple[str, ...]:
        """The variants' names (the ``variant`` column indexes them); empty without ``[[variants]]``."""
        return tuple(v.name for v in self._parsed.variants)

    @property
    def history_length(self) -> int:
        """Past inputs the plant keeps: the largest delay before and after a change, or of a packet (in any
        variant), plus 2."""
        delays = ("d_after", "jitter_hi", "ramp_from", "ramp_to")  # every delay a packet may have
        after = [int(self.sources.largest(name)) for name in delays if name in self.sources]
        after += [int(dist.bounds()[1]) for v in self.parsed_variants for name, dist in v.sampled if name in delays]
        return max([self.d_max, *after]) + 2

    @property
    def options(self) -> Options:
        """The regulator's static kernel choices (``projection``, ``rls``)."""
        return self.scenario.options

    @property
    def noise_draw(self) -> int | None:
        """``stress.noise_draw``: the draw index whose random streams (measurement noise, jitter, a random
        disturbance) every draw sees, or None (each draw its own)."""
        return None if self.stress is None else self.stress.get("noise_draw")

    @property
    def sensitivity_threshold(self) -> float | None:
        """``sensitivity.peak_ratio_above``, or None when the rounding-sensitivity re-runs are off."""
        return None if self.sensitivity is None else self.sensitivity["peak_ratio_above"]

    @property
    def settle_tol(self) -> float | None:
        """``metrics.settle_tol`` (a ``settle_pct`` is read as ``settle_pct / 100``); None with ``settle_abs``."""
        return self.metrics.get("settle_tol")

    @property
    def settle_abs(self) -> float | None:
        """``metrics.settle_abs``, the absolute settling band ``|x| <= settle_abs``, or None (relative)."""
        return self.metrics.get("settle_abs")

    @property
    def divergence_bound(self) -> float:
        return self.metrics["divergence_bound"]

    @property
    def after_bound(self) -> bool:
        """``metrics.after_bound``: whether the sweep writes the ``after_bound`` and ``overflow_step`` columns."""
        return self.metrics.get("after_bound", False)

    # -- sampling ------------------------------------------------------------------------------------

    def sample(self, indices) -> dict[str, jax.Array]:
        """Per-draw columns for the draw indices ``indices`` (shape ``(C,)``); pure and traceable.

        Always ``phi, gamma1, gamma2`` (float64), ``d`` (int64), ``x0``, ``p`` (int64), ``phi_min``,
        ``gamma_min``, ``P0``, ``k0`` (int64) and ``cell`` (int64); in the continuous form also ``a, b,
        tau`` (and ``delay_fraction`` when the delay is given as d + delay_fraction).
        """
        indices = jnp.asarray(indices)
        if indices.ndim != 1:
            raise ValueError(f"indices must be a 1-D array of draw indices, got shape {indices.shape}")
        return compiled_sampler(self)(indices.astype(jnp.int64))


#: The embedded default study of ``jaxdelay sweep`` (the packaged file ``jaxdelay/study/default.toml``).
DEFAULT_SPEC_TOML = resources.files("jaxdelay.study").joinpath("default.toml").read_text(encoding="utf-8")


def default_spec() -> SweepSpec:
    """The embedded default study (``DEFAULT_SPEC_TOML``)."""
    return SweepSpec.from_toml_text(DEFAULT_SPEC_TOML, "default")
