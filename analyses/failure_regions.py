"""Where the regulator fails: outcome maps over 2-D slices of the parameter space, inside and outside the
paper's Assumptions 1-3.

Every map is the failure rate (1 - converged rate; converged = settled to 1e-3 |x0| within the horizon and
never past |x| = 1e12) of random draws binned on two axes; the draws are random plants around the paper's
example (``_common.AROUND_PAPER``) with the paper's regulator settings, except for the quantities on the
map's axes. Slices:

A. a T (continuous pole, phi = e^{aT}) against tau / T (delay in samples, d = floor), p = 5.
B. the sampled zero gamma2 / gamma1 (log) against a T: the draws of A with d <= p.
C. |x0| (log) against p, d uniform on 0..p.
D. assumptions broken or set far from the truth: d > p with and without a sub-sample fraction; phi against
   phi_min (phi < phi_min breaks Assumption 2, phi_min << phi keeps it); gamma1 + gamma2 (b from -25 to
   25) against gamma_min (b <= 0 or gamma1 + gamma2 < gamma_min break Assumption 3); theta0 far from the truth.
E. every sampled parameter at once, inside Assumptions 1-3 (d <= p): a, b, tau (as d and the sub-sample
   fraction eps), |x0|, P0 and p all random; the failure rate along each one (the others averaged over their
   ranges), and two maps that average nothing out of scale: b against a T, and P0 x0^2 (the RLS gain's scale)
   against p.
F. discrete plants (phi, gamma1, gamma2, d sampled directly, so the zero gamma2/gamma1 is independent of the
   delay, which a ZOH plant cannot give): the zero against d, the zero against phi, and the paired test of
   the zero claim (each draw with its zero stable and mirrored unstable, McNemar exact).

    python analyses/failure_regions.py [--quick] [--out DIR]
"""

from __future__ import annotations

import numpy as np

import jaxdelay as jd

import _common as C

P = 5
LN_PHI_MIN = float(np.log(jd.paper.PHI_MIN))


def sizes(quick: bool) -> dict:
    if quick:
        return dict(
            draws_A=1500,
            draws_C_rep=8,
            C_p=[1, 2, 3, 4],
            draws_D=40,
            theta_draws=30,
            draws_E=1500,
            draws_F=1200,
            pairs=200,
            n_steps=300,
            bins=8,
            phi0=[1.0, 20.0],
            psi0=[0.4],
        )
    return dict(
        draws_A=40000,
        draws_C_rep=160,
        C_p=list(range(1, 13)),
        draws_D=600,
        theta_draws=150,
        draws_E=20000,
        draws_F=12000,
        pairs=2000,
        n_steps=800,
        bins=16,
        phi0=[0.5, 1.0, 2.0, 5.0, 20.0, 100.0],
        psi0=[-1.0, 0.01, 0.1, 0.4, 3.0, 30.0],
    )


def failure_map(
    run, name, xv, yv, ok, xedges, yedges, *, xlabel, ylabel, title, lines=(), ylog=False, xlog=False, ycats=None
):
    """Failure rate per 2-D bin, drawn with the assumption boundaries in ``lines``; returns ``(n, k)``."""
    n, k = C.binned_rates(xv, yv, ok, xedges, yedges)
    fail = 1.0 - C.rate_grid(n, k)
    if ycats is not None:
        extent = (xedges[0], xedges[-1], -0.5, len(ycats) - 0.5)
        yticks = (range(len(ycats)), [f"{v:g}" for v in ycats])
    else:
        extent = (xedges[0], xedges[-1], yedges[0], yedges[-1])
        yticks = None
    fig, ax = C.heatmap(
        fail,
        xlabel=xlabel,
        ylabel=ylabel,
        cbar_label="failure rate (1 - converged fraction)",
        title=title,
        extent=extent,
        yticks=yticks,
        annotate=len(xedges) <= 13 and len(yedges) <= 13,
        counts=None,
    )
    for line in lines:
        kind, value, label = line
        if kind == "v":
            ax.axvline(value, color="#e8175d", lw=2, ls="--", label=label)
        elif kind == "h":
            ax.axhline(value, color="#ff7f00", lw=2, ls="--", label=label)
        else:  # one mark per category row: (xs, rows)
            ax.plot(*value, ls="none", marker="|", ms=22, mew=2.5, color="cyan", label=label)
    if lines:
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.11), fontsize=8, frameon=False, ncol=1)
    if ylog:
        ax.set_yticks(yedges[::2], [f"$10^{{{e:g}}}$" for e in yedges[::2]])
    if xlog:
        ax.set_xticks(xedges[::2], [f"$10^{{{e:g}}}$" for e in xedges[::2]])
    run.figure(fig, name)
    return n, k


