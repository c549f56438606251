"""The ``jaxdelay`` command line: one in-process ``paper`` run, and bad arguments failing cleanly."""

import io
import re
import subprocess
import sys

import numpy as np
import pytest

from jaxdelay import cli, paper

FIGURES = (
    "fig2_eta_p5_d5.png",
    "fig3_u_p5.png",
    "fig4_x_p5.png",
    "fig5_eta_p10_d10.png",
    "fig6_u_p10.png",
    "fig7_x_p10.png",
)
ROW = re.compile(r"^\s*(\d+)\s+(\d+)\s+(-?\d+)\s+(\S+)\s+(\S+)\s+(\S+)\s*$")
STEPS = 200


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    """``jaxdelay paper --steps 200`` run once in-process: (exit code, stdout, stderr, out dir)."""
    out_dir = tmp_path_factory.mktemp("paper") / "figs"  # does not exist yet: the command creates it
    out, err = io.StringIO(), io.StringIO()
    code = cli.main(["paper", "--out", out_dir, "--steps", str(STEPS)], out=out, err=err)
    return code, out.getvalue(), err.getvalue(), out_dir


def table_rows(text):
    return [tuple(m.groups()) for m in map(ROW.match, text.splitlines()) if m]


def test_paper_exits_zero_quietly(paper_run):
    code, _, err, _ = paper_run
    assert code == 0
    assert err == ""


def test_paper_writes_the_six_figures(paper_run):
    _, stdout, _, out_dir = paper_run
    for name in FIGURES:
        path = out_dir / name
        assert path.is_file(), name
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        assert len(data) > 20_000, f"{name} is suspiciously small ({len(data)} bytes)"
        assert f"wrote {path}" in stdout


def test_paper_figures_are_not_blank(paper_run):
    from matplotlib.image import imread

    _, _, _, out_dir = paper_run
    for name in FIGURES:
        image = imread(out_dir / name)
        assert image.shape[0] > 400 and image.shape[1] > 600, name
        assert np.std(image[..., :3]) > 0.05, f"{name} looks blank"


def test_paper_table_has_the_twelve_cases(paper_run):
    _, stdout, _, _ = paper_run
    rows = table_rows(stdout)
    assert [(int(p), int(d)) for p, d, *_ in rows] == list(paper.CASES)
    for p, d, settle, peak_x, peak_u, final_x in rows:
        assert 0 < int(settle) < STEPS, f"p = {p}, d = {d} did not settle"
        peak_x, peak_u, final_x = float(peak_x), float(peak_u), float(final_x)
        assert peak_x >= paper.X0  # |x_0| = 2 is itself a sample
        assert np.isfinite(peak_u) and peak_u > 0
        assert 0 <= final_x < 1e-8 * paper.X0  # settled at tol 1e-8 means the last sample is within too


def test_paper_table_header_states_the_tolerance(paper_run):
    _, stdout, _, _ = paper_run
    assert stdout.count("1e-08 * |x0|") == 2  # one header per group, default --tol 1e-8
    assert f"|x_{STEPS - 1}|" in stdout


@pytest.mark.parametrize(
    "argv",
    [
        ["paper", "--steps", "0"],
        ["paper", "--steps", "abc"],
        ["paper", "--steps", "2.5"],
        ["paper", "--tol", "-1"],
        ["paper", "--tol", "nan"],
        ["paper", "--tol", "inf"],
        ["paper", "--bogus"],
        ["paper", "extra"],
        ["frobnicate"],
        [],
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv, capsys):
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert "error" in lines[0] and "Traceback" not in captured.err


def test_value_error_from_the_package_exits_2_with_one_line(monkeypatch, tmp_path, capsys):
    def reject(*args, **kwargs):
        raise ValueError("n_steps must be\na whole number >= 1")

    monkeypatch.setattr(cli, "simulate", reject)
    assert cli.main(["paper", "--out", tmp_path]) == 2
    err = capsys.readouterr().err
    assert err.splitlines() == ["jaxdelay paper: error: n_steps must be a whole number >= 1"]


def test_unusable_out_directory_exits_2(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    assert cli.main(["paper", "--out", blocker / "figs"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "--out" in err


def test_help_returns_zero(capsys):
    assert cli.main(["--help"]) == 0
    assert "paper" in capsys.readouterr().out
    assert cli.main(["paper", "--help"]) == 0
    assert "--steps" in capsys.readouterr().out


def test_python_dash_m_jaxdelay_reports_bad_arguments():
    result = subprocess.run(
        [sys.executable, "-m", "jaxdelay", "paper", "--steps", "0"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 2
    # Only our line, whatever the runtime itself may log (e.g. JAX platform warnings) around it.
    ours = [line for line in result.stderr.splitlines() if line.startswith("jaxdelay paper: error:")]
    assert len(ours) == 1 and "--steps" in ours[0]
    assert "Traceback" not in result.stderr
