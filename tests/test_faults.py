"""Fault injection on a sweep directory: one writer, nothing foreign overwritten, verified chunks, refused mixes,
resources checked first, one-line errors, finite metrics, kept trajectories chunk by chunk; and what an independent
reliability probe found (section 9).

The subprocess tests send real signals (SIGKILL, SIGINT) to ``jaxdelay sweep``; a full disk is an ``OSError``
raised from a monkeypatched write.
"""

from __future__ import annotations

import errno
import json
import math
import os
import signal
import subprocess
import sys
import time
import tracemalloc
import zipfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from test_sweep import SPEC as SWEEP_SPEC

import jaxdelay as jd
from jaxdelay import cli
from jaxdelay.loop.accumulate import theta_error
from jaxdelay.study import resources, store
from jaxdelay.study.results import Results, load_results
from jaxdelay.study.spec import SweepSpec

# test_sweep.py's spec with fewer draws: the same shapes (n_steps, p and delay ranges) share compiled kernels.
SPEC = SWEEP_SPEC.replace("seed = 11", "seed = 5").replace("n_draws = 40", "n_draws = 24")
assert "seed = 5" in SPEC and "n_draws = 24" in SPEC
CHUNK = 4  # 6 chunks
# A sweep long enough to be signalled mid-run (test_sweep.py's SIGKILL test runs the same one).
LONG = SPEC.replace("n_draws = 24", "n_draws = 2000").replace("n_steps = 120", "n_steps = 1000")


def small_spec(**changes) -> SweepSpec:
    spec = SweepSpec.from_toml_text(SPEC, "test")
    return spec.replace(**changes) if changes else spec


def run(out=None, spec=None, **kwargs):
    kwargs = {"chunk_size": CHUNK, "devices": 1, "progress": False, **kwargs}
    return jd.run_sweep(small_spec() if spec is None else spec, out, **kwargs)


@pytest.fixture(scope="module")
def baseline():
    return run(keep_trajectories=[1, 9, 10])


def assert_same(a: Results, b: Results) -> None:
    """Bitwise equal columns and trajectories."""
    assert a.columns.keys() == b.columns.keys()
    for name in a.columns:
        np.testing.assert_array_equal(a.columns[name], b.columns[name], err_msg=name)
    assert (a.trajectories is None) == (b.trajectories is None)
    for name in a.trajectories or {}:
        np.testing.assert_array_equal(a.trajectories[name], b.trajectories[name], err_msg=name)


def one_error_line(capsys) -> str:
    """The one line stderr holds besides the study's warnings (``warning: ...``, printed before compute)."""
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if not line.startswith("warning: ")]
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


def chunk_files(out):
    return sorted((out / "chunks").glob("chunk_*.npz"))


