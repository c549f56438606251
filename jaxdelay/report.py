"""A sweep directory as one report a team can read and share: ``report.html`` (self-contained: every figure a
base64 PNG inside it, no script, no style sheet or font fetched) and its Markdown twin ``report.md`` (figures as
``report_*.png`` files beside it), both written into the directory.

What a report holds, in order (``write_report``):

* the study: draws, variants, grid, horizon in steps and seconds, and the warnings (``study_warnings`` of the
  spec, ``results_warnings`` of the results, and a Sobol' result's own);
* the outcome table of every variant, each outcome's count and rate with its Wilson interval, and the per-cell
  table on a grid;
* settling time in seconds where the spec has ``T`` (else steps): median, 90th and 99th percentile of the
  empirical CDF over all draws, the draws not settled by the horizon counted and stated, and a quantile beyond
  the horizon written as such, never as a number (``jaxdelay.study.profiles``);
* the figures: the sweep's own (outcome rates, heatmaps on a grid), and, for a study without a grid, the
  settling-time CDF, failure rate and settling time against each sampled parameter and failure maps over pairs
  of them (``study_figures``);
* the paired comparison of every pair of ``[[variants]]`` (``jaxdelay.study.compare``);
* the Sobol' indices (``sobol.json``) and the worst-case search (``worst.json``, ``worst.toml``) where the
  directory has them;
* the spec as run (TOML), and the versions and machine that ran it (the results' metadata) and that made the
  report.

Every text is escaped (``html.escape``; Markdown tables escape ``|`` too).
"""

from __future__ import annotations

import base64
import html
import io
import itertools
import json
import platform
import re
from datetime import UTC, datetime
from pathlib import Path
from typing import NamedTuple
from urllib.parse import quote

import numpy as np

from jaxdelay import plots
from jaxdelay._version import __version__
from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.study import profiles
from jaxdelay.study.columns import COLUMNS
from jaxdelay.study.compare import DEFAULT_METRIC
from jaxdelay.study.results import Results, load_results, write_atomic
from jaxdelay.study.summary import group_keys
from jaxdelay.study.warnings import StudyWarning, results_warnings, study_warnings

__all__ = [
    "HTML",
    "MARKDOWN",
    "Figure",
    "Table",
    "build_report",
    "study_figures",
    "sweep_directory_results",
    "write_report",
    "write_study_figures",
]

HTML, MARKDOWN = "report.html", "report.md"
#: Parameters whose pairs get a failure map (the first ones of ``sampled_parameters``).
_MAP_PARAMETERS = 3
_DPI = 100


class Table(NamedTuple):
    """A table of text: ``name`` (its id in the HTML), a caption, the header and the rows."""

    name: str
    caption: str
    header: list
    rows: list


class Figure(NamedTuple):
    """A figure: ``file`` (its PNG's name), a caption and ``draw()``, which returns a matplotlib figure."""

    file: str
    caption: str
    draw: object


