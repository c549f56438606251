"""The numba baseline of benchmarks/throughput.py computes what the engine computes.

Its trajectories match the numpy loop reference, and its per-draw metrics match ``jaxdelay.metrics`` on the
reference's trajectories, including the divergence freeze. Tiny sizes: numba's compile dominates.
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("numba", exc_type=ImportError)  # absent, or present but unusable (e.g. too new a numpy)

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "_baselines.py"
_spec = importlib.util.spec_from_file_location("benchmarks_baselines", _PATH)
B = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(B)

N_STEPS = 120


@pytest.fixture(scope="module")
def columns():
    return B.sample_columns(B.make_spec(p=3, n_draws=16, n_steps=N_STEPS, seed=1))


def one_ulp_sensitivity(columns, i):
    """How far the reference's x moves (relative) when x0 moves by one ulp: its own conditioning."""
    nudged = {**columns, "x0": columns["x0"].copy()}
    nudged["x0"][i] = np.nextafter(nudged["x0"][i], np.inf)
    return B.max_relative_difference(
        B.reference_run(nudged, i, N_STEPS)["x"], B.reference_run(columns, i, N_STEPS)["x"]
    )


def test_numba_trajectories_match_the_reference(columns):
    well_conditioned = [i for i in range(8) if one_ulp_sensitivity(columns, i) < 1e-12][:4]
    assert len(well_conditioned) >= 3
    worst = 0.0
    for i in well_conditioned:
        ref = B.reference_run(columns, i, N_STEPS)
        x, u = B.numba_trajectory(columns, i, N_STEPS)
        worst = max(worst, B.max_relative_difference(x, ref["x"]), B.max_relative_difference(u, ref["u"]))
    print(f"numba vs reference, draws {well_conditioned}: max relative difference of x and u {worst:.2e}")
    assert worst < 1e-10


def test_numba_metrics_match_numpy_metrics_of_reference_runs(columns):
    from jaxdelay.loop import metrics

    got = B.numba_batch(columns, N_STEPS)
    for i in range(columns["phi"].shape[0]):
        ref = B.reference_run(columns, i, N_STEPS)
        if np.abs(ref["x"]).max() > 1e3 * abs(columns["x0"][i]):
            continue  # past a large transient the last bits of x depend on rounding
        assert got["diverge_step"][i] == -1
        assert got["settle_step"][i] == metrics.settle_step(ref["x"], 1e-3)
        np.testing.assert_allclose(got["peak_abs_x"][i], metrics.peak_abs(ref["x"]), rtol=1e-12)
        np.testing.assert_allclose(got["peak_abs_u"][i], metrics.peak_abs(ref["u"]), rtol=1e-10)
        np.testing.assert_allclose(got["final_abs_x"][i], metrics.final_abs(ref["x"]), rtol=1e-6, atol=1e-300)
        assert got["n_projection"][i] == ref["projected"].sum()
        assert got["outcome"][i] == (B.CONVERGED if got["settle_step"][i] >= 0 else B.NOT_SETTLED)


def test_numba_freezes_a_diverging_draw_at_the_bound():
    # d = 4 > p = 1: the regulator's model cannot describe the plant, and it diverges.
    columns = {
        "phi": np.array([1.3, 1.3]),
        "gamma1": np.array([1.0, 1.0]),
        "gamma2": np.array([0.5, 0.5]),
        "d": np.array([4, 4]),
        "p": np.array([1, 1]),
        "x0": np.array([1.0, 1.0]),
        "phi_min": np.array([0.5, 0.5]),
        "gamma_min": np.array([0.01, 0.01]),
        "P0": np.array([5.0, 5.0]),
        "k0": np.array([0, 0]),
    }
    bound = 1e6
    with np.errstate(all="ignore"):
        ref = B.reference_run(columns, 0, N_STEPS)
    over = np.flatnonzero(~(np.abs(ref["x"]) <= bound))
    assert over.size, "the draw must diverge within the horizon"
    K = int(over[0])
    got = B.numba_batch(columns, N_STEPS, divergence_bound=bound)
    assert got["outcome"][0] == B.DIVERGED and got["diverge_step"][0] == K and got["settle_step"][0] == -1
    np.testing.assert_allclose(got["peak_abs_x"][0], np.abs(ref["x"][: K + 1]).max(), rtol=1e-9)
    np.testing.assert_allclose(got["final_abs_x"][0], abs(ref["x"][K]), rtol=1e-9)
    np.testing.assert_allclose(got["peak_abs_u"][0], np.abs(ref["u"][:K]).max(), rtol=1e-9)
