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


def test_chunk_size_devices_and_resume_do_not_change_a_bit(results, tmp_path):
    two = jd.run_sweep(spec(BASE + VARIANTS), chunk_size=5, devices=2, progress=False)
    assert len(two.metadata["devices"]) == 2
    for column, values in results.columns.items():
        np.testing.assert_array_equal(two.columns[column], values, err_msg=column)
    out = tmp_path / "sweep"
    other = jd.run_sweep(spec(BASE + VARIANTS), out, chunk_size=7, devices=1, progress=False)
    for column, values in results.columns.items():
        np.testing.assert_array_equal(other.columns[column], values, err_msg=column)
    chunk_path(out, 2).unlink()
    resumed = jd.run_sweep(spec(BASE + VARIANTS), out, devices=1, progress=False, resume=True)
    for column, values in results.columns.items():
        np.testing.assert_array_equal(resumed.columns[column], values, err_msg=column)


def test_a_summary_needs_the_variant(results):
    with pytest.raises(ValueError, match="variant=NAME"):
        results.summary()
    assert results.summary(variant="oracle").rows[0]["n"] == spec(BASE).n_draws


@pytest.mark.parametrize(
    "text, match",
    [
        ('[[variants]]\nname = "a"\n[[variants]]\nname = "a"\n', "already the name"),
        ('[[variants]]\nname = "a"\nd_hat = 1\n', "d_hat applies to controller = 'fixed_delay_rls' only"),
        ('[[variants]]\nname = "a"\np = "x"\n', 'p must be "d"'),
        ('[[variants]]\nname = "a"\nfoo = 1\n', r"variants\[0\].foo is not a known key"),
        ('[[variants]]\nname = "a"\ncontroller = "oracle"\nprojection = "metric"\n', "no meaning with controller"),
        ('[[variants]]\nname = "1a"\n', "name must be a name"),
    ],
)
def test_bad_variants_are_errors_naming_the_key(text, match):
    with pytest.raises(ValueError, match=match):
        spec(BASE + text)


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


def test_falsify_worst_case_and_sobol_refuse_variants():
    with_variants = spec(BASE + VARIANTS)
    for run in (
        lambda: jd.worst_case(with_variants, budget=10),
        lambda: jd.sobol(with_variants, 8),
        lambda: __import__("jaxdelay.falsify.shrink", fromlist=["falsify"]).falsify(with_variants, "settle_step >= 0"),
    ):
        with pytest.raises(ValueError, match=r"without \[\[variants\]\]"):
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
