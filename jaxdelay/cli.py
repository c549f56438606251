"""The ``jaxdelay`` command line: ``jaxdelay <command> [options]`` (also ``python -m jaxdelay``).

Commands:
    paper   re-run the paper's Section 4 example (Figs. 2-7): table of metrics and six PNG figures.
    sweep   run a Monte-Carlo study from a TOML spec (or the embedded default); save, plot, resume.
    show    print the summary of saved results; redraw their figures.
    report  write a sweep directory's report: report.html (self-contained) and report.md.
    export  write a sweep's per-draw columns as CSV or Parquet, with their meaning and units.
    merge   join the shards of a multi-process sweep.
    falsify look for draws of a spec that break a requirement, and shrink the first one found.
    worst   search a spec's box for its worst plants by gradient ascent through the kernel.
    sobol   Sobol' sensitivity indices of failure and settling time over a spec's distributions (SALib).

The commands that compute (paper, sweep, falsify, worst, sobol) share these options, with one meaning
(``_add_run_options``):
    --out DIR           the directory the command writes its files into, created if missing; it must be
                        writable, which is checked before anything runs. paper, sweep and sobol write into
                        ``jaxdelay-out/<command>`` without it, falsify and worst write nothing.
    --devices N         CPU devices to run the draws on, one core each: a whole number in [1, the cores this
                        process may use]; a larger N is refused before anything runs (N devices on fewer cores
                        only pads every kernel call to N blocks).
    --no-progress       no progress bar on stderr (sweep and worst draw one).
    --quiet             nothing but errors and the one-line result: stdout gets one line saying what the
                        command found (and where it wrote it), stderr only errors and warnings (a damaged
                        chunk being recomputed); no progress bar.
    --no-compile-cache  do not keep compiled kernels on disk.
Every value is checked before anything runs: an option's range when the command line is parsed, the spec
when it is read, a value that depends on the spec (``sweep --by``, a variant's figure names) before the sweep.

Exit codes:
    0    success (``falsify``: no draw breaks the requirement).
    1    a requirement is broken: ``falsify`` found a counterexample.
    2    bad input: a bad argument, option value or spec, an unusable ``--out``, a missing optional extra, or
         a failed read or write (a full disk). One line on stderr, never a traceback; nothing already written
         is lost (a sweep keeps its finished chunks for ``--resume``).
    130  interrupted (Ctrl-C): one line; further Ctrl-C are ignored while the process exits; a sweep keeps its
         finished chunks for ``--resume``.
Error messages echo a value by at most about 200 characters (``_validate.shown``) and are cut to
``_MAX_MESSAGE`` characters, keeping their start and end.

Adding a command: write ``_add_<name>(subparsers)`` that calls ``subparsers.add_parser(...)``, adds its
options (``_add_run_options`` if it computes) and ``set_defaults(run=<function(args, out, err) -> int>)``, and
append it to ``_COMMANDS``.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import re
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import TextIO

import numpy as np

from jaxdelay import _validate
from jaxdelay.loop import metrics
from jaxdelay.loop.margins import frozen_loop_margins
from jaxdelay.loop.simulate import simulate
from jaxdelay.model import paper
from jaxdelay.study.schema import MAX_DRAWS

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


def _whole_number_at_least(minimum: int, maximum: int | None = None):
    what = f"a whole number >= {minimum}" if maximum is None else f"a whole number in [{minimum}, {maximum}]"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {_validate.shown(text)}") from None
        if value < minimum or (maximum is not None and value > maximum):
            raise argparse.ArgumentTypeError(f"must be {what}, got {_validate.shown(text)}")
        return value

    parse.__name__ = what
    return parse


def _device_count(text: str) -> int:
    """``--devices``: one XLA CPU device runs on one core, so more devices than cores only pad every kernel call
    (999 devices on 2 cores: each call 999 blocks of 64 draws, 7 times slower); refused, naming the limit."""
    from jaxdelay.study.devices import cpu_device_limit

    return _whole_number_at_least(1, cpu_device_limit())(text)


_UNITS = {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}


def _byte_size(text: str) -> int:
    match = re.fullmatch(r"\s*(\d+(?:\.\d*)?)\s*([kmgt]?)i?b?\s*", text, re.IGNORECASE)
    value = float(match.group(1)) * _UNITS[match.group(2).lower()] if match else 0.0
    if not 1 <= value < 2**63:
        raise argparse.ArgumentTypeError(
            f"must be a size such as 8G, 512M or 1000000 (bytes), got {_validate.shown(text)}"
        )
    return int(value)


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {_validate.shown(text)}") from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {_validate.shown(text)}")
    return value


# --- what every command that computes shares ------------------------------------------------------------


def _add_run_options(cmd, *, out: Path | None, every_core: bool) -> None:
    """``--out``, ``--devices``, ``--no-progress``, ``--quiet`` and ``--no-compile-cache``, with the one meaning
    the module docstring gives them; ``out`` is the default directory (``None``: nothing is written without
    one), ``every_core`` whether the command runs on every core by default (else on one)."""
    from jaxdelay.study.devices import cpu_device_limit

    cmd.add_argument(
        "--out",
        type=Path,
        default=out,
        metavar="DIR",
        help="directory for the command's files, created if missing and checked writable before anything runs "
        f"(default: {out if out is not None else 'none, nothing is written'})",
    )
    cmd.add_argument(
        "--devices",
        type=_device_count,
        default=None,
        metavar="N",
        help=f"CPU devices to run the draws on, one core each: a whole number in [1, {cpu_device_limit()}], the "
        f"cores this process may use (default: {'every core' if every_core else 'one'})",
    )
    cmd.add_argument("--no-progress", action="store_true", help="no progress bar on stderr (sweep and worst draw one)")
    cmd.add_argument(
        "--quiet",
        action="store_true",
        help="print nothing but errors and the one-line result: one line on stdout saying what was found and "
        "written, only errors and warnings on stderr, no progress bar",
    )
    cmd.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not keep compiled kernels on disk (default: keep them in $JAXDELAY_CACHE_DIR, "
        "else ~/.cache/jaxdelay/xla, so the next run with the same shapes skips compiling)",
    )
    cmd.set_defaults(every_core=every_core)


def _start_jax(args) -> None:
    """Process-wide JAX setup, before JAX computes anything: compile cache, CPU devices, distributed runtime."""
    import jax

    from jaxdelay.study import devices

    distributed = tuple(getattr(args, name, None) for name in ("coordinator", "num_processes", "process_id"))
    if any(v is not None for v in distributed) and not all(v is not None for v in distributed):
        raise ValueError("--coordinator, --num-processes and --process-id go together")
    if not args.no_compile_cache:
        devices.enable_compilation_cache()
    count = args.devices or (devices.available_cores() if args.every_core else None)
    if count is not None:  # None: JAX's own default (one CPU device)
        devices.use_cpu_devices(count)
    if getattr(args, "coordinator", None) is not None:
        if args.process_id >= args.num_processes:
            raise ValueError(f"--process-id must be in [0, {args.num_processes - 1}], got {args.process_id}")
        jax.distributed.initialize(args.coordinator, num_processes=args.num_processes, process_id=args.process_id)


def _progress(args) -> bool:
    """Whether to draw a progress bar."""
    return not (args.no_progress or args.quiet)


def _reporter(out: TextIO, quiet: bool = False):
    """``say(text="")``: print a line of the command's report on ``out``, unless ``quiet`` (``--quiet``)."""

    def say(text: str = "") -> None:
        if not quiet:
            print(text, file=out)

    return say


