"""Problem: argument validation (each error names the bad value), pickling, input checks."""

from __future__ import annotations

import math
import pickle
import re

import casadi as ca
import numpy as np
import pytest

from snmpc import Problem


def _kwargs(**over):
    """A small valid problem: 2 states, 1 input, 2 parameters, 1 constraint."""
    kw = dict(
        states=["pos", "vel"],
        inputs=["force"],
        parameters={"mass": 2.0, "drag": 0.5},
        dynamics=lambda x, u, w: ca.vertcat(x[1], (u[0] - w[1] * x[1]) / w[0]),
        stage_cost=lambda x, u, w: x[0] ** 2 + 0.1 * u[0] ** 2,
        terminal_cost=lambda x, w: 10 * x[0] ** 2,
        path_constraints=lambda x, u, w: x[1] - 1.0,
        constraint_names=["vmax"],
        tau=0.1,
        horizon=5,
        u_lb=[-1.0],
        u_ub=[1.0],
    )
    kw.update(over)
    return kw


def test_valid_problem_sizes():
    p = Problem(**_kwargs())
    assert (p.nx, p.nu, p.nw, p.nc) == (2, 1, 2, 1)
    assert p.constraint_names == ("vmax",)
    np.testing.assert_array_equal(p.w_nominal, [2.0, 0.5])


# -- wrong lengths ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("u_lb", [-1.0, -2.0]),
        ("u_ub", [1.0, 2.0, 3.0]),
        ("x_lb", [0.0, 0.0, 0.0]),
        ("x_ub", [1.0]),
        ("x_scale", [1.0, 1.0, 1.0]),
        ("u_scale", [1.0, 1.0]),
    ],
)
def test_wrong_length(key, value):
    n = len(value)
    with pytest.raises(ValueError, match=rf"{key}.*length.*{n}"):
        Problem(**_kwargs(**{key: value}))


# -- non-finite values -----------------------------------------------------------------
@pytest.mark.parametrize(
    ("key", "value", "shown"),
    [
        ("u_lb", [math.nan], "nan"),
        ("u_ub", [math.inf], "inf"),
        ("u_lb", [-math.inf], "-inf"),
        ("x_lb", [0.0, math.nan], "nan"),
        ("x_ub", [math.nan, 1.0], "nan"),
        ("x_scale", [1.0, math.inf], "inf"),
    ],
)
def test_non_finite_bounds(key, value, shown):
    with pytest.raises(ValueError, match=rf"{key}.*{re.escape(shown)}"):
        Problem(**_kwargs(**{key: value}))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_nominal(bad):
    with pytest.raises(ValueError, match=rf"parameters.*{re.escape(str(bad))}"):
        Problem(**_kwargs(parameters={"mass": bad, "drag": 0.5}, positive_parameters=False))


def test_infinite_state_bounds_on_the_open_side_are_allowed():
    p = Problem(**_kwargs(x_lb=[-math.inf, 0.0], x_ub=[math.inf, math.inf]))
    assert p.x_lb[0] == -math.inf and p.x_ub[1] == math.inf


@pytest.mark.parametrize(("key", "value"), [("x_lb", [math.inf, 0.0]), ("x_ub", [1.0, -math.inf])])
def test_state_bound_infinite_on_the_wrong_side(key, value):
    # x_lb = +inf (or x_ub = -inf) makes every prediction infeasible; it must be refused
    # like any other meaningless bound, naming the value.
    with pytest.raises(ValueError, match=rf"{key}.*inf"):
        Problem(**_kwargs(**{key: value}))


@pytest.mark.parametrize("bad", [0.0, -1.0])
def test_non_positive_scale(bad):
    with pytest.raises(ValueError, match=rf"x_scale.*{re.escape(str(bad))}"):
        Problem(**_kwargs(x_scale=[1.0, bad]))


# -- bound order -----------------------------------------------------------------------
def test_input_lower_above_upper():
    with pytest.raises(ValueError, match=r"u_lb\[0\]=2\.0.*'force'.*u_ub\[0\]=1\.0"):
        Problem(**_kwargs(u_lb=[2.0], u_ub=[1.0]))


