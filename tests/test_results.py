"""jaxdelay.results and jaxdelay.stats: exact save/load, atomic writes, summaries against hand counts."""

import json
import math
import os
import sys
import warnings
import zipfile

import numpy as np
import pytest

from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study.results import Results, load_results
from jaxdelay.study.stats import quantile, wilson_interval
from jaxdelay.study.summary import Summary

CONV, NOT_SETTLED, DIV, NON_FINITE = range(4)
Z95 = 1.959963984540054  # standard normal 0.975 quantile, typed in so the test does not share the code's source
GRID = [("tau", (0.1, 0.2, 0.3)), ("gain", (1, 2))]  # 6 cells, row-major: cell = 2 * i_tau + i_gain


def sweep_like(n=12, seed=0, grid=GRID, with_traj=True):
    """A Results with every column a sweep produces, in the dtypes it produces them."""
    rng = np.random.default_rng(seed)
    n_cells = int(np.prod([len(v) for _, v in grid]))
    outcome = rng.integers(0, 4, n).astype(np.int8)
    settle = np.where(outcome == CONV, rng.integers(0, 200, n), -1).astype(np.int64)
    cols = {
        "draw": np.arange(n, dtype=np.int64),
        "phi": rng.normal(size=n),
        "gamma1": rng.random(n),
        "gamma2": rng.random(n),
        "d": rng.integers(0, 4, n),
        "x0": rng.normal(size=n),
        "p": np.full(n, 3, dtype=np.int64),
        "phi_min": np.full(n, 0.1),
        "gamma_min": np.full(n, 0.01),
        "P0": np.full(n, 100.0),
        "k0": np.full(n, 5, dtype=np.int64),
        "cell": (np.arange(n) % n_cells).astype(np.int64),
        "tau": rng.random(n),
        "settle_step": settle,
        "peak_abs_x": np.where(outcome == NON_FINITE, np.inf, rng.random(n)),
        "peak_abs_u": rng.random(n),
        "final_abs_x": rng.random(n),
        "peak_ratio": 1.0 + rng.random(n),
        "diverge_step": np.where(outcome == DIV, 7, -1).astype(np.int64),
        "outcome": outcome,
        "n_projection": rng.integers(0, 9, n),
        "n_lyapunov_increase": rng.integers(-1, 3, n),
        "max_lyapunov_increase": rng.random(n),
        "final_theta_error": rng.random(n),
        "representable": rng.random(n) < 0.5,
    }
    traj = None
    if with_traj:
        k, steps = 3, 5
        traj = {name: rng.normal(size=(k, steps)) for name in ("x", "u", "eta", "eta_hat", "V")}
        traj["theta_hat"] = rng.normal(size=(k, steps, 4))
        traj["draw"] = np.array([1, 4, n - 1], dtype=np.int64)
    spec = {"n_draws": n, "plant": {"a": [-1.0, 1.0], "sampler": "uniform"}, "tol": 0.02, "grid": [["tau", [0.1]]]}
    metadata = {
        "seed": seed,
        "n_draws": n,
        "precision": "float64",
        "devices": ["cpu:0"],
        "wall_time_s": 0.1 + 0.2,  # a float with a long repr: JSON must keep every bit
        "created": "2024-01-01T00:00:00+00:00",
    }
    return Results(cols, spec, metadata, grid, traj)


def minimal(outcome, settle=None, **extra):
    outcome = np.asarray(outcome, dtype=np.int64)
    if settle is None:
        settle = np.where(outcome == CONV, 10, -1)
    return Results({"outcome": outcome, "settle_step": np.asarray(settle, dtype=np.int64), **extra})


# --- save / load -----------------------------------------------------------------------------------------


def test_round_trip_is_exact(tmp_path):
    res = sweep_like()
    path = tmp_path / "sweep.npz"
    res.save(path)
    back = load_results(path)
    assert back.equals(res)
    assert list(back.columns) == list(res.columns)
    for name, col in res.columns.items():
        assert back.columns[name].dtype == col.dtype, name
        np.testing.assert_array_equal(back.columns[name], col)
    assert back.spec == res.spec and back.metadata == res.metadata
    assert back.metadata["wall_time_s"] == 0.1 + 0.2
    assert back.grid_axes == [("tau", (0.1, 0.2, 0.3)), ("gain", (1, 2))]
    assert type(back.grid_axes[1][1][0]) is int
    assert back.trajectories.keys() == res.trajectories.keys()
    for name, arr in res.trajectories.items():
        assert back.trajectories[name].dtype == arr.dtype and back.trajectories[name].shape == arr.shape
        np.testing.assert_array_equal(back.trajectories[name], arr)


