"""The memory model of ``jaxdelay.study.resources`` against measured peaks: each row's peak RSS is
``getrusage(RUSAGE_SELF).ru_maxrss`` of a fresh subprocess that runs one ``run_sweep`` (discrete plant
x[k+1] = 1.05 x[k] + u[k-d] + 1.1 u[k-d-1], x0 = 1), beside the model's estimate for it.

    python benchmarks/memory_model.py            # the rows the constants were fitted to, p up to 400 (~10 min)
    python benchmarks/memory_model.py --large    # also p = 1000 (6.5 GB and about 3 minutes more)
    python benchmarks/memory_model.py --throughput --p 5 10 20 50 100 --draws 10000

``--throughput``: the throughput benchmark's study (``_baselines.spec_dict``) as ``throughput.py`` runs it
(every core a device, the default chunk size), one fresh process per p: its peak, its RSS before the sweep
(imports, the backend), and the memory per draw of a kernel call, ``(peak - before) / call_size``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

#: (p, d, chunk, n_draws, n_steps, kept, devices, into a directory)
ROWS = [
    (50, 0, 256, 256, 10, 0, 1, False),
    (100, 0, 64, 64, 10, 0, 1, False),
    (100, 0, 1024, 1024, 10, 0, 1, False),
    (100, 0, 4096, 4096, 10, 0, 1, False),
    (200, 0, 64, 64, 10, 0, 1, False),
    (200, 0, 256, 256, 10, 0, 1, False),
    (400, 0, 64, 64, 10, 0, 1, False),
    (400, 0, 512, 512, 10, 0, 1, False),
    (400, 0, 64, 128, 10, 0, 2, False),
    (5, 20000, 64, 64, 10, 0, 1, False),
    (5, 20000, 1024, 1024, 10, 0, 1, False),
    (5, 0, 512, 512, 3000, 0, 1, False),
    (5, 0, 512, 512, 3000, 64, 1, False),
    (5, 0, 512, 512, 3000, 512, 1, False),
    (5, 0, 1024, 1024, 3000, 1024, 1, False),
    (5, 0, 256, 2048, 3000, 2048, 1, False),
    (5, 0, 512, 512, 3000, 512, 1, True),
    (5, 0, 256, 2048, 3000, 2048, 1, True),
    (5, 0, 1024, 1024, 3000, 1024, 1, True),
]
LARGE = [(1000, 0, 64, 64, 5, 0, 1, False)]

CHILD = """
import json, resource, sys, tempfile
import numpy as np
import jaxdelay as jd
p, d, chunk, n_draws, n_steps, kept, devices, into = json.loads(sys.argv[1])
jd.use_cpu_devices(devices)
import jax
from jaxdelay.study import resources
from jaxdelay.study.engine import Engine
spec = jd.SweepSpec.from_dict({"seed": 0, "n_draws": n_draws, "n_steps": n_steps, "T": 0.1, "x0": 1.0,
    "plant": {"phi": 1.05, "gamma1": 1.0, "gamma2": 1.1, "d": d}, "regulator": {"p": p}})
engine = Engine(spec, chunk, jax.local_devices()[:devices])
model = resources.estimate_memory(spec, engine, n_draws, [min(chunk, kept - c) for c in range(0, kept, chunk)], into)
out = tempfile.mkdtemp() + "/run" if into else None
jd.run_sweep(spec, out, chunk_size=chunk, devices=devices, progress=False, keep_trajectories=range(kept),
    max_memory=2**62)
print(json.dumps({"peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, "model": model}))
"""

THROUGHPUT_CHILD = """
import json, os, resource, sys
sys.path.insert(0, sys.argv[2])
import jaxdelay as jd
jd.use_cpu_devices(os.cpu_count())
import jax
import _baselines as B
from jaxdelay.study import resources
from jaxdelay.study.engine import Engine
from jaxdelay.study.sweep import default_chunk_size
p, n_draws, n_steps = json.loads(sys.argv[1])
spec = B.make_spec(p, n_draws, n_steps)
devices = jax.local_devices()
engine = Engine(spec, default_chunk_size(n_draws, len(devices)), devices)
model = resources.estimate_memory(spec, engine, n_draws, [], False)
before = int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
jd.run_sweep(spec, progress=False)
print(json.dumps({"peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, "before": before,
    "model": model, "call_size": engine.call_size}))
"""


def throughput_rows(ps, n_draws: int, n_steps: int) -> None:
    """The throughput study's peak memory per p (module docstring), against the model."""
    here = os.path.dirname(os.path.abspath(__file__))
    print(f"throughput study, {n_draws} draws x {n_steps} steps, {os.cpu_count()} devices, default chunk")
    print("   p  call draws  before MB  peak MB  model MB  model error  KB per draw of a call")
    for p in ps:
        with tempfile.TemporaryDirectory() as cache:
            done = subprocess.run(
                [sys.executable, "-c", THROUGHPUT_CHILD, json.dumps([p, n_draws, n_steps]), here],
                capture_output=True,
                text=True,
                check=True,
                env={**os.environ, "JAXDELAY_CACHE_DIR": cache},
            )
        got = json.loads(done.stdout.splitlines()[-1])
        per_draw = (got["peak"] - got["before"]) / got["call_size"] / 1024
        print(
            f"{p:4d} {got['call_size']:10d} {got['before'] / 2**20:10.0f} {got['peak'] / 2**20:8.0f} "
            f"{got['model'] / 2**20:9.0f} {100 * (got['model'] - got['peak']) / got['peak']:+11.0f} % "
            f"{per_draw:12.1f}",
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--large", action="store_true", help="also p = 1000")
    parser.add_argument("--throughput", action="store_true", help="the throughput study instead (docstring)")
    parser.add_argument("--p", type=int, nargs="+", default=[5, 10, 20, 50, 100], help="with --throughput")
    parser.add_argument("--draws", type=int, default=10000, help="with --throughput")
    parser.add_argument("--steps", type=int, default=500, help="with --throughput")
    args = parser.parse_args()
    if args.throughput:
        throughput_rows(args.p, args.draws, args.steps)
        return
    print("   p      d  chunk  draws  steps   kept dev  dir   measured MB   model MB   model error")
    errors = []
    for row in ROWS + (LARGE if args.large else []):
        with tempfile.TemporaryDirectory() as cache:
            done = subprocess.run(
                [sys.executable, "-c", CHILD, json.dumps(row)],
                capture_output=True,
                text=True,
                check=True,
                env={**os.environ, "JAXDELAY_CACHE_DIR": cache},  # compiling is part of each peak
            )
        got = json.loads(done.stdout.splitlines()[-1])
        error = (got["model"] - got["peak"]) / got["peak"]
        errors.append((got["peak"], error))
        p, d, chunk, n_draws, n_steps, kept, devices, into = row
        print(
            f"{p:4d} {d:6d} {chunk:6d} {n_draws:6d} {n_steps:6d} {kept:6d} {devices:3d}  {'yes' if into else 'no':3s}"
            f"   {got['peak'] / 2**20:11.0f} {got['model'] / 2**20:10.0f}   {100 * error:+10.0f} %",
            flush=True,
        )
    large = [abs(e) for peak, e in errors if peak > 2**30]
    small = [abs(e) for peak, e in errors if peak <= 2**30]
    print(f"largest model error: {100 * max(large, default=0):.0f} % above 1 GB, {100 * max(small):.0f} % below")


if __name__ == "__main__":
    main()
