"""A fair comparison: every controller from the same information, on common draws, unconstrained, at equal
peak |u| and at equal control effort; what not knowing the delay costs per (p, d).

Each p in {5, 10} (3 in the quick run) is one sweep of ``[[variants]]`` over d = 0..p (plants around the
paper's example, the same plant and x0 under every variant: common random numbers):

* ``paper``: the regulator of (15)-(22), told only the bound p (the baseline);
* ``oracle``: knows the plant and the delay (the known-plant lower bound: ``excess_settle`` is measured
  beyond it, on the same draw);
* ``known_delay``: ``fixed_delay_rls`` with ``d_hat = "d"``: three-parameter RLS and the certainty-equivalent
  deadbeat law with the true delay (known delay, unknown parameters);
* ``predictor``: ``adaptive_predictor`` with ``d_hat = "d"`` at its default pole 0.5 (an adaptive Smith
  predictor / posicast controller whose designed pole is the literature's tuning knob);
* ``switching``: normalised multiple-model switching with a dwell time (its defaults: forgetting 0.9,
  hysteresis 0.1, dwell 5, first model d_hat = 0);
* ``multi_model``: the unnormalised bank without dwell time, starting at d_hat = p;
* ``bound_rls``: ``fixed_delay_rls`` with ``d_hat = p``, the bound taken as the delay.

**The same information.** The paper's regulator starts from ``theta0 = [0.1, 0.4, ..., 0.4]``: its estimate
of the input gain ``gamma1 + gamma2`` is the psi sum ``S = 0.4 (p + 2)`` (2.8 at p = 5, 4.8 at p = 10). A
3-parameter controller read theta0's two entries at its delay, a gain of 0.8: a start nearer the plants'
``gamma1 + gamma2`` (0.5 to 2.6 here), so a smaller first input. The comparison gives every 3-parameter
model ``[phi, S/2, S/2]`` (``regulator.initial_gain = "total"``): the same phi and the same gain as the
paper's regulator. Because the scale of the start is a choice the paper makes for its own example, every
conclusion is shown at three starts (``STARTS``): ``matched`` (the paper's theta0, gains matched), ``native``
(the paper's theta0 read entry by entry: the package's default before this comparison), and ``nominal``
(``theta0 = { nominal = { a = 0.5, b = 15 } }``, the centre of the plant box, gains matched: S = the
nominal gamma1 + gamma2 = 1.54 for everyone).

**Equal peak |u|.** The unconstrained runs give each variant's median peak |u| (``peak_abs_u``); the sweep is
re-run with every variant behind the same actuator limit ``u_max = U``, U the smallest of those medians
(so every controller is limited on at least half its draws, and no controller's peak exceeds another's).

**Equal control effort.** ``adaptive_predictor``'s pole trades effort for speed. On the ``matched`` draws it
runs at poles ``POLES``; the pole whose median paired difference of ``control_effort`` (sum u^2) from the
paper is closest to 0 is the predictor at equal effort, and its paired settling difference from the paper is
what knowing the delay buys at the paper's effort.

Failure = not converged (|x_j| <= 1e-3 |x0| for good within the horizon, |x| <= 1e12). Paired medians of
``variant - paper`` come with the exact 95 % sign-test interval; failures with McNemar's exact test on the
discordant pairs (b: only the variant fails, c: only the paper does). A draw that never settles counts as
settling at the horizon (``excess_settle`` is censored, never read as fast).

    python analyses/fair_comparison.py [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from jaxdelay.study import stats

import _common as C

POLES = (0.0, 0.3, 0.5, 0.7, 0.85)
FULL = dict(replicates=200, n_steps=600, ps=(5, 10), poles=POLES)
#: Each distinct controller, option and stress set compiles its own kernel: the quick run keeps them few.
QUICK = dict(replicates=6, n_steps=200, ps=(3,), poles=(0.0, 0.5))
#: The 3-parameter controllers, which read ``initial_gain``.
THREE_PARAMETER = ("known_delay", "predictor", "switching", "multi_model", "bound_rls")
VARIANTS = {
    "paper": {},
    "oracle": {"controller": "oracle"},
    "known_delay": {"controller": "fixed_delay_rls", "d_hat": "d"},
    "predictor": {"controller": "adaptive_predictor", "d_hat": "d"},
    "switching": {"controller": "switching"},
    "multi_model": {"controller": "multi_model"},
    "bound_rls": {"controller": "fixed_delay_rls", "d_hat": "p"},
}
#: The starts (``initial_gain`` of the 3-parameter controllers, and theta0 for everyone).
STARTS = {
    "matched": {"initial_gain": "total"},
    "native": {"initial_gain": "entries"},
    "nominal": {"initial_gain": "total", "theta0": {"nominal": {"a": 0.5, "b": 15.0}}},
}
#: The variants whose paired cost against the paper is "what knowing the delay buys".
KNOWING = ("known_delay", "predictor")


def variants(start: dict, poles=()) -> list[dict]:
    """The ``[[variants]]`` of one start; with ``poles``, the paper and the predictor at each of them."""
    gain = {"initial_gain": start["initial_gain"]}
    if poles:
        out = [{"name": "paper"}]
        for pole in poles:
            controller = {"name": "adaptive_predictor", "pole": pole}
            out.append({"name": pole_name(pole), "controller": controller, "d_hat": "d", **gain})
        return out
    return [{"name": name, **v, **(gain if name in THREE_PARAMETER else {})} for name, v in VARIANTS.items()]


def pole_name(pole: float) -> str:
    """The variant name of the predictor at ``pole`` (``pole_0_3``)."""
    return "pole_" + str(pole).replace(".", "_")


def spec(seed: int, size: dict, p: int, start: dict, *, u_max=None, poles=()) -> dict:
    regulator = {**C.PAPER_REGULATOR, "p": p}
    if "theta0" in start:
        regulator["theta0"] = start["theta0"]
    out = {
        "seed": seed,
        "n_steps": size["n_steps"],
        "T": C.T,
        "x0": C.X0_AROUND_PAPER,
        "plant": C.AROUND_PAPER,
        "regulator": regulator,
        "metrics": {"settle_tol": C.SETTLE_TOL, "divergence_bound": C.DIVERGENCE_BOUND},
        "grid": {"replicates": size["replicates"], "d": list(range(p + 1))},
        "variants": variants(start, poles),
    }
    if u_max is not None:
        out["stress"] = {"u_max": float(u_max)}
    return out


def _interval(values) -> list:
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return [None, None, None]
    low, high, _ = stats.median_interval(values)
    return [float(np.median(values)), low, high]


def per_variant(results) -> dict:
    """Per variant: failure, median excess settle beyond the oracle (censored at the horizon), peak |u|, and
    the effort sum u^2 / x0^2 of its converged draws, overall and per d."""
    n_steps = results.spec["n_steps"]
    out = {}
    for name in results.variant_names:
        c = results.variant(name).columns
        failed = c["outcome"] != C.CONVERGED
        excess = np.where(c["excess_settle"] < 0, n_steps, c["excess_settle"])
        row = {
            "failure": C.rate_of(failed),
            "excess_settle": _interval(excess),
            "peak_abs_u": _interval(c["peak_abs_u"]),
            # Over the converged draws: the effort of regulating (a diverging draw's effort can overflow).
            "effort_per_x0sq": _interval((c["control_effort"] / c["x0"] ** 2)[~failed]),
            "saturated_share": float(np.mean(c["peak_abs_u"] >= results.spec.get("stress", {}).get("u_max", np.inf))),
            "by_d": [],
        }
        for d in np.unique(c["d"]):
            here = c["d"] == d
            row["by_d"].append(
                {"d": int(d), "failure": C.rate_of(failed[here]), "excess_settle": _interval(excess[here])}
            )
        out[name] = row
    return out


def paired(results, metric: str, baseline: str = "paper") -> dict:
    """``{variant: {"all": row, "by_d": [row per d]}}`` of ``results.compare`` (paired on common draws)."""
    comparison = results.compare(metric, baseline=baseline)
    keep = ("n", "median", "low", "high", "better", "worse", "fail", "fail_baseline", "b", "c", "mcnemar_p")
    out: dict = {}
    for row in comparison.rows:
        entry = {k: row[k] for k in keep}
        slot = out.setdefault(row["variant"], {"all": None, "by_d": []})
        if row["cell"] is None:
            slot["all"] = entry
        else:
            slot["by_d"].append({"d": int(comparison.cell_values(row["cell"])["d"]), **entry})
    return out


def equal_peak(unconstrained: dict) -> float:
    """The common actuator limit: the smallest of the variants' median peak |u|."""
    return min(row["peak_abs_u"][0] for row in unconstrained.values())


