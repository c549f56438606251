"""Results a team can read and share: ``jaxdelay report`` (HTML checked in a real headless browser, and its
Markdown twin), ``jaxdelay export`` (CSV, Parquet) and ``Results.to_xarray``, on one tiny sweep without a grid
and with two variants, and on hand-made results where a number must be checked by hand."""

from __future__ import annotations

import html
import itertools
import json
import os
import re
import shutil
import subprocess
import tempfile

import matplotlib.image
import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import cli
from jaxdelay.loop.metrics import OUTCOMES
from jaxdelay.report import study_figures, write_report
from jaxdelay.study import export, profiles
from jaxdelay.study.warnings import results_warnings, study_warnings

SPEC = """
seed = 3
n_draws = 12
n_steps = 30
T = 0.1
x0 = { uniform = [-5.0, 5.0] }

[plant]
a = { uniform = [-1.0, 1.0] }
b = { uniform = [0.5, 20.0] }
tau = { uniform = [0.0, 0.45] }

[regulator]
p = 5

[[variants]]
name = "paper"
[[variants]]
name = "told_d"
p = "d"
[[variants]]
name = "oracle"
controller = "oracle"
"""
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """A sweep run with --report, and its results."""
    root = tmp_path_factory.mktemp("share")
    config = root / "spec.toml"
    config.write_text(SPEC)
    out = root / "sweep"
    code = cli.main(["sweep", config, "--out", out, "--devices", "2", "--no-progress", "--quiet", "--report"])
    assert code == 0
    return out, jd.load_results(out / "results.npz")


def expected_rows(results) -> dict[str, int]:
    """The rows each table of the report must have, from the results."""
    names = results.variant_names
    per_variant = len(OUTCOMES) + ("growing" in results.columns)
    return {
        "outcomes": len(names) * per_variant,
        "settling": len(names),
        "compare": len(list(itertools.combinations(names, 2))),  # no grid: one row (all draws) per pair
        "environment": len(results.metadata) + 3,
    }


# --- the report, read as text ----------------------------------------------------------------------------


def test_sweep_report_writes_html_and_markdown_with_their_figures(swept):
    out, results = swept
    page = (out / "report.html").read_text()
    md = (out / "report.md").read_text()
    for heading in ("Warnings", "Outcomes", "Settling time", "Figures", "Variants compared", "The spec as run"):
        assert f"<h2>{heading}</h2>" in page and f"## {heading}" in md, heading
    for name, rows in expected_rows(results).items():
        assert f'<table id="{name}" data-rows="{rows}">' in page, name
    # Self-contained: every image is inline, nothing names another file or the network.
    sources = re.findall(r'src="([^"]*)"', page)
    assert sources and all(src.startswith("data:image/png;base64,") for src in sources)
    assert "href=" not in page and "http://" not in page and "https://" not in page
    figures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(figures) == len(sources)
    for name in figures:
        assert (out / name).read_bytes().startswith(PNG), name
        height, width, _ = matplotlib.image.imread(out / name).shape  # decodes
        assert height > 100 and width > 100, name
    # The warnings, each once, as the command line prints them before and after computing.
    expected = study_warnings(jd.SweepSpec.from_dict(results.spec)) + results_warnings(results)
    assert expected, "the tiny study's p = 5 start is far from its plants' scale: theta0_scale"
    assert page.count('<li class="warning">') == len(expected)
    for warning in expected:
        assert f'<li class="warning">{html.escape(warning.message)}</li>' in page
        assert html.escape(" ".join(warning.message.split()), quote=False).replace("|", "\\|") in md
    # The figures of a study without a grid are there, for every sampled parameter.
    files = re.findall(r'data-file="([^"]+)"', page)
    assert "settle_cdf.png" in files
    for parameter in ("a", "b", "tau", "x0"):
        assert f"parameter_{parameter}.png" in files
    assert {"failure_map_a_b.png", "failure_map_a_tau.png", "failure_map_b_tau.png"} < set(files)
    # The spec as run, as TOML that reads back as the spec.
    block = re.search(r'<pre id="code-1" class="toml"><code>(.*?)</code></pre>', page, re.S).group(1)
    assert jd.SweepSpec.from_toml_text(html.unescape(block)).to_dict() == results.spec
    # Versions and machine.
    for key in ("jax_version", "numpy_version", "jaxdelay_version", "machine"):
        assert f"<td>{key}</td>" in page, key


