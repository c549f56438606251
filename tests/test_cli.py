"""The ``jaxdelay`` command line: one in-process ``paper`` run, and bad arguments failing cleanly."""

import io
import re
import subprocess
import sys

import numpy as np
import pytest
from test_faults import TINY

from jaxdelay import cli, frozen_loop_margins, load_results, paper, reference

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


# --- the options every command that computes shares -----------------------------------------------------------

COMPUTING = {  # each command with the arguments it requires
    "paper": [],
    "sweep": [],
    "falsify": ["spec.toml", "--require", "d >= 0"],
    "worst": ["spec.toml"],
    "sobol": ["spec.toml"],
}
SHARED = ("--out", "--devices", "--no-progress", "--quiet", "--no-compile-cache")


def option_help(command: str, capsys) -> dict[str, str]:
    """Each option's entry in ``jaxdelay COMMAND --help`` (its metavar and help, one line), its default cut off."""
    assert cli.main([command, "--help"]) == 0
    text = capsys.readouterr().out
    entries = re.split(r"\n  (?=-)", text.split("options:", 1)[1])
    found = {}
    for entry in filter(str.strip, entries):
        entry = " ".join(entry.split())
        found[entry.split()[0].rstrip(",")] = re.sub(r" \(default: [^)]*\)$", "", entry)
    return found


def test_every_computing_command_has_the_shared_options_with_one_meaning(capsys):
    helps = {command: option_help(command, capsys) for command in COMPUTING}
    for option in SHARED:
        texts = {command: found[option] for command, found in helps.items()}
        assert len(set(texts.values())) == 1, texts
    assert "--out DIR directory for the command's files" in helps["sweep"]["--out"]
    assert "--devices N CPU devices to run the draws on, one core each" in helps["sweep"]["--devices"]


@pytest.mark.parametrize("command", COMPUTING)
def test_more_devices_than_cores_is_refused_before_anything_runs(command, capsys):
    from jaxdelay.study.devices import available_cores, cpu_device_limit

    limit = cpu_device_limit()
    assert limit >= available_cores()
    assert cli.main([command, *COMPUTING[command], "--devices", str(limit + 1)]) == 2
    line = capsys.readouterr().err.strip()
    assert f"argument --devices: must be a whole number in [1, {limit}], got '{limit + 1}'" in line
    assert cli.main([command, *COMPUTING[command], "--devices", "999"]) == 2


def only_warnings(err: str) -> bool:
    """Whether stderr holds nothing but the study's warnings, which --quiet keeps (they can save a study)."""
    return all(line.startswith("warning: ") for line in err.splitlines())