def test_round_trip_without_trajectories_or_grid(tmp_path):
    res = sweep_like(grid=[], with_traj=False)
    res.save(tmp_path / "r.npz")
    back = load_results(tmp_path / "r.npz")
    assert back.equals(res) and back.trajectories is None and back.grid_axes == []


def test_plain_numpy_reads_the_file_without_pickle(tmp_path):
    res = sweep_like()
    path = tmp_path / "sweep.npz"
    res.save(path)
    with np.load(path, allow_pickle=False) as npz:
        for name, col in res.columns.items():
            assert npz[name].dtype == col.dtype
            np.testing.assert_array_equal(npz[name], col)
        np.testing.assert_array_equal(npz["traj_theta_hat"], res.trajectories["theta_hat"])
        assert npz["__spec__"].shape == () and json.loads(str(npz["__spec__"])) == res.spec
        assert json.loads(str(npz["__metadata__"]))["seed"] == 0
        assert json.loads(str(npz["__grid__"])) == [["tau", [0.1, 0.2, 0.3]], ["gain", [1, 2]]]
    with zipfile.ZipFile(path) as zf:  # one member per array, nothing else
        assert all(name.endswith(".npy") for name in zf.namelist())


def test_save_writes_exactly_the_path_and_leaves_no_temp_file(tmp_path):
    minimal([0, 1]).save(tmp_path / "out")  # no suffix added
    assert os.listdir(tmp_path) == ["out"]
    old = minimal([0, 1])
    new = minimal([2, 2, 3])
    path = tmp_path / "out"
    old.save(path)
    new.save(path)
    assert load_results(path).equals(new)
    assert os.listdir(tmp_path) == ["out"]


def test_failed_write_leaves_the_old_file_intact(tmp_path, monkeypatch):
    path = tmp_path / "r.npz"
    old = sweep_like(seed=1)
    old.save(path)
    before = path.read_bytes()

    def half_written(member, array, **kwargs):
        member.write(b"\x93NUMPY partial")
        raise OSError("disk full")

    monkeypatch.setattr(np.lib.format, "write_array", half_written)
    with pytest.raises(OSError, match="disk full"):
        sweep_like(seed=2).save(path)
    assert path.read_bytes() == before
    assert load_results(path).equals(old)
    assert os.listdir(tmp_path) == ["r.npz"]


def _saved_bytes(tmp_path):
    path = tmp_path / "good.npz"
    sweep_like().save(path)
    return path.read_bytes()


@pytest.mark.parametrize(
    "damage",
    [
        lambda b: b[: len(b) // 2],  # truncated: no central directory
        lambda b: b[:-10],  # truncated end record
        lambda b: b"",
        lambda b: b"not a zip file at all",
        # one byte of column data flipped: only the CRC notices
        lambda b: b.replace(np.full(12, 100.0).tobytes(), np.full(12, 101.0).tobytes()),
    ],
    ids=["half", "tail", "empty", "garbage", "bitflip"],
)
def test_damaged_file_is_a_value_error_naming_the_path(tmp_path, damage):
    good = _saved_bytes(tmp_path)
    bad = damage(good)
    assert bad != good
    path = tmp_path / "bad.npz"
    path.write_bytes(bad)
    with pytest.raises(ValueError, match="bad.npz"):
        load_results(path)


def test_missing_file_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="nope.npz"):
        load_results(tmp_path / "nope.npz")


def test_foreign_npz_and_npy_are_not_results(tmp_path):
    np.savez(tmp_path / "other.npz", outcome=np.zeros(3, dtype=np.int64), settle_step=np.zeros(3, dtype=np.int64))
    with pytest.raises(ValueError, match="other.npz is not a jaxdelay results file"):
        load_results(tmp_path / "other.npz")
    np.save(tmp_path / "plain.npy", np.arange(3))
    with pytest.raises(ValueError, match="not a jaxdelay results file"):
        load_results(tmp_path / "plain.npy")


def test_invalid_content_is_a_value_error(tmp_path):
    path = tmp_path / "r.npz"
    minimal([0, 1]).save(path)
    with np.load(path) as npz:
        arrays = dict(npz)
    arrays["outcome"] = np.array([0, 7])
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="r.npz holds invalid results: .*outcome"):
        load_results(path)