def region_rates(run, key, results, regions: dict) -> None:
    """Converged rate (Wilson) and outcome counts of each named region mask."""
    out = {}
    ok, outcome = C.converged(results), results.columns["outcome"]
    for label, mask in regions.items():
        out[label] = {**C.rate_of(ok[mask]), "outcomes": C.outcome_counts(outcome[mask])}
        print(f"  {key} / {label}: converged {C.fmt_rate(out[label], 2)}; {out[label]['outcomes']}")
    run.report(key, out, text=f"{len(out)} regions (above)")


def slice_A_B(run, cfg, seed):
    r = C.study(
        seed=seed,
        n_steps=cfg["n_steps"],
        n_draws=cfg["draws_A"],
        plant={
            "a": {"uniform": [-15.0, 25.0]},
            "b": {"uniform": [5.0, 25.0]},
            "tau": {"uniform": [0.0, (P + 3) * C.T]},
        },
        regulator={"p": P},
    )
    c, ok = r.columns, C.converged(r)
    aT, tauT = c["a"] * C.T, c["tau"] / C.T
    nb = cfg["bins"]
    failure_map(
        run,
        "map_aT_vs_tau.png",
        tauT,
        aT,
        ok,
        np.linspace(0, P + 3, nb + 1),
        np.linspace(-1.5, 2.5, nb + 1),
        xlabel="tau / T (input delay, samples)",
        ylabel="a T (continuous pole x sample period)",
        title=f"A. failure rate, p = {P}, b ~ U[5, 25), x0 ~ U[-5, 5), {len(r)} draws, {cfg['n_steps']} steps",
        lines=[
            ("v", P + 1, "tau = (p+1) T: beyond it d > p (Assumption 1 broken)"),
            ("h", LN_PHI_MIN, "a T = ln phi_min: below it phi < phi_min (Assumption 2 broken)"),
        ],
    )
    inside = (c["d"] <= P) & (c["phi"] >= jd.paper.PHI_MIN)
    gsum = c["gamma1"] + c["gamma2"]
    region_rates(
        run,
        "A_regions",
        r,
        {
            "inside assumptions (d <= p, phi >= phi_min)": inside,
            "inside, a T in [-0.69, 0.5)": inside & (aT < 0.5),
            "inside, a T in [0.5, 1.5)": inside & (aT >= 0.5) & (aT < 1.5),
            "inside, a T in [1.5, 2.5)": inside & (aT >= 1.5),
            # b ~ U[5, 25) at every a, so the gain gamma1 + gamma2 = b (e^{aT} - 1) / a grows with a T: split it.
            "inside, a T in [0.5, 1.5), gamma1 + gamma2 < 2": inside & (aT >= 0.5) & (aT < 1.5) & (gsum < 2),
            "inside, a T in [0.5, 1.5), gamma1 + gamma2 >= 4": inside & (aT >= 0.5) & (aT < 1.5) & (gsum >= 4),
            "inside, a T < 0.5, gamma1 + gamma2 >= 2": inside & (aT < 0.5) & (gsum >= 2),
            "d = p + 1": (c["d"] == P + 1),
            "d >= p + 2": (c["d"] >= P + 2),
            "phi < phi_min, d <= p": (c["d"] <= P) & (c["phi"] < jd.paper.PHI_MIN),
        },
    )
    # The divergences inside the assumptions are the regulator's, not the kernel's: the plain-numpy loop
    # reference (jd.reference) diverges at the same step.
    checks = []
    for j in np.flatnonzero(inside & (c["outcome"] == jd.OUTCOMES.index("diverged")))[:3]:
        ref = jd.reference.simulate(
            c["phi"][j],
            c["gamma1"][j],
            c["gamma2"][j],
            int(c["d"][j]),
            P,
            c["x0"][j],
            int(c["diverge_step"][j]) + 5,
            phi_min=jd.paper.PHI_MIN,
            gamma_min=jd.paper.GAMMA_MIN,
            P0=jd.paper.P0,
        )["x"]
        with np.errstate(invalid="ignore"):
            bad = ~(np.abs(ref) <= 1e12)
        checks.append(
            {
                "draw": int(j),
                "a_T": float(aT[j]),
                "d": int(c["d"][j]),
                "phi": float(c["phi"][j]),
                "gamma1": float(c["gamma1"][j]),
                "gamma2": float(c["gamma2"][j]),
                "x0": float(c["x0"][j]),
                "kernel_diverge_step": int(c["diverge_step"][j]),
                "reference_diverge_step": int(np.argmax(bad)) if bad.any() else -1,
            }
        )
    run.report("A_diverged_inside_checked_against_reference", checks)
    # B: the sampled zero, from the draws of A that keep Assumptions 1-2.
    ratio = np.log10(np.maximum(c["gamma2"], 1e-300) / c["gamma1"])
    sel = inside & (c["gamma2"] > 0)
    failure_map(
        run,
        "map_zero_vs_aT.png",
        ratio[sel],
        aT[sel],
        ok[sel],
        np.linspace(-2, 2, nb + 1),
        np.linspace(LN_PHI_MIN, 2.5, nb + 1),
        xlabel=r"$\log_{10}(\gamma_2/\gamma_1)$ (sampled zero at $-\gamma_2/\gamma_1$)",
        ylabel="a T",
        xlog=False,
        title=f"B. failure rate vs sampled zero, d <= p = {P}, phi >= phi_min ({int(sel.sum())} draws)",
        lines=[("v", 0.0, "|zero| = 1: right of it the zero is unstable")],
    )
    region_rates(
        run,
        "B_regions",
        r,
        {
            "stable zero (gamma2 < gamma1)": sel & (ratio < 0),
            "unstable zero (gamma2 > gamma1)": sel & (ratio > 0),
            "unstable zero, a T < 0.5": sel & (ratio > 0) & (aT < 0.5),
            "stable zero, a T < 0.5": sel & (ratio < 0) & (aT < 0.5),
            "|zero| > 10": sel & (ratio > 1),
        },
    )