def test_settling_is_stated_in_seconds_with_its_censored_draws(swept):
    out, results = swept
    page = (out / "report.html").read_text()
    table = re.search(r'<table id="settling".*?</table>', page, re.S).group(0)
    for name in results.variant_names:
        s = profiles.settling(results.variant(name))
        assert s.unit == "s" and s.horizon == pytest.approx(3.0)
        cells = re.search(rf"<tr><td>{name}</td>(.*?)</tr>", table).group(1)
        assert f"<td>{s.n}</td><td>{s.n - s.n_censored}</td><td>{s.n_censored} (" in cells
        for q in profiles.QUANTILES:
            value, cut = s.quantile(q)
            assert (f"{value:.4g} s" if not cut else "&gt; 3 s (censored") in cells


def test_settling_quantiles_count_censored_draws_as_slow_not_fast():
    # 10 draws at T = 0.5: 6 settled at steps 1..6, 4 never (2 diverged, 2 still decaying).
    settle = np.array([1, 2, 3, 4, 5, 6, -1, -1, -1, -1])
    outcome = np.array([0] * 6 + [2, 2, 1, 1], np.int8)
    results = jd.Results({"settle_step": settle, "outcome": outcome}, spec={"T": 0.5, "n_steps": 40})
    s = profiles.settling(results)
    assert (s.n, s.n_censored, s.n_failed, s.unit, s.horizon) == (10, 4, 2, "s", 20.0)
    assert s.settled_fraction == 0.6
    assert s.quantile(0.5) == (2.5, False)  # the 5th of 10 draws: step 5, not the median of the 6 settled (3.5)
    assert s.quantile(0.6) == (3.0, False)
    assert s.quantile(0.61) == (None, True)  # the 7th draw never settled: beyond the horizon, not a number
    assert s.quantile(0.99) == (None, True)