def test_quiet_prints_the_one_line_result(tmp_path, capsys):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / "sweep"
    assert cli.main(["sweep", config, "--out", out, "--devices", "2", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert only_warnings(captured.err)
    assert captured.out.splitlines() == [f"0 of 4 draws converged; wrote {out / 'results.npz'} and its figures"]
    assert (out / "outcome_rates.png").is_file()
    # falsify: exit 1 for a counterexample, and with --out the draws and the counterexample's spec
    argv = ["falsify", config, "--require", "settle_step >= 0", "--out", tmp_path / "falsify", "--quiet"]
    assert cli.main([*argv, "--devices", "2"]) == 1
    captured = capsys.readouterr()
    assert only_warnings(captured.err) and len(captured.out.splitlines()) == 1
    assert captured.out.startswith("4 of 4 draws violate 'settle_step >= 0'; counterexample: a = ")
    assert f"wrote {tmp_path / 'falsify' / 'counterexample.toml'}" in captured.out
    assert len(load_results(tmp_path / "falsify" / "falsify.npz")) == 4
    assert cli.main(["paper", "--steps", "30", "--out", tmp_path / "paper", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert only_warnings(captured.err)
    (line,) = captured.out.splitlines()
    assert re.fullmatch(
        rf"\d+ of 12 cases settled within 30 steps; wrote 6 figures to {re.escape(str(tmp_path))}/paper", line
    )


def test_worst_writes_its_result_into_out(tmp_path, capsys):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / "worst"
    argv = ["worst", config, "--budget", "8", "--starts", "2", "--report", "1", "--out", out, "--quiet"]
    assert cli.main([*argv, "--devices", "2"]) == 0
    captured = capsys.readouterr()
    assert only_warnings(captured.err) and len(captured.out.splitlines()) == 1
    assert captured.out.startswith("worst log_peak_ratio = ")
    for name in ("worst.toml", "worst.json"):
        assert (out / name).is_file() and f"wrote {out / name}" in captured.out


def test_a_long_message_keeps_its_start_and_end(monkeypatch, tmp_path, capsys):
    def reject(*args, **kwargs):
        raise ValueError("x0 must be a number, got '" + "a" * 10**6 + "' (the end)")

    monkeypatch.setattr(cli, "simulate", reject)
    assert cli.main(["paper", "--out", tmp_path]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("jaxdelay paper: error: x0 must be a number, got 'aaa") and line.endswith("' (the end)")
    assert " ... " in line and len(line) <= 1000 + len("jaxdelay paper: error: ")


# A grid of two axes: show --figures redraws the heatmaps as well as the outcome rates.
GRID = (
    TINY.replace("n_draws = 4\n", "")
    .replace("p = 5\n", "")
    .replace("tau = { uniform = [0.0, 0.45] }", "delay_fraction = { uniform = [0.0, 1.0] }")
    + "\n[grid]\nreplicates = 2\np = [2, 3]\nd = [0, 1]\n"
)
PNG = b"\x89PNG\r\n\x1a\n"


def test_show_figures_redraws_a_sweeps_figures_from_its_results(tmp_path, capsys):
    config = tmp_path / "grid.toml"
    config.write_text(GRID)
    out = tmp_path / "sweep"
    assert cli.main(["sweep", config, "--out", out, "--devices", "2", "--no-progress"]) == 0
    figures = sorted(path.name for path in out.glob("*.png"))
    assert figures == ["failure_heatmap.png", "outcome_rates.png", "settle_heatmap.png"]
    results = (out / "results.npz").read_bytes()
    for name in figures:
        (out / name).unlink()
    capsys.readouterr()
    assert cli.main(["show", out, "--figures", "--by", "tauu"]) == 2
    assert "jaxdelay show: error: --by: by must be one of" in capsys.readouterr().err
    assert not list(out.glob("*.png")), "a bad --by is refused before any figure is drawn"
    assert cli.main(["show", out, "--figures", "--by", "d"]) == 0
    printed = capsys.readouterr().out.splitlines()
    drawn = ["settle_heatmap.png", "failure_heatmap.png", "outcome_rates.png"]  # in the order sweep draws them
    assert [line for line in printed if line.startswith("wrote ")] == [f"wrote {out / name}" for name in drawn]
    for name in figures:
        assert (out / name).read_bytes().startswith(PNG), name
    assert (out / "results.npz").read_bytes() == results, "nothing recomputed or rewritten"


def test_show_figures_refuses_what_is_not_a_sweeps_results_on_one_line(tmp_path, capsys):
    np.savez(tmp_path / "results.npz", x=np.arange(3))
    missing = tmp_path / "gone" / "results.npz"
    cases = [
        (["show", tmp_path, "--figures"], "results.npz is not a jaxdelay results file"),
        (["show", missing, "--figures"], "No such file or directory"),
        (["show", tmp_path, "--by", "d"], "--by groups the outcome-rate figure: it needs --figures"),
    ]
    for argv, says in cases:
        assert cli.main(argv) == 2
        (line,) = capsys.readouterr().err.splitlines()
        assert line.startswith("jaxdelay show: error: ") and says in line, line
    assert not list(tmp_path.glob("*.png"))


MARGIN_ROW = re.compile(r"^\s*(\d+)\s+(\d+)\s+(\d\.\d{4})\s+(\S+)\s+(\S+)\s+(-?\d+)\s*$")


def test_paper_margins_are_those_of_the_reference_runs_final_estimate(tmp_path):
    """``--margins``: per case the frozen loop's margins, here recomputed from jaxdelay.reference's own run."""
    out, err = io.StringIO(), io.StringIO()
    assert cli.main(["paper", "--out", tmp_path, "--steps", str(STEPS), "--margins"], out=out, err=err) == 0
    rows = [m.groups() for m in map(MARGIN_ROW.match, out.getvalue().splitlines()) if m]
    assert [(int(p), int(d)) for p, d, *_ in rows] == list(paper.CASES)
    for p, d, radius, low, high, delay in rows:
        p, d = int(p), int(d)
        run = reference.simulate(
            paper.PHI,
            paper.GAMMA1,
            paper.GAMMA2,
            d,
            p,
            paper.X0,
            STEPS,
            phi_min=paper.PHI_MIN,
            gamma_min=paper.GAMMA_MIN,
            P0=paper.P0,
        )
        want = frozen_loop_margins(paper.PHI, paper.GAMMA1, paper.GAMMA2, d, run["theta_hat"][-1])
        assert float(radius) == pytest.approx(want.spectral_radius, abs=1e-4)
        assert float(low) == pytest.approx(want.gain_margin_lower, rel=1e-3) and float(low) < 1 < float(high)
        assert float(high) == pytest.approx(want.gain_margin_upper, rel=1e-3)
        assert int(delay) == want.delay_margin
