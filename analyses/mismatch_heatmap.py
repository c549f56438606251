"""Settling time and failure rate over the (p, d) plane, and against the mismatch p - d.

One sweep (``jd.run_sweep``) on a grid p = 1..12 x d = 0..12: every cell gets its own random plants around
the paper's example (a ~ U[0, 1), b ~ U[5, 25), sub-sample delay fraction ~ U[0, 1), x0 ~ U[-5, 5), T = 0.1)
and the paper's regulator settings. Per cell: median and 90th-percentile settling step of the converged
draws (settled = |x_j| <= 1e-3 |x0| for every later j), failure rate (1 - converged rate) with its Wilson
95% interval, median peak ratio max|x|/|x0|, median asymptotic decay rate (decades per step, ``decay_rate``) and
median settling step beyond the known-plant oracle's (``excess_settle``). The cells d > p (delay beyond the
bound) come with the grid and are reported separately.

    python analyses/mismatch_heatmap.py [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np
from matplotlib.patches import Rectangle

import jaxdelay as jd
from jaxdelay import plots

import _common as C

FULL = dict(p=list(range(1, 13)), d=list(range(0, 13)), replicates=500, n_steps=1200)
QUICK = dict(p=[1, 2, 3, 4], d=list(range(0, 6)), replicates=25, n_steps=300)


def median_interval(values) -> tuple[float | None, float | None]:
    """A distribution-free 95% interval for the median: order statistics n/2 -+ 0.98 sqrt(n) (binomial)."""
    v = np.sort(np.asarray(values))
    n = v.size
    if n < 6:
        return None, None
    lo = int(np.floor(n / 2 - 0.98 * np.sqrt(n)))
    hi = int(np.ceil(n / 2 + 0.98 * np.sqrt(n)))
    return float(v[max(lo, 0)]), float(v[min(hi, n - 1)])


def cell_rows(results: jd.Results) -> list[dict]:
    """One row per (p, d) cell: counts, failure rate with Wilson interval, settling quantiles, peak ratio."""
    c = results.columns
    ok = C.converged(results)
    rows = []
    for row in results.summary().rows[1:]:
        p, d = row["p"], row["d"]
        m = (c["p"] == p) & (c["d"] == d)
        settle = c["settle_step"][m & ok]
        # The open-loop drift: x runs free until the first input reaches x_{d+1}, so the peak ratio is at least
        # about phi^(d+1); what the peak has beyond it comes from the closed loop (the undershoot).
        excess = c["peak_ratio"][m] / c["phi"][m] ** (d + 1)
        med_lo, med_hi = median_interval(settle)
        # The practical rate (decades per step between the first and the last decade crossing of |x0|) and the
        # step of the third crossing (|x| below 1e-3 |x0| for good), over the draws where each is defined.
        transient = c["transient_rate"][m & c["transient_defined"]]
        decade3 = c["decade3_step"][m & (c["decade3_step"] >= 0)]
        fail = C.rate(row["n"] - row["converged_count"], row["n"])
        rows.append(
            {
                "p": p,
                "d": d,
                "mismatch": p - d,
                "n": row["n"],
                "converged": row["converged_count"],
                "failure_rate": fail["rate"],
                "failure_low": fail["low"],
                "failure_high": fail["high"],
                "diverged": row["diverged_count"] + row["non_finite_count"],
                "not_settled": row["not_settled_count"],
                "settle_median": row["settle_median"],
                "settle_median_low": med_lo,
                "settle_median_high": med_hi,
                "settle_p90": row["settle_p90"],
                "peak_ratio_median": row["peak_ratio_median"],
                "excess_over_drift_median": C.quantiles(excess)[0],
                "closed_loop_peak_share": float(np.mean(excess > 1.05)),
                "n_projection_median": float(np.median(c["n_projection"][m])),
                # The paper's "convergence speed" is a rate: decades per step, median over the draws with one.
                "decay_rate_median": row["decay_rate_median"],
                "excess_settle_median": row["excess_settle_median"],
                "transient_rate_median": float(np.median(transient)) if transient.size else None,
                "decade3_median": float(np.median(decade3)) if decade3.size else None,
            }
        )
    return rows


def trend(rows: list[dict], fixed: str, along: str, value: str) -> dict:
    """For each value of ``fixed``, the Spearman correlation of ``value`` with ``along`` over its d <= p cells."""
    out = {}
    for f in sorted({r[fixed] for r in rows}):
        cells = [r for r in rows if r[fixed] == f and r["d"] <= r["p"] and r[value] is not None]
        rho = C.spearman([r[along] for r in cells], [r[value] for r in cells])
        if rho is not None:
            out[str(f)] = {"spearman": rho, along: [r[along] for r in cells], value: [r[value] for r in cells]}
    rhos = [v["spearman"] for v in out.values()]
    return {
        "per": out,
        "n_positive": int(sum(r > 0 for r in rhos)),
        "n": len(rhos),
        "median_spearman": float(np.median(rhos)) if rhos else None,
    }


def mismatch_map(rows: list[dict], value: str, kind: str, label: str, title: str, lo_mm: int = -3):
    """Heatmap with rows p and columns p - d (from ``lo_mm``)."""
    ps = sorted({r["p"] for r in rows})
    mms = list(range(lo_mm, max(ps) + 1))
    grid = np.full((len(ps), len(mms)), np.nan)
    for r in rows:
        if r["mismatch"] >= lo_mm and r[value] is not None:
            grid[ps.index(r["p"]), mms.index(r["mismatch"])] = r[value]
    fig, ax = C.heatmap(
        grid,
        xlabel="p - d (delay bound minus plant delay, steps)",
        ylabel="p (regulator's delay bound, steps)",
        cbar_label=label,
        title=title,
        kind=kind,
        xticks=(range(len(mms)), mms),
        yticks=(range(len(ps)), ps),
        fmt=(lambda v: f"{v:.2f}") if kind == "rate" else (lambda v: f"{v:.0f}"),
    )
    ax.axvline(
        mms.index(0) - 0.5, color="#e8175d", lw=2.0, label="p - d = 0: left of the line d > p (beyond the bound)"
    )
    if kind != "rate":  # a settling quantile over the converged draws of a cell with failures is censored
        for r in rows:
            if r["mismatch"] >= lo_mm and r[value] is not None and r["converged"] < r["n"]:
                i, j = ps.index(r["p"]), mms.index(r["mismatch"])
                ax.add_patch(Rectangle((j - 0.45, i - 0.45), 0.9, 0.9, fill=False, ec="white", ls=":", lw=1.2))
        ax.add_patch(Rectangle((0, 0), 0, 0, fill=False, ec="0.3", ls=":", label="censored: some draws never settled"))
    ax.legend(loc="lower right", fontsize=8, framealpha=0.9)
    return fig


def main(argv=None) -> int:
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("mismatch_heatmap", args)
    cfg = QUICK if args.quick else FULL
    results = C.study(
        seed=args.seed,
        n_steps=cfg["n_steps"],
        plant=C.AROUND_PAPER,
        regulator={},
        grid={"replicates": cfg["replicates"], "p": cfg["p"], "d": cfg["d"]},
    )
    run.report("setup", {**cfg, "n_draws": len(results), "settle_tol": 1e-3, "T": C.T})
    c = results.columns
    ok = C.converged(results)
    within, over1, over2 = c["d"] <= c["p"], c["d"] == c["p"] + 1, c["d"] >= c["p"] + 2
    for name, m in (("d_le_p", within), ("d_eq_p_plus_1", over1), ("d_ge_p_plus_2", over2)):
        r = C.rate_of(ok[m])
        run.report(f"converged_{name}", r, C.fmt_rate(r, 2))
    run.report("outcomes_d_le_p", C.outcome_counts(c["outcome"][within]))
    rows = cell_rows(results)
    run.report("cells", rows, text=f"{len(rows)} cells")
    inside = [r for r in rows if r["d"] <= r["p"]]
    worst = max(inside, key=lambda r: r["failure_rate"])
    run.report(
        "worst_cell_d_le_p",
        worst,
        text=(
            f"p = {worst['p']}, d = {worst['d']}: failure {100 * worst['failure_rate']:.1f}% "
            f"[{100 * worst['failure_low']:.1f}, {100 * worst['failure_high']:.1f}] of {worst['n']}"
        ),
    )
    run.report(
        "cells_d_le_p_with_failures",
        sum(r["failure_rate"] > 0 for r in inside),
        text=f"{sum(r['failure_rate'] > 0 for r in inside)} of {len(inside)} cells",
    )
    run.report(
        "settle_median_range_d_le_p", [min(r["settle_median"] for r in inside), max(r["settle_median"] for r in inside)]
    )
    # The paper's claim: a larger mismatch p - d settles later. At fixed p (its experiments), along d; at
    # fixed d, along p (same plant, a looser bound).
    run.report("trend_fixed_p_median_vs_mismatch", trend(rows, "p", "mismatch", "settle_median"))
    run.report("trend_fixed_p_p90_vs_mismatch", trend(rows, "p", "mismatch", "settle_p90"))
    run.report("trend_fixed_d_median_vs_p", trend(rows, "d", "p", "settle_median"))
    # "The convergence speed increases as d and p approach each other": the decay rate should fall with p - d.
    run.report("trend_fixed_p_decay_rate_vs_mismatch", trend(rows, "p", "mismatch", "decay_rate_median"))
    run.report("trend_fixed_p_excess_settle_vs_mismatch", trend(rows, "p", "mismatch", "excess_settle_median"))
    # The same claim on the practical measures: the transient rate (higher is faster) and the third decade
    # crossing; the asymptotic decay rate above is the frozen loop's spectral radius, reached near 1e-20.
    run.report("trend_fixed_p_transient_rate_vs_mismatch", trend(rows, "p", "mismatch", "transient_rate_median"))
    run.report("trend_fixed_p_decade3_vs_mismatch", trend(rows, "p", "mismatch", "decade3_median"))
    run.report("trend_fixed_p_peak_ratio_vs_d", trend(rows, "p", "d", "peak_ratio_median"))
    # The excursion separated: the open-loop drift phi^(d+1) against what the closed loop adds.
    run.report("trend_fixed_p_excess_over_drift_vs_d", trend(rows, "p", "d", "excess_over_drift_median"))
    for name, sel in (("d_lt_p", lambda r: r["d"] < r["p"]), ("d_eq_p", lambda r: r["d"] == r["p"])):
        cells = [r for r in inside if sel(r)]
        run.report(
            f"excess_over_drift_{name}",
            {
                "median_of_cell_medians": float(np.median([r["excess_over_drift_median"] for r in cells])),
                "closed_loop_peak_share_median": float(np.median([r["closed_loop_peak_share"] for r in cells])),
            },
        )
    for p in (max(cfg["p"]) // 2, max(cfg["p"])):
        seq = [(r["d"], r["settle_median"]) for r in inside if r["p"] == p]
        run.report(f"settle_median_p{p}_by_d", seq)

    for value in ("settle_median", "settle_p90", "failure_rate", "decay_rate_median", "excess_settle_median"):
        fig, _ = plots.plot_grid_heatmap(
            results,
            value,
            x="d",
            y="p",
            title=f"Random plants around the paper's example, settle tol 1e-3 |x0|, {cfg['n_steps']} steps",
        )
        run.figure(fig, f"heatmap_pd_{value}.png")
    n_cell = cfg["replicates"]
    for value, kind, label in (
        ("settle_median", "log", "settling step (median over converged draws, log scale)"),
        ("settle_p90", "log", "settling step (90th percentile, converged draws, log scale)"),
        ("failure_rate", "rate", "not converged (fraction of draws)"),
    ):
        run.figure(
            mismatch_map(
                rows, value, kind, label, f"{value.replace('_', ' ')} per (p, p - d) cell, {n_cell} draws per cell"
            ),
            f"heatmap_mismatch_{value}.png",
        )
    fig, _ = plots.plot_outcome_rates(
        results, by="p - d", title="Outcomes by p - d, pooled over p (Wilson 95% interval on converged)"
    )
    run.figure(fig, "outcomes_by_mismatch.png")
    run.finish()
    return 0


if __name__ == "__main__":
    C.main_guard(main)