# --- validation ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("columns", "match"),
    [
        ({"outcome": np.zeros(2, np.int64)}, "missing \\['settle_step'\\]"),
        ({"outcome": np.zeros((2, 1), np.int64), "settle_step": np.zeros(2, np.int64)}, "must be 1-D"),
        ({"outcome": np.zeros(2, np.int64), "settle_step": np.zeros(3, np.int64)}, "has 3 draws"),
        ({"outcome": np.array([0, 4]), "settle_step": np.zeros(2, np.int64)}, "indices 0..3"),
        ({"outcome": np.array([0, -1]), "settle_step": np.zeros(2, np.int64)}, "indices 0..3"),
        ({"outcome": np.array([0.0, 1.0]), "settle_step": np.zeros(2, np.int64)}, "integer dtype"),
        ({"outcome": np.array([0, 1]), "settle_step": np.array([-1, -1])}, "wherever the outcome is 'converged'"),
        ({"outcome": np.array([1, 1]), "settle_step": np.array([-2, -1])}, ">= -1"),
        (
            {"outcome": np.array([1, 1]), "settle_step": np.array([-1, -1]), "draw": np.array([3, 3])},
            "duplicates \\[3\\]",
        ),
        ({"outcome": np.array([1]), "settle_step": np.array([-1]), "cell": np.array([1])}, "'cell' must be in 0..0"),
        ({"outcome": np.array([1]), "settle_step": np.array([-1]), "peak_ratio": np.array([np.nan])}, "finite"),
        ({"outcome": np.array([1]), "settle_step": np.array([-1]), "__spec__": np.array([1])}, "reserved"),
        ({"outcome": np.array([1]), "settle_step": np.array([-1]), "traj_x": np.array([1])}, "reserved"),
        ({"outcome": np.array([1]), "settle_step": np.array([-1]), "o": np.array([None])}, "without pickle"),
    ],
)
def test_invalid_columns_are_rejected(columns, match):
    with pytest.raises(ValueError, match=match):
        Results(columns)


def test_invalid_spec_grid_and_trajectories_are_rejected():
    ok = {"outcome": np.array([1, 1]), "settle_step": np.array([-1, -1]), "cell": np.array([0, 1])}
    with pytest.raises(ValueError, match="spec must be JSON-able"):
        Results(ok, spec={"s": {1, 2}})
    with pytest.raises(ValueError, match="metadata must be JSON-able"):
        Results(ok, metadata={"t": float("nan")})
    with pytest.raises(ValueError, match="unique"):
        Results(ok, grid_axes=[("a", (1,)), ("a", (1, 2))])
    with pytest.raises(ValueError, match="clashes"):
        Results(ok, grid_axes=[("n", (1, 2))])
    with pytest.raises(ValueError, match="'cell' must be in 0..0"):
        Results(ok)  # no grid: one cell
    with pytest.raises(ValueError, match="need the 'cell' column"):
        Results({"outcome": np.array([1]), "settle_step": np.array([-1])}, grid_axes=[("a", (1, 2))])
    with pytest.raises(ValueError, match="including 'draw'"):
        Results(ok, grid_axes=[("a", (1, 2))], trajectories={"x": np.zeros((1, 3))})
    with pytest.raises(ValueError, match="not in the columns: \\[2\\]"):
        Results(ok, grid_axes=[("a", (1, 2))], trajectories={"x": np.zeros((1, 3)), "draw": np.array([2])})
    with pytest.raises(ValueError, match="has 1 draws but other trajectories have 2"):
        Results(ok, grid_axes=[("a", (1, 2))], trajectories={"x": np.zeros((2, 3)), "draw": np.array([0])})


def test_spec_and_metadata_are_held_in_their_json_form():
    res = Results(
        {"outcome": np.array([1]), "settle_step": np.array([-1])},
        spec={"t": (1, 2)},
        metadata={"seed": np.int64(5), "x": np.float64(0.5)},
    )
    assert res.spec == {"t": [1, 2]}
    assert res.metadata == {"seed": 5, "x": 0.5} and type(res.metadata["seed"]) is int


def test_len_and_outcome_names():
    res = minimal([0, 3, 2, 1, 2])
    assert len(res) == 5
    assert res.outcome_names().tolist() == ["converged", "non_finite", "diverged", "not_settled", "diverged"]


# --- select / concat -------------------------------------------------------------------------------------


