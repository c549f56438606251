"""Issue 18: the worst-case search (``jaxdelay.worst_case``) against random search and the falsifier, at the same
simulation budget, on studies where random draws fail at 0.1-2 %; what a gradient costs; what
``jax.checkpoint`` saves.

The studies are the package's neighbourhood of the paper's example (a ~ U[0, 1), b ~ U[5, 25), sub-sample
delay fraction ~ U[0, 1), x0 ~ U[-5, 5) or U[1, 5), T = 0.1, 600 steps) with every d in 0..p, at the paper-consistent
settings: theta_hat_0 = [0.1, 0.4, ..., 0.4], P0 = 5 I and phi_min = 0.05, below the paper's phi_hat_0 = 0.1,
so that L does not move theta_hat_0 at k = 0 (gamma_min = 0.01). Every draw is inside Assumptions 1-3
(d <= p, phi = e^{aT} >= 1 > phi_min, gamma1 + gamma2 about b T >= 0.5 > gamma_min). At p = 5 about 0.1 % of
random draws fail with x0 ~ U[-5, 5) (none of 20 000 with x0 ~ U[1, 5)), at p = 10 about 1.3 % (0.36 %).

Per study and seed (the spec's seed), with the same budget of simulations:

* random: the spec's first ``budget`` draws through the engine.
* falsifier: ``jaxdelay.falsify.falsify`` on those draws, ``"outcome == converged"``, shrinking on (its shrink
  runs and the confirming run are counted on top: it has no way to spend less).
* worst_case: ``jaxdelay.worst_case`` with the objective ``log_peak_ratio`` and with ``settle_step``, 16 starts,
  half the budget random.

Reported: simulations until the first failing plant (None: none within the budget) and the worst log peak
ratio reached (for the worst-case search: its worst plant, re-run by the engine, with the reference's value
and whether they agree). Then the cost of one gradient evaluation against one forward run of the same
starts, and the peak memory of a long-horizon gradient with and without ``jax.checkpoint`` (one fresh
process each).

    python benchmarks/worst_case.py                          # budget 2000, seeds 0 1 2, every study (minutes)
    python benchmarks/worst_case.py --budget 1000 --seeds 0 --studies p10_x0_1to5  # smaller
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

import jaxdelay as jd
from jaxdelay.falsify import shrink, worst
from jaxdelay.loop import kernel
from jaxdelay.loop.accumulate import MetricSettings
from jaxdelay.loop.inputs import draw_inputs

from _common import PeakRSS

HERE = Path(__file__).resolve().parent


#: The studies: (p, x0 range). The loop is odd in x0 (x0 -> -x0 flips x, u and eta and leaves theta_hat as it
#: is), so [1, 5) covers |x0| in [1, 5); [-5, 5) also draws states near 0, which act as a tiny P0
#: (``jaxdelay.falsify.shrink.x0_scale``).
STUDIES = {
    "p5_x0_pm5": (5, [-5.0, 5.0]),
    "p10_x0_pm5": (10, [-5.0, 5.0]),
    "p10_x0_1to5": (10, [1.0, 5.0]),
    "p5_x0_1to5": (5, [1.0, 5.0]),
}


def study(p: int, x0: list, seed: int, n_draws: int) -> jd.SweepSpec:
    return jd.SweepSpec.from_dict(
        {
            "seed": seed,
            "n_draws": n_draws,
            "n_steps": 600,
            "T": 0.1,
            "x0": {"uniform": x0},
            "plant": {
                "a": {"uniform": [0.0, 1.0]},
                "b": {"uniform": [5.0, 25.0]},
                "d": {"integers": [0, p]},
                "delay_fraction": {"uniform": [0.0, 1.0]},
            },
            "regulator": {"p": p, "phi_min": 0.05, "gamma_min": 0.01, "P0": 5.0},
        }
    )


def first_failure(columns) -> int | None:
    failed = columns["outcome"] != jd.OUTCOMES.index("converged")
    return int(np.argmax(failed)) + 1 if failed.any() else None


def run_random(spec, budget):
    columns = jd.run_sweep(spec.replace(n_draws=budget), None, devices=1, progress=False).columns
    return {
        "simulations": budget,
        "first_failure_at": first_failure(columns),
        "failures": int(np.sum(columns["outcome"] != 0)),
        "worst_log_peak_ratio": float(np.log(columns["peak_ratio"].max())),
    }


def run_falsifier(spec, budget):
    counted = []
    engine_run = shrink.run_sweep

    def counting(spec, *args, **kwargs):
        counted.append(spec.n_draws)
        return engine_run(spec, *args, **kwargs)

    shrink.run_sweep = counting
    try:
        result = shrink.falsify(spec.replace(n_draws=budget), "outcome == converged", max_draws=budget)
    finally:
        shrink.run_sweep = engine_run
    columns = result.results.columns
    row = {
        "simulations": int(sum(counted)),
        "first_failure_at": first_failure(columns),
        "failures": result.n_failures,
        "worst_log_peak_ratio": float(np.log(columns["peak_ratio"].max())),
    }
    if result.found:
        row["counterexample_log_peak_ratio"] = float(np.log(result.counterexample["peak_ratio"]))
        row["counterexample"] = result.parameters()
    return row


def run_worst(spec, budget, objective):
    result = jd.worst_case(spec, objective, budget, n_starts=16, n_report=3)
    top = result.worst
    return {
        "simulations": result.simulations,
        "first_failure_at": result.first_failure_at,
        "failures": int(sum(p.failed for p in result.plants)),
        "worst_log_peak_ratio": float(np.log(top.engine["peak_ratio"])),
        "objective": objective,
        "worst_value_engine": top.engine_value,
        "worst_value_reference": top.reference_value,
        "confirmed": top.confirmed,
        "worst_outcome": top.outcome,
        "worst_plant": top.parameters,
    }


def gradient_cost(p: int, repeats: int) -> dict:
    """Seconds of one value-and-gradient evaluation of 16 starts against one forward run of the same 16 draws
    through the same kernel (median of ``repeats``, after a compiling call)."""
    spec = study(p, [1.0, 5.0], 0, 16)
    columns = jax.device_get(spec.sample(np.arange(16)))
    params, start = draw_inputs(columns, n=spec.p_max + 3, rls="covariance")
    forward = jax.jit(
        lambda params, start: kernel.batch_metrics(
            params,
            start,
            None,
            n_steps=spec.n_steps,
            history_length=spec.history_length,
            settings=MetricSettings(spec.settle_tol, spec.divergence_bound),
            scenario=spec.scenario.replace(lyapunov=False),
        )
    )

    def timed(f):
        jax.block_until_ready(f())
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(f())
            times.append(time.perf_counter() - t)
        return float(np.median(times))

    t_forward = timed(lambda: forward(params, start))
    t_gradient = timed(lambda: worst.objective_gradient(spec, "log_peak_ratio", columns))
    return {"p": p, "forward_s": t_forward, "gradient_s": t_gradient, "ratio": t_gradient / t_forward}


#: The long-horizon memory probe: the valve-like box (T = 20 ms, p = 17), 1000 steps, 16 starts.
VALVE = {
    "seed": 0,
    "n_draws": 16,
    "n_steps": 1000,
    "T": 0.02,
    "x0": {"uniform": [-1.0, 1.0]},
    "plant": {"a": {"uniform": [0.0, 1.0]}, "b": {"uniform": [1.0, 10.0]}, "tau": {"uniform": [0.0, 0.35]}},
    "regulator": {"tau_p": 0.35, "phi_min": 0.05},
}


def memory_probe(checkpoint: bool) -> dict:
    spec = jd.SweepSpec.from_dict(VALVE)
    columns = jax.device_get(spec.sample(np.arange(16)))
    with PeakRSS() as m:
        worst.objective_gradient(spec, "log_peak_ratio", columns, checkpoint=checkpoint)
    return {"checkpoint": checkpoint, "peak_mb": m.peak_mb, "increase_mb": m.increase_mb, "resettable": m.resettable}


def median(values):
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--budget", type=int, default=2000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--studies", nargs="+", default=list(STUDIES), choices=list(STUDIES))
    parser.add_argument("--repeats", type=int, default=5, help="timed calls of the gradient-cost measurement")
    parser.add_argument("--out", type=Path, default=HERE / "worst_case.json")
    parser.add_argument("--memory-probe", choices=("on", "off"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.memory_probe:
        print(json.dumps(memory_probe(args.memory_probe == "on")))
        return
    command = "python benchmarks/worst_case.py " + " ".join(sys.argv[1:])
    print(f"# {command}  (jaxdelay {jd.__version__}, jax {jax.__version__}, {jax.devices()[0].platform})", flush=True)
    start = time.perf_counter()
    rows = []
    methods = {
        "random": lambda spec: run_random(spec, args.budget),
        "falsifier": lambda spec: run_falsifier(spec, args.budget),
        "worst_case log_peak_ratio": lambda spec: run_worst(spec, args.budget, "log_peak_ratio"),
        "worst_case settle_step": lambda spec: run_worst(spec, args.budget, "settle_step"),
    }
    for name in args.studies:
        for seed in args.seeds:
            spec = study(*STUDIES[name], seed, args.budget)
            for method, run in methods.items():
                t = time.perf_counter()
                row = {"study": name, "seed": seed, "method": method, **run(spec)}
                row["wall_s"] = time.perf_counter() - t
                rows.append(row)
                print(json.dumps({k: v for k, v in row.items() if not isinstance(v, dict)}), flush=True)

    print(f"\nbudget {args.budget} simulations, seeds {args.seeds}; medians over seeds (found: seeds with a failure)")
    print("| study | method | simulations | first failing plant after | found | worst log peak ratio (max) | wall s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    table = []
    for name in args.studies:
        for method in methods:
            mine = [r for r in rows if r["study"] == name and r["method"] == method]
            found = [r["first_failure_at"] for r in mine if r["first_failure_at"] is not None]
            entry = {
                "study": name,
                "method": method,
                "simulations": median([r["simulations"] for r in mine]),
                "first_failure_at_median": median(found),
                "found": f"{len(found)}/{len(mine)}",
                "worst_log_peak_ratio_median": median([r["worst_log_peak_ratio"] for r in mine]),
                "worst_log_peak_ratio_max": max(r["worst_log_peak_ratio"] for r in mine),
                "wall_s_median": median([r["wall_s"] for r in mine]),
            }
            table.append(entry)
            first = "-" if entry["first_failure_at_median"] is None else f"{entry['first_failure_at_median']:.0f}"
            print(
                f"| {name} | {method} | {entry['simulations']:.0f} | {first} | {entry['found']} | "
                f"{entry['worst_log_peak_ratio_median']:.2f} ({entry['worst_log_peak_ratio_max']:.2f}) | "
                f"{entry['wall_s_median']:.1f} |"
            )

    print("\nworst peak ratio found inside Assumptions 1-3 (paper-consistent settings), engine / reference:")
    worst_found = {}
    for name in args.studies:
        mine = [r for r in rows if r["study"] == name and r["method"] == "worst_case log_peak_ratio"]
        top = max(mine, key=lambda r: r["worst_value_engine"])
        worst_found[name] = top
        engine, ref = math.exp(top["worst_value_engine"]), math.exp(top["worst_value_reference"])
        print(
            f"{name}: peak ratio {engine:.4g} / {ref:.4g} (confirmed: {top['confirmed']}, {top['worst_outcome']}) "
            f"at {top['worst_plant']}"
        )

    costs = [gradient_cost(p, args.repeats) for p in sorted({STUDIES[name][0] for name in args.studies})]
    for c in costs:
        print(
            f"gradient cost, p = {c['p']}, 16 starts x 600 steps: {c['gradient_s']:.3f} s against a forward run's "
            f"{c['forward_s']:.3f} s: {c['ratio']:.1f}x"
        )
    memory = []
    for flag in ("on", "off"):
        done = subprocess.run(
            [sys.executable, __file__, "--memory-probe", flag], capture_output=True, text=True, check=True, cwd=HERE
        )
        memory.append(json.loads(done.stdout.strip().splitlines()[-1]))
        m = memory[-1]
        print(
            f"memory of one gradient, p = 17, 1000 steps, 16 starts, checkpoint {flag}: peak RSS {m['peak_mb']:.0f} MB "
            f"(+{m['increase_mb']:.0f} MB during the call)"
        )
    payload = {
        "command": command,
        "jaxdelay_version": jd.__version__,
        "budget": args.budget,
        "seeds": args.seeds,
        "rows": rows,
        "table": table,
        "worst_found": worst_found,
        "gradient_cost": costs,
        "memory": memory,
        "wall_time_s": time.perf_counter() - start,
    }
    args.out.write_text(json.dumps(payload, indent=1, default=float) + "\n")
    print(f"wrote {args.out}\ndone in {payload['wall_time_s']:.0f} s")


if __name__ == "__main__":
    main()
