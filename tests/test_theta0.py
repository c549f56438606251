"""The initial estimate (issue 15): theta_hat_0 from a nominal model (``NominalTheta0``, ``regulator.theta0 =
{ nominal = ... }``) and whether it passes through L at k = 0 (``project_theta0``), against the independent
reference, in ``simulate`` and in sweeps.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_kernel import compare_with_reference
from test_sweep import SPEC, small_spec

import jaxdelay as jd
from jaxdelay import paper, reference
from jaxdelay.falsify import falsify
from jaxdelay.study.devices import local_devices
from jaxdelay.study.engine import Engine
from jaxdelay.study.spec import SweepSpec

from truth import true_theta


def test_nominal_theta0_is_the_nominal_plant_spread_over_each_draws_psi():
    """The valve-box example of the issue: a = 0, b = 7.6, T = 20 ms gives phi = 1 and gamma1 + gamma2 = b T =
    0.152, spread over p + 2 entries: 0.008 each at p = 17; each draw with its own p."""
    nominal = jd.NominalTheta0(a=0.0, b=7.6, T=0.02)
    assert nominal.phi == 1.0 and nominal.gamma == pytest.approx(0.152, rel=1e-15)
    theta0 = jd.RegulatorConfig(p=np.array([1, 4, 17]), phi_min=0.5, gamma_min=0.01, theta0=nominal).padded_arrays(3)[
        "theta0"
    ]
    for row, p in zip(theta0, (1, 4, 17), strict=True):
        np.testing.assert_allclose(row[: p + 3], [1.0] + [0.152 / (p + 2)] * (p + 2), rtol=1e-15)
        assert np.all(row[p + 3 :] == 0.0)
    np.testing.assert_allclose(theta0[2, 1:], 0.008, rtol=1e-14)
    # a != 0: phi = e^{aT}, gamma = b (e^{aT} - 1) / a.
    other = jd.NominalTheta0(0.5, 20.0, 0.1)
    assert other.phi == pytest.approx(math.exp(0.05), rel=1e-15)
    assert other.gamma == pytest.approx(20.0 * math.expm1(0.05) / 0.5, rel=1e-14)


@pytest.mark.parametrize(
    "a, b, T, match",
    [
        (0.5, 0.0, 0.1, r"theta0\.b must be > 0, got 0\.0"),
        (0.5, -2.0, 0.1, r"theta0\.b must be > 0"),
        (math.nan, 2.0, 0.1, r"theta0\.a must be a finite real number"),
        (0.5, 2.0, 0.0, r"theta0\.T must be > 0"),
        ("0.5", 2.0, 0.1, r"theta0\.a must be a finite real number, got '0\.5'"),
        (1e4, 2.0, 0.1, r"theta0\.a: a \* T = 1000\.0 overflows phi"),
        (0.0, 1e308, 10.0, r"theta0\.b = 1e\+308: the nominal gamma1 \+ gamma2 overflows"),
    ],
)
def test_nominal_theta0_rejects_bad_values(a, b, T, match):
    with pytest.raises(ValueError, match=match):
        jd.NominalTheta0(a, b, T)


PHI_MIN = paper.PHI_MIN  # 0.5: the paper's phi_hat_0 = 0.1 is outside L's set, so L at k = 0 matters
K0 = 2  # theta_hat_0 is held (or not lifted) for three steps


@pytest.mark.parametrize(
    "start, project_theta0, projection",
    [
        ("paper", False, "paper"),
        ("nominal", True, "paper"),
        ("nominal", False, "paper"),
        ("paper", False, "metric"),
    ],
)
def test_kernel_matches_the_reference_with_each_start(start, project_theta0, projection):
    """The paper's plant (45), p = 5, d = 0..5: the kernel against the reference, which builds the nominal
    theta0 and skips L at k = 0 on its own; and the start itself: theta0 as given without L, L[theta0] with."""
    nominal = jd.NominalTheta0(0.5, 20.0, 0.1)  # phi = 1.051, psi = 0.293: near the plant, inside L's set
    theta0 = None if start == "paper" else nominal
    config = jd.RegulatorConfig(
        5, PHI_MIN, paper.GAMMA_MIN, theta0=theta0, k0=K0, projection=projection, project_theta0=project_theta0
    )
    ds = np.arange(6)
    traj = jd.simulate(paper.plant(ds), config, paper.X0, 300)
    start_kw = {} if start == "paper" else {"nominal": (0.5, 20.0, 0.1)}
    for i, d in enumerate(ds):
        ref = reference.simulate(
            paper.PHI,
            paper.GAMMA1,
            paper.GAMMA2,
            int(d),
            5,
            paper.X0,
            300,
            phi_min=PHI_MIN,
            gamma_min=paper.GAMMA_MIN,
            k0=K0,
            projection=projection,
            project_theta0=project_theta0,
            **start_kw,
        )
        mine = jd.Trajectory(*(field[i] for field in traj))
        truth = true_theta(paper.PHI, paper.GAMMA1, paper.GAMMA2, int(d), 5)
        assert compare_with_reference(mine, ref, paper.X0, projection=projection, truth=truth, k0=K0) == 300
    expected = [nominal.phi] + [nominal.gamma / 7] * 7 if start == "nominal" else [0.1] + [0.4] * 7
    if start == "paper" and project_theta0:
        expected[0] = PHI_MIN
    for k in range(K0 + 1):  # held for k <= k0
        np.testing.assert_allclose(traj.theta_hat[:, k], np.broadcast_to(expected, (6, 8)), rtol=1e-15)


def test_project_theta0_changes_nothing_when_theta0_is_already_feasible():
    """L leaves a feasible start alone, so the choice matters only for an infeasible one: the paper's theta0 at
    phi_min = 0.05 (which the paper's theta_hat_0 implies) and a nominal one at phi_min = 0.5, bitwise."""
    ds = np.arange(6)
    for phi_min, theta0 in ((0.05, None), (PHI_MIN, jd.NominalTheta0(0.5, 20.0, 0.1))):
        runs = [
            jd.simulate(
                paper.plant(ds), jd.RegulatorConfig(5, phi_min, 0.01, theta0=theta0, project_theta0=flag), 2.0, 200
            )
            for flag in (True, False)
        ]
        for a, b in zip(*runs, strict=True):
            np.testing.assert_array_equal(a, b)
    # ... and it does matter for the paper's theta0 at phi_min = 0.5 (u_0 is computed with phi_hat_0 = 0.1).
    lifted, literal = (
        jd.simulate(paper.plant(3), jd.RegulatorConfig(5, PHI_MIN, 0.01, project_theta0=flag), 2.0, 50)
        for flag in (True, False)
    )
    assert lifted.u[0] != literal.u[0]


def test_fixed_delay_rls_guards_its_start_only_with_project_theta0():
    """u_0 of fixed_delay_rls from rest, by hand: z_0 = phi_hat^{d_hat + 1} x0 and u_0 = -phi_hat z_0 /
    (phi_hat gamma1_hat + gamma2_hat) with the paper's start (0.4, 0.4) and phi_hat = max(0.1, phi_min) = 0.5
    when the start passes (19), 0.1 when it does not."""
    x0, d_hat = 2.0, 2
    for flag, phi_hat in ((True, 0.5), (False, 0.1)):
        config = jd.RegulatorConfig(d_hat, PHI_MIN, 0.01, project_theta0=flag)
        traj = jd.simulate(paper.plant(1), config, x0, 5, controller="fixed_delay_rls")
        z = phi_hat ** (d_hat + 1) * x0
        assert traj.u[0] == pytest.approx(-phi_hat * z / (phi_hat * 0.4 + 0.4), rel=1e-14)


def test_project_theta0_has_no_meaning_for_the_oracle():
    config = jd.RegulatorConfig(2, PHI_MIN, 0.01, project_theta0=False)
    with pytest.raises(
        ValueError, match=r"regulator\.project_theta0 = False has no meaning with controller = 'oracle'"
    ):
        jd.simulate(paper.plant(1), config, 2.0, 5, controller="oracle")
    with pytest.raises(ValueError, match="project_theta0 must be True or False, got 0"):
        jd.RegulatorConfig(2, PHI_MIN, 0.01, project_theta0=0)


NOMINAL = {"nominal": {"a": 0.0, "b": 10.0}}


def spec_with(**regulator) -> SweepSpec:
    d = small_spec().to_dict()
    d["regulator"] = {**d["regulator"], **regulator}
    return SweepSpec.from_dict(d)


def test_spec_theta0_nominal_and_project_theta0_round_trip_and_fingerprint():
    base = small_spec()
    nominal, literal = spec_with(theta0=NOMINAL), spec_with(project_theta0=False)
    assert spec_with(project_theta0=True).fingerprint() == base.fingerprint()  # the default is implicit
    assert len({base.fingerprint(), nominal.fingerprint(), literal.fingerprint()}) == 3
    for s in (nominal, literal):
        assert SweepSpec.from_dict(s.to_dict()) == s
    both = SweepSpec.from_toml_text(SPEC + "theta0 = { nominal = { a = 0.0, b = 10.0 } }\nproject_theta0 = false\n")
    assert both == spec_with(theta0=NOMINAL, project_theta0=False) != nominal
    assert nominal.theta0 == jd.NominalTheta0(0.0, 10.0, base.T) and base.theta0 is None
    assert literal.options == jd.Options(project_theta0=False) and nominal.options == jd.Options()


@pytest.mark.parametrize(
    "regulator, match",
    [
        ({"theta0": {"nominal": {"a": 0.5}}}, r"regulator\.theta0\.nominal takes exactly a and b"),
        ({"theta0": {"nominal": {"a": 0.5, "b": 1.0, "T": 0.1}}}, r"regulator\.theta0\.nominal takes exactly a and b"),
        ({"theta0": {"nominal": {"a": 0.5, "b": -1.0}}}, r"regulator\.theta0\.nominal\.b must be > 0"),
        ({"theta0": {"nominal": {"a": "x", "b": 1.0}}}, r"regulator\.theta0\.nominal\.a must be a finite real number"),
        ({"theta0": {"guess": 1.0}}, r"regulator\.theta0 must be a list of p \+ 3 numbers or \{ nominal"),
        ({"theta0": {"nominal": 1.0}}, r"regulator\.theta0 must be a list of p \+ 3 numbers or \{ nominal"),
        ({"project_theta0": "no"}, r"regulator\.project_theta0 must be true or false, got 'no'"),
        ({"project_theta0": 0}, r"regulator\.project_theta0 must be true or false, got 0"),
    ],
    ids=repr,
)
def test_spec_rejects_bad_starts(regulator, match):
    with pytest.raises(ValueError, match=match):
        spec_with(**regulator)
    d = small_spec().to_dict()
    with pytest.raises(
        ValueError, match=r"regulator\.project_theta0 = False has no meaning with controller = 'oracle'"
    ):
        SweepSpec.from_dict({**d, "controller": "oracle", "regulator": {**d["regulator"], "project_theta0": False}})


def test_a_sweep_starts_each_draw_from_the_nominal_model_and_equals_simulate():
    """The spec path: each draw's theta0 is the nominal model spread over its own p + 2 entries (p is 1..8
    here), and the sweep's metrics are those of ``simulate`` with the same config on the same draws."""
    spec = spec_with(theta0=NOMINAL, project_theta0=False)
    engine = Engine(spec, 64, local_devices(1))
    columns, (_, start, _) = engine.draws(np.arange(64))
    nominal = jd.NominalTheta0(0.0, 10.0, spec.T)
    for row, p in zip(np.asarray(start.theta0), columns["p"], strict=True):
        np.testing.assert_allclose(row[: p + 3], [1.0] + [nominal.gamma / (p + 2)] * (p + 2), rtol=1e-15)
        assert np.all(row[p + 3 :] == 0.0)
    results = jd.run_sweep(spec, progress=False)
    c = results.columns
    config = jd.RegulatorConfig(c["p"], c["phi_min"], c["gamma_min"], c["P0"], nominal, c["k0"], project_theta0=False)
    traj = jd.simulate(jd.DiscretePlant(c["phi"], c["gamma1"], c["gamma2"], c["d"]), config, c["x0"], spec.n_steps)
    converged = c["outcome"] == jd.OUTCOMES.index("converged")
    assert converged.sum() >= 10
    np.testing.assert_allclose(c["peak_abs_u"][converged], np.abs(traj.u[converged]).max(axis=1), rtol=1e-12)
    assert not np.array_equal(c["peak_abs_u"], jd.run_sweep(small_spec(), progress=False).columns["peak_abs_u"])


def test_the_falsifier_keeps_the_start_of_its_region():
    """A shrunk counterexample runs the region's regulator: its spec keeps theta0 and project_theta0."""
    spec = spec_with(theta0=NOMINAL, project_theta0=False)
    result = falsify(spec, "settle_step < 0", max_draws=40, shrink=False)
    assert result.found
    regulator = result.counterexample_spec.regulator
    assert dict(regulator["theta0"]["nominal"]) == NOMINAL["nominal"] and regulator["project_theta0"] is False