def test_select_by_mask_and_indices_keeps_metadata_and_matching_trajectories():
    res = sweep_like(n=12)  # trajectories of draws 1, 4, 11
    sub = res.select(res.columns["draw"] >= 4)
    assert len(sub) == 8 and sub.metadata == res.metadata and sub.grid_axes == res.grid_axes
    assert sub.trajectories["draw"].tolist() == [4, 11]
    np.testing.assert_array_equal(sub.trajectories["theta_hat"], res.trajectories["theta_hat"][1:])
    picked = res.select([11, 1])
    assert picked.columns["draw"].tolist() == [11, 1]
    np.testing.assert_array_equal(picked.columns["phi"], res.columns["phi"][[11, 1]])
    assert picked.trajectories["draw"].tolist() == [1, 11]
    assert len(res.select([])) == 0
    for bad, match in [
        ([1, 1], "unique"),
        ([12], "0..11"),
        ([-1], "0..11"),
        (np.ones(3, bool), "shape"),
        ([0.5], "integer"),
    ]:
        with pytest.raises(ValueError, match=match):
            res.select(bad)


def test_select_without_draw_column_renumbers_trajectory_rows():
    res = Results(
        {"outcome": np.array([1, 1, 1, 1]), "settle_step": np.full(4, -1)},
        trajectories={"x": np.array([[0.0], [2.0], [3.0]]), "draw": np.array([0, 2, 3])},
    )
    sub = res.select([3, 2])
    assert sub.trajectories["draw"].tolist() == [1, 0]
    assert sub.trajectories["x"].ravel().tolist() == [2.0, 3.0]


def test_concat_restores_draw_order_from_shuffled_shards():
    res = sweep_like(n=12)
    rng = np.random.default_rng(5)
    perm = rng.permutation(12)
    shards = [res.select(perm[:5]), res.select(perm[5:9]), res.select(perm[9:])]
    merged = Results.concat([shards[2], shards[0], shards[1]])
    assert merged.equals(res)
    assert Results.concat([res]).equals(res)
    new_meta = {"n_processes": 3}
    assert Results.concat(shards, metadata=new_meta).metadata == new_meta


def test_concat_without_draw_column_stacks_and_offsets_trajectories():
    a = Results(
        {"outcome": np.array([1, 1]), "settle_step": np.full(2, -1)},
        trajectories={"x": np.array([[1.0], [2.0]]), "draw": np.array([0, 1])},
    )
    b = Results({"outcome": np.array([2]), "settle_step": np.full(1, -1)})
    c = Results(
        {"outcome": np.array([3, 3]), "settle_step": np.full(2, -1)},
        trajectories={"x": np.array([[5.0]]), "draw": np.array([1])},
    )
    merged = Results.concat([a, b, c])
    assert merged.columns["outcome"].tolist() == [1, 1, 2, 3, 3]
    assert merged.trajectories["draw"].tolist() == [0, 1, 4]
    assert merged.trajectories["x"].ravel().tolist() == [1.0, 2.0, 5.0]


def test_concat_rejects_duplicates_and_mismatches():
    res = sweep_like(n=12)
    with pytest.raises(ValueError, match="duplicates \\[3\\]"):
        Results.concat([res.select([0, 3]), res.select([3, 5])])
    other_spec = Results(res.columns, {**res.spec, "tol": 0.05}, res.metadata, res.grid_axes)
    with pytest.raises(ValueError, match="parts\\[1\\] has a different spec"):
        Results.concat([res, other_spec])
    fewer = Results({k: v for k, v in res.columns.items() if k != "tau"}, res.spec, res.metadata, res.grid_axes)
    with pytest.raises(ValueError, match="parts\\[1\\] has columns"):
        Results.concat([res.select([0]), fewer.select([1])])
    narrow = Results(
        {**res.columns, "outcome": res.columns["outcome"].astype(np.int64)}, res.spec, res.metadata, res.grid_axes
    )
    with pytest.raises(ValueError, match="parts\\[1\\] has columns"):
        Results.concat([res.select([0]), narrow.select([1])])
    with pytest.raises(ValueError, match="grid axes"):
        Results.concat([res, Results(res.columns, res.spec, res.metadata, [("tau", (1, 2, 3, 4, 5, 6))])])
    with pytest.raises(ValueError, match="at least one"):
        Results.concat([])


# --- Wilson interval and quantile ------------------------------------------------------------------------