def test_a_bad_directory_is_refused_naming_it_with_exit_2(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    cases = [
        (["report", tmp_path / "empty"], "is not a sweep directory: it has no results.npz"),
        (["report", tmp_path / "gone"], "is not a sweep directory: it is not a directory"),
        (["export", tmp_path / "empty"], "is not a sweep directory: it has no results.npz"),
        (["export", tmp_path / "empty", "--format", "xlsx"], "argument --format: invalid choice: 'xlsx'"),
    ]
    for argv, says in cases:
        assert cli.main(argv) == 2
        (line,) = capsys.readouterr().err.splitlines()
        assert says in line and line.startswith(f"jaxdelay {argv[0]}"), line
    assert not list((tmp_path / "empty").iterdir())


def test_every_text_is_escaped_in_html_and_markdown(tmp_path):
    names = ["<img src=x onerror=alert(1)>", "a|b & c"]
    n = 6
    results = jd.Results(
        {
            "draw": np.tile(np.arange(n), 2),
            "variant": np.repeat([0, 1], n),
            "settle_step": np.tile([3, 4, 5, -1, 2, 8], 2),
            "outcome": np.tile(np.array([0, 0, 0, 1, 0, 0], np.int8), 2),
            "x0": np.tile(np.linspace(-1, 1, n), 2),
        },
        spec={
            "n_steps": 10,
            "T": 0.1,
            "note": "</pre><script>bad()</script>",
            "variants": [{"name": v} for v in names],
        },
    )
    results.save(tmp_path / "results.npz")
    write_report(tmp_path)
    page = (tmp_path / "report.html").read_text()
    md = (tmp_path / "report.md").read_text()
    assert "<img src=x" not in page and "&lt;img src=x onerror=alert(1)&gt;" in page
    assert "<script>" not in page and "&lt;/pre&gt;&lt;script&gt;" in page
    assert "a|b &amp; c" in page
    assert "<img src=x" not in md.split("```")[0] and "a\\|b &amp; c" in md


def test_sobol_and_worst_results_in_the_directory_are_reported(swept, tmp_path):
    out, results = swept
    directory = tmp_path / "with_more"
    directory.mkdir()
    shutil.copy(out / "results.npz", directory / "results.npz")
    from jaxdelay.study.sobol import SobolResult

    sobol = SobolResult(
        names=("a", "b"),
        n=8,
        n_runs=32,
        seed=1,
        indices={
            "failure": {
                "S1": np.array([0.1, 0.5]),
                "S1_conf": np.array([0.05, 0.1]),
                "ST": np.array([0.2, 0.7]),
                "ST_conf": np.array([0.06, 0.2]),
            }
        },
        constant={"log10_settle": 1.0},
        means={"failure": 0.25, "log10_settle": 1.0},
        outputs={"failure": "not converged", "log10_settle": "log10(1 + settle step)"},
    )
    (directory / "sobol.json").write_text(json.dumps(sobol.to_dict()))
    worst = {
        "objective": "log_peak_ratio",
        "objective_meaning": "log10 of the peak ratio",
        "simulations": 10,
        "plants": [
            {
                "parameters": {"a": 0.5, "b": 2.0},
                "engine_value": 3.5,
                "reference_value": 3.5,
                "outcome": "diverged",
                "confirmed": True,
            },
            {
                "parameters": {"a": 0.1, "b": 9.0},
                "engine_value": 1.5,
                "reference_value": None,
                "outcome": "converged",
                "confirmed": False,
            },
        ],
    }
    (directory / "worst.json").write_text(json.dumps(worst))
    (directory / "worst.toml").write_text('seed = 0\n# a "worst" plant\n')
    write_report(directory)
    page = (directory / "report.html").read_text()
    assert '<table id="sobol" data-rows="3">' in page and "0.500 ± 0.100" in page
    assert '<table id="worst" data-rows="2">' in page and "a = 0.5, b = 2.0" in page
    assert "# a &quot;worst&quot; plant" in page
    assert 'data-file="sobol_indices.png"' in page
    assert (directory / "report_sobol_indices.png").read_bytes().startswith(PNG)


def test_an_overwrite_removes_the_report_it_belongs_to(swept, tmp_path, capsys):
    out, _ = swept
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    assert cli.main(["export", copy]) == 0
    config = tmp_path / "spec.toml"
    config.write_text(SPEC.replace("seed = 3", "seed = 4"))
    argv = ["sweep", config, "--out", copy, "--devices", "2", "--no-progress", "--quiet", "--overwrite"]
    assert cli.main(argv) == 0, capsys.readouterr().err
    left = {path.name for path in copy.iterdir()}
    assert not {"report.html", "report.md", "results.csv", "results.csv.json"} & left
    assert not any(name.startswith("report_") for name in left)


# --- the report, in a real browser ------------------------------------------------------------------------

PROBE = """<script>
window.addEventListener("load", () => {
  const out = document.createElement("pre");
  out.id = "probe";
  out.textContent = JSON.stringify({
    images: [...document.images].map(i => [i.dataset.file, i.complete, i.naturalWidth, i.naturalHeight]),
    tables: Object.fromEntries([...document.querySelectorAll("table")].map(t => [t.id, t.tBodies[0].rows.length])),
  });
  document.body.appendChild(out);
});
</script>"""


def browser() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


@pytest.mark.skipif(browser() is None, reason="no headless browser: install Debian's chromium (.ci/run does)")
def test_the_html_report_loads_in_a_headless_browser_with_every_image_and_row(swept, tmp_path):
    out, results = swept
    page = (out / "report.html").read_text()
    probed = tmp_path / "probed.html"
    probed.write_text(page.replace("</body>", PROBE + "</body>"))
    profile = tempfile.mkdtemp(prefix="jaxdelay-chromium-")
    try:
        done = subprocess.run(
            [
                browser(),
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                "--host-resolver-rules=MAP * ~NOTFOUND",  # nothing can be fetched: the page must not need to
                f"--user-data-dir={profile}",
                "--enable-logging=stderr",
                "--v=0",
                "--virtual-time-budget=10000",
                "--dump-dom",
                probed.as_uri(),
            ],
            capture_output=True,
            text=True,
            timeout=120,
            env={**os.environ, "HOME": profile},
        )
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    assert done.returncode == 0, done.stderr[-2000:]
    found = re.search(r'<pre id="probe">(.*?)</pre>', done.stdout, re.S)
    assert found, f"the page did not finish loading: {done.stdout[-500:]} {done.stderr[-1500:]}"
    probe = json.loads(html.unescape(found.group(1)))
    assert "Uncaught" not in done.stderr and "CONSOLE" not in done.stderr, done.stderr[-2000:]
    files = [f.file for f in study_figures(results)]
    assert [image[0] for image in probe["images"]][-len(files) :] == files
    for file, complete, width, height in probe["images"]:
        assert complete and width > 100 and height > 100, (file, width, height)
    for name, rows in expected_rows(results).items():
        assert probe["tables"][name] == rows, name


# --- exports ----------------------------------------------------------------------------------------------


def test_csv_round_trips_exactly_with_its_columns_described(swept, tmp_path, capsys):
    out, results = swept
    path = tmp_path / "draws.csv"
    assert cli.main(["export", out, "--format", "csv", "--out", path]) == 0
    assert capsys.readouterr().out.splitlines() == [f"wrote {path}", f"wrote {export.sidecar_path(path)}"]
    back = export.read_csv(path)
    assert back.equals(jd.Results(results.columns, results.spec, results.metadata, results.grid_axes))
    header = path.read_text().splitlines()[0].split(",")
    assert header == [*results.columns, "outcome_name", "variant_name"]
    described = json.loads(export.sidecar_path(path).read_text())["columns"]
    assert list(described) == header
    assert described["settle_time"]["units"] == "s" and described["settle_step"]["units"] == "steps"
    assert "censored" not in described["a"]["reading"] and "never" in described["settle_step"]["reading"]
    assert described["tau"]["meaning"] == "the sampled quantity plant.tau"
    # Plain CSV that pandas reads as it is.
    pd = pytest.importorskip("pandas")
    frame = pd.read_csv(path)
    assert list(frame["outcome_name"]) == list(results.outcome_names())
    np.testing.assert_array_equal(frame["settle_step"], results.columns["settle_step"])


def test_export_writes_into_the_sweep_directory_by_default(swept, tmp_path, capsys):
    out, _ = swept
    copy = tmp_path / "copy"
    copy.mkdir()
    shutil.copy(out / "results.npz", copy / "results.npz")
    assert cli.main(["export", copy]) == 0
    assert (copy / "results.csv").is_file() and (copy / "results.csv.json").is_file()


def test_parquet_round_trips_with_meaning_and_units_in_its_schema(swept, tmp_path, capsys):
    pq = pytest.importorskip("pyarrow.parquet", reason="pyarrow not installed (pip install 'jaxdelay[export]')")
    out, results = swept
    path = tmp_path / "draws.parquet"
    assert cli.main(["export", out, "--format", "parquet", "--out", path]) == 0
    back = export.read_parquet(path)
    assert back.equals(jd.Results(results.columns, results.spec, results.metadata, results.grid_axes))
    schema = pq.read_schema(path)
    field = schema.field("settle_time")
    assert field.metadata[b"units"] == b"s" and b"settle_step T" in field.metadata[b"meaning"]
    assert json.loads(schema.metadata[b"jaxdelay"])["spec"] == results.spec


def test_a_missing_pyarrow_is_named_with_its_extra_and_exit_2(swept, tmp_path, monkeypatch, capsys):
    out, _ = swept
    monkeypatch.setitem(__import__("sys").modules, "pyarrow", None)
    assert cli.main(["export", out, "--format", "parquet", "--out", tmp_path / "x.parquet"]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert "needs pyarrow" in line and "jaxdelay[export]" in line
    assert not (tmp_path / "x.parquet").exists()


def test_to_xarray_has_the_variants_and_grid_axes_as_dimensions(swept):
    pytest.importorskip("xarray", reason="xarray not installed (pip install 'jaxdelay[export]')")
    _, results = swept
    ds = results.to_xarray()
    assert list(ds["variant"].values) == list(results.variant_names)
    for name in results.variant_names:
        row = results.summary(variant=name).rows[0]
        one = ds.sel(variant=name)
        assert int(one["n"]) == row["n"] and float(one["converged_rate"]) == row["converged_rate"]
        assert float(one["converged_low"]) == row["converged_low"]
    assert ds["converged_rate"].attrs["units"] == "fraction of draws"
    assert "Wilson" in ds["converged_low"].attrs["meaning"]
    # On a grid: the grid's axes as dimensions, each cell its summary row.
    cell = np.repeat(np.arange(4), 3)
    outcome = np.array([0, 0, 1, 0, 0, 0, 2, 2, 2, 0, 1, 1], np.int8)
    grid = jd.Results(
        {"cell": cell, "outcome": outcome, "settle_step": np.where(outcome == 0, 5, -1)},
        grid_axes=[("p", [1, 2]), ("d", [0, 1])],
    )
    ds = grid.to_xarray()
    assert ds["converged_rate"].dims == ("p", "d")
    np.testing.assert_allclose(ds["converged_rate"].values, [[2 / 3, 1.0], [0.0, 1 / 3]])
    assert ds["converged_count"].sel(p=2, d=1).item() == 1


def test_to_xarray_without_xarray_says_what_to_install(monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "xarray", None)
    results = jd.Results({"outcome": np.zeros(2, np.int8), "settle_step": np.ones(2, np.int64)})
    with pytest.raises(ImportError, match=r"needs xarray.*jaxdelay\[export\]"):
        results.to_xarray()


def test_a_grid_study_reports_its_cells_heatmaps_and_per_cell_comparisons(tmp_path):
    # Two variants on a 2 x 2 (p, d) grid, 3 draws per cell.
    cell = np.repeat(np.arange(4), 3)
    outcome = np.array([0, 0, 1, 0, 0, 0, 2, 2, 2, 0, 1, 1], np.int8)
    n = cell.size
    results = jd.Results(
        {
            "draw": np.tile(np.arange(n), 2),
            "variant": np.repeat([0, 1], n),
            "cell": np.tile(cell, 2),
            "p": np.tile(np.array([1, 1, 2, 2])[cell], 2),
            "d": np.tile(np.array([0, 1, 0, 1])[cell], 2),
            "outcome": np.concatenate([outcome, np.zeros(n, np.int8)]),
            "settle_step": np.concatenate([np.where(outcome == 0, 5, -1), np.full(n, 4)]),
        },
        spec={"T": 0.1, "n_steps": 20, "variants": [{"name": "base"}, {"name": "new"}]},
        grid_axes=[("p", [1, 2]), ("d", [0, 1])],
    )
    results.save(tmp_path / "results.npz")
    write_report(tmp_path)
    page = (tmp_path / "report.html").read_text()
    assert '<table id="cells" data-rows="8">' in page  # 2 variants x 4 cells
    assert '<table id="compare" data-rows="5">' in page  # 1 pair x (all draws + 4 cells)
    files = re.findall(r'data-file="([^"]+)"', page)
    assert files == [
        "settle_heatmap_base.png",
        "failure_heatmap_base.png",
        "outcome_rates_base.png",
        "settle_heatmap_new.png",
        "failure_heatmap_new.png",
        "outcome_rates_new.png",
    ], "on a grid the heatmaps serve; no study figures"
    # Cell (p = 2, d = 0) of 'base': every draw diverged.
    assert "<tr><td>base</td><td>2</td><td>0</td><td>3</td><td>0.0%</td><td>[0.0, 56.1]</td><td>-</td></tr>" in page
