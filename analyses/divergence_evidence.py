"""Divergence that is real: each published refutation of Theorem 1, continued past the bound in exact arithmetic.

A sweep calls a draw diverged when |x| passes 1e12. Theorem 1 is asymptotic, so that is a practical failure,
not yet a refutation: a run can pass the bound and come back, and one that overflows float64 says nothing of
how the exact loop goes on. For every divergence the analyses publish as a refutation this script says which
of three it is:

* **returned**: the exact run comes back within the settling band (1e-3 |x0|) and keeps falling ("exceeded
  the bound, then converged");
* **grows**: the exact run has a sustained positive growth rate of log10 |x| over the second half of the
  steps checked, never falling back (``jaxdelay.loop.divergence.classify``);
* **undecided**: neither, over the steps on which the exact run is known.

The cases: the five pinned Theorem 1 counterexamples (``tests/test_properties.py``, at the package defaults
they need), the shrunk counterexample of ``jaxdelay falsify`` at the paper-consistent settings
(``figures/falsify_paper_settings_diverged.txt``), and a sample of region A of ``failure_regions.py`` (p = 5,
a T in [1.5, 2.5), d <= p): the first ``draws_A`` diverged draws of a sweep of that region.

Each case is run three ways (``jaxdelay.loop.divergence``): the kernel's own float64 run on past the bound
(the sweep's ``after_bound`` column, ``[metrics] after_bound = true``); the float64 loop rescaled by powers of
two (exact: the loop is homogeneous in x, u and P^-1/2 together), which is float64 with an unbounded exponent;
and the exact run, mpmath on a precision ladder (50, 100, ..., 1600 digits; region A to 400) until two
successive precisions agree to 0.01 decades of |x| on every step, or on as many steps as they do. Only the
exact run is classified.

    python analyses/divergence_evidence.py [--quick] [--out DIR]

Writes ``divergence_evidence.json``, ``divergence_evidence.md`` (the table) and ``divergence_evidence.png``.
"""

from __future__ import annotations

import math
import time

import numpy as np
from lyapunov import PINNED  # the Theorem 1 counterexamples of tests/test_properties.py
from matplotlib.figure import Figure

import jaxdelay as jd
from jaxdelay.loop import divergence
from jaxdelay.loop.metrics import AFTER_BOUND

import _common as C

#: The shrunk counterexample of `jaxdelay falsify analyses/falsify_paper_settings.toml` (Reproduce, analyses
#: README): continuous plant (a, b, tau), p, x0 at the paper-consistent phi_min = 0.05.
FALSIFY_MINIMAL = {"a": 0.9, "b": 6.0, "tau": 0.97, "p": 9, "x0": 2.0, "phi_min": 0.05}
#: Region A of failure_regions.py, inside Assumptions 1-3: p = 5, a T in [1.5, 2.5), d <= p.
REGION_A = {"a": {"uniform": [15.0, 25.0]}, "b": {"uniform": [5.0, 25.0]}, "tau": {"uniform": [0.0, 0.6]}}
P_A = 5


def config(quick: bool) -> dict:
    """``min_steps``: the fewest exact steps on which a run may be called ``grows`` (``classify``); ``digits``: the
    precision ladder of the pinned and falsify cases, ``digits_A`` that of region A (40 draws: the cost)."""
    if quick:
        return dict(
            pinned=list(PINNED)[:2],
            pinned_steps=120,
            falsify=False,
            draws_A=2,
            sweep_A=64,
            steps_A=80,
            min_steps=40,
            digits=(50, 100),
            digits_A=(50, 100),
        )
    return dict(
        pinned=list(PINNED),
        pinned_steps=2000,
        falsify=True,
        draws_A=40,
        sweep_A=512,
        steps_A=800,
        min_steps=400,
        digits=(50, 100, 200, 400, 800, 1600),
        digits_A=(50, 100, 200, 400),
    )


