"""What noise, saturation, drift and a changing delay cost: degradation curves of the paper's regulator.

Each stress is a grid axis of one sweep (spec ``[stress]`` / ``[grid]``), run under the paper's regulator and
the oracle (the same draws). Plants around the paper's example (a ~ U[0, 1), b ~ U[5, 25), delay fraction
~ U[0, 1), x0 ~ U[-5, 5), T = 0.1), p = 5, d ~ {0..5}. Noise is additive on the x the controller sees
(the metrics measure the true x, so with noise "converged" needs |x| <= 1e-3 |x0| despite it); u_max
clips the applied input; drift is da/dt of a(t) = a + drift t (phi, gamma re-sampled each step); the delay
change sets d = 3 -> d_after at step 200 (d_after > p = 5 breaks Assumption 1). Per level: failure rate
(not converged) with its Wilson 95% interval and the median settling step of the converged draws with a
distribution-free 95% interval.

Where the stresses bite (the curves above score them by the 1e-3 |x0| tolerance, which under noise
measures the noise floor and, for a delay change at step 200, mostly settled draws):

* delay change during the transient: d = 3 -> d_after at several change steps (5, 10, 20, 50, 200),
  one grid of change step x d_after;
* noise scored by RMS |x| over the second half of the horizon (after the transient), relative to the
  noise std (the closed loop's noise gain), from ``jd.simulate`` with the noise level per draw;
* drift over longer horizons: 60 s and 300 s for small drifts of a.

    python analyses/stresses.py [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from mismatch_heatmap import median_interval

import jaxdelay as jd

import _common as C

FULL = dict(replicates=300, n_steps=600, change_replicates=200, noise_draws=300, long_steps=3000)
QUICK = dict(replicates=20, n_steps=300, change_replicates=8, noise_draws=16, long_steps=300)
CHANGE_STEPS = [5, 10, 20, 50, 200]
D_AFTER = [0, 1, 3, 5, 6, 8]
NOISE_LEVELS = [1e-5, 1e-4, 1e-3, 1e-2, 1e-1]
LONG_DRIFTS = [-0.1, -0.01, 0.0, 0.003, 0.01, 0.03]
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


def base_spec(seed: int, n_steps: int, controller: str) -> dict:
    return {
        "seed": seed,
        "n_steps": n_steps,
        "T": C.T,
        "x0": C.X0_AROUND_PAPER,
        "plant": {**C.AROUND_PAPER, "d": {"integers": [0, P]}},
        "regulator": {**C.PAPER_REGULATOR, "p": P},
        "controller": controller,
    }


def delay_change_in_transient(run, seed: int, size: dict, controllers) -> dict:
    """d = 3 -> d_after at each change step: failure rate (Wilson) per (change step, d_after)."""
    out = {}
    for controller in controllers:
        spec = base_spec(seed + 1, size["n_steps"], controller)
        spec["plant"]["d"] = 3
        spec["grid"] = {
            "replicates": size["change_replicates"],
            "delay_change_step": CHANGE_STEPS,
            "d_after": D_AFTER,
        }
        c = C.sweep(spec).columns
        fail = ~(c["outcome"] == C.CONVERGED)
        out[controller] = {
            f"change at {k}, d_after = {d}": C.rate_of(fail[(c["delay_change_step"] == k) & (c["d_after"] == d)])
            for k in CHANGE_STEPS
            for d in D_AFTER
        }
    run.report("delay_change_transient", out, text="(figure stresses_where_they_bite.png)")
    return out


def noise_rms(run, seed: int, size: dict, controllers) -> dict:
    """RMS of the true x over the second half of the horizon, over the noise std, per level and controller."""
    rng = np.random.default_rng(seed + 2)
    n = size["noise_draws"]
    a, b, frac = rng.uniform(0, 1, n), rng.uniform(5, 25, n), rng.uniform(0, 1, n)
    d, x0 = rng.integers(0, P + 1, n), rng.uniform(-5, 5, n)
    levels = np.repeat(NOISE_LEVELS, n)
    tile = lambda v: np.tile(v, len(NOISE_LEVELS))  # noqa: E731
    plant = jd.discretize(tile(a), tile(b), tile((d + frac) * C.T), C.T)
    config = jd.RegulatorConfig(p=P, phi_min=jd.paper.PHI_MIN, gamma_min=jd.paper.GAMMA_MIN, P0=jd.paper.P0)
    out = {}
    for controller in controllers:
        gain = np.empty(levels.size)
        for start in range(0, levels.size, 512):
            sl = slice(start, start + 512)
            part = jd.DiscretePlant(*(np.asarray(f)[sl] for f in plant))
            x = jd.simulate(
                part,
                config,
                tile(x0)[sl],
                size["n_steps"],
                controller=controller,
                noise_std=levels[sl],
                noise_seed=seed,
            ).x
            with np.errstate(all="ignore"):
                rms = np.sqrt(np.mean(x[:, size["n_steps"] // 2 :] ** 2, axis=-1))
            gain[sl] = np.where(np.isfinite(rms), rms / levels[sl], np.inf)
        rows = []
        for level in NOISE_LEVELS:
            g = gain[levels == level]
            finite = g[np.isfinite(g) & (g < 1e6)]
            rows.append(
                {
                    "noise_std": level,
                    "rms_over_std_median": C.quantiles(finite)[0],
                    "rms_over_std_p90": C.quantiles(finite)[1],
                    "blown_up": C.rate_of(~(np.isfinite(g) & (g < 1e6))),
                }
            )
        out[controller] = rows
    run.report("noise_rms_after_transient", out)
    return out


def long_drift(run, seed: int, size: dict, controllers) -> dict:
    """Failure rate and final |x| / |x0| under small drifts, at the usual and a five-times longer horizon."""
    out = {}
    for controller in controllers:
        for n_steps in sorted({size["n_steps"], size["long_steps"]}):
            spec = base_spec(seed + 3, n_steps, controller)
            spec["grid"] = {"replicates": size["replicates"], "drift": LONG_DRIFTS}
            c = C.sweep(spec).columns
            rows = []
            for level in LONG_DRIFTS:
                here = c["drift"] == level
                ratio = c["final_abs_x"][here] / np.abs(c["x0"][here])
                rows.append(
                    {
                        "drift": level,
                        "failure": C.rate_of(c["outcome"][here] != C.CONVERGED),
                        "final_ratio_median": C.quantiles(ratio)[0],
                    }
                )
            out[f"{controller}, {n_steps * C.T:g} s"] = rows
    run.report("drift_long_horizon", out)
    return out


def bite_figure(change: dict, noise: dict, drift: dict) -> Figure:
    fig = Figure(figsize=(14, 4.8), layout="constrained")
    left, mid, right = fig.subplots(1, 3)
    for k, marker in zip(CHANGE_STEPS, "os^vD", strict=True):
        f = np.array(
            [[change["paper"][f"change at {k}, d_after = {d}"][q] for q in ("rate", "low", "high")] for d in D_AFTER]
        )
        left.errorbar(
            D_AFTER,
            100 * f[:, 0],
            yerr=100 * np.abs(f[:, 1:].T - f[:, 0]),
            fmt=marker + "-",
            capsize=2,
            label=f"change at step {k}",
        )
    left.axvline(P + 0.5, color="#e8175d", ls="--", lw=1, label="d_after > p: Assumption 1 broken")
    left.set_xlabel("d_after (delay after the change; d = 3 before)")
    left.set_ylabel("failure rate, % (Wilson 95%), paper's regulator")
    left.legend(fontsize=7)
    for controller, ls in zip(noise, ("-", "--"), strict=False):
        med = [r["rms_over_std_median"] for r in noise[controller]]
        p90 = [r["rms_over_std_p90"] for r in noise[controller]]
        mid.plot(NOISE_LEVELS, med, "o" + ls, label=f"{controller}: median")
        mid.plot(NOISE_LEVELS, p90, "s" + ls, alpha=0.6, label=f"{controller}: 90th percentile")
    mid.set_xscale("log")
    mid.set_yscale("log")
    mid.set_xlabel("noise std on the measured x")
    mid.set_ylabel("RMS |x| after the transient / noise std")
    mid.legend(fontsize=7)
    for key, rows in drift.items():
        right.plot(np.arange(len(rows)), [100 * r["failure"]["rate"] for r in rows], "o-", label=key)
    right.set_xticks(np.arange(len(LONG_DRIFTS)), [f"{v:g}" for v in LONG_DRIFTS])
    right.set_xlabel("drift of a (1/s^2)")
    right.set_ylabel("failure rate, %")
    right.legend(fontsize=7)
    for ax in (left, mid, right):
        ax.grid(alpha=0.3)
    fig.suptitle(
        "Stresses where they bite: delay change during the transient, noise as RMS after it, drift over "
        "longer horizons (p = 5, plants around the paper's example)",
        fontsize=10,
    )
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
    # A quick run measures these for the paper's regulator only (each sweep compiles its own kernel).
    controllers = CONTROLLERS[:1] if args.quick else CONTROLLERS
    change = delay_change_in_transient(run, args.seed, size, controllers)
    noise = noise_rms(run, args.seed, size, controllers)
    drift = long_drift(run, args.seed, size, controllers)
    run.figure(bite_figure(change, noise, drift), "stresses_where_they_bite.png")
    run.finish()


if __name__ == "__main__":
    C.main_guard(main)
