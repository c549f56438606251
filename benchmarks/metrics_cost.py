"""What the rate and cost columns (decay_rate, growing, control_effort, psi_argmax, oracle and excess settle,
the decade crossings and transient_rate) cost per draw-step: the sweep's metrics kernel built with and without
them (``MetricSettings.rates``), timed alternately in one process on the same draws, medians of the repeats.

    python benchmarks/metrics_cost.py                 # p 5 and 10, 4096 draws, 500 steps, 7 repeats
    python benchmarks/metrics_cost.py --quick         # p 5, 1024 draws, 200 steps, 3 repeats

It also times a sweep with k [[variants]] against the k sweeps of one variant each (same draws, compiled
before timing, medians): the ratio says whether k variants cost k times one, not more.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import numpy as np

import jaxdelay as jd
from jaxdelay.loop.accumulate import MetricSettings
from jaxdelay.study.engine import Engine, sharded_metrics

from _baselines import spec_dict


def measure(p: int, n_draws: int, n_steps: int, repeats: int) -> dict:
    spec = jd.SweepSpec.from_dict(spec_dict(p, n_draws, n_steps))
    engine = Engine(spec, n_draws, jax.local_devices())
    indices = np.arange(engine.call_size)
    _, inputs = engine.draws(indices)
    kernels = {
        rates: sharded_metrics(
            n_steps,
            engine.history_length,
            MetricSettings(spec.settle_tol, spec.divergence_bound, rates=rates),
            tuple(engine.devices),
            engine.scenario,
        )
        for rates in (False, True)
    }
    times = {False: [], True: []}
    for f in kernels.values():
        jax.block_until_ready(f(*inputs))  # compile and warm up
    for _ in range(repeats):
        for rates, f in kernels.items():
            start = time.perf_counter()
            jax.block_until_ready(f(*inputs))
            times[rates].append(time.perf_counter() - start)
    without, with_ = (statistics.median(times[r]) for r in (False, True))
    steps = engine.call_size * n_steps
    return {"p": p, "without_ns": 1e9 * without / steps, "with_ns": 1e9 * with_ / steps, "ratio": with_ / without}


VARIANTS = [
    {"name": "paper"},
    {"name": "told_d", "p": "d"},
    {"name": "known_delay", "controller": "fixed_delay_rls", "d_hat": "d"},
    {"name": "oracle", "controller": "oracle"},
]


def variants_cost(p: int, n_draws: int, n_steps: int, repeats: int) -> dict:
    base = spec_dict(p, n_draws, n_steps)
    together = jd.SweepSpec.from_dict({**base, "variants": VARIANTS})
    alone = [jd.SweepSpec.from_dict({**base, "variants": [v]}) for v in VARIANTS]

    def timed(spec):
        start = time.perf_counter()
        jd.run_sweep(spec, progress=False)
        return time.perf_counter() - start

    for spec in (together, *alone):
        timed(spec)  # compile
    t_together, t_alone = [], []
    for _ in range(repeats):
        t_together.append(timed(together))
        t_alone.append(sum(timed(spec) for spec in alone))
    return {"together": statistics.median(t_together), "alone": statistics.median(t_alone)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="p 5, 1024 draws, 200 steps, 3 repeats")
    args = parser.parse_args(argv)
    sizes = ([5], 1024, 200, 3) if args.quick else ([5, 10], 4096, 500, 7)
    ps, n_draws, n_steps, repeats = sizes
    print(f"{n_draws} draws x {n_steps} steps, {repeats} repeats, {len(jax.local_devices())} device(s)")
    print("p   ns/draw-step without   with    ratio with/without")
    for p in ps:
        r = measure(p, n_draws, n_steps, repeats)
        print(f"{r['p']:<3} {r['without_ns']:>20.2f} {r['with_ns']:>7.2f} {r['ratio']:>9.3f}")
    v = variants_cost(ps[0], n_draws, n_steps, repeats)
    print(
        f"{len(VARIANTS)} variants in one sweep: {v['together']:.2f} s; the {len(VARIANTS)} one-variant sweeps: "
        f"{v['alone']:.2f} s; ratio {v['together'] / v['alone']:.3f} (p = {ps[0]})"
    )


if __name__ == "__main__":
    main()
