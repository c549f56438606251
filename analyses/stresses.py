"""What noise, saturation, drift and a changing delay cost: degradation curves of the paper's regulator.

Each stress is a grid axis of one sweep (spec ``[stress]`` / ``[grid]``), run under the paper's regulator and
the oracle (the same draws). Plants around the paper's example (a ~ U[0, 1), b ~ U[5, 25), delay fraction
~ U[0, 1), x0 ~ U[-5, 5), T = 0.1), p = 5, d ~ {0..5}. Noise is additive on the x the controller sees
(the metrics measure the true x, so with noise "converged" needs |x| <= 1e-3 |x0| despite it); u_max
clips the applied input; drift is da/dt of a(t) = a + drift t (phi, gamma re-sampled each step); the delay
change sets d = 3 -> d_after at step 200 (d_after > p = 5 breaks Assumption 1). Per level: failure rate
(not converged) with its Wilson 95% interval and the median settling step of the converged draws with a
distribution-free 95% interval.

    python analyses/stresses.py [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from mismatch_heatmap import median_interval

import _common as C

FULL = dict(replicates=300, n_steps=600)
QUICK = dict(replicates=20, n_steps=300)
P = 5
STRESSES = {
    "noise_std": [0.0, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1],
    "u_max": [0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0],
    "drift": [-1.0, -0.3, -0.1, 0.0, 0.1, 0.3, 1.0],
    "d_after": [0, 1, 2, 3, 4, 5, 6, 7, 8],
}
CONTROLLERS = ("paper", "oracle")
#: Axis labels with units (x and u are the plant's own units; t in seconds, T = 0.1 s).
LABELS = {
    "noise_std": "noise_std\n(std of the noise on x, units of x)",
    "u_max": "u_max\n(|u| <= u_max, units of u)",
    "drift": "drift\n(a(t) = a + drift t, 1/s^2)",
    "d_after": "d_after\n(delay from step 200 on; d = 3 before)",
}


def spec(seed: int, size: dict, name: str, controller: str) -> dict:
    regulator = {**C.PAPER_REGULATOR, "p": P}
    plant = {**C.AROUND_PAPER}
    stress = {}
    if name == "d_after":
        plant["d"] = 3
        stress["delay_change_step"] = 200 if size is FULL else 100
        grid = {"replicates": size["replicates"], "d_after": STRESSES[name]}
    else:
        plant["d"] = {"integers": [0, P]}
        grid = {"replicates": size["replicates"], name: STRESSES[name]}
    return {
        "seed": seed,
        "n_steps": size["n_steps"],
        "T": C.T,
        "x0": C.X0_AROUND_PAPER,
        "plant": plant,
        "regulator": regulator,
        "grid": grid,
        "controller": controller,
        "stress": stress or None,
    }


def curve(results, name: str) -> list[dict]:
    c = results.columns
    ok = C.converged(results)
    rows = []
    for level in STRESSES[name]:
        here = c[name] == level
        settle = c["settle_step"][ok & here]
        lo, hi = median_interval(settle)
        rows.append(
            {
                "level": level,
                "failure": C.rate_of(~ok[here]),
                "settle_median": C.quantiles(settle)[0],
                "settle_median_ci": [lo, hi],
                "assumption_broken": float(np.mean(c["assumption_broken"][here])),
            }
        )
    return rows


def figure(curves: dict) -> Figure:
    fig = Figure(figsize=(14, 6.5))
    axes = fig.subplots(2, len(STRESSES))
    for j, name in enumerate(STRESSES):
        for controller in CONTROLLERS:
            rows = curves[(name, controller)]
            x = np.arange(len(rows))
            f = np.array([[r["failure"]["rate"], r["failure"]["low"], r["failure"]["high"]] for r in rows])
            axes[0, j].errorbar(
                x, 100 * f[:, 0], yerr=100 * np.abs(f[:, 1:].T - f[:, 0]), fmt="o-", capsize=3, label=controller
            )
            med = np.array([np.nan if r["settle_median"] is None else r["settle_median"] for r in rows])
            ci = np.array([[np.nan if v is None else v for v in r["settle_median_ci"]] for r in rows])
            axes[1, j].errorbar(x, med, yerr=np.abs(ci.T - med), fmt="o-", capsize=3, label=controller)
        for ax in axes[:, j]:
            ax.set_xticks(np.arange(len(STRESSES[name])), [f"{v:g}" for v in STRESSES[name]], rotation=45, fontsize=8)
            ax.set_xlabel(LABELS[name], fontsize=9)
        axes[0, j].set_ylabel("failure rate, % (Wilson 95%)")
        axes[1, j].set_ylabel("median settling step (95% CI)")
        axes[1, j].set_yscale("log")
        axes[0, j].legend(fontsize=8)
    fig.suptitle(
        "Stresses around the paper's example (p = 5, d ~ U{0..5}): the paper's regulator against the oracle, "
        "same draws",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def main(argv=None):
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("stresses", args)
    size = QUICK if args.quick else FULL
    curves = {}
    for name in STRESSES:
        for controller in CONTROLLERS:
            rows = curves[(name, controller)] = curve(C.sweep(spec(args.seed, size, name, controller)), name)
            run.report(
                f"{name} {controller}",
                [
                    {
                        "level": r["level"],
                        "failure": r["failure"]["rate"],
                        "failure_ci": [r["failure"]["low"], r["failure"]["high"]],
                        "settle_median": r["settle_median"],
                        "settle_median_ci": r["settle_median_ci"],
                    }
                    for r in rows
                ],
            )
    run.figure(figure(curves), "stresses_degradation.png")
    run.finish()


if __name__ == "__main__":
    C.main_guard(main)
