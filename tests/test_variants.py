"""[[variants]]: every draw under every variant on common random numbers, one row per draw and variant."""

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay.study.store import chunk_path

BASE = """
seed = 3
n_steps = 150
T = 0.1
x0 = { uniform = [-5.0, 5.0] }

[plant]
a = { uniform = [0.0, 1.0] }
b = { uniform = [5.0, 25.0] }
delay_fraction = { uniform = [0.0, 1.0] }

[grid]
replicates = 6
p = [2, 4]
d = [0, 2, 4]
"""
VARIANTS = """
[[variants]]
name = "paper"
[[variants]]
name = "told_d"
p = "d"
[[variants]]
name = "known_delay"
controller = "fixed_delay_rls"
d_hat = "d"
[[variants]]
name = "oracle"
controller = "oracle"
[[variants]]
name = "metric"
projection = "metric"
"""
# What each variant is, as a spec of its own (told_d has no such spec: p = "d" exists in variants only).
ALONE = {
    "paper": "",
    "known_delay": 'controller = "fixed_delay_rls"\nd_hat = "d"\n',
    "oracle": 'controller = "oracle"\n',
}


def spec(text: str) -> jd.SweepSpec:
    return jd.SweepSpec.from_toml_text(text)


@pytest.fixture(scope="module")
def results():
    return jd.run_sweep(spec(BASE + VARIANTS), chunk_size=10, devices=1, progress=False)


def test_one_row_per_draw_and_variant_in_variant_then_draw_order(results):
    n = spec(BASE).n_draws
    assert results.variant_names == ("paper", "told_d", "known_delay", "oracle", "metric")
    assert len(results) == 5 * n
    np.testing.assert_array_equal(results.columns["variant"], np.repeat(np.arange(5), n))
    np.testing.assert_array_equal(results.columns["draw"], np.tile(np.arange(n), 5))


def test_each_variant_is_bitwise_the_sweep_of_its_own_spec(results):
    """Common random numbers: a variant's rows are what the spec with its settings alone gives, bit for bit."""
    for name, settings in ALONE.items():
        alone = jd.run_sweep(spec(settings + BASE), chunk_size=10, devices=1, progress=False)
        mine = results.variant(name)
        for column, values in alone.columns.items():
            np.testing.assert_array_equal(mine.columns[column], values, err_msg=f"{name}: {column}")


def test_the_told_variant_gets_the_true_delay_as_its_bound(results):
    told, paper = results.variant("told_d"), results.variant("paper")
    np.testing.assert_array_equal(told.columns["p"], told.columns["d"])
    for column in ("x0", "phi", "gamma1", "gamma2", "d", "cell"):  # the same draws
        np.testing.assert_array_equal(told.columns[column], paper.columns[column])
    # Told the delay, the regulator has no spare entries: it never does worse on failure here.
    assert (told.columns["outcome"] == 0).sum() >= (paper.columns["outcome"] == 0).sum()


def assert_invariant(text, results, tmp_path):
    """Chunk size, devices, an out directory and a resume change no bit of ``results`` (``text``'s sweep)."""
    two = jd.run_sweep(spec(text), chunk_size=5, devices=2, progress=False)
    assert len(two.metadata["devices"]) == 2
    for column, values in results.columns.items():
        np.testing.assert_array_equal(two.columns[column], values, err_msg=column)
    out = tmp_path / "sweep"
    other = jd.run_sweep(spec(text), out, chunk_size=7, devices=1, progress=False)
    for column, values in results.columns.items():
        np.testing.assert_array_equal(other.columns[column], values, err_msg=column)
    chunk_path(out, 2).unlink()
    resumed = jd.run_sweep(spec(text), out, devices=1, progress=False, resume=True)
    for column, values in results.columns.items():
        np.testing.assert_array_equal(resumed.columns[column], values, err_msg=column)


def test_chunk_size_devices_and_resume_do_not_change_a_bit(results, tmp_path):
    assert_invariant(BASE + VARIANTS, results, tmp_path)