def kernel_after_bound(plant: dict, p: int, x0: float, phi_min: float, P0: float, n_steps: int) -> dict:
    """The sweep kernel's own run of one draw, its float64 loop run on past the bound (``after_bound``)."""
    spec = {
        "seed": 0,
        "n_draws": 1,
        "n_steps": n_steps,
        "T": C.T,
        "x0": x0,
        "plant": plant,
        "regulator": {**C.PAPER_REGULATOR, "p": p, "phi_min": phi_min, "P0": P0},
        "metrics": {"settle_tol": C.SETTLE_TOL, "divergence_bound": C.DIVERGENCE_BOUND, "after_bound": True},
    }
    c = C.sweep(spec).columns
    return {k: c[k][0] for k in ("outcome", "diverge_step", "after_bound", "overflow_step")}


def evidence(name: str, draw: dict, n_steps: int, kernel: dict, min_steps: int, digits) -> dict:
    """One case: the rescaled float64 run, the exact run (precision ladder) and the exact run's class."""
    args = (draw["phi"], draw["gamma1"], draw["gamma2"], draw["d"], draw["p"], draw["x0"], n_steps)
    settings = dict(phi_min=draw["phi_min"], gamma_min=jd.paper.GAMMA_MIN, P0=draw["P0"])
    settle_level = math.log10(C.SETTLE_TOL * abs(draw["x0"]))
    fast = divergence.continue_runs(*args, dtype="float64", **settings)["log10_abs_x"][0]
    start = time.perf_counter()
    exact = divergence.resolve(*args, **settings, digits=digits)
    seconds = time.perf_counter() - start
    y = exact["log10_abs_x"]
    known = y[: exact["agreed_steps"]]
    cls, rate = divergence.classify(known, settle_level, min_steps=min_steps)
    fast_known = fast[np.isfinite(fast) | (fast == -np.inf)]
    fast_cls, fast_rate = divergence.classify(fast_known, settle_level, min_steps=min_steps)
    finite = np.isfinite(known)
    bound_step = np.flatnonzero(known > math.log10(C.DIVERGENCE_BOUND))
    row = {
        "case": name,
        **{k: draw[k] for k in ("phi", "gamma1", "gamma2", "d", "p", "x0", "phi_min", "P0")},
        "n_steps": n_steps,
        "kernel_outcome": jd.OUTCOMES[int(kernel["outcome"])],
        "kernel_diverge_step": int(kernel["diverge_step"]),
        "kernel_after_bound": AFTER_BOUND[int(kernel["after_bound"])],
        "kernel_overflow_step": int(kernel["overflow_step"]),
        "float64_rescaled_class": fast_cls,
        "float64_rescaled_rate": fast_rate,
        "float64_agrees_with_exact_steps": divergence.agreed_steps(fast, y, 0.01),
        "exact_digits": exact["digits"],
        "exact_checked_against_digits": exact["checked_against"],
        "exact_agreed_steps": exact["agreed_steps"],
        "exact_seconds": round(seconds, 1),
        "exact_first_step_past_bound": int(bound_step[0]) if bound_step.size else -1,
        "exact_peak_log10_abs_x": float(np.max(known[finite])) if finite.any() else None,
        "exact_peak_step": int(np.argmax(np.where(finite, known, -np.inf))) if finite.any() else -1,
        "exact_last_log10_abs_x": float(known[-1]) if known.size else None,
        "exact_class": cls,
        "exact_rate_decades_per_step": rate,
        "exact_log10_abs_x": y,
    }
    print(
        f"  {name}: kernel {row['kernel_outcome']} at {row['kernel_diverge_step']}, then "
        f"{row['kernel_after_bound']}; float64 rescaled {fast_cls} (agrees with exact on "
        f"{row['float64_agrees_with_exact_steps']} steps); exact ({exact['digits']} vs {exact['checked_against']} "
        f"digits, agree on {exact['agreed_steps']} of {n_steps} steps, {seconds:.0f} s): {cls}, peak "
        f"1e{row['exact_peak_log10_abs_x']:.0f}, last 1e{row['exact_last_log10_abs_x']:.0f}, "
        f"rate {rate:+.3f} decades/step",
        flush=True,
    )
    return row


