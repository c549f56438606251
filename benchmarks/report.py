"""Markdown tables from ``results.json`` (throughput.py) and ``scaling.json`` (scaling.py), for the README.

python benchmarks/report.py [results.json [scaling.json]]
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = ("engine", "engine-compute", "engine-lite", "numba", "numba-lite", "numba-1thread", "naive-jax", "reference")


def _best(row) -> float:
    """Throughput of the fastest timed call."""
    return row["draw_steps"] / min(row["times_s"])


def throughput_tables(data: dict) -> str:
    rows = data["rows"]
    numba = {(r["p"], r["n_draws"]): r for r in rows if r["impl"] == "numba"}
    out = []
    for n in sorted({r["n_draws"] for r in rows if r["impl"] != "reference"}):
        ps = sorted({r["p"] for r in rows if r["n_draws"] == n})
        out.append(
            f"\nn_draws = {n:,}, n_steps = {rows[0]['n_steps']}: draw-steps per second, median of the timed "
            "calls (ratio to numba; ratio of the fastest calls in brackets)\n"
        )
        out.append("| implementation | " + " | ".join(f"p = {p}" for p in ps) + " |")
        out.append("| --- |" + " --- |" * len(ps))
        for impl in ORDER:
            cells = []
            for p in ps:
                match = [
                    r for r in rows if r["impl"] == impl and r["p"] == p and (r["n_draws"] == n or impl == "reference")
                ]
                if not match:
                    cells.append("skipped" if impl == "naive-jax" else "")
                    continue
                r = match[0]
                if impl == "reference":
                    cells.append(f"{r['draw_steps_per_s']:.3g}")
                    continue
                base = numba.get((p, n))
                ratio = "" if base is None else (f" ({r['ratio_to_numba']:.2f}x [{_best(r) / _best(base):.2f}x])")
                cells.append(f"{r['draw_steps_per_s']:.3g}{ratio}")
            if any(cells):
                out.append(f"| {impl} | " + " | ".join(cells) + " |")
    out.append(
        "\nCompile time and memory. Compile: JAX's compile events in the first call, and the median inside "
        "each later call (recompile); +RSS: the stage's peak RSS over the RSS when it started.\n"
    )
    out.append(
        "| p | n_draws | run | engine first-call compile s | engine recompile per call s | engine first call s | "
        "naive-jax compile s | engine +RSS MB | numba +RSS MB | naive-jax +RSS MB |"
    )
    out.append("| --- |" + " --- |" * 9)
    for p in sorted({r["p"] for r in rows}):
        for n in sorted({r["n_draws"] for r in rows if r["impl"] == "engine" and r["p"] == p}):
            get = {r["impl"]: r for r in rows if r["p"] == p and r["n_draws"] == n}
            e, nb, nv = get.get("engine"), get.get("numba"), get.get("naive-jax")

            def fmt(row, key, spec):
                return "" if row is None or row.get(key) is None else format(row[key], spec)

            recompile = statistics.median(e["compile_per_call_s"])
            out.append(
                f"| {p} | {n:,} | {e.get('run', 0)} | {fmt(e, 'cold_compile_s', '.2f')} | {recompile:.2f} | "
                f"{e['cold_s']:.2f} | {fmt(nv, 'cold_compile_s', '.2f')} | {e['rss_increase_mb']:.0f} | "
                f"{fmt(nb, 'rss_increase_mb', '.0f')} | {fmt(nv, 'rss_increase_mb', '.0f')} |"
            )
    runs = data.get("runs") or [data]
    out.append("\nRuns (the `run` column above):\n")
    for i, run in enumerate(runs):
        n_rows = sum(1 for r in rows if r.get("run", 0) == i)
        if not n_rows:
            out.append(f"* run {i}: `{run['command']}`: every row re-measured by a later run")
            continue
        compile_s = ", ".join(f"{k} {v:.1f} s" for k, v in (run.get("numba_compile_s") or {}).items())
        commit = run["versions"].get("jaxdelay_git") or "(commit not recorded)"
        out.append(
            f"* run {i} ({n_rows} rows): `{run['command']}`, jaxdelay {commit}, "
            f"load average {run['machine']['load_average_at_start']} at start, "
            f"{run.get('load_average_at_end', '?')} at end; numba compile {compile_s or 'not recorded'}"
        )
    return "\n".join(out)


def scaling_tables(data: dict) -> str:
    out = []
    for series, title in (("draws", "vs n_draws"), ("steps", "vs n_steps"), ("chunk", "vs chunk size")):
        rs = [r for r in data["rows"] if r["series"] == series]
        if not rs:
            continue
        out.append(f"\nrun_sweep {title} (p = {data['p']}; one fresh process per row)\n")
        out.append(
            "| n_draws | n_steps | chunk | calls | first call s | median call s | compile in first call s | "
            "compute s (median of wall minus compile) | "
            "ns / draw-step | peak RSS MB | RSS before sweep MB | results MB |"
        )
        out.append("| --- |" + " --- |" * 11)
        for r in rs:
            out.append(
                f"| {r['n_draws']:,} | {r['n_steps']} | {r['chunk_size']} | {r['repeats']} | "
                f"{r['first_wall_s']:.2f} | {r['median_wall_s']:.2f} | {r['compile_s'][0]:.2f} | "
                f"{r['median_compute_s']:.2f} | {r['compute_ns_per_draw_step']:.0f} | {r['peak_rss_mb']:.0f} | "
                f"{r['rss_before_sweep_mb']:.0f} | {r['results_mb']:.1f} |"
            )
    if data.get("cli_default_study"):
        out.append("\n`jaxdelay sweep --out NEW_DIR --no-progress` (default study), fresh process each\n")
        out.append(
            "| run | wall s | inside run_sweep s | tracing + lowering + compiling s | persistent-cache hits "
            "| peak RSS MB |"
        )
        out.append("| --- | --- | --- | --- | --- | --- |")
        for c in data["cli_default_study"]:
            compiled = "" if c.get("compile_s") is None else f"{c['compile_s']:.2f}"
            out.append(
                f"| {c['run']} | {c['wall_s']:.2f} | {c['sweep_wall_time_s']} | {compiled} | "
                f"{c.get('persistent_cache_hits', '')} | {c['peak_rss_mb']:.0f} |"
            )
    return "\n".join(out)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    results = Path(argv[0]) if argv else HERE / "results.json"
    scaling = Path(argv[1]) if len(argv) > 1 else HERE / "scaling.json"
    if results.exists():
        print(throughput_tables(json.loads(results.read_text())))
    if scaling.exists():
        print(scaling_tables(json.loads(scaling.read_text())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