# Stresses the spec has, off (noise_std = 0, a bound no input reaches, a delay change after the horizon), which
# variants override; and the rounding-sensitivity re-runs, which every variant makes on its own rows.
STRESS = """
[stress]
noise_std = 0.0
u_max = 1e300
delay_change_step = 1000
d_after = 0
"""
SENSITIVITY = "[sensitivity]\npeak_ratio_above = 2.0\n"
# name -> (overrides in the [[variants]] table, the same as [stress] lines of a spec of its own)
STRESSED = {
    "clean": ("", ""),
    "noisy": ("noise_std = 0.05\n", "noise_std = 0.05\n"),
    "saturated": ("u_max = { uniform = [0.5, 3.0] }\n", "u_max = { uniform = [0.5, 3.0] }\n"),
    "jump": ("delay_change_step = 60\nd_after = 6\n", "delay_change_step = 60\nd_after = 6\n"),
    "known_noisy": ('controller = "fixed_delay_rls"\nd_hat = "d"\nnoise_std = 0.05\n', "noise_std = 0.05\n"),
}
STRESSED_TEXT = (
    BASE
    + STRESS
    + SENSITIVITY
    + "".join(f'[[variants]]\nname = "{name}"\n{table}' for name, (table, _) in STRESSED.items())
    + '[[variants]]\nname = "told_noisy"\np = "d"\nnoise_std = 0.05\n'
)


def alone_with_stress(name: str) -> str:
    """The spec that runs variant ``name`` of ``STRESSED_TEXT`` on its own: its [stress] lines replace the spec's."""
    lines = STRESSED[name][1]
    controller = 'controller = "fixed_delay_rls"\nd_hat = "d"\n' if name == "known_noisy" else ""
    overridden = {line.split(" = ")[0] for line in lines.splitlines()}
    kept = "".join(line + "\n" for line in STRESS.strip().splitlines()[1:] if line.split(" = ")[0] not in overridden)
    return controller + BASE + "[stress]\n" + kept + lines + SENSITIVITY


@pytest.fixture(scope="module")
def stressed():
    return jd.run_sweep(spec(STRESSED_TEXT), chunk_size=10, devices=1, progress=False)


def test_variants_override_stresses_on_common_draws_bitwise_as_their_own_specs(stressed):
    """Each variant's rows, stress overrides and sensitivity re-runs included, are what the spec with that
    [stress] alone gives: the same plant, x0 and noise stream per draw."""
    for name in STRESSED:
        alone = jd.run_sweep(spec(alone_with_stress(name)), chunk_size=10, devices=1, progress=False)
        mine = stressed.variant(name)
        assert set(mine.columns) == set(alone.columns) | {"variant"}
        for column, values in alone.columns.items():
            np.testing.assert_array_equal(mine.columns[column], values, err_msg=f"{name}: {column}")


def test_stress_overrides_act_and_the_stresses_at_off_run_as_the_unstressed_spec(stressed):
    clean, noisy, saturated = (stressed.variant(n).columns for n in ("clean", "noisy", "saturated"))
    assert (clean["n_saturated"] == 0).all() and (saturated["n_saturated"] > 0).any()
    assert (noisy["noise_std"] == 0.05).all() and not np.array_equal(noisy["control_effort"], clean["control_effort"])
    assert ((saturated["u_max"] >= 0.5) & (saturated["u_max"] < 3.0)).all()
    np.testing.assert_array_equal(stressed.variant("told_noisy").columns["p"], clean["d"])
    plain = jd.run_sweep(spec(BASE + SENSITIVITY), chunk_size=10, devices=1, progress=False)
    for column, values in plain.columns.items():
        np.testing.assert_array_equal(clean[column], values, err_msg=column)
    assert stressed.variant("noisy").columns["sensitivity_checked"].any()


def test_stress_overrides_with_sensitivity_are_chunk_device_and_resume_invariant(stressed, tmp_path):
    assert_invariant(STRESSED_TEXT, stressed, tmp_path)


def test_a_summary_needs_the_variant(results):
    with pytest.raises(ValueError, match="variant=NAME"):
        results.summary()
    assert results.summary(variant="oracle").rows[0]["n"] == spec(BASE).n_draws


