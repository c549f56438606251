"""Tests run strict: x64 (jaxdelay's own setting, asserted here), no implicit rank promotion, two CPU devices."""

import atexit
import os
import shutil
import tempfile

import jax
import pytest
from hypothesis import HealthCheck, settings

# Compiled programs are kept on disk for the whole run, in one throwaway directory (never ~/.cache), removed at the
# end by the process that made it (the xdist workers and every subprocess inherit it): JAX's persistent compilation
# cache as jaxdelay sets it up for the CLI. The workers and the subprocesses (the CLI, the analyses' quick runs, which
# compile many of the same kernels) then load a program another one compiled instead of compiling it again; a
# loaded program is the same machine code. Measured on a full run: the analyses' quick runs 205 s -> 133 s of CPU.
if "JAXDELAY_CACHE_DIR" not in os.environ:
    os.environ["JAXDELAY_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxdelay-test-xla-")
    atexit.register(shutil.rmtree, os.environ["JAXDELAY_CACHE_DIR"], ignore_errors=True)
for name, value in (  # for subprocesses: JAX reads these when it is imported
    ("JAX_COMPILATION_CACHE_DIR", os.environ["JAXDELAY_CACHE_DIR"]),
    ("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0"),
    ("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1"),
):
    os.environ.setdefault(name, value)

import jaxdelay  # noqa: E402,F401  (switches on x64)

jaxdelay.enable_compilation_cache(os.environ["JAX_COMPILATION_CACHE_DIR"])  # this process: jax was imported above
jax.config.update("jax_numpy_rank_promotion", "raise")
# Two XLA CPU devices, so sweep tests can compare one device with two in this process.
TEST_DEVICES = 2
jaxdelay.use_cpu_devices(TEST_DEVICES)

# "ci" is derandomized and bounded so the suite's time is predictable; "thorough" is for local runs:
#   HYPOTHESIS_PROFILE=thorough python -m pytest
settings.register_profile(
    "ci", derandomize=True, max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("thorough", max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(autouse=True, scope="session")
def _x64_is_on():
    assert jax.config.jax_enable_x64, "importing jaxdelay must switch on 64-bit floats"


#: The xdist groups that take longest, slowest first (each group's summed `--durations=0` times in a full run); the
#: others follow in the order collected. The order only decides which worker runs what when: it changes no check.
SLOW_FIRST = (
    "tests/test_kernel.py",
    "tests/test_combinations.py",
    "tests/test_options.py",
    "tests/test_worst.py",
    "tests/test_simulate.py",
    "tests/test_sweep.py",
    "tests/test_controllers.py",
    "analysis-failure_regions",
    "tests/test_stresses.py",
    "analysis-projection_fix",
    "tests/test_properties.py",
    "analysis-stresses",
    "tests/test_theta0.py",
    "tests/test_faults.py",
    "tests/test_variants.py",
    "tests/test_falsify.py",
    "tests/test_metric_projection.py",
    "tests/test_rate_metrics.py",
    "tests/test_spec.py",
    "tests/test_multi_model.py",
    "tests/test_regulator.py",
    "analysis-baselines",
    "analysis-paper_section4",
    "analysis-defaults",
    "analysis-mismatch_heatmap",
    "tests/test_cli.py",
    "analysis-lyapunov",
    "analysis-cost_of_the_bound",
)


def pytest_collection_modifyitems(items):
    """Put each test file in one xdist group (a module's fixtures run once, in one worker) unless its tests name
    their own group (the analyses' quick runs, one group each), and queue the groups known to be slow first:
    `--dist loadgroup --no-loadscope-reorder` (pyproject.toml) hands groups to the workers in this order, so a
    slow group never starts last while the other worker idles."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.get_closest_marker("xdist_group").args[0], len(rank)))