def slice_C(run, cfg, seed):
    ps = cfg["C_p"]
    r = C.study(
        seed=seed + 1,
        n_steps=cfg["n_steps"] + 400,
        plant=C.AROUND_PAPER,
        regulator={},
        x0={"log_uniform": [1e-4, 1e4]},
        grid={"replicates": cfg["draws_C_rep"], "p": ps, "d": list(range(0, max(ps) + 1))},
    )
    c, ok = r.columns, C.converged(r)
    sel = c["d"] <= c["p"]
    lx = np.log10(np.abs(c["x0"]))
    nb = cfg["bins"]
    failure_map(
        run,
        "map_x0_vs_p.png",
        lx[sel],
        c["p"][sel],
        ok[sel],
        np.linspace(-4, 4, nb + 1),
        np.arange(0.5, max(ps) + 1.5),
        xlabel=r"$|x_0|$ (log scale)",
        ylabel="p (delay bound, steps); d uniform on 0..p",
        title=f"C. failure rate vs |x0| and p ({int(sel.sum())} draws, {cfg['n_steps'] + 400} steps)",
        xlog=True,
    )
    settle = c["settle_step"]
    by_x0 = {}
    for lo in (-4, -2, 0, 2):
        m = sel & (lx >= lo) & (lx < lo + 2)
        med = C.quantiles(settle[m & ok])
        by_x0[f"|x0| in [1e{lo}, 1e{lo + 2})"] = {
            "converged": C.rate_of(ok[m]),
            "settle_median": med[0],
            "settle_p90": med[1],
            "outcomes": np.bincount(c["outcome"][m], minlength=4),
        }
        print(
            f"  C / |x0| in [1e{lo}, 1e{lo + 2}): converged "
            f"{C.fmt_rate(by_x0[f'|x0| in [1e{lo}, 1e{lo + 2})']['converged'], 2)}, "
            f"settle median {med[0]}, p90 {med[1]}"
        )
    run.report("C_by_x0", by_x0, text="(above)")


