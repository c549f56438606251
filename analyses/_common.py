"""Helpers shared by the analyses scripts: command line, output files, sweeps, statistics and heatmaps.

Every script is run as ``python analyses/NAME.py [--quick] [--out DIR]``; this module is imported from the
script's own folder (``sys.path[0]``), so it needs no installation beyond jaxdelay itself. A ``--quick`` run
writes to ``analyses/quick/`` (git-ignored), never to the published ``analyses/figures/``, and its figures
say so in their title.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm, Normalize  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Patch, Rectangle  # noqa: E402

import jaxdelay as jd  # noqa: E402
from jaxdelay import plots  # noqa: E402
from jaxdelay.loop import metrics  # noqa: E402
from jaxdelay.study import stats  # noqa: E402

#: Where the figures and the JSON of numbers go by default (the README shows the PNGs from here).
DEFAULT_OUT = Path(__file__).resolve().parent / "figures"
#: Where a ``--quick`` run writes by default (git-ignored): a smoke test must not replace the published outputs.
QUICK_OUT = Path(__file__).resolve().parent / "quick"
#: The first line of every quick figure's title.
QUICK_MARK = "QUICK RUN (--quick): a small smoke-test version, not the published numbers"
DPI = 120
CONVERGED = jd.OUTCOMES.index("converged")

#: The continuous-time plant neighbourhood of the package's default study, around the paper's example:
#: a ~ U[0, 1) (phi = e^{aT} in [1, 1.105), the paper's 1.05), b ~ U[5, 25) (gamma1 + gamma2 about bT in
#: [0.5, 2.6), the paper's 2.1), sub-sample delay fraction ~ U[0, 1) (so both gamma1, gamma2 > 0 and the
#: sampled zero -gamma2/gamma1 anywhere on the negative axis), x0 ~ U[-5, 5) (the paper's 2), T = 0.1.
T = 0.1
#: The sweeps' classes as every script counts them: settled to SETTLE_TOL |x0|, diverged past DIVERGENCE_BOUND.
SETTLE_TOL = 1e-3
DIVERGENCE_BOUND = 1e12
AROUND_PAPER = {
    "a": {"uniform": [0.0, 1.0]},
    "b": {"uniform": [5.0, 25.0]},
    "delay_fraction": {"uniform": [0.0, 1.0]},
}
X0_AROUND_PAPER = {"uniform": [-5.0, 5.0]}
#: The paper's regulator settings (P0 = 5 I, theta0 = [0.1, 0.4, ...]) and the package's defaults where the
#: paper is silent (phi_min = 0.5, gamma_min = 0.01, k0 = 0).
PAPER_REGULATOR = {"phi_min": jd.paper.PHI_MIN, "gamma_min": jd.paper.GAMMA_MIN, "P0": jd.paper.P0, "k0": jd.paper.K0}


# --- command line and output -------------------------------------------------------------------------


def parse_args(description: str, argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a small version (seconds) for the smoke test")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"directory for the figures and the JSON (default: {DEFAULT_OUT}; with --quick {QUICK_OUT})",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of every random draw")
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = QUICK_OUT if args.quick else DEFAULT_OUT
    elif args.quick and args.out.resolve() == DEFAULT_OUT:
        parser.error(f"--quick never writes to the published {DEFAULT_OUT}; omit --out (quick runs go to {QUICK_OUT})")
    return args


class Run:
    """One script run: its output directory, the numbers it reports (printed and saved as JSON) and its clock.

    ``jd.use_cpu_devices`` is called here, before JAX computes anything: one XLA CPU device per core, so a
    sweep uses both cores of the machine.
    """

    def __init__(self, name: str, args: argparse.Namespace):
        self.name = name
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.start = time.perf_counter()
        self.numbers: dict = {}
        self.figures: list[str] = []
        jd.use_cpu_devices(max(1, min(2, os.cpu_count() or 1)))
        flags = " --quick" if args.quick else ""
        self.command = f"python analyses/{name}.py{flags} --seed {args.seed}"
        print(f"# {self.command}  (jaxdelay {jd.__version__})", flush=True)

    def figure(self, fig: Figure, filename: str) -> Path:
        """Save ``fig`` as ``out/filename`` at the report's resolution; a quick run's title starts with
        ``QUICK_MARK``."""
        if self.args.quick:
            fig.suptitle(f"{QUICK_MARK}\n{fig.get_suptitle()}".strip(), fontsize=10)
        path = plots.save(fig, self.out / filename, dpi=DPI)
        self.figures.append(filename)
        print(f"wrote {path}", flush=True)
        return path

    def report(self, key: str, value, text: str | None = None):
        """Record a number (JSON-able: numbers, strings, lists, dicts) under ``key`` and print it."""
        self.numbers[key] = _plain(value)
        print(f"{key}: {text if text is not None else _short(self.numbers[key])}", flush=True)
        return value

    def finish(self) -> Path:
        wall = time.perf_counter() - self.start
        payload = {
            "script": self.name,
            "command": self.command,
            "quick": bool(self.args.quick),
            "seed": self.args.seed,
            "jaxdelay_version": jd.__version__,
            "wall_time_s": round(wall, 1),
            "figures": self.figures,
            "numbers": self.numbers,
        }
        path = self.out / f"{self.name}.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(payload, indent=1, allow_nan=False) + "\n")
        tmp.replace(path)
        print(f"wrote {path}\ndone in {wall:.1f} s", flush=True)
        return path


def _plain(value):
    """``value`` with numpy scalars and arrays turned into Python numbers and lists, NaN into None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return None if not np.isfinite(value) else float(value)
    return value