def sweep_directory_results(directory) -> Results:
    """The results of the sweep directory ``directory``; a ``ValueError`` naming it when it is not one (not a
    directory, or no ``results.npz`` in it)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ValueError(f"{str(directory)!r} is not a sweep directory: it is not a directory")
    path = directory / "results.npz"
    if not path.is_file():
        raise ValueError(
            f"{str(directory)!r} is not a sweep directory: it has no results.npz (a finished jaxdelay sweep --out "
            "DIR writes one; a multi-process run's shards are joined by jaxdelay merge DIR)"
        )
    return load_results(path)


# --- figures ----------------------------------------------------------------------------------------------


def _png(fig) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=_DPI)
    return buffer.getvalue()


def study_figures(results: Results) -> list[Figure]:
    """The figures of a study without a grid (none on a grid, whose heatmaps serve): the settling-time CDF of
    every variant (``settle_cdf.png``), the failure rate and the settling time against each sampled parameter
    (``profiles.sampled_parameters``; ``parameter_NAME.png``, two panels), and a failure map over each pair of
    the first three (``failure_map_X_Y.png``)."""
    if results.grid_axes or len(results) == 0:
        return []
    figures = [
        Figure(
            "settle_cdf.png",
            "Settling time, empirical CDF over all draws; the curve ends at the settled fraction and the draws "
            "not settled by the horizon are marked and counted.",
            lambda: plots.plot_settling_cdf(results)[0],
        )
    ]
    parameters = profiles.sampled_parameters(results)
    for name in parameters:
        figures.append(
            Figure(
                f"parameter_{name}.png",
                f"By {name}, binned: the failure rate (not converged) with Wilson intervals (left); the settling time, "
                "median and 90th percentile over all draws of a bin, a quantile beyond the horizon marked at it "
                "(right).",
                lambda name=name: _parameter_figure(results, name),
            )
        )
    for x, y in itertools.combinations(parameters[:_MAP_PARAMETERS], 2):
        figures.append(
            Figure(
                f"failure_map_{x}_{y}.png",
                f"Failure rate over ({x}, {y}), pooled over the variants.",
                lambda x=x, y=y: plots.plot_failure_map(results, x, y)[0],
            )
        )
    return figures


def _parameter_figure(results: Results, name: str):
    """The failure rate and the settling time against ``name``, side by side in one figure."""
    from matplotlib.figure import Figure as MatplotlibFigure

    fig = MatplotlibFigure(figsize=(11.0, 4.2), layout="constrained")
    left, right = fig.subplots(1, 2)
    plots.plot_failure_by(results, name, ax=left)
    plots.plot_settling_by(results, name, ax=right)
    return fig


def _sweep_figures(results: Results) -> list[Figure]:
    """The figures ``jaxdelay sweep`` draws (``store.figure_files``), as ``Figure`` s."""
    from jaxdelay.study.store import figure_files

    figures = []
    for file, variant, metric in figure_files(results.variant_names, results.grid_axes):
        rows = results if variant is None else results.variant(variant)
        of = "" if variant is None else f" (variant {variant})"
        if metric is None:
            try:
                group_keys(rows)
            except ValueError:  # results without p and d columns or a grid (made by hand): nothing to group by
                continue
            figures.append(Figure(file, f"Outcome rates{of}.", lambda rows=rows: plots.plot_outcome_rates(rows)[0]))
        else:
            figures.append(
                Figure(
                    file,
                    f"{metric} per grid cell{of}.",
                    lambda rows=rows, metric=metric: plots.plot_grid_heatmap(rows, metric)[0],
                )
            )
    return figures


def write_study_figures(results: Results, directory) -> list[Path]:
    """Draw ``study_figures(results)`` into ``directory`` (what ``jaxdelay show --figures`` adds for a study
    without a grid); returns the paths written."""
    written = []
    for figure in study_figures(results):
        written.append(plots.save(figure.draw(), Path(directory) / figure.file))
    return written


# --- tables -----------------------------------------------------------------------------------------------


def _pct(rate) -> str:
    return "-" if rate is None else f"{100 * rate:.1f}%"


def _interval(low, high) -> str:
    return f"[{100 * low:.1f}, {100 * high:.1f}]"


def _groups(results: Results):
    names = results.variant_names
    return [(name, results.variant(name)) for name in names] if names else [("all draws", results)]


def _outcome_table(results: Results, confidence: float) -> Table:
    rows = []
    for name in results.variant_names or [None]:
        overall = results.summary(confidence, variant=name).rows[0]
        label = name or "all draws"
        for outcome in OUTCOMES:
            rows.append(
                [
                    label,
                    outcome,
                    str(overall[f"{outcome}_count"]),
                    str(overall["n"]),
                    _pct(overall[f"{outcome}_rate"]),
                    _interval(overall[f"{outcome}_low"], overall[f"{outcome}_high"]),
                ]
            )
        if "growing_count" in overall:
            rows.append(
                [
                    label,
                    "of which not settled and growing",
                    str(overall["growing_count"]),
                    str(overall["n"]),
                    _pct(overall["growing_rate"]),
                    _interval(overall["growing_low"], overall["growing_high"]),
                ]
            )
    return Table(
        "outcomes",
        f"Outcomes of every draw, with Wilson {100 * confidence:g}% intervals of each rate.",
        ["variant", "outcome", "draws", "of", "rate", f"Wilson {100 * confidence:g}%"],
        rows,
    )


def _cell_table(results: Results, confidence: float) -> Table | None:
    if not results.grid_axes:
        return None
    axes = [name for name, _ in results.grid_axes]
    rows = []
    for name in results.variant_names or [None]:
        for row in results.summary(confidence, variant=name).rows[1:]:
            settle = row["settle_median"]
            rows.append(
                [
                    name or "all draws",
                    *[str(row[a]) for a in axes],
                    str(row["n"]),
                    _pct(row["converged_rate"]),
                    _interval(row["converged_low"], row["converged_high"]),
                    "-" if settle is None else f"{settle:g}",
                ]
            )
    return Table(
        "cells",
        "Per grid cell: the converged rate with its Wilson interval, and the median settling step over the converged "
        "draws (biased low where some did not converge).",
        ["variant", *axes, "draws", "converged", f"Wilson {100 * confidence:g}%", "median settle (steps, converged)"],
        rows,
    )


def _quantile_text(s: profiles.Settling, q: float) -> str:
    value, cut = s.quantile(q)
    if cut:
        horizon = "the horizon" if s.horizon is None else f"{s.horizon:g} {s.unit}"
        return f"> {horizon} (censored: fewer than {100 * q:g}% settled)"
    return "-" if value is None else f"{value:.4g} {s.unit}"


def _settling_table(results: Results) -> Table:
    rows = []
    unit = "steps"
    for name, rows_of in _groups(results):
        s = profiles.settling(rows_of)
        unit = s.unit
        still = s.n_censored - s.n_failed
        rows.append(
            [
                name,
                str(s.n),
                str(s.n - s.n_censored),
                f"{s.n_censored} ({_pct(s.n_censored / s.n if s.n else None)}): {s.n_failed} diverged or non-finite, "
                f"{still} bounded but not settled",
                *[_quantile_text(s, q) for q in profiles.QUANTILES],
            ]
        )
    return Table(
        "settling",
        "Settling time "
        + ("in seconds (settle_step T)" if unit == "s" else "in steps (the spec has no T)")
        + ": quantiles of the empirical CDF over ALL draws. A draw not settled by the horizon is censored: it counts "
        "as slower than the horizon, never as fast, so a quantile it reaches is written as beyond the horizon.",
        ["variant", "draws", "settled", "not settled by the horizon (censored)", "median", "90th pct", "99th pct"],
        rows,
    )


def _compare_metric(results: Results) -> str:
    return DEFAULT_METRIC if DEFAULT_METRIC in results.columns else "settle_step"


def _compare_tables(results: Results, confidence: float) -> list[Table]:
    names = results.variant_names
    if len(names) < 2:
        return []
    metric = _compare_metric(results)
    axes = [name for name, _ in results.grid_axes]
    rows = []
    for i, j in itertools.combinations(range(len(names)), 2):
        comparison = results.compare(metric, names[i], confidence)
        for row in comparison.rows:
            if row["variant"] != names[j]:
                continue
            where = comparison.cell_values(row["cell"])
            median = "-" if row["median"] is None else f"{row['median']:.4g}"
            if row["low"] is not None:
                median += f" [{row['low']:.4g}, {row['high']:.4g}]"
            shares = (row["better"], row["same"], row["worse"])
            p_value = f"{row['mcnemar_p']:.3g}" if row["mcnemar_p"] > 0 else "<1e-300"
            rows.append(
                [
                    names[i],
                    names[j],
                    *[str(where.get(a, "all")) for a in axes],
                    str(row["n"]),
                    median,
                    "-" if shares[0] is None else "/".join(f"{100 * s:.0f}" for s in shares),
                    "-" if row["fail"] is None else f"{100 * row['fail']:.1f} ({100 * row['fail_baseline']:.1f})",
                    f"{p_value} ({row['b']}/{row['c']})",
                ]
            )
    return [
        Table(
            "compare",
            f"Every pair of variants on common draws: {metric} of the variant minus the baseline's "
            f"({COLUMNS[metric].reading}), median with its exact {100 * confidence:g}% sign-test interval; shares "
            "better/same/worse; failure (not converged) rates and McNemar's exact test (b: only the variant fails, "
            "c: only the baseline).",
            [
                "baseline",
                "variant",
                *axes,
                "pairs",
                f"median diff [{100 * confidence:g}% CI]",
                "better/same/worse %",
                "fail % (baseline)",
                "McNemar p (b/c)",
            ],
            rows,
        )
    ]


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read {path}: {err}") from err


def _sobol(directory: Path):
    """``(table, figure, warnings)`` of ``sobol.json`` in ``directory``, or None without one."""
    path = directory / "sobol.json"
    if not path.is_file():
        return None
    from jaxdelay.study.sobol import SobolResult

    data = _read_json(path)
    try:
        result = SobolResult(
            names=tuple(data["names"]),
            n=int(data["n"]),
            n_runs=int(data["n_runs"]),
            seed=int(data["seed"]),
            indices={out: {k: np.asarray(v, np.float64) for k, v in s.items()} for out, s in data["indices"].items()},
            constant=dict(data.get("constant", {})),
            means=dict(data["means"]),
            outputs=dict(data["outputs"]),
            warnings=tuple(StudyWarning(**w) for w in data.get("warnings", ())),
        )
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path} is not a jaxdelay sobol.json: {type(err).__name__}: {err}") from None
    rows = []
    for out, s in result.indices.items():
        for j, name in enumerate(result.names):
            rows.append(
                [out, name, f"{s['S1'][j]:.3f} ± {s['S1_conf'][j]:.3f}", f"{s['ST'][j]:.3f} ± {s['ST_conf'][j]:.3f}"]
            )
    for out, value in result.constant.items():
        rows.append([out, "(constant at every run: no indices)", f"{value:g}", "-"])
    conf = data.get("conf_level", 0.95)
    table = Table(
        "sobol",
        f"Sobol' indices (sobol.json): n = {result.n} base samples, {result.n_runs} runs, seed {result.seed}; ± is "
        f"the half-width of the {100 * conf:g}% bootstrap interval. Means: "
        + ", ".join(f"{k} {v:.3g}" for k, v in result.means.items()),
        ["output", "factor", "S1", "ST"],
        rows,
    )
    figure = Figure("sobol_indices.png", "Sobol' indices (sobol.json).", lambda: plots.plot_sobol(result)[0])
    return table, figure, list(result.warnings)


def _worst(directory: Path):
    """``(table, toml text or None)`` of ``worst.json`` in ``directory``, or None without one."""
    path = directory / "worst.json"
    if not path.is_file():
        return None
    data = _read_json(path)
    try:
        plants = list(data["plants"])
        objective = str(data["objective"])
        rows = []
        for rank, plant in enumerate(plants, 1):
            parameters = ", ".join(f"{k} = {v}" for k, v in dict(plant["parameters"]).items())
            rows.append(
                [
                    str(rank),
                    parameters,
                    str(plant.get("engine_value")),
                    str(plant.get("reference_value")),
                    str(plant.get("outcome")),
                    "yes" if plant.get("confirmed") else "no",
                ]
            )
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path} is not a jaxdelay worst.json: {type(err).__name__}: {err}") from None
    table = Table(
        "worst",
        f"Worst-case search (worst.json): objective {objective} ({data.get('objective_meaning', '')}), "
        f"{data.get('simulations')} simulations; plants found, worst first.",
        ["rank", "parameters", "engine value", "reference value", "outcome", "confirmed"],
        rows,
    )
    toml_path = directory / "worst.toml"
    return table, toml_path.read_text() if toml_path.is_file() else None


# --- the report -------------------------------------------------------------------------------------------


def _spec_toml(results: Results) -> tuple[str, str]:
    """``(language, text)``: the spec as TOML, or as JSON where it is not a spec this jaxdelay reads."""
    from jaxdelay.study.spec import SweepSpec

    try:
        return "toml", SweepSpec.from_dict(results.spec).to_toml()
    except (TypeError, ValueError):
        return "json", json.dumps(results.spec, indent=1)


def _warnings(results: Results) -> list[str]:
    from jaxdelay.study.spec import SweepSpec

    found = []
    try:
        found += study_warnings(SweepSpec.from_dict(results.spec))
    except (TypeError, ValueError):
        pass
    found += results_warnings(results)
    return [w.message for w in found]


def _environment(results: Results) -> Table:
    meta = results.metadata
    rows = [[key, json.dumps(value) if not isinstance(value, str) else value] for key, value in meta.items()]
    rows += [
        ["report made with jaxdelay", __version__],
        ["report made on", f"{platform.platform()}, Python {platform.python_version()}"],
        ["report made at", datetime.now(UTC).isoformat(timespec="seconds")],
    ]
    return Table(
        "environment",
        "How the results were made (their metadata: versions of jaxdelay, jax, jaxlib and numpy, the machine, "
        "devices, precision) and how this report was.",
        ["key", "value"],
        rows,
    )


def build_report(directory, *, confidence: float = 0.95) -> dict:
    """The content of the report of the sweep directory ``directory`` (module docstring) as a dict: ``title``,
    ``summary`` (lines), ``warnings``, ``sections`` (``[(heading, [Table | Figure | ("code", language, text) |
    ("text", text)])]``). ``write_report`` renders it."""
    directory = Path(directory)
    results = sweep_directory_results(directory)
    spec = results.spec
    names = results.variant_names
    T = spec.get("T")
    n_steps = spec.get("n_steps")
    horizon = f"{n_steps} steps" + (f" = {n_steps * T:g} s (T = {T:g} s)" if T and n_steps else "")
    rows = len(results) // len(names) if names else len(results)
    grid = " x ".join(f"{name} ({len(values)})" for name, values in results.grid_axes) or "none"
    summary = [
        f"{rows} draws" + (f" x {len(names)} variants ({', '.join(names)})" if names else ""),
        f"horizon {horizon}",
        f"grid: {grid}",
        f"seed {spec.get('seed')}, fingerprint {results.metadata.get('fingerprint', '-')}",
    ]
    warnings = _warnings(results)
    sections = [
        ("Outcomes", [_outcome_table(results, confidence)]),
        ("Settling time", [_settling_table(results)]),
    ]
    cells = _cell_table(results, confidence)
    if cells is not None:
        sections[0][1].append(cells)
    figures = _sweep_figures(results) + study_figures(results)
    sections.append(("Figures", figures))
    compare = _compare_tables(results, confidence)
    if compare:
        sections.append(("Variants compared", compare))
    sobol = _sobol(directory)
    if sobol is not None:
        table, figure, more = sobol
        warnings += [w.message for w in more]
        sections.append(("Sobol' sensitivity indices", [table, figure]))
    worst = _worst(directory)
    if worst is not None:
        table, toml = worst
        items = [table] + (
            [("text", "The worst plant's own spec (worst.toml):"), ("code", "toml", toml)] if toml else []
        )
        sections.append(("Worst-case search", items))
    language, text = _spec_toml(results)
    sections.append(("The spec as run", [("code", language, text)]))
    sections.append(("Versions and machine", [_environment(results)]))
    return {
        "title": f"jaxdelay sweep report: {directory.resolve().name}",
        "directory": str(directory),
        "summary": summary,
        "warnings": warnings,
        "sections": sections,
    }


_STYLE = (
    "body{font-family:sans-serif;max-width:70em;margin:1em auto;padding:0 1em;color:#222}"
    "table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:0.9em}"
    "th,td{border:1px solid #bbb;padding:0.2em 0.5em;text-align:left;vertical-align:top}"
    "th{background:#eee}caption{caption-side:top;text-align:left;padding:0.3em 0;max-width:60em}"
    "pre{background:#f6f6f6;padding:0.6em;overflow-x:auto}img{max-width:100%;height:auto}"
    "figure{margin:1em 0 2em}.warning{background:#fff4d6;border-left:4px solid #e6ab02;padding:0.4em 0.8em}"
)


def _html_table(table: Table) -> str:
    e = html.escape
    head = "".join(f"<th>{e(str(h))}</th>" for h in table.header)
    body = "".join("<tr>" + "".join(f"<td>{e(str(c))}</td>" for c in row) + "</tr>" for row in table.rows)
    return (
        f'<table id="{e(table.name)}" data-rows="{len(table.rows)}"><caption>{e(table.caption)}</caption>'
        f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    )


def _md_cell(text) -> str:
    return html.escape(" ".join(str(text).split()), quote=False).replace("|", "\\|")


def _md_table(table: Table) -> str:
    lines = [_md_cell(table.caption), "", "| " + " | ".join(_md_cell(h) for h in table.header) + " |"]
    lines.append("|" + " --- |" * len(table.header))
    lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in table.rows]
    return "\n".join(lines)


def _fence(text: str) -> str:
    longest = max((len(run) for run in re.findall(r"`+", text)), default=0)
    return "`" * max(3, longest + 1)


def write_report(directory, *, confidence: float = 0.95) -> list[Path]:
    """Write ``report.html``, ``report.md`` and the Markdown's ``report_*.png`` figures into the sweep directory
    ``directory`` (module docstring), each atomically; returns the paths written, the HTML first."""
    directory = Path(directory)
    content = build_report(directory, confidence=confidence)
    e = html.escape
    page = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{e(content['title'])}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{e(content['title'])}</h1>",
        "<ul>" + "".join(f"<li>{e(line)}</li>" for line in content["summary"]) + "</ul>",
    ]
    md = [f"# {_md_cell(content['title'])}", "", *[f"- {_md_cell(line)}" for line in content["summary"]], ""]
    page.append("<h2>Warnings</h2>")
    md += ["## Warnings", ""]
    if content["warnings"]:
        page.append(
            '<ul id="warnings">' + "".join(f'<li class="warning">{e(w)}</li>' for w in content["warnings"]) + "</ul>"
        )
        md += [f"- **warning:** {_md_cell(w)}" for w in content["warnings"]] + [""]
    else:
        page.append('<p id="warnings">None: the spec and its results give no study warning.</p>')
        md += ["None: the spec and its results give no study warning.", ""]
    pngs: dict[str, bytes] = {}
    blocks = 0
    for heading, items in content["sections"]:
        page.append(f"<h2>{e(heading)}</h2>")
        md += [f"## {_md_cell(heading)}", ""]
        for item in items:
            if isinstance(item, Table):
                page.append(_html_table(item))
                md += [_md_table(item), ""]
            elif isinstance(item, Figure):
                fig = item.draw()
                data = _png(fig)
                name = "report_" + item.file
                pngs[name] = data
                encoded = base64.b64encode(data).decode("ascii")
                page.append(
                    f'<figure><img src="data:image/png;base64,{encoded}" alt="{e(item.caption)}" '
                    f'data-file="{e(item.file)}"><figcaption>{e(item.caption)}</figcaption></figure>'
                )
                md += [f"![{_md_cell(item.caption)}]({quote(name)})", "", f"*{_md_cell(item.caption)}*", ""]
            elif item[0] == "code":
                _, language, text = item
                blocks += 1
                page.append(f'<pre id="code-{blocks}" class="{e(language)}"><code>{e(text)}</code></pre>')
                fence = _fence(text)
                md += [f"{fence}{language}", text.rstrip("\n"), fence, ""]
            else:
                page.append(f"<p>{e(item[1])}</p>")
                md += [_md_cell(item[1]), ""]
    page.append("</body></html>")
    written = []
    for name, data in pngs.items():
        write_atomic(directory / name, lambda f, data=data: f.write(data))
        written.append(directory / name)
    html_text = "\n".join(page) + "\n"
    md_text = "\n".join(md) + "\n"
    write_atomic(directory / HTML, lambda f: f.write(html_text.encode()))
    write_atomic(directory / MARKDOWN, lambda f: f.write(md_text.encode()))
    return [directory / HTML, directory / MARKDOWN, *written]
