"""The choices that select code, as plain data: option names, ``Options`` and ``Scenario``.

No JAX here: the settings layer (``RegulatorConfig``, the sweep spec, the CLI) learns which strings exist
from this module, and the kernel (``jaxdelay.loop``) implements them. Every string is checked once, when
an ``Options`` or ``Scenario`` is made, with a ``ValueError`` that names the key and the allowed values.

Both are frozen and hashable: they are static arguments of the compiled kernel, so each distinct value
traces and compiles its own kernel, and a choice that is off is not in the compiled code at all.

Combinations without a meaning are errors, not silent no-ops: the metric projection replaces the paper's
L, which only the paper's regulator has; the U-D form replaces (18), which the paper's regulator and
``fixed_delay_rls`` run and the ``oracle`` does not (``CONTROLLER_OPTIONS``); whether the initial estimate
passes through L belongs to the ones that have an estimate to start from; the forgetting factor and the
hysteresis of its switching are ``multi_model``'s alone.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

from jaxdelay import _validate
from jaxdelay.protocol import ControllerOptions, builtin_names, resolve_controller

__all__ = [
    "CONTROLLERS",
    "CONTROLLER_OPTIONS",
    "INITIAL_GAINS",
    "MULTI_MODEL_FORGETTING",
    "MULTI_MODEL_HYSTERESIS",
    "NUMBER_OPTIONS",
    "PROJECTIONS",
    "RLS_FORMS",
    "STRESSES",
    "Options",
    "Scenario",
    "number_option",
]

#: L of (17): ``"paper"`` is (19), (21), (22), clipping component by component (the Euclidean projection,
#: so (26) holds but not (27)); ``"metric"`` projects onto the same set in the ``P_k^-1`` metric, which
#: makes (27), and so Lemma 1, true (``jaxdelay.model.metric_projection``). The first is the default.
PROJECTIONS = ("paper", "metric")
#: The form of (18): ``"covariance"`` as written; ``"ud"`` carries Bierman's factors ``P = U diag(d) U'``
#: (``jaxdelay.model.rls_ud``), equal in exact arithmetic and positive definite by construction.
RLS_FORMS = ("covariance", "ud")
#: How a 3-parameter model ``[phi, gamma1, gamma2]`` with an assumed delay reads the initial estimate theta0
#: (``fixed_delay_rls``, ``adaptive_predictor``, ``multi_model``, ``switching``): ``"entries"`` (the default)
#: starts at theta0's entries ``[phi, psi_{d_hat}, psi_{d_hat+1}]``; ``"total"`` at ``[phi, S/2, S/2]`` with
#: ``S`` the sum of theta0's ``p + 2`` psi entries, the paper's regulator's initial estimate of the total input
#: gain ``gamma1 + gamma2``, so that every controller starts from the same information. With the paper's
#: ``[0.1, 0.4, ..., 0.4]`` the first gives a 3-parameter model a gain of 0.8 where the paper's regulator
#: starts at ``0.4 (p + 2)`` (2.8 at p = 5, 4.8 at p = 10).
INITIAL_GAINS = ("entries", "total")
#: The built-in controllers (``jaxdelay.loop.controllers``); the first is the default. Any other controller a
#: spec names goes through the same protocol (``jaxdelay.protocol``).
CONTROLLERS = builtin_names()
#: Which of ``Options``' fields each built-in controller reads (its ``Controller.regulator_options``); another
#: field at a non-default value is an error.
CONTROLLER_OPTIONS = {
    "paper": ("projection", "rls", "project_theta0"),
    "oracle": (),
    "fixed_delay_rls": ("rls", "project_theta0", "initial_gain"),
    "multi_model": ("project_theta0", "initial_gain", "forgetting", "hysteresis"),
    # Their own tuning (pole, forgetting, dwell, ...) is in their Controller.options, a [controller] table.
    "adaptive_predictor": ("project_theta0", "initial_gain"),
    "switching": ("project_theta0", "initial_gain"),
}
#: ``multi_model``'s defaults: the forgetting factor lambda of its prediction-error index
#: ``J_j = lambda J_j + e_j^2`` and its hysteresis h (it switches from model i to the best model j only when
#: ``(1 + h) J_j < J_i``). Choices of this package (the switching literature leaves both to the designer).
MULTI_MODEL_FORGETTING = 0.9
MULTI_MODEL_HYSTERESIS = 0.1
#: The options that are numbers (``multi_model``'s): name -> (the allowed range in words, its test).
NUMBER_OPTIONS = {
    "forgetting": ("a number in (0, 1]", lambda v: 0.0 < v <= 1.0),
    "hysteresis": ("a finite number >= 0", lambda v: 0.0 <= v < math.inf),
}


def number_option(key: str, name: str, value) -> float:
    """``value`` of the numeric option ``name`` as a float; a ``ValueError`` naming ``key`` and the allowed
    range when it is not a real number in that range."""
    allowed, ok = NUMBER_OPTIONS[name]
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not ok(float(value)):
        raise ValueError(f"{key} must be {allowed}, got {value!r}")
    return float(value)


#: The stresses of ``jaxdelay.loop.stresses``: measurement noise, actuator saturation, parameter drift, a
#: delay change, per-packet network jitter, a ramp of the packet delay and an additive disturbance; each is
#: compiled in only when a scenario has it.
STRESSES = ("noise", "saturation", "drift", "delay_change", "jitter", "delay_ramp", "disturbance")


@dataclasses.dataclass(frozen=True)
class Options:
    """The regulator's static choices: which projection L, which form of RLS (18), and whether L acts on the
    initial estimate.

    Attributes:
        projection: one of ``PROJECTIONS``.
        rls: one of ``RLS_FORMS``.
        project_theta0: ``True`` (default): ``theta_hat_0 = L[theta0]``, so the estimate lies in L's set (the
            one Lemma 1 and Remark 2 assume, ``phi_hat > phi_min``) at every step, the first included.
            ``False``: ``theta_hat_k = theta0`` for ``k <= k0`` and L only for ``k > k0``, (17) read literally.
            The two differ only when ``theta0`` is outside the set: the paper's ``[0.1, 0.4, ..., 0.4]`` with
            ``phi_min >= 0.1`` (a choice the paper leaves open: it gives neither ``phi_min`` nor a rule for an
            infeasible start). ``fixed_delay_rls`` applies its guard ``phi_hat >= phi_min`` likewise.
        initial_gain: one of ``INITIAL_GAINS``: how the 3-parameter controllers read theta0's psi entries.
        forgetting: ``multi_model``'s forgetting factor lambda, in ``(0, 1]`` (default
            ``MULTI_MODEL_FORGETTING``): how fast its prediction-error indices forget (1: never).
        hysteresis: ``multi_model``'s hysteresis h, ``>= 0`` (default ``MULTI_MODEL_HYSTERESIS``): it
            switches only to a model whose index is ``1 + h`` times smaller (0: always to the best).
    """

    projection: str = PROJECTIONS[0]
    rls: str = RLS_FORMS[0]
    project_theta0: bool = True
    initial_gain: str = INITIAL_GAINS[0]
    forgetting: float = MULTI_MODEL_FORGETTING
    hysteresis: float = MULTI_MODEL_HYSTERESIS

    def __post_init__(self):
        _validate.choice("projection", self.projection, PROJECTIONS)
        _validate.choice("rls", self.rls, RLS_FORMS)
        _validate.choice("initial_gain", self.initial_gain, INITIAL_GAINS)
        if not isinstance(self.project_theta0, bool):
            raise ValueError(f"project_theta0 must be True or False, got {self.project_theta0!r}")
        for name in NUMBER_OPTIONS:
            object.__setattr__(self, name, number_option(name, name, getattr(self, name)))  # 1 and 1.0: one kernel

    def changed(self) -> tuple[str, ...]:
        """The fields that differ from their defaults."""
        default = Options()
        return tuple(f.name for f in dataclasses.fields(self) if getattr(self, f.name) != getattr(default, f.name))


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Everything static about a closed-loop run: the controller, its options, the stresses, the metrics.

    Attributes:
        controller: a built-in's name (``CONTROLLERS``) or any name ``jaxdelay.protocol.resolve_controller``
            resolves.
        options: the regulator's ``Options``; a field the controller does not have
            (``CONTROLLER_OPTIONS``) must stay at its default.
        noise, saturation, drift, delay_change, jitter, delay_ramp, disturbance: which stresses are compiled in
            (``STRESSES``). ``jitter`` and ``delay_ramp`` each set every packet's delay, which a delay change
            would contradict: at most one of the three.
        lyapunov: whether the paper's regulator carries ``P_k^-1`` and evaluates V (24) for the Lyapunov
            metrics; without it ``V`` is 0 and the Lyapunov columns read "undefined" (-1 / 0).
        controller_options: the controller's own options (a ``[controller]`` table), ``(key, value)`` pairs;
            stored sorted and checked (``jaxdelay.protocol.Controller.bind``).
    """

    controller: str = CONTROLLERS[0]
    options: Options = Options()
    noise: bool = False
    saturation: bool = False
    drift: bool = False
    delay_change: bool = False
    jitter: bool = False
    delay_ramp: bool = False
    disturbance: bool = False
    lyapunov: bool = True
    controller_options: tuple = ()

    def __post_init__(self):
        if not isinstance(self.controller, str):
            raise ValueError(f"controller must be a name (a string), got {self.controller!r}")
        controller = resolve_controller(self.controller)
        if not isinstance(self.options, Options):
            raise ValueError(f"options must be an Options, got {type(self.options).__name__}")
        for name in self.options.changed():
            if name not in controller.regulator_options:
                has = [c for c in CONTROLLERS if name in CONTROLLER_OPTIONS[c]]
                raise ValueError(
                    f"regulator.{name} = {getattr(self.options, name)!r} has no meaning with controller = "
                    f"{self.controller!r} (only {' and '.join(map(repr, has))} {'has' if len(has) == 1 else 'have'} "
                    f"{name}); leave it at {getattr(Options(), name)!r}"
                )
        for name in (*STRESSES, "lyapunov"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        delays = [name for name in ("delay_change", "jitter", "delay_ramp") if getattr(self, name)]
        if len(delays) > 1:
            raise ValueError(f"{' and '.join(delays)}: each sets the plant's delay; a scenario has at most one")
        given = dict(self.controller_options)
        # Stored as the checked values, sorted: one Scenario (one compiled kernel) per distinct setting.
        bound = controller.bind(given, self.options)
        object.__setattr__(self, "controller_options", tuple((k, bound[k]) for k in sorted(given)))

    @property
    def control(self):
        """The ``jaxdelay.protocol.Controller`` that ``controller`` names."""
        return resolve_controller(self.controller)

    @property
    def bound_options(self) -> ControllerOptions:
        """The controller's options as it runs with them (``Controller.bind``)."""
        return self.control.bind(dict(self.controller_options), self.options)

    @property
    def stresses(self) -> tuple[str, ...]:
        """The stresses this scenario compiles in, in ``STRESSES`` order."""
        return tuple(name for name in STRESSES if getattr(self, name))

    @property
    def uses_rls(self) -> bool:
        """Whether the controller runs (18), so that ``options.rls`` chooses something."""
        return "rls" in self.control.regulator_options

    @property
    def needs_stress_params(self) -> bool:
        """Whether the kernel reads per-draw ``StressParams`` (a stress, or what the controller is told: ``T``,
        ``d_hat``)."""
        return bool(self.stresses) or bool(self.control.told)

    @property
    def records_lyapunov(self) -> bool:
        """Whether the loop records V (the controller has one, ``Controller.lyapunov``, and ``lyapunov`` is on)."""
        return self.lyapunov and self.control.lyapunov is not None

    def replace(self, **changes) -> Scenario:
        """A copy with fields replaced, checked anew."""
        return dataclasses.replace(self, **changes)