def slice_D(run, cfg, seed):
    nd = cfg["draws_D"]
    # D1. d > p, with and without a sub-sample fraction (d = p + 1 with fraction 0 is still of the form (6)).
    fr = [0.0, 0.25, 0.5, 0.75]
    r = C.study(
        seed=seed + 2,
        n_steps=cfg["n_steps"],
        regulator={"p": P},
        plant={"a": C.AROUND_PAPER["a"], "b": C.AROUND_PAPER["b"]},
        grid={"replicates": nd // 2, "d": [P, P + 1, P + 2, P + 3], "delay_fraction": fr},
    )
    c, ok = r.columns, C.converged(r)
    out = {}
    for d in (P, P + 1, P + 2, P + 3):
        for f in fr:
            m = (c["d"] == d) & np.isclose(c["tau"], (d + f) * C.T)
            out[f"d={d},fraction={f:g}"] = C.rate_of(ok[m])
    run.report("D1_d_beyond_p", out, text="; ".join(f"{k}: {100 * v['rate']:.0f}%" for k, v in out.items()))
    grid = np.array([[out[f"d={d},fraction={f:g}"]["rate"] for d in (P, P + 1, P + 2, P + 3)] for f in fr])
    fig, ax = C.heatmap(
        1 - grid,
        xlabel="plant delay d (steps), p = 5",
        ylabel="sub-sample delay fraction (tau/T - d)",
        cbar_label="failure rate (1 - converged fraction)",
        kind="rate",
        title=f"D1. d beyond the bound p = {P} ({nd // 2} draws per cell)",
        xticks=(range(4), [P, P + 1, P + 2, P + 3]),
        yticks=(range(len(fr)), [f"{f:g}" for f in fr]),
    )
    run.figure(fig, "map_d_beyond_p.png")

    # D2. phi against phi_min.
    phi_mins = [0.01, 0.05, 0.2, 0.5, 0.8, 1.0, 1.2]
    r = C.study(
        seed=seed + 3,
        n_steps=cfg["n_steps"],
        regulator={"p": P},
        plant={
            "a": {"uniform": [-15.0, 5.0]},
            "b": C.AROUND_PAPER["b"],
            "d": {"integers": [0, P]},
            "delay_fraction": C.AROUND_PAPER["delay_fraction"],
        },
        grid={"replicates": nd * 2, "phi_min": phi_mins},
    )
    c, ok = r.columns, C.converged(r)
    yi = np.searchsorted(phi_mins, c["phi_min"])
    xedges = np.linspace(0.2, 1.7, 13)
    failure_map(
        run,
        "map_phi_vs_phi_min.png",
        c["phi"],
        yi,
        ok,
        xedges,
        np.arange(-0.5, len(phi_mins)),
        xlabel=r"true $\phi = e^{aT}$",
        ylabel=r"$\phi_{min}$ given to L (19)",
        ycats=phi_mins,
        title=f"D2. failure rate, phi vs phi_min, d <= p = {P} ({nd * 2} draws per phi_min)",
        lines=[
            (
                "curve",
                (np.clip(phi_mins, 0.2, 1.7), np.arange(len(phi_mins))),
                "phi = phi_min (mark per row): left of it phi < phi_min, Assumption 2 broken",
            )
        ],
    )
    region_rates(
        run,
        "D2_regions",
        r,
        {
            "phi >= phi_min, phi_min = 0.5 (paper default)": (c["phi"] >= c["phi_min"]) & (c["phi_min"] == 0.5),
            "phi >= phi_min, phi_min <= 0.05 (far below)": (c["phi"] >= c["phi_min"]) & (c["phi_min"] <= 0.05),
            "phi >= phi_min, all": c["phi"] >= c["phi_min"],
            "phi < phi_min (broken)": c["phi"] < c["phi_min"],
            "phi < phi_min, phi >= 0.9 phi_min": (c["phi"] < c["phi_min"]) & (c["phi"] >= 0.9 * c["phi_min"]),
            "phi < 0.7 phi_min": c["phi"] < 0.7 * c["phi_min"],
        },
    )

    # D3. gamma1 + gamma2 (b from -25 to 25) against gamma_min.
    gamma_mins = [1e-4, 1e-2, 0.1, 0.5, 1.0, 2.0, 5.0]
    r = C.study(
        seed=seed + 4,
        n_steps=cfg["n_steps"],
        regulator={"p": P},
        plant={
            "a": C.AROUND_PAPER["a"],
            "b": {"uniform": [-25.0, 25.0]},
            "d": {"integers": [0, P]},
            "delay_fraction": C.AROUND_PAPER["delay_fraction"],
        },
        grid={"replicates": nd * 2, "gamma_min": gamma_mins},
    )
    c, ok = r.columns, C.converged(r)
    gsum = c["gamma1"] + c["gamma2"]
    yi = np.searchsorted(gamma_mins, c["gamma_min"])
    failure_map(
        run,
        "map_gamma_vs_gamma_min.png",
        gsum,
        yi,
        ok,
        np.linspace(-3, 3, 13),
        np.arange(-0.5, len(gamma_mins)),
        xlabel=r"true $\gamma_1 + \gamma_2$ (b from -25 to 25, T = 0.1)",
        ylabel=r"$\gamma_{min}$ given to L (22)",
        ycats=gamma_mins,
        title=f"D3. failure rate, gamma1 + gamma2 vs gamma_min, d <= p = {P}",
        lines=[
            ("v", 0.0, "b = 0: left of it b < 0 (Assumption 3 broken for any gamma_min)"),
            (
                "curve",
                (np.clip(gamma_mins, -3, 3), np.arange(len(gamma_mins))),
                "gamma1 + gamma2 = gamma_min (mark per row): left of it Assumption 3 broken",
            ),
        ],
    )
    region_rates(
        run,
        "D3_regions",
        r,
        {
            "b > 0, gamma1 + gamma2 >= gamma_min": (gsum > 0) & (gsum >= c["gamma_min"]),
            "b > 0, gamma1 + gamma2 >= gamma_min, gamma_min <= 1e-2": (gsum >= c["gamma_min"])
            & (c["gamma_min"] <= 1e-2)
            & (gsum > 0),
            "b > 0, gamma1 + gamma2 < gamma_min (gamma_min too large)": (gsum > 0) & (gsum < c["gamma_min"]),
            "b < 0": gsum < 0,
        },
    )

    # D4. theta0 far from the truth (the truth: phi about 1.05, two psi about 0.5-2.5, the rest 0).
    phi0s, psi0s = cfg["phi0"], cfg["psi0"]
    rates = np.full((len(psi0s), len(phi0s)), np.nan)
    table = {}
    for i, psi0 in enumerate(psi0s):
        for j, phi0 in enumerate(phi0s):
            r = C.study(
                seed=seed + 5,
                n_steps=cfg["n_steps"],
                n_draws=cfg["theta_draws"],
                plant={**C.AROUND_PAPER, "d": {"integers": [0, P]}},
                regulator={"p": P, "theta0": [phi0] + [psi0] * (P + 2)},
            )
            ok = C.converged(r)
            rates[i, j] = 1 - ok.mean()
            table[f"phi0={phi0:g},psi0={psi0:g}"] = C.rate_of(ok)
    run.report("D4_theta0", table, text="; ".join(f"{k}: {100 * v['rate']:.0f}%" for k, v in table.items()))
    fig, ax = C.heatmap(
        rates,
        xlabel=r"$\hat\phi_0$ (initial estimate of $\phi$; L lifts it to $\geq$ 0.5)",
        ylabel=r"$\hat\psi_{j,0}$ (every initial $\psi$ estimate; $\leq 0$: reset (22))",
        cbar_label="failure rate (1 - converged fraction)",
        kind="rate",
        title=f"D4. theta0 far from the truth, d <= p = {P} ({cfg['theta_draws']} draws per cell; "
        "same plants in every cell)",
        xticks=(range(len(phi0s)), [f"{v:g}" for v in phi0s]),
        yticks=(range(len(psi0s)), [f"{v:g}" for v in psi0s]),
    )
    if 0.5 in phi0s and 0.4 in psi0s:
        ax.plot(
            [phi0s.index(0.5)],
            [psi0s.index(0.4)],
            "s",
            ms=22,
            mfc="none",
            mec="#e8175d",
            mew=2.5,
            ls="none",
            label="the paper's theta0 [0.1, 0.4, ..., 0.4] after L: [0.5, 0.4, ..., 0.4]",
        )
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.11), fontsize=8, frameon=False)
    run.figure(fig, "map_theta0.png")