def equal_effort_pole(effort: dict, poles) -> float:
    """The pole whose median paired effort difference from the paper is closest to 0."""
    rows = {pole: effort[pole_name(pole)]["all"] for pole in poles}
    return min(rows, key=lambda pole: abs(rows[pole]["median"]))


def _fmt(entry) -> str:
    if entry is None or entry["median"] is None:
        return "no comparable pairs"
    return (
        f"median {entry['median']:+.4g} [{entry['low']}, {entry['high']}], failure {entry['fail']:.3f} vs "
        f"{entry['fail_baseline']:.3f}, McNemar p = {entry['mcnemar_p']:.3g} (b {entry['b']}, c {entry['c']})"
    )


def settle_figure(table: dict, title: str) -> Figure:
    """Median excess settle beyond the oracle per d, each variant, one panel per p (matched start)."""
    fig = Figure(figsize=(12, 4.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(table)))
    for ax, p in zip(axes, table, strict=True):
        rows = table[p]
        for i, (name, row) in enumerate(rows.items()):
            if name == "oracle":
                continue
            d = np.array([b["d"] for b in row["by_d"]], float) + (i - 3) * 0.06
            med = np.array([b["excess_settle"][0] for b in row["by_d"]], float)
            lo = np.array([b["excess_settle"][1] for b in row["by_d"]], float)
            hi = np.array([b["excess_settle"][2] for b in row["by_d"]], float)
            ax.errorbar(d, med, yerr=[med - lo, hi - med], fmt="o-", ms=3, capsize=2, label=name)
        ax.set(
            xlabel=f"true delay d (p = {p})",
            ylabel="median settle beyond the oracle, steps (95% CI)",
            yscale="symlog",
            title=f"p = {p}",
        )
        ax.legend(fontsize=7)
    fig.suptitle(title)
    return fig


