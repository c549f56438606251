"""Tests run strict: x64 (jaxdelay's own setting, asserted here), no implicit rank promotion, two CPU devices."""

import os
import tempfile

import jax
import pytest
from hypothesis import HealthCheck, settings

# The CLI keeps compiled kernels on disk; tests (and their subprocesses) use a throwaway directory, never ~/.cache.
os.environ.setdefault("JAXDELAY_CACHE_DIR", tempfile.mkdtemp(prefix="jaxdelay-test-xla-"))

import jaxdelay  # noqa: E402,F401  (switches on x64)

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