@pytest.mark.parametrize(
    "text, match",
    [
        ('[[variants]]\nname = "a"\n[[variants]]\nname = "a"\n', "already the name"),
        ('[[variants]]\nname = "a"\nd_hat = 1\n', r"d_hat applies to a controller told an assumed delay"),
        ('[[variants]]\nname = "a"\np = "x"\n', 'p must be "d"'),
        ('[[variants]]\nname = "a"\nfoo = 1\n', r"variants\[0\].foo is not a known key"),
        ('[[variants]]\nname = "a"\ncontroller = "oracle"\nprojection = "metric"\n', "no meaning with controller"),
        ('[[variants]]\nname = "1a"\n', "name must be a name"),
        ('[[variants]]\nname = "a"\nnoise_std = 0.1\n', r"variants\[0\].noise_std: the spec has no stress.noise_std"),
        ('[[variants]]\nname = "a"\nd = 1\n', r"variants\[0\].d is not a known key"),
    ],
)
def test_bad_variants_are_errors_naming_the_key(text, match):
    with pytest.raises(ValueError, match=match):
        spec(BASE + text)


#: fixed_delay_rls's whole d_hat lies in [0, p] (README, "Baselines and stresses"), p the one the variant runs
#: with: the draw's own (grid p = [2, 4]: d_hat <= 2), its own whole number, or with p = "d" the draw's true
#: delay (grid d = [0, 2, 4]: d_hat <= 0; a draw with d = 0 has p = 0, where d_hat = 1 is outside [0, p]).
@pytest.mark.parametrize("own_p, largest", [("", 2), ("p = 3\n", 3), ('p = "d"\n', 0)], ids=["own", "3", "d"])
def test_a_fixed_delay_variants_d_hat_is_at_most_the_smallest_p_it_runs_with(own_p, largest):
    def with_d_hat(d_hat):
        return spec(BASE + f'[[variants]]\nname = "a"\ncontroller = "fixed_delay_rls"\n{own_p}d_hat = {d_hat}\n')

    assert with_d_hat(largest).parsed_variants[0].d_hat == largest
    refused = (
        rf'variants\[0\]\.d_hat must be "p", "d" or a whole number in \[0, smallest p = {largest}\], got {largest + 1}'
    )
    with pytest.raises(ValueError, match=refused):
        with_d_hat(largest + 1)


@pytest.mark.parametrize(
    "text, match",
    [
        ('[[variants]]\nname = "a"\nnoise_std = -0.1\n', r"variants\[0\].noise_std must be >= 0"),
        ('[[variants]]\nname = "a"\nu_max = { uniform = [0.0, 1.0] }\n', r"variants\[0\].u_max must be > 0"),
        ('[[variants]]\nname = "a"\nd_after = 1.5\n', r"variants\[0\].d_after must be a whole number"),
    ],
)
def test_bad_stress_overrides_are_errors_naming_the_key(text, match):
    with pytest.raises(ValueError, match=match):
        spec(BASE + STRESS + text)


def test_a_grid_axis_stress_cannot_be_overridden():
    text = BASE.replace("d = [0, 2, 4]", "d = [0, 2, 4]\nnoise_std = [0.0, 0.1]")
    with pytest.raises(ValueError, match=r"variants\[0\].noise_std: stress.noise_std is a grid axis"):
        spec(text + '[[variants]]\nname = "a"\nnoise_std = 0.2\n')


def test_the_resource_check_counts_one_row_per_draw_and_variant(monkeypatch):
    from jaxdelay.study import sweep

    seen = {}

    def check(spec, engine, rows, *args):
        seen["rows"] = rows
        raise ValueError("stop here")  # nothing runs

    monkeypatch.setattr(sweep, "check_resources", check)
    with pytest.raises(ValueError, match="stop here"):
        jd.run_sweep(spec(BASE + VARIANTS), devices=1, progress=False)
    assert seen["rows"] == 5 * spec(BASE).n_draws


