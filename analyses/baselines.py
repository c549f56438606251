"""What knowing the delay buys: the paper's regulator against an oracle and a fixed-delay RLS regulator.

The same draws (same seed, so the same plants and initial states) run under four controllers (spec key
``controller``): ``oracle`` (knows phi, gamma1, gamma2, d: deadbeat on the reduced state, the lower bound),
``paper`` (the regulator of (15)-(22), knows only p), and ``fixed_delay_rls`` with ``d_hat = p`` and
``d_hat = 0`` (RLS on 3 parameters with a guessed delay: what not estimating the delay costs). Plants around
the paper's example (a ~ U[0, 1), b ~ U[5, 25), delay fraction ~ U[0, 1), x0 ~ U[-5, 5), T = 0.1), p = 5,
d = 0..5 (a grid axis). Failure = not converged (|x_j| <= 1e-3 |x0| for every later j within the horizon).

    python analyses/baselines.py [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from mismatch_heatmap import median_interval

import _common as C

FULL = dict(replicates=500, n_steps=600)
QUICK = dict(replicates=30, n_steps=300)
P = 5
DELAYS = list(range(P + 1))
CONTROLLERS = (
    ("oracle", {"controller": "oracle"}),
    ("paper", {}),
    ("fixed_delay_rls d_hat=p", {"controller": "fixed_delay_rls", "d_hat": "p"}),
    ("fixed_delay_rls d_hat=0", {"controller": "fixed_delay_rls", "d_hat": 0}),
)


def spec(seed: int, size: dict, extra: dict) -> dict:
    return {
        "seed": seed,
        "n_steps": size["n_steps"],
        "T": C.T,
        "x0": C.X0_AROUND_PAPER,
        "plant": C.AROUND_PAPER,
        "regulator": {**C.PAPER_REGULATOR, "p": P},
        "grid": {"replicates": size["replicates"], "d": DELAYS},
        **extra,
    }


def summary(results) -> dict:
    c = results.columns
    ok = C.converged(results)
    settle = c["settle_step"][ok]
    lo, hi = median_interval(settle)
    q = C.quantiles(settle)
    return {
        "failure": C.rate_of(~ok),
        "settle_median": q[0],
        "settle_median_ci": [lo, hi],
        "settle_p90": q[1],
        "by_d": [
            {
                "d": d,
                "failure": C.rate_of(~ok[c["d"] == d]),
                "settle_median": C.quantiles(c["settle_step"][ok & (c["d"] == d)])[0],
            }
            for d in DELAYS
        ],
    }


def figure(rows: dict) -> Figure:
    fig = Figure(figsize=(11, 4.2))
    ax1, ax2 = fig.subplots(1, 2)
    for i, (name, r) in enumerate(rows.items()):
        med = [b["settle_median"] if b["settle_median"] is not None else np.nan for b in r["by_d"]]
        ax1.plot(DELAYS, med, "o-", label=name)
        fail = np.array([[b["failure"]["rate"], b["failure"]["low"], b["failure"]["high"]] for b in r["by_d"]])
        x = np.array(DELAYS) + (i - 1.5) * 0.15
        ax2.errorbar(
            x, 100 * fail[:, 0], yerr=100 * np.abs(fail[:, [1, 2]].T - fail[:, 0]), fmt="o", capsize=3, label=name
        )
    ax1.set(
        xlabel="true delay d (p = 5)",
        ylabel="median settling step (converged draws)",
        yscale="log",
        title="settling time",
    )
    ax2.set(xlabel="true delay d (p = 5)", ylabel="failure rate, % (Wilson 95%)", title="failure rate")
    ax1.legend(fontsize=8)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    return fig


def main(argv=None):
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("baselines", args)
    size = QUICK if args.quick else FULL
    rows = {}
    draws = None
    for name, extra in CONTROLLERS:
        results = C.sweep(spec(args.seed, size, extra))
        same = results.columns["x0"] if draws is None else draws
        assert np.array_equal(same, results.columns["x0"]), "every controller runs the same draws"
        draws = results.columns["x0"]
        rows[name] = summary(results)
        r = rows[name]
        run.report(f"{name}: failure", r["failure"], C.fmt_rate(r["failure"]))
        run.report(
            f"{name}: settle",
            {k: r[k] for k in ("settle_median", "settle_median_ci", "settle_p90")},
            f"median {r['settle_median']} [{r['settle_median_ci'][0]}, {r['settle_median_ci'][1]}], "
            f"p90 {r['settle_p90']}",
        )
        run.report(
            f"{name}: by d",
            [{"d": b["d"], "failure": b["failure"]["rate"], "settle_median": b["settle_median"]} for b in r["by_d"]],
        )
    run.figure(figure(rows), "baselines_controllers.png")
    run.finish()


if __name__ == "__main__":
    C.main_guard(main)
