"""Accuracy and cost of ways to compute the ``P^-1``-metric projection (``jaxdelay.model.metric_projection``).

    python benchmarks/metric_projection.py                 # p = 2, 5, 10; 2000 cases each; 5 timing runs
    python benchmarks/metric_projection.py --cases 500 --p 2 5
    python benchmarks/metric_projection.py --closed-loop --p 10 20 --draws 2048 --steps 500 --repeats 3

``--closed-loop`` (issue 17) measures instead the cost in the sweep engine: ``run_sweep`` on the throughput
benchmark's study (``_baselines.spec_dict``) with ``projection = "paper"`` and ``"metric"``, both CPU
devices, one cold call each (its JAX compile time reported), then ``--repeats`` interleaved rounds; the
median seconds per draw-step and the metric/paper ratio of the medians and of the fastest calls.

Cases: infeasible ``t`` (``phi ~ N(0.3, 0.5)``, ``psi ~ N(0, 0.5)``, redrawn until outside K) with
``phi_min = 0.05`` and ``gamma_min ~ U(0.05, 1)``. Half of the P are ``V diag(e) V'`` with random
orthogonal V and ``log10 e`` uniform on ``[0, log10 cond]``, ``log10 cond`` uniform on ``[0, 8]``; the
other half are RLS covariances (18) after 5 .. 400 updates from ``P0 = 5 I`` with random regressors
whose scale decays, as a converging closed loop produces (cond up to ~1e9).

Reference: every working set is enumerated in numpy (``np.linalg.solve``, host), the candidate
minimisers that are feasible (slack >= -1e-9 relative) are kept, and the one of least objective
``lambda_W' (c_W - A_W t)`` (= the projection distance squared, no inverse) wins. Error of a method:
``||x - x_ref||_{P^-1} / ||t - x_ref||_{P^-1}``, the natural norm of the problem; "wrong" counts
errors above 1e-6.

Methods, all in the kernel's conventions (batch-last, unrolled fixed-order sums, fixed trip counts):
  active-set k   Goldfarb-Idnani dual active set, k steps, then an exact solve on the working set
                 (``metric_projection.solve_metric_projection``)
  dual-CD s      Hildreth's dual coordinate descent, s sweeps of the m constraints
  dual-CD s + polish   the same, then the exact solve on the support of lambda

Time: one jitted call on the whole batch laid out batch-last (``theta (n, B)``, ``P (n, n, B)``), the
median of ``--repeats`` runs after a warm-up, divided by B. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxdelay  # noqa: F401  (x64)
from jaxdelay.model import metric_projection as mp
from jaxdelay.model.regulator import ordered_sum

PHI_MIN = 0.05
WRONG = 1e-6


def random_spd(rng, n, log10_cond):
    v, _ = np.linalg.qr(rng.normal(size=(n, n)))
    e = 10.0 ** rng.uniform(0.0, log10_cond, n)
    P = (v * e) @ v.T
    return (P + P.T) / 2


def rls_covariance(rng, n):
    P = 5.0 * np.eye(n)
    scale = 1.0
    for _ in range(rng.integers(5, 400)):
        z = rng.normal(size=n) * scale
        Pz = P @ z
        P = P - np.outer(Pz, Pz) / (1.0 + z @ Pz)
        scale *= 1.0 + rng.uniform(-0.05, 0.03)
    return P


def make_cases(rng, p, count):
    n = p + 3
    thetas, Ps, gammas = [], [], []
    for i in range(count):
        P = random_spd(rng, n, rng.uniform(0, 8)) if i % 2 == 0 else rls_covariance(rng, n)
        gamma_min = rng.uniform(0.05, 1.0)
        while True:
            t = np.r_[rng.normal(0.3, 0.5), rng.normal(0.0, 0.5, n - 1)]
            if not (t[0] >= PHI_MIN and np.all(t[1:] >= 0) and t[1:].sum() >= gamma_min):
                break
        thetas.append(t)
        Ps.append(P)
        gammas.append(gamma_min)
    return np.array(thetas), np.array(Ps), np.array(gammas)


def reference(thetas, Ps, gammas):
    """Brute force over all working sets, vectorised over the cases."""
    count, n = thetas.shape
    A = np.vstack([np.eye(n), np.r_[0.0, np.ones(n - 1)]])
    c = np.zeros((count, n + 1))
    c[:, 0], c[:, n] = PHI_MIN, gammas
    best_f = np.full(count, np.inf)
    best_x = np.full_like(thetas, np.nan)
    tol = 1e-9 * (1.0 + np.abs(c))
    for size in range(n + 1):
        for W in itertools.combinations(range(n + 1), size):
            if set(range(1, n + 1)) <= set(W):  # the sum and every psi bound: dependent, and infeasible
                continue
            W = list(W)
            if W:
                AW = A[W]
                QW = AW @ Ps @ AW.T
                rhs = c[:, W] - thetas @ AW.T
                lam = np.linalg.solve(QW, rhs[..., None])[..., 0]
                x = thetas + np.einsum("bij,bj->bi", Ps, lam @ AW)
                f = np.einsum("bi,bi->b", lam, rhs)
            else:
                x, f = thetas, np.zeros(count)
            ok = np.all(x @ A.T - c >= -tol, axis=1) & (f < best_f)
            best_f = np.where(ok, f, best_f)
            best_x = np.where(ok[:, None], x, best_x)
    return best_x


def hildreth(theta, P, phi_min, gamma_min, mask, sweeps):
    """Dual coordinate descent: lambda_i <- max(0, lambda_i - (Q lambda - b)_i / Q_ii), cyclically."""
    n = theta.shape[0]
    cons = mp.constraints(P, phi_min, gamma_min, mask)
    b = cons.c - mp.apply_A(theta, cons)
    m = n + 1

    def sweep(_, lam):
        for i in range(m):
            grad = ordered_sum(cons.Q[i] * lam) - b[i]
            diag = jnp.where(cons.enabled[i], cons.Q[i, i], 1.0)
            lam = lam.at[i].set(jnp.where(cons.enabled[i], jnp.maximum(0.0, lam[i] - grad / diag), 0.0))
        return lam

    lam = jax.lax.fori_loop(0, sweeps, sweep, jnp.zeros_like(b))
    return cons, lam


def hildreth_plain(theta, P, phi_min, gamma_min, mask, sweeps):
    cons, lam = hildreth(theta, P, phi_min, gamma_min, mask, sweeps)
    x = theta + mp.matvec(cons.Q[: theta.shape[0]], lam)
    return jnp.where(mask > 0, x, 0.0)


def hildreth_polished(theta, P, phi_min, gamma_min, mask, sweeps):
    cons, lam = hildreth(theta, P, phi_min, gamma_min, mask, sweeps)
    return mp.polish(theta, cons, lam > 0.0, mask)[0]


def active_set(theta, P, phi_min, gamma_min, mask, steps):
    return mp.solve_metric_projection(theta, P, phi_min, gamma_min, mask, max_steps=steps)[0]


def metric_error(x, ref, thetas, Ps):
    Pinv = np.linalg.inv(Ps)
    dx, dt = x - ref, thetas - ref
    num = np.einsum("bi,bij,bj->b", dx, Pinv, dx)
    den = np.einsum("bi,bij,bj->b", dt, Pinv, dt)
    return np.sqrt(np.abs(num) / den)


def run(p, count, repeats, rng):
    n = p + 3
    thetas, Ps, gammas = make_cases(rng, p, count)
    t0 = time.perf_counter()
    ref = reference(thetas, Ps, gammas)
    ref_seconds = time.perf_counter() - t0
    args = (
        jnp.asarray(thetas.T),
        jnp.asarray(np.moveaxis(Ps, 0, -1)),
        jnp.full(count, PHI_MIN),
        jnp.asarray(gammas),
        jnp.ones((n, count)),
    )
    methods = [(f"active-set {k}", active_set, k) for k in (n, 3 * n // 2, mp.STEPS_PER_ENTRY * n)]
    methods += [(f"dual-CD {s}", hildreth_plain, s) for s in (30, 300, 3000)]
    methods += [(f"dual-CD {s} + polish", hildreth_polished, s) for s in (30, 300)]
    rows = []
    for name, fn, k in methods:
        f = jax.jit(lambda *a, fn=fn, k=k: fn(*a, k))
        x = np.asarray(f(*args).block_until_ready()).T
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            f(*args).block_until_ready()
            times.append(time.perf_counter() - t0)
        err = metric_error(x, ref, thetas, Ps)
        rows.append(
            (
                p,
                name,
                float(np.max(err)),
                float(np.median(err)),
                int(np.sum(err > WRONG)),
                statistics.median(times) / count * 1e6,
            )
        )
    return rows, ref_seconds


def closed_loop(p_values, n_draws, n_steps, repeats):
    """The closed-loop table: ns per draw-step of each projection in ``run_sweep``, their ratio, compile times."""
    import _baselines as B
    import _common as C

    timer = C.CompileTimer()
    print(
        "| p | paper ns/draw-step | metric ns/draw-step | metric / paper (fastest) | metric / paper, CPU time "
        "| compile paper, metric (s) |"
    )
    print("|---|---|---|---|---|---|")
    for p in p_values:
        specs, compile_s, times, cpu = {}, {}, {}, {}
        for projection in ("paper", "metric"):
            spec = B.spec_dict(p, n_draws, n_steps)
            spec["regulator"]["projection"] = projection
            specs[projection] = jaxdelay.SweepSpec.from_dict(spec)
            with timer.measure() as compiled:
                jaxdelay.run_sweep(specs[projection], None, progress=False)
            compile_s[projection], times[projection], cpu[projection] = compiled["total_s"], [], []
        for _ in range(repeats):
            for projection, spec in specs.items():
                start, start_cpu = time.perf_counter(), time.process_time()
                jaxdelay.run_sweep(spec, None, progress=False)
                times[projection].append(time.perf_counter() - start)
                cpu[projection].append(time.process_time() - start_cpu)
        ns = {k: statistics.median(v) / (n_draws * n_steps) * 1e9 for k, v in times.items()}
        fastest = min(times["metric"]) / min(times["paper"])
        # This process's CPU seconds (every thread): less moved than wall time by other jobs on a shared machine.
        cpu_ratio = statistics.median(cpu["metric"]) / statistics.median(cpu["paper"])
        print(
            f"| {p} | {ns['paper']:.0f} | {ns['metric']:.0f} | {ns['metric'] / ns['paper']:.1f}x ({fastest:.1f}x) | "
            f"{cpu_ratio:.1f}x | {compile_s['paper']:.1f}, {compile_s['metric']:.1f} |",
            flush=True,
        )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--p", type=int, nargs="+", default=[2, 5, 10])
    parser.add_argument("--cases", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--closed-loop", action="store_true", help="the cost in run_sweep instead (issue 17)")
    parser.add_argument("--draws", type=int, default=2048, help="--closed-loop: draws per sweep")
    parser.add_argument("--steps", type=int, default=500, help="--closed-loop: steps per draw")
    args = parser.parse_args()
    if args.closed_loop:
        jaxdelay.use_cpu_devices(os.cpu_count())
        print(f"jax {jax.__version__}, {args.draws} draws x {args.steps} steps, median of {args.repeats} rounds")
        closed_loop(args.p, args.draws, args.steps, args.repeats)
        return
    rng = np.random.default_rng(args.seed)
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, {args.cases} cases per p, median of {args.repeats}")
    print()
    print(f"| p | method | max error | median error | wrong (> {WRONG:g}) | us / projection |")
    print("|---|---|---|---|---|---|")
    for p in args.p:
        rows, ref_seconds = run(p, args.cases, args.repeats, rng)
        for p_, name, emax, emed, wrong, us in rows:
            print(f"| {p_} | {name} | {emax:.1e} | {emed:.1e} | {wrong} | {us:.2f} |", flush=True)
    print()
    print("error: ||x - x_ref||_{P^-1} / ||t - x_ref||_{P^-1} against brute-force enumeration")


if __name__ == "__main__":
    main()
