"""jaxdelay.spec: the sweep specification (TOML / dict / SweepSpec), its checks and its sampling."""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import math
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

import jaxdelay
from jaxdelay import paper
from jaxdelay.model.plant import delay_bound_steps, zoh
from jaxdelay.study.schema import QUANTITIES, QUANTITY_ID
from jaxdelay.study.spec import DEFAULT_SPEC_TOML, SweepSpec, default_spec
from jaxdelay.testing import sweep_specs

BASE = {
    "seed": 0,
    "n_steps": 50,
    "T": 0.1,
    "n_draws": 100,
    "x0": {"uniform": [-5.0, 5.0]},
    "plant": {"a": {"uniform": [-1.0, 1.0]}, "b": {"uniform": [0.5, 2.0]}, "tau": {"uniform": [0.0, 0.45]}},
    "regulator": {"p": 5},
}


class _Delete:
    """Marks a key to remove from the base spec; a fixed repr keeps test ids the same in every process."""

    def __repr__(self):
        return "DELETE"


DELETE = _Delete()
D_FORM = {"plant.tau": DELETE, "plant.d": {"integers": [0, 3]}, "plant.delay_fraction": {"uniform": [0.0, 1.0]}}
DISCRETE = {
    "plant": {
        "phi": {"uniform": [0.9, 1.1]},
        "gamma1": 1.0,
        "gamma2": {"uniform": [0.0, 1.5]},
        "d": {"integers": [0, 4]},
    }
}

EXAMPLE_TOML = """
seed = 3
n_steps = 500
T = 0.1

[plant]
a = { uniform = [-1.0, 1.0] }
b = { log_uniform = [0.5, 2.0] }
tau = { uniform = [0.0, 0.45] }

[regulator]
phi_min = 0.5
gamma_min = 0.01
P0 = { choice = [1.0, 5.0] }
k0 = { integers = [0, 3] }

[metrics]
settle_tol = 1e-4

[grid]
replicates = 7
p = [4, 5, 6]
x0 = [-1.0, 2.0]
"""


def edited(changes: dict, base: dict = BASE) -> dict:
    """``base`` with dotted keys set (or removed with DELETE); a non-dotted dict value replaces a section."""
    out = copy.deepcopy(base)
    for dotted, value in changes.items():
        *path, last = dotted.split(".")
        node = out
        for part in path:
            node = node.setdefault(part, {})
        if value is DELETE:
            node.pop(last, None)
        else:
            node[last] = copy.deepcopy(value)
    return out


def spec(changes: dict | None = None, base: dict = BASE) -> SweepSpec:
    return SweepSpec.from_dict(edited(changes or {}, base))


def columns(s: SweepSpec, n: int | None = None) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in s.sample(jnp.arange(s.n_draws if n is None else n)).items()}


# ----------------------------------------------------------------------------------------------------
# Canonical form, round trips, fingerprints.
# ----------------------------------------------------------------------------------------------------

VARIANTS = {
    "base": {},
    "tau_p": {"regulator.p": DELETE, "regulator.tau_p": 0.45},
    "d_form": D_FORM,
    "d_form_default_fraction": {"plant.tau": DELETE, "plant.d": 2},
    "discrete": DISCRETE,
    "theta0": {"regulator.p": 2, "regulator.theta0": [0.1, 0.4, 0.4, 0.4, 0.4]},
    "grid": {
        "n_draws": DELETE,
        "grid": {"replicates": 3, "p": [1, 2], "tau": [0.0, 0.15, 0.3]},
        "regulator.p": DELETE,
        "plant.tau": DELETE,
    },
    "grid_x0": {"x0": DELETE, "grid": {"replicates": 2, "x0": [1.0, -2.0]}, "n_draws": 4},
}


@pytest.mark.parametrize("name", VARIANTS)
def test_round_trip_to_dict_from_dict(name):
    s = spec(VARIANTS[name])
    d = s.to_dict()
    assert json.loads(json.dumps(d)) == d  # JSON-serialisable as it is
    again = SweepSpec.from_dict(d)
    assert again == s and hash(again) == hash(s)
    assert again.to_dict() == d
    assert again.fingerprint() == s.fingerprint()
    assert list(again.grid_axes) == list(s.grid_axes)
    assert s.replace() == s


