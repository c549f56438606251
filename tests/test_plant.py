"""jaxdelay.plant: ZOH sampling of xdot = a x + b u(t - tau) and the delay bound of Assumption 1.

The expected values are built independently of jaxdelay: the state at the sampling instants comes from
Gauss-Legendre quadrature of the variation-of-constants formula over the whole horizon (split wherever
the delayed input switches), the integer part of tau / T from exact rational arithmetic, the gains from
closed forms or Taylor series written out here.
"""

from __future__ import annotations

import math
import re
from fractions import Fraction

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxdelay  # noqa: F401  (switches on x64)
from jaxdelay import DiscretePlant, delay_bound_steps, discretize
from jaxdelay.model.plant import zoh

F64_EPS = float(np.finfo(np.float64).eps)

# ----------------------------------------------------------------------------------------------------
# Independent oracle: the continuous plant simulated by quadrature.
# ----------------------------------------------------------------------------------------------------

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(20)


def _int_exp(a: float, t: float, s0: float, s1: float, panels: int = 4) -> float:
    """int_{s0}^{s1} exp(a (t - s)) ds by composite 20-point Gauss-Legendre (exact to ~1e-16 here)."""
    if s1 <= s0:
        return 0.0
    edges = np.linspace(s0, s1, panels + 1)
    parts = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        half, mid = 0.5 * (hi - lo), 0.5 * (hi + lo)
        parts.append(half * float(np.dot(_GL_WEIGHTS, np.exp(a * (t - (mid + half * _GL_NODES))))))
    return math.fsum(parts)


def _oracle_states(a, b, tau, T, x0, u):
    """x(n T), n = 1..N, of xdot = a x + b u(t - tau), x(0) = x0, u(t) = u[j] on [jT, (j+1)T), 0 for t < 0.

    x(t) = e^{a t} x0 + int_0^t e^{a (t - s)} b u(s - tau) ds; the input seen at time s switches at
    s = tau + j T, so [0, t] is split there and every piece integrated by Gauss-Legendre with the
    (constant) input read at the piece's midpoint.
    """
    n_u = len(u)
    switches = [tau + j * T for j in range(n_u + 1)]
    out = []
    for n in range(1, n_u + 1):
        t = n * T
        cuts = sorted({0.0, t, *(s for s in switches if 0.0 < s < t)})
        parts = [math.exp(a * t) * x0]
        for s0, s1 in zip(cuts[:-1], cuts[1:], strict=True):
            j = math.floor(((s0 + s1) / 2 - tau) / T)
            u_j = u[j] if 0 <= j < n_u else 0.0
            if u_j != 0.0:
                parts.append(b * u_j * _int_exp(a, t, s0, s1))
        out.append(math.fsum(parts))
    return np.array(out)


def _discrete_states(plant: DiscretePlant, x0, u):
    """x[n], n = 1..N, of the sampled plant (5) driven by u[j] (0 for j < 0)."""
    phi, g1, g2, d = float(plant.phi), float(plant.gamma1), float(plant.gamma2), int(plant.d)

    def u_at(j):
        return u[j] if 0 <= j < len(u) else 0.0

    x, out = x0, []
    for k in range(len(u)):
        x = phi * x + g1 * u_at(k - d) + g2 * u_at(k - d - 1)
        out.append(x)
    return np.array(out)


def _exact_floor_ratio(tau: float, T: float) -> int:
    """floor(tau / T) for the floats tau and T, in exact rational arithmetic."""
    return math.floor(Fraction(tau) / Fraction(T))


def _check_against_oracle(a, b, tau, T, seed, extra_steps=4):
    plant = discretize(a, b, tau, T)
    n_steps = int(plant.d) + extra_steps  # long enough that u[k-d] and u[k-d-1] are both nonzero draws
    rng = np.random.default_rng(seed)
    u = list(rng.uniform(-1.0, 1.0, n_steps))
    x0 = float(rng.uniform(-1.0, 1.0))
    expected = _oracle_states(a, b, tau, T, x0, u)
    got = _discrete_states(plant, x0, u)
    scale = max(1.0, float(np.max(np.abs(expected))))
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-10 * scale, err_msg=f"a={a} b={b} tau={tau} T={T}")
    return plant