def _short(value) -> str:
    text = json.dumps(value)
    return text if len(text) <= 300 else text[:297] + "..."


# --- sweeps --------------------------------------------------------------------------------------------


def sweep(spec: dict) -> jd.Results:
    """Run a sweep spec given as a dict (``jd.SweepSpec.from_dict``), in memory, without a progress bar."""
    return jd.run_sweep(jd.SweepSpec.from_dict(spec), None, progress=False)


def study(
    *,
    seed: int,
    n_steps: int,
    plant: dict,
    regulator: dict,
    grid: dict | None = None,
    n_draws: int | None = None,
    x0=None,
    settle_tol: float = SETTLE_TOL,
) -> jd.Results:
    """A sweep around the paper's example with the given overrides (see ``AROUND_PAPER``)."""
    spec = {
        "seed": seed,
        "n_steps": n_steps,
        "T": T,
        "x0": X0_AROUND_PAPER if x0 is None else x0,
        "plant": plant,
        "regulator": {k: v for k, v in {**PAPER_REGULATOR, **regulator}.items() if k not in (grid or {})},
        "metrics": {"settle_tol": settle_tol, "divergence_bound": DIVERGENCE_BOUND},
    }
    if grid is not None:
        spec["grid"] = grid
    if n_draws is not None:
        spec["n_draws"] = n_draws
    return sweep(spec)


def converged(results: jd.Results) -> np.ndarray:
    return results.columns["outcome"] == CONVERGED


def outcome_counts(outcome) -> dict:
    """``{name: count}`` over ``jd.OUTCOMES`` of an ``outcome`` column (or a selection of it)."""
    counts = np.bincount(np.asarray(outcome, dtype=np.int64), minlength=len(jd.OUTCOMES))
    return {name: int(counts[i]) for i, name in enumerate(jd.OUTCOMES)}


def outcome_name(x: np.ndarray) -> np.ndarray:
    """Per trajectory (last axis steps): "diverged" (|x| past DIVERGENCE_BOUND max(1, |x0|) or non-finite),
    "converged" (settled to SETTLE_TOL |x0| within the horizon), else "not_settled": the sweeps' classes, from a
    full run."""
    with np.errstate(invalid="ignore"):
        bounded = np.all(np.abs(x) <= DIVERGENCE_BOUND * np.maximum(1.0, np.abs(x[..., :1])), axis=-1)
    settled = metrics.settle_step(x, SETTLE_TOL) >= 0
    return np.where(~bounded, "diverged", np.where(settled, "converged", "not_settled"))


def simulated_converged(plant: jd.DiscretePlant, config: jd.RegulatorConfig, x0, n_steps: int, batch: int = 512):
    """Whether each draw of a batch converged, from ``jd.simulate`` run ``batch`` draws at a time (the full
    trajectories of a large batch would not fit in memory); the last batch is padded to keep one kernel."""
    x0 = np.asarray(x0, dtype=float)
    n = x0.size
    ok = np.empty(n, dtype=bool)
    for start in range(0, n, batch):
        idx = np.arange(start, start + batch) % n
        part = jd.DiscretePlant(*(np.asarray(f)[idx] for f in plant))
        keep = min(batch, n - start)
        ok[start : start + keep] = outcome_name(jd.simulate(part, config, x0[idx], n_steps).x)[:keep] == "converged"
    return ok


