"""Throughput of the jaxdelay sweep engine against the baselines a user would pick instead.

In one process, on the same draws and horizon (``_baselines.make_spec``: continuous plants, T = 0.1,
a ~ U(-1, 1), b ~ U(0.5, 20), tau ~ U(0, p T), x0 ~ U(-5, 5), phi_min 0.5, gamma_min 0.01, P0 5):

  engine      ``jaxdelay.run_sweep(spec, None, progress=False)`` as a user calls it: metrics only, default
              chunk size, every core as an XLA device (``use_cpu_devices(os.cpu_count())``).
  engine-lite the same with ``[metrics] lyapunov = false`` (no P^-1, no V (24): the two Lyapunov columns
              read -1 / 0), to compare with ``numba-lite``, which skips the same work.
  numba       ``@njit(parallel=True)`` prange over draws (``_baselines.numba_batch``), the engine's metrics,
              Lyapunov ones included; ``numba-lite`` skips the Lyapunov work (P^-1, V, theta error);
              ``numba-1thread`` is ``numba`` with ``numba.set_num_threads(1)``.
  naive-jax   ``jax.jit(jax.vmap(lambda params, start: kernel.rollout(...)))`` over every draw at once, one
              device, full trajectories returned (no metrics); skipped when they would not fit in memory.
  reference   ``jaxdelay.reference.simulate``, the plain numpy loop, on ``--ref-draws`` draws.

Timing: each implementation is called once cold (compile included), then ``--repeats`` times in interleaved
rounds (engine, numba, ..., engine, numba, ...), so that the machine's noise hits all of them alike; the
figure quoted is the median (``best x`` in the table: the same ratio from the fastest call of each, less
sensitive to other load on a shared machine). JAX results are waited for with ``block_until_ready``.
``run_sweep`` builds and
``CompileTimer`` sums JAX's own compile events (trace, lower, XLA compile) inside each call. Before jaxdelay
commit 4897cda ``run_sweep`` compiled its kernel anew on every call; since then a second call with the
same shapes compiles nothing. ``engine`` is what a call costs, ``engine-compute`` is that minus any compile
inside it (the same number once nothing recompiles). The jaxdelay commit is recorded with the versions.

    python benchmarks/throughput.py                     # p 2 5 10 20, 1e3 1e4 1e5 draws, 500 steps
    python benchmarks/throughput.py --quick             # about a minute
    python benchmarks/throughput.py --p 5 10 --draws 10000 --repeats 7

Writes ``benchmarks/results.json`` and ``benchmarks/throughput.png`` (``--out-json``, ``--out-png``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import jaxdelay as jd

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import _baselines as B  # noqa: E402
import _common as C  # noqa: E402

IMPLEMENTATIONS = (
    "engine",
    "engine-compute",
    "engine-lite",
    "numba",
    "numba-lite",
    "numba-1thread",
    "naive-jax",
    "reference",
)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--p", type=int, nargs="+", default=[2, 5, 10, 20], help="delay bounds p")
    parser.add_argument("--draws", type=int, nargs="+", default=[1000, 10000, 100000], help="n_draws values")
    parser.add_argument("--steps", type=int, default=500, help="n_steps (horizon)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per implementation after the cold one")
    parser.add_argument("--repeats-large", type=int, default=3, help="timed calls for n_draws >= 100000 (default 3)")
    parser.add_argument(
        "--one-thread-max-draws",
        type=int,
        default=10000,
        help="run numba-1thread only up to this many draws (default 10000)",
    )
    parser.add_argument("--ref-draws", type=int, default=5, help="draws run by the numpy reference loop")
    parser.add_argument(
        "--naive-max-gb", type=float, default=3.0, help="skip naive-jax when its trajectories would exceed this many GB"
    )
    parser.add_argument(
        "--quick", action="store_true", help="about a minute: p 5 10, 2000 draws, 3 repeats, 2 reference draws"
    )
    parser.add_argument(
        "--merge",
        action="store_true",
        help="keep the rows of --out-json that this run does not re-measure (its runs are listed)",
    )
    parser.add_argument("--replot", action="store_true", help="only redraw --out-png from --out-json")
    parser.add_argument("--no-numba", action="store_true", help="skip the numba baselines")
    parser.add_argument("--out-json", type=Path, default=HERE / "results.json")
    parser.add_argument("--out-png", type=Path, default=HERE / "throughput.png")
    args = parser.parse_args(argv)
    if args.quick:
        args.p, args.draws, args.repeats, args.ref_draws = [5, 10], [2000], 3, 2
    return args


class Timings:
    """Wall times of one implementation at one (p, n_draws): the cold call, then the repeats."""

    def __init__(self):
        self.cold_s = None
        self.times = []
        self.compile = []  # per call, for the engine
        self.peak_mb = []
        self.increase_mb = []

    def add(self, seconds, mem, compile_s=None, cold=False):
        if cold:
            self.cold_s = seconds
            self.cold_compile_s = compile_s
        else:
            self.times.append(seconds)
            if compile_s is not None:
                self.compile.append(compile_s)
        self.peak_mb.append(mem.peak_mb)
        self.increase_mb.append(mem.increase_mb)


def lite(spec):
    """``spec`` without the Lyapunov metrics (``[metrics] lyapunov = false``)."""
    d = spec.to_dict()
    return jd.SweepSpec.from_dict({**d, "metrics": {**d["metrics"], "lyapunov": False}})


def run_engine(spec, compile_timer):
    with compile_timer.measure() as compiled:
        results, seconds = C.timed(jd.run_sweep, spec, None, progress=False)
    return results, seconds, compiled


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.replot:
        data = json.loads(args.out_json.read_text())
        plot(data["rows"], args.out_png, data["runs"][-1] if "runs" in data else data)
        print(f"wrote {args.out_png}")
        return 0
    jd.use_cpu_devices(os.cpu_count())  # before JAX computes anything
    import jax
    import numpy as np

    numba = None
    if not args.no_numba:
        try:
            import numba
        except ImportError:
            print("numba is not installed (pip install -e '.[bench]'): skipping the numba baselines")
    compile_timer = C.CompileTimer()
    info = {
        "date": datetime.date.today().isoformat(),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": C.machine(),
        "versions": C.versions(),
        "precision": C.precision(),
        "jax_devices": [str(d) for d in jax.devices()],
        "numba_threads": None if numba is None else numba.get_num_threads(),
        "peak_rss_resettable": C.reset_peak_rss(),
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
    }
    C.print_header(info)
    print(
        f"JAX devices: {len(info['jax_devices'])} CPU; numba threads: {info['numba_threads']}; "
        f"n_steps {args.steps}; repeats {args.repeats} (median quoted)\n"
    )

    previous = load_previous(args)
    rows, checks = [], []
    numba_compile = {}  # numba compiles once per process (p is a run-time value): timed on a tiny batch
    if numba is not None:
        tiny = B.sample_columns(B.make_spec(args.p[0], 2, 10))
        for name, full in (("numba", True), ("numba-lite", False)):
            numba_compile[name] = C.timed(B.numba_batch, tiny, 10, full=full)[1]
        print(
            "numba compile (first call, 2 draws x 10 steps): "
            + ", ".join(f"{k} {v:.2f} s" for k, v in numba_compile.items())
            + "\n"
        )
    for p in args.p:
        for n_index, n_draws in enumerate(args.draws):
            spec = B.make_spec(p, n_draws, args.steps)
            spec_lite = lite(spec)
            columns = B.sample_columns(spec)
            draw_steps = n_draws * args.steps
            t = {name: Timings() for name in IMPLEMENTATIONS if name not in ("engine-compute", "reference")}

            # --- cold calls (compile included) -------------------------------------------------------
            with C.PeakRSS() as mem:
                results, seconds, compiled = run_engine(spec, compile_timer)
            t["engine"].add(seconds, mem, compiled["total_s"], cold=True)
            for name in ("phi", "gamma1", "gamma2", "d", "p", "x0"):  # same draws for everyone
                assert np.array_equal(results.columns[name], columns[name]), name
            with C.PeakRSS() as mem:
                lite_results, seconds, compiled = run_engine(spec_lite, compile_timer)
            t["engine-lite"].add(seconds, mem, compiled["total_s"], cold=True)
            for name in set(results.columns) - {"n_lyapunov_increase", "max_lyapunov_increase"}:
                assert np.array_equal(results.columns[name], lite_results.columns[name]), name
            del lite_results

            impls = {"engine-lite": lambda spec_lite=spec_lite: jd.run_sweep(spec_lite, None, progress=False)}
            if numba is not None:
                for name, full in (("numba", True), ("numba-lite", False)):
                    with C.PeakRSS() as mem:
                        metrics, seconds = C.timed(B.numba_batch, columns, args.steps, full=full)
                    t[name].add(seconds, mem, cold=True)
                    impls[name] = lambda full=full, columns=columns: B.numba_batch(columns, args.steps, full=full)
                    if full:
                        checks.append(compare_metrics(p, n_draws, metrics, results.columns, np))

                def one_thread(columns=columns):  # the same compiled function, on one thread
                    threads = numba.get_num_threads()
                    numba.set_num_threads(1)
                    try:
                        return B.numba_batch(columns, args.steps, full=True)
                    finally:
                        numba.set_num_threads(threads)

                if n_draws <= args.one_thread_max_draws:
                    with C.PeakRSS() as mem:
                        _, seconds = C.timed(one_thread)
                    t["numba-1thread"].add(seconds, mem, cold=True)
                    impls["numba-1thread"] = one_thread
                else:
                    del t["numba-1thread"]
            else:
                for name in ("numba", "numba-lite", "numba-1thread"):
                    del t[name]

            naive_gb = B.trajectory_bytes(n_draws, args.steps, p) / 1e9
            if naive_gb <= args.naive_max_gb:
                params, start, history_length = B.kernel_inputs(columns)
                params, start = jax.device_put((params, start))
                naive = B.naive_jax(args.steps, history_length)

                def naive_call(naive=naive, params=params, start=start):
                    out = naive(params, start)
                    jax.block_until_ready(out)
                    del out

                with C.PeakRSS() as mem, compile_timer.measure() as compiled:
                    _, seconds = C.timed(naive_call)
                t["naive-jax"].add(seconds, mem, compiled["total_s"], cold=True)
                impls["naive-jax"] = naive_call
            else:
                del t["naive-jax"]
                print(
                    f"p={p} n={n_draws}: naive-jax skipped, its trajectories would take {naive_gb:.1f} GB "
                    f"(> --naive-max-gb {args.naive_max_gb})"
                )

            # --- interleaved timed rounds -------------------------------------------------------------
            del results
            repeats = args.repeats if n_draws < 100_000 else min(args.repeats, args.repeats_large)
            for _ in range(repeats):
                with C.PeakRSS() as mem:
                    results, seconds, compiled = run_engine(spec, compile_timer)
                del results
                t["engine"].add(seconds, mem, compiled["total_s"])
                for name, call in impls.items():
                    with C.PeakRSS() as mem:
                        _, seconds = C.timed(call)
                    t[name].add(seconds, mem)

            # --- rows ---------------------------------------------------------------------------------
            found = {}
            for name, tm in t.items():
                median = statistics.median(tm.times)
                row = {
                    "impl": name,
                    "p": p,
                    "n_draws": n_draws,
                    "n_steps": args.steps,
                    "draw_steps": draw_steps,
                    "median_s": median,
                    "times_s": tm.times,
                    "cold_s": tm.cold_s,
                    # compile_s: compile work in the first call (JAX's compile events; numba: its one-off compile
                    # of the process, timed on a tiny batch). recompile_per_call_s: compile inside later calls.
                    "compile_s": (
                        getattr(tm, "cold_compile_s", None)
                        if name in ("engine", "engine-lite", "naive-jax")
                        else numba_compile.get(name)
                    ),
                    "recompile_per_call_s": statistics.median(tm.compile) if name == "engine" else None,
                    "cold_minus_median_s": tm.cold_s - median,
                    "cold_compile_s": getattr(tm, "cold_compile_s", None),
                    "draw_steps_per_s": draw_steps / median,
                    "best_draw_steps_per_s": draw_steps / min(tm.times),
                    "peak_rss_mb": max(tm.peak_mb),
                    "rss_increase_mb": max(tm.increase_mb),
                    "load_average_1min_after": round(os.getloadavg()[0], 2),
                }
                if name == "engine":
                    row["compile_per_call_s"] = tm.compile
                found[name] = row
                if name == "engine":
                    compute = [w - c for w, c in zip(tm.times, tm.compile, strict=True)]
                    found["engine-compute"] = {
                        **row,
                        "impl": "engine-compute",
                        "median_s": statistics.median(compute),
                        "times_s": compute,
                        "draw_steps_per_s": draw_steps / statistics.median(compute),
                        "best_draw_steps_per_s": draw_steps / min(compute),
                    }
            if n_index == 0:  # the reference's cost per draw-step does not depend on n_draws
                found["reference"] = time_reference(columns, args, np)
                checks.append(check_trajectories(p, columns, args.steps, numba is not None, np, jax))
            base, base_lite = found.get("numba"), found.get("numba-lite")
            for row in found.values():
                row["ratio_to_numba_lite"] = (
                    None if base_lite is None else row["draw_steps_per_s"] / base_lite["draw_steps_per_s"]
                )
                row["ratio_to_numba"] = None if base is None else row["draw_steps_per_s"] / base["draw_steps_per_s"]
                row["best_ratio_to_numba"] = (
                    None if base is None else row["best_draw_steps_per_s"] / base["best_draw_steps_per_s"]
                )
                rows.append(row)
            print_rows(p, n_draws, found)
            write(args, info, rows, checks, numba_compile, previous)

    info["load_average_at_end"] = [round(v, 2) for v in os.getloadavg()]
    info["process_peak_rss_mb_since_last_reset"] = C.maxrss_mb()
    all_rows = write(args, info, rows, checks, numba_compile, previous)
    plot(all_rows, args.out_png, info)
    print(f"wrote {args.out_json} and {args.out_png}")
    return 0


def time_reference(columns, args, np):
    """The numpy loop on the first ``--ref-draws`` draws: per draw-step time, and tracemalloc's peak."""
    n = min(args.ref_draws, columns["phi"].shape[0])
    with np.errstate(all="ignore"), C.PeakRSS() as mem:
        t0 = time.perf_counter()
        for i in range(n):
            B.reference_run(columns, i, args.steps)
        seconds = time.perf_counter() - t0
    tracemalloc.start()
    with np.errstate(all="ignore"):
        B.reference_run(columns, 0, args.steps)
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    draw_steps = n * args.steps
    return {
        "impl": "reference",
        "p": int(columns["p"][0]),
        "n_draws": n,
        "n_steps": args.steps,
        "draw_steps": draw_steps,
        "median_s": seconds,
        "times_s": [seconds],
        "cold_s": None,
        "compile_s": None,
        "recompile_per_call_s": None,
        "cold_minus_median_s": None,
        "cold_compile_s": None,
        "draw_steps_per_s": draw_steps / seconds,
        "best_draw_steps_per_s": draw_steps / seconds,
        "peak_rss_mb": mem.peak_mb,
        "rss_increase_mb": mem.increase_mb,
        "tracemalloc_peak_mb_one_draw": traced_peak / 2**20,
    }


