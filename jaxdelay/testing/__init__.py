"""Tools for testing the regulator: hypothesis strategies (``strategies``) and a full-state kernel trace (``trace``).

The strategies need ``hypothesis`` (the ``test`` extra); the trace does not. Looking for counterexamples
over a spec's region is ``jaxdelay.falsify``.
"""

from jaxdelay.testing.strategies import (
    Draw,
    batches,
    draws,
    in_assumptions,
    plants,
    regulator_configs,
    stack,
    sweep_specs,
)
from jaxdelay.testing.trace import KernelTrace, kernel_trace

__all__ = [
    "Draw",
    "KernelTrace",
    "batches",
    "draws",
    "in_assumptions",
    "kernel_trace",
    "plants",
    "regulator_configs",
    "stack",
    "sweep_specs",
]