def test_state_lower_above_upper():
    with pytest.raises(ValueError, match=r"x_lb\[1\]=3\.0.*'vel'.*x_ub\[1\]=-3\.0"):
        Problem(**_kwargs(x_lb=[0.0, 3.0], x_ub=[1.0, -3.0]))


# -- horizon, tau, substeps ------------------------------------------------------------
@pytest.mark.parametrize(
    ("value", "exc"), [(0, ValueError), (-1, ValueError), (2.5, TypeError), (True, TypeError)]
)
def test_bad_horizon(value, exc):
    with pytest.raises(exc, match=rf"horizon.*{re.escape(str(value))}"):
        Problem(**_kwargs(horizon=value))


@pytest.mark.parametrize("value", [0, -0.1, math.nan, math.inf])
def test_bad_tau(value):
    with pytest.raises(ValueError, match=rf"tau.*{re.escape(str(value))}"):
        Problem(**_kwargs(tau=value))


def test_tau_not_a_number():
    with pytest.raises(TypeError, match=r"tau.*'0\.1'"):
        Problem(**_kwargs(tau="0.1"))


def test_bad_substeps():
    with pytest.raises(ValueError, match=r"substeps.*0"):
        Problem(**_kwargs(substeps=0))


def test_with_horizon_validates_and_copies():
    p = Problem(**_kwargs())
    q = p.with_horizon(8)
    assert (q.horizon, p.horizon) == (8, 5)
    with pytest.raises(ValueError, match=r"horizon.*0"):
        p.with_horizon(0)


# -- names -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("key", "value", "dup"),
    [
        ("states", ["pos", "pos"], "pos"),
        ("inputs", ["f", "g", "f"], "f"),
        ("constraint_names", ["vmax", "vmax"], "vmax"),
    ],
)
def test_duplicate_names(key, value, dup):
    over = {key: value}
    if key == "states":
        over["dynamics"] = lambda x, u, w: ca.vertcat(x[1], -x[0])
    if key == "inputs":
        over.update(u_lb=[0.0] * 3, u_ub=[1.0] * 3)
    if key == "constraint_names":
        over["path_constraints"] = lambda x, u, w: ca.vertcat(x[1] - 1, -x[1] - 1)
    with pytest.raises(ValueError, match=rf"{key}.*duplicate.*'{dup}'"):
        Problem(**_kwargs(**over))


def test_empty_states_refused():
    with pytest.raises(ValueError, match="states"):
        Problem(**_kwargs(states=[]))


def test_names_must_be_strings():
    with pytest.raises(TypeError, match=r"inputs.*3"):
        Problem(**_kwargs(inputs=[3]))


def test_parameters_must_be_a_mapping():
    with pytest.raises(TypeError, match="parameters.*list"):
        Problem(**_kwargs(parameters=[2.0, 0.5]))


# -- user functions --------------------------------------------------------------------
def test_dynamics_wrong_number_of_components():
    with pytest.raises(ValueError, match=r"dynamics.*2.*got 3"):
        Problem(**_kwargs(dynamics=lambda x, u, w: ca.vertcat(x[1], x[0], u[0])))


def test_stage_cost_not_scalar():
    with pytest.raises(ValueError, match=r"stage_cost.*1.*got 2"):
        Problem(**_kwargs(stage_cost=lambda x, u, w: x))


def test_dynamics_not_an_expression():
    with pytest.raises(TypeError, match=r"dynamics.*str"):
        Problem(**_kwargs(dynamics=lambda x, u, w: "x dot"))


@pytest.mark.parametrize(
    ("key", "value", "shown"),
    [
        ("stage_cost", 1.0, "stage_cost must be a callable, got float 1.0"),
        ("dynamics", None, "dynamics must be a callable, got NoneType"),
        ("path_constraints", "x <= 1", "path_constraints must be a callable, got str"),
        ("terminal_cost", 3, "terminal_cost must be a callable, got int 3"),
    ],
)
def test_a_model_function_that_is_not_callable_is_named(key, value, shown):
    with pytest.raises(TypeError, match=re.escape(shown)):
        Problem(**_kwargs(**{key: value}))


