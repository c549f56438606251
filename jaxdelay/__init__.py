"""jaxdelay: Monte-Carlo robustness studies of the adaptive regulator of Abidi & Soo (ICINCO 2019).

The regulator drives a scalar plant with unknown parameters and an unknown, upper-bounded input delay
to zero ("Discrete-time Adaptive Regulation of Systems with Uncertain Upper-bounded Input Delay: A State
Substitution Approach"). Equation numbers in this package are the paper's.

Importing jaxdelay switches JAX to 64-bit floats process-wide (``jax_enable_x64``): the regulator
divides by ``beta_hat_0`` and ``phi_hat``, which can be tiny, and diverging draws reach 1e100 before
they are classified, so float32 is not offered. It also adds one XLA:CPU setting to ``XLA_FLAGS``
(``jaxdelay._xla``: the scan over time compiled into one function), which doubles the kernel's speed
and takes effect only if jaxdelay is imported before JAX computes anything.
"""

import importlib.metadata

import jax

from jaxdelay import _xla

_xla.configure()  # before anything below could start JAX's backend
jax.config.update("jax_enable_x64", True)

__version__ = importlib.metadata.version("jaxdelay")  # one place: pyproject.toml

from jaxdelay import paper, reference  # noqa: E402
from jaxdelay.config import RegulatorConfig  # noqa: E402
from jaxdelay.metrics import OUTCOMES  # noqa: E402
from jaxdelay.plant import DiscretePlant, delay_bound_steps, discretize  # noqa: E402
from jaxdelay.results import Results, Summary, load_results  # noqa: E402
from jaxdelay.simulation import Trajectory, simulate  # noqa: E402
from jaxdelay.spec import SweepSpec, default_spec  # noqa: E402
from jaxdelay.sweep import merge, run_sweep, use_cpu_devices  # noqa: E402

__all__ = [
    "OUTCOMES",
    "DiscretePlant",
    "RegulatorConfig",
    "Results",
    "Summary",
    "SweepSpec",
    "Trajectory",
    "default_spec",
    "delay_bound_steps",
    "discretize",
    "load_results",
    "merge",
    "paper",
    "reference",
    "run_sweep",
    "simulate",
    "use_cpu_devices",
]
