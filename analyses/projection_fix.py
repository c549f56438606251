"""Projection in the P^-1 metric (issue 7): the paper's L against the metric projection, p = 1..12.

Plants inside Assumptions 1-3 (T = 0.1, a ~ U(-2, 2), b ~ U(0.1, 3), d ~ U{0..p}, sub-sample delay fraction
~ U(0, 1), x0 ~ U(-5, 5), phi_min = 0.5, gamma_min = 0.01, P0 = 5 I, 1000 steps), one sweep per projection
over a (p, d) grid (d <= p cells kept, so d is uniform given p), with the rounding-sensitivity re-runs on.
Reports per p the failure rate, settling-step and peak-ratio quantiles, draws where V (24) rose and
sensitive draws, all with Wilson intervals; the paper's 12 Section 4 cases under both; and the cost per
draw-step of each projection and RLS form, measured in the same process (median of repeats).
"""

from __future__ import annotations

import time

import numpy as np

import jaxdelay as jd

import _common as C

PROJECTIONS = ("paper", "metric")
P_VALUES = list(range(1, 13))
SENSITIVE_ABOVE = 100.0  # peak_ratio beyond which a draw is re-run (x0 (1 + 1e-12), other RLS form)


def spec(projection: str, replicates: int, n_steps: int, seed: int, p_values) -> dict:
    return {
        "seed": seed,
        "n_steps": n_steps,
        "T": C.T,
        "x0": {"uniform": [-5.0, 5.0]},
        "plant": {
            "a": {"uniform": [-2.0, 2.0]},
            "b": {"uniform": [0.1, 3.0]},
            "delay_fraction": {"uniform": [0.0, 1.0]},
        },
        "regulator": {**C.PAPER_REGULATOR, "projection": projection},
        "sensitivity": {"peak_ratio_above": SENSITIVE_ABOVE},
        "grid": {"replicates": replicates, "p": list(p_values), "d": list(range(max(p_values) + 1))},
    }


def per_p(results: jd.Results, p_values) -> list[dict]:
    c = results.columns
    rows = []
    for p in p_values:
        sel = (c["p"] == p) & (c["d"] <= p)
        ok = c["outcome"][sel] == C.CONVERGED
        settle = c["settle_step"][sel][ok]
        ratio = c["peak_ratio"][sel]
        rows.append(
            {
                "p": p,
                "n": int(sel.sum()),
                "failed": C.rate_of(~ok),
                "diverged": C.rate_of(c["outcome"][sel] >= jd.OUTCOMES.index("diverged")),
                "settle_q50_q90": C.quantiles(settle),
                "peak_ratio_q50_q90_q99": C.quantiles(ratio, (0.5, 0.9, 0.99)),
                "V_rose": C.rate_of(c["n_lyapunov_increase"][sel] > 0),
                "sensitive": C.rate_of(c["sensitive"][sel]),
                "checked": int(c["sensitivity_checked"][sel].sum()),
            }
        )
    return rows


def paper_cases(quick: bool) -> dict:
    """The 12 Section 4 cases, 400 steps: |x_399| and the 1e-8 |x0| settling step under each projection (a
    quick run: the six p = 5 cases, since each bound compiles its own metric-projection kernel)."""
    out = {}
    bounds = ((5, np.arange(0, 6)),) if quick else ((5, np.arange(0, 6)), (10, np.arange(5, 11)))
    for projection in PROJECTIONS:
        rows = []
        for p, ds in bounds:
            config = jd.RegulatorConfig(p, jd.paper.PHI_MIN, jd.paper.GAMMA_MIN, projection=projection)
            traj = jd.simulate(jd.paper.plant(ds), config, jd.paper.X0, 400, fields=("x", "projected"))
            for i, d in enumerate(ds):
                above = np.flatnonzero(np.abs(traj.x[i]) > 1e-8 * jd.paper.X0)
                rows.append(
                    {
                        "p": p,
                        "d": int(d),
                        "final_abs_x": float(abs(traj.x[i, -1])),
                        "settle_1e-8": int(above[-1] + 1) if above.size else 0,
                        "peak_abs_x": float(np.abs(traj.x[i]).max()),
                        "n_projected": int(traj.projected[i].sum()),
                    }
                )
        out[projection] = rows
    return out


def cost(n_draws: int, n_steps: int, repeats: int, p: int) -> dict:
    """Seconds per draw-step of each (projection, rls) at bound p around the issue's plants: the median of
    ``repeats`` timed sweeps after one warm-up (compilation) each, all in this process."""
    out = {}
    for projection in PROJECTIONS:
        for rls in ("covariance", "ud"):
            s = spec(projection, 1, n_steps, 1, [p])
            s = {
                **s,
                "grid": None,
                "n_draws": n_draws,
                "sensitivity": None,
                "plant": {**s["plant"], "d": {"integers": [0, p]}},
                "regulator": {**s["regulator"], "p": p, "rls": rls},
            }
            s = {k: v for k, v in s.items() if v is not None}
            sweep_spec = jd.SweepSpec.from_dict(s)
            jd.run_sweep(sweep_spec, progress=False)
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                jd.run_sweep(sweep_spec, progress=False)
                times.append(time.perf_counter() - start)
            out[f"{projection}/{rls}"] = float(np.median(times)) / (n_draws * n_steps)
    return out


