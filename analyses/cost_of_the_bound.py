"""What not knowing the delay costs: the paper's regulator with its bound p against the same regulator told
the delay, a known-delay adaptive regulator, a switching bank of known-delay estimators and the oracle, on
common draws.

One sweep with five ``[[variants]]`` (issue 14): every draw (plant, x0) runs under every variant, so the
comparisons are paired per draw:

* ``paper``: the regulator of (15)-(22) with the bound p (the baseline);
* ``paper_told_d``: the same regulator with ``p = d`` (told the exact delay, parameters still unknown);
* ``known_delay``: ``fixed_delay_rls`` with ``d_hat = d``: three-parameter RLS and the certainty-equivalent
  law with the true delay (known delay, unknown parameters; in the spirit of the adaptive posicast
  controller of Abidi, Yildiz & Annaswamy 2017);
* ``multi_model``: p + 1 known-delay estimators d_hat = 0..p, the law of the one with the smallest
  exponentially weighted prediction error (forgetting 0.9, hysteresis 0.1: the package's choices);
* ``oracle``: knows the plant and the delay (deadbeat on the reduced state: the lower bound).

Plants around the paper's example (a ~ U[0, 1), b ~ U[5, 25), delay fraction ~ U[0, 1), x0 ~ U[-5, 5),
T = 0.1) on a (p, d) grid; cells with d > p are outside Assumption 1 for ``paper`` and ``multi_model``.
Failure = not converged; McNemar's exact test on the discordant draws; paired medians of excess settle
(settling step beyond the oracle's, a draw that does not settle counting as settling at the horizon),
decay rate (decades per step, window of jaxdelay.loop.accumulate) and control effort (sum u^2) with exact
95 % sign-test intervals.

    python analyses/cost_of_the_bound.py [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from jaxdelay import plots

import _common as C

FULL = dict(replicates=200, n_steps=600)
QUICK = dict(replicates=15, n_steps=300)
PS = [2, 5, 10]
DS = [0, 2, 5, 10]
VARIANTS = [
    {"name": "paper"},
    {"name": "paper_told_d", "p": "d"},
    {"name": "known_delay", "controller": "fixed_delay_rls", "d_hat": "d"},
    {"name": "multi_model", "controller": "multi_model"},
    {"name": "oracle", "controller": "oracle"},
]
METRICS = ("excess_settle", "decay_rate", "control_effort")


def spec(seed: int, size: dict) -> dict:
    return {
        "seed": seed,
        "n_steps": size["n_steps"],
        "T": C.T,
        "x0": C.X0_AROUND_PAPER,
        "plant": C.AROUND_PAPER,
        "regulator": C.PAPER_REGULATOR,
        "grid": {"replicates": size["replicates"], "p": PS, "d": DS},
        "variants": VARIANTS,
    }


def within_bound(columns) -> np.ndarray:
    """Whether each row's cell has d <= p (the cell's p: a told variant's p column is d)."""
    return columns["d"] <= np.array(PS)[columns["cell"] // len(DS)]


def failure_by_variant(results) -> dict:
    out = {}
    for name in results.variant_names:
        rows = results.variant(name)
        failed = rows.columns["outcome"] != C.CONVERGED
        out[name] = {"all": C.rate_of(failed), "d<=p": C.rate_of(failed[within_bound(rows.columns)])}
    return out


def comparison_rows(comparison) -> list[dict]:
    keep = ("variant", "n", "n_compared", "median", "low", "high", "better", "same", "worse", "fail")
    keep += ("fail_baseline", "b", "c", "mcnemar_p")
    return [{**{k: row[k] for k in keep}, **comparison.cell_values(row["cell"])} for row in comparison.rows]


def overall(comparison) -> dict:
    return {row["variant"]: row for row in comparison_rows(comparison) if "p" not in row}


def failure_figure(results) -> Figure:
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax = fig.add_subplot()
    cells = [(p, d) for p in PS for d in DS]
    width = 0.8 / len(results.variant_names)
    for j, name in enumerate(results.variant_names):
        rows = results.variant(name).columns
        rates = []
        for c in range(len(cells)):
            failed = rows["outcome"][rows["cell"] == c] != C.CONVERGED
            r = C.rate_of(failed)
            rates.append([r["rate"], r["low"], r["high"]])
        rates = 100 * np.array(rates, dtype=float)
        x = np.arange(len(cells)) + (j - (len(results.variant_names) - 1) / 2) * width
        ax.bar(x, rates[:, 0], width, label=name)
        ax.errorbar(x, rates[:, 0], yerr=np.abs(rates[:, 1:].T - rates[:, 0]), fmt="none", ecolor="0.2", capsize=2)
    labels = [f"p={p}, d={d}" + (" (d>p)" if d > p else "") for p, d in cells]
    ax.set_xticks(np.arange(len(cells)), labels, rotation=45, ha="right", fontsize=8)
    ax.set(ylabel="failure rate, % (Wilson 95%)", title="Failure (not converged) per (p, d) cell, common draws")
    ax.legend(fontsize=8)
    return fig


def main(argv=None):
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("cost_of_the_bound", args)
    size = QUICK if args.quick else FULL
    results = C.sweep(spec(args.seed, size))
    for name, rates in failure_by_variant(results).items():
        run.report(f"{name}: failure", rates, f"{C.fmt_rate(rates['all'])}; d <= p: {C.fmt_rate(rates['d<=p'])}")
    for metric in METRICS:
        comparison = results.compare(metric, baseline="paper")
        for name, row in overall(comparison).items():
            text = (
                f"median {row['median']:.4g} [{row['low']}, {row['high']}], better/same/worse "
                f"{row['better']:.2f}/{row['same']:.2f}/{row['worse']:.2f}; failure {row['fail']:.3f} vs "
                f"{row['fail_baseline']:.3f}, McNemar p = {row['mcnemar_p']:.3g} (b {row['b']}, c {row['c']})"
                if row["median"] is not None
                else "no comparable pairs"
            )
            run.report(f"{name} - paper: {metric}", row, text)
        run.report(f"by cell: {metric}", comparison_rows(comparison), "(in the JSON)")
        if metric == "excess_settle":
            fig, _ = plots.plot_comparison(comparison)
            run.figure(fig, "cost_of_the_bound_excess_settle.png")
    inside = results.select(within_bound(results.columns))  # Assumption 1 holds for every variant
    for metric in METRICS:
        for name, row in overall(inside.compare(metric, baseline="paper")).items():
            text = f"median {row['median']} [{row['low']}, {row['high']}]" if row["median"] is not None else "-"
            text += f"; failure {row['fail']:.4f} vs {row['fail_baseline']:.4f}, McNemar p = {row['mcnemar_p']:.3g}"
            run.report(f"d <= p: {name} - paper: {metric}", row, text + f" (b {row['b']}, c {row['c']})")
    switching = results.compare("excess_settle", baseline="multi_model")
    row = overall(switching)["paper"]
    run.report("paper - multi_model: excess_settle", row, f"median {row['median']} [{row['low']}, {row['high']}]")
    run.figure(failure_figure(results), "cost_of_the_bound_failure.png")
    run.report("n_draws", len(results) // len(results.variant_names))
    run.report("variants", list(results.variant_names))
    run.finish()


if __name__ == "__main__":
    C.main_guard(main)