def paired_zero_test(phi, gamma1, gamma2, d, x0, config: jd.RegulatorConfig, n_steps: int) -> dict:
    """The zero claim as a paired test: each draw run with its sampled zero -gamma2/gamma1 inside the unit
    circle (the larger gamma first) and mirrored outside it (gamma1 <-> gamma2, |zero| -> 1/|zero|), with the
    same phi, d, x0 and gamma1 + gamma2; McNemar exact (``stats.mcnemar_exact``) on the pairs where exactly
    one of the two converged."""
    big, small = np.maximum(gamma1, gamma2), np.minimum(gamma1, gamma2)
    ok = {
        name: simulated_converged(jd.DiscretePlant(phi, first, second, d), config, x0, n_steps)
        for name, (first, second) in (("stable", (big, small)), ("unstable", (small, big)))
    }
    only_stable = int(np.sum(ok["stable"] & ~ok["unstable"]))
    only_unstable = int(np.sum(ok["unstable"] & ~ok["stable"]))
    return {
        "stable_converged": rate_of(ok["stable"]),
        "unstable_converged": rate_of(ok["unstable"]),
        "only_stable_converged": only_stable,
        "only_unstable_converged": only_unstable,
        "mcnemar_p": stats.mcnemar_exact(only_stable, only_unstable),
    }


def fmt_pairs(z: dict) -> str:
    return (
        f"stable {fmt_rate(z['stable_converged'])} vs unstable {fmt_rate(z['unstable_converged'])} converged; "
        f"discordant {z['only_stable_converged']} (stable only) vs {z['only_unstable_converged']} (unstable only), "
        f"McNemar exact p = {z['mcnemar_p']:.3g}"
    )


# --- statistics ----------------------------------------------------------------------------------------


def rate(successes, n) -> dict:
    """``{"k", "n", "rate", "low", "high"}``: a proportion with its Wilson 95% interval (jaxdelay.study.stats)."""
    k, n = int(successes), int(n)
    low, high = stats.wilson_interval(k, n)
    return {"k": k, "n": n, "rate": k / n if n else None, "low": low, "high": high}


def rate_of(mask) -> dict:
    mask = np.asarray(mask, dtype=bool)
    return rate(int(mask.sum()), mask.size)


def fmt_rate(r: dict, digits: int = 1) -> str:
    if r["n"] == 0:
        return "- (n = 0)"
    return (
        f"{100 * r['rate']:.{digits}f}% [{100 * r['low']:.{digits}f}, {100 * r['high']:.{digits}f}] ({r['k']}/{r['n']})"
    )


