"""What a plant of higher order costs per draw-step: the sweep's metrics kernel for the paper's plant (4) and for
``state_space`` plants of order 1, 2 and 6 (``[plant] model``), timed alternately in one process on the same
draws, medians of the repeats, with the ratios to (4) measured in the same run. Order 1 through the vector path
is the same plant as (4), so its ratio is the vector plant step's own overhead. The once-per-draw sampling
(Van Loan's exponentials, ``jaxdelay.study.sampler.sampled_plant``) is timed apart, per draw.

    python benchmarks/plant_order.py              # p 5, 256 draws, 300 steps, 5 repeats
    python benchmarks/plant_order.py --quick      # p 5, 256 draws, 100 steps, 3 repeats

Timings share the machine with whatever else runs on it: read the ratios, which are measured side by side.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import numpy as np

import jaxdelay as jd
from jaxdelay.study.engine import Engine
from jaxdelay.study.sampler import sampled_plant

from _baselines import spec_dict

#: The extra poles of each order (pole_1 .. pole_5), spread over a decade past (4)'s pole.
EXTRA_POLES = (-4.0, -7.0, -11.0, -16.0, -25.0)
ORDERS = {"first_order": None, "order 1": 0, "order 2": 1, "order 6": 5}


def plant_of(p: int, extra: int | None) -> dict:
    plant = dict(spec_dict(p, 1, 1)["plant"])
    if extra is not None:
        plant["model"] = "state_space"
        plant.update({f"pole_{i + 1}": EXTRA_POLES[i] for i in range(extra)})
    return plant


def measure(p: int, n_draws: int, n_steps: int, repeats: int) -> dict:
    engines, inputs = {}, {}
    for name, extra in ORDERS.items():
        spec = jd.SweepSpec.from_dict({**spec_dict(p, n_draws, n_steps), "plant": plant_of(p, extra)})
        engines[name] = Engine(spec, n_draws, jax.local_devices())
        _, inputs[name] = engines[name].draws(np.arange(engines[name].call_size))
        jax.block_until_ready(engines[name].metrics(*inputs[name]))  # compile and warm up
    times = {name: [] for name in ORDERS}
    for _ in range(repeats):
        for name, engine in engines.items():
            start = time.perf_counter()
            jax.block_until_ready(engine.metrics(*inputs[name]))
            times[name].append(time.perf_counter() - start)
    steps = engines["first_order"].call_size * n_steps
    base = statistics.median(times["first_order"])
    out = {}
    for name, engine in engines.items():
        median = statistics.median(times[name])
        row = {"step_ns": 1e9 * median / steps, "ratio": median / base}
        if ORDERS[name] is not None:
            columns = engine.sample(np.arange(engine.call_size))
            sampled_plant(columns, engine.spec.plant_model, engine.spec.T)  # compile
            sampling = []
            for _ in range(repeats):
                start = time.perf_counter()
                sampled_plant(columns, engine.spec.plant_model, engine.spec.T)
                sampling.append(time.perf_counter() - start)
            row["sampling_us_per_draw"] = 1e6 * statistics.median(sampling) / engine.call_size
        out[name] = row
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="p 5, 256 draws, 100 steps, 3 repeats")
    args = parser.parse_args()
    p, n_draws, n_steps, repeats = (5, 256, 100, 3) if args.quick else (5, 256, 300, 5)
    print(f"p = {p}, {n_draws} draws, {n_steps} steps, {len(jax.local_devices())} devices, medians of {repeats}")
    for name, row in measure(p, n_draws, n_steps, repeats).items():
        sampling = f", sampling {row['sampling_us_per_draw']:.1f} us/draw" if "sampling_us_per_draw" in row else ""
        print(f"{name:>12}: {row['step_ns']:7.1f} ns per draw-step, {row['ratio']:.2f}x (4){sampling}")


if __name__ == "__main__":
    main()