def compare_metrics(p, n_draws, mine, engine, np):
    """How closely numba's metrics match the engine's on every draw."""
    same_outcome = mine["outcome"] == engine["outcome"]
    both_converged = same_outcome & (engine["outcome"] == B.CONVERGED)
    rel = np.abs(mine["peak_abs_x"] - engine["peak_abs_x"]) / np.abs(engine["peak_abs_x"])
    out = {
        "check": "numba metrics vs engine",
        "p": p,
        "n_draws": n_draws,
        "same_outcome": float(same_outcome.mean()),
        "same_settle_step": float((mine["settle_step"] == engine["settle_step"]).mean()),
        "same_n_projection": float((mine["n_projection"] == engine["n_projection"]).mean()),
        "peak_abs_x_rel_diff_median": float(np.median(rel[both_converged])),
        "outcome_counts_engine": np.bincount(engine["outcome"], minlength=4).tolist(),
        "outcome_counts_numba": np.bincount(mine["outcome"], minlength=4).tolist(),
    }
    print(
        f"check p={p} n={n_draws}: numba vs engine metrics: same outcome {out['same_outcome']:.4f}, same "
        f"settle_step {out['same_settle_step']:.4f}, same n_projection {out['same_n_projection']:.4f}, median "
        f"rel. diff of peak |x| (converged) {out['peak_abs_x_rel_diff_median']:.1e}; outcomes (converged, "
        f"not settled, diverged, non-finite) engine {out['outcome_counts_engine']} numba {out['outcome_counts_numba']}"
    )
    return out