def test_round_trip_from_toml_file_text_and_keywords(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text(EXAMPLE_TOML)
    from_file = SweepSpec.from_toml(path)
    from_text = SweepSpec.from_toml_text(EXAMPLE_TOML)
    from_keywords = SweepSpec(**tomllib.loads(EXAMPLE_TOML))
    assert from_file == from_text == from_keywords
    assert SweepSpec.from_dict(from_file.to_dict()).fingerprint() == from_file.fingerprint()
    d = from_file.to_dict()
    assert d["n_draws"] == 3 * 2 * 7 == from_file.n_draws
    assert d["grid"] == {"replicates": 7, "p": [4, 5, 6], "x0": [-1.0, 2.0]}
    assert "x0" not in d  # it is a grid axis
    assert d["regulator"] == {
        "phi_min": 0.5,
        "gamma_min": 0.01,
        "P0": {"choice": [1.0, 5.0]},
        "k0": {"integers": [0, 3]},
    }


def test_defaults_are_filled_in():
    d = spec().to_dict()
    assert d["metrics"] == {"settle_tol": 1e-3, "divergence_bound": 1e12}
    assert d["regulator"] == {
        "p": 5,
        "phi_min": paper.PHI_MIN,
        "gamma_min": paper.GAMMA_MIN,
        "P0": paper.P0,
        "k0": paper.K0,
    }
    bare = SweepSpec(n_draws=5, x0=2, plant={"a": 0, "b": 1, "tau": 0}, regulator={"p": 0}).to_dict()
    assert (bare["seed"], bare["n_steps"], bare["T"], bare["x0"]) == (0, 500, 0.1, 2.0)
    assert spec(D_FORM).to_dict()["plant"]["delay_fraction"] == {"uniform": [0.0, 1.0]}
    assert spec({"plant.tau": DELETE, "plant.d": 2}).to_dict()["plant"] == {
        "a": {"uniform": [-1.0, 1.0]},
        "b": {"uniform": [0.5, 2.0]},
        "d": 2,
        "delay_fraction": 0.0,
    }
    tau_p = spec(VARIANTS["tau_p"]).to_dict()["regulator"]
    assert tau_p["tau_p"] == 0.45 and "p" not in tau_p


def test_canonical_form_ignores_int_versus_float():
    a = spec({"x0": 2, "plant.b": {"uniform": [1, 2]}, "T": 0.1, "regulator.P0": 5})
    b = spec({"x0": 2.0, "plant.b": {"uniform": [1.0, 2.0]}, "T": 0.1, "regulator.P0": 5.0, "regulator.p": 5.0})
    assert a == b and a.fingerprint() == b.fingerprint()
    assert isinstance(a.to_dict()["x0"], float) and isinstance(b.to_dict()["regulator"]["p"], int)


@pytest.mark.parametrize(
    "changes",
    [
        {"seed": 1},
        {"n_steps": 51},
        {"T": 0.2},
        {"n_draws": 101},
        {"x0": 2.0},
        {"plant.a": {"uniform": [-1.0, 1.5]}},
        {"plant.a": {"log_uniform": [0.5, 1.0]}},
        {"regulator.p": 6},
        {"regulator.k0": 1},
        {"regulator.theta0": [0.1] * 8},
        {"metrics.settle_tol": 1e-4},
        {"metrics.divergence_bound": 1e10},
        {"regulator.p": DELETE, "regulator.tau_p": 0.5},
    ],
    ids=repr,
)
def test_different_specs_differ_in_fingerprint(changes):
    assert spec(changes).fingerprint() != spec().fingerprint()
    assert spec(changes) != spec()


def test_grid_axis_order_changes_the_fingerprint():
    common = {"n_draws": DELETE, "regulator.p": DELETE, "plant.tau": DELETE}
    pd = spec({**common, "grid": {"replicates": 2, "p": [1, 2], "tau": [0.0, 0.1]}})
    dp = spec({**common, "grid": {"replicates": 2, "tau": [0.0, 0.1], "p": [1, 2]}})
    assert pd.to_dict() == dp.to_dict()  # as dicts they compare equal ...
    assert pd.fingerprint() != dp.fingerprint() and pd != dp  # ... but the cells are numbered differently
    assert [n for n, _ in pd.grid_axes] == ["p", "tau"] and [n for n, _ in dp.grid_axes] == ["tau", "p"]


def test_fields_are_read_only_and_replace_revalidates():
    s = spec()
    with pytest.raises(TypeError):
        s.plant["a"] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.seed = 2
    assert s.replace(seed=4).seed == 4 and s.replace(seed=4) != s
    with pytest.raises(ValueError, match="seed"):
        s.replace(seed=-1)


# ----------------------------------------------------------------------------------------------------
# Deriving a spec (evolve) and writing it (to_toml).
# ----------------------------------------------------------------------------------------------------

#: A spec with a setting in every table: controller options, theta0, stresses, metrics, sensitivity, a grid.
RICH = {
    "seed": 5,
    "n_steps": 40,
    "T": 0.05,
    "controller": "multi_model",
    "x0": {"uniform": [-2.0, 2.0]},
    "plant": {"a": {"uniform": [0.0, 0.5]}, "b": 3.0, "d": {"integers": [0, 3]}, "delay_fraction": 0.25},
    "regulator": {
        "p": 3,
        "P0": {"log_uniform": [1.0, 50.0]},
        "theta0": {"nominal": {"a": 0.2, "b": 3.0}},
        "project_theta0": False,
        "forgetting": 0.7,
        "hysteresis": 0.0,
    },
    "stress": {"noise_std": 0.01, "u_max": {"uniform": [2.0, 6.0]}, "drift": 0.1, "noise_draw": 7},
    "metrics": {"settle_tol": 1e-4, "lyapunov": False},
    "sensitivity": {"peak_ratio_above": 100.0},
    "grid": {"replicates": 2, "k0": [0, 2], "gamma_min": [0.01, 0.1]},
}


def test_evolve_sets_nested_keys_and_carries_everything_else():
    rich = SweepSpec.from_dict(RICH)
    derived = rich.evolve({"plant.a": 0.125, "regulator.P0": 5.0, "stress.u_max": 4.0, "grid.replicates": 3})
    expected = copy.deepcopy(RICH)
    expected["plant"]["a"], expected["regulator"]["P0"], expected["stress"]["u_max"] = 0.125, 5.0, 4.0
    expected["grid"]["replicates"] = 3
    assert derived == SweepSpec.from_dict(expected)
    assert derived.n_draws == 4 * 3 and [n for n, _ in derived.grid_axes] == ["k0", "gamma_min"]
    # the top-level fields as keywords; None removes (the grid, and with it the axes' quantities go elsewhere)
    flat = rich.evolve({"regulator.k0": 1, "regulator.gamma_min": 0.01}, grid=None, n_draws=6)
    expected = copy.deepcopy(RICH)
    del expected["grid"]
    expected.update(n_draws=6, regulator={**RICH["regulator"], "k0": 1, "gamma_min": 0.01})
    assert flat == SweepSpec.from_dict(expected) and flat.grid is None
    assert flat.scenario == rich.scenario and flat.theta0 == rich.theta0 and flat.noise_draw == 7
    # a mapping replaces its table whole; a key of an absent table creates it; removing an absent key is no change
    assert rich.evolve(stress={"noise_std": 0.5}).stress == {"noise_std": 0.5}
    assert spec().evolve({"stress.u_max": 2.0}).scenario.saturation
    assert spec().evolve({"stress.u_max": None, "sensitivity.peak_ratio_above": None}) == spec()
    assert spec().evolve({"regulator.p": None, "regulator.tau_p": 0.5}).p_max == 5
    assert spec().replace(seed=3) == spec().evolve(seed=3) == spec({"seed": 3})


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"x0.uniform": [0.0, 1.0]}, r"x0\.uniform: x0 is 2\.0, not a table"),
        ({"regulator.p.integers": [0, 1]}, r"regulator\.p\.integers: regulator\.p is 5, not a table"),
        ({"plant.zeta": 1.0}, r"plant\.zeta is not a known key"),
        ({"regulator.forgetting": 0.5}, r"regulator\.forgetting = 0\.5 has no meaning with controller = 'paper'"),
        ({"regulator.p": None}, r"regulator\.p and regulator\.tau_p: give exactly one"),
        ({"": 1}, r"a key to change must be a dotted name"),
        ({3: 1}, r"a key to change must be a dotted name"),
    ],
)
def test_evolve_errors_name_the_key(changes, match):
    with pytest.raises(ValueError, match=match):
        spec({"x0": 2.0}).evolve(changes)


