"""The controller protocol (``jaxdelay.protocol``): a controller written for one draw, in a user's own file, runs
through simulate, the sweep engine (chunking and devices bitwise), variants and compare, falsify and worst; a
name that names nothing, an option that is not one, a controller that is not told what it asks for, is a
ValueError naming it before anything runs."""

from __future__ import annotations

import importlib.metadata
import math
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay import cli

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.fixture
def deadbeat(monkeypatch):
    """The example's module, imported as a user's spec names it (``deadbeat:DEADBEAT``)."""
    monkeypatch.syspath_prepend(str(EXAMPLES))
    import deadbeat

    return deadbeat


# --- a per-draw oracle written from the documented law -------------------------------------------------------


def _oracle_step(known, options, state, x, k, u_past):
    """The known-plant law of the controllers' docs, for one draw: ``z_k = x_{k+d+1}`` predicted with
    ``u_k = 0`` by running the true plant (5) forward, and ``u_k = -phi z_k / (phi gamma1 + gamma2)``."""
    t = known.truth
    # Forward simulation of (5) from x_k, with the past commands and zero future ones: x_{k+1} .. x_{k+d+1}.
    z = x
    for j in range(u_past.shape[0]):  # the loop runs the longest delay; steps past d + 1 leave z alone
        i = j + 1  # predicting x_{k+i} from x_{k+i-1}
        u_d = jnp.where(i - 1 - t.d < 0, jnp.take(u_past, t.d - i, mode="clip"), 0.0)  # u_{k+i-1-d}
        u_d1 = jnp.where(i - 2 - t.d < 0, jnp.take(u_past, t.d + 1 - i, mode="clip"), 0.0)  # u_{k+i-2-d}
        z = jnp.where(i <= t.d + 1, t.phi * z + t.gamma1 * u_d + t.gamma2 * u_d1, z)
    u = -t.phi * z / (t.phi * t.gamma1 + t.gamma2)
    return state, u, jd.Report(theta_hat=t.theta_true, eta=z, eta_hat=z)


MY_ORACLE = jd.Controller("test_my_oracle", lambda known, options: (), _oracle_step, oracle=True, estimate=True)


