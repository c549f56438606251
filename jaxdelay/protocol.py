"""The controller protocol: what a controller is, what it is told, and how a spec names one.

A controller closes the loop around the plant (5). It is a ``Controller``: a name, an ``init`` and a ``step``,
pure JAX functions written for **one draw** (scalars and small arrays). The package runs thousands of draws at
once by laying them out batch-last itself (``jax.vmap(..., in_axes=-1, out_axes=-1)``); a controller never
writes batching code. Every study, comparison, falsification and worst-case search runs any controller the
same way: the six built-ins (``paper``, ``oracle``, ``fixed_delay_rls``, ``multi_model``,
``adaptive_predictor``, ``switching``, in ``jaxdelay.loop.controllers``) are ``Controller`` objects too, and the
kernel has no special case for any.

The two functions::

    init(known, options) -> state
    step(known, options, state, x, k, u_past) -> (state, u, Report)

* ``known`` (``Known``) is what a real controller of this plant is told: the spec's bound ``p`` (as a mask),
  ``phi_min``, ``gamma_min``, ``k0``, the initial estimate ``theta0`` and covariance ``P0`` of the paper's
  regulator (which a controller may use or ignore), the sampling period ``T`` and the assumed delay ``d_hat``
  when it declares them in ``told``. It is never told the draw's true plant, except a controller that
  declares itself an ``oracle`` (``known.truth``, ``Truth``).
* ``options`` (``ControllerOptions``, read as ``options.gain`` or ``options["gain"]``) holds its own options:
  the keys of its ``options`` mapping, set in a spec's ``[controller]`` table (defaults otherwise), and the
  ``[regulator]`` keys it declares in ``regulator_options`` (the built-ins' ``projection``, ``rls``, ...).
  They are static: each distinct value compiles its own kernel.
* ``state`` is any pytree of arrays (a NamedTuple with shape comments, as optax and blackjax write theirs);
  ``step`` must return it with the same structure, shapes and dtypes.
* ``x`` is the measured ``x_k`` (the true state plus any measurement noise), ``k`` the step index (a scalar
  int array, the same for every draw), ``u_past`` the controller's own past commands ``[u_{k-1}, u_{k-2},
  ...]`` (zeros before step 0; at least ``p_max + 2`` and ``d_max + 2`` long), or None for a controller that
  declares ``past_inputs=False``. What the actuator applied may differ (saturation), as on hardware.
* ``u`` is the command ``u_k``, a float scalar. ``Report`` carries what the metrics read beside it; a field
  left None is filled in: ``eta`` and ``eta_hat`` with ``x``, ``projected`` with False, and ``theta_hat``
  (required when ``estimate=True``: an estimate in the coordinates of (6), ``[phi, psi_0, .., psi_p]``
  padded to ``known.mask``) with the true theta, the metrics that read an estimate (``final_theta_error``,
  ``psi_argmax``) then reading "undefined".

How a spec names a controller (``resolve_controller``): a built-in name; a name given to
``register_controller``; ``"package.module:attribute"``, imported from the user's environment; or a name in
the entry-point group ``jaxdelay.controllers`` of an installed package. A spec's top-level ``controller =
"..."``, or a ``[controller]`` table with ``name = "..."`` and the controller's options; a ``[[variants]]``
entry may name another. A name that cannot be resolved, or an object that is not a ``Controller``, is a
``ValueError`` naming it before anything runs.

This module imports no JAX: the settings layer (``jaxdelay.options``, the spec) reads a controller's
declarations (its options, what it is told) from it without building a kernel.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import numbers
from collections.abc import Callable, Iterator, Mapping
from typing import Any, NamedTuple

__all__ = [
    "ENTRY_POINT_GROUP",
    "TOLD",
    "Controller",
    "ControllerOptions",
    "Known",
    "Report",
    "Truth",
    "builtin_names",
    "register_controller",
    "resolve_controller",
]

#: What a controller may ask to be told besides the spec's regulator settings: the sampling period ``T`` (s)
#: and ``d_hat``, a delay it assumes (a spec's ``d_hat``: a whole number, ``"p"`` or ``"d"``).
TOLD = ("T", "d_hat")
#: The entry-point group installed packages register controllers in (``[project.entry-points."jaxdelay.
#: controllers"]`` in their pyproject.toml, ``name = "package.module:attribute"``).
ENTRY_POINT_GROUP = "jaxdelay.controllers"

#: The built-in controllers, by name, in order (the first is the default): where each lives.
_BUILTINS = {
    "paper": "jaxdelay.loop.controllers:PAPER",
    "oracle": "jaxdelay.loop.controllers:ORACLE",
    "fixed_delay_rls": "jaxdelay.loop.controllers:FIXED_DELAY_RLS",
    "multi_model": "jaxdelay.loop.controllers:MULTI_MODEL",
    "adaptive_predictor": "jaxdelay.loop.controllers:ADAPTIVE_PREDICTOR",
    "switching": "jaxdelay.loop.controllers:SWITCHING",
}


class Truth(NamedTuple):
    """The draw's true plant (5), told only to a controller that declares ``oracle=True``."""

    phi: Any  # shape=(), float
    gamma1: Any  # shape=(), float
    gamma2: Any  # shape=(), float
    d: Any  # shape=(), int: the delay in whole steps (may exceed p)
    theta_true: Any  # shape=(n,), float: theta of (6)-(7), meaningful only where representable
    representable: Any  # shape=(), bool: d <= p, the plant has the form (6)