def cost_figure(costs: dict) -> Figure:
    """What knowing the delay buys: paired settle difference (known-delay variant - paper) per (p, d), under
    each condition."""
    fig = Figure(figsize=(12, 4.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(costs)))
    for ax, p in zip(axes, costs, strict=True):
        for i, (label, rows) in enumerate(costs[p].items()):
            d = np.array([b["d"] for b in rows], float) + (i - 1.5) * 0.08
            med = np.array([b["median"] for b in rows], float)
            lo = np.array([b["low"] for b in rows], float)
            hi = np.array([b["high"] for b in rows], float)
            ax.errorbar(d, med, yerr=[med - lo, hi - med], fmt="o-", ms=3, capsize=2, label=label)
        ax.axhline(0, color="0.5", lw=0.8)
        ax.set(
            xlabel=f"true delay d (p = {p})",
            ylabel="paired excess-settle difference vs paper, steps",
            title=f"p = {p}: below 0, knowing the delay is faster",
        )
        ax.legend(fontsize=7)
    fig.suptitle("What knowing the delay buys, on common draws (median, exact 95% sign-test interval)")
    return fig


def effort_figure(frontier: dict) -> Figure:
    """Median effort (sum u^2 / x0^2) against median excess settle: each variant and start, and the predictor's
    pole sweep."""
    fig = Figure(figsize=(12, 4.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(frontier)))
    markers = {"matched": "o", "native": "s", "nominal": "^", "equal peak |u|": "x"}
    for ax, p in zip(axes, frontier, strict=True):
        for label, rows in frontier[p]["variants"].items():
            for j, (name, row) in enumerate(rows.items()):
                ax.scatter(
                    row["effort_per_x0sq"][0],
                    max(row["excess_settle"][0], 0.5),
                    marker=markers[label],
                    color=f"C{j}",
                    label=name if label == "matched" else None,
                )
        sweep = frontier[p]["poles"]
        ax.plot(
            [r["effort_per_x0sq"][0] for r in sweep.values()],
            [max(r["excess_settle"][0], 0.5) for r in sweep.values()],
            "k--",
            lw=0.8,
            label="predictor, pole " + ", ".join(str(pole) for pole in frontier[p]["pole_values"]),
        )
        for marker_label, marker in markers.items():
            ax.scatter([], [], marker=marker, color="0.3", label=marker_label)
        ax.set(
            xscale="log",
            yscale="log",
            xlabel="median control effort sum u^2 / x0^2",
            ylabel="median settle beyond the oracle (0 drawn at 0.5)",
            title=f"p = {p}",
        )
        ax.legend(fontsize=7)
    fig.suptitle("Speed against effort: each controller at each start, and the predictor's pole")
    return fig


