"""Batched ``jaxdelay.simulate`` (full trajectories) against a numba loop computing the same trajectories (issue 17).

    python benchmarks/simulate.py                              # p = 5 10, 10^4 draws, 500 steps, 5 timed rounds
    python benchmarks/simulate.py --p 5 --draws 2000 --repeats 3

The draws are the throughput benchmark's study (``_baselines.make_spec``). Implementations, timed in
interleaved rounds after one cold call each (median wall time; ratio to numba in the same run):

  simulate x,u     ``jd.simulate(..., fields=("x", "u"))`` split over every CPU device (2 here): only x
                   and u stored, and no P^-1 / V (24) work
  simulate x,u,V   ``fields=("x", "u", "V")``: the regulator carries P^-1 and evaluates V every step
  simulate all     every field (theta_hat is ``(n_draws, n_steps, p + 3)``)
  numba x,u        ``@njit(parallel=True)`` prange over draws storing x and u (``_baselines.numba_trajectories``,
                   ``full=False``), plus the engine's cheap metrics
  numba x,u + V    the same with P^-1 and V (24) every step (``full=True``)

Each ``simulate`` ratio is against the numba variant doing the same work (x,u: numba x,u; x,u,V and all:
numba x,u + V). Checked every run: simulate's x against numba's on 5 draws whose reference run stays
below 1e3 |x0|, relative difference printed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jaxdelay as jd

jd.use_cpu_devices(os.cpu_count())

import _baselines as B  # noqa: E402
import _common as C  # noqa: E402


def simulate_call(columns, n_steps, fields):
    plant = jd.DiscretePlant(columns["phi"], columns["gamma1"], columns["gamma2"], columns["d"])
    config = jd.RegulatorConfig(
        p=columns["p"], phi_min=columns["phi_min"], gamma_min=columns["gamma_min"], P0=columns["P0"], k0=columns["k0"]
    )
    return lambda: jd.simulate(plant, config, columns["x0"], n_steps, fields=fields)


def run(p, n_draws, n_steps, repeats):
    columns = B.sample_columns(B.make_spec(p, n_draws, n_steps))
    calls = {
        "simulate x,u": simulate_call(columns, n_steps, ("x", "u")),
        "simulate x,u,V": simulate_call(columns, n_steps, ("x", "u", "V")),
        "simulate all": simulate_call(columns, n_steps, None),
        "numba x,u": lambda: B.numba_trajectories(columns, n_steps, full=False),
        "numba x,u + V": lambda: B.numba_trajectories(columns, n_steps, full=True),
    }
    first = {name: call() for name, call in calls.items()}  # cold: compiles
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    median = {name: statistics.median(t) for name, t in times.items()}
    check = B.well_behaved(columns, n_steps, range(n_draws), 5)
    x_sim, x_numba = first["simulate x,u"][0], first["numba x,u"][0]
    diff = max(B.max_relative_difference(x_sim[i], x_numba[i]) for i in check)
    baseline = {"simulate x,u": "numba x,u", "simulate x,u,V": "numba x,u + V", "simulate all": "numba x,u + V"}
    rows = []
    for name in calls:
        ratio = median[baseline[name]] / median[name] if name in baseline else None
        rows.append((p, name, n_draws * n_steps / median[name], ratio))
    return rows, diff, len(check)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--p", type=int, nargs="+", default=[5, 10])
    parser.add_argument("--draws", type=int, default=10_000)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    C.print_header({"machine": C.machine(), "versions": C.versions(), "precision": C.precision()})
    print(f"{args.draws} draws x {args.steps} steps, median of {args.repeats} interleaved rounds")
    print()
    print("| p | implementation | draw-steps/s | simulate / numba (same work) |")
    print("|---|---|---|---|")
    checks = []
    for p in args.p:
        rows, diff, count = run(p, args.draws, args.steps, args.repeats)
        for p_, name, rate, ratio in rows:
            print(f"| {p_} | {name} | {rate:.3g} | {'' if ratio is None else f'{ratio:.2f}x'} |", flush=True)
        checks.append(f"p={p}: simulate's x vs numba's on {count} well-behaved draws: max rel. diff {diff:.1e}")
    print()
    print("\n".join(checks))


if __name__ == "__main__":
    main()