def test_evolve_refuses_a_key_given_twice():
    with pytest.raises(ValueError, match="n_draws is given twice"):
        spec().evolve({"n_draws": 3}, n_draws=4)


def test_noise_draw_replays_one_draws_noise_in_every_draw():
    """With stress.noise_draw = i every draw measures the noise of draw i: four draws of one fixed plant are then
    equal, bit for bit, to draw i of the spec without it, whose own four draws differ (their noise does)."""
    noisy = spec({"n_draws": 4, "n_steps": 40, "x0": 2.0, "plant": {"a": 0.3, "b": 1.0, "tau": 0.15}}).evolve(
        {"stress.noise_std": 0.05}
    )
    own = jaxdelay.run_sweep(noisy, None, progress=False).columns
    pinned = jaxdelay.run_sweep(noisy.evolve({"stress.noise_draw": 2}), None, progress=False).columns
    assert len(set(own["final_abs_x"].tolist())) == 4
    for name, column in pinned.items():
        if name != "draw":
            np.testing.assert_array_equal(column, np.repeat(own[name][2:3], 4, axis=0), err_msg=name)
    assert "noise_draw" not in noisy.to_dict()["stress"]  # absent from the canonical form unless set


@settings(max_examples=150, deadline=None)
@given(sweep_specs())
def test_to_toml_reads_back_to_the_same_spec(s):
    text = s.to_toml()
    again = SweepSpec.from_toml_text(text)
    assert again == s and list(again.grid_axes) == list(s.grid_axes), text
    # every value exactly, with its type (1 and 1.0 differ in JSON): floats as their repr, booleans, strings
    assert json.dumps(tomllib.loads(text), sort_keys=True) == json.dumps(s.to_dict(), sort_keys=True)


@pytest.mark.parametrize(
    "s",
    [default_spec(), SweepSpec.from_dict(RICH), spec(VARIANTS["theta0"]).evolve(d_hat=1, controller="fixed_delay_rls")],
    ids=["default", "rich", "fixed_delay_rls"],
)
def test_to_toml_writes_every_table(s):
    text = s.to_toml()
    assert SweepSpec.from_toml_text(text) == s
    loaded = tomllib.loads(text)
    assert set(loaded) == set(s.to_dict())
    assert list(loaded.get("grid", {})) == list(s.to_dict().get("grid", {}))  # the axes in order


def test_to_toml_writes_booleans_strings_and_exact_floats():
    s = SweepSpec.from_dict(RICH).evolve(
        {"plant.b": 0.1 + 0.2, "regulator.hysteresis": 5e-324},
        variants=[{"name": "\u00fcber", "project_theta0": True, "forgetting": 0.9}],
    )
    text = s.to_toml()
    assert "b = 0.30000000000000004" in text and "hysteresis = 5e-324" in text
    assert "lyapunov = false" in text and "project_theta0 = false" in text
    assert 'controller = "multi_model"' in text and '"\u00fcber"' in text
    assert SweepSpec.from_toml_text(text) == s


@settings(max_examples=4, deadline=None)
@given(sweep_specs(max_draws=4, max_steps=40, max_p=3, variants=False))
def test_a_spec_read_back_from_its_toml_sweeps_bit_for_bit_the_same(s):
    first = jaxdelay.run_sweep(s, None, progress=False).columns
    again = jaxdelay.run_sweep(SweepSpec.from_toml_text(s.to_toml()), None, progress=False).columns
    assert list(first) == list(again)
    for name in first:
        assert first[name].dtype == again[name].dtype and first[name].tobytes() == again[name].tobytes(), name


# ----------------------------------------------------------------------------------------------------
# Errors.
# ----------------------------------------------------------------------------------------------------

GRID = {"n_draws": DELETE, "regulator.p": DELETE, "grid": {"replicates": 2, "p": [1, 2], "d": [0, 1]}}
GRID_D = {**GRID, "plant.tau": DELETE}