def pinned_cases(names, n_steps: int, min_steps: int, digits) -> list[dict]:
    rows = []
    for name in names:
        (phi, g1, g2, d), p, x0, P0 = PINNED[name]
        draw = dict(phi=phi, gamma1=g1, gamma2=g2, d=d, p=p, x0=x0, phi_min=jd.paper.PHI_MIN, P0=P0)
        plant = {"phi": phi, "gamma1": g1, "gamma2": g2, "d": d}
        kernel = kernel_after_bound(plant, p, x0, jd.paper.PHI_MIN, P0, n_steps)
        rows.append(evidence(name, draw, n_steps, kernel, min_steps, digits))
    return rows


def falsify_case(n_steps: int, min_steps: int, digits) -> dict:
    f = FALSIFY_MINIMAL
    plant = jd.discretize(f["a"], f["b"], f["tau"], C.T)
    draw = dict(
        phi=float(plant.phi),
        gamma1=float(plant.gamma1),
        gamma2=float(plant.gamma2),
        d=int(plant.d),
        p=f["p"],
        x0=f["x0"],
        phi_min=f["phi_min"],
        P0=jd.paper.P0,
    )
    kernel = kernel_after_bound(
        {k: f[k] for k in ("a", "b", "tau")}, f["p"], f["x0"], f["phi_min"], jd.paper.P0, n_steps
    )
    return evidence("falsify-minimal (a = 0.9, b = 6, d = p = 9)", draw, n_steps, kernel, min_steps, digits)


def region_A(run, cfg: dict, seed: int) -> list[dict]:
    """The first ``draws_A`` diverged draws of a sweep of region A, and the kernel's after-bound census of
    every diverged draw of that sweep."""
    spec = {
        "seed": seed,
        "n_draws": cfg["sweep_A"],
        "n_steps": cfg["steps_A"],
        "T": C.T,
        "x0": C.X0_AROUND_PAPER,
        "plant": REGION_A,
        "regulator": {**C.PAPER_REGULATOR, "p": P_A},
        "metrics": {"settle_tol": C.SETTLE_TOL, "divergence_bound": C.DIVERGENCE_BOUND, "after_bound": True},
    }
    c = C.sweep(spec).columns
    failed = c["outcome"] >= jd.OUTCOMES.index("diverged")
    census = {name: int(np.sum(failed & (c["after_bound"] == i))) for i, name in enumerate(AFTER_BOUND)}
    first80 = np.flatnonzero(failed)[:80]
    census80 = {name: int(np.sum(c["after_bound"][first80] == i)) for i, name in enumerate(AFTER_BOUND)}
    run.report(
        "A_kernel_after_bound",
        {
            "draws": len(c["outcome"]),
            "diverged": int(failed.sum()),
            "after_bound_of_diverged": census,
            "first_80_diverged": census80,
        },
    )
    rows = []
    for j in np.flatnonzero(failed)[: cfg["draws_A"]]:
        draw = {k: c[k][j].item() for k in ("phi", "gamma1", "gamma2", "d", "x0")}
        draw.update(p=P_A, phi_min=jd.paper.PHI_MIN, P0=jd.paper.P0)
        kernel = {k: c[k][j] for k in ("outcome", "diverge_step", "after_bound", "overflow_step")}
        rows.append(evidence(f"region-A-draw-{j}", draw, cfg["steps_A"], kernel, cfg["min_steps"], cfg["digits_A"]))
    return rows


def counts(rows: list[dict], key: str, classes) -> dict:
    return {name: sum(r[key] == name for r in rows) for name in classes}