def test_oracle_itself_is_sound():
    """The quadrature oracle reproduces a closed form: a = -1, b = 1, tau = 0, u = 1 from t = 0."""
    x = _oracle_states(-1.0, 1.0, 0.0, 0.5, 0.0, [1.0, 1.0, 1.0])
    np.testing.assert_allclose(x, [1 - math.exp(-0.5), 1 - math.exp(-1.0), 1 - math.exp(-1.5)], rtol=1e-14)
    # a delayed step: u = 1 from t = 0, tau = 0.3 -> x(t) = (1 - e^{-(t - 0.3)}) for t >= 0.3
    x = _oracle_states(-1.0, 1.0, 0.3, 0.5, 0.0, [1.0, 1.0, 1.0])
    np.testing.assert_allclose(x, [1 - math.exp(-0.2), 1 - math.exp(-0.7), 1 - math.exp(-1.2)], rtol=1e-14)


# ----------------------------------------------------------------------------------------------------
# 1. ZOH against the oracle.
# ----------------------------------------------------------------------------------------------------

ORACLE_CASES = [
    # a = 0 exactly (integrator)
    (0.0, 1.3, 0.25, 0.1),
    (0.0, -0.7, 0.37, 0.5),
    (-0.0, 2.0, 0.05, 0.02),
    # tiny a
    (1e-12, 2.0, 0.13, 0.05),
    (-1e-9, 0.9, 0.37, 0.1),
    (1e-300, 1.0, 0.15, 0.1),
    # moderate positive / negative
    (2.5, 1.0, 0.33, 0.2),
    (-3.0, -1.5, 0.71, 0.25),
    (0.8, 0.4, 1.7, 0.6),
    (-0.4, 3.0, 2.3, 1.0),
    # eps = 0: tau a whole multiple of T
    (1.2, 1.0, 0.3, 0.1),
    (-0.5, 2.0, 0.5, 0.1),
    (0.7, -1.0, 0.7, 0.1),
    (1.0, 1.0, 1.5, 0.5),
    # eps close to T
    (1.1, 1.0, 0.0 * 0.1 + 0.1 * (1 - 1e-9), 0.1),
    (-2.0, 0.5, 2 * 0.1 + 0.1 * (1 - 1e-9), 0.1),
    (0.0, 1.0, 3 * 0.25 + 0.25 * (1 - 1e-9), 0.25),
    # tau = 0
    (1.5, 1.0, 0.0, 0.2),
    (-4.0, -2.0, 0.0, 0.05),
    (0.0, 1.0, 0.0, 1.0),
    # several T, from short to long
    (3.0, 1.0, 0.0155, 0.01),
    (-1.0, 1.0, 0.9, 0.3),
    (0.5, 1.0, 3.1, 2.0),
    (-0.3, 1.0, 7.0, 2.5),
]


@pytest.mark.parametrize(("a", "b", "tau", "T"), ORACLE_CASES)
def test_zoh_matches_quadrature_of_the_ode(a, b, tau, T):
    _check_against_oracle(a, b, tau, T, seed=hash((a, b, tau, T)) % 2**32)


@settings(max_examples=30)
@given(
    aT=st.floats(-3.0, 3.0) | st.sampled_from([0.0, 1e-13, -1e-10]),
    b=st.floats(-3.0, 3.0).filter(lambda v: abs(v) > 1e-3),
    T=st.floats(0.01, 2.0),
    tau_over_T=st.floats(0.0, 4.0) | st.integers(0, 4).map(float),
    seed=st.integers(0, 2**32 - 1),
)
def test_zoh_matches_quadrature_random(aT, b, T, tau_over_T, seed):
    _check_against_oracle(aT / T, b, tau_over_T * T, T, seed)