def check_trajectories(p, columns, n_steps, with_numba, np, jax, count=5, sensitivity_max=1e-12):
    """numba's and the naive kernel's x against the reference on a few well-conditioned draws.

    A draw is well conditioned when the reference itself moves by less than ``sensitivity_max`` (relative)
    when x0 moves by one ulp: beyond that, no two float64 implementations can be expected to agree.
    """
    chosen, sensitivities, refs = [], [], []
    with np.errstate(all="ignore"):
        for i in range(min(50, columns["phi"].shape[0])):
            ref = B.reference_run(columns, i, n_steps)
            nudged = {**columns, "x0": columns["x0"].copy()}
            nudged["x0"][i] = np.nextafter(nudged["x0"][i], np.inf)
            s = B.max_relative_difference(B.reference_run(nudged, i, n_steps)["x"], ref["x"])
            if s < sensitivity_max:
                chosen.append(i)
                sensitivities.append(s)
                refs.append(ref)
            if len(chosen) == count:
                break
    sub = B.subset(columns, np.array(chosen))
    params, start, history_length = B.kernel_inputs(sub)
    naive_x = np.asarray(jax.device_get(B.naive_jax(n_steps, history_length)(params, start).x))
    out = {
        "check": "x against the reference",
        "p": p,
        "draws": chosen,
        "reference_self_sensitivity_max": max(sensitivities),
        "naive_jax_max_rel_diff": max(B.max_relative_difference(naive_x[j], r["x"]) for j, r in enumerate(refs)),
    }
    if with_numba:
        out["numba_max_rel_diff"] = max(
            B.max_relative_difference(B.numba_trajectory(columns, i, n_steps)[0], r["x"])
            for i, r in zip(chosen, refs, strict=True)
        )
        assert out["numba_max_rel_diff"] < 1e-9, out
    print(
        f"check p={p}: max rel. diff of x from the reference over draws {chosen} (reference's own one-ulp "
        f"sensitivity <= {out['reference_self_sensitivity_max']:.1e}): numba "
        f"{out.get('numba_max_rel_diff', float('nan')):.1e}, naive-jax {out['naive_jax_max_rel_diff']:.1e}"
    )
    return out