def markdown(groups: dict) -> str:
    head = (
        "| case | kernel (float64, bound 1e12) | kernel run on past the bound | float64 rescaled | exact: digits, "
        "steps known | exact: peak / last \\|x\\| | exact: rate (decades/step, 2nd half) | exact class |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- |\n"
    )
    lines = []
    for rows in groups.values():
        for r in rows:
            lines.append(
                f"| {r['case']} | {r['kernel_outcome']} at step {r['kernel_diverge_step']} | {r['kernel_after_bound']}"
                f" | {r['float64_rescaled_class']} (= exact on {r['float64_agrees_with_exact_steps']} steps) | "
                f"{r['exact_digits']} vs {r['exact_checked_against_digits']}, {r['exact_agreed_steps']} of "
                f"{r['n_steps']} | 1e{r['exact_peak_log10_abs_x']:.0f} / 1e{r['exact_last_log10_abs_x']:.0f} | "
                f"{r['exact_rate_decades_per_step']:+.3f} | **{r['exact_class']}** |"
            )
    return head + "\n".join(lines) + "\n"


def figure(groups: dict) -> Figure:
    fig = Figure(figsize=(12, 4.6))
    axes = fig.subplots(1, len(groups))
    fig.subplots_adjust(bottom=0.22, wspace=0.3)
    colour = {"returned": "tab:green", "grows": "tab:red", "undecided": "tab:gray"}
    for ax, (title, rows) in zip(np.atleast_1d(axes), groups.items(), strict=True):
        for r in rows:
            y = np.asarray(r["exact_log10_abs_x"][: r["exact_agreed_steps"]], float)
            ax.plot(y, color=colour[r["exact_class"]], lw=0.8, alpha=0.8)
        ax.axhline(math.log10(C.DIVERGENCE_BOUND), color="k", ls="--", lw=0.8)
        ax.set_title(f"{title} ({len(rows)})", fontsize=10)
        ax.set_xlabel("step k")
    np.atleast_1d(axes)[0].set_ylabel("log10 |x_k|, exact run, steps known")
    handles = [ax.plot([], [], color=c, label=n)[0] for n, c in colour.items()]
    fig.legend(handles=handles, loc="lower center", fontsize=9, ncol=3, frameon=False)
    fig.suptitle("Published divergences continued in exact arithmetic (dashed: the divergence bound 1e12)")
    return fig


def main(argv=None) -> int:
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("divergence_evidence", args)
    cfg = config(args.quick)
    run.report("setup", {**cfg, "settle_tol": C.SETTLE_TOL, "divergence_bound": C.DIVERGENCE_BOUND})
    groups = {
        "pinned counterexamples": pinned_cases(cfg["pinned"], cfg["pinned_steps"], cfg["min_steps"], cfg["digits"])
    }
    if cfg["falsify"]:
        groups["falsify, paper settings"] = [falsify_case(2000, cfg["min_steps"], cfg["digits"])]
    groups["region A sample"] = region_A(run, cfg, args.seed)
    for key, rows in groups.items():
        run.report(f"{key}: exact class", counts(rows, "exact_class", divergence.GROWTH_CLASSES))
        run.report(f"{key}: kernel after bound", counts(rows, "kernel_after_bound", AFTER_BOUND))
    # The trajectories go into the figure only: 2000 steps of each case would make the JSON megabytes.
    plain = {
        key: [{k: v for k, v in r.items() if k != "exact_log10_abs_x"} for r in rows] for key, rows in groups.items()
    }
    run.report("cases", plain, text=f"{sum(map(len, groups.values()))} cases (above)")
    table = markdown(groups)
    (run.out / "divergence_evidence.md").write_text(
        f"<!-- {run.command}: the table of analyses/README.md, section 9 -->\n\n{table}"
    )
    print(table)
    run.figure(figure(groups), "divergence_evidence.png")
    run.finish()
    return 0


if __name__ == "__main__":
    C.main_guard(main)