def test_exact_multiple_gives_whole_steps_and_no_gamma2():
    """tau = 0.3, T = 0.1 (0.3 / 0.1 = 2.9999999999999996 in floats) is d = 3, eps = 0."""
    a, b = 1.2, 1.7
    plant = discretize(a, b, 0.3, 0.1)
    assert int(plant.d) == 3
    assert float(plant.gamma2) == 0.0
    assert float(plant.gamma1) == pytest.approx(b * math.expm1(a * 0.1) / a, rel=1e-14)
    assert float(plant.phi) == pytest.approx(math.exp(a * 0.1), rel=1e-15)


def test_integer_part_matches_exact_rational_floor():
    """d is floor(tau / T) computed exactly, or the next integer only when tau / T is within ulps of it."""
    rng = np.random.default_rng(1)
    for _ in range(200):
        T = float(rng.uniform(1e-3, 3.0))
        tau = float(rng.uniform(0.0, 20.0)) * T
        plant = discretize(0.0, 1.0, tau, T)
        d, d_exact = int(plant.d), _exact_floor_ratio(tau, T)
        assert d in (d_exact, d_exact + 1)
        if d == d_exact + 1:
            assert abs(Fraction(tau) / Fraction(T) - d) <= 1e-14 * max(1, d)
        # with a = 0 the gains are b (T - eps) and b eps: eps must be tau - d T
        eps = float(Fraction(tau) - d * Fraction(T))
        assert float(plant.gamma2) == pytest.approx(max(eps, 0.0), abs=4 * F64_EPS * (tau + T))
        assert float(plant.gamma1) == pytest.approx(T - max(eps, 0.0), abs=4 * F64_EPS * (tau + T))


# ----------------------------------------------------------------------------------------------------
# 2. Continuity and limits.
# ----------------------------------------------------------------------------------------------------


def _exprel_series(z: float) -> float:
    """(e^z - 1) / z for |z| <= 1e-3 by its Taylor series (truncation error < z^5 / 720 < 1e-17)."""
    return 1 + z / 2 + z * z / 6 + z**3 / 24 + z**4 / 120


SMALL_A = sorted({0.0, -0.0, 5e-324, -5e-324, 1e-300, -1e-300} | {s * 10.0**-k for s in (1, -1) for k in range(4, 17)})


@pytest.mark.parametrize("b", [1.0, -2.5])
def test_gains_are_continuous_as_a_goes_to_zero(b):
    # T = 0.5, tau = 1.25 = 2 T + 0.25: all of d = 2, eps = 0.25 and T - eps = 0.25 are exact in binary.
    T, tau, eps = 0.5, 1.25, 0.25
    h = T - eps
    g1 = np.array([float(discretize(a, b, tau, T).gamma1) for a in SMALL_A])
    g2 = np.array([float(discretize(a, b, tau, T).gamma2) for a in SMALL_A])
    assert np.all(np.isfinite(g1)) and np.all(np.isfinite(g2))
    for a, got1, got2 in zip(SMALL_A, g1, g2, strict=True):
        want1 = b * h * _exprel_series(a * h)
        want2 = b * math.exp(a * h) * eps * _exprel_series(a * eps)
        assert got1 == pytest.approx(want1, rel=2e-15, abs=0), a
        assert got2 == pytest.approx(want2, rel=2e-15, abs=0), a
    # the a = 0 values themselves
    at_zero = discretize(0.0, b, tau, T)
    assert float(at_zero.gamma1) == b * h and float(at_zero.gamma2) == b * eps and float(at_zero.phi) == 1.0
    # smooth, not merely close: monotone in a (d gamma / d a = b int s e^{a s} ds has the sign of b)
    sign = math.copysign(1.0, b)
    assert np.all(np.diff(sign * g1) >= 0) and np.all(np.diff(sign * g2) >= 0)
    # and Lipschitz through 0 with the derivative's bound: |gamma1(a) - gamma1(0)| <= |a| |b| h^2 (for |a h| < 1)
    for a, got1, got2 in zip(SMALL_A, g1, g2, strict=True):
        assert abs(got1 - b * h) <= abs(a) * abs(b) * h * h + 2 * F64_EPS * abs(b) * h
        assert abs(got2 - b * eps) <= abs(a) * abs(b) * T * T + 2 * F64_EPS * abs(b) * eps