def fmt(value, spec):
    return "" if value is None else format(value, spec)


def print_rows(p, n_draws, found):
    first = found["engine"]
    print(
        f"\np = {p}, n_draws = {n_draws}, n_steps = {first['n_steps']} (1-minute load average after: "
        f"{first['load_average_1min_after']}; this benchmark alone makes about {os.cpu_count()})"
    )
    print(
        f"  {'implementation':<15} {'draw-steps/s':>13} {'x numba':>8} {'best x':>7} {'median s':>9} {'min s':>8} "
        f"{'cold s':>8} {'compile s':>9} {'recompile':>9} {'peak RSS MB':>11} {'+RSS MB':>8}"
    )
    for name in IMPLEMENTATIONS:
        if name not in found:
            continue
        r = found[name]
        ratio = "" if r["ratio_to_numba"] is None else f"{r['ratio_to_numba']:.3f}"
        best = "" if r["best_ratio_to_numba"] is None else f"{r['best_ratio_to_numba']:.3f}"
        cold = "" if r["cold_s"] is None else f"{r['cold_s']:.3f}"
        extra = f"  ({r['n_draws']} draws)" if name == "reference" else ""
        if name == "engine-lite" and r["ratio_to_numba_lite"] is not None:
            extra = f"  ({r['ratio_to_numba_lite']:.3f}x numba-lite)"
        print(
            f"  {name:<15} {r['draw_steps_per_s']:>13.4g} {ratio:>8} {best:>7} {r['median_s']:>9.4f} "
            f"{min(r['times_s']):>8.4f} {cold:>8} "
            f"{fmt(r['compile_s'], '.3f'):>9} {fmt(r.get('recompile_per_call_s'), '.3f'):>9} "
            f"{r['peak_rss_mb']:>11.0f} {r['rss_increase_mb']:>8.0f}{extra}"
        )
    sys.stdout.flush()


