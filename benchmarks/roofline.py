"""The machine's peaks for the roofline view of benchmarks/README.md (issue 17): float64 FMA throughput and the
bandwidth of the L1 and L2 caches, measured with numba loops on one core and on every core.

* FMA peak: 16 independent accumulator vectors ``acc = acc * a + b`` over a 256-double array (2 KB, in
  registers and L1), ``fastmath`` so that LLVM emits vector FMAs; 2 flops per FMA.
* Bandwidth: ``y = a x + y`` over two arrays of a given size (24 bytes moved per element: two reads, one
  write), repeated; 32 KB fits L1, 1 MB fits L2 (this machine: 64 KB L1d... see lscpu).

    python benchmarks/roofline.py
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


def main() -> int:
    threads = numba.get_num_threads()
    print(f"load average at start {os.getloadavg()}; numba threads {threads}; medians of 7 rounds")
    repeats = 200_000
    a, b = 0.999999, 1e-7
    for workers in (1, threads):
        accs = np.ones((workers, LANES))
        seconds = _median_time(lambda accs=accs: _fma_parallel(accs, a, b, repeats))
        flops = 2.0 * workers * LANES * repeats
        print(f"FMA, {workers} thread(s): {flops / seconds / 1e9:.1f} Gflop/s")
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


if __name__ == "__main__":
    raise SystemExit(main())
