"""The paper's Section 4 again: plant (45) under the regulator, the equivalents of Figs. 2-7, and its claims.

Plant (45): x[k+1] = 1.05 x[k] + u[k-d] + 1.1 u[k-d-1] (unstable, sampled zero at -1.1), x0 = 2, P0 = 5 I,
theta0 = [0.1, 0.4, ..., 0.4] (the paper's settings), phi_min = 0.5 and gamma_min = 0.01 (the package's
defaults; the paper does not give them). Cases: p = 5 with d = 0..5 and p = 10 with d = 5..10.

For each case it prints the settling step at three tolerances (|x_j| <= tol |x0| for every later j), the
peak |x| and the step it occurs at, the peak |u|, the final |x|, the number of steps on which L acted and
on which V (24) rose, and it tests the three claims of Section 4 on these twelve runs: x -> 0; a larger
mismatch p - d settles later; the initial excursion grows with d.

    python analyses/paper_section4.py [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np

import jaxdelay as jd
from jaxdelay import plots
from jaxdelay.loop import metrics

import _common as C

TOLERANCES = (1e-1, 1e-3, 1e-8)
FIGURES = {5: (2, 3, 4), 10: (5, 6, 7)}  # p -> (eta figure, u figure, x figure) numbers of the paper


def v_rises(V: np.ndarray) -> np.ndarray:
    """Steps k >= 1 where V_k > V_{k-1} by more than 1e-9 relative (the package's rule for its metric)."""
    dv = np.diff(V, axis=-1)
    return dv > 1e-9 * np.maximum(np.abs(V[..., :-1]), 1e-300)


def case_table(p: int, ds: list[int], traj: jd.Trajectory) -> list[dict]:
    rows = []
    rises = v_rises(traj.V)
    for i, d in enumerate(ds):
        x, u = traj.x[i], traj.u[i]
        row = {"p": p, "d": d, "mismatch": p - d}
        for tol in TOLERANCES:
            row[f"settle_{tol:g}"] = int(metrics.settle_step(x, tol))
        row["peak_abs_x"] = float(np.max(np.abs(x)))
        row["peak_step"] = int(np.argmax(np.abs(x)))
        # The excursion has two parts. Until the first input arrives (x_{d+1} is the first state u_0 reaches)
        # the plant runs open loop: |x0| phi^(d+1) at step d + 1. After it, the closed loop can overshoot
        # past zero: the undershoot is the largest excursion to the side opposite x0.
        row["open_loop_drift"] = float(abs(x[0]) * jd.paper.PHI ** (d + 1))
        row["undershoot"] = float(max(0.0, np.max(-np.sign(x[0]) * x[d + 1 :])))
        row["peak_abs_u"] = float(np.max(np.abs(u)))
        row["final_abs_x"] = float(np.abs(x[-1]))
        row["n_projected"] = int(traj.projected[i].sum())
        row["n_V_rises"] = int(rises[i].sum())
        row["V_rises_off_projected"] = int((rises[i] & ~traj.projected[i, 1:]).sum())
        rows.append(row)
    return rows


def print_table(rows: list[dict], n_steps: int) -> None:
    head = (
        f"{'p':>3} {'d':>3} "
        + " ".join(f"{'settle@' + format(t, 'g'):>12}" for t in TOLERANCES)
        + f" {'peak|x|':>9} {'at k':>5} {'drift':>7} {'under':>7}"
        + f" {'peak|u|':>9} {'|x_end|':>9} {'L act':>6} {'V up':>5}"
    )
    print(f"horizon {n_steps} steps; settle@tol = first k with |x_j| <= tol |x0| for all j >= k (-1: never)")
    print(head)
    for r in rows:
        print(
            f"{r['p']:>3} {r['d']:>3} "
            + " ".join(f"{r[f'settle_{t:g}']:>12}" for t in TOLERANCES)
            + f" {r['peak_abs_x']:>9.3g} {r['peak_step']:>5} {r['open_loop_drift']:>7.3g} {r['undershoot']:>7.3g}"
            + f" {r['peak_abs_u']:>9.3g} {r['final_abs_x']:>9.2g}"
            + f" {r['n_projected']:>6} {r['n_V_rises']:>5}"
        )


def claims(rows: list[dict], run: C.Run) -> None:
    """The three claims of Section 4, tested on the paper's own twelve runs."""
    for p in sorted({r["p"] for r in rows}):
        group = [r for r in rows if r["p"] == p]
        mismatch = [r["mismatch"] for r in group]
        for tol in TOLERANCES:
            settle = [r[f"settle_{tol:g}"] for r in group]
            order = np.argsort(mismatch)
            s_sorted = np.asarray(settle)[order]
            monotone = bool(np.all(np.diff(s_sorted) >= 0))
            run.report(
                f"p{p}_settle_vs_mismatch_tol{tol:g}",
                {
                    "mismatch": np.asarray(mismatch)[order],
                    "settle": s_sorted,
                    "nondecreasing": monotone,
                    "spearman": C.spearman(mismatch, settle),
                },
            )
        peaks = [r["peak_abs_x"] for r in group]
        ds = [r["d"] for r in group]
        run.report(
            f"p{p}_peak_vs_d",
            {
                "d": ds,
                "peak_abs_x": peaks,
                "nondecreasing": bool(np.all(np.diff(peaks) >= 0)),
                "spearman": C.spearman(ds, peaks),
            },
        )
        # Which part sets the peak: the open-loop drift (peak at step d + 1) or the undershoot.
        run.report(
            f"p{p}_drift_and_undershoot_vs_d",
            {
                "d": ds,
                "peak_step": [r["peak_step"] for r in group],
                "open_loop_drift": [r["open_loop_drift"] for r in group],
                "undershoot": [r["undershoot"] for r in group],
                "peak_is_the_undershoot": [r["undershoot"] >= r["peak_abs_x"] for r in group],
                "undershoot_nondecreasing": bool(np.all(np.diff([r["undershoot"] for r in group]) >= 0)),
            },
        )
    run.report("all_converge_1e-8", all(r["settle_1e-08"] >= 0 for r in rows))
    run.report("max_final_abs_x", max(r["final_abs_x"] for r in rows))
    run.report("cases_with_V_rises", sum(r["n_V_rises"] > 0 for r in rows))
    run.report("V_rises_off_projected_steps", sum(r["V_rises_off_projected"] for r in rows))


def summary_figure(rows: list[dict]):
    """Settling step against the mismatch p - d at three tolerances, and peak |x| against d, per p."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 4.8), layout="constrained")
    left, right = fig.subplots(1, 2)
    markers = {1e-1: "o", 1e-3: "s", 1e-8: "^"}
    for p, color in ((5, "C0"), (10, "C3")):
        group = [r for r in rows if r["p"] == p]
        mm = [r["mismatch"] for r in group]
        for tol, marker in markers.items():
            left.plot(
                mm,
                [r[f"settle_{tol:g}"] for r in group],
                marker=marker,
                color=color,
                lw=1,
                label=f"p = {p}, tol = {tol:g}",
            )
        ds = [r["d"] for r in group]
        right.plot(ds, [r["peak_abs_x"] for r in group], marker="o", color=color, label=f"p = {p}: peak |x|")
        right.plot(
            ds, [r["open_loop_drift"] for r in group], ls="--", color=color, label=r"open-loop drift $|x_0|\phi^{d+1}$"
        )
        right.plot(
            ds, [r["undershoot"] for r in group], ls=":", marker="v", color=color, label="undershoot (past zero)"
        )
    left.set_xlabel("mismatch p - d (steps)")
    left.set_ylabel("settling step k (|x_j| <= tol |x0| for j >= k)")
    left.set_title("Settling vs mismatch (paper: longer for larger p - d)", fontsize=9)
    left.legend(fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.17))
    left.grid(alpha=0.3)
    right.set_xlabel("plant delay d (steps)")
    right.set_ylabel(r"peak $|x_k|$ (x0 = 2)")
    right.set_title("Initial excursion vs d (paper: grows with d): drift and undershoot", fontsize=9)
    right.legend(fontsize=7)
    right.grid(alpha=0.3)
    fig.suptitle("Plant (45), x0 = 2, P0 = 5 I, theta0 = [0.1, 0.4, ...], phi_min = 0.5, gamma_min = 0.01", fontsize=9)
    return fig


def main(argv=None) -> int:
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("paper_section4", args)
    n_steps = 200 if args.quick else 400
    settings = dict(x0=jd.paper.X0, P0=jd.paper.P0, theta0=None, phi_min=jd.paper.PHI_MIN, gamma_min=jd.paper.GAMMA_MIN)
    groups = {p: [d for q, d in jd.paper.CASES if q == p] for p in (5, 10)}
    rows = []
    for p, ds in groups.items():
        traj = jd.simulate(jd.paper.plant(np.asarray(ds)), jd.paper.config(p), jd.paper.X0, n_steps)
        group_rows = case_table(p, ds, traj)
        print_table(group_rows, n_steps)
        rows += group_rows
        fig_eta, fig_u, fig_x = FIGURES[p]
        window = plots.transient_window(traj.x)
        i_eta = ds.index(p)

        def title(number, what, d, p=p):
            return f"Fig. {number} equivalent: {what}\n" + plots.settings_title(p=p, d=d, **settings)

        fig, axes = plots.plot_eta(
            traj.eta[i_eta], traj.eta_hat[i_eta], n_show=window, title=title(fig_eta, r"$\eta_k$ and $\hat\eta_k$", p)
        )
        for ax in axes:
            ax.set_xlabel("step k")
        run.figure(fig, f"fig{fig_eta}_eta_p{p}_d{p}.png")
        for number, what, fn, name in (
            (fig_u, r"control input $u_k$", plots.plot_inputs, "u"),
            (fig_x, r"state $x_k$", plots.plot_states, "x"),
        ):
            fig, axes = fn(getattr(traj, name), ds, n_show=window, title=title(number, what, ds))
            for ax in axes:
                ax.set_xlabel("step k")
            run.figure(fig, f"fig{number}_{name}_p{p}.png")
    run.report("cases", rows, text=f"{len(rows)} rows (table above)")
    run.report("n_steps", n_steps)
    claims(rows, run)
    run.figure(summary_figure(rows), "paper_claims_summary.png")
    run.finish()
    return 0


if __name__ == "__main__":
    C.main_guard(main)
