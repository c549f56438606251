"""``initial_gain``: how the 3-parameter controllers read the initial estimate theta0.

With ``"total"`` every 3-parameter model starts at ``[phi_hat_0, S/2, S/2]``, ``S`` the sum of theta0's
``p + 2`` psi entries: the paper's regulator's initial estimate of ``gamma1 + gamma2``. The expected starts
are written from that rule and the paper's theta0 ``[0.1, 0.4, ..., 0.4]`` (each psi entry 0.4), with
adaptation held (``k0`` past the horizon) so the reported estimate is the start itself.
"""

import numpy as np
import pytest

import jaxdelay as jd

PLANT = jd.discretize(0.5, 21.0, 0.33, 0.1)  # d = 3
PHI_MIN = 0.5  # above theta0's 0.1: the start's phi is lifted to it (project_theta0 = true)


def start(controller, p, initial_gain, d_hat=None):
    config = jd.RegulatorConfig(p=p, phi_min=PHI_MIN, gamma_min=0.01, k0=50, initial_gain=initial_gain)
    trajectory = jd.simulate(PLANT, config, 2.0, 2, controller=controller, d_hat=d_hat)
    return np.asarray(trajectory.theta_hat)[0]


@pytest.mark.parametrize(
    "controller, d_hat, where",
    [
        ("fixed_delay_rls", 5, 5),  # psi_{d_hat}, psi_{d_hat+1} sit at theta entries d_hat + 1, d_hat + 2
        ("fixed_delay_rls", 0, 0),
        ("adaptive_predictor", 2, 2),
        ("multi_model", None, 5),  # it applies the model d_hat = p first
        ("switching", None, 0),  # its default first model is d_hat = 0
    ],
)
def test_total_gain_is_the_papers_sum_split_in_two(controller, d_hat, where):
    p = 5
    total = 0.4 * (p + 2)  # the paper's psi entries, summed
    expected = np.zeros(p + 3)
    expected[0] = PHI_MIN
    expected[where + 1 : where + 3] = total / 2
    np.testing.assert_allclose(start(controller, p, "total", d_hat), expected, rtol=0, atol=1e-15)
    entries = expected.copy()
    entries[where + 1 : where + 3] = 0.4
    np.testing.assert_allclose(start(controller, p, "entries", d_hat), entries, rtol=0, atol=1e-15)


def test_total_gain_follows_each_draws_own_p():
    """Draws with different bounds share one padded theta0; each sums only its own p + 2 entries."""
    ps = np.array([1, 4])
    config = jd.RegulatorConfig(p=ps, phi_min=PHI_MIN, gamma_min=0.01, k0=50, initial_gain="total")
    plants = jd.discretize(np.array([0.5, 0.5]), np.array([21.0, 21.0]), np.array([0.1, 0.33]), 0.1)
    trajectory = jd.simulate(plants, config, np.array([2.0, 2.0]), 2, controller="fixed_delay_rls", d_hat=0)
    for row, p in zip(np.asarray(trajectory.theta_hat)[:, 0], ps, strict=True):
        np.testing.assert_allclose(row[1:3], [0.2 * (p + 2), 0.2 * (p + 2)], rtol=0, atol=1e-15)


def test_paper_and_oracle_refuse_it_by_name():
    config = jd.RegulatorConfig(p=5, phi_min=PHI_MIN, gamma_min=0.01, initial_gain="total")
    for controller in ("paper", "oracle"):
        with pytest.raises(ValueError, match="initial_gain"):
            jd.simulate(PLANT, config, 2.0, 2, controller=controller)


def test_bad_value_names_the_key():
    with pytest.raises(ValueError, match="initial_gain"):
        jd.RegulatorConfig(p=5, phi_min=PHI_MIN, gamma_min=0.01, initial_gain="sum")


def test_spec_and_variant_round_trip():
    spec = jd.SweepSpec.from_dict(
        {
            "seed": 0,
            "n_steps": 20,
            "T": 0.1,
            "x0": 2.0,
            "plant": {"a": 0.5, "b": 21.0, "tau": 0.33},
            "regulator": {"p": 5},
            "grid": {"replicates": 2},
            "variants": [
                {"name": "paper"},
                {"name": "rls", "controller": "fixed_delay_rls", "initial_gain": "total"},
            ],
        }
    )
    again = jd.SweepSpec.from_toml_text(spec.to_toml())
    assert again.fingerprint() == spec.fingerprint()
    assert again.variants[1]["initial_gain"] == "total"
    with pytest.raises(ValueError, match="initial_gain"):
        jd.SweepSpec.from_dict({**spec.to_dict(), "variants": [{"name": "a"}, {"name": "b", "initial_gain": "total"}]})