def figure(rows: dict, n_steps: int):
    fig = C.Figure(figsize=(12, 4.2))
    axes = fig.subplots(1, 3)
    for projection, colour in zip(PROJECTIONS, ("tab:red", "tab:blue"), strict=True):
        r = rows[projection]
        p = np.array([row["p"] for row in r])
        shift = -0.12 if projection == "paper" else 0.12
        for ax, key in ((axes[0], "failed"), (axes[2], "sensitive")):
            rate = np.array([row[key]["rate"] for row in r])
            err = np.array([[row[key]["rate"] - row[key]["low"], row[key]["high"] - row[key]["rate"]] for row in r]).T
            ax.errorbar(
                p + shift, 100 * rate, yerr=100 * err, fmt="o-", color=colour, capsize=2, label=f"{projection} L"
            )
        q90 = np.array([row["peak_ratio_q50_q90_q99"][1] for row in r])
        q50 = np.array([row["peak_ratio_q50_q90_q99"][0] for row in r])
        axes[1].semilogy(p, q90, "o-", color=colour, label=f"{projection} L, 90th pct")
        axes[1].semilogy(p, q50, "s--", color=colour, alpha=0.6, label=f"{projection} L, median")
    axes[0].set(xlabel="delay bound p", ylabel="failed (%), Wilson 95%", title="failure rate (not converged)")
    axes[1].set(xlabel="delay bound p", ylabel="peak |x| / |x0|", title="peak ratio")
    axes[2].set(
        xlabel="delay bound p",
        ylabel="sensitive draws (%), Wilson 95%",
        title=f"rounding-sensitive (peak ratio > {SENSITIVE_ABOVE:g} re-run)",
    )
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(
        "Paper's L (19)-(22) vs projection in the P^-1 metric; a ~ U(-2,2), b ~ U(0.1,3), d ~ U{0..p}, "
        f"{n_steps} steps",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def main(argv=None) -> int:
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("projection_fix", args)
    # The full run fits the 10-minute budget of an analysis script: the metric projection costs about 10x the
    # paper's L per draw-step at p = 10-12 (the cost table below), and the (p, d) grid spends 42 % of its draws
    # on d > p cells, which are not reported.
    replicates, n_steps, p_values = (4, 200, [1, 3]) if args.quick else (60, 1000, P_VALUES)
    rows, seconds = {}, {}
    for projection in PROJECTIONS:
        start = time.perf_counter()
        results = C.sweep(spec(projection, replicates, n_steps, args.seed, p_values))
        seconds[projection] = time.perf_counter() - start
        rows[projection] = per_p(results, p_values)
    run.report("sweep_seconds", seconds)
    for projection in PROJECTIONS:
        print(f"  {projection} L: p, n, failed, settle q50/q90, peak ratio q50/q90/q99, V rose, sensitive (checked)")
        for r in rows[projection]:
            print(
                f"    {r['p']:2d} {r['n']:5d}  {C.fmt_rate(r['failed'])}  {r['settle_q50_q90']}  "
                f"{[f'{v:.3g}' for v in r['peak_ratio_q50_q90_q99']]}  {C.fmt_rate(r['V_rose'])}  "
                f"{C.fmt_rate(r['sensitive'])} ({r['checked']})"
            )
    run.report("per_p", rows, text="table above")
    run.figure(figure(rows, n_steps), "projection_fix.png")
    cases = paper_cases(args.quick)
    worst = {proj: max(r["final_abs_x"] for r in rows_) for proj, rows_ in cases.items()}
    run.report("paper_cases_worst_final_abs_x", worst)
    run.report(
        "paper_cases",
        cases,
        text="; ".join(f"{proj}: settle(1e-8) {[r['settle_1e-8'] for r in rs]}" for proj, rs in cases.items()),
    )
    # A quick run times the quick sweeps' own shape (32 draws, 200 steps, p = 3), so it runs kernels that are
    # already compiled instead of compiling four more.
    per_step = cost(*((32, n_steps, 1, max(p_values)) if args.quick else (512, 600, 3, 10)))
    run.report("seconds_per_draw_step", per_step, text=", ".join(f"{k} {v:.3g}" for k, v in per_step.items()))
    run.report(
        "cost_ratio",
        {
            "metric/paper": per_step["metric/covariance"] / per_step["paper/covariance"],
            "ud/covariance": per_step["paper/ud"] / per_step["paper/covariance"],
            "metric+ud/paper": per_step["metric/ud"] / per_step["paper/covariance"],
        },
    )
    run.finish()
    return 0


if __name__ == "__main__":
    C.main_guard(main)
