"""How ``run_sweep``'s wall time and peak memory grow with n_draws and n_steps (and depend on chunk size).

Every measurement runs in a fresh subprocess, so each peak RSS (``getrusage(RUSAGE_SELF).ru_maxrss`` of
that process: interpreter, JAX, XLA compile and the sweep's buffers and results) belongs to one size only.
The child calls ``run_sweep(spec, None, progress=False)`` (metrics only, default chunk size, every core as an
XLA device) one or more times and reports each call's wall time and the part of it JAX spent compiling
(none after the first: the compiled kernel is cached in the process). The study is that of ``throughput.py``
(``_baselines.make_spec``) at one p.

    python benchmarks/scaling.py                          # draws 1e3 .. 1e6, steps 100 .. 3000, p = 5
    python benchmarks/scaling.py --max-draws 100000       # stop at 1e5 draws
    python benchmarks/scaling.py --no-cli                 # skip timing `jaxdelay sweep` (default study)

Also times the CLI on its embedded default study twice (``jaxdelay sweep --out NEW_DIR --no-progress``, a
new directory each time, each a fresh process: first and second run, sharing a new persistent compilation
cache), with each process's peak RSS and the time JAX logs for tracing, lowering and compiling.

Writes ``benchmarks/scaling.json`` and ``benchmarks/scaling.png``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import _common as C  # noqa: E402

DRAWS = [1_000, 3_000, 10_000, 30_000, 100_000, 300_000, 1_000_000]
STEPS = [100, 300, 1000, 3000]
CHUNKS = [64, 256, 1024, 4096]


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--p", type=int, default=5, help="delay bound p (default 5)")
    parser.add_argument("--steps", type=int, default=500, help="n_steps of the n_draws series (default 500)")
    parser.add_argument("--draws", type=int, nargs="+", default=DRAWS, help="the n_draws series")
    parser.add_argument("--max-draws", type=int, default=None, help="drop sizes above this from the n_draws series")
    parser.add_argument("--steps-series", type=int, nargs="+", default=STEPS, help="the n_steps series")
    parser.add_argument("--steps-draws", type=int, default=10_000, help="n_draws of the n_steps series")
    parser.add_argument(
        "--chunk-sizes",
        type=int,
        nargs="*",
        default=CHUNKS,
        help="chunk sizes to compare at --steps-draws draws and --steps steps (none: skip)",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="run_sweep calls per process for small sizes (fewer above 2e7 draw-steps)",
    )
    parser.add_argument("--no-cli", action="store_true", help="skip timing `jaxdelay sweep` on the default study")
    parser.add_argument("--out-json", type=Path, default=HERE / "scaling.json")
    parser.add_argument("--out-png", type=Path, default=HERE / "scaling.png")
    parser.add_argument("--replot", action="store_true", help="only re-summarise --out-json and redraw --out-png")
    parser.add_argument("--child", type=str, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.max_draws is not None:
        args.draws = [n for n in args.draws if n <= args.max_draws]
    return args


def repeats_for(draw_steps: int, repeats: int) -> int:
    if draw_steps <= 2e7:
        return repeats
    return min(repeats, 2 if draw_steps <= 1e8 else 1)


# --------------------------------------------------------------------------------------------------
# The child: one size, one fresh process.
# --------------------------------------------------------------------------------------------------


def child(config: dict) -> dict:
    import jaxdelay as jd

    jd.use_cpu_devices(os.cpu_count())
    import jax
    import numpy as np

    import _baselines as B

    timer = C.CompileTimer()
    spec = B.make_spec(config["p"], config["n_draws"], config["n_steps"])
    jax.block_until_ready(jax.numpy.zeros(()))  # start the backend, so the baseline RSS includes it
    rss_before = C.rss_mb()
    walls, compiles, nbytes = [], [], 0
    for _ in range(config["repeats"]):
        with timer.measure() as compiled:
            t = time.perf_counter()
            results = jd.run_sweep(spec, None, chunk_size=config["chunk_size"], progress=False)
            walls.append(time.perf_counter() - t)
        compiles.append(compiled["total_s"])
        nbytes = sum(np.asarray(col).nbytes for col in results.columns.values())
        outcomes = np.bincount(results.columns["outcome"], minlength=4).tolist()
        del results
    return {
        **config,
        "wall_s": walls,
        "compile_s": compiles,
        "compute_s": [w - c for w, c in zip(walls, compiles, strict=True)],
        "rss_before_sweep_mb": rss_before,
        "peak_rss_mb": C.maxrss_mb(),
        "results_mb": nbytes / 2**20,
        "outcomes": outcomes,
        "devices": len(jax.devices()),
    }


def run_child(config: dict) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(config)]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"child {config} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def summarise(r: dict) -> dict:
    draw_steps = r["n_draws"] * r["n_steps"]
    compute = statistics.median(r["compute_s"])
    r.update(
        draw_steps=draw_steps,
        first_wall_s=r["wall_s"][0],
        median_wall_s=statistics.median(r["wall_s"]),
        first_compile_s=r["compile_s"][0],
        later_compile_s=max(r["compile_s"][1:], default=None),
        median_compute_s=compute,
        compute_ns_per_draw_step=compute / draw_steps * 1e9,
        draw_steps_per_s=draw_steps / compute,
        rss_increase_mb=r["peak_rss_mb"] - r["rss_before_sweep_mb"],
    )
    return r


# --------------------------------------------------------------------------------------------------
# The CLI on its default study.
# --------------------------------------------------------------------------------------------------


_COMPILE_LOG = re.compile(
    r"Finished (?:tracing|jaxpr to MLIR module conversion|XLA compilation) .* in ([0-9.eE+-]+) sec"
)


def time_cli(runs: int = 2) -> list[dict]:
    exe = shutil.which("jaxdelay") or str(Path(sys.executable).with_name("jaxdelay"))
    base = [exe] if Path(exe).exists() else [sys.executable, "-m", "jaxdelay"]
    out = []
    with tempfile.TemporaryDirectory(prefix="jaxdelay-bench-cli-") as tmp:
        # A fresh persistent compilation cache: run 1 compiles and fills it, run 2 should only read it.
        # JAX logs every trace, lowering and XLA compile (a cache hit logs its load as the compile).
        env = {**os.environ, "JAXDELAY_CACHE_DIR": str(Path(tmp) / "xla"), "JAX_LOG_COMPILES": "1"}
        for i in range(runs):
            target = Path(tmp) / f"run{i}"  # a new directory every time
            cmd = [*base, "sweep", "--out", str(target), "--no-progress"]
            t = time.perf_counter()
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
            _, status, usage = os.wait4(proc.pid, 0)
            wall = time.perf_counter() - t
            stdout, stderr = proc.stdout.read().decode(), proc.stderr.read().decode()
            proc.stdout.close()
            proc.stderr.close()
            if os.waitstatus_to_exitcode(status) != 0:
                raise RuntimeError(f"{' '.join(cmd)} failed:\n{stderr[-2000:]}")
            try:
                from jaxdelay import load_results

                sweep_s = load_results(target / "results.npz").metadata.get("wall_time_s")
            except (OSError, ValueError):
                sweep_s = None
            compile_s = sum(float(m.group(1)) for m in _COMPILE_LOG.finditer(stderr))
            cache_hits = stderr.count("Persistent compilation cache hit")
            out.append(
                {
                    "run": i + 1,
                    "command": " ".join(cmd[-4:]),
                    "wall_s": wall,
                    "peak_rss_mb": usage.ru_maxrss / 1024,
                    "sweep_wall_time_s": sweep_s,
                    "compile_s": compile_s,
                    "persistent_cache_hits": cache_hits,
                    "stdout_tail": stdout.strip().splitlines()[-3:],
                }
            )
            print(
                f"  jaxdelay sweep, run {i + 1}: {wall:.2f} s wall ({sweep_s} s inside run_sweep, as the CLI "
                f"reports it), {compile_s:.2f} s tracing + lowering + compiling ({cache_hits} persistent-cache "
                f"hits), peak RSS {usage.ru_maxrss / 1024:.0f} MB"
            )
            sys.stdout.flush()
    return out


# --------------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.child is not None:
        print(json.dumps(child(json.loads(args.child))))
        return 0
    if args.replot:
        data = json.loads(args.out_json.read_text())
        data["rows"] = [summarise(r) for r in data["rows"]]
        args.out_json.write_text(json.dumps(data, indent=1) + "\n")
        plot(data["rows"], args.out_png, data)
        print(f"wrote {args.out_json} and {args.out_png}")
        return 0
    import jaxdelay  # noqa: F401  (x64, for the version report)

    info = {
        "date": datetime.date.today().isoformat(),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": C.machine(),
        "versions": C.versions(),
        "precision": "float64",
        "p": args.p,
    }
    C.print_header(info)

    from jaxdelay.study.sweep import DEFAULT_CHUNK, default_chunk_size

    def measure(kind, n_draws, n_steps, chunk_size=None):
        chunk_size = default_chunk_size(n_draws, os.cpu_count()) if chunk_size is None else chunk_size
        config = {
            "p": args.p,
            "n_draws": n_draws,
            "n_steps": n_steps,
            "chunk_size": chunk_size,
            "repeats": repeats_for(n_draws * n_steps, args.repeats),
        }
        r = summarise(run_child(config))
        r["series"] = kind
        print_row(r)
        return r

    rows = []
    print(
        f"\nrun_sweep vs n_draws (p = {args.p}, n_steps = {args.steps}, default chunk size, at most "
        f"{DEFAULT_CHUNK} per device); one process per size"
    )
    print_head()
    for n in args.draws:
        rows.append(measure("draws", n, args.steps))
        write(args, info, rows, None)
    print(f"\nrun_sweep vs n_steps (p = {args.p}, n_draws = {args.steps_draws})")
    print_head()
    for s in args.steps_series:
        rows.append(measure("steps", args.steps_draws, s))
        write(args, info, rows, None)
    if args.chunk_sizes:
        print(f"\nrun_sweep vs chunk size (p = {args.p}, n_draws = {args.steps_draws}, n_steps = {args.steps})")
        print_head()
        for c in args.chunk_sizes:
            rows.append(measure("chunk", args.steps_draws, args.steps, c))
            write(args, info, rows, None)
    fits = {kind: linear_fit([r for r in rows if r["series"] == kind], kind) for kind in ("draws", "steps")}
    for fit in fits.values():
        if fit:
            print(
                f"fit of compute time vs {fit['x']}: slope on log-log {fit['loglog_slope']:.3f} "
                f"(1 = linear); {fit['ns_per_draw_step_min']:.0f}..{fit['ns_per_draw_step_max']:.0f} ns per draw-step"
            )
    cli = None
    if not args.no_cli:
        print(
            "\n`jaxdelay sweep --out NEW_DIR --no-progress` on the default study (11000 draws x 600 steps), "
            "fresh process each:"
        )
        cli = time_cli()
    info["fits"] = fits
    info["load_average_at_end"] = [round(v, 2) for v in os.getloadavg()]
    write(args, info, rows, cli)
    plot(rows, args.out_png, info)
    print(f"wrote {args.out_json} and {args.out_png}")
    return 0


def linear_fit(rows, kind):
    import numpy as np

    if len(rows) < 2:
        return None
    x = np.array([r["n_draws" if kind == "draws" else "n_steps"] for r in rows], float)
    y = np.array([r["median_compute_s"] for r in rows])
    slope = float(np.polyfit(np.log(x), np.log(y), 1)[0])
    ns = [r["compute_ns_per_draw_step"] for r in rows]
    return {
        "x": "n_draws" if kind == "draws" else "n_steps",
        "loglog_slope": slope,
        "ns_per_draw_step_min": min(ns),
        "ns_per_draw_step_max": max(ns),
    }


def print_head():
    print(
        f"  {'n_draws':>9} {'n_steps':>7} {'chunk':>5} {'calls':>5} {'1st wall s':>10} {'med wall s':>10} "
        f"{'compile s':>9} {'compute s':>9} {'ns/draw-step':>12} {'peak RSS MB':>11} {'+RSS MB':>8} {'results MB':>10}"
    )


def print_row(r):
    print(
        f"  {r['n_draws']:>9} {r['n_steps']:>7} {r['chunk_size']:>5} {r['repeats']:>5} {r['first_wall_s']:>10.2f} "
        f"{r['median_wall_s']:>10.2f} {r['first_compile_s']:>9.2f} {r['median_compute_s']:>9.2f} "
        f"{r['compute_ns_per_draw_step']:>12.0f} {r['peak_rss_mb']:>11.0f} {r['rss_increase_mb']:>8.0f} "
        f"{r['results_mb']:>10.1f}"
    )
    sys.stdout.flush()


def write(args, info, rows, cli):
    args.out_json.write_text(json.dumps({**info, "rows": rows, "cli_default_study": cli}, indent=1) + "\n")


def plot(rows, path, info):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    for row_axes, kind, xkey, xlabel in (
        (axes[0], "draws", "n_draws", "n_draws"),
        (axes[1], "steps", "n_steps", "n_steps"),
    ):
        rs = sorted((r for r in rows if r["series"] == kind), key=lambda r: r[xkey])
        if not rs:
            continue
        x = [r[xkey] for r in rs]
        fixed = (
            f"p = {info['p']}, n_steps = {rs[0]['n_steps']}"
            if kind == "draws"
            else f"p = {info['p']}, n_draws = {rs[0]['n_draws']}"
        )
        ax = row_axes[0]
        ax.plot(x, [r["first_wall_s"] for r in rs], "o-", label="first run_sweep call of the process, wall")
        ax.plot(x, [r["median_compute_s"] for r in rs], "s--", label="wall minus JAX compile (median over calls)")
        ax.plot(x, [r["first_compile_s"] for r in rs], "^:", label="JAX compile in the first call")
        ref = rs[-1]["median_compute_s"] / x[-1]
        ax.plot(x, [ref * v for v in x], color="gray", lw=0.8, label="linear (through the largest)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("seconds")
        ax.set_title(f"time vs {xlabel} ({fixed})", fontsize=10)
        ax.legend(fontsize=8)
        ax = row_axes[1]
        ax.plot(x, [r["compute_ns_per_draw_step"] for r in rs], "s-")
        ax.set_xscale("log")
        ax.set_ylim(bottom=0)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("compute time per draw-step, ns")
        ax.set_title(f"cost per draw-step vs {xlabel} (flat = linear)", fontsize=10)
        ax = row_axes[2]
        ax.plot(x, [r["peak_rss_mb"] for r in rs], "o-", label="process peak RSS")
        ax.plot(x, [r["rss_before_sweep_mb"] for r in rs], "x:", label="RSS before the sweep (imports, backend)")
        ax.plot(x, [r["results_mb"] for r in rs], "d--", label="size of the returned results columns")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("MB")
        ax.set_title(f"memory vs {xlabel}, one fresh process per point", fontsize=10)
        ax.legend(fontsize=8)
    for ax in axes.flat:
        ax.grid(True, which="both", alpha=0.3)
    m = info["machine"]
    fig.suptitle(
        f"jaxdelay run_sweep scaling, float64, {m['cpu_model']}, {m['cpu_count']} cores, {info['date']}", fontsize=11
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