def test_a_variant_as_a_spec_of_its_own_is_the_spec_its_rows_are_of(results):
    with_variants = spec(BASE + VARIANTS)
    for name, settings in ALONE.items():
        assert with_variants.variant_spec(name) == spec(settings + BASE), name
    stressed = spec(STRESSED_TEXT)
    for name in STRESSED:
        assert stressed.variant_spec(name) == spec(alone_with_stress(name)), name
    # The metric projection, in [regulator]: the variant's own spec runs its rows.
    metric = with_variants.variant_spec("metric")
    assert metric.options.projection == "metric" and not metric.parsed_variants
    alone = jd.run_sweep(metric, chunk_size=10, devices=1, progress=False)
    for column, values in alone.columns.items():
        np.testing.assert_array_equal(results.variant("metric").columns[column], values, err_msg=column)


def test_a_variant_spec_with_a_whole_number_p_replaces_the_bound():
    fixed = spec(BASE.replace("p = [2, 4]\n", "").replace("[grid]", "[regulator]\np = 4\n[grid]"))
    two = fixed.replace(variants=[{"name": "a"}, {"name": "p2", "p": 2}]).variant_spec("p2")
    assert two.regulator["p"] == 2 and two == fixed.replace(regulator={"p": 2})


def test_a_variant_no_spec_without_variants_can_say_is_refused_by_name():
    with_variants = spec(BASE + VARIANTS)
    with pytest.raises(ValueError, match="variant 'told_d' has p = \"d\", the draw's own delay"):
        with_variants.variant_spec("told_d")
    with pytest.raises(ValueError, match="variant must be one of \\['paper', 'told_d'"):
        with_variants.variant_spec("nope")
    on_axis = spec(BASE + '[[variants]]\nname = "a"\n[[variants]]\nname = "b"\np = 3\n')
    with pytest.raises(ValueError, match="a p of its own on a grid axis p"):
        on_axis.variant_spec("b")


def test_falsify_worst_case_and_sobol_refuse_variants():
    with_variants = spec(BASE + VARIANTS)
    for run in (
        lambda: jd.worst_case(with_variants, budget=10),
        lambda: jd.sobol(with_variants, 8),
        lambda: __import__("jaxdelay.falsify.shrink", fromlist=["falsify"]).falsify(with_variants, "settle_step >= 0"),
    ):
        with pytest.raises(
            ValueError, match=r"without \[\[variants\]\] \(one row per draw\): choose one of .* with --variant NAME"
        ):
            run()


def test_each_variant_compiles_once_for_the_whole_sweep():
    import jax

    from jaxdelay.study.engine import Engine

    first = spec(BASE + VARIANTS)
    jd.run_sweep(first, chunk_size=10, devices=1, progress=False)  # several calls per variant
    engine = Engine(first, 10, [jax.devices()[0]])
    kernels = {id(run.metrics): run.metrics for run in engine.runs}
    compiled = sum(f._cache_size() for f in kernels.values())
    # One compiled kernel per distinct (scenario, width), whatever the number of calls.
    assert compiled == len({(run.scenario, run.n) for run in engine.runs})
    jd.run_sweep(spec(BASE.replace("seed = 3", "seed = 4") + VARIANTS), chunk_size=10, devices=1, progress=False)
    assert sum(f._cache_size() for f in kernels.values()) == compiled


def test_process_shards_merge_by_variant_then_draw(results, tmp_path):
    out = tmp_path / "run"
    for index in (0, 1):
        jd.run_sweep(
            spec(BASE + VARIANTS), out, chunk_size=7, devices=1, progress=False, process_index=index, process_count=2
        )
    merged = jd.merge(out)
    for column, values in results.columns.items():
        np.testing.assert_array_equal(merged.columns[column], values, err_msg=column)


def test_a_variant_may_set_an_option_back_to_its_default():
    """On a spec with the metric projection, a variant may ask for the paper's L (and the oracle, which has no
    projection, needs it); the canonical table keeps what differs from the spec's, and reads back the same."""
    inherited = BASE.replace("[grid]", '[regulator]\nprojection = "metric"\n[grid]')
    metric = spec(
        inherited
        + '[[variants]]\nname = "m"\n[[variants]]\nname = "l"\nprojection = "paper"\n'
        + '[[variants]]\nname = "o"\ncontroller = "oracle"\nprojection = "paper"\n'
    )
    assert [v.scenario.options.projection for v in metric.parsed_variants] == ["metric", "paper", "paper"]
    assert [dict(v).get("projection") for v in metric.variants] == [None, "paper", "paper"]
    assert jd.SweepSpec.from_dict(metric.to_dict()) == metric
    with pytest.raises(ValueError, match="no meaning with controller = 'oracle'"):
        spec(inherited + '[[variants]]\nname = "o"\ncontroller = "oracle"\n')