def load_previous(args):
    """With ``--merge``: the runs, rows and checks already in ``--out-json`` (old format: one run at top level)."""
    if not (args.merge and args.out_json.exists()):
        return [], [], []
    data = json.loads(args.out_json.read_text())
    runs = data.get("runs") or [{k: v for k, v in data.items() if k not in ("rows", "checks")}]
    rows = [{"run": 0, **r} for r in data["rows"]]
    checks = [{"run": 0, **c} for c in data.get("checks", [])]
    return runs, rows, checks


def write(args, info, rows, checks, numba_compile, previous=([], [], [])):
    """Write this run (and, with ``--merge``, the earlier runs' rows this one did not replace)."""
    runs, old_rows, old_checks = previous
    run = len(runs)
    new = {(r["impl"], r["p"], r["n_draws"]) for r in rows}
    if any(r["impl"] == "reference" for r in rows):
        new |= {("reference", r["p"], None) for r in rows if r["impl"] == "reference"}
    kept = [
        r
        for r in old_rows
        if (r["impl"], r["p"], r["n_draws"]) not in new
        and not (r["impl"] == "reference" and ("reference", r["p"], None) in new)
    ]
    new_checks = {(c["check"], c["p"], c.get("n_draws")) for c in checks}
    kept_checks = [c for c in old_checks if (c["check"], c["p"], c.get("n_draws")) not in new_checks]
    data = {
        "runs": [*runs, {**info, "numba_compile_s": numba_compile}],
        "rows": kept + [{"run": run, **r} for r in rows],
        "checks": kept_checks + [{"run": run, **c} for c in checks],
    }
    args.out_json.write_text(json.dumps(data, indent=1, default=float) + "\n")
    return data["rows"]