def cli_process(*args, env=None):
    return subprocess.Popen(
        [sys.executable, "-m", "jaxdelay", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def start_long_sweep(tmp_path):
    """A CLI sweep of LONG into tmp_path/run, returned once it has written a few chunks."""
    config = tmp_path / "long.toml"
    config.write_text(LONG)
    out = tmp_path / "run"
    process = cli_process("sweep", config, "--out", out, "--chunk-size", 8, "--devices", 1, "--no-progress")
    deadline = time.monotonic() + 120
    while len(chunk_files(out)) < 3 and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.005)
    assert process.poll() is None, process.communicate()[1]
    return process, out


@pytest.fixture(scope="module")
def long_baseline():
    return jd.run_sweep(SweepSpec.from_toml_text(LONG, "long"), chunk_size=8, devices=1, progress=False)


# --- 1. one writer per directory ------------------------------------------------------------------------


def test_a_second_writer_is_refused_naming_the_holder(tmp_path):
    out = tmp_path / "run"
    run(out)
    with store.lock_directory(out):  # held by "another writer": this process, through its own descriptor
        for kwargs in (dict(resume=True), dict(spec=small_spec(seed=6)), dict(spec=small_spec(seed=6), resume=True)):
            with pytest.raises(ValueError, match=f"in use by another jaxdelay process \\(pid {os.getpid()} on "):
                run(out, **kwargs)
        with pytest.raises(ValueError, match=f"pid {os.getpid()}"):
            jd.merge(out)
        # A process of a multi-process run, which takes it shared, is refused as well.
        with pytest.raises(ValueError, match=f"pid {os.getpid()}"):
            run(out, resume=True, process_index=1, process_count=2)
    run(out, resume=True)  # released with the block


def test_processes_of_one_run_share_the_directory_but_not_a_process_index(tmp_path):
    with store.lock_directory(tmp_path, 0, 2), store.lock_directory(tmp_path, 1, 2):
        with pytest.raises(ValueError, match=f"a multi-process run: pid {os.getpid()} on .*, pid {os.getpid()}"):
            with store.lock_directory(tmp_path):
                pass
        with pytest.raises(ValueError, match=f"pid {os.getpid()}"):
            with store.lock_directory(tmp_path, 1, 2):
                pass
    with store.lock_directory(tmp_path):  # all released
        pass


def test_a_live_writer_blocks_and_a_killed_one_does_not(tmp_path, long_baseline, capsys):
    holder, out = start_long_sweep(tmp_path)
    holder.send_signal(signal.SIGSTOP)  # alive and holding the lock, however slowly this test runs
    try:
        long_spec = SweepSpec.from_toml_text(LONG, "long")
        for spec, resume in ((long_spec, True), (small_spec(), False)):
            with pytest.raises(ValueError, match=f"in use by another jaxdelay process \\(pid {holder.pid} on "):
                jd.run_sweep(spec, out, chunk_size=8, devices=1, progress=False, resume=resume)
        config = tmp_path / "long.toml"
        assert cli.main(["sweep", config, "--out", out, "--resume", "--devices", 2, "--no-progress"]) == 2
        assert f"pid {holder.pid}" in one_error_line(capsys)
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    resumed = jd.run_sweep(long_spec, out, devices=1, progress=False, resume=True)
    assert_same(resumed, long_baseline)


def test_two_sweeps_of_different_specs_started_at_once_leave_one_consistent_directory(tmp_path):
    out = tmp_path / "run"
    configs = []
    for seed in (5, 6):
        configs.append(tmp_path / f"spec{seed}.toml")
        configs[-1].write_text(SPEC.replace("seed = 5", f"seed = {seed}"))
    runs = [
        cli_process("sweep", c, "--out", out, "--chunk-size", CHUNK, "--devices", 1, "--no-progress") for c in configs
    ]
    done = []
    for run in runs:
        _, stderr = run.communicate(timeout=300)
        done.append((run.returncode, stderr))
    assert sorted(code for code, _ in done) == [0, 2], done
    refused = next(stderr for code, stderr in done if code == 2)
    ours = [line for line in refused.splitlines() if line.startswith("jaxdelay sweep: error: ")]
    assert len(ours) == 1 and ("in use by another jaxdelay process (pid" in ours[0] or "already holds" in ours[0])
    fingerprint = json.loads((out / "sweep.json").read_text())["fingerprint"]
    assert load_results(out / "results.npz").metadata["fingerprint"] == fingerprint
    assert {load_results(path).metadata["fingerprint"] for path in chunk_files(out)} == {fingerprint}


def test_the_manifest_never_exists_half_written(tmp_path, monkeypatch):
    """Processes 1.. of a multi-process run read ``sweep.json`` as soon as it exists, so process 0 must not create
    the name before its content is whole (it did, and a reader found the file empty: a flaky two-process test). A
    killed writer's temporary manifest is removed by the next run of process 0; a manifest in place is never
    replaced; where the file system has no hard links the manifest is renamed into place."""
    out, spec = tmp_path / "run", small_spec()
    path, real_dump = out / store.MANIFEST, json.dump
    exists_while_written = []

    def dump(obj, f, **kwargs):
        exists_while_written.append(os.path.lexists(path))
        real_dump(obj, f, **kwargs)

    monkeypatch.setattr(store.json, "dump", dump)
    out.mkdir()
    stale = out / f".{store.MANIFEST}.0123456789ab.tmp"  # what a process 0 killed mid-write leaves
    stale.write_text("{")
    with store.SweepDirectory(out, spec, CHUNK, np.array([], int), False, range(6)):
        pass
    assert exists_while_written == [False]
    assert json.loads(path.read_text())["fingerprint"] == spec.fingerprint()
    assert not list(out.glob(".*.tmp"))
    before = path.read_bytes()
    with pytest.raises(ValueError, match="already holds a sweep"):
        store.SweepDirectory(out, spec, CHUNK, np.array([], int), False, range(6)).__enter__()
    assert path.read_bytes() == before
    # A file system without hard links (FAT, exFAT): renamed into place instead, as whole.
    fat = tmp_path / "fat"

    def no_links(src, dst):
        raise OSError(errno.EPERM, "Operation not permitted", src)

    monkeypatch.setattr(store.os, "link", no_links)
    with store.SweepDirectory(fat, spec, CHUNK, np.array([], int), False, range(6)):
        pass
    assert json.loads((fat / store.MANIFEST).read_text()) == json.loads(before)
    assert not list(fat.glob(".*.tmp"))


# --- 2. never overwrite what this sweep did not write --------------------------------------------------------


@pytest.mark.parametrize("foreign", ["results.npz", "shard_000.npz", "chunks/chunk_000000.npz"])
@pytest.mark.parametrize("resume", [False, True])
def test_results_shards_or_chunks_without_a_manifest_are_refused(tmp_path, foreign, resume, capsys):
    source = tmp_path / "source"
    run(source)
    out = tmp_path / "run"
    (out / "chunks").mkdir(parents=True)
    target = out / foreign
    target.write_bytes((source / "results.npz").read_bytes())
    before = target.read_bytes()
    config = tmp_path / "spec.toml"
    config.write_text(SPEC.replace("seed = 5", "seed = 6"))
    argv = ["sweep", config, "--out", out, "--devices", 2, "--no-progress"] + ["--resume"] * resume
    assert cli.main(argv) == 2
    line = one_error_line(capsys)
    assert "no sweep.json" in line and foreign.split("/")[0] in line
    assert target.read_bytes() == before and not (out / "sweep.json").exists()


def test_a_resume_keeps_the_kept_trajectories_and_refuses_other_ones(tmp_path, baseline):
    out = tmp_path / "run"
    run(out, keep_trajectories=[1, 9, 10])
    assert_same(run(out, resume=True), baseline)  # not given: the sweep's own are kept
    assert_same(load_results(out / "results.npz"), baseline)
    with pytest.raises(ValueError, match=r"keep_trajectories = \[1, 9, 10\], not \[\]"):
        run(out, resume=True, keep_trajectories=[])
    with pytest.raises(ValueError, match=r"keep_trajectories = \[1, 9, 10\], not \[2\]"):
        run(out, resume=True, keep_trajectories=[2])


# --- 3. verified chunks -----------------------------------------------------------------------------------


def test_every_bit_flip_of_a_chunk_is_recomputed_or_harmless(tmp_path, capsys):
    out = tmp_path / "run"
    run(out, keep_trajectories=[1])
    path = chunk_files(out)[0]
    good = path.read_bytes()
    spec = small_spec()
    directory = store.SweepDirectory(out, spec, CHUNK, np.array([1]), True, range(6))
    draws = np.arange(CHUNK)
    original = directory.read_chunk(0, draws)
    assert original is not None
    # Every 23rd bit of the zip's central directory and end record (where a flip changes which members
    # zipfile sees and where it reads them) and every 1009th of the members before it.
    with zipfile.ZipFile(path) as zf:
        directory_start = zf.start_dir
    positions = [*range(0, 8 * directory_start, 1009), *range(8 * directory_start, 8 * len(good), 23)]
    accepted = 0
    for bit in positions:
        flipped = bytearray(good)
        flipped[bit // 8] ^= 1 << (bit % 8)
        path.write_bytes(bytes(flipped))
        part = directory.read_chunk(0, draws)  # must not raise
        if part is not None:  # a flip of a field nothing reads (a time stamp, an attribute): same data
            accepted += 1
            assert_same(part, original)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == len(positions) - accepted, "each recomputed chunk is reported on one line"
    assert all(line.startswith("jaxdelay: recomputing chunk 0: ") for line in lines)
    assert 0 < accepted < len(positions)


def test_a_chunk_missing_an_array_or_changed_after_writing_is_recomputed(tmp_path, baseline, capsys):
    out = tmp_path / "run"
    run(out, keep_trajectories=[1, 9, 10])
    chunks = chunk_files(out)
    part = load_results(chunks[1])
    # A valid results file that lacks a column its record lists (what a lost zip entry looks like)...
    columns = {name: col for name, col in part.columns.items() if name != "peak_ratio"}
    Results(columns, part.spec, part.metadata, part.grid_axes).save(chunks[1])
    # ... one whose values changed but whose file is intact (its checksum record no longer matches) ...
    part = load_results(chunks[3])
    changed = {**part.columns, "final_abs_x": part.columns["final_abs_x"] + 1.0}
    Results(changed, part.spec, part.metadata, part.grid_axes).save(chunks[3])
    # ... and one whose kept trajectories are gone.
    part = load_results(chunks[2])
    Results(part.columns, part.spec, part.metadata, part.grid_axes).save(chunks[2])
    stale = [out / "chunks" / ".chunk_000004.npz.0123456789ab.tmp", out / ".results.npz.0123456789ab.tmp"]
    for tmp in stale:
        tmp.write_bytes(b"left by a killed run")
    assert_same(run(out, resume=True), baseline)
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(":")[1] for line in lines] == [
        " recomputing chunk 1",
        " recomputing chunk 2",
        " recomputing chunk 3",
    ]
    assert lines[0].endswith("lacks the arrays peak_ratio") and "lacks the arrays traj_V, traj_draw" in lines[1]
    assert lines[2].endswith("has arrays that differ from their recorded sha256: final_abs_x")
    assert not any(tmp.exists() for tmp in stale)


def test_a_process_removes_only_its_own_stale_temporary_files(tmp_path):
    out = tmp_path / "run"
    run(out, process_index=0, process_count=2)  # chunks 0-2
    theirs, mine = out / "chunks" / ".chunk_000004.npz.0a.tmp", out / "chunks" / ".chunk_000001.npz.0b.tmp"
    for tmp in (theirs, mine, out / ".shard_000.npz.0c.tmp"):
        tmp.write_bytes(b"")
    run(out, resume=True, process_index=0, process_count=2)
    assert theirs.exists() and not mine.exists() and not (out / ".shard_000.npz.0c.tmp").exists()


# --- 4. resume keys that include the numerics ------------------------------------------------------------------


@pytest.mark.parametrize(
    "key, value",
    [
        ("jax_version", "0.0.1"),
        ("jaxlib_version", "0.0.1"),
        ("numpy_version", "1.0"),
        ("source_hash", "0" * 64),
        ("xla_flags", None),
        ("jaxdelay_xla_defaults", "1"),
    ],
)
def test_a_resume_under_other_numerics_is_refused_naming_the_key(tmp_path, key, value):
    out = tmp_path / "run"
    run(out)
    manifest = json.loads((out / "sweep.json").read_text())
    manifest[key] = value
    (out / "sweep.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=f"cannot be resumed here: it was run with {key} = "):
        run(out, resume=True)


def test_a_manifest_of_an_older_jaxdelay_is_refused_naming_what_it_lacks(tmp_path):
    out = tmp_path / "run"
    run(out)
    manifest = json.loads((out / "sweep.json").read_text())
    old = {key: manifest[key] for key in ("fingerprint", "chunk_size", "jax_version", "spec")}  # what 0.1 wrote
    (out / "sweep.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match="has no keep_trajectories, jaxlib_version, numpy_version, source_hash, xla_"):
        run(out, resume=True)


def test_a_resume_with_jaxdelays_xla_setting_switched_off_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    run(out)
    config = tmp_path / "spec.toml"
    config.write_text(SPEC)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # as a fresh shell has it
    resumed = cli_process(
        "sweep", config, "--out", out, "--resume", "--devices", 1, env={**env, "JAXDELAY_XLA_DEFAULTS": "1"}
    )
    _, stderr = resumed.communicate(timeout=300)
    assert resumed.returncode == 2, stderr
    ours = [line for line in stderr.splitlines() if line.startswith("jaxdelay sweep: error:")]
    assert len(ours) == 1 and "xla_flags" in ours[0] and "Traceback" not in stderr


def test_the_source_hash_covers_every_module_and_the_default_study(tmp_path):
    import shutil

    package = Path(jd.__file__).parent
    copy = tmp_path / "jaxdelay"
    shutil.copytree(package, copy, ignore=shutil.ignore_patterns("__pycache__"))
    hashes = [store.hash_sources(copy)]
    assert hashes[0] == store.source_hash(), "a byte-identical copy hashes the same"
    for edit in ("study/default.toml", "loop/kernel.py", "cli.py"):
        (copy / edit).write_bytes((copy / edit).read_bytes() + b"\n")
        hashes.append(store.hash_sources(copy))
    (copy / "cli.py").rename(copy / "cli2.py")
    hashes.append(store.hash_sources(copy))
    assert len(set(hashes)) == 5


# --- 5. resources checked before anything runs -----------------------------------------------------------------


def test_a_sweep_larger_than_memory_or_disk_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=r"needs about [\d.]+ MB of memory \(p_max = 8, .*max_memory = 1 MB"):
        run(out, max_memory=2**20)
    monkeypatch.setattr(resources, "available_memory", lambda: 2**20)
    with pytest.raises(ValueError, match=r"needs about [\d.]+ MB of memory .* more than this machine has available"):
        run(out)
    monkeypatch.undo()
    usage = resources.shutil.disk_usage(tmp_path)
    monkeypatch.setattr(resources.shutil, "disk_usage", lambda path: usage._replace(free=1000))
    with pytest.raises(ValueError, match=r"needs about [\d.]+ MB of disk in .*run \(its chunk files and results\)"):
        run(out)
    assert not out.exists()


def test_the_estimate_grows_with_what_the_sweep_holds():
    spec = small_spec()
    engine = jd.study.engine.Engine(spec, 64, jd.study.devices.local_devices(1))
    base = resources.estimate_memory(spec, engine, 24, [], True)
    one = resources.estimate_memory(spec, engine, 24, [1], True)
    assert base < one < resources.estimate_memory(spec, engine, 24, [1], False), "kept in memory: more"
    # In a directory the kept trajectories of a few chunks count, not all of them.
    many = [64] * 157  # 10^4 kept draws
    assert resources.estimate_memory(spec, engine, 24, many, True) < resources.estimate_memory(
        spec, engine, 24, many, False
    )
    assert resources.estimate_memory(spec, engine, 10**6, [], True) > base + 10**6 * 100  # result rows
    wide = small_spec(regulator={"p": 900})
    assert resources.estimate_memory(wide, jd.study.engine.Engine(wide, 64, engine.devices), 24, [], True) > 2**32


def test_limits_and_a_chunk_larger_than_the_draws(tmp_path):
    with pytest.raises(ValueError, match="p = 2000 exceeds 1000"):
        small_spec(regulator={"p": 2000})
    with pytest.raises(ValueError, match="regulator.tau_p: the largest delay bound p = 2000 exceeds 1000"):
        small_spec(regulator={"tau_p": 200.0}, plant={"a": 0.5, "b": 2.0, "tau": 0.3})
    with pytest.raises(ValueError, match=r"n_steps must be a whole number in \[1, 100000000\]"):
        small_spec(n_steps=10**12)
    grid = "\n[grid]\nreplicates = 1000000000\np = [1, 8]\n"
    huge = SweepSpec.from_toml_text(SPEC.replace("n_draws = 24", "").replace("p = { integers = [1, 8] }", "") + grid)
    with pytest.raises(ValueError, match=r"needs about [\d.]+ GB of memory .*2000000000 result rows"):
        jd.run_sweep(huge, tmp_path / "huge", devices=1, progress=False)
    assert not (tmp_path / "huge").exists()
    out = tmp_path / "run"
    capped = run(out, chunk_size=10**9)
    assert capped.metadata["chunk_size"] == 24 and len(chunk_files(out)) == 1
    assert run(out, chunk_size=10**9, resume=True).metadata["chunk_size"] == 24


# --- 6. every user error is one line and exit 2; SIGINT and a full disk -----------------------------------


def _file_as_out(tmp_path):
    (tmp_path / "f").write_text("x")
    return tmp_path / "f", "cannot use out = "


def _under_a_file(tmp_path):
    (tmp_path / "f").write_text("x")
    return tmp_path / "f" / "run", "Not a directory"


def _read_only(tmp_path, monkeypatch):
    mkdir = type(tmp_path).mkdir

    def refuse(self, *args, **kwargs):  # what mkdir says in a read-only directory (the tests may run as root)
        if self == tmp_path / "run":
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return mkdir(self, *args, **kwargs)

    monkeypatch.setattr(type(tmp_path), "mkdir", refuse)
    return tmp_path / "run", "cannot use out = "


def _manifest_a_list(tmp_path):
    run(tmp_path / "run")
    (tmp_path / "run" / "sweep.json").write_text("[1, 2]")
    return tmp_path / "run", "not a jaxdelay sweep manifest"


def _chunks_a_file(tmp_path):
    run(tmp_path / "run")
    for path in chunk_files(tmp_path / "run"):
        path.unlink()
    (tmp_path / "run" / "chunks").rmdir()
    (tmp_path / "run" / "chunks").write_text("x")
    return tmp_path / "run", "chunks is not a directory"


def _chunk_a_directory(tmp_path):
    run(tmp_path / "run")
    chunk_files(tmp_path / "run")[2].unlink()
    (tmp_path / "run" / "chunks" / "chunk_000002.npz").mkdir()
    return tmp_path / "run", "chunk_000002.npz is not a file"


@pytest.mark.parametrize(
    "make", [_file_as_out, _under_a_file, _read_only, _manifest_a_list, _chunks_a_file, _chunk_a_directory]
)
def test_a_bad_out_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys, make):
    config = tmp_path / "spec.toml"
    config.write_text(SPEC)
    out, says = make(tmp_path, monkeypatch) if make is _read_only else make(tmp_path)
    argv = ["sweep", config, "--out", out, "--resume", "--chunk-size", CHUNK, "--devices", 2, "--no-progress"]
    assert cli.main(argv) == 2
    assert says in one_error_line(capsys)


def test_deleted_chunks_are_recomputed(tmp_path, baseline):
    out = tmp_path / "run"
    run(out, keep_trajectories=[1, 9, 10])
    for path in chunk_files(out):
        path.unlink()
    (out / "chunks").rmdir()
    assert_same(run(out, resume=True), baseline)


@pytest.mark.parametrize(
    "argv, says",
    [
        (["falsify", "{config}", "--require", "settle_step <= " + "9" * 400], "beyond float64's range"),
        (["sweep", "{p2000}", "--out", "{out}"], "p = 2000 exceeds 1000"),
        (["sweep", "{config}", "--out", "{out}", "--max-memory", "1M"], "more than max_memory = 1 MB"),
        (["sweep", "{config}", "--out", "{out}", "--max-memory", "lots"], "must be a size such as 8G"),
    ],
)
def test_bad_values_are_one_line_and_exit_2(tmp_path, capsys, argv, says):
    (tmp_path / "spec.toml").write_text(SPEC)
    (tmp_path / "p2000.toml").write_text(SPEC.replace("p = { integers = [1, 8] }", "p = 2000"))
    names = {"config": tmp_path / "spec.toml", "p2000": tmp_path / "p2000.toml", "out": tmp_path / "run"}
    argv = [arg.format(**names) for arg in argv] + (["--devices", "2"] if argv[0] != "falsify" else [])
    assert cli.main(argv) == 2
    assert says in one_error_line(capsys)
    assert not (tmp_path / "run").exists()


def test_a_full_disk_is_one_line_and_keeps_what_was_written(tmp_path, monkeypatch, capsys, baseline):
    config = tmp_path / "spec.toml"
    config.write_text(SPEC)
    out = tmp_path / "run"
    write_array = np.lib.format.write_array
    calls = []

    def fills_up(*args, **kwargs):
        calls.append(1)
        if len(calls) > 100:  # a few chunk files in
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return write_array(*args, **kwargs)

    monkeypatch.setattr(np.lib.format, "write_array", fills_up)
    argv = ["sweep", config, "--out", out, "--chunk-size", CHUNK, "--devices", 2, "--no-progress"]
    assert cli.main([*argv, "--keep-trajectories", "1,9,10"]) == 2
    line = one_error_line(capsys)
    assert "No space left on device" in line and "chunk_" in line and line.endswith("resume with --resume")
    written = chunk_files(out)
    assert 1 <= len(written) < 6 and not list(out.rglob("*.tmp"))
    monkeypatch.undo()
    assert_same(run(out, resume=True), baseline)


def test_sigint_is_one_line_exit_130_and_the_sweep_resumes(tmp_path, long_baseline):
    # A process that ignores SIGINT (pytest run as a background job of a non-interactive shell) passes that on to
    # its children, and Python then installs no KeyboardInterrupt handler: the sweep would ignore Ctrl-C, as Unix
    # intends, and run to the end. A signal this process handles is reset to the default in a child, which is how
    # a terminal's shell starts the CLI.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        process, out = start_long_sweep(tmp_path)
    finally:
        signal.signal(signal.SIGINT, previous)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert [line for line in stderr.splitlines() if "interrupted" in line] == [
        "jaxdelay sweep: interrupted: resume with --resume"
    ]
    assert chunk_files(out) and not (out / "results.npz").exists() and not list(out.rglob("*.tmp"))
    long_spec = SweepSpec.from_toml_text(LONG, "long")
    assert_same(jd.run_sweep(long_spec, out, devices=1, progress=False, resume=True), long_baseline)


def test_fixed_delay_rls_with_a_whole_d_hat_and_tau_p(tmp_path):
    fixed = {"controller": "fixed_delay_rls", "d_hat": 5}
    spec = SweepSpec.from_dict({**small_spec().to_dict(), **fixed, "regulator": {"tau_p": 0.8}})
    assert spec.d_hat == 5 and spec.p_max == 8
    message = r"d_hat must be \"p\", \"d\" or a whole number in \[0, smallest p = 8\], got 9"
    with pytest.raises(ValueError, match=message):
        SweepSpec.from_dict({**spec.to_dict(), "d_hat": 9})
    assert len(run(spec=spec)) == 24


# --- 7. no metric is ever inf or NaN ---------------------------------------------------------------------------


def test_theta_error_is_the_norm_wherever_it_is_representable():
    rng = np.random.default_rng(0)
    for magnitude in (1e-3, 1.0, 1e100, 1e160, 1e300):  # the squares overflow from about 1e154 on
        theta, theta_hat = rng.normal(size=(2, 8)) * magnitude
        expected = math.hypot(*(theta - theta_hat))  # Python's hypot scales: exact to an ulp or two
        np.testing.assert_allclose(float(theta_error(jnp.asarray(theta), jnp.asarray(theta_hat))), expected, rtol=1e-14)


def test_extreme_finite_inputs_give_finite_metrics():
    largest = np.finfo(np.float64).max
    extreme = small_spec(
        plant={"a": {"uniform": [-1.0, 60.0]}, "b": {"uniform": [1e300, 1e308]}, "tau": {"uniform": [0.0, 0.8]}},
        x0={"uniform": [1e-300, 1e-299]},
    )
    results = run(spec=extreme)
    c = results.columns
    metrics = [name for name in c if name not in extreme.to_dict()["plant"] and name not in ("gamma1", "gamma2")]
    for name in metrics:
        assert np.all(np.isfinite(c[name])), name
    overflowed = ~np.isfinite(c["gamma1"]) | ~np.isfinite(c["gamma2"])  # sampling (5) overflowed: e^(a T) b
    assert overflowed.any() and (~overflowed & c["representable"]).any()
    assert np.all(c["final_theta_error"][overflowed & c["representable"]] == largest)
    assert np.all(c["final_theta_error"][~overflowed & c["representable"]] > 1e299)
    assert np.any(c["peak_ratio"] == largest), "clamped: 1e12 / 1e-300"


# --- 8. kept trajectories are written chunk by chunk -----------------------------------------------------------


def test_kept_trajectories_go_to_their_chunk_files_and_come_back_mapped(tmp_path, baseline, monkeypatch):
    sizes = []
    trajectories = jd.study.engine.Engine.trajectories

    def recorded(self, indices):
        sizes.append(len(indices))
        return trajectories(self, indices)

    monkeypatch.setattr(jd.study.engine.Engine, "trajectories", recorded)
    out = tmp_path / "run"
    results = run(out, keep_trajectories=[1, 9, 10])
    assert sizes == [64, 64], "one whole block for each of the two chunks with kept draws"
    held = {path.name: load_results(path).trajectories for path in chunk_files(out)}
    assert [name for name, t in held.items() if t is not None] == ["chunk_000000.npz", "chunk_000002.npz"]
    assert held["chunk_000002.npz"]["draw"].tolist() == [9, 10]
    assert_same(results, baseline)
    assert isinstance(results.trajectories["x"].base, np.memmap) or isinstance(results.trajectories["x"], np.memmap)


def test_joining_trajectories_holds_one_file_at_a_time(tmp_path):
    n_parts, k, steps = 16, 4, 50_000
    files = []
    for i in range(n_parts):
        draws = np.arange(i * k, (i + 1) * k)
        columns = {"draw": draws, "outcome": np.zeros(k, np.int8), "settle_step": np.zeros(k, np.int64)}
        traj = {"draw": draws, "x": np.full((k, steps), float(i))}
        files.append(tmp_path / f"part_{i}.npz")
        Results(columns, trajectories=traj).save(files[-1])
    everything = Results.concat([load_results(f) for f in files])
    whole = Results(everything.columns)
    tracemalloc.start()
    whole.save(tmp_path / "joined.npz", trajectories_from=files)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < n_parts * k * steps * 8 / 4, f"{peak} bytes held; one file's x is {k * steps * 8}"
    assert_same(load_results(tmp_path / "joined.npz"), everything)
    with pytest.raises(ValueError, match="must name increasing draws"):
        whole.save(tmp_path / "bad.npz", trajectories_from=files[::-1])


# --- 9. what an independent probe found: refused by name before anything runs, nothing lost ----------------------

# A tiny spec: the probe's cases need a spec, not a study.
TINY = """
seed = 3
n_draws = 4
n_steps = 20
T = 0.1
x0 = { uniform = [-5.0, 5.0] }

[plant]
a = { uniform = [-1.0, 1.0] }
b = { uniform = [0.5, 20.0] }
tau = { uniform = [0.0, 0.45] }

[regulator]
p = 5
"""


def tiny_spec(**changes) -> SweepSpec:
    spec = SweepSpec.from_toml_text(TINY, "tiny")
    return spec.replace(**changes) if changes else spec


def tiny_config(tmp_path, text=TINY):
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "name, content",
    [
        ("outcome_rates.png", b"\x89PNG a figure of the user's"),
        ("settle_heatmap.png", b"\x89PNG another"),
        ("notes.txt", b"x"),
        ("sweep.lock", b"my notes\n"),
        ("sweep.001.lock", b"pid 1 on host\nand more"),
    ],
)
def test_a_directory_holding_files_the_sweep_did_not_write_is_refused_naming_them(tmp_path, capsys, name, content):
    out = tmp_path / "run"
    out.mkdir()
    (out / name).write_bytes(content)
    assert cli.main(["sweep", tiny_config(tmp_path), "--out", out, "--devices", 2, "--no-progress"]) == 2
    line = one_error_line(capsys)
    assert f"holds {name} but no sweep.json" in line
    assert os.listdir(out) == [name] and (out / name).read_bytes() == content, "not even a lock file is created"


