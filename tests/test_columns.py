"""The columns' declaration (jaxdelay.study.columns): it covers every column a sweep writes, its rules name
declared columns, and reading a column by hand-made values gives what its documented rule says."""

import numpy as np
import pytest

import jaxdelay as jd
from jaxdelay.study import columns as cols
from jaxdelay.study.engine import column_dtypes

#: Specs whose sweeps write, together, every column there is: the default (a grid), one with every stress
#: that goes with a delay change, saturation, the rounding-sensitivity check and variants, the packet delays
#: and the higher-order plant models.
SPECS = {
    "default": jd.default_spec(),
    "everything": jd.SweepSpec.from_dict(
        {
            "n_draws": 2,
            "n_steps": 20,
            "x0": 1.0,
            "plant": {"a": 0.1, "b": 1.0, "tau": 0.1},
            "regulator": {"p": 3},
            "stress": {"noise_std": 0.0, "u_max": 10.0, "drift": 0.0, "delay_change_step": 10, "d_after": 1},
            "sensitivity": {"peak_ratio_above": 10.0},
            "metrics": {"after_bound": True},
            "variants": [{"name": "paper"}, {"name": "told", "p": "d"}],
        }
    ),
    # jitter and the delay ramp each replace the delay change, so they need specs of their own
    "packets": jd.SweepSpec.from_dict(
        {
            "n_draws": 2,
            "n_steps": 20,
            "x0": 1.0,
            "plant": {"a": 0.1, "b": 1.0, "tau": 0.1},
            "regulator": {"p": 3},
            "stress": {
                "jitter_lo": 0,
                "jitter_hi": 2,
                "disturbance_const": 0.1,
                "disturbance_sine": 0.1,
                "disturbance_freq": 1.0,
                "disturbance_random": 0.1,
            },
        }
    ),
    "ramp": jd.SweepSpec.from_dict(
        {
            "n_draws": 2,
            "n_steps": 20,
            "x0": 1.0,
            "plant": {"a": 0.1, "b": 1.0, "tau": 0.1},
            "regulator": {"p": 3},
            "stress": {"ramp_from": 0, "ramp_to": 3},
        }
    ),
    "actuator_lag": jd.SweepSpec.from_dict(
        {
            "n_draws": 2,
            "n_steps": 20,
            "x0": 1.0,
            "plant": {"model": "actuator_lag", "a": 0.1, "b": 1.0, "tau": 0.1, "t_a": 0.2},
            "regulator": {"p": 3},
        }
    ),
    "order_6": jd.SweepSpec.from_dict(
        {
            "n_draws": 2,
            "n_steps": 20,
            "x0": 1.0,
            "plant": {
                "model": "state_space",
                "a": 0.1,
                "b": 1.0,
                "tau": 0.1,
                **{f"pole_{i}": -2.0 * i for i in range(1, 6)},
                **{f"zero_{i}": 3.0 * i for i in range(1, 6)},
            },
            "regulator": {"p": 3},
        }
    ),
}


def test_every_column_a_sweep_writes_is_declared_and_nothing_else():
    written = set().union(*(column_dtypes(spec) for spec in SPECS.values()))
    assert written == set(cols.COLUMNS), (sorted(written - set(cols.COLUMNS)), sorted(set(cols.COLUMNS) - written))


@pytest.mark.parametrize("name", sorted(cols.COLUMNS))
def test_each_declaration_is_well_formed(name):
    entry = cols.COLUMNS[name]
    assert entry.name == name and entry.better in cols.DIRECTIONS and entry.text
    assert entry.horizon in (None, "n_steps", "n_steps * T")
    assert entry.horizon is None or entry.censored_where is not None  # a horizon says where it applies
    for where in (entry.censored_where, entry.undefined_where):
        assert where is None or where[0] in cols.COLUMNS


