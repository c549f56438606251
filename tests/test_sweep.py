"""The sweep engine: invariance to chunking, devices and processes; crash safety and resume; merge."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay.loop import metrics
from jaxdelay.loop.batching import BLOCK
from jaxdelay.study import engine, sweep
from jaxdelay.study.results import load_results
from jaxdelay.study.spec import SweepSpec

SPEC = """
seed = 11
n_draws = 40
n_steps = 120
T = 0.1
x0 = { uniform = [-5.0, 5.0] }

[plant]
a = { uniform = [-1.0, 1.0] }
b = { uniform = [0.5, 20.0] }
tau = { uniform = [0.0, 0.8] }

[regulator]
p = { integers = [1, 8] }
P0 = { log_uniform = [1.0, 10.0] }
"""


def small_spec(**changes) -> SweepSpec:
    spec = SweepSpec.from_toml_text(SPEC, "test")
    return spec.replace(**changes) if changes else spec


def assert_same_columns(a, b):
    """Identical columns: integers exactly, floats to 1e-12 (only reduction order may differ)."""
    assert a.columns.keys() == b.columns.keys()
    for name, column in a.columns.items():
        other = b.columns[name]
        assert column.dtype == other.dtype, name
        if np.issubdtype(column.dtype, np.floating):
            np.testing.assert_allclose(column, other, rtol=1e-12, atol=0, err_msg=name)
        else:
            np.testing.assert_array_equal(column, other, err_msg=name)


@pytest.fixture(scope="module")
def baseline():
    return jd.run_sweep(small_spec(), chunk_size=7, devices=1, progress=False)


def test_columns_cover_every_draw_once_with_parameters_and_metrics(baseline):
    cols = baseline.columns
    np.testing.assert_array_equal(cols["draw"], np.arange(40))
    for name in (
        "a",
        "b",
        "tau",
        "phi",
        "gamma1",
        "gamma2",
        "d",
        "p",
        "x0",
        "settle_step",
        "outcome",
        "peak_ratio",
        "n_projection",
        "n_lyapunov_increase",
        "final_theta_error",
        "representable",
    ):
        assert cols[name].shape == (40,), name
    plant = jd.discretize(cols["a"], cols["b"], cols["tau"], 0.1)
    np.testing.assert_allclose(cols["gamma1"], plant.gamma1, rtol=1e-11)
    np.testing.assert_array_equal(cols["d"], plant.d)
    assert set(np.unique(cols["outcome"])) >= {metrics.OUTCOMES.index("converged"), metrics.OUTCOMES.index("diverged")}


@pytest.mark.parametrize("chunk_size", [1, 3, 13, 256])
def test_chunk_size_does_not_change_any_draw(baseline, chunk_size):
    assert_same_columns(jd.run_sweep(small_spec(), chunk_size=chunk_size, devices=1, progress=False), baseline)


def test_two_devices_give_the_same_draws(baseline):
    two = jd.run_sweep(small_spec(), chunk_size=7, devices=2, progress=False)
    assert len(two.metadata["devices"]) == 2
    assert_same_columns(two, baseline)


def test_metrics_match_a_full_trajectory_run(baseline):
    """The sweep's columns describe the same closed loop that simulate() runs."""
    cols = baseline.columns
    plant = jd.DiscretePlant(cols["phi"], cols["gamma1"], cols["gamma2"], cols["d"])
    config = jd.RegulatorConfig(p=cols["p"], phi_min=cols["phi_min"], gamma_min=cols["gamma_min"], P0=cols["P0"])
    traj = jd.simulate(plant, config, cols["x0"], 120)
    settled = cols["outcome"] <= metrics.OUTCOMES.index("not_settled")
    np.testing.assert_array_equal(metrics.settle_step(traj.x, 1e-3)[settled], cols["settle_step"][settled])
    np.testing.assert_allclose(metrics.peak_abs(traj.x)[settled], cols["peak_abs_x"][settled], rtol=1e-9)


def test_keep_trajectories_are_those_of_the_kept_draws():
    results = jd.run_sweep(small_spec(), chunk_size=16, devices=1, progress=False, keep_trajectories=[3, 17])
    traj = results.trajectories
    np.testing.assert_array_equal(traj["draw"], [3, 17])
    cols = results.columns
    for row, i in enumerate((3, 17)):
        one = jd.simulate(
            jd.DiscretePlant(cols["phi"][i], cols["gamma1"][i], cols["gamma2"][i], cols["d"][i]),
            jd.RegulatorConfig(int(cols["p"][i]), cols["phi_min"][i], cols["gamma_min"][i], P0=cols["P0"][i]),
            cols["x0"][i],
            120,
        )
        np.testing.assert_allclose(traj["x"][row], one.x, rtol=1e-12, atol=1e-300)


