"""Drawing a spec's per-draw columns: pure, traceable, and compiled once per spec.

Draw ``i`` uses only ``draw_key = fold_in(key(seed), i)``, and each random quantity its own
``fold_in(draw_key, QUANTITY_ID[name])`` (``jaxdelay.study.schema``): a draw's value of one quantity does
not depend on the chunk it is computed in, nor on which other quantities are random.
"""

from __future__ import annotations

import functools
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxdelay.model.plant import PLANT_MODELS, state_space_zoh, zoh
from jaxdelay.study.schema import MODEL_QUANTITIES, POLES, QUANTITY_ID, STRESS_QUANTITIES, ZEROS, Distribution

__all__ = [
    "columns",
    "compiled_given",
    "compiled_overrides",
    "compiled_sampler",
    "derived",
    "draw",
    "given",
    "sample_quantity",
    "sampled_plant",
]


def sample_quantity(dist: Distribution, key):
    """One draw of ``dist`` (a scalar array), pure and traceable; ``key`` is unused (may be None) when fixed."""
    dtype = jnp.int64 if dist.integer else jnp.float64
    if dist.kind == "fixed":
        return jnp.asarray(dist.params[0], dtype)
    if dist.kind == "choice":
        return jnp.asarray(dist.params, dtype)[jax.random.randint(key, (), 0, len(dist.params))]
    lo, hi = dist.params
    if dist.kind == "integers":
        return jax.random.randint(key, (), lo, hi + 1, jnp.int64).astype(dtype)
    if dist.kind == "uniform":
        x = jax.random.uniform(key, (), jnp.float64, lo, hi)
    else:
        x = jnp.exp(jax.random.uniform(key, (), jnp.float64, math.log(lo), math.log(hi)))
    return jnp.clip(x, lo, np.nextafter(hi, lo))  # exactly [lo, hi), whatever the rounding


def draw(i, *, seed: int, replicates: int, sources, form: str, T: float) -> dict:
    """The columns of draw ``i`` (see ``SweepSpec.sample``); ``sources`` is the spec's ``parse.Draws``."""
    draw_key = jax.random.fold_in(jax.random.key(seed), i)
    cell = i // replicates
    v = {}
    axes = sources.axes
    if axes:
        where = jnp.unravel_index(cell, tuple(len(axis.params) for axis in axes.values()))
        for (name, axis), j in zip(axes.items(), where, strict=True):
            v[name] = jnp.asarray(axis.params, jnp.int64 if axis.integer else jnp.float64)[j]
    v.update(_sampled(draw_key, sources.dists.items()))
    return columns(v, cell, form=form, T=T)


def _sampled(draw_key, dists) -> dict:
    """Each ``(name, Distribution)`` of ``dists`` drawn from its own subkey of ``draw_key``."""
    return {
        name: sample_quantity(dist, jax.random.fold_in(draw_key, QUANTITY_ID[name]) if dist.random else None)
        for name, dist in dists
    }


@functools.lru_cache(maxsize=64)
def compiled_overrides(seed: int, dists: tuple):
    """Draw indices -> the quantities ``dists`` (``((name, Distribution), ...)``: a ``[[variants]]`` entry's
    P0 and stress overrides), each from the subkey the full sampler gives it, so a variant's value of a quantity is
    the one a spec setting it so would draw; compiled, shared by equal arguments."""
    return jax.jit(jax.vmap(lambda i: _sampled(jax.random.fold_in(jax.random.key(seed), i), dists)))


def given(values: dict, *, sources, form: str, T: float) -> dict:
    """The columns of one draw whose random quantities take ``values`` (name -> scalar, every random quantity
    of ``sources``, in its dtype) and whose fixed ones their spec values: the path for draws chosen outside
    the sampler (``jaxdelay.study.sobol``), through the same ``columns``. No grid: ``cell`` is 0."""
    v = {name: values[name] if dist.random else sample_quantity(dist, None) for name, dist in sources.dists.items()}
    return columns(v, jnp.zeros((), jnp.int64), form=form, T=T)


