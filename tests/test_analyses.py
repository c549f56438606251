"""Smoke test of the analyses scripts: each runs with --quick into its default directory, analyses/quick/,
writes the figures it lists and a JSON of numbers that are sane and consistent with each other, and leaves
the published analyses/figures/ byte for byte as it was.

Each script's tests share one xdist group (``analysis``), so its quick run happens once, in one worker, and
the scripts' runs spread over the workers instead of queueing in one (tests/conftest.py)."""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

ANALYSES = Path(__file__).resolve().parent.parent / "analyses"
PUBLISHED = ANALYSES / "figures"
QUICK = ANALYSES / "quick"
sys.path.insert(0, str(ANALYSES))
import claims_vs_choices as V  # noqa: E402
import fair_comparison as F  # noqa: E402

import _common  # noqa: E402

SCRIPTS = (
    "paper_section4",
    "mismatch_heatmap",
    "failure_regions",
    "lyapunov",
    "baselines",
    "stresses",
    "projection_fix",
    "defaults",
    "cost_of_the_bound",
    "fair_comparison",
    "claims_vs_choices",
    "divergence_evidence",
)


def analysis(name: str):
    """The xdist group of ``name``'s tests: they run in the worker that ran its quick run."""
    return pytest.mark.xdist_group(f"analysis-{name}")


EACH_SCRIPT = [pytest.param(name, marks=analysis(name)) for name in SCRIPTS]


def published() -> dict[str, str]:
    """sha256 of every file under analyses/figures/, by name."""
    return {str(p.relative_to(PUBLISHED)): hashlib.sha256(p.read_bytes()).hexdigest() for p in PUBLISHED.rglob("*")}