def _result(args, out: TextIO, line: str) -> None:
    """The one line ``--quiet`` prints: what the command found and where it wrote it."""
    if args.quiet:
        print(line, file=out)


def _writable_out(path: Path | None) -> None:
    """Create ``--out`` (``None``: nothing to write) and write and remove a file in it, so that a command whose
    results could not be saved (a file, a read-only mount) is refused before it computes them."""
    if path is None:
        return
    try:
        if os.path.lexists(path) and not path.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, "it is a file, not a directory")
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".jaxdelay-", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"cannot write to --out {str(path)!r}: {exc.strerror or exc}") from None


def _read_spec(args):
    """``args.config`` as a ``SweepSpec``, with ``--variant NAME`` that variant as a spec of its own."""
    from jaxdelay.study.spec import SweepSpec

    spec = SweepSpec.from_toml(args.config)
    variant = getattr(args, "variant", None)
    return spec if variant is None else spec.variant_spec(variant)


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
    cmd.add_argument("--steps", type=_whole_number_at_least(1), default=400, help="horizon in steps")
    cmd.add_argument(
        "--tol",
        type=_non_negative_float,
        default=1e-8,
        help="settling tolerance, relative: a run has settled at k once |x_j| <= tol * |x0| for all j >= k",
    )
    cmd.add_argument(
        "--margins",
        action="store_true",
        help="also print, per case, the margins of the loop with the final estimate frozen "
        "(jaxdelay.frozen_loop_margins): spectral radius, gain margins on gamma1 and gamma2, delay margin",
    )
    _add_run_options(cmd, out=Path("jaxdelay-out/paper"), every_core=False)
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