@pytest.mark.parametrize(
    ("key", "fn"),
    [
        ("path_constraints", lambda x, u, w: 0.5),
        ("path_constraints", lambda x, u, w: np.array([0.1, -0.2])),
        ("stage_cost", lambda x, u, w: 1.0),
        ("terminal_cost", lambda x, w: np.float64(2.0)),
        ("dynamics", lambda x, u, w: np.zeros(2)),
    ],
)
def test_numbers_instead_of_casadi_expressions_are_refused(key, fn):
    # a float or a numpy array of numbers means the model was not written with the
    # CasADi symbols it was given: it would be a constant, not a function of x, u, w
    with pytest.raises(TypeError, match=rf"{key} must return a CasADi expression.*got"):
        Problem(**_kwargs(**{key: fn}))


def test_math_functions_on_symbols_are_refused_with_the_fix():
    # math.exp of a CasADi symbol returns nan instead of raising; the NaN would only
    # surface inside the plant's integrator
    def dynamics(x, u, w):
        return ca.vertcat(x[1], math.exp(x[0]) - w[1] * x[1] + u[0])

    with pytest.raises(ValueError, match=r"dynamics holds the constant nan.*ca\.exp"):
        Problem(**_kwargs(dynamics=dynamics))
    # the same model written with casadi functions is accepted
    ok = Problem(**_kwargs(dynamics=lambda x, u, w: ca.vertcat(x[1], ca.exp(x[0]) + u[0])))
    assert ok.nx == 2


def test_lists_of_expressions_and_numbers_are_stacked():
    p = Problem(**_kwargs(path_constraints=lambda x, u, w: [x[1] - 1.0, -x[1] - 1.0, 0.0],
                          constraint_names=None))  # fmt: skip
    assert p.nc == 3
    np.testing.assert_allclose(
        np.asarray(p.constraints([0.0, 0.5], [0.0], p.w_nominal)).ravel(), [-0.5, -1.5, 0.0]
    )


@pytest.mark.parametrize(
    ("value", "exc", "match"),
    [
        (-1.0, ValueError, r"move_penalty must be >= 0"),
        (math.nan, ValueError, r"move_penalty must be finite"),
        ([1.0, 2.0], ValueError, r"move_penalty must have length 1"),
        ("big", TypeError, r"move_penalty must be numeric"),
    ],
)
def test_bad_move_penalty(value, exc, match):
    with pytest.raises(exc, match=match):
        Problem(**_kwargs(move_penalty=value))


def test_fingerprint_tells_models_apart():
    a, b = Problem(**_kwargs()), Problem(**_kwargs())
    assert a.fingerprint() == b.fingerprint()
    assert (
        a.fingerprint() != Problem(**_kwargs(parameters={"mass": 2.5, "drag": 0.5})).fingerprint()
    )
    changed = _kwargs(dynamics=lambda x, u, w: ca.vertcat(x[1], (u[0] - w[1] * x[1]) / w[0] + 1))
    assert a.fingerprint() != Problem(**changed).fingerprint()
    assert a.fingerprint() != a.with_horizon(6).fingerprint()
    assert a.fingerprint() != Problem(**_kwargs(move_penalty=0.1)).fingerprint()


def test_constraint_names_count_mismatch():
    with pytest.raises(ValueError, match=r"constraint_names has 2 names.*1 component"):
        Problem(**_kwargs(constraint_names=["vmax", "vmin"]))


def test_default_constraint_names():
    p = Problem(
        **_kwargs(
            path_constraints=lambda x, u, w: ca.vertcat(x[1] - 1, -x[1] - 1),
            constraint_names=None,
        )
    )
    assert p.constraint_names == ("c0", "c1")


# -- positivity of nominal values ------------------------------------------------------
@pytest.mark.parametrize("bad", [0.0, -2.0])
def test_non_positive_nominal_with_positive_parameters(bad):
    with pytest.raises(ValueError, match=r"'drag'"):
        Problem(**_kwargs(parameters={"mass": 2.0, "drag": bad}))