def spearman(x, y) -> float | None:
    """Spearman rank correlation (average ranks for ties), ``None`` with fewer than 3 points or no spread."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    rx, ry = _ranks(x), _ranks(y)
    return float(np.corrcoef(rx, ry)[0, 1])


def _ranks(v: np.ndarray) -> np.ndarray:
    order = np.argsort(v, kind="stable")
    ranks = np.empty(v.size)
    ranks[order] = np.arange(v.size)
    for value in np.unique(v):  # average the ranks of ties
        tie = v == value
        ranks[tie] = ranks[tie].mean()
    return ranks


def quantiles(values, qs=(0.5, 0.9)):
    """The ``qs`` quantiles of ``values`` (``None`` each when there are none)."""
    values = np.asarray(values)
    return [stats.quantile(values, q) for q in qs]


def binned_rates(xv, yv, ok, xedges, yedges):
    """Counts of draws and of ``ok`` draws per 2-D bin: ``(n[ny, nx], k[ny, nx])``; values outside are dropped."""
    ix = np.digitize(xv, xedges) - 1
    iy = np.digitize(yv, yedges) - 1
    inside = (ix >= 0) & (ix < len(xedges) - 1) & (iy >= 0) & (iy < len(yedges) - 1)
    shape = (len(yedges) - 1, len(xedges) - 1)
    n = np.zeros(shape, dtype=np.int64)
    k = np.zeros(shape, dtype=np.int64)
    np.add.at(n, (iy[inside], ix[inside]), 1)
    np.add.at(k, (iy[inside], ix[inside]), np.asarray(ok)[inside].astype(np.int64))
    return n, k


# --- figures -------------------------------------------------------------------------------------------


def heatmap(
    values,
    *,
    xlabel: str,
    ylabel: str,
    cbar_label: str,
    title: str,
    xticks=None,
    yticks=None,
    extent=None,
    kind: str = "rate",
    annotate: bool | None = None,
    fmt=None,
    figsize=(7.5, 5.8),
    counts=None,
):
    """A heatmap of ``values[ny, nx]`` (NaN = no value, hatched) on its own ``Figure``; returns ``(fig, ax)``.

    ``kind``: ``"rate"`` (colour scale fixed to [0, 1]), ``"step"`` (linear from 0) or ``"log"``. With
    ``extent = (x0, x1, y0, y1)`` the cells cover that rectangle (continuous axes); otherwise cell ``(i, j)``
    sits at ``(j, i)`` and ``xticks``/``yticks`` are ``(positions, labels)``. ``counts[ny, nx]``, if given,
    is written under each annotated value as ``n = ...``.
    """
    values = np.asarray(values, dtype=float)
    ny, nx = values.shape
    finite = values[np.isfinite(values)]
    if kind == "rate":
        norm = Normalize(0.0, 1.0)
    elif kind == "step":
        norm = Normalize(0.0, float(finite.max()) if finite.size and finite.max() > 0 else 1.0)
    else:
        pos = finite[finite > 0]
        lo, hi = (float(pos.min()), float(pos.max())) if pos.size else (1.0, 10.0)
        norm = LogNorm(lo, hi if hi > lo else lo * 10)
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad=(0, 0, 0, 0))
    fig = Figure(figsize=figsize, layout="constrained")
    ax = fig.add_subplot()
    if extent is None:
        extent_ = (-0.5, nx - 0.5, -0.5, ny - 0.5)
    else:
        extent_ = extent
    ax.add_patch(
        Rectangle(
            (extent_[0], extent_[2]),
            extent_[1] - extent_[0],
            extent_[3] - extent_[2],
            facecolor="0.88",
            edgecolor="0.62",
            hatch="///",
            linewidth=0.0,
            zorder=0,
        )
    )
    image = ax.imshow(
        np.ma.masked_invalid(values),
        cmap=cmap,
        norm=norm,
        origin="lower",
        aspect="auto",
        interpolation="nearest",
        extent=extent_,
        zorder=1,
    )
    ax.set_xlim(extent_[0], extent_[1])
    ax.set_ylim(extent_[2], extent_[3])
    if xticks is not None:
        ax.set_xticks(*xticks)
    if yticks is not None:
        ax.set_yticks(*yticks)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    if annotate is None:
        annotate = nx <= 16 and ny <= 16
    if annotate:
        fmt = fmt or (lambda v: f"{v:.2f}" if kind == "rate" else f"{v:.0f}")
        size = 8 if max(nx, ny) <= 10 else 6.5
        xs = np.linspace(extent_[0], extent_[1], 2 * nx + 1)[1::2]
        ys = np.linspace(extent_[2], extent_[3], 2 * ny + 1)[1::2]
        for i, j in zip(*np.nonzero(np.isfinite(values)), strict=True):
            r, g, b, _ = cmap(norm(values[i, j]))
            color = "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white"
            dy = 0.0
            if counts is not None:
                dy = 0.18 * (extent_[3] - extent_[2]) / ny
                ax.text(
                    xs[j],
                    ys[i] - dy,
                    f"n={counts[i, j]}",
                    ha="center",
                    va="center",
                    fontsize=size - 2,
                    color=color,
                    zorder=4,
                )
            ax.text(
                xs[j],
                ys[i] + dy * 0.6,
                fmt(values[i, j]),
                ha="center",
                va="center",
                fontsize=size,
                color=color,
                zorder=4,
            )
    cbar = fig.colorbar(image, ax=ax, pad=0.02)
    cbar.set_label(cbar_label)
    if np.any(~np.isfinite(values)):
        fig.legend(
            handles=[
                Patch(facecolor="0.88", edgecolor="0.62", hatch="///", label="no value (no draws or none converged)")
            ],
            loc="outside lower center",
            fontsize=8,
            frameon=False,
        )
    return fig, ax


def rate_grid(n, k) -> np.ndarray:
    """``k / n`` with NaN where ``n == 0``."""
    n = np.asarray(n, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.asarray(k) / np.where(n > 0, n, 1.0), np.nan)


def main_guard(main):
    """Run ``main`` and exit with its code (scripts call ``main_guard(main)`` under ``__name__ == "__main__"``)."""
    sys.exit(main() or 0)