def test_a_per_draw_controller_matches_the_built_in_it_restates():
    """The built-in oracle (batch-last, closed-form predictor) and a per-draw one predicting by forward
    simulation agree to rounding on random plants, and both settle at step d + 2 (the docs' claim)."""
    rng = np.random.default_rng(4)
    a, b, tau = rng.uniform(-0.5, 1.0, 12), rng.uniform(2.0, 20.0, 12), rng.uniform(0.0, 0.45, 12)
    plant = jd.discretize(a, b, tau, 0.1)
    config = jd.RegulatorConfig(p=5, phi_min=0.5, gamma_min=0.01)
    x0 = rng.uniform(-2.0, 2.0, 12)
    mine = jd.simulate(plant, config, x0, 20, controller=MY_ORACLE)
    builtin = jd.simulate(plant, config, x0, 20, controller="oracle")
    np.testing.assert_allclose(mine.u, builtin.u, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(mine.x, builtin.x, rtol=1e-12, atol=1e-12)
    for j, d in enumerate(np.asarray(plant.d)):
        assert np.all(np.abs(mine.x[j, d + 2 :]) <= 1e-12 * abs(x0[j])), j


def _plain_deadbeat(a, b, tau, T, nominal, x0, n_steps):
    """The example's deadbeat law in plain numpy, from its docstring: the nominal plant sampled by ZOH (5), its
    ``x_{k+d+1}`` predicted by running the nominal model forward with ``u_k = 0``, then cancelled."""

    def sampled(a, b, tau):
        d = int(math.floor(tau / T))
        eps = tau - d * T

        def integral(t):
            return t if a == 0 else math.expm1(a * t) / a

        return math.exp(a * T), b * integral(T - eps), b * math.exp(a * (T - eps)) * integral(eps), d

    phi, g1, g2, d = sampled(a, b, tau)
    n_phi, n_g1, n_g2, n_d = sampled(*nominal)
    u, x = {}, [x0]
    for k in range(n_steps):
        z = x[k]
        for i in range(1, n_d + 2):
            z = n_phi * z + n_g1 * u.get(k + i - 1 - n_d, 0.0) * (k + i - 1 - n_d < k)
            z += n_g2 * u.get(k + i - 2 - n_d, 0.0) * (k + i - 2 - n_d < k)
        u[k] = -n_phi * z / (n_phi * n_g1 + n_g2)
        x.append(phi * x[k] + g1 * u.get(k - d, 0.0) + g2 * u.get(k - d - 1, 0.0))
    return np.array(x[:n_steps]), np.array([u[k] for k in range(n_steps)])


@pytest.mark.parametrize("a, b, tau", [(0.5, 10.0, 0.2), (0.8, 14.0, 0.27), (0.0, 6.0, 0.0), (-0.3, 9.0, 0.31)])
def test_the_example_controller_matches_a_numpy_loop_of_its_own(deadbeat, a, b, tau):
    nominal = (0.5, 10.0, 0.2)
    x_ref, u_ref = _plain_deadbeat(a, b, tau, 0.1, nominal, 1.5, 40)
    config = jd.RegulatorConfig(p=5, phi_min=0.5, gamma_min=0.01)
    traj = jd.simulate(jd.discretize(a, b, tau, 0.1), config, 1.5, 40, controller=deadbeat.DEADBEAT, T=0.1)
    scale = np.maximum(1.0, np.abs(x_ref))
    np.testing.assert_allclose(traj.x / scale, x_ref / scale, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        traj.u / np.maximum(1.0, np.abs(u_ref)), u_ref / np.maximum(1.0, np.abs(u_ref)), atol=1e-12
    )
    if (a, b, tau) == nominal:  # on its own nominal plant it is deadbeat: x_k = 0 from k = d + 2 = 4 on
        assert np.all(np.abs(traj.x[4:]) < 1e-14)


def test_a_controller_is_never_told_the_plant_unless_it_is_an_oracle():
    seen = {}

    def step(known, options, state, x, k, u_past):
        seen["truth"], seen["T"], seen["d_hat"] = known.truth, known.T, known.d_hat
        seen["past"] = u_past
        return state, -0.1 * x, jd.Report()

    def init(known, options):
        seen["theta0"] = known.theta0
        return ()

    blind = jd.Controller("test_blind", init, step, past_inputs=False)
    plant = jd.discretize(0.3, 5.0, 0.1, 0.1)
    jd.simulate(plant, jd.RegulatorConfig(p=2, phi_min=0.5, gamma_min=0.01), 1.0, 5, controller=blind)
    assert seen["truth"] is None and seen["T"] is None and seen["d_hat"] is None and seen["past"] is None
    assert seen["theta0"] is not None  # init is told the spec's initial estimate; step is not told the plant
    told = jd.Controller("test_told", init, step, told=("T",))
    jd.simulate(plant, jd.RegulatorConfig(p=2, phi_min=0.5, gamma_min=0.01), 1.0, 5, controller=told, T=0.1)
    assert seen["truth"] is None and seen["T"] is not None and seen["past"].shape == (5,)  # n = p + 3 = 5


def test_a_controller_without_an_estimate_has_undefined_estimate_metrics(deadbeat):
    spec = jd.SweepSpec.from_dict(
        dict(
            seed=2,
            n_draws=6,
            n_steps=50,
            T=0.1,
            x0=1.0,
            plant={"a": 0.5, "b": 10.0, "tau": 0.2},
            regulator={"p": 3},
            controller="deadbeat:DEADBEAT",
        )
    )
    cols = jd.run_sweep(spec, progress=False, devices=1).columns
    assert np.all(cols["final_theta_error"] == -1.0) and np.all(cols["psi_argmax"] == -1)
    assert np.all(cols["n_lyapunov_increase"] == -1)  # it has no V (24)
    # Its nominal plant, tau = 2 T: a whole-step delay (gamma2 = 0), where the deadbeat law settles at d + 1 = 3.
    assert np.all(cols["settle_step"] == 3)


def _spec(controller, n_draws=40, **extra):
    return jd.SweepSpec.from_dict(
        dict(
            seed=3,
            n_draws=n_draws,
            n_steps=80,
            T=0.1,
            x0={"uniform": [-2.0, 2.0]},
            plant={"a": {"uniform": [0.2, 0.8]}, "b": {"uniform": [8.0, 12.0]}, "tau": {"uniform": [0.1, 0.3]}},
            regulator={"p": 4},
            controller=controller,
            **extra,
        )
    )


def test_a_user_controller_sweeps_bitwise_whatever_the_chunking_and_devices(deadbeat):
    spec = _spec({"name": "deadbeat:DEADBEAT", "b": 11.0}, stress={"u_max": {"uniform": [0.5, 2.0]}})
    one = jd.run_sweep(spec, chunk_size=40, devices=1, progress=False).columns
    other = jd.run_sweep(spec, chunk_size=7, devices=2, progress=False).columns
    assert one.keys() == other.keys()
    for name in one:
        assert np.array_equal(one[name], other[name], equal_nan=True), name
    default = jd.run_sweep(_spec("deadbeat:DEADBEAT", stress={"u_max": {"uniform": [0.5, 2.0]}}), progress=False)
    assert not np.array_equal(default.columns["peak_abs_u"], one["peak_abs_u"]), "b = 11 is a different controller"


def test_variants_compare_a_user_controller_with_the_paper_on_common_draws(deadbeat):
    spec = _spec(
        None,
        variants=[{"name": "paper"}, {"name": "deadbeat", "controller": {"name": "deadbeat:DEADBEAT", "tau": 0.2}}],
    )
    results = jd.run_sweep(spec, progress=False, devices=1)
    alone = jd.run_sweep(spec.variant_spec("deadbeat"), progress=False, devices=1).columns
    rows = results.variant("deadbeat").columns
    for name in ("settle_step", "peak_abs_u", "final_abs_x"):
        assert np.array_equal(rows[name], alone[name]), name
    comparison = results.compare(metric="settle_step", baseline="paper")
    assert "deadbeat" in str(comparison)
    assert spec.variant_spec("deadbeat").to_dict()["controller"] == {"name": "deadbeat:DEADBEAT", "tau": 0.2}
    again = jd.SweepSpec.from_toml_text(spec.to_toml())
    assert again == spec


@pytest.mark.parametrize(
    "controller, message",
    [
        ("no_such_controller", "'no_such_controller' is not a built-in"),
        ("no_such_module_xyz:THING", "cannot import module 'no_such_module_xyz'"),
        ("deadbeat:NOTHING", "module 'deadbeat' has no 'NOTHING'"),
        ("deadbeat:step", "names a function, not a jaxdelay.Controller"),
        ({"name": "deadbeat:DEADBEAT", "gain": 2.0}, "controller.gain is not an option of controller 'deadbeat'"),
        ({"name": "deadbeat:DEADBEAT", "b": "ten"}, "controller.b must be a float"),
        ({"name": "deadbeat:DEADBEAT", "b": -1.0}, "controller.b must be > 0"),
        ({"b": 1.0}, "needs name"),
        (3, "must be a name"),
    ],
)
def test_a_controller_a_spec_cannot_run_is_a_value_error_naming_it(deadbeat, controller, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        _spec(controller)


def test_the_cli_refuses_an_unknown_controller_in_one_line_with_exit_code_2(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(
        'n_draws = 2\nn_steps = 5\nx0 = 1.0\ncontroller = "no_such_module_xyz:THING"\n[plant]\na = 0.5\nb = 5.0\n'
        "tau = 0.1\n[regulator]\np = 2\n"
    )
    code = cli.main(["sweep", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "no_such_module_xyz" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_d_hat_is_refused_for_a_controller_not_told_one(deadbeat):
    with pytest.raises(ValueError, match="d_hat applies to a controller told an assumed delay"):
        _spec("deadbeat:DEADBEAT", d_hat=1)


def test_registration_names_one_controller_for_good():
    mine = jd.Controller("test_registered_once", lambda kn, o: (), lambda kn, o, s, x, k, u: (s, -x, jd.Report()))
    assert jd.register_controller(mine) is mine and jd.register_controller(mine) is mine
    assert jd.resolve_controller("test_registered_once") is mine
    other = jd.Controller("test_registered_once", mine.init, mine.step)
    with pytest.raises(ValueError, match="already registered"):
        jd.register_controller(other)
    with pytest.raises(ValueError, match="built-in"):
        jd.register_controller(jd.Controller("paper", mine.init, mine.step))


def test_an_entry_point_names_a_controller(monkeypatch, deadbeat):
    class Point:
        value = "deadbeat:DEADBEAT"

    def entry_points(group, name):
        return [Point()] if (group, name) == ("jaxdelay.controllers", "installed_deadbeat") else []

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    assert jd.resolve_controller("installed_deadbeat") is deadbeat.DEADBEAT


def test_a_controller_declares_what_it_is_and_a_bad_declaration_is_an_error():
    init, step = (lambda kn, o: ()), (lambda kn, o, s, x, k, u: (s, -x, jd.Report()))
    with pytest.raises(ValueError, match="told may hold"):
        jd.Controller("x", init, step, told=("phi",))
    with pytest.raises(ValueError, match="option 'gain' defaults to"):
        jd.Controller("x", init, step, options={"gain": [1.0]})
    with pytest.raises(ValueError, match="step must be callable"):
        jd.Controller("x", init, None)
    bad_u = jd.Controller("test_bad_u", init, lambda kn, o, s, x, k, u: (s, jnp.stack([x, x]), jd.Report()))
    with pytest.raises(ValueError, match="u_k as a float scalar"):
        jd.simulate(
            jd.discretize(0.3, 5.0, 0.1, 0.1),
            jd.RegulatorConfig(p=2, phi_min=0.5, gamma_min=0.01),
            1.0,
            3,
            controller=bad_u,
        )
    no_estimate = jd.Controller("test_no_theta", init, step, estimate=True)
    with pytest.raises(ValueError, match="estimate=True but its Report.theta_hat is None"):
        jd.simulate(
            jd.discretize(0.3, 5.0, 0.1, 0.1),
            jd.RegulatorConfig(p=2, phi_min=0.5, gamma_min=0.01),
            1.0,
            3,
            controller=no_estimate,
        )


def test_worst_refuses_a_controller_that_is_not_differentiable():
    flat = jd.Controller(
        "test_not_differentiable",
        lambda kn, o: (),
        lambda kn, o, s, x, k, u: (s, -jnp.sign(x), jd.Report()),
        differentiable=False,
    )
    jd.register_controller(flat)
    with pytest.raises(ValueError, match="declares differentiable=False"):
        jd.worst_case(
            _spec("test_not_differentiable", n_draws=4), objective="log_peak_ratio", budget=4, n_starts=1, n_random=2
        )


def test_falsify_and_worst_run_a_user_controller_and_reproduce_it(deadbeat, tmp_path):
    """falsify's and worst's specs name the controller and its options, and re-run to the same columns."""
    spec = _spec({"name": "deadbeat:DEADBEAT", "b": 9.0}, n_draws=16)
    path = tmp_path / "db.toml"
    path.write_text(spec.to_toml())
    code = cli.main(
        ["falsify", str(path), "--require", "peak_ratio <= 1.5", "--max-shrink-runs", "3", "--out", str(tmp_path / "f")]
    )
    assert code == 1
    found = jd.SweepSpec.from_toml(tmp_path / "f" / "counterexample.toml")
    assert found.to_dict()["controller"] == {"name": "deadbeat:DEADBEAT", "b": 9.0}
    assert jd.run_sweep(found, progress=False).columns["peak_ratio"][0] > 1.5
    result = jd.worst_case(spec, objective="log_peak_ratio", budget=8, n_starts=1, n_random=4, n_report=1)
    worst = result.plants[0]
    assert worst.spec.to_dict()["controller"] == {"name": "deadbeat:DEADBEAT", "b": 9.0}
    assert np.isfinite(worst.engine_value)


def test_the_example_runs_from_its_folder_with_the_command_line(tmp_path):
    """examples/deadbeat.toml as its docstring runs it, with fewer draws: the console script, in the example's
    folder (which it imports ``deadbeat`` from), sweeps, then compares."""
    spec = jd.SweepSpec.from_toml(EXAMPLES / "deadbeat.toml").evolve({"n_draws": 24, "n_steps": 80})
    (tmp_path / "small.toml").write_text(spec.to_toml())
    script = Path(sys.executable).with_name("jaxdelay")
    program = [str(script)] if script.exists() else [sys.executable, "-m", "jaxdelay"]
    out = tmp_path / "out"
    sweep = [*program, "sweep", str(tmp_path / "small.toml"), "--out", str(out), "--no-progress"]
    swept = subprocess.run(sweep, capture_output=True, text=True, cwd=EXAMPLES)
    assert swept.returncode == 0, swept.stderr
    compared = subprocess.run([*program, "compare", str(out)], capture_output=True, text=True, cwd=EXAMPLES)
    assert compared.returncode == 0, compared.stderr
    assert "deadbeat" in compared.stdout and "McNemar" in compared.stdout


def test_sobol_runs_a_user_controller(deadbeat):
    result = jd.sobol(_spec({"name": "deadbeat:DEADBEAT", "tau": 0.2}), n=16, devices=1)
    assert result.names == ("a", "b", "tau", "x0")
    for output in result.indices.values():
        assert np.all(np.isfinite(output["ST"]))


def test_a_str_option_also_takes_a_whole_number_and_its_check_decides():
    seen = []
    mine = jd.Controller(
        "test_str_or_number",
        lambda kn, o: (),
        lambda kn, o, s, x, k, u: (s, -x, jd.Report()),
        options={"start": "zero"},
        check=lambda options: seen.append(options.start),
    )
    assert mine.bind({"start": 3}).start == 3 and mine.bind({"start": "p"}).start == "p"
    assert seen == [3, "p"]
    for bad in (1.5, True):
        with pytest.raises(ValueError, match=r"controller\.start must be a str like its default 'zero'"):
            mine.bind({"start": bad})