def test_what_a_start_stopped_before_its_manifest_leaves_is_not_foreign(tmp_path):
    out = tmp_path / "run"
    (out / "chunks").mkdir(parents=True)
    (out / "sweep.lock").write_text("pid 123 on somehost\n")  # a killed holder's record
    (out / "sweep.001.lock").write_text("")
    (out / ".sweep.json.0123456789ab.tmp").write_text("{")  # a killed writer's manifest
    assert store.foreign_files(out) == []
    assert len(run(out, spec=tiny_spec())) == 4
    assert store.foreign_files(tmp_path / "missing") == []


def test_a_lock_file_holding_something_else_is_refused_and_kept(tmp_path):
    out = tmp_path / "run"
    run(out, spec=tiny_spec())
    (out / "sweep.lock").write_bytes(b"my notes\n")
    for call in (lambda: run(out, spec=tiny_spec(), resume=True), lambda: jd.merge(out)):
        with pytest.raises(ValueError, match="sweep.lock holds something jaxdelay did not write"):
            call()
    assert (out / "sweep.lock").read_bytes() == b"my notes\n"


def test_every_whole_seed_up_to_2_63_minus_1_is_exact(tmp_path):
    seeds = (2**53, 2**53 + 1, 2**63 - 1)
    specs = [SweepSpec.from_toml_text(TINY.replace("seed = 3", f"seed = {seed}")) for seed in seeds]
    assert [spec.seed for spec in specs] == list(seeds) and all(type(spec.seed) is int for spec in specs)
    assert len({spec.fingerprint() for spec in specs}) == 3
    x0 = [np.asarray(spec.sample(np.arange(4))["x0"]) for spec in specs]
    assert not np.array_equal(x0[0], x0[1]), "2^53 + 1 must not draw as 2^53"
    out = tmp_path / "run"
    run(out, spec=specs[0])
    with pytest.raises(ValueError, match="holds a sweep of a different spec"):
        run(out, spec=specs[1], resume=True)
    assert run(spec=specs[2]).metadata["seed"] == 2**63 - 1
    with pytest.raises(ValueError, match=r"seed must be a whole number in \[0, 9223372036854775807\], got 9223372"):
        tiny_spec(seed=2**63)
    with pytest.raises(ValueError, match="written as an integer .* 1e\\+18 is a float"):
        tiny_spec(seed=1e18)
    assert tiny_spec(seed=7.0).seed == 7