def test_saved_results_round_trip_and_the_run_refuses_to_clobber(tmp_path, baseline):
    out = tmp_path / "run"
    results = jd.run_sweep(small_spec(), out, chunk_size=7, devices=1, progress=False)
    assert_same_columns(load_results(out / "results.npz"), baseline)
    assert load_results(out / "results.npz").equals(results)
    before = (out / "sweep.json").read_text()
    with pytest.raises(ValueError, match="already holds a sweep"):
        jd.run_sweep(small_spec(), out, chunk_size=7, devices=1, progress=False)
    with pytest.raises(ValueError, match="different spec"):
        jd.run_sweep(small_spec(seed=12), out, chunk_size=7, devices=1, progress=False, resume=True)
    with pytest.raises(ValueError, match="chunk_size = 7"):
        jd.run_sweep(small_spec(), out, chunk_size=8, devices=1, progress=False, resume=True)
    assert (out / "sweep.json").read_text() == before
    assert load_results(out / "results.npz").equals(results)


def test_corrupt_or_foreign_chunk_is_recomputed(tmp_path, baseline):
    out = tmp_path / "run"
    jd.run_sweep(small_spec(), out, chunk_size=7, devices=1, progress=False)
    chunks = sorted((out / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 6
    chunks[1].write_bytes(chunks[1].read_bytes()[:200])  # truncated
    chunks[2].unlink()  # lost
    os.replace(chunks[4], chunks[3])  # the wrong chunk under this name
    # No chunk_size: a resume takes the one the sweep was started with (7; the default would be 64).
    resumed = jd.run_sweep(small_spec(), out, devices=1, progress=False, resume=True)
    assert_same_columns(resumed, baseline)
    assert resumed.metadata["chunk_size"] == 7


@pytest.mark.parametrize(
    "n_draws, n_devices, expected",
    [
        (1, 1, 64),
        (64, 1, 64),
        (65, 1, 128),
        (40, 2, 64),
        (300, 2, 192),
        (3000, 2, 768),
        (10**4, 2, 1024),
        (10**6, 1, 1024),
    ],
)
def test_default_chunk_is_whole_blocks_and_wastes_less_than_a_block_per_call(n_draws, n_devices, expected):
    chunk = sweep.default_chunk_size(n_draws, n_devices)
    assert chunk == expected and chunk % BLOCK == 0 and chunk <= sweep.DEFAULT_CHUNK
    calls = -(-n_draws // (chunk * n_devices))
    assert calls * chunk * n_devices - n_draws < calls * n_devices * BLOCK  # padding: under a block each


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(chunk_size=0), "chunk_size must be a whole number >= 1"),
        (dict(devices=99), "devices = 99"),
        (dict(keep_trajectories=[40]), "keep_trajectories"),
        (dict(process_index=2, process_count=2), "process_index"),
    ],
)
def test_bad_arguments_fail_before_anything_is_written(tmp_path, kwargs, match):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=match):
        jd.run_sweep(small_spec(), out, progress=False, **kwargs)
    assert not out.exists()


def test_process_shards_merge_into_the_single_process_result(tmp_path, baseline):
    out = tmp_path / "run"
    for index in (0, 1):
        jd.run_sweep(small_spec(), out, chunk_size=7, devices=1, progress=False, process_index=index, process_count=2)
    assert sorted(p.name for p in out.glob("shard_*.npz")) == ["shard_000.npz", "shard_001.npz"]
    assert_same_columns(jd.merge(out), baseline)
    assert_same_columns(load_results(out / "results.npz"), baseline)


def test_merge_refuses_missing_draws(tmp_path):
    out = tmp_path / "run"
    jd.run_sweep(small_spec(), out, chunk_size=7, devices=1, progress=False, process_index=0, process_count=2)
    with pytest.raises(ValueError, match="missing"):
        jd.merge(out)


# --- subprocess tests: a real SIGKILL, and two processes on JAX's distributed runtime ------------------