@given(
    a=st.floats(-30.0, 30.0) | st.sampled_from([0.0, 1e-15, -1e-15, 1e-8, -1e-8, 5e-324]),
    b=st.floats(-1e3, 1e3).filter(lambda v: abs(v) > 1e-6),
    T=st.floats(1e-3, 5.0),
    tau_over_T=st.floats(0.0, 10.0),
)
def test_gains_add_up_to_the_total_hold_integral(a, b, T, tau_over_T):
    tau = tau_over_T * T
    plant = discretize(a, b, tau, T)
    # b int_0^T e^{a s} ds; the series for small |a T| (a * T itself is inexact for subnormal a)
    total = b * T * _exprel_series(a * T) if abs(a * T) < 1e-3 else b * math.expm1(a * T) / a
    g1, g2 = float(plant.gamma1), float(plant.gamma2)
    assert g1 + g2 == pytest.approx(total, rel=1e-13, abs=0)
    # both gains are integrals of b e^{a s} over sub-intervals: same sign as b, no cancellation
    assert g1 * b >= 0 and g2 * b >= 0
    assert float(plant.phi) == pytest.approx(math.exp(a * T), rel=4 * F64_EPS)
    assert 0 <= int(plant.d) <= _exact_floor_ratio(tau, T) + 1


@pytest.mark.parametrize(("a", "b", "T"), [(0.0, 1.0, 0.1), (1.3, 2.0, 0.1), (-2.0, -1.0, 0.25), (0.4, 1.0, 1 / 3)])
@pytest.mark.parametrize("d", [0, 1, 3, 7])
def test_eps_to_T_from_below_and_the_step_at_the_multiple(a, b, T, d):
    full = b * T if a == 0 else b * math.expm1(a * T) / a
    previous_g1 = None
    for delta in [1e-2, 1e-4, 1e-6, 1e-9, 1e-12]:
        plant = discretize(a, b, d * T + T * (1 - delta), T)
        assert int(plant.d) == d
        g1, g2 = float(plant.gamma1), float(plant.gamma2)
        # gamma1 = b int_0^{delta T} e^{a s} ds ~ b delta T e^{...}: goes to 0 like delta
        assert abs(g1) <= 1.01 * abs(b) * delta * T * math.exp(abs(a) * delta * T) + 1e-14 * abs(full)
        assert g2 == pytest.approx(full - g1, rel=1e-12)
        if previous_g1 is not None:
            assert abs(g1) < abs(previous_g1)
        previous_g1 = g1
    # at the multiple itself the integer part increments and the whole hold moves to gamma1
    tau_multiple = (d + 1) * T
    plant = discretize(a, b, tau_multiple, T)
    assert int(plant.d) == d + 1
    assert abs(float(plant.gamma2)) <= 1e-14 * abs(full)
    assert float(plant.gamma1) == pytest.approx(full, rel=1e-14)
    # and just above the multiple, eps is tiny and positive with the same d
    plant = discretize(a, b, tau_multiple + 1e-9 * T, T)
    assert int(plant.d) == d + 1
    assert float(plant.gamma2) == pytest.approx(b * 1e-9 * T * math.exp(a * T), rel=1e-5)


@pytest.mark.parametrize("T", [0.1, 0.01, 0.3, 1 / 3, 0.7, 2.5])
def test_decimal_multiples_snap_to_whole_steps(T):
    """k T as typed (k / 10 for T = 0.1) or computed (k * T) lands on d = k, gamma2 ~ 0, never d = k - 1."""
    for k in range(0, 60):
        taus = {k * T}
        if T == 0.1:
            taus.add(k / 10)
        if T == 0.01:
            taus.add(k / 100)
        for tau in taus:
            plant = discretize(0.9, 1.0, tau, T)
            assert int(plant.d) == k, (k, tau)
            assert abs(float(plant.gamma2)) <= 1e-13 * (1 + tau), (k, tau)