def test_a_delay_of_more_steps_than_jaxdelay_runs_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"plant.tau: the largest delay is 4.5e\+299 steps, more than 100000000"):
        tiny_spec(T=1e-300)
    with pytest.raises(ValueError, match="regulator.tau_p: the largest delay bound p = inf exceeds 1000"):
        tiny_spec(T=1e-300, plant={"a": 0.5, "b": 2.0, "tau": 0.0}, regulator={"tau_p": 1e300})
    with pytest.raises(ValueError, match=r"plant.d: the largest delay is 1e\+09 steps"):
        tiny_spec(plant={"phi": 1.05, "gamma1": 1.0, "gamma2": 1.1, "d": 10**9})
    config = tiny_config(tmp_path, TINY.replace("T = 0.1", "T = 1e-300"))
    assert cli.main(["sweep", config, "--out", tmp_path / "run", "--devices", 2]) == 2
    assert "plant.tau: the largest delay" in one_error_line(capsys) and not (tmp_path / "run").exists()


@pytest.mark.parametrize("command", ["sweep", "falsify", "worst", "sobol"])
def test_a_spec_nested_thousands_deep_is_one_line(tmp_path, capsys, command):
    config = tiny_config(tmp_path, "a = " + "[" * 4000 + "]" * 4000 + "\n")
    assert cli.main([command, config, *(["--require", "d >= 0"] if command == "falsify" else [])]) == 2
    assert "nested too deeply" in one_error_line(capsys)