@functools.cache
def run_once(name: str):
    """Run ``name`` with --quick and no --out, into analyses/quick/, once per test process (a failed run
    too); return the finished process and the published files' hashes from before and after the run."""
    # Nothing stale: the previous run's JSON and figures go first (other scripts may be writing beside them).
    old = QUICK / f"{name}.json"
    if old.exists():
        for fig in json.loads(old.read_text())["figures"]:
            (QUICK / fig).unlink(missing_ok=True)
        old.unlink()
    before = published()
    proc = subprocess.run(
        [sys.executable, str(ANALYSES / f"{name}.py"), "--quick"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ANALYSES.parent,
    )
    return proc, before, published()


def quick_run(name: str):
    """(out dir, parsed JSON, stdout) of ``name``'s quick run, and the published hashes from before and after."""
    proc, before, after = run_once(name)
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return (QUICK, json.loads((QUICK / f"{name}.json").read_text()), proc.stdout), before, after


@pytest.mark.parametrize("name", EACH_SCRIPT)
def test_quick_run_leaves_the_published_figures_unchanged(name):
    _, before, after = quick_run(name)
    assert before, "analyses/figures/ holds the published figures"
    assert after == before


def test_quick_figures_say_quick_in_their_title(tmp_path):
    def run(quick):
        return _common.Run("title_test", argparse.Namespace(quick=quick, out=tmp_path, seed=0))

    marked, plain = Figure(), Figure()
    marked.suptitle("a figure")
    run(True).figure(marked, "marked.png")
    run(False).figure(plain, "plain.png")
    assert marked.get_suptitle() == f"{_common.QUICK_MARK}\na figure" and "QUICK" in _common.QUICK_MARK
    assert plain.get_suptitle() == ""


def test_quick_defaults_to_its_own_directory_and_refuses_the_published_one():
    assert _common.parse_args("x", ["--quick"]).out == QUICK
    assert _common.parse_args("x", []).out == PUBLISHED
    with pytest.raises(SystemExit):
        _common.parse_args("x", ["--quick", "--out", str(PUBLISHED)])


def check_rate(r):
    assert 0 <= r["k"] <= r["n"]
    if r["n"]:
        assert r["rate"] == pytest.approx(r["k"] / r["n"])
        assert 0.0 <= r["low"] <= r["rate"] <= r["high"] <= 1.0
    else:
        assert r["rate"] is None


@pytest.mark.parametrize("name", EACH_SCRIPT)
def test_script_writes_its_figures_and_json(name):
    d, data, stdout = quick_run(name)[0]
    assert data["script"] == name and data["quick"] is True
    assert data["figures"], "every script draws something"
    for fig in data["figures"]:
        path = d / fig
        assert path.exists() and path.stat().st_size > 10_000, fig
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"wrote {path}" in stdout
    assert math.isfinite(data["wall_time_s"]) and data["wall_time_s"] > 0
    for key in data["numbers"]:
        assert f"{key}:" in stdout, f"{key} is in the JSON but was not printed"


@analysis("fair_comparison")
def test_fair_comparison_numbers_are_consistent():
    """Every condition ran the same controllers; the equal-peak limit is the smallest median peak |u| and no
    controller's peak exceeds it there; the equal-effort pole is the one nearest the paper's effort."""
    _, data, _ = quick_run("fair_comparison")[0]
    nums = data["numbers"]
    for p in F.QUICK["ps"]:
        labels = (*F.STARTS, "equal peak |u|")
        rows = {label: {n: nums[f"p = {p}, {label}: {n}"] for n in F.VARIANTS} for label in labels}
        limit = nums[f"p = {p}: equal peak |u| limit U"]
        assert limit == min(row["peak_abs_u"][0] for row in rows["matched"].values())
        for label, by_name in rows.items():
            for row in by_name.values():
                check_rate(row["failure"])
                assert row["excess_settle"][0] >= 0  # beyond the known-plant oracle, never below it
            if label == "equal peak |u|":
                assert all(row["peak_abs_u"][0] <= limit for row in by_name.values())
                assert all(0.0 <= row["saturated_share"] <= 1.0 for row in by_name.values())
            else:
                assert all(row["saturated_share"] == 0.0 for row in by_name.values())
        assert rows["matched"]["oracle"]["excess_settle"][0] == 0
        # The paper's regulator and the oracle do not read initial_gain: the matched and native starts agree.
        for name in ("paper", "oracle"):
            assert rows["matched"][name] == rows["native"][name]
        by_pole = nums[f"p = {p}: predictor - paper by pole"]
        gaps = {float(q): abs(row["control_effort"]["median"]) for q, row in by_pole.items()}
        pole = nums[f"p = {p}: equal-effort pole"]
        assert gaps[pole] == min(gaps.values())
        chosen = nums[f"p = {p}: equal-effort predictor - paper: excess_settle"]
        assert chosen["all"] == by_pole[str(pole)]["excess_settle"]


@analysis("claims_vs_choices")
def test_claims_vs_choices_numbers_are_consistent():
    """Every level of every decider is reported with its three verdicts; the default level of each decider
    is the same study (the same draws, the same settings), so its verdicts agree across deciders."""
    _, data, _ = quick_run("claims_vs_choices")[0]
    nums = {k: v for k, v in data["numbers"].items() if " = " in k}

    expected = len(V.X0) + len(V.PSI_ENTRIES) + len(V.PHI_MINS) + len(V.TOLERANCES)
    assert len(nums) == expected
    for row in nums.values():
        check_rate(row["theorem1_converged"])
        check_rate(row["lemma1_V_rose"])
        rho, low, high = row["mismatch_rho"]
        assert rho is None or (-1.0 <= rho <= 1.0 and -1.0 <= low <= high <= 1.0)
    # The paper's psi entry 0.4 and the default tolerance 1e-3: the same sweep twice, the same verdicts.
    paper_theta0, default_tol = nums["psi sum = 2.8"], nums["tolerance = 0.001"]
    for key in ("theorem1_converged", "lemma1_V_rose", "mismatch_rho"):
        assert paper_theta0[key] == default_tol[key]


@analysis("paper_section4")
def test_paper_section4_numbers_are_consistent():
    _, data, _ = quick_run("paper_section4")[0]
    nums = data["numbers"]
    rows = nums["cases"]
    assert [(r["p"], r["d"]) for r in rows] == [(5, d) for d in range(6)] + [(10, d) for d in range(5, 11)]
    for r in rows:
        # A looser tolerance is met no later than a tighter one.
        assert r["settle_0.1"] <= r["settle_0.001"] <= r["settle_1e-08"] or r["settle_1e-08"] == -1
        assert r["peak_abs_x"] >= 2.0 and r["final_abs_x"] <= r["peak_abs_x"]
        assert 0 <= r["n_V_rises"] <= nums["n_steps"] and r["V_rises_off_projected"] <= r["n_V_rises"]
    assert nums["all_converge_1e-8"] == all(r["settle_1e-08"] >= 0 for r in rows)
    assert nums["max_final_abs_x"] == max(r["final_abs_x"] for r in rows)
    assert nums["cases_with_V_rises"] == sum(r["n_V_rises"] > 0 for r in rows)
    for p in (5, 10):
        claim = nums[f"p{p}_peak_vs_d"]
        assert claim["peak_abs_x"] == [r["peak_abs_x"] for r in rows if r["p"] == p]
        s = nums[f"p{p}_settle_vs_mismatch_tol0.1"]
        assert s["nondecreasing"] == all(a <= b for a, b in zip(s["settle"], s["settle"][1:], strict=True))
        assert s["spearman"] is None or -1.0 <= s["spearman"] <= 1.0


@analysis("mismatch_heatmap")
def test_mismatch_heatmap_numbers_are_consistent():
    _, data, _ = quick_run("mismatch_heatmap")[0]
    nums = data["numbers"]
    setup, cells = nums["setup"], nums["cells"]
    assert len(cells) == len(setup["p"]) * len(setup["d"])
    assert all(c["n"] == setup["replicates"] for c in cells)
    assert sum(c["n"] for c in cells) == setup["n_draws"]
    for c in cells:
        assert c["converged"] + c["diverged"] + c["not_settled"] == c["n"]
        assert c["failure_low"] <= c["failure_rate"] <= c["failure_high"]
        if c["settle_median"] is not None:
            assert 0 <= c["settle_median"] <= c["settle_p90"] < setup["n_steps"]
    inside = [c for c in cells if c["d"] <= c["p"]]
    agg = nums["converged_d_le_p"]
    check_rate(agg)
    assert agg["k"] == sum(c["converged"] for c in inside) and agg["n"] == sum(c["n"] for c in inside)
    for key in ("converged_d_eq_p_plus_1", "converged_d_ge_p_plus_2"):
        check_rate(nums[key])
    worst = nums["worst_cell_d_le_p"]
    assert worst["failure_rate"] == max(c["failure_rate"] for c in inside)


@analysis("failure_regions")
def test_failure_regions_numbers_are_consistent():
    _, data, _ = quick_run("failure_regions")[0]
    nums = data["numbers"]
    for key in ("A_regions", "B_regions", "D2_regions", "D3_regions"):
        for region in nums[key].values():
            check_rate(region)
            assert sum(region["outcomes"].values()) == region["n"]
            assert region["outcomes"]["converged"] == region["k"]
    for region in nums["F_regions"].values():
        check_rate(region)
    for rows in nums["E_marginals"].values():
        for row in rows:
            check_rate(row)
        # Every draw inside the assumptions falls in exactly one bin of each parameter.
        assert sum(row["n"] for row in rows) == nums["E_setup"]["draws_inside"]
    for pair in nums["F_paired_zero"].values():
        assert pair["stable_converged"]["n"] == pair["unstable_converged"]["n"]
        assert pair["stable_converged"]["k"] - pair["unstable_converged"]["k"] == (
            pair["only_stable_converged"] - pair["only_unstable_converged"]
        )
    for region in nums["D1_d_beyond_p"].values():
        check_rate(region)
    for region in nums["D4_theta0"].values():
        check_rate(region)
    for band in nums["C_by_x0"].values():
        check_rate(band["converged"])
        assert sum(band["outcomes"]) == band["converged"]["n"]


@analysis("lyapunov")
def test_lyapunov_numbers_are_consistent():
    _, data, _ = quick_run("lyapunov")[0]
    nums = data["numbers"]
    n = nums["census_setup"]["n_draws"]
    rise = nums["draws_with_a_rise"]
    check_rate(rise)
    assert rise["n"] == n
    assert nums["rises_off_projected_steps"] <= nums["rise_steps_total"]
    assert rise["k"] <= nums["rise_steps_total"]
    with_, without = nums["converged_with_rises"], nums["converged_without_rises"]
    check_rate(with_), check_rate(without)
    assert with_["n"] + without["n"] == n
    assert nums["failed_draws"] == n - with_["k"] - without["k"]
    assert nums["failed_draws_with_rises"] <= nums["failed_draws"]
    ce = nums["smallest_counterexample"]
    # The counterexample is one: V rose across L while (26), the Euclidean inequality, held.
    assert ce["V_after_L"] > ce["V_prev"]
    assert ce["euclid_L"] <= ce["euclid_rls"]
    assert ce["V_rls"] == pytest.approx(ce["eq32_predicted_V"], rel=1e-9)
    assert ce["kernel_V"][1] == pytest.approx(ce["V_after_L"], rel=1e-9)
    assert ce["V_after_metric_projection"] <= ce["V_rls"] * (1 + 1e-12)
    for case in nums["counterfactual"].values():
        assert case["loop_matches_reference_first_80"]
        assert case["metric_projection"]["n_V_rises"] == 0, "(27) holds for the metric projection"


@analysis("projection_fix")
def test_projection_fix_numbers_are_consistent():
    _, data, _ = quick_run("projection_fix")[0]
    nums = data["numbers"]
    for projection in ("paper", "metric"):
        for row in nums["per_p"][projection]:
            for key in ("failed", "diverged", "V_rose", "sensitive"):
                check_rate(row[key])
                assert row[key]["n"] == row["n"]
            assert row["sensitive"]["k"] <= row["checked"] <= row["n"]
    # Lemma 1 holds with the metric projection: V never rose (beyond rounding) in any draw.
    assert all(row["V_rose"]["k"] == 0 for row in nums["per_p"]["metric"])
    # a quick run has the six p = 5 cases
    assert [r["p"] for r in nums["paper_cases"]["metric"]] == [5] * 6 and nums["paper_cases_worst_final_abs_x"][
        "metric"
    ] < 1e-8
    assert all(v > 0 for v in nums["seconds_per_draw_step"].values())


@analysis("defaults")
def test_defaults_numbers_are_consistent():
    _, data, _ = quick_run("defaults")[0]
    nums = data["numbers"]
    table = nums["table"]
    assert table, "at least one setting"
    for row in table.values():
        check_rate(row["theorem1_converged"]), check_rate(row["lemma1_V_rose"])
        assert row["theorem1_converged"]["n"] == sum(row["outcomes_d_le_p"].values())
        assert row["theorem1_converged"]["k"] == row["outcomes_d_le_p"]["converged"]
        z = row["zero_paired"]
        check_rate(z["stable_converged"]), check_rate(z["unstable_converged"])
        # Discordant pairs account for the whole difference between the two converged counts.
        assert z["stable_converged"]["k"] - z["unstable_converged"]["k"] == (
            z["only_stable_converged"] - z["only_unstable_converged"]
        )
        assert 0.0 < z["mcnemar_p"] <= 1.0
        assert set(row["pinned_counterexamples"].values()) <= {"converged", "diverged", "not_settled"}
    # The nominal start is inside L's set: L at k = 0 changes nothing, the runs are identical.
    assert all(same for key, same in nums["project_theta0_makes_no_difference"].items() if "nominal" in key)
    # The pinned cases diverge under the package's defaults (as tests/test_properties.py pins them).
    assert set(table["phi_min=0.5, paper theta0, L at k=0: yes"]["pinned_counterexamples"].values()) == {"diverged"}


def test_falsify_spec_is_at_the_paper_consistent_settings():
    """analyses/falsify_paper_settings.toml (README section 0): the paper's theta0 (no theta0 key), P0 = 5,
    phi_min < 0.1 so that theta0 is inside L's set, plants with phi >= 1 > phi_min and b > 0."""
    from jaxdelay.model import paper
    from jaxdelay.study.spec import SweepSpec

    text = (ANALYSES / "falsify_paper_settings.toml").read_text()
    spec = SweepSpec.from_toml_text(text).to_dict()
    regulator, plant = spec["regulator"], spec["plant"]
    assert "theta0" not in regulator and regulator["P0"] == paper.P0 and regulator["k0"] == 0
    assert regulator["phi_min"] < paper.THETA0_PHI
    assert plant["a"]["uniform"][0] >= 0.0 and plant["b"]["uniform"][0] > 0.0
    assert spec["grid"]["p"] == list(range(1, 13)) and spec["grid"]["d"] == list(range(0, 13))


def test_paired_zero_test_pairs_each_draw_with_its_mirror():
    """The pair is (stable, mirrored) whatever order gamma1, gamma2 come in; a zero on the unit circle
    (gamma1 == gamma2) is its own mirror, so no pair can be discordant."""
    import jaxdelay as jd

    config = jd.RegulatorConfig(p=2, phi_min=0.5, gamma_min=0.01)
    phi, d, x0 = np.array([1.05, 1.6, 2.5, 1.2]), np.array([0, 1, 2, 2]), np.array([2.0, -1.0, 3.0, 0.5])
    g1, g2 = np.array([1.0, 0.2, 2.0, 0.7]), np.array([1.1, 1.5, 0.3, 0.7])
    as_given = _common.paired_zero_test(phi, g1, g2, d, x0, config, 200)
    swapped = _common.paired_zero_test(phi, g2, g1, d, x0, config, 200)
    assert as_given == swapped
    circle = _common.paired_zero_test(phi, g1, g1, d, x0, config, 200)
    assert circle["only_stable_converged"] == circle["only_unstable_converged"] == 0
    assert circle["stable_converged"] == circle["unstable_converged"] and circle["mcnemar_p"] == 1.0


@analysis("divergence_evidence")
def test_divergence_evidence_numbers_are_consistent():
    d, data, _ = quick_run("divergence_evidence")[0]
    nums = data["numbers"]
    cases = nums["cases"]
    assert set(cases) == {"pinned counterexamples", "region A sample"}  # a quick run skips the falsify case
    table = (d / "divergence_evidence.md").read_text()
    for group, rows in cases.items():
        exact = nums[f"{group}: exact class"]
        assert set(exact) == {"grows", "returned", "undecided"} and sum(exact.values()) == len(rows)
        assert sum(nums[f"{group}: kernel after bound"].values()) == len(rows)
        for r in rows:
            assert 0 < r["exact_agreed_steps"] <= r["n_steps"] and r["exact_checked_against_digits"] < r["exact_digits"]
            assert r["float64_agrees_with_exact_steps"] <= r["n_steps"]
            if r["exact_class"] == "returned":
                assert r["exact_last_log10_abs_x"] <= math.log10(1e-3 * abs(r["x0"]))
            if r["exact_class"] == "grows":
                assert r["exact_rate_decades_per_step"] > 0 and r["exact_last_log10_abs_x"] > 12
            assert f"| {r['case']} |" in table and f"**{r['exact_class']}**" in table
    census = nums["A_kernel_after_bound"]
    assert sum(census["after_bound_of_diverged"].values()) == census["diverged"]
    assert census["after_bound_of_diverged"]["within_bound"] == 0  # a diverged draw passed the bound