def test_signed_nominal_allowed_when_not_positive():
    p = Problem(**_kwargs(parameters={"mass": 2.0, "drag": -0.5}, positive_parameters=False))
    assert p.w_nominal[1] == -0.5 and not p.positive_parameters


# -- pickling --------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["toy", "tanks", "cancer"])
def test_pickle_round_trip(which, tanks, cancer):
    p = {"toy": Problem(**_kwargs()), "tanks": tanks, "cancer": cancer}[which]
    q = pickle.loads(pickle.dumps(p))
    assert q is not p
    assert (q.states, q.inputs, q.parameters, q.constraint_names) == (
        p.states,
        p.inputs,
        p.parameters,
        p.constraint_names,
    )
    assert (q.tau, q.horizon, q.substeps) == (p.tau, p.horizon, p.substeps)
    for attr in ("w_nominal", "u_lb", "u_ub", "x_lb", "x_ub", "x_scale", "u_scale"):
        np.testing.assert_array_equal(getattr(q, attr), getattr(p, attr))
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.uniform(0.05, 1.5, p.nx)
        u = rng.uniform(p.u_lb, p.u_ub)
        w = p.w_nominal * rng.uniform(0.8, 1.2, p.nw)
        for fn in ("f", "step", "constraints"):
            a = np.asarray(getattr(p, fn)(x, u, w))
            b = np.asarray(getattr(q, fn)(x, u, w))
            np.testing.assert_array_equal(a, b)
        assert float(q.stage(x, u, w, u)) == float(p.stage(x, u, w, u))
        assert float(q.terminal(x, w)) == float(p.terminal(x, w))
    assert q.fingerprint() == p.fingerprint()


# -- check_state / check_parameters / check_inputs -------------------------------------
def test_check_state():
    p = Problem(**_kwargs())
    np.testing.assert_array_equal(p.check_state([1, 2]), [1.0, 2.0])
    with pytest.raises(ValueError, match=r"x.*length 2.*\(3,\)"):
        p.check_state([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r"x0.*nan"):
        p.check_state([1.0, math.nan], "x0")
    with pytest.raises(ValueError, match=r"x.*inf"):
        p.check_state([math.inf, 0.0])


def test_check_parameters():
    p = Problem(**_kwargs())
    with pytest.raises(ValueError, match=r"w.*length 2.*\(1,\)"):
        p.check_parameters([1.0])
    with pytest.raises(ValueError, match=r"w.*nan"):
        p.check_parameters([1.0, math.nan])


def test_check_inputs():
    p = Problem(**_kwargs())
    ok = p.check_inputs([0.5, -0.5, 1.0])  # 1-D accepted when nu == 1
    assert ok.shape == (3, 1)
    with pytest.raises(ValueError, match=r"u.*shape.*\(n, 1\).*\(2, 2\)"):
        p.check_inputs(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"u.*non-finite.*row 1.*nan"):
        p.check_inputs([[0.0], [math.nan]])
    with pytest.raises(ValueError, match=r"u\[2\] force=1\.5.*outside.*\[-1\.0, 1\.0\]"):
        p.check_inputs([[0.0], [0.2], [1.5]])
    with pytest.raises(ValueError, match=r"force=-1\.01"):
        p.check_inputs([[-1.01]])


@pytest.mark.parametrize(
    ("key", "fn", "match"),
    [
        ("path_constraints", lambda x, u, w: max(x[1] - 1.0, 0.0), r"ca\.fmax.*ca\.if_else"),
        ("stage_cost", lambda x, u, w: x[0] if x[0] > 0 else -x[0], r"Python comparison"),
        ("terminal_cost", lambda x, u, w: x[0], r"terminal_cost must take \(x, w\)"),
        ("dynamics", lambda x, w: x, r"dynamics must take \(x, u, w\)"),
        ("dynamics", lambda x, u, w: {"a": 1}["b"], r"dynamics cannot be evaluated.*KeyError"),
    ],
)
def test_a_model_function_that_fails_on_symbols_is_named_with_the_fix(key, fn, match):
    with pytest.raises(TypeError, match=match):
        Problem(**_kwargs(**{key: fn}))