def test_a_spec_nested_thousands_deep_is_a_value_error_in_python_too():
    with pytest.raises(ValueError, match="deep.toml: nested too deeply"):
        SweepSpec.from_toml_text("a = " + "[" * 4000 + "]" * 4000 + "\n", "deep.toml")


def test_a_kept_draw_index_beyond_any_draw_is_one_line(tmp_path, capsys):
    huge = "999999999999999999999999999999"
    assert cli.main(["sweep", tiny_config(tmp_path), "--out", tmp_path / "run", "--keep-trajectories", huge]) == 2
    assert "--keep-trajectories: draw indices must be in [0, 4294967295]" in one_error_line(capsys)
    # run_sweep itself: a ValueError naming the argument before anything runs, not numpy's OverflowError
    with pytest.raises(ValueError, match=r"keep_trajectories must be draw indices in \[0, 3\], got \[9999"):
        jd.run_sweep(tiny_spec(), None, keep_trajectories=[int(huge)], progress=False)


def test_two_ctrl_c_50_ms_apart_are_one_line_and_exit_130(tmp_path):
    # A second Ctrl-C used to land in JAX's cache clearing at exit: a traceback, or death by SIGINT or SIGSEGV.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # as a terminal's shell starts the CLI
    try:
        process, _ = start_long_sweep(tmp_path)
    finally:
        signal.signal(signal.SIGINT, previous)
    process.send_signal(signal.SIGINT)
    time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert [line for line in stderr.splitlines() if line.startswith("jaxdelay")] == [
        "jaxdelay sweep: interrupted: resume with --resume"
    ]