def test_the_declared_rules():
    """The table as the docs state it: which columns are censored, undefined, and which way is better."""
    censored = {n: (c.censored_where[0], c.horizon) for n, c in cols.COLUMNS.items() if c.censored_where}
    assert censored == {
        "settle_step": ("settle_step", "n_steps"),
        "settle_time": ("settle_time", "n_steps * T"),
        "excess_settle": ("settle_step", None),
        "diverge_step": ("diverge_step", "n_steps"),
        "overflow_step": ("overflow_step", "n_steps"),
        "oracle_settle_step": ("oracle_settle_step", "n_steps"),
        "decade1_step": ("decade1_step", "n_steps"),
        "decade2_step": ("decade2_step", "n_steps"),
        "decade3_step": ("decade3_step", "n_steps"),
        "decade6_step": ("decade6_step", "n_steps"),
    }
    undefined = {n: c.undefined_where for n, c in cols.COLUMNS.items() if c.undefined_where}
    assert undefined == {
        "decay_rate": ("decay_defined", False),
        "transient_rate": ("transient_defined", False),
        "final_theta_error": ("representable", False),
        "n_lyapunov_increase": ("n_lyapunov_increase", -1),
        "max_lyapunov_increase": ("n_lyapunov_increase", -1),
    }
    assert cols.comparable(cols.COLUMNS) == sorted(
        "settle_step settle_time excess_settle diverge_step decay_rate peak_abs_x peak_abs_u final_abs_x "
        "decade1_step decade2_step decade3_step decade6_step transient_rate "
        "peak_ratio control_effort n_saturated residual_x n_lyapunov_increase max_lyapunov_increase "
        "final_theta_error".split()
    )
    assert [n for n, c in cols.COLUMNS.items() if c.better == cols.HIGHER] == [
        "diverge_step",
        "decay_rate",
        "transient_rate",
    ]


def test_reading_a_column_by_hand():
    table = {
        "settle_step": np.array([-1, 3, 0, -1]),
        "settle_time": np.array([-1.0, 0.75, 0.0, -1.0]),
        "excess_settle": np.array([7, 1, -2, 10]),
        "diverge_step": np.array([5, -1, -1, 0]),
        "decay_rate": np.array([0.5, 0.0, -0.25, 0.0]),
        "decay_defined": np.array([True, False, True, False]),
        "n_lyapunov_increase": np.array([-1, 0, 2, -1]),
        "max_lyapunov_increase": np.array([0.0, 0.0, 1.5, 0.0]),
        "final_theta_error": np.array([-1.0, 0.5, 0.25, -1.0]),
        "representable": np.array([False, True, True, False]),
        "peak_ratio": np.array([1.0, 2.0, 3.0, 4.0]),
    }
    n, t = 10, 0.25
    expected = {  # (values, usable), by the rule of each column
        "settle_step": ([10, 3, 0, 10], [1, 1, 1, 1]),
        "settle_time": ([2.5, 0.75, 0.0, 2.5], [1, 1, 1, 1]),
        "excess_settle": ([7, 1, -2, 10], [1, 1, 1, 1]),
        "diverge_step": ([5, 10, 10, 0], [1, 1, 1, 1]),
        "decay_rate": ([0.5, 0.0, -0.25, 0.0], [1, 0, 1, 0]),
        "n_lyapunov_increase": ([-1, 0, 2, -1], [0, 1, 1, 0]),
        "max_lyapunov_increase": ([0.0, 0.0, 1.5, 0.0], [0, 1, 1, 0]),
        "final_theta_error": ([-1.0, 0.5, 0.25, -1.0], [0, 1, 1, 0]),
        "peak_ratio": ([1.0, 2.0, 3.0, 4.0], [1, 1, 1, 1]),
    }
    for name, (values, usable) in expected.items():
        got, ok = jd.censored_values(table, name, n_steps=n, T=t)
        assert got.dtype == np.float64 and got.tolist() == values and ok.tolist() == [bool(u) for u in usable], name
    assert cols.censored(table, "excess_settle").tolist() == [True, False, False, True]
    assert cols.censored(table, "peak_ratio").tolist() == [False] * 4
    assert cols.defined(table, "decay_rate").tolist() == [True, False, True, False]


@pytest.mark.parametrize(
    "table, name, horizon, match",
    [
        ({"settle_step": np.array([1])}, "nope", {}, "'nope' has no declaration"),
        ({"peak_ratio": np.array([1.0])}, "settle_step", {"n_steps": 5}, "'settle_step' is not in these columns"),
        ({"settle_step": np.array([1])}, "settle_step", {}, "censored at n_steps: n_steps must be"),
        ({"settle_time": np.array([1.0])}, "settle_time", {"n_steps": 5}, r"n_steps \* T: T must be a number > 0"),
        ({"decay_rate": np.array([1.0])}, "decay_rate", {}, "decay_defined = false, and these columns have no"),
    ],
)
def test_reading_refuses_what_it_cannot_read(table, name, horizon, match):
    with pytest.raises(ValueError, match=match):
        jd.censored_values(table, name, **horizon)


def test_excess_settle_is_read_as_it_is_and_censored_where_settle_step_is():
    table = {"excess_settle": np.array([4, 9])}
    assert jd.censored_values(table, "excess_settle")[0].tolist() == [4.0, 9.0]  # no horizon needed
    with pytest.raises(ValueError, match="settle_step = -1, and these columns have no 'settle_step'"):
        cols.censored(table, "excess_settle")