def wilson_by_hand(k, n, z=Z95):
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize(("k", "n"), [(0, 10), (10, 10), (5, 10), (81, 263), (8, 10), (1, 1)])
def test_wilson_matches_the_formula(k, n):
    low, high = wilson_interval(k, n)
    assert isinstance(low, float) and isinstance(high, float)
    exp_low, exp_high = wilson_by_hand(k, n)
    assert low == pytest.approx(exp_low, abs=1e-14) and high == pytest.approx(exp_high, abs=1e-14)
    # Independent of the closed form: the bounds are the roots of (p_hat - q)^2 = z^2 q (1 - q) / n.
    for q in (low, high):
        assert (k / n - q) ** 2 == pytest.approx(Z95**2 * q * (1 - q) / n, abs=1e-13)


def test_wilson_known_values():
    assert wilson_interval(8, 10) == pytest.approx((0.490, 0.943), abs=5e-4)  # textbook example
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.2775328, abs=1e-7))
    assert wilson_interval(10, 10) == (pytest.approx(0.7224672, abs=1e-7), 1.0)
    assert wilson_interval(5, 10) == pytest.approx((0.2365931, 0.7634069), abs=1e-7)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    low99, high99 = wilson_interval(8, 10, confidence=0.99)
    assert low99 < 0.490 and high99 > 0.943


def test_wilson_is_vectorised_and_checks_its_input():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        low, high = wilson_interval(np.array([[0, 3], [0, 7]]), np.array([0, 10]))
    assert low.shape == high.shape == (2, 2)
    assert (low[0, 0], high[0, 0]) == (0.0, 1.0) and (low[1, 0], high[1, 0]) == (0.0, 1.0)
    assert low[1, 1] == pytest.approx(wilson_by_hand(7, 10)[0], abs=1e-14)
    assert high[0, 1] == pytest.approx(wilson_by_hand(3, 10)[1], abs=1e-14)
    for args, match in [
        ((11, 10), "<= n"),
        ((-1, 10), "successes"),
        ((1.5, 10), "successes"),
        ((1, 10, 1.0), "confidence"),
    ]:
        with pytest.raises(ValueError, match=match):
            wilson_interval(*args)


def test_quantile():
    assert quantile(np.array([10, 20, 30, 40]), 0.5) == 25.0
    assert quantile(np.array([10, 20, 30, 40]), 0.9) == pytest.approx(37.0)
    assert quantile(np.zeros(0), 0.5) is None
    with pytest.raises(ValueError, match="finite"):
        quantile(np.array([1.0, np.nan]), 0.5)


# --- summary ---------------------------------------------------------------------------------------------


def hand_built():
    """Outcomes chosen per cell so every rate is countable by eye. Grid 3 x 2 = 6 cells."""
    outcome, settle, cell, ratio = [], [], [], []

    def add(c, o, s=-1, r=1.0):
        cell.append(c), outcome.append(o), settle.append(s), ratio.append(r)

    for s in (10, 20, 30, 40):  # cell 0: 4 converged, 1 not settled
        add(0, CONV, s, r=2.0)
    add(0, NOT_SETTLED, r=4.0)
    for _ in range(3):  # cell 3 (tau=0.2, gain=2): every draw diverged
        add(3, DIV, r=9.0)
    add(5, NON_FINITE)  # cell 5: one non-finite; cells 1, 2, 4 empty
    add(5, DIV, 5)  # settled but diverged: not a converged settling step
    n = len(outcome)
    return Results(
        {
            "outcome": np.array(outcome, dtype=np.int8),
            "settle_step": np.array(settle, dtype=np.int64),
            "cell": np.array(cell, dtype=np.int64),
            "peak_ratio": np.array(ratio),
            "draw": np.arange(n, dtype=np.int64),
        },
        grid_axes=GRID,
    )