def test_sobol_checks_its_size_memory_and_out_before_it_computes(tmp_path, capsys, monkeypatch):
    from jaxdelay.study import sobol

    def never(*args, **kwargs):
        raise AssertionError("computed")

    monkeypatch.setattr(sobol, "run_values", never)
    config = tiny_config(tmp_path)
    argv = ["sobol", config, "--devices", 2, "--no-compile-cache", "--out"]
    assert cli.main([*argv, tmp_path / "a", "--n", str(2**40)]) == 2
    assert "n = 1099511627776 gives n (D + 2) = 6597069766656 runs of 4 factors" in one_error_line(capsys)
    with monkeypatch.context() as patched:
        patched.setattr(resources, "available_memory", lambda: 2**20)
        assert cli.main([*argv, tmp_path / "a", "--n", "8"]) == 2
    line = one_error_line(capsys)
    assert "the Sobol' sample of 48 runs needs about" in line and "for SALib's bootstrap" in line
    (tmp_path / "f").write_text("mine")
    assert cli.main([*argv, tmp_path / "f", "--n", "8"]) == 2
    assert "cannot write to --out" in one_error_line(capsys) and (tmp_path / "f").read_text() == "mine"
    with monkeypatch.context() as patched:

        def read_only(*args, **kwargs):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))

        patched.setattr(cli.tempfile, "mkstemp", read_only)
        assert cli.main([*argv, tmp_path / "ro", "--n", "8"]) == 2
    assert "cannot write to --out" in (line := one_error_line(capsys)) and "Read-only file system" in line