def columns(v: dict, cell, *, form: str, T: float) -> dict:
    """A draw's columns from the values of its quantities ``v``: the plant (5) by ZOH in the continuous form
    (``tau`` from ``d + delay_fraction`` when given so), in the documented order (``SweepSpec.sample``)."""
    names = ("phi", "gamma1", "gamma2", "d", "x0", "p", "phi_min", "gamma_min", "P0", "k0", "cell")
    names += tuple(n for n in STRESS_QUANTITIES if n in v)
    names += tuple(n for model in MODEL_QUANTITIES.values() for n in model if n in v)
    if form == "continuous":
        names += ("a", "b", "tau", "delay_fraction") if "delay_fraction" in v else ("a", "b", "tau")
    v = derived(v, form=form, T=T)
    v["cell"] = cell
    return {name: v[name] for name in names}


def derived(values: dict, *, form: str, T: float) -> dict:
    """A draw's quantity values with the columns that follow from them: in the continuous form ``tau``
    (``(d + delay_fraction) T`` when the delay is given that way) and the sampled plant (5) by ``zoh``.

    Pure, traceable and elementwise (any array shape), and differentiable in ``a``, ``b``, ``tau`` and
    ``delay_fraction`` (``d`` stays whole: it is re-derived from ``tau`` by a floor). ``draw`` and the
    worst-case search (``jaxdelay.falsify.worst``) share it, so a searched plant is sampled as a drawn one.
    """
    v = dict(values)
    if form == "continuous":
        if "delay_fraction" in v:
            v["tau"] = (v["d"].astype(jnp.float64) + v["delay_fraction"]) * T
        plant = zoh(v["a"], v["b"], v["tau"], T)
        v.update(phi=plant.phi, gamma1=plant.gamma1, gamma2=plant.gamma2, d=plant.d)
    return v


# Compiled once per number of extra sections: the sampling of every draw of a chunk in one call.
_state_space_zohs = jax.jit(jax.vmap(state_space_zoh, in_axes=(0, 0, 0, None, 0, 0)))


def sampled_plant(columns: dict, model: str, T: float):
    """The higher-order plant of each draw (``jaxdelay.model.plant.SampledStateSpace``, batch-first) from its
    sampled columns, by exact zero-order hold (``van_loan``); None for ``model = "first_order"``, whose plant (5)
    is the columns ``phi, gamma1, gamma2``. Sampled once per draw, never per step.

    ``actuator_lag``: one section with pole ``-1 / t_a`` and no zero; ``state_space``: section i has ``pole_i``
    and, where given, ``zero_i`` (``jaxdelay.model.plant.cascade``)."""
    if model == PLANT_MODELS[0]:
        return None
    a, b, tau = (jnp.asarray(columns[name], jnp.float64) for name in ("a", "b", "tau"))
    if model == "actuator_lag":
        poles = (-1.0 / jnp.asarray(columns["t_a"], jnp.float64))[:, None]
        inverse_zeros = jnp.zeros_like(poles)
    else:
        sections = [i for i, pole in enumerate(POLES) if pole in columns]
        poles = jnp.zeros((a.shape[0], len(sections)))
        inverse_zeros = jnp.zeros_like(poles)
        for i in sections:
            poles = poles.at[:, i].set(columns[POLES[i]])
            if ZEROS[i] in columns:
                inverse_zeros = inverse_zeros.at[:, i].set(1.0 / jnp.asarray(columns[ZEROS[i]], jnp.float64))
    plant, _ = _state_space_zohs(a, b, tau, T, poles, inverse_zeros)
    return jax.device_get(plant)


@functools.lru_cache(maxsize=16)
def compiled_given(spec):
    """``given`` for a ``SweepSpec``, vmapped over a leading draw axis of ``values`` and compiled (as
    ``compiled_sampler``, so that the plant's ZOH rounds as the sweep's does)."""
    return jax.jit(jax.vmap(partial(given, sources=spec.sources, form=spec.form, T=spec.T)))


@functools.lru_cache(maxsize=16)
def compiled_sampler(spec):
    """The compiled sampler of a ``SweepSpec`` (draw indices -> columns), shared by equal specs. Always
    compiled, also when called eagerly: XLA rewrites some float expressions (``(d + f) T / T`` to ``d + f``,
    ``tau - d T`` to a fused multiply-add), so an op-by-op evaluation could differ from a jitted one in the
    last bits."""
    return jax.jit(
        jax.vmap(
            partial(draw, seed=spec.seed, replicates=spec.replicates, sources=spec.sources, form=spec.form, T=spec.T)
        )
    )