class Known(NamedTuple):
    """What a controller is told about a draw (one draw's shapes; ``n = p_max + 3``)."""

    mask: Any  # shape=(n,), float: 1 on the draw's p + 3 entries of theta (6), 0 on the padding
    phi_min: Any  # shape=(), float: the lower bound on phi of Assumption 2, L (19)
    gamma_min: Any  # shape=(), float: the lower bound of Assumption 3, L (22)
    k0: Any  # shape=(), int: adaptation starts after step k0, (17)-(18)
    theta0: Any  # shape=(n,), float: the spec's initial estimate of theta (6), before L, zero-padded
    P0: Any  # shape=(n, n), float: the initial covariance of (18), an identity block on the padding
    P0_inv: Any = None  # shape=(n, n): P0's inverse, given only where a controller's V (24) is recorded
    P0_factors: Any = ()  # (U0 (n, n), d0 (n,)), P0 = U0 diag(d0) U0', given with regulator.rls = "ud"; else ()
    T: Any = None  # shape=(), float: the sampling period in seconds, for a controller told "T"
    d_hat: Any = None  # shape=(), int: the delay it assumes, for a controller told "d_hat"
    truth: Truth | None = None  # the true plant, for an oracle only

    @property
    def p(self):
        """The draw's delay bound p, from the mask (an int array)."""
        return (self.mask.sum(axis=0) - 3).astype("int64")


class Report(NamedTuple):
    """What a step reports beside ``u_k`` for the metrics; None fields are filled in (module docstring)."""

    theta_hat: Any = None  # shape=(n,): the estimate of theta (6) after step k, for estimate=True
    projected: Any = None  # shape=(), bool: a safeguard (L, a guard) changed the estimate at step k
    eta: Any = None  # shape=(): eta_k of (8), or the controller's predicted state
    eta_hat: Any = None  # shape=(): eta_hat_k of (9), or the controller's predicted state