def test_the_sample_memory_counts_salibs_bootstrap():
    from jaxdelay.study import sobol

    seen = {}
    real = resources.check_resources

    def record(spec, engine, rows, n_chunks, *args, extra, task, **kwargs):
        seen.update(rows=rows, extra=extra)
        return real(spec, engine, rows, n_chunks, *args, extra=extra, task=task, **kwargs)

    with pytest.MonkeyPatch.context() as patched:
        patched.setattr(resources, "check_resources", record)
        sobol.check_resources(tiny_spec(), 2**16, devices=1)
    assert seen["rows"] == 2**16 * 6
    assert seen["extra"]["SALib's bootstrap"] >= 8 * 2**16 * sobol.RESAMPLES * 8  # measured: 8.1 such arrays


def test_one_kept_trajectory_counts_the_block_the_kernel_computes():
    spec = tiny_spec(n_steps=10**7)
    engine = jd.study.engine.Engine(spec, 4, jd.study.devices.local_devices(1))
    block = 64 * 10**7 * (engine.n + 5) * 8  # 64 trajectories: one kept draw runs in a block of copies (66 GB)
    none = resources.estimate_memory(spec, engine, 4, [], True)
    one = resources.estimate_memory(spec, engine, 4, [1], True)
    assert one - none > block
    assert resources.estimate_memory(spec, engine, 4, [64], True) == one, "a whole block either way"
    assert resources.estimate_memory(spec, engine, 4, [1, 1], True) > one + block / 2, "two chunks, two blocks"
    assert resources.estimate_memory(spec, engine, 4, [1], False) > one, "held in memory: the block and the copy"


