"""jaxdelay: Monte-Carlo robustness studies of the adaptive regulator of Abidi & Soo (ICINCO 2019).

The regulator drives a scalar plant with unknown parameters and an unknown, upper-bounded input delay
to zero ("Discrete-time Adaptive Regulation of Systems with Uncertain Upper-bounded Input Delay: A State
Substitution Approach"). Equation numbers in this package are the paper's.

The package is laid out by layer, each importing only the ones below it (tests/test_layout.py checks):
``options`` and ``protocol`` (the choices and the controller protocol, plain data) < ``model`` (the plant and
the paper's equations) < ``loop`` (one closed-loop kernel, controllers, stresses, in-scan metrics, the frozen
loop's margins) < ``study`` (specs, the sweep engine, the chunk store, results and summaries) < ``falsify``,
``testing``, ``plots`` < ``cli``. ``reference`` (the plain-numpy oracle) imports nothing of jaxdelay.

Importing jaxdelay switches JAX to 64-bit floats process-wide (``jax_enable_x64``): the regulator
divides by ``beta_hat_0`` and ``phi_hat``, which can be tiny, and diverging draws reach 1e100 before
they are classified, so float32 is not offered. It also adds one XLA:CPU setting to ``XLA_FLAGS``
(``jaxdelay._xla``: the scan over time compiled into one function), which doubles the kernel's speed
and takes effect only if jaxdelay is imported before JAX computes anything.
"""

import jax

from jaxdelay import _xla

_xla.configure()  # before anything below could start JAX's backend
jax.config.update("jax_enable_x64", True)

from jaxdelay import reference  # noqa: E402
from jaxdelay._version import __version__ as __version__  # noqa: E402
from jaxdelay.falsify.worst import WorstCaseResult, worst_case  # noqa: E402
from jaxdelay.loop.margins import FrozenLoopMargins, frozen_loop_margins  # noqa: E402
from jaxdelay.loop.metrics import OUTCOMES  # noqa: E402
from jaxdelay.loop.simulate import Trajectory, simulate  # noqa: E402
from jaxdelay.model import paper  # noqa: E402
from jaxdelay.model.config import NominalTheta0, RegulatorConfig  # noqa: E402
from jaxdelay.model.plant import DiscretePlant, delay_bound_steps, discretize  # noqa: E402
from jaxdelay.options import Options, Scenario  # noqa: E402
from jaxdelay.protocol import (  # noqa: E402
    Controller,
    ControllerOptions,
    Known,
    Report,
    Truth,
    register_controller,
    resolve_controller,
)
from jaxdelay.study.columns import COLUMNS, Column, censored_values  # noqa: E402
from jaxdelay.study.compare import Comparison  # noqa: E402
from jaxdelay.study.devices import enable_compilation_cache, use_cpu_devices  # noqa: E402
from jaxdelay.study.results import Results, load_results  # noqa: E402
from jaxdelay.study.sobol import SobolResult, sobol  # noqa: E402
from jaxdelay.study.spec import SweepSpec, default_spec  # noqa: E402
from jaxdelay.study.store import merge  # noqa: E402
from jaxdelay.study.summary import Summary  # noqa: E402
from jaxdelay.study.sweep import run_sweep  # noqa: E402
from jaxdelay.study.warnings import StudyWarning, results_warnings, study_warnings  # noqa: E402

__all__ = [
    "COLUMNS",
    "OUTCOMES",
    "Column",
    "Comparison",
    "Controller",
    "ControllerOptions",
    "DiscretePlant",
    "FrozenLoopMargins",
    "Known",
    "NominalTheta0",
    "Options",
    "RegulatorConfig",
    "Report",
    "Results",
    "Scenario",
    "SobolResult",
    "StudyWarning",
    "Summary",
    "SweepSpec",
    "Trajectory",
    "Truth",
    "WorstCaseResult",
    "censored_values",
    "default_spec",
    "delay_bound_steps",
    "discretize",
    "enable_compilation_cache",
    "frozen_loop_margins",
    "load_results",
    "merge",
    "paper",
    "reference",
    "register_controller",
    "resolve_controller",
    "results_warnings",
    "run_sweep",
    "simulate",
    "sobol",
    "study_warnings",
    "use_cpu_devices",
    "worst_case",
]