class ControllerOptions(Mapping):
    """A controller's options as run: a frozen, hashable mapping read as ``options.key`` or ``options["key"]``."""

    __slots__ = ("_items",)

    def __init__(self, items: Mapping[str, Any] | tuple = ()):
        object.__setattr__(self, "_items", tuple(sorted(dict(items).items())))

    def __getitem__(self, key: str):
        for name, value in self._items:
            if name == key:
                return value
        raise KeyError(key)

    def __getattr__(self, key: str):
        try:
            return self[key]
        except KeyError:
            raise AttributeError(f"controller options have no {key!r} (they have {list(self)})") from None

    def __setattr__(self, key, value):
        raise AttributeError("controller options are frozen")

    def __iter__(self) -> Iterator[str]:
        return (name for name, _ in self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __hash__(self) -> int:
        return hash(self._items)

    def __eq__(self, other) -> bool:
        return isinstance(other, ControllerOptions) and self._items == other._items

    def __repr__(self) -> str:
        return f"ControllerOptions({dict(self._items)!r})"


#: The types an option of a ``[controller]`` table may have (what TOML and a hash can hold).
_OPTION_TYPES = (bool, int, float, str)


@dataclasses.dataclass(frozen=True, eq=False)
class Controller:
    """A controller (module docstring): its name, ``init`` and ``step``, and what it declares.

    Attributes:
        name: how results, comparisons and specs call it (for a built-in or a registered one, how a spec names
            it; ``"module:attribute"`` names work whatever this is).
        init: ``init(known, options) -> state``.
        step: ``step(known, options, state, x, k, u_past) -> (state, u, Report)``.
        options: its own options and their defaults (bool, int, float or str), set in a spec's
            ``[controller]`` table; a value of another type, or an unknown key, is a ``ValueError`` naming it.
            An option whose default is a str also takes a whole number (a choice that is a name or a number,
            like a spec's ``d_hat``); its ``check`` says which it allows.
        check: ``check(options)`` raises ``ValueError`` naming the key for a value out of its range; run once,
            when a spec or ``simulate`` call is checked.
        regulator_options: the ``[regulator]`` keys of ``jaxdelay.options.Options`` it reads (the built-ins');
            another of them at a non-default value is an error, not a silent no-op.
        told: which of ``TOLD`` it is told (``known.T``, ``known.d_hat``; None otherwise).
        oracle: whether it is told the true plant (``known.truth``); a comparison should say so.
        estimate: whether its ``Report.theta_hat`` is an estimate of theta (6) (required then).
        past_inputs: whether ``step`` reads ``u_past`` (False: it gets None, and the loop carries none).
        differentiable: whether the worst-case search may take gradients through it (False: it refuses it).
        batch_last: ``init`` and ``step`` already run on batch-last arrays (the built-ins, written like
            ``jaxdelay.model.regulator``); otherwise the package maps them over the draws.
        lyapunov: ``lyapunov(known, truth, state) -> V`` after step k, for the Lyapunov metrics (the
            paper's V (24)); None: those metrics read "undefined".
    """

    name: str
    init: Callable
    step: Callable
    options: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    check: Callable | None = None
    regulator_options: tuple[str, ...] = ()
    told: tuple[str, ...] = ()
    oracle: bool = False
    estimate: bool = False
    past_inputs: bool = True
    differentiable: bool = True
    batch_last: bool = False
    lyapunov: Callable | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Controller.name must be a non-empty string, got {self.name!r}")
        for field in ("init", "step"):
            if not callable(getattr(self, field)):
                raise ValueError(f"controller {self.name!r}: {field} must be callable")
        for field in ("check", "lyapunov"):
            if getattr(self, field) is not None and not callable(getattr(self, field)):
                raise ValueError(f"controller {self.name!r}: {field} must be callable or None")
        object.__setattr__(self, "options", dict(self.options))
        for key, value in self.options.items():
            if not isinstance(key, str) or not key.isidentifier():
                raise ValueError(f"controller {self.name!r}: option name {key!r} must be an identifier")
            if not isinstance(value, _OPTION_TYPES):
                raise ValueError(
                    f"controller {self.name!r}: option {key!r} defaults to {value!r}; an option is a bool, int, "
                    "float or str"
                )
        object.__setattr__(self, "told", tuple(self.told))
        object.__setattr__(self, "regulator_options", tuple(self.regulator_options))
        unknown = [t for t in self.told if t not in TOLD]
        if unknown:
            raise ValueError(f"controller {self.name!r}: told may hold {TOLD}, got {unknown}")
        for field in ("oracle", "estimate", "past_inputs", "differentiable", "batch_last"):
            if not isinstance(getattr(self, field), bool):
                raise ValueError(f"controller {self.name!r}: {field} must be True or False")

    def bind(self, given: Mapping[str, Any] = (), regulator=None) -> ControllerOptions:
        """The options it runs with: its defaults, ``given`` (a ``[controller]`` table's keys, checked by type
        and by ``check``) and the ``regulator_options`` read from ``regulator`` (an ``Options``).

        Raises ``ValueError`` naming ``controller.<key>`` for an unknown key or a value of the wrong type."""
        values = dict(self.options)
        for key, value in dict(given).items():
            if key not in self.options:
                allowed = ", ".join(sorted(self.options)) or "none"
                raise ValueError(
                    f"controller.{key} is not an option of controller {self.name!r} (its options: {allowed})"
                )
            values[key] = _typed(key, value, self.options[key])
        for key in self.regulator_options:
            values[key] = getattr(regulator, key)
        bound = ControllerOptions(values)
        if self.check is not None:
            self.check(bound)
        return bound


def _typed(key: str, value, default):
    """``value`` for an option whose default is ``default``: of its type (an int where a float is expected
    becomes one float, so 1 and 1.0 compile one kernel; a str option also takes an int); a ``ValueError``
    naming ``controller.<key>``."""
    if isinstance(default, bool) or isinstance(value, bool):
        ok = isinstance(value, bool) and isinstance(default, bool)
    elif isinstance(default, float):
        ok = isinstance(value, numbers.Real)
        value = float(value) if ok else value
    elif isinstance(default, int):
        ok = isinstance(value, numbers.Integral)
        value = int(value) if ok else value
    elif isinstance(value, numbers.Integral):  # a str option may also be a whole number ("p" or 3, as d_hat)
        ok, value = True, int(value)
    else:
        ok = isinstance(value, type(default))
    if not ok:
        raise ValueError(
            f"controller.{key} must be a {type(default).__name__} like its default {default!r}, got {value!r}"
        )
    return value


_REGISTRY: dict[str, Controller] = {}


def builtin_names() -> tuple[str, ...]:
    """The built-in controllers' names, the default first."""
    return tuple(_BUILTINS)


def register_controller(controller: Controller) -> Controller:
    """Make ``controller`` nameable by ``controller.name`` in specs and ``simulate``; returns it.

    A name is registered once: a built-in's name, or one already taken by another object, is a ``ValueError``
    (compiled kernels are cached by name, so a name must always mean one controller). Registering the same
    object again does nothing."""
    if not isinstance(controller, Controller):
        raise ValueError(f"register_controller takes a jaxdelay.Controller, got {type(controller).__name__}")
    name = controller.name
    if name in _BUILTINS or ":" in name:
        raise ValueError(f"controller name {name!r} is a built-in's or has ':' (a module path); choose another")
    if _REGISTRY.get(name, controller) is not controller:
        raise ValueError(f"controller name {name!r} is already registered to another controller")
    _REGISTRY[name] = controller
    return controller


def _import(reference: str, what: str):
    """The object ``"package.module:attribute"`` names (attributes may be dotted); ``ValueError`` naming it."""
    module_name, _, attribute = reference.partition(":")
    try:
        obj = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(f"{what} {reference!r}: cannot import module {module_name!r} ({error})") from None
    for part in attribute.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ValueError(f"{what} {reference!r}: module {module_name!r} has no {attribute!r}") from None
    return obj


def resolve_controller(name) -> Controller:
    """The ``Controller`` that ``name`` names (module docstring); a ``Controller`` is returned as it is.

    Raises ``ValueError`` naming ``name`` when nothing of that name exists or what it names is not a
    ``Controller``."""
    if isinstance(name, Controller):
        return name
    if not isinstance(name, str) or not name:
        raise ValueError(f"controller must be a name (a string) or a jaxdelay.Controller, got {name!r}")
    if name in _BUILTINS:
        found = _import(_BUILTINS[name], "controller")
    elif name in _REGISTRY:
        found = _REGISTRY[name]
    elif ":" in name:
        found = _import(name, "controller")
    else:
        points = importlib.metadata.entry_points(group=ENTRY_POINT_GROUP, name=name)
        if not points:
            known = ", ".join(map(repr, (*_BUILTINS, *_REGISTRY)))
            raise ValueError(
                f"controller {name!r} is not a built-in ({known}), a registered name, an entry point of group "
                f"{ENTRY_POINT_GROUP!r} or a 'package.module:attribute' path"
            )
        found = _import(next(iter(points)).value, f"controller {name!r} (entry point)")
    if not isinstance(found, Controller):
        raise ValueError(f"controller {name!r} names a {type(found).__name__}, not a jaxdelay.Controller")
    return found
