"""The ``jaxdelay`` command line: ``jaxdelay <command> [options]`` (also ``python -m jaxdelay``).

Commands:
    paper   re-run the paper's Section 4 example (Figs. 2-7): table of metrics and six PNG figures.
    sweep   run a Monte-Carlo study from a TOML spec (or the embedded default); save, plot, resume.
    show    print the summary of saved results.
    merge   join the shards of a multi-process sweep.
    falsify look for draws of a spec that break a requirement, and shrink the first one found.
    worst   search a spec's box for its worst plants by gradient ascent through the kernel.
    sobol   Sobol' sensitivity indices of failure and settling time over a spec's distributions (SALib).

Exit codes: 0 success; 2 a bad argument or spec, or a failed read or write (an unwritable ``--out``, a full
disk): one line on stderr, never a traceback (argparse errors, ``ValueError`` from the package and
``OSError`` alike); 130 interrupted (Ctrl-C: one line; a sweep keeps its finished chunks for ``--resume``);
1 ``falsify`` found a counterexample.

Adding a command: write ``_add_<name>(subparsers)`` that calls ``subparsers.add_parser(...)``, adds its
options and ``set_defaults(run=<function(args, out, err) -> int>)``, and append it to ``_COMMANDS``.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import re
import sys
import time
from pathlib import Path
from typing import TextIO

import numpy as np

from jaxdelay.loop import metrics
from jaxdelay.loop.simulate import simulate
from jaxdelay.model import paper

__all__ = ["main"]


class UsageError(Exception):
    """A bad command line, already formatted as ``prog: error: message``."""


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Adds "(default: ...)" to an option's help only where the help does not already state its default."""

    def _get_help_string(self, action):
        text = action.help or ""
        return text if "default" in text else super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser that raises ``UsageError`` instead of printing usage and exiting.

    ``main`` turns it into one line on stderr and exit code 2; subparsers inherit the class.
    """

    def error(self, message):
        raise UsageError(f"{self.prog}: error: {message} (see '{self.prog} --help')")


# --- argument types: each raises ArgumentTypeError, which argparse reports through error() ----------


def _whole_number_at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be a whole number >= {minimum}, got {text!r}")
        return value

    parse.__name__ = f"whole number >= {minimum}"
    return parse


_UNITS = {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}


def _byte_size(text: str) -> int:
    match = re.fullmatch(r"\s*(\d+(?:\.\d*)?)\s*([kmgt]?)i?b?\s*", text, re.IGNORECASE)
    value = float(match.group(1)) * _UNITS[match.group(2).lower()] if match else 0.0
    if not 1 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"must be a size such as 8G, 512M or 1000000 (bytes), got {text!r}")
    return int(value)


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


# --- jaxdelay paper ------------------------------------------------------------------------------------

#: The paper's figures: for each delay bound p, the figure numbers of (eta, u, x) and the delay of the
#: eta figure (d = p: "when d = 5 and p = 5", "when d = 10 and p = 10").
_PAPER_FIGURES = {5: (2, 3, 4), 10: (5, 6, 7)}


def _add_paper(subparsers) -> None:
    cmd = subparsers.add_parser(
        "paper",
        help="re-run the paper's Section 4 example (Figs. 2-7)",
        description=(
            "Simulate plant (45), x[k+1] = 1.05 x[k] + u[k-d] + 1.1 u[k-d-1] from x0 = 2 with P0 = 5 I and "
            "theta0 = [0.1, 0.4, ..., 0.4], for p = 5 (d = 0..5) and p = 10 (d = 5..10). Print a table of "
            "settling step, peak |x|, peak |u| and final |x| per case, and write six PNG figures "
            "fig2_eta_p5_d5.png .. fig7_x_p10.png."
        ),
        formatter_class=_HelpFormatter,
    )
    cmd.add_argument("--out", type=Path, default=Path("jaxdelay-out/paper"), help="directory for the figures")
    cmd.add_argument("--steps", type=_whole_number_at_least(1), default=400, help="horizon in steps")
    cmd.add_argument(
        "--tol",
        type=_non_negative_float,
        default=1e-8,
        help="settling tolerance, relative: a run has settled at k once |x_j| <= tol * |x0| for all j >= k",
    )
    cmd.set_defaults(run=_run_paper)


def _paper_groups() -> list[tuple[int, list[int]]]:
    """``paper.CASES`` grouped by p, in order: ``[(5, [0..5]), (10, [5..10])]``."""
    groups: dict[int, list[int]] = {}
    for p, d in paper.CASES:
        groups.setdefault(p, []).append(d)
    return list(groups.items())


def _format_table(p: int, ds: list[int], traj, steps: int, tol: float) -> list[str]:
    settle = np.atleast_1d(metrics.settle_step(traj.x, tol))
    peak_x = np.atleast_1d(metrics.peak_abs(traj.x))
    peak_u = np.atleast_1d(metrics.peak_abs(traj.u))
    final_x = np.atleast_1d(metrics.final_abs(traj.x))
    last = f"|x_{steps - 1}|"
    lines = [
        f"p = {p}, d = {ds[0]}..{ds[-1]}: {steps} steps from x0 = {paper.X0:g}; "
        f"settle = first k with |x_j| <= {tol:g} * |x0| for all j >= k (-1: not settled)",
        f"{'p':>3} {'d':>3} {'settle':>7} {'peak |x|':>11} {'peak |u|':>11} {last:>11}",
    ]
    for i, d in enumerate(ds):
        lines.append(f"{p:>3} {d:>3} {int(settle[i]):>7} {peak_x[i]:>11.4e} {peak_u[i]:>11.4e} {final_x[i]:>11.4e}")
    return lines


def _run_paper(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay import plots  # matplotlib only for the commands that draw

    start = time.perf_counter()
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"jaxdelay paper: error: cannot create --out {str(args.out)!r}: {exc.strerror or exc}", file=err)
        return 2
    settings = dict(x0=paper.X0, P0=paper.P0, theta0=None, phi_min=paper.PHI_MIN, gamma_min=paper.GAMMA_MIN)
    written: list[Path] = []
    for p, ds in _paper_groups():
        traj = simulate(paper.plant(np.asarray(ds)), paper.config(p), paper.X0, args.steps)
        for line in _format_table(p, ds, traj, args.steps, args.tol):
            print(line, file=out)
        print(file=out)

        fig_eta, fig_u, fig_x = _PAPER_FIGURES[p]
        window = plots.transient_window(traj.x)  # one window for the group's figures, set by x
        i_eta = ds.index(p) if p in ds else len(ds) - 1
        d_eta = ds[i_eta]

        def title(number: int, what: str, d, p=p) -> str:
            return f"Fig. {number}: {what}\n" + plots.settings_title(p=p, d=d, **settings)

        figures = [
            (
                f"fig{fig_eta}_eta_p{p}_d{d_eta}.png",
                plots.plot_eta(
                    traj.eta[i_eta],
                    traj.eta_hat[i_eta],
                    n_show=window,
                    title=title(fig_eta, r"$\eta_k$ and $\hat\eta_k$ converge to zero", d_eta),
                ),
            ),
            (
                f"fig{fig_u}_u_p{p}.png",
                plots.plot_inputs(
                    traj.u, ds, n_show=window, title=title(fig_u, r"control input $u_k$ for each delay $d$", ds)
                ),
            ),
            (
                f"fig{fig_x}_x_p{p}.png",
                plots.plot_states(
                    traj.x, ds, n_show=window, title=title(fig_x, r"state regulation $x_k$ for each delay $d$", ds)
                ),
            ),
        ]
        for name, (fig, _axes) in figures:
            try:
                written.append(plots.save(fig, args.out / name))
            except OSError as exc:
                print(f"jaxdelay paper: error: cannot write {str(args.out / name)!r}: {exc.strerror or exc}", file=err)
                return 2
    for path in written:
        print(f"wrote {path}", file=out)
    print(f"done in {time.perf_counter() - start:.1f} s", file=out)
    return 0


# --- jaxdelay sweep / show / merge ----------------------------------------------------------------------


def _add_sweep(subparsers) -> None:
    cmd = subparsers.add_parser(
        "sweep",
        help="run a Monte-Carlo robustness study (default: the embedded p x d study)",
        description=(
            "Draw plants and regulator settings from CONFIG.toml (or the embedded default study: a p x d grid "
            "with random a, b, delay fraction and x0 around the paper's example), run every draw through the "
            "regulator, and write DIR/results.npz, a settling-time heatmap and an outcome-rate plot. Finished "
            "chunks are saved as they complete, so an interrupted sweep continues with --resume."
        ),
        formatter_class=_HelpFormatter,
    )
    cmd.add_argument("config", nargs="?", type=Path, help="sweep spec (TOML); omit for the default study")
    cmd.add_argument("--out", type=Path, default=Path("jaxdelay-out/sweep"), help="output directory")
    cmd.add_argument(
        "--chunk-size",
        type=_whole_number_at_least(1),
        default=None,
        help="draws per device per kernel call (default: the resumed sweep's, else "
        "jaxdelay.study.sweep.default_chunk_size)",
    )
    _add_jax_arguments(cmd, devices_help="CPU devices, one core each (default: every core)")
    cmd.add_argument("--resume", action="store_true", help="continue the sweep already in --out")
    cmd.add_argument("--no-progress", action="store_true", help="no progress bar")
    cmd.add_argument(
        "--keep-trajectories",
        type=_index_list,
        default=None,
        metavar="I,J,...",
        help="draw indices whose full trajectories to keep in results.npz (default: none, or the resumed sweep's)",
    )
    cmd.add_argument(
        "--max-memory",
        type=_byte_size,
        default=None,
        metavar="SIZE",
        help="refuse the sweep if its estimated peak memory exceeds SIZE (e.g. 8G); it is always refused when it "
        "exceeds what the machine has available",
    )
    group = cmd.add_argument_group("several processes (jax.distributed)")
    group.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0's coordinator")
    group.add_argument("--num-processes", type=_whole_number_at_least(1), help="processes in the run")
    group.add_argument("--process-id", type=_whole_number_at_least(0), help="this process's index")
    cmd.add_argument(
        "--by",
        default=None,
        metavar="COLUMN",
        help="group the outcome-rate figure by this column, binned if it has many values, e.g. x0 or a "
        "(default: p - d, or the first grid axis)",
    )
    cmd.set_defaults(run=_run_sweep)


def _add_jax_arguments(cmd, devices_help: str) -> None:
    """The process-wide JAX settings the computing subcommands share (applied by ``_start_jax``)."""
    cmd.add_argument("--devices", type=_whole_number_at_least(1), default=None, help=devices_help)
    cmd.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not keep compiled kernels on disk (default: keep them in $JAXDELAY_CACHE_DIR, "
        "else ~/.cache/jaxdelay/xla, so the next run with the same shapes skips compiling)",
    )


def _index_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated draw indices, got {text!r}") from None
    if any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"draw indices must be >= 0, got {text!r}")
    return values


def _start_jax(args, default_devices: int | None) -> None:
    """Process-wide JAX setup, before JAX computes anything: compile cache, CPU devices, distributed runtime."""
    import jax

    from jaxdelay.study import devices

    distributed = tuple(getattr(args, name, None) for name in ("coordinator", "num_processes", "process_id"))
    if any(v is not None for v in distributed) and not all(v is not None for v in distributed):
        raise ValueError("--coordinator, --num-processes and --process-id go together")
    if not args.no_compile_cache:
        devices.enable_compilation_cache()
    count = args.devices or default_devices
    if count is not None:  # None: JAX's own default (one CPU device)
        devices.use_cpu_devices(count)
    if getattr(args, "coordinator", None) is not None:
        if args.process_id >= args.num_processes:
            raise ValueError(f"--process-id must be in [0, {args.num_processes - 1}], got {args.process_id}")
        jax.distributed.initialize(args.coordinator, num_processes=args.num_processes, process_id=args.process_id)


def _write_sweep_figures(results, out_dir: Path, out: TextIO, by: str | None = None) -> None:
    from jaxdelay import plots

    figures = []
    # With variants, each variant's rows are a sweep of their own: one set of figures each.
    for name in results.variant_names or [None]:
        rows = results if name is None else results.variant(name)
        suffix = "" if name is None else f"_{name}"
        if len(results.grid_axes) >= 2:
            figures.append((f"settle_heatmap{suffix}.png", plots.plot_grid_heatmap(rows, "settle_median")))
            figures.append((f"failure_heatmap{suffix}.png", plots.plot_grid_heatmap(rows, "failure_rate")))
        figures.append((f"outcome_rates{suffix}.png", plots.plot_outcome_rates(rows, by=by)))
    for name, (fig, _axes) in figures:
        print(f"wrote {plots.save(fig, out_dir / name)}", file=out)


def _report(results, out: TextIO, long: bool = False) -> None:
    meta = results.metadata
    names = results.variant_names
    rows = f"{len(results) // len(names)} draws x {len(names)} variants" if names else f"{len(results)} draws"
    print(
        f"{rows} x {meta.get('n_steps')} steps, seed {meta.get('seed')}, {meta.get('precision')}, "
        f"{len(meta.get('devices', []))} device(s), {meta.get('wall_time_s')} s",
        file=out,
    )
    from jaxdelay.study.summary import compact

    for name in names or [None]:
        if name is not None:
            print(f"\nvariant {name!r}:", file=out)
        summary = results.summary(variant=name)
        short = None if long else compact(summary)
        print(summary if short is None else short, file=out)


def _run_sweep(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay.study.spec import SweepSpec, default_spec
    from jaxdelay.study.sweep import run_sweep

    _start_jax(args, default_devices=os.cpu_count() or 1)
    spec = default_spec() if args.config is None else SweepSpec.from_toml(args.config)
    results = run_sweep(
        spec,
        args.out,
        chunk_size=args.chunk_size,
        resume=args.resume,
        progress=not args.no_progress,
        keep_trajectories=args.keep_trajectories,
        max_memory=args.max_memory,
    )
    if results.metadata["process_count"] > 1:
        print(
            f"wrote this process's shard to {args.out}; when every process is done: jaxdelay merge {args.out}", file=out
        )
        return 0
    _report(results, out)
    print(f"wrote {args.out / 'results.npz'}", file=out)
    _write_sweep_figures(results, args.out, out, args.by)
    return 0


def _add_show(subparsers) -> None:
    cmd = subparsers.add_parser("show", help="print the summary of saved sweep results")
    cmd.add_argument("path", type=Path, help="a sweep's output directory or its results.npz")
    cmd.add_argument(
        "--long", action="store_true", help="the per-cell table with Wilson intervals and quantiles, not the grid"
    )
    cmd.set_defaults(run=_run_show)


def _run_show(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay.study.results import load_results

    path = args.path / "results.npz" if args.path.is_dir() else args.path
    _report(load_results(path), out, long=args.long)
    return 0


def _add_merge(subparsers) -> None:
    cmd = subparsers.add_parser("merge", help="join the shards of a multi-process sweep into results.npz")
    cmd.add_argument("dir", type=Path, help="the sweep's output directory")
    cmd.set_defaults(run=_run_merge)


def _run_merge(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay.study.store import merge

    results = merge(args.dir)
    _report(results, out)
    print(f"wrote {args.dir / 'results.npz'}", file=out)
    _write_sweep_figures(results, args.dir, out)
    return 0


# --- jaxdelay compare ------------------------------------------------------------------------------------


def _add_compare(subparsers) -> None:
    from jaxdelay.study.compare import DEFAULT_METRIC

    cmd = subparsers.add_parser(
        "compare",
        help="paired comparisons of a sweep's [[variants]] on common draws",
        description="Per variant and grid cell, against the baseline variant: the median paired difference of a "
        "metric with its exact 95% sign-test interval, the shares of draws better / same / worse, and McNemar's "
        "exact test of failure. Writes compare_METRIC.json and compare_METRIC.png into DIR.",
    )
    cmd.add_argument("dir", type=Path, help="a sweep's output directory (with results.npz)")
    cmd.add_argument("--metric", default=DEFAULT_METRIC, help=f"the column compared (default: {DEFAULT_METRIC})")
    cmd.add_argument("--baseline", default=None, help="the baseline variant's name (default: the first variant)")
    cmd.set_defaults(run=_run_compare)


def _run_compare(args, out: TextIO, err: TextIO) -> int:
    import json

    from jaxdelay import plots
    from jaxdelay.study.results import load_results

    comparison = load_results(args.dir / "results.npz").compare(args.metric, args.baseline)
    print(comparison, file=out)
    path = args.dir / f"compare_{args.metric}.json"
    path.write_text(json.dumps(comparison.to_dict(), indent=1) + "\n")
    print(f"wrote {path}", file=out)
    fig, _ = plots.plot_comparison(comparison)
    print(f"wrote {plots.save(fig, args.dir / f'compare_{args.metric}.png')}", file=out)
    return 0


# --- one variant of a spec (falsify, worst, sobol) ----------------------------------------------------


def _add_variant_argument(cmd) -> None:
    cmd.add_argument(
        "--variant",
        metavar="NAME",
        default=None,
        help="for a spec with [[variants]]: run the spec with this variant applied (its controller, options "
        "and stress values), as a spec of its own",
    )


def _one_variant(spec, args):
    """The spec itself, or with ``--variant NAME`` that variant as a spec of its own."""
    return spec if args.variant is None else spec.variant_spec(args.variant)


# --- jaxdelay falsify ------------------------------------------------------------------------------------


def _add_falsify(subparsers) -> None:
    cmd = subparsers.add_parser(
        "falsify",
        help="search a spec's draws for one that violates a requirement, and shrink it",
        description=(
            "Run the draws of CONFIG.toml through the sweep engine, check the requirement on every draw's "
            "parameter and metric columns, and shrink the first draw that violates it to a simpler one that "
            "still does (smaller d and p, x0 rounded at the spec's magnitude, rounder parameters). Prints the "
            "minimal counterexample and a spec that reproduces it. Exit code 0: every draw satisfies the "
            "requirement; 1: a counterexample was found; 2: a bad spec or requirement."
        ),
        formatter_class=_HelpFormatter,
    )
    cmd.add_argument("config", type=Path, help="sweep spec (TOML): the region to search")
    cmd.add_argument(
        "--require",
        required=True,
        metavar="EXPR",
        help="what every draw must satisfy, e.g. 'settle_step <= 300 and settle_step >= 0', or in seconds "
        "'settle_time <= 1.5 and settle_time >= 0' (settle_step T; -1 where not settled): column names "
        "(parameters and metrics; outcome names such as converged are constants), numbers, + - * / // %% **, "
        "comparisons, and/or/not",
    )
    cmd.add_argument(
        "--max-draws", type=_whole_number_at_least(1), default=10_000, help="run at most this many of the spec's draws"
    )
    cmd.add_argument("--no-shrink", action="store_true", help="report the first violating draw as it is")
    cmd.add_argument(
        "--max-shrink-runs", type=_whole_number_at_least(0), default=8, help="engine runs to spend shrinking"
    )
    _add_variant_argument(cmd)
    _add_jax_arguments(cmd, devices_help="CPU devices to shard each run over, one core each (default: one)")
    cmd.set_defaults(run=_run_falsify)


def _run_falsify(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay.falsify import falsify
    from jaxdelay.study.spec import SweepSpec

    _start_jax(args, default_devices=None)
    try:
        text = args.config.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read {str(args.config)!r}: {exc.strerror or exc}") from None
    spec = _one_variant(SweepSpec.from_toml_text(text, str(args.config)), args)
    result = falsify(
        spec,
        args.require,
        max_draws=args.max_draws,
        shrink=not args.no_shrink,
        max_shrink_runs=args.max_shrink_runs,
        devices=args.devices or 1,
    )
    print(result.report(), file=out)
    return 1 if result.found else 0


# --- jaxdelay worst -------------------------------------------------------------------------------------


def _add_worst(subparsers) -> None:
    from jaxdelay.falsify.worst import OBJECTIVES

    cmd = subparsers.add_parser(
        "worst",
        help="search a spec's box for its worst plants by gradient ascent through the closed loop",
        description=(
            "Run a random batch of CONFIG.toml's draws, climb the objective from the worst of them by projected "
            "gradient ascent (optax's Adam) on every real quantity the spec draws from a range, holding d, p and "
            "k0, and re-run each plant found through the engine and the numpy reference to confirm it. Prints "
            "the worst plants with both values and a spec that reproduces the worst. Exit code 0 when the "
            "search ran, 2 for a bad spec or argument."
        ),
        formatter_class=_HelpFormatter,
    )
    cmd.add_argument("config", type=Path, help="sweep spec (TOML): the box to search")
    cmd.add_argument("--objective", choices=tuple(OBJECTIVES), default="log_peak_ratio", help="what to maximise")
    cmd.add_argument(
        "--budget", type=_whole_number_at_least(2), default=2000, help="simulations: random draws plus ascent steps"
    )
    cmd.add_argument("--starts", type=_whole_number_at_least(1), default=16, help="worst random draws to climb from")
    cmd.add_argument("--report", type=_whole_number_at_least(1), default=5, help="plants to confirm and print")
    cmd.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_variant_argument(cmd)
    _add_jax_arguments(cmd, devices_help="CPU devices for the random batch and the re-runs (default: one)")
    cmd.set_defaults(run=_run_worst)


def _run_worst(args, out: TextIO, err: TextIO) -> int:
    from tqdm.auto import tqdm

    from jaxdelay.falsify.worst import worst_case
    from jaxdelay.study.spec import SweepSpec

    _start_jax(args, default_devices=None)
    spec = _one_variant(SweepSpec.from_toml(args.config), args)
    bar = None

    def progress(iteration, n_iterations, worst):
        nonlocal bar
        if bar is None:
            bar = tqdm(total=n_iterations, desc="ascent steps", unit="step", file=err, disable=args.no_progress)
        bar.update(1)
        bar.set_postfix_str(f"worst {args.objective} {worst:.4g}")

    try:
        result = worst_case(
            spec,
            args.objective,
            args.budget,
            n_starts=args.starts,
            n_report=args.report,
            devices=args.devices or 1,
            progress=progress,
        )
    finally:
        if bar is not None:
            bar.close()
    print(result.report(), file=out)
    return 0


# --- jaxdelay sobol ---------------------------------------------------------------------------------------


def _power_of_two(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a power of 2 >= 4, got {text!r}") from None
    if value < 4 or value & (value - 1):
        raise argparse.ArgumentTypeError(f"must be a power of 2 >= 4, got {text!r}")
    return value


def _add_sobol(subparsers) -> None:
    cmd = subparsers.add_parser(
        "sobol",
        help="global sensitivity indices (Sobol' S1 and ST) of failure and settling time over a spec's distributions",
        description=(
            "Take every quantity of CONFIG.toml that has a distribution as a factor, run SALib's Saltelli sample "
            "of them (N (D + 2) draws for D factors; the spec's n_draws is not used) through the sweep engine, "
            "and print Sobol' first-order and total indices, with bootstrap intervals, of the failure indicator "
            "(not converged) and of log10(1 + settle step) (censored at the horizon where not converged). "
            "Writes DIR/sobol.json and the bar chart DIR/sobol.png. Needs SALib: pip install 'jaxdelay[gsa]'."
        ),
        formatter_class=_HelpFormatter,
    )
    cmd.add_argument("config", type=Path, help="sweep spec (TOML) without [grid] or [sensitivity]")
    cmd.add_argument("--n", type=_power_of_two, default=1024, help="SALib's base sample size N, a power of 2")
    cmd.add_argument("--seed", type=_whole_number_at_least(0), default=None, help="sample seed (default: the spec's)")
    cmd.add_argument("--out", type=Path, default=Path("jaxdelay-out/sobol"), help="output directory")
    _add_variant_argument(cmd)
    _add_jax_arguments(cmd, devices_help="CPU devices, one core each (default: every core)")
    cmd.set_defaults(run=_run_sobol)


def _run_sobol(args, out: TextIO, err: TextIO) -> int:
    import json

    from jaxdelay import plots
    from jaxdelay.study import sobol
    from jaxdelay.study.spec import SweepSpec

    spec = _one_variant(SweepSpec.from_toml(args.config), args)
    sobol.problem(spec)  # a spec without factors is refused before JAX starts
    _start_jax(args, default_devices=os.cpu_count() or 1)
    try:
        result = sobol.sobol(spec, args.n, seed=args.seed)
    except ModuleNotFoundError as exc:
        print(f"jaxdelay sobol: error: {exc}", file=err)
        return 1
    print(result.table(), file=out)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "sobol.json").write_text(json.dumps(result.to_dict(), indent=1) + "\n")
        fig, _ = plots.plot_sobol(result)
        plots.save(fig, args.out / "sobol.png")
    except OSError as exc:
        print(f"jaxdelay sobol: error: cannot write to --out {str(args.out)!r}: {exc.strerror or exc}", file=err)
        return 1
    print(f"wrote {args.out / 'sobol.json'}\nwrote {args.out / 'sobol.png'}", file=out)
    return 0


# --- the parser and main -------------------------------------------------------------------------------

_COMMANDS = (_add_paper, _add_sweep, _add_show, _add_merge, _add_compare, _add_falsify, _add_worst, _add_sobol)


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxdelay`` parser with one subparser per entry of ``_COMMANDS``."""
    from jaxdelay._version import __version__

    parser = _Parser(
        prog="jaxdelay",
        description="Adaptive regulation of plants with uncertain upper-bounded input delay (Abidi & Soo, 2019).",
    )
    parser.add_argument("--version", action="version", version=f"jaxdelay {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in _COMMANDS:
        add(subparsers)
    return parser


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def main(argv: list[str] | None = None, *, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Run the ``jaxdelay`` command line and return its exit code (it does not call ``sys.exit``).

    Args:
        argv: the arguments after the program name; ``None`` reads ``sys.argv[1:]``. Items may be
            ``str`` or ``os.PathLike`` (e.g. a pytest ``tmp_path``).
        out, err: streams for the report and for error messages (default ``sys.stdout``/``sys.stderr``).

    Returns:
        0 on success, 2 for a bad command line, a value the package rejects or a failed read or write (one
        line on ``err``), 130 when interrupted (one line), 1 when ``falsify`` finds a counterexample;
        ``--help`` and ``--version`` return 0.
    """
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        print(_one_line(exc), file=err)
        return 2
    except SystemExit as exc:  # --help / --version print and exit 0
        return exc.code if isinstance(exc.code, int) else 0
    try:
        return int(args.run(args, out, err))
    except ValueError as exc:
        print(f"jaxdelay {args.command}: error: {_one_line(exc)}", file=err)
        return 2
    except OSError as exc:
        print(f"jaxdelay {args.command}: error: {_os_error(exc, args.command)}", file=err)
        return 2
    except KeyboardInterrupt:
        resume = ": resume with --resume" if args.command == "sweep" else ""
        print(f"jaxdelay {args.command}: interrupted{resume}", file=err)
        return 130


def _os_error(exc: OSError, command: str) -> str:
    """One line for a failed read or write, with what to do after a full disk."""
    where = f" ({exc.filename})" if exc.filename else ""
    text = _one_line(f"{exc.strerror or exc}{where}")
    if exc.errno == errno.ENOSPC and command == "sweep":
        text += "; the chunks written so far are kept: free some space, then resume with --resume"
    return text


if __name__ == "__main__":
    raise SystemExit(main())