@pytest.mark.parametrize(
    "text, chunk, keep",
    [
        (SPEC, CHUNK, [1, 9, 10]),
        (TINY.replace("n_draws = 4", "n_draws = 300").replace("n_steps = 20", "n_steps = 100"), 128, [5]),
        (TINY, 1, []),
        # The spec text, in every file, is most of what this sweep writes.
        (
            TINY.replace("x0 = { uniform = [-5.0, 5.0] }", f"x0 = {{ choice = {np.linspace(-5, 5, 3000).tolist()} }}"),
            2,
            [],
        ),
    ],
    ids=["kept", "one-kept-of-300", "chunks-of-one", "long-choice"],
)
def test_the_disk_estimate_is_within_10_percent_of_what_a_sweep_writes(tmp_path, text, chunk, keep):
    spec = SweepSpec.from_toml_text(text)
    out = tmp_path / "run"
    jd.run_sweep(spec, out, chunk_size=chunk, devices=1, progress=False, keep_trajectories=keep)
    written = sum(path.stat().st_size for path in out.rglob("*") if path.is_file())
    engine = jd.study.engine.Engine(spec, chunk, jd.study.devices.local_devices(1))
    kept = np.unique(np.asarray(keep, int) // chunk, return_counts=True)[1].tolist()
    estimate = resources.estimate_disk(spec, engine, spec.n_draws, -(-spec.n_draws // chunk), kept)
    assert abs(estimate / written - 1) < 0.10, (estimate, written)


def test_requirements_evaluate_integer_columns_without_wrapping():
    from jaxdelay.falsify import parse_predicate

    columns = {"settle_step": np.array([300, -1, 0]), "k0": np.array([0, 2, 3])}
    product = " * ".join(["settle_step"] * 14)  # 300^14 = 4.8e34: past int64, where it wrapped negative
    assert parse_predicate(f"{product} >= 0")(columns).tolist() == [True, True, True]
    assert parse_predicate("settle_step ** (0 - k0) >= 0")(columns).tolist() == [True, True, True]
    with pytest.raises(ValueError, match="requirement 'settle_step >= 0' cannot be evaluated: could not convert"):
        parse_predicate("settle_step >= 0")({"settle_step": np.array(["a", "b"])})


def test_a_requirement_with_a_negative_integer_power_runs(tmp_path, capsys):
    config = tiny_config(tmp_path)  # numpy refuses an integer to a negative integer power: this failed to evaluate
    assert cli.main(["falsify", config, "--require", "d ** (0 - k0 - 1) >= 0"]) == 0, capsys.readouterr()
    assert capsys.readouterr().out.startswith("no counterexample: all 4 draws satisfy")


def test_a_failed_final_write_names_results_npz_and_keeps_the_chunks(tmp_path, capsys, monkeypatch):
    replace = os.replace

    def refuse(src, dst):
        if os.fspath(dst).endswith("results.npz"):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), src, None, dst)
        return replace(src, dst)

    monkeypatch.setattr(os, "replace", refuse)
    out = tmp_path / "run"
    argv = ["sweep", tiny_config(tmp_path), "--out", out, "--chunk-size", 2, "--devices", 2, "--no-progress"]
    assert cli.main(argv) == 2
    line = one_error_line(capsys)
    assert line.endswith(f"Permission denied ({out / 'results.npz'})") and ".tmp" not in line
    assert len(chunk_files(out)) == 2 and not list(out.rglob("*.tmp"))
    monkeypatch.undo()
    assert cli.main([*argv, "--resume"]) == 0


def test_show_refuses_results_whose_variant_column_their_spec_does_not_name(tmp_path, capsys):
    ran = run(spec=tiny_spec())
    columns = {**ran.columns, "variant": np.zeros(len(ran), np.int64)}
    Results(columns, ran.spec, ran.metadata, ran.grid_axes).save(tmp_path / "results.npz")
    assert cli.main(["show", tmp_path]) == 2
    line = one_error_line(capsys)
    assert "results.npz have a variant column but their spec lists no [[variants]]" in line


def test_a_bad_by_or_a_variant_name_too_long_for_a_file_is_refused_before_the_sweep(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["sweep", tiny_config(tmp_path), "--out", out, "--devices", 2, "--no-progress"]
    assert cli.main([*argv, "--by", "tauu"]) == 2
    assert "--by: by must be one of ['p - d', 'p', 'd'] or a numeric column, got 'tauu'" in one_error_line(capsys)
    long = "v" * 300
    argv[1] = tiny_config(tmp_path, TINY + f'\n[[variants]]\nname = "{long}"\n')
    assert cli.main(argv) == 2
    line = one_error_line(capsys)
    assert "give the variant a shorter name" in line and "outcome_rates_vvv" in line and len(line) < 1000
    assert not out.exists(), "refused before the sweep made its directory"


def test_a_huge_value_is_echoed_short(tmp_path, capsys):
    config = tiny_config(tmp_path, TINY.replace("x0 = { uniform = [-5.0, 5.0] }", 'x0 = "' + "a" * 10**6 + '"'))
    assert cli.main(["sweep", config, "--out", tmp_path / "run"]) == 2
    line = one_error_line(capsys)
    assert "x0 must be a finite real number, got 'aaaa" in line and "..." in line and len(line) < 400


# --- 10. --overwrite: a sweep started afresh, removing only what the sweep it replaces wrote ------------------


def tiny_sweep(tmp_path, out, *extra, seed=3):
    config = tiny_config(tmp_path, TINY.replace("seed = 3", f"seed = {seed}"))
    return cli.main(["sweep", config, "--out", out, "--devices", 2, "--no-progress", *map(str, extra)])


def test_overwrite_replaces_a_finished_sweep_and_leaves_no_stale_chunk(tmp_path, capsys):
    out = tmp_path / "run"
    assert tiny_sweep(tmp_path, out, "--chunk-size", 1) == 0
    assert len(chunk_files(out)) == 4
    capsys.readouterr()
    assert tiny_sweep(tmp_path, out, "--chunk-size", 2, seed=4) == 2
    line = one_error_line(capsys)
    assert "already holds a sweep" in line and "--overwrite" in line and "--resume" in line
    assert tiny_sweep(tmp_path, out, "--chunk-size", 2, "--overwrite", seed=4) == 0
    assert [path.name for path in chunk_files(out)] == ["chunk_000000.npz", "chunk_000001.npz"]
    fresh = jd.run_sweep(tiny_spec(seed=4), chunk_size=2, devices=1, progress=False)
    assert_same(load_results(out / "results.npz"), fresh)
    assert json.loads((out / store.MANIFEST).read_text())["spec"]["seed"] == 4
    assert (out / "outcome_rates.png").is_file()
    left = ["chunks", "outcome_rates.png", "results.npz", "sweep.json", "sweep.lock"]
    assert sorted(path.name for path in out.iterdir()) == left


@pytest.mark.parametrize("foreign", ["notes.txt", "chunks/mine.npz", "figures/"])
def test_overwrite_refuses_a_directory_holding_a_foreign_file_and_removes_nothing(tmp_path, capsys, foreign):
    out = tmp_path / "run"
    assert tiny_sweep(tmp_path, out, "--chunk-size", 2) == 0
    if foreign.endswith("/"):
        (out / foreign).mkdir()
    else:
        (out / foreign).write_text("the user's")
    before = {path: path.read_bytes() for path in out.rglob("*") if path.is_file()}
    capsys.readouterr()
    assert tiny_sweep(tmp_path, out, "--overwrite", seed=4) == 2
    line = one_error_line(capsys)
    assert foreign.rstrip("/") in line and "did not write" in line and "nothing was removed" in line
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file()} == before


def test_overwrite_with_resume_or_while_the_lock_is_held_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert tiny_sweep(tmp_path, out, "--overwrite", "--resume") == 2
    assert "--overwrite and --resume cannot be combined" in one_error_line(capsys)
    assert not out.exists()
    with pytest.raises(ValueError, match="overwrite and resume cannot be combined"):
        jd.run_sweep(tiny_spec(), out, overwrite=True, resume=True, progress=False)
    assert tiny_sweep(tmp_path, out) == 0
    before = {path: path.read_bytes() for path in out.rglob("*") if path.is_file() and path.name != store.LOCK}
    capsys.readouterr()
    with store.lock_directory(out):
        assert tiny_sweep(tmp_path, out, "--overwrite", seed=4) == 2
    assert "is in use by another jaxdelay process" in one_error_line(capsys)
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file() and path.name != store.LOCK} == before
