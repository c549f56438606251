"""Every controller x projection x form of (18) x stress x [sensitivity] runs, in run_sweep and in simulate,
through the one kernel; a combination without a meaning is a ValueError naming both keys.

Which (controller, option) pairs have a meaning is written out below by hand from the documented rules, not read
from ``jaxdelay.options.CONTROLLER_OPTIONS``, the table under test: a wrong entry there fails here."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay.options import CONTROLLERS, PROJECTIONS, RLS_FORMS

NAMES = ("paper", "oracle", "fixed_delay_rls", "multi_model", "adaptive_predictor", "switching")

#: The controllers each option has a meaning with (README, "Every combination runs" and "Controllers";
#: jaxdelay.options' docstring):
HAS = {
    # the metric projection replaces the paper's L (19)-(22), which only the paper's regulator has
    "projection": ("paper",),
    # U-D replaces (18), which the paper's regulator and fixed_delay_rls run; the oracle runs no (18), and
    # multi_model's bank runs it in the covariance form
    "rls": ("paper", "fixed_delay_rls"),
    # whether the initial estimate passes through L (or the phi_min guard): the controllers with an estimate to
    # start from; the oracle has none
    "project_theta0": ("paper", "fixed_delay_rls", "multi_model", "adaptive_predictor", "switching"),
    # how a 3-parameter model reads theta0's psi entries: the controllers built of such models
    "initial_gain": ("fixed_delay_rls", "multi_model", "adaptive_predictor", "switching"),
    # the forgetting factor and the hysteresis of the switching: multi_model's alone (adaptive_predictor and
    # switching have their own, [controller] options, not these [regulator] keys)
    "forgetting": ("multi_model",),
    "hysteresis": ("multi_model",),
}
#: A value other than the default, for each option.
OTHER = {
    "projection": "metric",
    "rls": "ud",
    "project_theta0": False,
    "initial_gain": "total",
    "forgetting": 0.95,
    "hysteresis": 0.2,
}
MEANINGFUL = [(c, option) for option, cs in HAS.items() for c in cs]
MEANINGLESS = [(c, option) for option in HAS for c in NAMES if c not in HAS[option]]

VALID = [
    (controller, projection, rls)
    for controller in NAMES
    for projection in PROJECTIONS
    for rls in RLS_FORMS
    if (projection == "paper" or controller in HAS["projection"]) and (rls == "covariance" or controller in HAS["rls"])
]
IDS = [f"{c}-{p}-{r}" for c, p, r in VALID]

STRESS = {
    "noise_std": {"choice": [0.0, 0.01]},
    "u_max": {"choice": [0.5, 1e9]},
    "drift": {"choice": [0.0, 0.05]},
    "delay_change_step": {"choice": [20, 1000]},
    "d_after": {"integers": [0, 2]},
    "disturbance_const": {"choice": [0.0, 0.02]},
    "disturbance_random": {"choice": [0.0, 0.01]},
}
#: The stresses that set every packet's delay instead of a delay change (a scenario has one of the three).
PACKET_DELAYS = {
    "jitter": {"jitter_lo": {"integers": [0, 1]}, "jitter_hi": 2},
    "delay_ramp": {"ramp_from": {"integers": [0, 2]}, "ramp_to": {"integers": [0, 2]}},
}


def spec(controller, projection="paper", rls="covariance", options=None, **extra):
    return jd.SweepSpec.from_dict(
        dict(
            seed=1,
            n_draws=12,
            n_steps=60,
            T=0.1,
            x0={"uniform": [-3.0, 3.0]},
            plant={
                "a": {"uniform": [0.0, 0.8]},
                "b": {"uniform": [5.0, 20.0]},
                "d": {"integers": [0, 2]},
                "delay_fraction": {"uniform": [0.0, 1.0]},
            },
            regulator={"p": 2, "projection": projection, "rls": rls, **(options or {})},
            controller=controller,
            **extra,
        )
    )


@pytest.mark.parametrize("controller, projection, rls", VALID, ids=IDS)
def test_every_valid_combination_runs_in_a_sweep_with_every_stress_and_sensitivity(controller, projection, rls):
    s = spec(controller, projection, rls, stress=STRESS, sensitivity={"peak_ratio_above": 1.0})
    every = tuple(name for name in jd.options.STRESSES if name not in PACKET_DELAYS)
    assert s.scenario.stresses == every and s.options == jd.Options(projection, rls)
    cols = jd.run_sweep(s, chunk_size=5, devices=1, progress=False).columns
    for name in ("n_saturated", "assumption_broken", "sensitive", "sensitivity_checked", "noise_std", "d_after"):
        assert name in cols, name
    for name, column in cols.items():
        assert np.all(np.isfinite(column)), name
    assert cols["sensitivity_checked"].any() and cols["assumption_broken"].any()
    assert np.any(cols["n_saturated"] > 0)


@pytest.mark.parametrize("delays", PACKET_DELAYS)
@pytest.mark.parametrize("controller", NAMES)
def test_every_controller_runs_with_packet_delays_that_vary(controller, delays):
    stress = {k: v for k, v in STRESS.items() if k not in ("delay_change_step", "d_after")} | PACKET_DELAYS[delays]
    s = spec(controller, stress=stress)
    assert delays in s.scenario.stresses and "delay_change" not in s.scenario.stresses
    cols = jd.run_sweep(s, chunk_size=5, devices=1, progress=False).columns
    for name, column in cols.items():
        assert np.all(np.isfinite(column)), name
    assert cols["assumption_broken"].any() and "residual_x" in cols


#: Stresses compiled in but off for draw 1 of the two below. Drift and a delay change together are not in one
#: group: with both compiled in, XLA contracts the plant step (5) into FMAs differently and an off draw moves
#: in the last bit (as it did before the kernels were one); each with noise and saturation is bitwise.
OFF = [
    dict(noise_std=[0.01, 0.0], noise_seed=3, u_max=[0.5, np.inf], drift=[0.05, 0.0]),
    dict(noise_std=[0.01, 0.0], noise_seed=3, u_max=[0.5, np.inf], delay_change_step=[30, 10**6], d_after=[2, 1]),
]


@pytest.mark.parametrize("group", [0, 1], ids=["noise-saturation-drift", "noise-saturation-delay_change"])
@pytest.mark.parametrize("controller, projection, rls", VALID, ids=IDS)
def test_a_stress_that_is_off_for_a_draw_leaves_it_bitwise_as_without_it(controller, projection, rls, group):
    """simulate, one kernel for every combination: draw 1 has the stresses compiled in but off (no noise,
    a limit it never reaches, no drift, a change after the horizon) and runs bitwise as it does unstressed."""
    a, b, tau, T = np.array([0.3, 0.5]), np.array([12.0, 8.0]), np.array([0.15, 0.05]), 0.1
    plant = jd.discretize(a, b, tau, T)
    config = jd.RegulatorConfig(p=2, phi_min=0.5, gamma_min=0.01, projection=projection, rls=rls)
    stressed = jd.simulate(
        plant, config, np.array([2.0, -1.5]), 80, controller=controller, continuous=(a, b, tau, T), **OFF[group]
    )
    alone = jd.simulate(jd.DiscretePlant(*(np.asarray(f)[1] for f in plant)), config, -1.5, 80, controller=controller)
    for name in jd.Trajectory._fields:
        assert np.array_equal(getattr(stressed, name)[1], getattr(alone, name), equal_nan=True), name
    assert not np.array_equal(
        stressed.x[0],
        jd.simulate(jd.DiscretePlant(*(np.asarray(f)[0] for f in plant)), config, 2.0, 80, controller=controller).x,
    ), "draw 0 is stressed"
    assert np.max(np.abs(stressed.u[0])) <= 0.5


def test_the_table_names_every_controller_and_option():
    assert CONTROLLERS == NAMES
    assert set(HAS) == set(OTHER) == {field.name for field in dataclasses.fields(jd.Options)}
    assert len(VALID) == 10 and len(MEANINGFUL) + len(MEANINGLESS) == len(NAMES) * len(HAS)


@pytest.mark.parametrize("controller, option", MEANINGFUL, ids=[f"{c}-{o}" for c, o in MEANINGFUL])
def test_an_option_a_controller_has_is_accepted(controller, option):
    options = jd.Options(**{option: OTHER[option]})
    assert jd.Scenario(controller, options).options == options
    assert spec(controller, options={option: OTHER[option]}).options == options


@pytest.mark.parametrize("controller, option", MEANINGLESS, ids=[f"{c}-{o}" for c, o in MEANINGLESS])
def test_a_combination_without_a_meaning_is_refused_naming_both_keys(controller, option):
    has = HAS[option]
    pattern = (
        rf"regulator\.{option} = {OTHER[option]!r} has no meaning with controller = '{controller}' "
        rf"\(only {' and '.join(map(repr, has))} {'has' if len(has) == 1 else 'have'} {option}\)"
    )
    with pytest.raises(ValueError, match=pattern):
        jd.Scenario(controller, jd.Options(**{option: OTHER[option]}))
    with pytest.raises(ValueError, match=pattern):
        spec(controller, options={option: OTHER[option]})
    if option in ("projection", "rls", "project_theta0", "initial_gain"):  # RegulatorConfig's; simulate refuses
        config = jd.RegulatorConfig(p=2, phi_min=0.5, gamma_min=0.01, **{option: OTHER[option]})
        with pytest.raises(ValueError, match=pattern):
            jd.simulate(jd.paper.plant(1), config, 1.0, 10, controller=controller)


def test_the_oracles_sensitivity_check_reruns_only_x0():
    """The oracle runs no (18), so the re-run with the other form of it would be the same run: only the
    x0 nudge is made, and a well-posed oracle draw is never sensitive."""
    s = spec("oracle", "paper", "covariance", sensitivity={"peak_ratio_above": 1e-9})
    cols = jd.run_sweep(s, chunk_size=8, devices=1, progress=False).columns
    assert cols["sensitivity_checked"].all() and not cols["sensitive"].any()