# ----------------------------------------------------------------------------------------------------
# 3. Arrays of draws.
# ----------------------------------------------------------------------------------------------------


def _draws(n, seed=0):
    rng = np.random.default_rng(seed)
    T = rng.uniform(0.05, 1.0, n)
    return {
        "a": rng.uniform(-3.0, 3.0, n),
        "b": rng.uniform(0.1, 2.0, n) * rng.choice([-1.0, 1.0], n),
        "tau": rng.uniform(0.0, 5.0, n) * T,
        "T": T,
    }


def _assert_matches_scalar_calls(plant, args, n):
    for field in plant:
        assert np.shape(field) in ((), (n,))
    assert any(np.shape(field) == (n,) for field in plant)
    for i in range(n):
        scalar = discretize(*(v[i] if np.ndim(v) else v for v in args))
        for name, batched, single in zip(DiscretePlant._fields, plant, scalar, strict=True):
            assert np.shape(single) == ()
            np.testing.assert_allclose(np.broadcast_to(batched, (n,))[i], single, rtol=1e-15, atol=0, err_msg=name)


def test_arrays_in_arrays_out_elementwise_equal_to_scalar_calls():
    n = 7
    draws = _draws(n)
    draws["tau"][:2] = [0.0, 3 * draws["T"][1]]  # include tau = 0 and a whole multiple
    draws["a"][2] = 0.0
    args = (draws["a"], draws["b"], draws["tau"], draws["T"])
    plant = discretize(*args)
    for field in plant:
        assert np.shape(field) == (n,)
    assert np.issubdtype(np.asarray(plant.d).dtype, np.integer)
    assert np.asarray(plant.phi).dtype == np.float64
    _assert_matches_scalar_calls(plant, args, n)


@pytest.mark.parametrize("batched", ["a", "b", "tau", "T"])
def test_scalars_broadcast_against_one_array(batched):
    n = 5
    draws = _draws(n, seed=2)
    scalars = {"a": 0.7, "b": -1.2, "tau": 0.45, "T": 0.2}
    if batched == "T":
        draws["T"] = np.array([0.15, 0.2, 0.3, 0.45, 1.0])  # keep tau = 0.45 >= 0 and hit tau = 3 T, 1 T
    args = tuple(draws[k] if k == batched else scalars[k] for k in ("a", "b", "tau", "T"))
    plant = discretize(*args)
    _assert_matches_scalar_calls(plant, args, n)
    # the fields that depend on the batched input are batched
    depends = {
        "a": ("phi", "gamma1", "gamma2"),
        "b": ("gamma1", "gamma2"),
        "tau": ("gamma1", "gamma2", "d"),
        "T": ("phi", "gamma1", "gamma2", "d"),
    }[batched]
    for name in depends:
        assert np.shape(getattr(plant, name)) == (n,), name


def test_jit_and_vmap_of_zoh_agree_with_discretize():
    n = 6
    draws = _draws(n, seed=3)
    args = (draws["a"], draws["b"], draws["tau"], draws["T"])
    eager = discretize(*args)
    for traced in (jax.jit(zoh)(*args), jax.vmap(zoh)(*args), jax.jit(jax.vmap(zoh))(*args)):
        assert isinstance(traced, DiscretePlant)
        for name, want, got in zip(DiscretePlant._fields, eager, traced, strict=True):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-15, atol=0, err_msg=name)


@pytest.mark.parametrize(
    "args",
    [
        (np.zeros(3), np.ones(4), 0.1, 0.1),
        (0.0, np.ones(2), np.full(3, 0.1), 0.1),
        (0.0, 1.0, np.full(3, 0.1), np.full(2, 0.1)),
        (np.zeros(5), 1.0, 0.1, np.full(4, 0.1)),
    ],
)
def test_mismatched_batch_lengths_raise(args):
    with pytest.raises(ValueError, match="draws"):
        discretize(*args)


def test_non_1d_or_empty_batches_raise():
    with pytest.raises(ValueError, match=r"^a must be a scalar or a 1-D array"):
        discretize(np.zeros((2, 2)), 1.0, 0.1, 0.1)
    with pytest.raises(ValueError, match="at least one draw"):
        discretize(np.zeros(0), 1.0, 0.1, 0.1)