def test_the_cli_runs_falsify_with_one_variant(tmp_path):
    import io

    from jaxdelay import cli

    config = tmp_path / "variants.toml"
    config.write_text(BASE + VARIANTS)

    def falsify(*extra):
        out, err = io.StringIO(), io.StringIO()
        code = cli.main(["falsify", str(config), "--require", "d >= 0", *extra], out=out, err=err)
        return code, out.getvalue(), err.getvalue()

    code, out, err = falsify("--variant", "known_delay")
    assert (code, err) == (0, "") and "no counterexample: all 36 draws satisfy" in out
    code, _, err = falsify()
    assert code == 2 and "choose one of ['paper', 'told_d', 'known_delay', 'oracle', 'metric'] with --variant" in err
    code, _, err = falsify("--variant", "told_d")
    assert code == 2 and "only a sweep with [[variants]] runs it" in err


# Initial estimates and covariances compared on common draws: the paper's start against a nominal model's, and
# the paper's P0 = 5 against a larger one and a drawn one (drawn from the subkey the spec's own P0 uses).
STARTS = """
[[variants]]
name = "paper"
[[variants]]
name = "nominal"
theta0 = { nominal = { a = 0.5, b = 15.0 } }
[[variants]]
name = "P0_50"
P0 = 50.0
[[variants]]
name = "P0_drawn"
P0 = { log_uniform = [1.0, 100.0] }
"""
#: BASE with one fixed p = 4 (no p axis), where theta0 may be a vector of p + 3 numbers.
FIXED_P = BASE.replace("p = [2, 4]\n", "").replace("[grid]", "[regulator]\np = 4\n[grid]")
VECTORS = """
[[variants]]
name = "paper"
[[variants]]
name = "vector"
theta0 = [1.0, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2]
[[variants]]
name = "p2"
p = 2
theta0 = [1.0, 0.3, 0.3, 0.3, 0.3]
"""

STARTS_ALONE = {
    "nominal": "[regulator]\ntheta0 = { nominal = { a = 0.5, b = 15.0 } }\n",
    "P0_50": "[regulator]\nP0 = 50.0\n",
}


@pytest.mark.parametrize("text", [BASE + STARTS, FIXED_P + VECTORS], ids=["nominal_and_P0", "vectors"])
def test_theta0_and_P0_variants_are_bitwise_the_sweeps_of_their_own_specs(text):
    with_variants = spec(text)
    results = jd.run_sweep(with_variants, chunk_size=10, devices=1, progress=False)
    for name in with_variants.variant_names:
        alone = with_variants.variant_spec(name)
        assert not alone.parsed_variants
        rows = jd.run_sweep(alone, chunk_size=10, devices=1, progress=False)
        mine = results.variant(name)
        for column, values in rows.columns.items():
            np.testing.assert_array_equal(mine.columns[column], values, err_msg=f"{name}: {column}")
    # The overrides act: the initial estimate and P0 change the runs, on the same draws.
    paper = results.variant("paper").columns
    for name in with_variants.variant_names[1:]:
        mine = results.variant(name).columns
        np.testing.assert_array_equal(mine["x0"], paper["x0"])
        assert not np.array_equal(mine["control_effort"], paper["control_effort"]), name
    if "P0_drawn" in with_variants.variant_names:
        P0 = results.variant("P0_drawn").columns["P0"]
        assert ((P0 >= 1.0) & (P0 < 100.0)).all() and len(np.unique(P0)) == len(P0)


