"""Where a sweep's time goes (issue 17): host against device per kernel call, and the share of V (24) and of
the rate columns in the kernel, with jaxdelay's XLA setting (the scan as one function), as ``run_sweep`` runs.

For each p, one ``Engine`` as ``run_sweep`` builds it (every core an XLA device, the default chunk size for
``--draws``) runs one call of its ``call_size`` draws, split into the stages ``Engine.run`` goes through:

  sample    ``spec.sample`` (the compiled sampler) and the copy of its columns to the host
  inputs    the kernel's padded inputs (``Engine.inputs``)
  kernel    the sharded metrics kernel, waited for (the inputs' transfer to the devices included)
  results   the copy of the metric columns to the host, and the columns ``Engine.run_columns`` adds

and then the same kernel built without the Lyapunov metrics (``Scenario.lyapunov = False``: no P^-1, no V),
without the rate columns (``MetricSettings.rates = False``) and without both, on the same inputs. Every
variant is timed in interleaved rounds after a warm-up call; medians.

    python benchmarks/sweep_profile.py --p 5 10 20 --draws 10000 --repeats 7
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

import jaxdelay as jd

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import _baselines as B  # noqa: E402


def _timed(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - start


def profile(p: int, n_draws: int, n_steps: int, repeats: int) -> dict:
    import jax
    import numpy as np

    from jaxdelay.loop.accumulate import MetricSettings
    from jaxdelay.study.engine import Engine, sharded_metrics
    from jaxdelay.study.sweep import default_chunk_size

    spec = B.make_spec(p, n_draws, n_steps)
    devices = jax.local_devices()
    engine = Engine(spec, default_chunk_size(n_draws, len(devices)), devices)
    indices = np.arange(engine.call_size)

    def kernel_of(lyapunov: bool, rates: bool):
        settings = MetricSettings(spec.settle_tol, spec.divergence_bound, rates=rates)
        scenario = dataclasses.replace(engine.scenario, lyapunov=lyapunov)
        return sharded_metrics(n_steps, engine.history_length, settings, tuple(devices), scenario)

    kernels = {
        "full": engine.metrics,
        "no V": kernel_of(False, True),
        "no rates": kernel_of(True, False),
        "no V, no rates": kernel_of(False, False),
    }

    def stages():
        t = {}
        columns, t["sample"] = _timed(engine.sample, indices)
        inputs, t["inputs"] = _timed(engine.inputs, columns, indices, engine.scenario)
        out, t["kernel"] = _timed(lambda: jax.block_until_ready(engine.metrics(*inputs)))
        _, t["results"] = _timed(lambda: engine.run_columns(columns, indices))  # minus its kernel call, below
        return t, inputs

    _, inputs = stages()  # compile everything, warm up
    for f in kernels.values():
        jax.block_until_ready(f(*inputs))
    times = {name: [] for name in ("sample", "inputs", "kernel", "results", "run", *kernels)}
    for _ in range(repeats):
        t, _ = stages()
        for name in ("sample", "inputs", "kernel"):
            times[name].append(t[name])
        # run_columns = inputs + kernel + the results' copy: what it adds beyond inputs and kernel.
        times["results"].append(t["results"] - t["inputs"] - t["kernel"])
        times["run"].append(_timed(engine.run, indices)[1])
        for name, f in kernels.items():
            times[name].append(_timed(lambda f=f: jax.block_until_ready(f(*inputs)))[1])
    median = {name: statistics.median(v) for name, v in times.items()}
    return {"p": p, "call_size": engine.call_size, "draw_steps": engine.call_size * n_steps, **median}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--p", type=int, nargs="+", default=[5, 10, 20])
    parser.add_argument("--draws", type=int, default=10000, help="n_draws: sets the default chunk size")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    jd.use_cpu_devices(os.cpu_count())
    print(f"load average at start {os.getloadavg()}; {args.steps} steps; medians of {args.repeats} rounds")
    for p in args.p:
        r = profile(p, args.draws, args.steps, args.repeats)
        host = r["sample"] + r["inputs"] + r["results"]
        per = 1e9 / r["draw_steps"]
        print(
            f"\np = {p}: one call of {r['call_size']} draws; Engine.run {1e3 * r['run']:.1f} ms "
            f"({per * r['run']:.1f} ns per draw-step)"
        )
        for name in ("sample", "inputs", "kernel", "results"):
            print(f"  {name:<8} {1e3 * r[name]:8.2f} ms  {100 * r[name] / (host + r['kernel']):5.1f} %")
        print(f"  host     {1e3 * host:8.2f} ms  {100 * host / (host + r['kernel']):5.1f} %")
        for name in ("full", "no V", "no rates", "no V, no rates"):
            print(f"  kernel {name:<15} {per * r[name]:7.1f} ns per draw-step, {r['full'] / r[name]:.3f}x full's speed")
    print(f"\nload average at end {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