def cli(*args, **kwargs):
    return subprocess.Popen(
        [sys.executable, "-m", "jaxdelay", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


def test_sweep_killed_mid_run_resumes_to_the_same_results(tmp_path):
    spec = small_spec(n_draws=2000, n_steps=1000)
    config = tmp_path / "spec.toml"
    config.write_text(SPEC.replace("n_draws = 40", "n_draws = 2000").replace("n_steps = 120", "n_steps = 1000"))
    out = tmp_path / "run"
    run = cli("sweep", config, "--out", out, "--chunk-size", 8, "--devices", 1, "--no-progress")
    deadline = time.monotonic() + 120
    while len(list((out / "chunks").glob("chunk_*.npz"))) < 5 and time.monotonic() < deadline and run.poll() is None:
        time.sleep(0.005)
    run.send_signal(signal.SIGKILL)
    run.wait()
    done = len(list((out / "chunks").glob("chunk_*.npz")))
    assert not (out / "results.npz").exists() and 5 <= done < 250, f"killed after {done} of 250 chunks"
    resumed = cli("sweep", config, "--out", out, "--chunk-size", 8, "--devices", 1, "--no-progress", "--resume")
    stdout, stderr = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, stderr
    uninterrupted = jd.run_sweep(spec, chunk_size=8, devices=1, progress=False)
    assert_same_columns(load_results(out / "results.npz"), uninterrupted)
    assert not list(out.rglob("*.tmp")), "no temporary file survives"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_on_the_distributed_runtime(tmp_path, baseline):
    config = tmp_path / "spec.toml"
    config.write_text(SPEC)
    out, port = tmp_path / "run", free_port()
    runs = [
        cli(
            "sweep",
            config,
            "--out",
            out,
            "--chunk-size",
            7,
            "--devices",
            1,
            "--no-progress",
            "--coordinator",
            f"127.0.0.1:{port}",
            "--num-processes",
            2,
            "--process-id",
            index,
        )
        for index in (0, 1)
    ]
    for run in runs:
        _, stderr = run.communicate(timeout=300)
        assert run.returncode == 0, stderr
    assert json.loads((out / "sweep.json").read_text())["fingerprint"] == small_spec().fingerprint()
    merged = cli("merge", out)
    _, stderr = merged.communicate(timeout=300)
    assert merged.returncode == 0, stderr
    assert_same_columns(load_results(out / "results.npz"), baseline)


def test_cli_sweep_writes_results_and_figures_and_show_reads_them(tmp_path, capsys):
    from jaxdelay.cli import main

    config = tmp_path / "grid.toml"
    config.write_text(
        SPEC.replace("n_draws = 40\n", "")
        .replace("p = { integers = [1, 8] }", "")
        .replace("tau = { uniform = [0.0, 0.8] }", "delay_fraction = { uniform = [0.0, 1.0] }")
        + "\n[grid]\nreplicates = 4\np = [1, 2, 3]\nd = [0, 1, 2, 3]\n"
    )
    out = tmp_path / "run"
    assert main(["sweep", config, "--out", out, "--devices", 2, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "48 draws x 120 steps" in printed
    # The compact p x d table: a header row and one row per p, cells d > p marked.
    lines = printed.splitlines()
    table = lines[lines.index(next(line for line in lines if line.split()[:3] == ["p", "\\", "d"])) :][:4]
    assert [line.split()[0] for line in table] == ["p", "1", "2", "3"] and "*" in table[1]
    for name in ("results.npz", "settle_heatmap.png", "failure_heatmap.png", "outcome_rates.png"):
        assert (out / name).stat().st_size > 1000, name
    assert main(["show", out]) == 0
    assert "48 draws x 120 steps" in capsys.readouterr().out
    assert main(["show", out, "--long"]) == 0
    long = capsys.readouterr().out
    assert len([line for line in long.splitlines() if "] " in line]) == 1 + 12, "an overall row and one per cell"
    assert main(["sweep", config, "--out", out, "--devices", 2, "--no-progress"]) == 2  # refuses to clobber
    assert "already holds a sweep" in capsys.readouterr().err


def test_a_second_sweep_with_the_same_shapes_does_not_compile_again(baseline):
    spec = small_spec(seed=99)  # other draws, same shapes as the baseline's spec
    jd.run_sweep(spec, chunk_size=7, devices=1, progress=False)
    compiled = (
        engine.sharded_metrics.cache_info().currsize,
        engine.Engine(spec, 7, [jax.devices()[0]]).metrics._cache_size(),
    )
    jd.run_sweep(small_spec(seed=100), chunk_size=7, devices=1, progress=False)
    again = (
        engine.sharded_metrics.cache_info().currsize,
        engine.Engine(spec, 7, [jax.devices()[0]]).metrics._cache_size(),
    )
    assert again == compiled
    # Another chunk size that needs the same number of blocks per call runs the same compiled kernel.
    jd.run_sweep(spec, chunk_size=BLOCK - 1, devices=1, progress=False)
    assert engine.Engine(spec, 7, [jax.devices()[0]]).metrics._cache_size() == compiled[1]


def test_a_second_cli_sweep_compiles_nothing_new(tmp_path):
    """The CLI's persistent compilation cache: the second process finds every kernel on disk."""
    config = tmp_path / "spec.toml"
    config.write_text(SPEC)
    cache = tmp_path / "xla"
    env = {**os.environ, "JAXDELAY_CACHE_DIR": str(cache)}

    def entries():
        return sorted(path.name for path in cache.rglob("*") if path.is_file())

    for run_index, out in enumerate((tmp_path / "first", tmp_path / "second")):
        before = entries()
        run = cli("sweep", config, "--out", out, "--devices", 1, "--no-progress", env=env)
        _, stderr = run.communicate(timeout=300)
        assert run.returncode == 0, stderr
        if run_index == 0:
            assert len(entries()) > len(before), "the first run stores its compiled kernels"
        else:
            assert entries() == before, "the second run reuses them and stores nothing new"
    assert_same_columns(
        load_results(tmp_path / "first" / "results.npz"), load_results(tmp_path / "second" / "results.npz")
    )
    disabled = cli(
        "sweep",
        config,
        "--out",
        tmp_path / "third",
        "--devices",
        1,
        "--no-progress",
        "--no-compile-cache",
        env={**env, "JAXDELAY_CACHE_DIR": str(tmp_path / "unused")},
    )
    _, stderr = disabled.communicate(timeout=300)
    assert disabled.returncode == 0, stderr
    assert not (tmp_path / "unused").exists()