def _margins_table(p: int, ds: list[int], traj) -> list[str]:
    """The margins of each case's loop with its last estimate frozen (``jaxdelay.frozen_loop_margins``)."""
    m = frozen_loop_margins(
        np.full(len(ds), paper.PHI),
        np.full(len(ds), paper.GAMMA1),
        np.full(len(ds), paper.GAMMA2),
        np.asarray(ds),
        np.asarray(traj.theta_hat)[:, -1],
    )
    lines = [
        f"p = {p}: the loop with the final estimate frozen: spectral radius, the gain factors on gamma1 and gamma2 "
        "at which it loses stability (below, above 1), the extra steps of delay it tolerates",
        f"{'p':>3} {'d':>3} {'radius':>8} {'gain low':>9} {'gain high':>9} {'delay':>6}",
    ]
    for i, d in enumerate(ds):
        lines.append(
            f"{p:>3} {d:>3} {m.spectral_radius[i]:>8.4f} {m.gain_margin_lower[i]:>9.4g} "
            f"{m.gain_margin_upper[i]:>9.4g} {int(m.delay_margin[i]):>6}"
        )
    return lines


def _run_paper(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay import plots  # matplotlib only for the commands that draw

    start = time.perf_counter()
    _writable_out(args.out)
    _start_jax(args)
    say = _reporter(out, args.quiet)
    settings = dict(x0=paper.X0, P0=paper.P0, theta0=None, phi_min=paper.PHI_MIN, gamma_min=paper.GAMMA_MIN)
    written: list[Path] = []
    settled = 0
    for p, ds in _paper_groups():
        traj = simulate(paper.plant(np.asarray(ds)), paper.config(p), paper.X0, args.steps, devices=args.devices)
        settled += int(np.sum(np.atleast_1d(metrics.settle_step(traj.x, args.tol)) >= 0))
        for line in _format_table(p, ds, traj, args.steps, args.tol):
            say(line)
        say()
        if args.margins:
            for line in _margins_table(p, ds, traj):
                say(line)
            say()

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
            written.append(plots.save(fig, args.out / name))
    for path in written:
        say(f"wrote {path}")
    say(f"done in {time.perf_counter() - start:.1f} s")
    _result(
        args,
        out,
        f"{settled} of {len(paper.CASES)} cases settled within {args.steps} steps; wrote {len(written)} figures "
        f"to {args.out}",
    )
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
    cmd.add_argument(
        "--chunk-size",
        type=_whole_number_at_least(1),
        default=None,
        help="draws per device per kernel call (default: the resumed sweep's, else "
        "jaxdelay.study.sweep.default_chunk_size)",
    )
    _add_run_options(cmd, out=Path("jaxdelay-out/sweep"), every_core=True)
    cmd.add_argument("--resume", action="store_true", help="continue the sweep already in --out")
    cmd.add_argument(
        "--overwrite",
        action="store_true",
        help="start afresh in an --out holding a sweep, removing what that sweep wrote (refused if --out holds "
        "anything else)",
    )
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
    cmd.add_argument(
        "--report",
        action="store_true",
        help="also write DIR/report.html (self-contained) and DIR/report.md, as jaxdelay report DIR does",
    )
    cmd.set_defaults(run=_run_sweep)


def _index_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated draw indices, got {_validate.shown(text)}") from None
    if any(not 0 <= v < MAX_DRAWS for v in values):  # a draw index is a uint32
        raise argparse.ArgumentTypeError(f"draw indices must be in [0, {MAX_DRAWS - 1}], got {_validate.shown(text)}")
    return values


def _check_by(results, by: str) -> None:
    """``--by``: a grouping of ``results``' columns by the rule the outcome-rate figure groups by, or a
    ``ValueError`` naming the option, before any figure is drawn."""
    from jaxdelay.study.summary import group_keys

    try:
        group_keys(results, by)
    except ValueError as exc:
        raise ValueError(f"--by: {exc}") from None


def _check_figures(spec, out_dir: Path, by: str | None) -> None:
    """Before the sweep: refuse what would fail only when its figures are drawn, after the sweep: a ``--by``
    that is not a grouping of its columns, and a variant whose name makes a figure's file name longer than
    the file system allows."""
    from jaxdelay.study.resources import sweep_columns
    from jaxdelay.study.results import Results

    if by is not None:  # on empty columns of the names and types the sweep will have
        _check_by(Results({n: np.zeros(0, t) for n, t in sweep_columns(spec).items()}, grid_axes=spec.grid_axes), by)
    existing = out_dir
    while not existing.is_dir() and existing != existing.parent:
        existing = existing.parent
    try:
        longest = os.pathconf(existing, "PC_NAME_MAX")
    except (OSError, ValueError, AttributeError):
        longest = 255
    from jaxdelay.study.store import figure_files

    for file, variant, _ in figure_files(spec.variant_names, spec.grid_axes):
        if len(os.fsencode(file)) > longest:
            raise ValueError(
                f"variant {_validate.shown(variant)}: its figure {_validate.shown(file)} would be a file name of "
                f"{len(os.fsencode(file))} bytes, more than the {longest} the file system of {str(out_dir)!r} "
                "allows; give the variant a shorter name"
            )


def _write_sweep_figures(results, out_dir: Path, say, by: str | None = None) -> None:
    from jaxdelay import plots
    from jaxdelay.study.store import figure_files

    for file, variant, metric in figure_files(results.variant_names, results.grid_axes):
        rows = results if variant is None else results.variant(variant)
        fig, _ = plots.plot_outcome_rates(rows, by=by) if metric is None else plots.plot_grid_heatmap(rows, metric)
        say(f"wrote {plots.save(fig, out_dir / file)}")


def _report(results, say, long: bool = False, where: str = "these results") -> None:
    meta = results.metadata
    names = results.variant_names
    if "variant" in results.columns and not names:
        raise ValueError(
            f"{where} have a variant column but their spec lists no [[variants]]: the rows of different variants "
            "cannot be told apart, and pooled they would count every draw once per variant"
        )
    rows = f"{len(results) // len(names)} draws x {len(names)} variants" if names else f"{len(results)} draws"
    say(
        f"{rows} x {meta.get('n_steps')} steps, seed {meta.get('seed')}, {meta.get('precision')}, "
        f"{len(meta.get('devices', []))} device(s), {meta.get('wall_time_s')} s"
    )
    from jaxdelay.study.summary import compact

    for name in names or [None]:
        if name is not None:
            say(f"\nvariant {name!r}:")
        summary = results.summary(variant=name)
        short = None if long else compact(summary)
        say(str(summary if short is None else short))


def _converged(results) -> str:
    """``"N of M draws converged"`` (rows, with variants): the sweep's one-line result."""
    from jaxdelay.loop.metrics import OUTCOMES

    converged = int(np.sum(results.columns["outcome"] == OUTCOMES.index("converged")))
    what = "rows (draws x variants)" if results.variant_names else "draws"
    return f"{converged} of {len(results)} {what} converged"


def _print_warnings(warnings, err: TextIO) -> None:
    """Each ``jaxdelay.study.warnings.StudyWarning`` as one ``warning: ...`` line on ``err``."""
    for warning in warnings:
        print(warning, file=err)


def _run_sweep(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay.study.spec import default_spec
    from jaxdelay.study.sweep import run_sweep
    from jaxdelay.study.warnings import results_warnings, study_warnings

    if args.overwrite and args.resume:
        raise ValueError(
            "--overwrite and --resume cannot be combined: one starts the sweep afresh, the other continues it"
        )
    spec = default_spec() if args.config is None else _read_spec(args)
    _start_jax(args)
    _check_figures(spec, args.out, args.by)
    _print_warnings(study_warnings(spec), err)
    say = _reporter(out, args.quiet)
    results = run_sweep(
        spec,
        args.out,
        chunk_size=args.chunk_size,
        resume=args.resume,
        overwrite=args.overwrite,
        progress=_progress(args),
        keep_trajectories=args.keep_trajectories,
        max_memory=args.max_memory,
    )
    if results.metadata["process_count"] > 1:
        line = f"wrote this process's shard to {args.out}; when every process is done: jaxdelay merge {args.out}"
        if args.report:
            line += f", then jaxdelay report {args.out}"
        say(line)
        _result(args, out, line)
        return 0
    _print_warnings(results_warnings(results), err)
    _report(results, say)
    say(f"wrote {args.out / 'results.npz'}")
    _write_sweep_figures(results, args.out, say, args.by)
    if args.report:
        from jaxdelay.report import write_report

        written = write_report(args.out)
        say(f"wrote {written[0]}\nwrote {written[1]} (and {len(written) - 2} figures beside it)")
    also = f", its figures and {args.out / 'report.html'}" if args.report else " and its figures"
    _result(args, out, f"{_converged(results)}; wrote {args.out / 'results.npz'}{also}")
    return 0


def _add_show(subparsers) -> None:
    cmd = subparsers.add_parser("show", help="print the summary of saved sweep results")
    cmd.add_argument("path", type=Path, help="a sweep's output directory or its results.npz")
    cmd.add_argument(
        "--long", action="store_true", help="the per-cell table with Wilson intervals and quantiles, not the grid"
    )
    cmd.add_argument(
        "--figures",
        action="store_true",
        help="redraw the figures sweep draws from these results, into the results' directory (nothing is "
        "recomputed); for a study without a grid also the settling-time CDF, failure rate and settling time against "
        "each sampled parameter, and failure maps over pairs of them",
    )
    cmd.add_argument(
        "--by",
        default=None,
        metavar="COLUMN",
        help="with --figures: group the outcome-rate figure by this column, as sweep --by does",
    )
    cmd.set_defaults(run=_run_show)


def _run_show(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay.study.results import load_results

    if args.by is not None and not args.figures:
        raise ValueError("--by groups the outcome-rate figure: it needs --figures")
    path = args.path / "results.npz" if args.path.is_dir() else args.path
    results = load_results(path)
    say = _reporter(out)
    _report(results, say, long=args.long, where=str(path))
    if args.figures:
        if args.by is not None:
            _check_by(results, args.by)
        _write_sweep_figures(results, path.parent, say, args.by)
        from jaxdelay.report import write_study_figures

        for written in write_study_figures(results, path.parent):  # a study without a grid: its distributions
            say(f"wrote {written}")
    return 0


def _add_merge(subparsers) -> None:
    cmd = subparsers.add_parser("merge", help="join the shards of a multi-process sweep into results.npz")
    cmd.add_argument("dir", type=Path, help="the sweep's output directory")
    cmd.set_defaults(run=_run_merge)


def _run_merge(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay.study.store import merge

    say = _reporter(out)
    results = merge(args.dir)
    _report(results, say)
    say(f"wrote {args.dir / 'results.npz'}")
    _write_sweep_figures(results, args.dir, say)
    return 0


# --- jaxdelay compare ------------------------------------------------------------------------------------


def _add_compare(subparsers) -> None:
    from jaxdelay.study.columns import COLUMNS, comparable
    from jaxdelay.study.compare import DEFAULT_METRIC

    metrics = "; ".join(f"{name} ({COLUMNS[name].reading})" for name in comparable(COLUMNS))
    cmd = subparsers.add_parser(
        "compare",
        help="paired comparisons of a sweep's [[variants]] on common draws",
        description="Per variant and grid cell, against the baseline variant: the median paired difference of a "
        "metric with its exact 95% sign-test interval, the shares of draws better / same / worse, and McNemar's "
        "exact test of failure. Writes compare_METRIC.json and compare_METRIC.png into DIR.",
    )
    cmd.add_argument("dir", type=Path, help="a sweep's output directory (with results.npz)")
    cmd.add_argument(
        "--metric",
        default=DEFAULT_METRIC,
        help=f"the column compared (default: {DEFAULT_METRIC}), one with a direction, each read by its rule "
        f"(jaxdelay.study.columns): {metrics}",
    )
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


# --- jaxdelay report / export --------------------------------------------------------------------------


def _add_report(subparsers) -> None:
    cmd = subparsers.add_parser(
        "report",
        help="write a sweep directory's report: DIR/report.html (self-contained) and DIR/report.md",
        description="From DIR/results.npz (and DIR/sobol.json, DIR/worst.json where present), write one "
        "self-contained HTML file, DIR/report.html (figures embedded, nothing fetched), and its Markdown twin "
        "DIR/report.md with its figures as DIR/report_*.png: the study and its warnings, the outcome table with "
        "Wilson intervals, settling-time quantiles in seconds with the censored draws stated, the figures, the "
        "comparison of every pair of variants, the Sobol' or worst-case results, the spec as run (TOML) and the "
        "versions and machine. Nothing is recomputed.",
    )
    cmd.add_argument("dir", type=Path, help="a sweep's output directory (with results.npz)")
    cmd.set_defaults(run=_run_report)


def _run_report(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay.report import write_report

    written = write_report(args.dir)
    for path in written:
        print(f"wrote {path}", file=out)
    return 0


def _add_export(subparsers) -> None:
    from jaxdelay.study.export import EXTRA, FORMATS

    cmd = subparsers.add_parser(
        "export",
        help="write a sweep's per-draw columns as CSV or Parquet, with each column's meaning and units",
        description="Write every per-draw column of DIR/results.npz (plus outcome_name, and variant_name with "
        "variants) as CSV, with the columns' meaning, units and dtypes and the spec in the sidecar FILE.json, or as "
        f"Parquet, with them in the file's schema metadata (needs pyarrow: pip install 'jaxdelay[{EXTRA}]').",
    )
    cmd.add_argument("dir", type=Path, help="a sweep's output directory (with results.npz)")
    cmd.add_argument("--format", choices=tuple(FORMATS), default="csv", help="the file format")
    cmd.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="FILE",
        help="the file to write (default: DIR/results.csv or .parquet)",
    )
    cmd.set_defaults(run=_run_export)


def _run_export(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay.report import sweep_directory_results
    from jaxdelay.study.export import FORMATS, export, require_pyarrow

    if args.format == "parquet":
        require_pyarrow()  # a missing extra is refused (exit 2, naming it) before anything is read
    results = sweep_directory_results(args.dir)
    path = args.out if args.out is not None else args.dir / ("results" + FORMATS[args.format])
    if path.is_dir():
        raise ValueError(f"--out {str(path)!r} is a directory; name the file to write")
    for written in export(results, path, args.format):
        print(f"wrote {written}", file=out)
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


# --- jaxdelay falsify ------------------------------------------------------------------------------------


def _add_falsify(subparsers) -> None:
    cmd = subparsers.add_parser(
        "falsify",
        help="search a spec's draws for one that violates a requirement, and shrink it",
        description=(
            "Run the draws of CONFIG.toml through the sweep engine, check the requirement on every draw's "
            "parameter and metric columns, and shrink the first draw that violates it to a simpler one that "
            "still does (smaller d and p, x0 rounded at the spec's magnitude, rounder parameters). Prints the "
            "minimal counterexample and a spec that reproduces it; with --out DIR writes the draws run "
            "(DIR/falsify.npz, for jaxdelay show) and the counterexample's spec (DIR/counterexample.toml). Exit "
            "code 0: every draw satisfies the requirement; 1: a counterexample was found; 2: a bad spec or "
            "requirement."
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
    _add_run_options(cmd, out=None, every_core=False)
    cmd.set_defaults(run=_run_falsify)


def _run_falsify(args, out: TextIO, err: TextIO) -> int:
    from jaxdelay.falsify import falsify
    from jaxdelay.study.results import write_atomic
    from jaxdelay.study.warnings import study_warnings

    spec = _read_spec(args)
    _writable_out(args.out)
    _print_warnings(study_warnings(spec), err)
    _start_jax(args)
    result = falsify(
        spec,
        args.require,
        max_draws=args.max_draws,
        shrink=not args.no_shrink,
        max_shrink_runs=args.max_shrink_runs,
        devices=args.devices or 1,
    )
    say = _reporter(out, args.quiet)
    say(result.report())
    written = []
    if args.out is not None:
        written.append(args.out / "falsify.npz")
        result.results.save(written[-1])
        if result.found:
            written.append(args.out / "counterexample.toml")
            text = result.counterexample_spec.to_toml()
            write_atomic(written[-1], lambda f: f.write(text.encode()))
    for path in written:
        say(f"wrote {path}")
    if result.found:
        params = ", ".join(f"{k} = {v!r}" for k, v in result.parameters().items())
        line = f"{result.n_failures} of {result.n_draws} draws violate {result.predicate!r}; counterexample: {params}"
    else:
        line = f"no counterexample: all {result.n_draws} draws satisfy {result.predicate!r}"
    _result(args, out, line + "".join(f"; wrote {path}" for path in written))
    return 1 if result.found else 0


# --- jaxdelay worst -------------------------------------------------------------------------------------


def _add_worst(subparsers) -> None:
    from jaxdelay.falsify.worst import OBJECTIVES

    cmd = subparsers.add_parser(
        "worst",
        help="search a spec's box for its worst plants by gradient ascent through the closed loop",
        description=(
            "Run a random batch of CONFIG.toml's draws, climb the objective from the worst of them by projected "
            "gradient ascent (optax's Adam) on every real quantity the spec draws from a range, holding d, p, k0 "
            "and |x0| at the spec's magnitude, and re-run each plant found from its own single-draw spec through "
            "the engine, and through the numpy reference where it runs that loop (the paper's regulator without "
            "stresses), to confirm it. Refuses measurement noise. Prints "
            "the worst plants with both values and a spec that reproduces the worst; with --out DIR writes "
            "DIR/worst.toml and DIR/worst.json. Exit code 0 when the search ran, 2 for a bad spec or argument."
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
    _add_variant_argument(cmd)
    _add_run_options(cmd, out=None, every_core=False)
    cmd.set_defaults(run=_run_worst)


def _run_worst(args, out: TextIO, err: TextIO) -> int:
    from tqdm.auto import tqdm

    from jaxdelay.falsify.worst import worst_case
    from jaxdelay.study.warnings import study_warnings

    spec = _read_spec(args)
    _writable_out(args.out)
    _print_warnings(study_warnings(spec), err)
    _start_jax(args)
    bar = None

    def progress(iteration, n_iterations, worst):
        nonlocal bar
        if bar is None:
            bar = tqdm(total=n_iterations, desc="ascent steps", unit="step", file=err, disable=not _progress(args))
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
    say = _reporter(out, args.quiet)
    say(result.report())
    written = [] if args.out is None else result.save(args.out)
    for path in written:
        say(f"wrote {path}")
    worst = result.worst
    _result(
        args,
        out,
        f"worst {args.objective} = {worst.engine_value:.6g} ({worst.outcome}, "
        f"{'confirmed' if worst.confirmed else 'NOT confirmed'} by the reference) after {result.simulations} "
        "simulations" + "".join(f"; wrote {path}" for path in written),
    )
    return 0


# --- jaxdelay sobol ---------------------------------------------------------------------------------------


def _power_of_two(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a power of 2 >= 4, got {_validate.shown(text)}") from None
    if value < 4 or value & (value - 1):
        raise argparse.ArgumentTypeError(f"must be a power of 2 >= 4, got {_validate.shown(text)}")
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
    cmd.add_argument(
        "--seed", type=_whole_number_at_least(0, 2**63 - 1), default=None, help="sample seed (default: the spec's)"
    )
    _add_variant_argument(cmd)
    _add_run_options(cmd, out=Path("jaxdelay-out/sobol"), every_core=True)
    cmd.set_defaults(run=_run_sobol)


def _run_sobol(args, out: TextIO, err: TextIO) -> int:
    import json

    from jaxdelay import plots
    from jaxdelay.study import sobol
    from jaxdelay.study.results import write_atomic
    from jaxdelay.study.warnings import study_warnings

    spec = _read_spec(args)
    sobol.problem(spec)  # a spec without factors is refused before JAX starts
    _writable_out(args.out)
    _print_warnings(study_warnings(spec), err)
    _start_jax(args)
    result = sobol.sobol(spec, args.n, seed=args.seed)  # its memory is checked first (sobol.check_resources)
    _print_warnings(result.warnings, err)
    say = _reporter(out, args.quiet)
    say(result.table())
    text = json.dumps(result.to_dict(), indent=1) + "\n"
    write_atomic(args.out / "sobol.json", lambda f: f.write(text.encode()))
    fig, _ = plots.plot_sobol(result)
    plots.save(fig, args.out / "sobol.png")
    say(f"wrote {args.out / 'sobol.json'}\nwrote {args.out / 'sobol.png'}")
    _result(
        args,
        out,
        f"Sobol' indices of {len(result.names)} factors from {result.n_runs} runs (failure rate "
        f"{result.means['failure']:.3g}); wrote {args.out / 'sobol.json'} and {args.out / 'sobol.png'}",
    )
    return 0


# --- the parser and main -------------------------------------------------------------------------------

_COMMANDS = (
    _add_paper,
    _add_sweep,
    _add_show,
    _add_merge,
    _add_compare,
    _add_report,
    _add_export,
    _add_falsify,
    _add_worst,
    _add_sobol,
)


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


#: The longest error line: a longer message keeps its first and last characters around " ... ", so that a
#: value it echoes (a 50 MB string in a spec) is never printed whole.
_MAX_MESSAGE = 1000


def _one_line(text) -> str:
    """``text`` on one line (each run of whitespace one space), at most ``_MAX_MESSAGE`` characters."""
    line = " ".join(str(text).split())
    if len(line) > _MAX_MESSAGE:
        head = 2 * _MAX_MESSAGE // 3
        line = line[:head] + " ... " + line[-(_MAX_MESSAGE - head - 5) :]
    return line


def main(argv: list[str] | None = None, *, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Run the ``jaxdelay`` command line and return its exit code (it does not call ``sys.exit``).

    Args:
        argv: the arguments after the program name; ``None`` reads ``sys.argv[1:]``. Items may be
            ``str`` or ``os.PathLike`` (e.g. a pytest ``tmp_path``).
        out, err: streams for the report and for error messages (default ``sys.stdout``/``sys.stderr``).

    Returns:
        The exit code of the module docstring: 0 on success; 1 when ``falsify`` finds a counterexample; 2 for
        a bad command line, a value the package rejects, a missing optional extra or a failed read or write
        (one line on ``err``); 130 when interrupted (one line). ``--help`` and ``--version`` return 0.

    Run as the program (``argv`` ``None``: the console script, ``python -m jaxdelay``), an interrupt also makes
    the process ignore further Ctrl-C: a second one while Python shuts down (JAX clears its caches at exit)
    would otherwise end it with a traceback or a signal instead of exit code 130.
    """
    program = argv is None
    if program and "" not in sys.path and os.getcwd() not in sys.path:
        # A spec's controller = "module:attribute" finds a module in the current directory, as python -m does.
        sys.path.insert(0, os.getcwd())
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
    except ImportError as exc:  # an optional extra (SALib, optax) that is not installed: its message says which
        print(f"jaxdelay {args.command}: error: {_one_line(exc)}", file=err)
        return 2
    except KeyboardInterrupt:
        if program:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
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