def test_summary_rates_match_hand_counts():
    rows = hand_built().summary().rows
    assert [r["cell"] for r in rows] == [None, 0, 1, 2, 3, 4, 5]
    expected_counts = {  # cell -> counts of (converged, not_settled, diverged, non_finite)
        None: (4, 1, 4, 1),
        0: (4, 1, 0, 0),
        1: (0, 0, 0, 0),
        2: (0, 0, 0, 0),
        3: (0, 0, 3, 0),
        4: (0, 0, 0, 0),
        5: (0, 0, 1, 1),
    }
    for row in rows:
        counts = expected_counts[row["cell"]]
        assert row["n"] == sum(counts)
        for name, k in zip(OUTCOMES, counts, strict=True):
            assert row[f"{name}_count"] == k
            if row["n"] == 0:
                assert row[f"{name}_rate"] is None and (row[f"{name}_low"], row[f"{name}_high"]) == (0.0, 1.0)
            else:
                assert row[f"{name}_rate"] == k / row["n"]
                assert (row[f"{name}_low"], row[f"{name}_high"]) == pytest.approx(
                    wilson_by_hand(k, row["n"]), abs=1e-14
                )
    overall, cell0, cell3, cell5 = rows[0], rows[1], rows[4], rows[6]
    assert overall["settle_median"] == 25.0 and overall["settle_p90"] == pytest.approx(37.0)
    assert overall["peak_ratio_median"] == 2.0  # 1,1 2,2,2,2 4 9,9,9
    assert cell0["peak_ratio_p90"] == pytest.approx(3.2)  # 2,2,2,2,4
    assert cell3["diverged_rate"] == 1.0 and cell3["diverged_high"] == 1.0
    assert cell3["settle_median"] is None and cell3["settle_p90"] is None and cell3["peak_ratio_median"] == 9.0
    assert cell5["settle_median"] is None  # the diverged draw's settle_step 5 is not counted
    assert rows[2]["peak_ratio_median"] is None


def test_summary_rows_carry_the_cells_grid_values():
    rows = hand_built().summary().rows
    assert (rows[0]["tau"], rows[0]["gain"]) == (None, None)
    tau, gain = GRID[0][1], GRID[1][1]
    for row in rows[1:]:
        c = row["cell"]
        assert (row["tau"], row["gain"]) == (tau[c // 2], gain[c % 2])
    assert (rows[4]["tau"], rows[4]["gain"]) == (0.2, 2)


def _walk(obj):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _walk(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _walk(v)
    else:
        yield obj


@pytest.mark.parametrize(
    "res",
    [
        hand_built(),
        minimal([DIV, DIV, DIV]),  # nothing converged, no peak_ratio column
        minimal([]),  # no draws at all
        hand_built().select(np.zeros(10, bool)),
    ],
    ids=["cells", "all-diverged", "empty", "empty-grid"],
)
def test_summary_has_no_nan_and_no_warning(res):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        summary = res.summary()
        text = str(summary)
        as_dict = summary.to_dict()
    assert isinstance(summary, Summary)
    values = list(_walk(as_dict))
    assert all(v is None or isinstance(v, (str, int, float)) for v in values)
    assert not any(isinstance(v, float) and not math.isfinite(v) for v in values)
    json.dumps(as_dict, allow_nan=False)
    assert "nan" not in text.lower()


def test_summary_text_is_an_aligned_table():
    text = str(hand_built().summary())
    lines = text.splitlines()
    table = lines[1:]
    assert len(table) == 1 + 7  # header, overall, 6 cells
    assert len({len(line) for line in table}) == 1
    assert table[0].split()[:4] == ["cell", "tau", "gain", "n"]
    overall = table[1].split()
    assert overall[:4] == ["all", "-", "-", "10"]
    assert "40.0% [" in table[1] and "100.0% [" in table[5]
    low, high = wilson_by_hand(4, 10)
    assert f"40.0% [{100 * low:.1f}, {100 * high:.1f}]" in table[1]
    assert table[3].split()[:4] == ["1", "0.1", "2", "0"] and table[3].split()[4:] == ["-"] * 8


def test_summary_without_grid_is_one_row():
    summary = minimal([0, 0, 1]).summary()
    assert len(summary.rows) == 1 and summary.rows[0]["converged_count"] == 2
    assert summary.to_dict()["grid_axes"] == []


# --- pandas ----------------------------------------------------------------------------------------------


def test_to_pandas_without_pandas_says_what_to_do(monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # makes `import pandas` raise ImportError
    with pytest.raises(ImportError, match="needs pandas.*pip install pandas"):
        minimal([0]).to_pandas()


def test_to_pandas():
    pd = pytest.importorskip("pandas")
    res = sweep_like()
    frame = res.to_pandas()
    assert list(frame.columns) == [*res.columns, "outcome_name"]
    assert frame["outcome_name"].tolist() == res.outcome_names().tolist()
    assert isinstance(frame["outcome_name"].dtype, pd.CategoricalDtype)
    assert list(frame["outcome_name"].cat.categories) == list(OUTCOMES)
    assert frame["d"].dtype == np.int64 and frame["representable"].dtype == bool
