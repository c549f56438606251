"""Batched ``simulate`` (issue 17): the fields a caller chooses and the split over devices change no value."""

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import paper
from jaxdelay.loop.batching import BLOCK
from jaxdelay.loop.simulate import FIELDS


def batch(n_draws, p=4, seed=0):
    """Plants inside and outside Assumptions 1-3 (some d > p), mixed bounds, a few diverging."""
    rng = np.random.default_rng(seed)
    a, b, tau = rng.uniform(-1, 1.5, n_draws), rng.uniform(0.5, 20, n_draws), rng.uniform(0, 0.6, n_draws)
    plant = jd.discretize(a, b, tau, 0.1)
    config = jd.RegulatorConfig(p=rng.integers(1, p + 1, n_draws), phi_min=0.5, gamma_min=0.01)
    return plant, config, rng.uniform(-5, 5, n_draws)


def as_bytes(traj, fields=FIELDS):
    return {f: np.asarray(getattr(traj, f)).tobytes() for f in fields}


SUBSETS = (("x", "u"), ("theta_hat", "V"), ("x",), ("projected", "eta", "eta_hat"))


# The metric projection's kernel compiles for seconds per field subset: there, one subset without V (which
# skips the P^-1 work) and one with it.
@pytest.mark.parametrize("projection, subsets", [("paper", SUBSETS), ("metric", SUBSETS[:2])])
def test_split_and_fields_are_bitwise_the_full_run(projection, subsets):
    """Two devices, any subset of fields, an odd batch size: the same bits as one device with every field."""
    plant, config, x0 = batch(2 * BLOCK + 7)
    config = jd.RegulatorConfig(config.p, config.phi_min, config.gamma_min, projection=projection)
    full = jd.simulate(plant, config, x0, 120, devices=1)
    assert all(getattr(full, f) is not None for f in FIELDS)
    assert as_bytes(jd.simulate(plant, config, x0, 120, devices=2)) == as_bytes(full)
    for fields in subsets:
        part = jd.simulate(plant, config, x0, 120, fields=fields, devices=2)
        assert as_bytes(part, fields) == as_bytes(full, fields)
        assert all(getattr(part, f) is None for f in FIELDS if f not in fields)


def test_one_draw_and_a_batch_agree():
    traj = jd.simulate(paper.plant(3), paper.config(5), paper.X0, 50, fields=("x", "u"))
    batched = jd.simulate(paper.plant(np.array([3, 3, 3])), paper.config(5), paper.X0, 50, fields=("x", "u"))
    assert traj.x.shape == (50,) and traj.V is None
    assert traj.x.tobytes() == batched.x[1].tobytes() and traj.u.tobytes() == batched.u[1].tobytes()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(fields=("x", "w")), "fields must be distinct names out of x, u, eta"),
        (dict(fields=()), "fields must be distinct names"),
        (dict(fields=("x", "x")), "fields must be distinct names"),
        (dict(devices=0), r"devices must be a whole number in \[1, 2\]"),
        (dict(devices=3), r"devices must be a whole number in \[1, 2\]"),
        (dict(devices=1.5), "devices must be a whole number"),
    ],
)
def test_bad_fields_and_devices_are_value_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        jd.simulate(paper.plant(3), paper.config(5), paper.X0, 10, **kwargs)
