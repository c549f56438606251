"""The machine's peaks for the roofline view of benchmarks/README.md (issue 17): float64 FMA throughput and the
bandwidth of the L1 and L2 caches, measured with numba loops on one core and on every core.

* FMA rate: ``acc = acc * a + b`` over a 256-double array in L1, ``fastmath`` so that LLVM emits vector FMAs;
  2 flops per FMA. Each FMA also loads and stores its element, so this is a lower bound on the FMA peak
  (the register-only peak is the ISA's: see benchmarks/README.md, "Roofline").
* Bandwidth: ``y = a x + y`` over two arrays of a given size (24 bytes moved per element: two reads, one
  write), repeated; 2 x 16 KB fits L1, 2 x 512 KB fits L2 (32 KB L1d and 1 MB L2 per core here).

* Work per draw-step, counted from the code: the jaxpr of one step of the sweep kernel for one draw
  (``kernel.rollout_metrics``' scan body, the benchmark's study), its floating-point operations by kind
  (each weighted by the elements it writes; an FMA of the compiled code is a multiply and an add here) and the
  bytes of the scan carry (the state a step must read and write at least once).

    python benchmarks/roofline.py --p 5 10 20 50 100
"""

from __future__ import annotations

import os
import statistics
import time

import numba
import numpy as np

LANES = 256  # doubles per accumulator array: 16 zmm registers' worth of independent FMA chains


@numba.njit(fastmath=True, cache=False)
def _fma_loop(acc, a, b, repeats):
    for _ in range(repeats):
        for i in range(acc.size):
            acc[i] = acc[i] * a + b
    return acc


@numba.njit(parallel=True, fastmath=True)
def _fma_parallel(accs, a, b, repeats):
    for t in numba.prange(accs.shape[0]):
        _fma_loop(accs[t], a, b, repeats)
    return accs


@numba.njit(fastmath=True)
def _axpy_loop(x, y, a, repeats):
    for _ in range(repeats):
        for i in range(x.size):
            y[i] = a * x[i] + y[i]
    return y


@numba.njit(parallel=True, fastmath=True)
def _axpy_parallel(xs, ys, a, repeats):
    for t in numba.prange(xs.shape[0]):
        _axpy_loop(xs[t], ys[t], a, repeats)
    return ys


def _median_time(fn, rounds=7):
    fn()  # compile, warm up
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


#: Primitives counted as floating-point work (selects, comparisons, data movement are not).
FLOPS = {"add", "sub", "mul", "div", "max", "min", "neg", "sqrt", "rsqrt", "log", "exp", "abs", "pow", "integer_pow"}


def step_work(p: int) -> dict:
    """Flops (by primitive) and carry bytes of one step of the sweep kernel for one draw at bound p."""
    import collections
    import sys
    from functools import partial
    from pathlib import Path

    import jax

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from jaxdelay.loop import kernel
    from jaxdelay.study.engine import Engine

    import _baselines as B

    spec = B.make_spec(p, 64, 10)
    engine = Engine(spec, 64, jax.local_devices()[:1])
    _, (params, start, _) = engine.draws(np.arange(1))
    one = jax.tree.map(lambda leaf: leaf[0], (params, start))
    run = partial(
        kernel.rollout_metrics,
        n_steps=10,
        history_length=engine.history_length,
        settings=engine.settings,
        scenario=engine.scenario,
    )
    closed = jax.make_jaxpr(lambda params, start: run(params, start, None))(*one)
    scan = next(e for e in closed.jaxpr.eqns if e.primitive.name == "scan")
    counts = collections.Counter()

    def visit(jaxpr):
        for eqn in jaxpr.eqns:
            for value in eqn.params.values():  # nested calls (jit, cond): their jaxprs
                if hasattr(value, "jaxpr") or hasattr(value, "eqns"):
                    visit(getattr(value, "jaxpr", value))
            name = eqn.primitive.name
            if name in FLOPS and eqn.outvars[0].aval.dtype == np.float64:
                counts[name] += int(np.prod(eqn.outvars[0].aval.shape))

    visit(scan.params["jaxpr"].jaxpr)
    carry = scan.params["jaxpr"].jaxpr.invars[
        scan.params["num_consts"] : scan.params["num_consts"] + scan.params["num_carry"]
    ]
    carry_bytes = sum(int(np.prod(v.aval.shape)) * v.aval.dtype.itemsize for v in carry)
    return {"p": p, "n": p + 3, "flops": sum(counts.values()), "by_kind": dict(counts), "carry_bytes": carry_bytes}


def peaks() -> int:
    threads = numba.get_num_threads()
    print(f"load average at start {os.getloadavg()}; numba threads {threads}; medians of 7 rounds")
    repeats = 200_000
    a, b = 0.999999, 1e-7
    for workers in (1, threads):
        accs = np.ones((workers, LANES))
        seconds = _median_time(lambda accs=accs: _fma_parallel(accs, a, b, repeats))
        flops = 2.0 * workers * LANES * repeats
        print(f"FMA with load and store, {workers} thread(s): {flops / seconds / 1e9:.1f} Gflop/s")
    for size_kb in (32, 1024):
        n = size_kb * 1024 // 16  # two arrays of n doubles
        reps = max(1, 400_000_000 // (24 * n))
        for workers in (1, threads):
            xs, ys = np.ones((workers, n)), np.zeros((workers, n))
            seconds = _median_time(lambda xs=xs, ys=ys, reps=reps: _axpy_parallel(xs, ys, 1e-9, reps))
            moved = 24.0 * workers * n * reps
            print(f"y = a x + y over 2 x {size_kb // 2} KB, {workers} thread(s): {moved / seconds / 1e9:.1f} GB/s")
    print(f"load average at end {os.getloadavg()}")
    return 0


def main(argv=None) -> int:
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--p", type=int, nargs="+", default=[5, 10, 20], help="bounds whose step work to count")
    parser.add_argument("--no-peaks", action="store_true", help="only count the work per draw-step")
    args = parser.parse_args(argv)
    print("work per draw-step (one draw, counted from the kernel's jaxpr):")
    for p in args.p:
        w = step_work(p)
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(w["by_kind"].items(), key=lambda kv: -kv[1]))
        print(f"  p = {p:3d} (n = {w['n']}): {w['flops']} flops ({kinds}); carry {w['carry_bytes']} bytes")
    return 0 if args.no_peaks else peaks()


if __name__ == "__main__":
    raise SystemExit(main())
