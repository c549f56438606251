"""A chunk's checksum (jaxdelay.study.store): the sha256 it records of each array covers the array's dtype and
shape as well as its bytes, so an array re-saved with the same bytes as another dtype or shape is recomputed on
resume, never used (the module docstring's "Verified chunks")."""

from __future__ import annotations

import numpy as np
import pytest
from test_faults import CHUNK, chunk_files, run, small_spec

from jaxdelay.study import store
from jaxdelay.study.results import Results, load_results


def test_an_arrays_hash_changes_with_its_dtype_and_shape_not_only_its_bytes():
    column = np.array([-1, 3, 7, 120], np.int64)
    same_bytes = {"int64": column, "uint64": column.view(np.uint64), "2x2": column.reshape(2, 2)}
    assert len({a.tobytes() for a in same_bytes.values()}) == 1
    hashes = store.array_hashes(same_bytes)
    assert len(set(hashes.values())) == 3, hashes
    assert store.array_hashes({"a": column.copy()})["a"] == hashes["int64"]  # the same array, the same hash


def as_uint64(part):
    """settle_step (int64, -1 where not settled) re-saved as uint64: -1 reads as 2^64 - 1."""
    return {**part.columns, "settle_step": part.columns["settle_step"].view(np.uint64)}, part.trajectories


def transposed(part):
    """The kept draw's theta_hat, (draws, steps, p + 3), re-saved as (draws, p + 3, steps)."""
    theta = part.trajectories["theta_hat"]
    return part.columns, {**part.trajectories, "theta_hat": theta.reshape(theta.shape[0], *theta.shape[:0:-1])}


@pytest.mark.parametrize("resave, name", [(as_uint64, "settle_step"), (transposed, "traj_theta_hat")])
def test_an_array_resaved_with_its_bytes_as_another_dtype_or_shape_is_recomputed(tmp_path, capsys, resave, name):
    out = tmp_path / "run"
    run(out, keep_trajectories=[1])
    path = chunk_files(out)[0]
    directory = store.SweepDirectory(out, small_spec(), CHUNK, np.array([1]), True, range(6))
    draws = np.arange(CHUNK)
    assert directory.read_chunk(0, draws) is not None  # as written
    part = load_results(path)
    columns, trajectories = resave(part)
    Results(columns, part.spec, part.metadata, part.grid_axes, trajectories).save(path)  # the same record
    resaved = load_results(path)
    key = name.removeprefix("traj_")
    arrays = resaved.trajectories if name.startswith("traj_") else resaved.columns
    original = part.trajectories if name.startswith("traj_") else part.columns
    assert arrays[key].tobytes() == original[key].tobytes()  # the bytes are the same ...
    assert (arrays[key].dtype, arrays[key].shape) != (original[key].dtype, original[key].shape)  # ... the array not
    assert directory.read_chunk(0, draws) is None
    line = capsys.readouterr().err.strip()
    assert line == f"jaxdelay: recomputing chunk 0: {path} has arrays that differ from their recorded sha256: {name}"


def test_a_resume_recomputes_a_column_resaved_as_another_dtype(tmp_path, capsys):
    out = tmp_path / "run"
    first = run(out)
    path = chunk_files(out)[2]
    part = load_results(path)
    Results(as_uint64(part)[0], part.spec, part.metadata, part.grid_axes).save(path)
    again = run(out, resume=True)
    assert capsys.readouterr().err.startswith("jaxdelay: recomputing chunk 2: ")
    assert again.columns["settle_step"].dtype == np.int64 and np.any(again.columns["settle_step"] == -1)
    np.testing.assert_array_equal(again.columns["settle_step"], first.columns["settle_step"])