def plot(rows, path, info):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({r["n_draws"] for r in rows if r["impl"] != "reference"})
    styles = {
        "engine": ("C0", "-", "o"),
        "engine-compute": ("C0", "--", "o"),
        "engine-lite": ("C0", ":", "o"),
        "numba": ("C1", "-", "s"),
        "numba-lite": ("C1", ":", "s"),
        "numba-1thread": ("C1", "-.", "^"),
        "naive-jax": ("C2", "-", "D"),
        "reference": ("C3", "-", "v"),
    }
    labels = {
        "engine": "jaxdelay run_sweep, wall time per call",
        "engine-compute": "jaxdelay run_sweep minus compile inside the call",
        "engine-lite": "jaxdelay run_sweep, lyapunov = false",
        "numba": "numba prange (all metrics)",
        "numba-lite": "numba prange (no Lyapunov metrics)",
        "numba-1thread": "numba, 1 thread (all metrics)",
        "naive-jax": "jit(vmap(scan)), 1 device, trajectories",
        "reference": "numpy reference loop",
    }
    fig, axes = plt.subplots(1, len(sizes), figsize=(max(5.2 * len(sizes), 9.0), 5.4), sharey=True, squeeze=False)
    for ax, n in zip(axes[0], sizes, strict=True):
        for impl in IMPLEMENTATIONS:
            pts = sorted(
                (r["p"], r["draw_steps_per_s"])
                for r in rows
                if r["impl"] == impl and (r["n_draws"] == n or impl == "reference")
            )
            if pts:
                color, ls, marker = styles[impl]
                ax.plot(*zip(*pts, strict=True), color=color, linestyle=ls, marker=marker, label=labels[impl])
        ax.set_yscale("log")
        ax.set_xlabel("delay bound p (regressor length p + 3)")
        ax.set_title(f"n_draws = {n:,}, n_steps = {rows[0]['n_steps']}")
        ax.grid(True, which="both", alpha=0.3)
        ps = sorted({r["p"] for r in rows})
        ax.set_xticks(ps)
    axes[0][0].set_ylabel("throughput, draw-steps per second (median)")
    handles = {}
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(label, handle)
    order = [labels[i] for i in IMPLEMENTATIONS if labels[i] in handles]
    fig.legend([handles[k] for k in order], order, loc="lower center", ncol=4, fontsize=8.5, frameon=False)
    m = info["machine"]
    fig.suptitle(
        f"jaxdelay vs baselines, float64, {m['cpu_model']}, {m['cpu_count']} cores, {info['date']} "
        "(reference: same line in every panel, a few draws)",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