def test_theta0_and_P0_variants_say_what_they_set_and_read_back():
    starts = spec(BASE + STARTS)
    assert starts.variant_spec("nominal").regulator["theta0"] == {"nominal": {"a": 0.5, "b": 15.0}}
    assert starts.variant_spec("nominal") == spec(BASE.replace("[grid]", STARTS_ALONE["nominal"] + "[grid]"))
    assert starts.variant_spec("P0_50") == spec(BASE.replace("[grid]", STARTS_ALONE["P0_50"] + "[grid]"))
    assert starts.variant_spec("paper") == spec(BASE)  # the paper's start and P0 = 5: nothing to carry
    assert dict(starts.variants[3]) == {"name": "P0_drawn", "controller": "paper", "P0": {"log_uniform": (1.0, 100.0)}}
    assert jd.SweepSpec.from_toml_text(starts.to_toml()) == starts
    assert [v.theta0 for v in spec(FIXED_P + VECTORS).parsed_variants] == [
        None,
        (1.0, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2),
        (1.0, 0.3, 0.3, 0.3, 0.3),
    ]
    # A variant without theta0 or P0 runs with the spec's own.
    inherited = spec(
        FIXED_P.replace("p = 4\n", "p = 4\nP0 = 7.0\ntheta0 = [1.0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]\n") + VECTORS
    )
    assert inherited.parsed_variants[0].theta0 == inherited.theta0 == (1.0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1)
    assert inherited.variant_spec("paper").regulator["P0"] == 7.0


@pytest.mark.parametrize(
    "base, text, match",
    [
        (BASE, "theta0 = [1.0, 0.4, 0.4, 0.4, 0.4]", r"variants\[0\]\.theta0 as a vector needs the variant's p fixed"),
        (BASE, 'p = "d"\ntheta0 = [1.0, 0.4]', r"variants\[0\]\.theta0 as a vector .* p = \"d\""),
        (FIXED_P, "theta0 = [1.0, 0.4, 0.4]", r"variants\[0\]\.theta0 must have p \+ 3 = 7 entries, got 3"),
        (FIXED_P, "p = 2\ntheta0 = [1.0, 0.4, 0.4, 0.4, 0.4, 0.4, 0.4]", r"variants\[0\]\.theta0 must have p \+ 3 = 5"),
        (FIXED_P, 'theta0 = [1.0, "x", 0.4, 0.4, 0.4, 0.4, 0.4]', r"variants\[0\]\.theta0"),
        (BASE, "theta0 = { nominal = { a = 0.5 } }", r"variants\[0\]\.theta0\.nominal takes exactly a and b"),
        (BASE, "theta0 = { nominal = { a = 0.5, b = -1.0 } }", r"variants\[0\]\.theta0\.nominal"),
        (BASE, "theta0 = { paper = true }", r"variants\[0\]\.theta0 must be a list of p \+ 3 numbers or"),
        (BASE, "P0 = 0.0", r"variants\[0\]\.P0 must be > 0"),
        (BASE, "P0 = { uniform = [-1.0, 1.0] }", r"variants\[0\]\.P0"),
        (
            BASE.replace("d = [0, 2, 4]", "d = [0, 2, 4]\nP0 = [5.0, 50.0]"),
            "P0 = 1.0",
            r"variants\[0\]\.P0: regulator.P0 is a grid axis",
        ),
    ],
)
def test_bad_theta0_and_P0_overrides_are_errors_naming_the_key(base, text, match):
    with pytest.raises(ValueError, match=match):
        spec(base + f'[[variants]]\nname = "a"\n{text}\n')


def test_a_variant_changing_p_under_a_spec_theta0_vector_needs_its_own():
    vector = FIXED_P.replace("p = 4\n", "p = 4\ntheta0 = [1.0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]\n")
    with pytest.raises(ValueError, match=r"variants\[0\]\.p: .*give it a variants\[0\]\.theta0 of its own"):
        spec(vector + '[[variants]]\nname = "a"\np = 2\n')
    own = spec(vector + '[[variants]]\nname = "a"\np = 2\ntheta0 = [1.0, 0.3, 0.3, 0.3, 0.3]\n').variant_spec("a")
    assert own.regulator["p"] == 2 and own.theta0 == (1.0, 0.3, 0.3, 0.3, 0.3)
