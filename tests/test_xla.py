"""jaxdelay._xla: the XLA:CPU setting added to XLA_FLAGS at import, and that the kernel's tests run with them."""

import os
import subprocess
import sys

import pytest

from jaxdelay import _xla

THRESHOLD = "=".join(_xla.WHILE_LOOP_THRESHOLD)


def test_this_test_process_runs_with_the_settings():
    # conftest imports jaxdelay before JAX computes anything, so every kernel test runs the configuration
    # users get; if this fails, the other tests check a kernel compiled differently.
    assert f"--xla_backend_extra_options={THRESHOLD}" in os.environ["XLA_FLAGS"].split()


@pytest.mark.parametrize(
    "flags, expected",
    [
        ("", f"--xla_backend_extra_options={THRESHOLD}"),
        (
            "--xla_force_host_platform_device_count=2",
            f"--xla_force_host_platform_device_count=2 --xla_backend_extra_options={THRESHOLD}",
        ),
        # the user's own threshold wins
        (
            "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0",
            "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0",
        ),
        # other backend options are kept: the threshold joins the map
        (
            "--xla_backend_extra_options=xla_cpu_fold_all_constants=true",
            f"--xla_backend_extra_options=xla_cpu_fold_all_constants=true,{THRESHOLD}",
        ),
    ],
)
def test_the_threshold_is_added_only_where_the_user_has_none(flags, expected):
    assert _xla.with_threshold(flags) == expected
    assert _xla.with_threshold(expected) == expected  # idempotent: importing twice adds nothing


def _import_in_subprocess(code: str, **env):
    environment = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXDELAY_XLA_DEFAULTS")}
    environment.update(env)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=environment, check=True)


def test_opt_out_leaves_xla_flags_untouched():
    run = _import_in_subprocess("import os, jaxdelay; print(os.environ.get('XLA_FLAGS'))", JAXDELAY_XLA_DEFAULTS="1")
    assert run.stdout.strip() == "None"


def test_importing_after_jax_computed_warns_and_changes_nothing():
    code = (
        "import os, warnings, jax.numpy as jnp; jnp.ones(2).block_until_ready()\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always'); import jaxdelay\n"
        "print(os.environ.get('XLA_FLAGS')); print(any('imported after JAX' in str(w.message) for w in caught))"
    )
    assert _import_in_subprocess(code).stdout.split() == ["None", "True"]


# Every controller, and the paper's regulator with each projection and RLS form (project_theta0 on, as by default),
# at p = 4; and the metric projection at p = 13, where its elimination gathers each draw's working set into a block
# (``metric_projection.BLOCKS_FROM``).
KERNELS = [("paper", projection, rls, 4) for projection in ("paper", "metric") for rls in ("covariance", "ud")]
KERNELS += [(controller, "paper", "covariance", 4) for controller in ("oracle", "fixed_delay_rls", "multi_model")]
KERNELS += [("paper", "metric", rls, 13) for rls in ("covariance", "ud")]


@pytest.mark.parametrize("controller, projection, rls, p", KERNELS)
def test_no_sweep_kernel_holds_a_scatter_or_a_sort(controller, projection, rls, p):
    """XLA:CPU compiles the scan over time into one function (the setting above) only if nothing inside it is a
    scatter or a sort; otherwise it silently runs as separately dispatched kernels, about half as fast and rounded
    differently (the metric kernel did until 2026-12-21). Checked on the lowered program, before XLA's passes."""
    import jax
    import numpy as np

    import jaxdelay as jd
    from jaxdelay.study.engine import Engine

    spec = jd.SweepSpec.from_dict(
        {
            "n_draws": 8,
            "n_steps": 5,
            "T": 0.1,
            "x0": 1.0,
            "controller": controller,
            "plant": {"a": {"uniform": [-1.0, 1.0]}, "b": {"uniform": [0.5, 2.0]}, "tau": {"uniform": [0.0, 0.4]}},
            "regulator": {"p": p, "projection": projection, "rls": rls},
        }
    )
    engine = Engine(spec, 8, jax.local_devices()[:1])
    indices = np.arange(8)
    # The sweep's own kernel (what run_sweep compiles), lowered only.
    text = engine.metrics.lower(*engine.inputs(engine.sample(indices), indices, engine.scenario)).as_text()
    assert "stablehlo.while" in text  # the scan is there to be compiled into one function
    assert "stablehlo.scatter" not in text and "stablehlo.sort" not in text
