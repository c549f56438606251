"""The XLA:CPU setting the kernel runs twice as fast with, put into ``XLA_FLAGS`` when jaxdelay is imported.

``xla_cpu_small_while_loop_byte_threshold`` (a backend option): XLA:CPU runs a while loop as a sequence
of separately dispatched kernels per iteration ("thunks": 84 per step of this scan at p = 5,
``benchmarks/profile_step.py``), unless the loop touches fewer than this many bytes, in which case the
whole loop is compiled into one function. XLA's threshold is 1 kB; the scan over time touches a few
hundred kB. A loop that holds a scatter or a sort (anywhere inside it, nested loops included) is never compiled
into one function (XLA's ``SmallWhileLoopHoistingPass``), so the kernels use gathers only
(``metric_projection._solve_lanes``). Measured at p = 5, one device (benchmarks/README.md, "XLA:CPU setting
and block size"): 7.5e6 draw-steps/s at 256 draws with XLA's default, 1.2e7 with this setting, 1.5e7 with it in
blocks of 64 draws (``kernel.BLOCK``).

XLA reads ``XLA_FLAGS`` once, when JAX starts its backend (its first computation), so importing
jaxdelay first is enough. The setting changes how the loop is compiled, not the equations: the
compiler contracts some multiplies and adds differently, so results move in the last bits (and a
rounding-sensitive draw can change outcome; analyses/README.md, Notes). The kernel's tests (against the
plain-numpy reference, lane, chunk-size and device invariance) run with it. A threshold already in the
user's ``XLA_FLAGS`` is left as it is; ``JAXDELAY_XLA_DEFAULTS=1`` leaves ``XLA_FLAGS`` untouched.

Not set, though faster: ``--xla_cpu_prefer_vector_width=512`` (AVX-512 vectors; 1.3x more draw-steps/s
on top of this setting). With it a draw's rounding depended on its lane in the block (in the
``fixed_delay_rls`` controller, lanes 16-23 of 64 differed from the rest in the last bit from step 8),
so results would depend on how a sweep is chunked.
"""

from __future__ import annotations

import os
import warnings

#: The environment variables that decide how XLA compiles the kernel (``in_force``).
ENVIRONMENT = ("XLA_FLAGS", "JAXDELAY_XLA_DEFAULTS")
#: The flag of ``XLA_FLAGS`` that only splits the CPU into devices: results do not depend on the device count.
_DEVICE_COUNT = "--xla_force_host_platform_device_count="
#: The (key, value) jaxdelay adds to the ``xla_backend_extra_options`` map of ``XLA_FLAGS``.
WHILE_LOOP_THRESHOLD = ("xla_cpu_small_while_loop_byte_threshold", "1000000000")
_EXTRA = "--xla_backend_extra_options"


def with_threshold(flags: str) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with jaxdelay's setting added unless the user has set it."""
    tokens = flags.split()
    key, value = WHILE_LOOP_THRESHOLD
    extra = [i for i, token in enumerate(tokens) if token.startswith(_EXTRA + "=")]
    if not extra:
        tokens.append(f"{_EXTRA}={key}={value}")
    elif key not in tokens[extra[-1]]:
        tokens[extra[-1]] += f",{key}={value}"  # the option is a comma-separated map: keep the user's entries
    return " ".join(tokens)


def configure() -> None:
    """Add the setting to ``XLA_FLAGS`` if JAX's backend has not started; warn if it has (it would not apply)."""
    if os.environ.get("JAXDELAY_XLA_DEFAULTS") == "1":
        return
    from jax._src import xla_bridge  # no public API says whether the backend has started

    flags = os.environ.get("XLA_FLAGS", "")
    if xla_bridge.backends_are_initialized():
        if with_threshold(flags) != flags:
            warnings.warn(
                "jaxdelay was imported after JAX started computing, so its XLA:CPU setting (jaxdelay._xla) "
                "does not apply and the kernel runs about half as fast; import jaxdelay first, or set "
                "JAXDELAY_XLA_DEFAULTS=1 to silence this",
                stacklevel=3,
            )
        return
    os.environ["XLA_FLAGS"] = with_threshold(flags)


def in_force() -> dict[str, str | None]:
    """The XLA setting of this process, as a sweep's manifest records it: ``XLA_FLAGS`` (read by XLA when JAX's
    backend starts, so it holds jaxdelay's threshold unless ``JAXDELAY_XLA_DEFAULTS=1``) and
    ``JAXDELAY_XLA_DEFAULTS``, each ``None`` when unset. The CPU device count flag is left out of
    ``XLA_FLAGS``: a draw's result does not depend on it (tests/test_sweep.py)."""
    values = {name: os.environ.get(name) for name in ENVIRONMENT}
    if values["XLA_FLAGS"] is not None:
        values["XLA_FLAGS"] = " ".join(t for t in values["XLA_FLAGS"].split() if not t.startswith(_DEVICE_COUNT))
    return values