def main(argv=None):
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("fair_comparison", args)
    size = QUICK if args.quick else FULL
    settle_tables, costs, frontier = {}, {}, {}
    for p in size["ps"]:
        conditions, summaries = {}, {}
        for label, start in STARTS.items():
            conditions[label] = C.sweep(spec(args.seed, size, p, start))
        u_max = equal_peak(per_variant(conditions["matched"]))
        run.report(f"p = {p}: equal peak |u| limit U", u_max, f"{u_max:.4g}")
        conditions["equal peak |u|"] = C.sweep(spec(args.seed, size, p, STARTS["matched"], u_max=u_max))
        x0 = conditions["matched"].variant("paper").columns["x0"]
        for label, results in conditions.items():
            assert np.array_equal(results.variant("paper").columns["x0"], x0), "every condition runs the same draws"
            summaries[label] = per_variant(results)
            for name, row in summaries[label].items():
                run.report(
                    f"p = {p}, {label}: {name}",
                    {k: v for k, v in row.items() if k != "by_d"},
                    f"failure {C.fmt_rate(row['failure'])}; excess settle {row['excess_settle']}; peak |u| "
                    f"{row['peak_abs_u'][0]:.3g}; effort/x0^2 {row['effort_per_x0sq'][0]:.3g}"
                    + (f"; limited on {row['saturated_share']:.0%}" if label == "equal peak |u|" else ""),
                )
            for metric in ("excess_settle", "control_effort"):
                for name, entry in paired(results, metric).items():
                    run.report(f"p = {p}, {label}: {name} - paper: {metric}", entry, _fmt(entry["all"]))
        poles = C.sweep(spec(args.seed, size, p, STARTS["matched"], poles=size["poles"]))
        assert np.array_equal(poles.variant("paper").columns["x0"], x0)
        effort = paired(poles, "control_effort")
        pole = equal_effort_pole(effort, size["poles"])
        settle = paired(poles, "excess_settle")
        at_pole = settle[pole_name(pole)]
        by_pole = {
            str(q): {"control_effort": effort[pole_name(q)]["all"], "excess_settle": settle[pole_name(q)]["all"]}
            for q in size["poles"]
        }
        run.report(f"p = {p}: predictor - paper by pole", by_pole, "(in the JSON)")
        text = f"{pole} (effort vs paper: {_fmt(effort[pole_name(pole)]['all'])})"
        run.report(f"p = {p}: equal-effort pole", pole, text)
        run.report(f"p = {p}: equal-effort predictor - paper: excess_settle", at_pole, _fmt(at_pole["all"]))
        labels = ("matched", "nominal", "equal peak |u|")
        knowing = {label: paired(conditions[label], "excess_settle") for label in labels}
        costs[p] = {
            "known_delay, matched": knowing["matched"]["known_delay"]["by_d"],
            "known_delay, equal peak |u|": knowing["equal peak |u|"]["known_delay"]["by_d"],
            "known_delay, nominal start": knowing["nominal"]["known_delay"]["by_d"],
            f"predictor at equal effort (pole {pole})": at_pole["by_d"],
        }
        run.report(f"p = {p}: cost of not knowing the delay per d", costs[p], "(in the JSON)")
        settle_tables[p] = summaries["matched"]
        pole_rows = per_variant(poles)
        frontier[p] = {
            "variants": {label: {k: v for k, v in rows.items() if k != "oracle"} for label, rows in summaries.items()},
            "poles": {name: row for name, row in pole_rows.items() if name != "paper"},
            "pole_values": size["poles"],
        }
    run.figure(
        settle_figure(settle_tables, "Settling beyond the oracle, every controller from the paper's information"),
        "fair_comparison_settle.png",
    )
    run.figure(cost_figure(costs), "fair_comparison_cost.png")
    run.figure(effort_figure(frontier), "fair_comparison_effort.png")
    run.finish()


if __name__ == "__main__":
    C.main_guard(main)