ERRORS = [
    # unknown keys, at every level, listing the allowed ones
    ({"sed": 1}, r"sed is not a known key; allowed .*seed, n_steps"),
    ({"plant.alpha": 1.0}, r"plant\.alpha .*allowed.*a, b, tau"),
    ({"regulator.pp": 1}, r"regulator\.pp .*allowed.*tau_p"),
    ({"metrics.tol": 0.1}, r"metrics\.tol .*allowed.*settle_tol"),
    ({**GRID_D, "grid.tau_p": [0.1]}, r"grid\.tau_p .*allowed.*replicates"),
    ({"plant.a": {"normal": [0.0, 1.0]}}, r"plant\.a .*uniform"),
    ({"plant.a": {"uniform": [0.0, 1.0], "choice": [1.0]}}, r"plant\.a"),
    # wrong types
    ({"seed": "0"}, r"seed must be a whole number in \[0, "),
    ({"seed": -1}, r"seed"),
    ({"n_steps": 1.5}, r"n_steps"),
    ({"n_steps": 0}, r"n_steps must be a whole number in \[1, 100000000\]"),
    ({"T": 0.0}, r"T must be > 0"),
    ({"T": "0.1"}, r"T must be > 0"),
    ({"n_draws": 0}, r"n_draws"),
    ({"n_draws": True}, r"n_draws"),
    ({"plant": 3}, r"plant must be a table"),
    ({"regulator": [1]}, r"regulator must be a table"),
    ({"plant.a": "1"}, r"plant\.a"),
    ({"plant.a": True}, r"plant\.a"),
    ({"plant.a": [0.0, 1.0]}, r"plant\.a"),
    ({"plant.a": float("nan")}, r"plant\.a"),
    ({"x0": float("inf")}, r"x0"),
    ({"plant.b": {"uniform": "0, 1"}}, r"plant\.b must be a list"),
    ({"plant.b": {"uniform": [0.0, 1.0, 2.0]}}, r"plant\.b: uniform takes \[lo, hi\]"),
    ({"regulator.p": 2.5}, r"regulator\.p must be a whole number"),
    ({"regulator.p": {"uniform": [1, 5]}}, r"regulator\.p must be a whole number or .*integers.*choice"),
    ({"regulator.k0": {"log_uniform": [1, 5]}}, r"regulator\.k0"),
    ({"regulator.k0": {"choice": [0, 1.5]}}, r"regulator\.k0 must be a whole number"),
    ({"regulator.p": {"integers": [0.5, 3]}}, r"regulator\.p must be a whole number"),
    # empty ranges
    ({"plant.a": {"uniform": [1.0, 1.0]}}, r"plant\.a: uniform range \[1.0, 1.0\] is empty"),
    ({"plant.a": {"uniform": [2.0, 1.0]}}, r"plant\.a: uniform range .* is empty"),
    ({"regulator.p": {"integers": [3, 2]}}, r"regulator\.p: integers range \[3, 2\] is empty"),
    ({"plant.b": {"choice": []}}, r"plant\.b: choice needs at least one value"),
    ({"regulator.P0": {"log_uniform": [0.0, 1.0]}}, r"regulator\.P0: log_uniform needs 0 < lo < hi"),
    ({"plant.b": {"log_uniform": [-1.0, 1.0]}}, r"plant\.b: log_uniform needs 0 < lo"),
    # support violations
    ({"plant.tau": {"uniform": [-0.1, 0.4]}}, r"plant\.tau must be >= 0"),
    ({"plant.tau": -0.1}, r"plant\.tau must be >= 0"),
    ({**DISCRETE, "plant.d": -1}, r"plant\.d must be >= 0"),
    ({**D_FORM, "plant.delay_fraction": 1.0}, r"plant\.delay_fraction must be in \[0, 1\)"),
    ({**D_FORM, "plant.delay_fraction": {"choice": [0.0, 1.0]}}, r"plant\.delay_fraction must be in \[0, 1\)"),
    ({**D_FORM, "plant.delay_fraction": {"uniform": [0.0, 1.5]}}, r"plant\.delay_fraction must be in \[0, 1\)"),
    ({"regulator.phi_min": 0.0}, r"regulator\.phi_min must be > 0"),
    ({"regulator.gamma_min": {"uniform": [0.0, 0.1]}}, r"regulator\.gamma_min must be > 0"),
    ({"regulator.P0": -5.0}, r"regulator\.P0 must be > 0"),
    ({"regulator.p": {"integers": [-1, 3]}}, r"regulator\.p must be >= 0"),
    ({"regulator.k0": {"choice": [-1, 0]}}, r"regulator\.k0 must be >= 0"),
    ({"metrics.settle_tol": 1.0}, r"metrics\.settle_tol must be in \(0, 1\)"),
    ({"metrics.settle_tol": 0.0}, r"metrics\.settle_tol must be in \(0, 1\)"),
    ({"metrics.divergence_bound": 0.0}, r"metrics\.divergence_bound must be > 0"),
    ({"metrics.divergence_bound": float("inf")}, r"metrics\.divergence_bound"),
    ({"plant.a": 8000.0}, r"plant\.a: a \* T reaches"),
    # p versus tau_p
    ({"regulator.tau_p": 0.5}, r"regulator\.p and regulator\.tau_p: give exactly one .*both"),
    ({"regulator.p": DELETE}, r"regulator\.p and regulator\.tau_p: give exactly one .*neither"),
    ({"regulator": DELETE}, r"regulator\.p and regulator\.tau_p"),
    ({**GRID_D, "regulator.tau_p": 0.5}, r"regulator\.tau_p.*both"),
    ({"regulator.p": DELETE, "regulator.tau_p": {"uniform": [0.1, 0.5]}}, r"regulator\.tau_p must be a fixed number"),
    ({"regulator.p": DELETE, "regulator.tau_p": -0.1}, r"regulator\.tau_p must be a fixed number >= 0"),
    # theta0
    ({"regulator.p": {"integers": [1, 3]}, "regulator.theta0": [0.1] * 4}, r"regulator\.theta0 needs a fixed p"),
    ({**GRID_D, "regulator.theta0": [0.1] * 4}, r"regulator\.theta0 needs a fixed p .*grid\.p"),
    ({"regulator.theta0": [0.1] * 7}, r"regulator\.theta0 must have p \+ 3 = 8 entries, got 7"),
    ({"regulator.theta0": 0.1}, r"regulator\.theta0 must be a list"),
    ({"regulator.theta0": [0.1] * 7 + ["x"]}, r"regulator\.theta0 must be a finite real"),
    # plant forms
    ({"plant.phi": 1.05}, r"plant\.a and plant\.phi mix the plant forms"),
    ({**DISCRETE, "plant.delay_fraction": 0.5}, r"plant\.delay_fraction and plant\.phi mix"),
    ({"plant.d": 1}, r"plant\.tau and plant\.d: give either tau or d"),
    ({**GRID}, r"plant\.tau and grid\.d: give either tau or d"),
    ({"plant.delay_fraction": 0.5}, r"plant\.delay_fraction needs plant\.d"),
    ({"plant.a": DELETE}, r"plant\.a is required in the continuous form"),
    ({"plant.b": DELETE}, r"plant\.b is required in the continuous form"),
    ({"plant.tau": DELETE}, r"plant\.tau \(or plant\.d .*\) is required"),
    ({"plant": {"phi": 1.0, "gamma1": 1.0, "d": 0}}, r"plant\.gamma2 is required in the discrete form"),
    ({"plant": {"phi": 1.0, "gamma1": 1.0, "gamma2": 1.0}}, r"plant\.d is required in the discrete form"),
    ({"plant": DELETE}, r"plant is required"),
    ({"x0": DELETE}, r"x0 is required"),
    # bounds contradicting tau_p
    (
        {"regulator.p": DELETE, "regulator.tau_p": 0.4},
        r"plant\.tau: the largest delay tau = 0\.45 exceeds regulator\.tau_p = 0\.4; to study d > p set regulator\.p",
    ),
    (
        {**D_FORM, "regulator.p": DELETE, "regulator.tau_p": 0.35},
        r"plant\.d: the largest delay tau = 0\.4 exceeds regulator\.tau_p = 0\.35; to study d > p set regulator\.p",
    ),
    (
        {**DISCRETE, "regulator.p": DELETE, "regulator.tau_p": 0.35},
        r"plant\.d: largest d = 4 exceeds p = 3 from regulator\.tau_p = 0\.35; to study d > p set regulator\.p",
    ),
    (
        {**GRID_D, "grid.p": DELETE, "regulator.tau_p": 0.05},
        r"grid\.d: the largest delay tau = 0\.1 exceeds regulator\.tau_p",
    ),
    # grid
    (
        {**GRID_D, "n_draws": 9},
        r"n_draws = 9 is inconsistent with the grid: n_cells \* grid.replicates = 4 \* 2 = 8; omit n_draws or give 8",
    ),
    ({**GRID_D, "grid.replicates": 0}, r"grid\.replicates must be a whole number in \[1, "),
    ({**GRID_D, "grid.replicates": DELETE}, r"grid\.replicates is required"),
    ({**GRID_D, "regulator.p": 3}, r"grid\.p: regulator\.p is also set outside the grid"),
    ({**GRID_D, "plant.a": DELETE, "grid.a": [0.0], "x0": 1.0, "plant.x0": 1.0}, r"plant\.x0 is not a known key"),
    ({**GRID_D, "grid.x0": [1.0]}, r"grid\.x0: x0 is also set outside the grid"),
    ({**GRID_D, "grid.d": []}, r"grid\.d must list at least one value"),
    ({**GRID_D, "grid.d": 3}, r"grid\.d must be a list"),
    ({**GRID_D, "grid.b": [{"uniform": [0.5, 1.0]}], "plant.b": DELETE}, r"grid\.b must list fixed values"),
    ({**GRID_D, "grid.d": [0, -1]}, r"grid\.d must be >= 0"),
    ({**GRID_D, "grid.p": [1, 2.5]}, r"grid\.p must be a whole number"),
    # stress.noise_draw
    ({"stress.noise_draw": 3}, r"stress\.noise_draw needs stress\.noise_std"),
    ({"stress.noise_std": 0.1, "stress.noise_draw": -1}, r"stress\.noise_draw must be a whole number in \[0, "),
    ({"stress.noise_std": 0.1, "stress.noise_draw": 2**32}, r"stress\.noise_draw must be a whole number in \[0, "),
    ({"stress.noise_std": 0.1, "stress.noise_draw": {"integers": [0, 3]}}, r"stress\.noise_draw must be a whole"),
]