def marginal_rates(values, ok, edges) -> list[dict]:
    """Converged rate (Wilson) of the draws in each bin ``[edges[i], edges[i+1])``."""
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (values >= lo) & (values < hi)
        out.append({"lo": float(lo), "hi": float(hi), **C.rate_of(~ok[m])})
    return out


def marginals_figure(marginals: dict, title: str):
    """One panel per sampled parameter: the failure rate per bin with its Wilson 95% interval."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 6.5), layout="constrained")
    axes = fig.subplots(2, (len(marginals) + 1) // 2).ravel()
    for ax, (name, (rows, xlabel)) in zip(axes, marginals.items(), strict=False):
        mid = np.array([(r["lo"] + r["hi"]) / 2 for r in rows])
        f = np.array([[r["rate"] if r["n"] else np.nan, r["low"], r["high"]] for r in rows]) * 100
        ax.errorbar(mid, f[:, 0], yerr=np.abs(f[:, 1:].T - f[:, 0]), fmt="o-", capsize=3)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("failure rate, % (Wilson 95%)")
        ax.set_title(name, fontsize=9)
        ax.set_ylim(0, max(5.0, 1.1 * np.nanmax(f)))  # from zero: a flat dependence must look flat
        ax.grid(alpha=0.3)
    for ax in axes[len(marginals) :]:
        ax.set_visible(False)
    fig.suptitle(title, fontsize=10)
    return fig


def slice_E(run, cfg, seed):
    """Every sampled parameter at once: a, b, tau, x0, P0, p random, d <= p kept."""
    r = C.study(
        seed=seed + 6,
        n_steps=cfg["n_steps"],
        n_draws=cfg["draws_E"],
        plant={"a": {"uniform": [-5.0, 15.0]}, "b": {"uniform": [1.0, 30.0]}, "tau": {"uniform": [0.0, 1.3]}},
        x0={"log_uniform": [1e-3, 1e3]},
        regulator={"p": {"integers": [1, 12]}, "P0": {"log_uniform": [0.1, 100.0]}},
    )
    c, ok = r.columns, C.converged(r)
    inside = (c["d"] <= c["p"]) & (c["phi"] >= jd.paper.PHI_MIN)
    c = {k: v[inside] for k, v in c.items()}
    ok = ok[inside]
    aT, lx, lP0 = c["a"] * C.T, np.log10(np.abs(c["x0"])), np.log10(c["P0"])
    scale = np.log10(c["P0"] * c["x0"] ** 2)
    marg = {
        "a T (phi = e^{aT})": (marginal_rates(aT, ok, np.linspace(-0.5, 1.5, 9)), "a T"),
        "b (gain; gamma1 + gamma2 about b T)": (marginal_rates(c["b"], ok, np.linspace(1, 30, 9)), "b"),
        "d (whole-step delay)": (marginal_rates(c["d"], ok, np.arange(-0.5, 13)), "d (steps)"),
        "eps / T (sub-sample fraction)": (marginal_rates(c["tau"] / C.T - c["d"], ok, np.linspace(0, 1, 6)), "eps / T"),
        "|x0|": (marginal_rates(lx, ok, np.linspace(-3, 3, 7)), "log10 |x0|"),
        "P0": (marginal_rates(lP0, ok, np.linspace(-1, 2, 7)), "log10 P0"),
        "p (delay bound)": (marginal_rates(c["p"], ok, np.arange(0.5, 13)), "p (steps)"),
        "P0 x0^2 (scale of the RLS gain)": (marginal_rates(scale, ok, np.linspace(-7, 8, 11)), "log10 P0 x0^2"),
    }
    run.report("E_setup", {"draws_inside": int(inside.sum()), "draws": len(r)})
    run.report("E_marginals", {k: v[0] for k, v in marg.items()}, text="(figure map_every_parameter.png)")
    run.figure(
        marginals_figure(
            marg,
            f"E. failure rate along each sampled parameter, d <= p, phi >= phi_min ({int(inside.sum())} draws; "
            "a in [-5, 15), b in [1, 30), tau in [0, 1.3) s, |x0| and P0 log-uniform, p in 1..12, T = 0.1)",
        ),
        "map_every_parameter.png",
    )
    nb = cfg["bins"]
    failure_map(
        run,
        "map_b_vs_aT.png",
        c["b"],
        aT,
        ok,
        np.linspace(1, 30, nb + 1),
        np.linspace(-0.5, 1.5, nb + 1),
        xlabel="b (continuous gain)",
        ylabel="a T",
        title=f"E. failure rate, b against a T (d <= p, all else random; {ok.size} draws)",
    )
    failure_map(
        run,
        "map_P0x0sq_vs_p.png",
        scale,
        c["p"],
        ok,
        np.linspace(-7, 8, nb + 1),
        np.arange(0.5, 13),
        xlabel=r"$\log_{10} P_0 x_0^2$ (scale of the first RLS steps)",
        ylabel="p (delay bound, steps), d <= p",
        title=f"E. failure rate, P0 x0^2 against p (all else random; {ok.size} draws)",
    )
    bands = {}
    for lo, hi in ((-7, -2), (-2, 0), (0, 2), (2, 8)):
        m = (scale >= lo) & (scale < hi)
        settle = C.quantiles(c["settle_step"][m & ok])[0]
        bands[f"log10 P0 x0^2 in [{lo}, {hi})"] = {**C.rate_of(~ok[m]), "settle_median": settle}
    run.report("E_by_P0_x0sq", bands, text="; ".join(f"{k}: failed {C.fmt_rate(v)}" for k, v in bands.items()))


def slice_F(run, cfg, seed):
    """Discrete plants: the zero gamma2 / gamma1 independent of the delay d."""
    r = C.study(
        seed=seed + 7,
        n_steps=cfg["n_steps"],
        n_draws=cfg["draws_F"],
        plant={
            "phi": {"uniform": [0.5, 3.0]},
            "gamma1": {"log_uniform": [0.05, 5.0]},
            "gamma2": {"log_uniform": [0.05, 5.0]},
            "d": {"integers": [0, P]},
        },
        regulator={"p": P},
    )
    c, ok = r.columns, C.converged(r)
    zero = np.log10(c["gamma2"] / c["gamma1"])
    nb = cfg["bins"]
    title = f"F. discrete plants, p = {P}, gamma1, gamma2 log-uniform [0.05, 5) ({len(r)} draws)"
    failure_map(
        run,
        "map_zero_vs_d.png",
        zero,
        c["d"],
        ok,
        np.linspace(-2, 2, nb + 1),
        np.arange(-0.5, P + 1),
        xlabel=r"$\log_{10}(\gamma_2/\gamma_1)$ (zero at $-\gamma_2/\gamma_1$; right of 0 unstable)",
        ylabel="d (delay, steps), independent of the zero",
        title=title + ", phi in [0.5, 3)",
        lines=[("v", 0.0, "|zero| = 1")],
    )
    failure_map(
        run,
        "map_zero_vs_phi.png",
        zero,
        c["phi"],
        ok,
        np.linspace(-2, 2, nb + 1),
        np.linspace(0.5, 3.0, nb + 1),
        xlabel=r"$\log_{10}(\gamma_2/\gamma_1)$",
        ylabel=r"$\phi$",
        title=title + ", d in 0..5",
        lines=[("v", 0.0, "|zero| = 1")],
    )
    region_rates(
        run,
        "F_regions",
        r,
        {
            f"phi {band}, {side} zero": in_band & sel
            for band, in_band in (("< 1.5", c["phi"] < 1.5), (">= 1.5", c["phi"] >= 1.5))
            for side, sel in (("stable", zero < 0), ("unstable", zero > 0))
        },
    )
    # The paired test: the same draws (phi, d, x0, gamma1 + gamma2) with the zero stable and mirrored.
    rng = np.random.default_rng(seed + 8)
    n = cfg["pairs"]
    config = jd.RegulatorConfig(p=P, phi_min=jd.paper.PHI_MIN, gamma_min=jd.paper.GAMMA_MIN, P0=jd.paper.P0)
    out = {}
    for name, (lo, hi) in (("phi in [1, 1.65)", (1.0, 1.65)), ("phi in [1.65, 4.5)", (1.65, 4.5))):
        pairs = dict(
            phi=rng.uniform(lo, hi, n),
            gamma1=np.exp(rng.uniform(np.log(0.05), np.log(5.0), n)),
            gamma2=np.exp(rng.uniform(np.log(0.05), np.log(5.0), n)),
            d=rng.integers(0, P + 1, n),
            x0=rng.uniform(-5.0, 5.0, n),
        )
        out[name] = C.paired_zero_test(**pairs, config=config, n_steps=cfg["n_steps"])
        print(f"  F paired / {name}: {C.fmt_pairs(out[name])}")
    run.report("F_paired_zero", out, text="(above)")


def main(argv=None) -> int:
    args = C.parse_args(__doc__.splitlines()[0], argv)
    run = C.Run("failure_regions", args)
    cfg = sizes(args.quick)
    run.report("setup", cfg)
    slice_A_B(run, cfg, args.seed)
    slice_C(run, cfg, args.seed)
    slice_D(run, cfg, args.seed)
    slice_E(run, cfg, args.seed)
    slice_F(run, cfg, args.seed)
    run.finish()
    return 0


if __name__ == "__main__":
    C.main_guard(main)