# ----------------------------------------------------------------------------------------------------
# 4. Bad input.
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tau", [-1e-300, -0.1, -5.0, np.array([0.1, -0.1])])
def test_negative_tau_raises(tau):
    with pytest.raises(ValueError, match=r"^tau must be >= 0"):
        discretize(0.5, 1.0, tau, 0.1)


@pytest.mark.parametrize("T", [0.0, -0.0, -1e-300, -0.1, np.array([0.1, 0.0])])
def test_non_positive_T_raises(T):
    with pytest.raises(ValueError, match=r"^T must be > 0"):
        discretize(0.5, 1.0, 0.1, T)


@pytest.mark.parametrize("field", ["a", "b", "tau", "T"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_raises_naming_the_field(field, bad):
    args = {"a": 0.5, "b": 1.0, "tau": 0.1, "T": 0.1}
    args[field] = bad
    with pytest.raises(ValueError, match=rf"^{re.escape(field)} must be finite"):
        discretize(**args)
    args[field] = np.array([0.1, bad])
    with pytest.raises(ValueError, match=rf"^{re.escape(field)} must be finite"):
        discretize(**args)


@pytest.mark.parametrize("field", ["a", "b", "tau", "T"])
def test_non_numeric_input_raises_naming_the_field(field):
    args = {"a": 0.5, "b": 1.0, "tau": 0.1, "T": 0.1}
    args[field] = "fast"
    with pytest.raises(ValueError, match=rf"^{re.escape(field)} must be a real number"):
        discretize(**args)


@pytest.mark.parametrize(
    ("a", "T"), [(710.0, 1.0), (800.0, 1.0), (1.0, 1000.0), (1e308, 10.0), (np.array([1.0, 720.0]), 1.0)]
)
def test_phi_overflow_raises(a, T):
    with pytest.raises(ValueError, match=r"phi.*overflows"):
        discretize(a, 1.0, 0.0, T)
    with pytest.raises(ValueError, match=r"phi.*overflows"):
        discretize(a, 1.0, 0.5 * T, T)


def test_largest_representable_phi_is_accepted():
    plant = discretize(700.0, 1.0, 0.3, 1.0)
    assert float(plant.phi) == pytest.approx(math.exp(700.0), rel=1e-14)
    assert math.isfinite(float(plant.gamma1)) and math.isfinite(float(plant.gamma2))


def test_strongly_stable_plant_underflows_gracefully():
    """a T = -1e6: phi underflows to 0, which is no error, and the gains tend to b / |a| without NaN."""
    a, b, T = -1e6, 2.0, 1.0
    plant = discretize(a, b, 0.0, T)
    assert float(plant.phi) == 0.0
    assert float(plant.gamma1) == pytest.approx(b / -a, rel=1e-15)
    assert float(plant.gamma2) == 0.0
    plant = discretize(a, b, 0.5, T)  # e^{a s} is concentrated at s near 0: all of it in gamma1
    assert float(plant.gamma1) == pytest.approx(b / -a, rel=1e-12)
    assert math.isfinite(float(plant.gamma2)) and abs(float(plant.gamma2)) < 1e-100


@pytest.mark.parametrize(
    ("a", "b", "tau", "T"),
    [
        # phi = e^{708.9} ~ 7.4e307 is finite, but the total hold integral b (e^{aT} - 1) / a ~ 7.4e309 is not;
        # with eps large it all lands in gamma2 (gamma1 ~ 172 stays finite).
        (1.0, 100.0, 707.9, 708.9),
        # a T = 1, nothing near overflow in phi; a huge but finite b makes gamma2 overflow.
        (0.5, 1.7e308, 1.9, 2.0),
    ],
)
def test_finite_input_never_returns_non_finite_gains(a, b, tau, T):
    """discretize either raises ValueError or returns finite fields ("bad input is an error", _validate)."""
    try:
        plant = discretize(a, b, tau, T)
    except ValueError:
        return
    for name, field in zip(DiscretePlant._fields, plant, strict=True):
        assert np.all(np.isfinite(np.asarray(field))), f"{name} = {field} returned without an error"


# ----------------------------------------------------------------------------------------------------
# 5. delay_bound_steps (Assumption 1).
# ----------------------------------------------------------------------------------------------------


@given(tau_p=st.floats(0.0, 100.0), T=st.floats(1e-3, 10.0))
def test_delay_bound_satisfies_assumption_1(tau_p, T):
    p = delay_bound_steps(tau_p, T)
    assert np.shape(p) == () and np.issubdtype(np.asarray(p).dtype, np.integer)
    p = int(p)
    assert p >= 0
    tp, TT = Fraction(tau_p), Fraction(T)
    # exact arithmetic: p T <= tau_p <= (p + 1) T, up to the few-ulp snap to an exact multiple
    assert p * TT <= tp * (1 + Fraction(16 * F64_EPS))
    assert tp <= (p + 1) * TT
    # p is the largest such integer: (p + 1) T is beyond tau_p
    assert (p + 1) * TT > tp
    assert p in (_exact_floor_ratio(tau_p, T), _exact_floor_ratio(tau_p, T) + 1)


@pytest.mark.parametrize(
    ("tau_p", "T", "p"),
    [
        (0.5, 0.1, 5),
        (0.3, 0.1, 3),
        (0.7, 0.1, 7),
        (0.55, 0.1, 5),
        (0.0, 0.1, 0),
        (0.09, 0.1, 0),
        (0.1, 0.1, 1),
        (1.0, 1 / 3, 3),
        (5.9, 0.1, 59),
        (4.6, 0.1, 46),
        (2.0, 0.4, 5),
    ],
)
def test_delay_bound_exact_values(tau_p, T, p):
    assert int(delay_bound_steps(tau_p, T)) == p


@pytest.mark.parametrize("T", [0.1, 0.01, 0.3, 1 / 3, 0.7])
def test_delay_bound_at_every_multiple(T):
    for k in range(0, 80):
        assert int(delay_bound_steps(k * T, T)) == k
        assert int(delay_bound_steps(k * T + 1e-6 * T, T)) == k
        if k:
            assert int(delay_bound_steps(k * T - 1e-6 * T, T)) == k - 1


@given(
    tau_p_over_T=st.floats(0.0, 30.0) | st.integers(0, 30).map(float),
    T=st.floats(1e-3, 5.0) | st.sampled_from([0.1, 0.01, 0.3]),
    frac=st.floats(0.0, 1.0) | st.just(1.0),
)
def test_delay_below_bound_has_d_at_most_p(tau_p_over_T, T, frac):
    tau_p = tau_p_over_T * T
    tau = frac * tau_p
    assert tau <= tau_p
    p = int(delay_bound_steps(tau_p, T))
    d = int(discretize(0.3, 1.0, tau, T).d)
    assert d <= p
    if tau == tau_p:
        assert d == p


def test_delay_bound_arrays():
    tau_p = np.array([0.0, 0.3, 0.55, 2.0])
    p = delay_bound_steps(tau_p, 0.1)
    assert np.shape(p) == (4,)
    np.testing.assert_array_equal(p, [0, 3, 5, 20])
    np.testing.assert_array_equal(delay_bound_steps(1.0, np.array([0.1, 0.3, 0.5, 2.0])), [10, 3, 2, 0])
    with pytest.raises(ValueError, match="draws"):
        delay_bound_steps(np.ones(3), np.ones(2))


@pytest.mark.parametrize("tau_p", [-1e-300, -0.5, math.nan, math.inf])
def test_delay_bound_bad_tau_p_raises(tau_p):
    with pytest.raises(ValueError, match=r"^tau_p must be"):
        delay_bound_steps(tau_p, 0.1)


@pytest.mark.parametrize("T", [0.0, -0.1, math.nan, -math.inf])
def test_delay_bound_bad_T_raises(T):
    with pytest.raises(ValueError, match=r"^T must be"):
        delay_bound_steps(0.5, T)