@pytest.mark.parametrize("changes, match", ERRORS, ids=[m for _, m in ERRORS])
def test_errors_name_the_key(changes, match):
    with pytest.raises(ValueError, match=match):
        spec(changes)


def test_from_dict_rejects_non_mapping_and_unknown_top_level_key():
    with pytest.raises(ValueError, match="the spec must be a table"):
        SweepSpec.from_dict([1, 2])
    with pytest.raises(ValueError, match="plants is not a known key"):
        SweepSpec.from_dict({**BASE, "plants": {}})


def test_toml_syntax_error_names_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("seed = 0\n[plant\na = 1\n")
    with pytest.raises(ValueError, match=r"broken\.toml: invalid TOML"):
        SweepSpec.from_toml(path)
    with pytest.raises(ValueError, match=r"mine: invalid TOML"):
        SweepSpec.from_toml_text("x = ", name="mine")


def test_toml_content_error_names_the_file_and_key(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text(EXAMPLE_TOML.replace("phi_min = 0.5", "phi_min = -0.5"))
    with pytest.raises(ValueError, match=r"study\.toml: regulator\.phi_min must be > 0"):
        SweepSpec.from_toml(path)


# ----------------------------------------------------------------------------------------------------
# Sampling: reproducibility.
# ----------------------------------------------------------------------------------------------------


def _equal(x: dict, y: dict) -> None:
    assert x.keys() == y.keys()
    for k in x:
        np.testing.assert_array_equal(np.asarray(x[k]), np.asarray(y[k]), err_msg=k)
        assert np.asarray(x[k]).dtype == np.asarray(y[k]).dtype, k


# A discrete-form grid over three axes, one of them real: 3 * 2 * 2 cells of 5 draws.
GRID3 = {
    **DISCRETE,
    "n_draws": DELETE,
    "regulator.p": DELETE,
    "plant.d": DELETE,
    "x0": DELETE,
    "grid": {"replicates": 5, "p": [3, 1, 2], "d": [0, 2], "x0": [1.5, -1.0]},
}


@pytest.mark.parametrize("name", ["d_form", "grid3"])
def test_chunks_concatenate_to_the_whole_and_jit_equals_eager(name):
    s = spec(GRID3 if name == "grid3" else D_FORM)
    n = s.n_draws
    assert n == (60 if name == "grid3" else 100)
    whole = s.sample(jnp.arange(0, n))
    _equal(whole, {k: jnp.concatenate([s.sample(jnp.arange(0, 37))[k], s.sample(jnp.arange(37, n))[k]]) for k in whole})
    # under jit, inside a larger computation
    doubled = jax.jit(lambda i: {k: 2 * v for k, v in s.sample(i).items()})(jnp.arange(0, n))
    _equal({k: 2 * v for k, v in whole.items()}, doubled)
    # in any order, from an equal spec built anew
    perm = np.random.default_rng(0).permutation(n)
    _equal({k: v[perm] for k, v in whole.items()}, SweepSpec.from_dict(s.to_dict()).sample(jnp.asarray(perm)))


def test_draw_keys_follow_the_documented_contract():
    s = spec({"seed": 7})
    col = columns(s)
    for i in (0, 1, 57, 99):
        draw_key = jax.random.fold_in(jax.random.key(7), i)
        a = jax.random.uniform(jax.random.fold_in(draw_key, 1), (), jnp.float64, -1.0, 1.0)
        assert col["a"][i] == float(a)
    # the ids are part of the format: renumbering them changes every stored study
    names = ("a", "b", "tau", "d", "delay_fraction", "phi", "gamma1", "gamma2", "x0")
    names += ("p", "phi_min", "gamma_min", "P0", "k0")
    names += ("noise_std", "u_max", "drift", "delay_change_step", "d_after", "noise_stream")  # appended
    names += ("jitter_lo", "jitter_hi", "ramp_from", "ramp_to")  # appended after them, and so on
    names += ("disturbance_const", "disturbance_sine", "disturbance_freq", "disturbance_random")
    names += ("jitter_stream", "disturbance_stream")
    names += ("t_a", *(f"pole_{i}" for i in range(1, 6)), *(f"zero_{i}" for i in range(1, 6)))  # appended
    assert QUANTITY_ID == {name: i + 1 for i, name in enumerate(names)}
    # every sampled quantity has an id; the streams are keys, not sampled quantities
    assert sorted(QUANTITY_ID) == sorted([*QUANTITIES, "noise_stream", "jitter_stream", "disturbance_stream"])


@pytest.mark.parametrize(
    "changes",
    [
        {"plant.b": 1.0},  # random -> fixed
        {"x0": 1.0, "plant.tau": 0.2, "n_steps": 7, "metrics.settle_tol": 0.1},
        {
            "regulator.p": {"integers": [0, 9]},
            "regulator.k0": {"integers": [0, 9]},
            "regulator.P0": {"log_uniform": [1.0, 10.0]},
        },
        {"n_draws": 300},
    ],
    ids=repr,
)
def test_a_does_not_depend_on_other_quantities(changes):
    reference = columns(spec())["a"]
    other = columns(spec(changes))["a"][:100]
    np.testing.assert_array_equal(other, reference)


def test_seed_changes_the_draws_and_draws_are_distinct():
    a0, a1 = columns(spec())["a"], columns(spec({"seed": 1}))["a"]
    assert not np.any(a0 == a1)
    assert len(np.unique(a0)) == 100
    col = columns(spec())
    assert not np.any(col["a"] == col["b"])  # different subkeys per quantity


def test_sample_rejects_non_vector_indices():
    with pytest.raises(ValueError, match="indices must be a 1-D array"):
        spec().sample(jnp.zeros((2, 2), jnp.int64))


# ----------------------------------------------------------------------------------------------------
# Sampling: distributions and columns.
# ----------------------------------------------------------------------------------------------------

N_STAT = 10_000


@pytest.fixture(scope="module")
def stat_columns():
    s = spec(
        {
            "n_draws": N_STAT,
            "seed": 11,
            "x0": {"uniform": [2.0, 6.0]},
            "plant.a": {"integers": [-1, 1]},
            "plant.b": {"log_uniform": [0.01, 100.0]},
            "plant.tau": {"choice": [0.05, 0.15, 0.35]},
            "regulator.p": {"choice": [2, 7]},
            "regulator.k0": {"integers": [2, 5]},
            "regulator.P0": {"choice": [0.5, 1.5, 4.0]},
            "regulator.phi_min": 0.25,
        }
    )
    return columns(s)


def test_uniform_lands_in_range_with_right_moments(stat_columns):
    x0 = stat_columns["x0"]
    assert x0.dtype == np.float64 and np.all((x0 >= 2.0) & (x0 < 6.0))
    assert abs(x0.mean() - 4.0) < 0.06  # sd of the mean 0.012
    assert abs(x0.var() - 16.0 / 12.0) < 0.06
    assert x0.min() < 2.01 and x0.max() > 5.99


def test_log_uniform_is_uniform_in_log(stat_columns):
    b = stat_columns["b"]
    assert np.all((b >= 0.01) & (b < 100.0))
    assert abs(np.log10(b).mean()) < 0.06  # log10 b ~ U[-2, 2], sd of the mean 0.012
    assert abs(np.mean(b < 1.0) - 0.5) < 0.025


def test_integers_cover_both_ends_uniformly(stat_columns):
    k0 = stat_columns["k0"]
    assert k0.dtype == np.int64
    values, counts = np.unique(k0, return_counts=True)
    assert values.tolist() == [2, 3, 4, 5]
    np.testing.assert_allclose(counts / N_STAT, 0.25, atol=0.02)  # sd 0.0043
    a = stat_columns["a"]  # integers for a real quantity: float64 whole numbers
    assert a.dtype == np.float64 and sorted(np.unique(a).tolist()) == [-1.0, 0.0, 1.0]
    np.testing.assert_allclose(np.unique(a, return_counts=True)[1] / N_STAT, 1 / 3, atol=0.02)


def test_choice_is_uniform_over_the_list(stat_columns):
    P0 = stat_columns["P0"]
    values, counts = np.unique(P0, return_counts=True)
    assert values.tolist() == [0.5, 1.5, 4.0]
    np.testing.assert_allclose(counts / N_STAT, 1 / 3, atol=0.02)
    p = stat_columns["p"]
    assert p.dtype == np.int64 and np.unique(p).tolist() == [2, 7]
    assert abs(np.mean(p == 7) - 0.5) < 0.025
    assert np.unique(stat_columns["d"]).tolist() == [0, 1, 3]


def test_fixed_values_broadcast(stat_columns):
    np.testing.assert_array_equal(stat_columns["phi_min"], np.full(N_STAT, 0.25))
    np.testing.assert_array_equal(stat_columns["gamma_min"], np.full(N_STAT, paper.GAMMA_MIN))
    np.testing.assert_array_equal(stat_columns["cell"], np.zeros(N_STAT, np.int64))


def test_delay_fraction_stays_below_one():
    s = spec({**D_FORM, "n_draws": N_STAT, "plant.delay_fraction": {"uniform": [0.5, 1.0]}, "plant.d": 0})
    col = columns(s)
    f = col["delay_fraction"]
    assert np.all((f >= 0.5) & (f < 1.0)) and abs(f.mean() - 0.75) < 0.01
    assert np.all(col["d"] == 0)


COLUMN_SETS = {
    "base": ("a", "b", "tau"),
    "d_form": ("a", "b", "tau", "delay_fraction"),
    "grid3": (),  # discrete form
}


@pytest.mark.parametrize("name", COLUMN_SETS)
def test_column_names_dtypes_and_shapes(name):
    s = spec(GRID3 if name == "grid3" else VARIANTS[name])
    col = s.sample(jnp.arange(s.n_draws))
    common = ("phi", "gamma1", "gamma2", "d", "x0", "p", "phi_min", "gamma_min", "P0", "k0", "cell")
    assert set(col) == set(common) | set(COLUMN_SETS[name])
    integer = {"d", "p", "k0", "cell"}
    for k, v in col.items():
        assert v.shape == (s.n_draws,), k
        assert v.dtype == (jnp.int64 if k in integer else jnp.float64), k


# ----------------------------------------------------------------------------------------------------
# Grid.
# ----------------------------------------------------------------------------------------------------


def test_grid_cells_enumerate_the_cartesian_product_in_order():
    s = spec(GRID3)
    assert s.n_cells == 12 and s.replicates == 5 and s.n_draws == 60
    assert s.grid_axes == (("p", (3, 1, 2)), ("d", (0, 2)), ("x0", (1.5, -1.0)))
    col = columns(s)
    np.testing.assert_array_equal(col["cell"], np.arange(60) // 5)
    assert np.bincount(col["cell"]).tolist() == [5] * 12
    for cell, (p, d, x0) in enumerate(itertools.product([3, 1, 2], [0, 2], [1.5, -1.0])):
        rows = col["cell"] == cell
        assert rows.sum() == 5
        assert np.all(col["p"][rows] == p) and np.all(col["d"][rows] == d) and np.all(col["x0"][rows] == x0)
    # the other quantities are still random within a cell
    assert len(np.unique(col["phi"][col["cell"] == 0])) == 5


def test_grid_on_continuous_delay():
    s = spec({**GRID_D, "plant.delay_fraction": 0.0, "grid.replicates": 10})
    col = columns(s)
    cells = list(itertools.product([1, 2], [0, 1]))
    for i in range(s.n_draws):
        p, d = cells[i // 10]
        assert (col["p"][i], col["d"][i]) == (p, d)
    np.testing.assert_allclose(col["tau"], col["d"] * 0.1, rtol=1e-15)
    assert s.replicates == 10 and spec().replicates == 100 and spec().n_cells == 1 and spec().grid_axes == ()


# ----------------------------------------------------------------------------------------------------
# The continuous form and the static bounds.
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["base", "d_form"])
def test_continuous_form_matches_discretize(name):
    s = spec(VARIANTS[name])
    col = columns(s)
    if name == "d_form":
        np.testing.assert_array_equal(col["tau"], (col["d"] + col["delay_fraction"]) * 0.1)
    reference = jaxdelay.discretize(col["a"], col["b"], col["tau"], s.T)
    np.testing.assert_array_equal(col["phi"], np.asarray(reference.phi))
    np.testing.assert_array_equal(col["d"], np.asarray(reference.d))
    # eager discretize and a compiled zoh can differ in the last bits of eps = tau - d T
    np.testing.assert_allclose(col["gamma1"], np.asarray(reference.gamma1), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(col["gamma2"], np.asarray(reference.gamma2), rtol=1e-12, atol=1e-15)
    if name == "base":  # the same computation compiled: bit for bit
        compiled = jax.jit(zoh)(col["a"], col["b"], col["tau"], s.T)
        for k, v in zip(("phi", "gamma1", "gamma2", "d"), compiled, strict=True):
            np.testing.assert_array_equal(col[k], np.asarray(v), err_msg=k)


BOUNDS = [  # changes, p_max, d_max, the largest d drawn (None: not sampled)
    ({}, 5, 4, 4),
    ({"plant.tau": 0.3}, 5, 3, 3),  # 0.3 / 0.1 snaps to 3, as in zoh
    ({"plant.tau": {"uniform": [0.0, 0.3]}}, 5, 3, None),  # 0.3 itself is never drawn: one too large is fine
    ({"plant.tau": {"choice": [0.0, 0.31]}}, 5, 3, None),
    ({**D_FORM, "plant.delay_fraction": 0.0, "plant.d": {"integers": [1, 3]}}, 5, 3, None),
    ({**D_FORM, "plant.d": {"choice": [0, 6]}, "regulator.p": {"integers": [2, 7]}}, 7, 7, 6),
    ({**DISCRETE}, 5, 4, 4),
    ({"regulator.p": DELETE, "grid": {"replicates": 50, "p": [1, 9, 3]}, "n_draws": DELETE}, 9, 4, None),
    ({"regulator.p": DELETE, "regulator.tau_p": 0.55}, 5, 4, None),
]


@pytest.mark.parametrize("changes, p_max, d_max, d_seen", BOUNDS, ids=[repr(c) for c, *_ in BOUNDS])
def test_p_max_and_d_max_bound_the_draws(changes, p_max, d_max, d_seen):
    s = spec(changes)
    assert (s.p_max, s.d_max) == (p_max, d_max)
    if d_seen is not None:
        col = columns(s)
        assert col["p"].max() == p_max  # attained
        assert col["d"].max() == d_seen <= d_max


@pytest.mark.parametrize("tau_p, p", [(0.0, 0), (0.05, 0), (0.1, 1), (0.3, 3), (0.55, 5), (0.7, 7), (1.0, 10)])
def test_tau_p_gives_p_by_assumption_1(tau_p, p):
    tau = {"uniform": [0.0, tau_p]} if tau_p else 0.0
    s = spec({"regulator.p": DELETE, "regulator.tau_p": tau_p, "plant.tau": tau})
    assert s.p_max == p == int(delay_bound_steps(tau_p, 0.1))
    # Assumption 1: p T <= tau_p <= (p + 1) T (up to the rounding of the products)
    assert p * 0.1 <= tau_p * (1 + 1e-15) and tau_p < (p + 1) * 0.1
    assert s.to_dict()["regulator"]["tau_p"] == tau_p
    if tau_p in (0.0, 0.3):  # sampling: p is the same for every draw, and no delay reaches past it
        col = columns(s)
        assert np.all(col["p"] == p) and np.all(col["d"] <= p) and col["d"].max() == max(p - 1, 0)


def test_theta0_and_metrics_properties():
    assert spec().theta0 is None
    s = spec({"regulator.p": DELETE, "regulator.tau_p": 0.45, "regulator.theta0": [1, 2, 3, 4, 5, 6, 7]})
    assert s.theta0 == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0) and s.p_max == 4
    s = spec({"regulator.p": {"choice": [2]}, "regulator.theta0": [0.0] * 5})  # one value is a fixed p
    assert s.theta0 == (0.0,) * 5
    s = spec({"metrics.settle_tol": 0.01, "metrics.divergence_bound": 1e6})
    assert (s.settle_tol, s.divergence_bound, s.n_steps, s.n_draws) == (0.01, 1e6, 50, 100)
    assert spec().form == "continuous" and spec(DISCRETE).form == "discrete"


# ----------------------------------------------------------------------------------------------------
# The default study.
# ----------------------------------------------------------------------------------------------------


def test_default_spec():
    s = default_spec()
    assert s == SweepSpec.from_dict(tomllib.loads(DEFAULT_SPEC_TOML))
    assert s.n_draws == 10 * 11 * 100 == s.n_cells * s.replicates
    assert s.grid_axes == (("p", tuple(range(1, 11))), ("d", tuple(range(11))))
    assert s.form == "continuous" and s.p_max == 10 and s.d_max in (10, 11)
    assert s.fingerprint() == default_spec().fingerprint()
    col = {k: np.asarray(v) for k, v in s.sample(jnp.arange(0, s.n_draws, 7)).items()}
    assert np.all((col["phi"] >= 1.0) & (col["phi"] < math.exp(0.1)))
    gain = col["gamma1"] + col["gamma2"]
    assert np.all((gain >= 0.5) & (gain < 2.7)) and gain.min() < 1.0 and gain.max() > 2.0
    assert np.any(col["gamma2"] > col["gamma1"]) and np.any(col["gamma2"] < col["gamma1"])
    cells = list(itertools.product(range(1, 11), range(11)))
    index = np.arange(0, s.n_draws, 7)
    np.testing.assert_array_equal(col["p"], [cells[i // 100][0] for i in index])
    np.testing.assert_array_equal(col["d"], [cells[i // 100][1] for i in index])
    assert np.all(np.abs(col["x0"]) <= 5.0)


def test_from_toml_reports_a_missing_or_binary_file_as_value_error(tmp_path):
    with pytest.raises(ValueError, match="cannot read the sweep spec"):
        SweepSpec.from_toml(tmp_path / "missing.toml")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ValueError, match="cannot read the sweep spec"):
        SweepSpec.from_toml(binary)
