"""do-mpc's CSTR example converted by snmpc.interop.from_do_mpc, checked against do-mpc.

The model and the MPC are built as do-mpc's ``examples/CSTR/template_model.py`` and
``template_mpc.py`` build them (do-mpc 5.1, its numbers and calls), then converted;
the converted problem's dynamics, costs and constraints are compared with do-mpc's own
CasADi functions at random points, and a short closed loop runs on it.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import snmpc
from snmpc.examples.cstr import cstr_problem

do_mpc = pytest.importorskip("do_mpc", reason='do-mpc is an extra: pip install "snmpc[interop]"')
from snmpc.interop import DoMPCConversion, from_do_mpc  # noqa: E402


def cstr_model(model_type: str = "continuous", tvp: bool = False):
    """do-mpc's examples/CSTR/template_model.py (continuous, SX)."""
    model = do_mpc.model.Model(model_type, "SX")
    k0_ab, k0_bc, k0_ad = 1.287e12, 1.287e12, 9.043e9
    e_ab, e_bc, e_ad = 9758.3, 9758.3, 8560.0
    h_ab, h_bc, h_ad = 4.2, -11.0, -41.85
    rou, cp, cp_k, a_r, v_r, m_k = 0.9342, 3.01, 2.0, 0.215, 10.01, 5.0
    t_in, k_w, c_a0 = 130.0, 4032.0, (5.7 + 4.5) / 2.0
    c_a = model.set_variable(var_type="_x", var_name="C_a", shape=(1, 1))
    c_b = model.set_variable(var_type="_x", var_name="C_b", shape=(1, 1))
    t_r = model.set_variable(var_type="_x", var_name="T_R", shape=(1, 1))
    t_k = model.set_variable(var_type="_x", var_name="T_K", shape=(1, 1))
    f = model.set_variable(var_type="_u", var_name="F")
    q_dot = model.set_variable(var_type="_u", var_name="Q_dot")
    alpha = model.set_variable(var_type="_p", var_name="alpha")
    beta = model.set_variable(var_type="_p", var_name="beta")
    if tvp:
        model.set_variable(var_type="_tvp", var_name="C_b_ref")
    t_dif = model.set_expression(expr_name="T_dif", expr=t_r - t_k)
    k_1 = beta * k0_ab * ca.exp((-e_ab) / (t_r + 273.15))
    k_2 = k0_bc * ca.exp((-e_bc) / (t_r + 273.15))
    k_3 = k0_ad * ca.exp((-alpha * e_ad) / (t_r + 273.15))
    model.set_rhs("C_a", f * (c_a0 - c_a) - k_1 * c_a - k_3 * (c_a**2))
    model.set_rhs("C_b", -f * c_b + k_1 * c_a - k_2 * c_b)
    model.set_rhs(
        "T_R",
        ((k_1 * c_a * h_ab + k_2 * c_b * h_bc + k_3 * (c_a**2) * h_ad) / (-rou * cp))
        + f * (t_in - t_r)
        + (((k_w * a_r) * (-t_dif)) / (rou * cp * v_r)),
    )
    model.set_rhs("T_K", (q_dot + k_w * a_r * (t_dif)) / (m_k * cp_k))
    model.setup()
    return model


def cstr_mpc(model, *, soft: bool = True, setup: bool = True, tvp_fun=None):
    """do-mpc's examples/CSTR/template_mpc.py; ``soft=False`` bounds T_R as a hard nl_cons.

    On a model with the tvp ``C_b_ref``, the cost tracks it instead of 0.6, and
    ``tvp_fun(t)`` gives its value at ``t`` (set on the MPC over the horizon, as do-mpc's
    examples do; not set when ``None``).
    """
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = 20
    mpc.settings.n_robust = 1
    mpc.settings.open_loop = 0
    mpc.settings.t_step = 0.005
    mpc.settings.state_discretization = "collocation"
    mpc.settings.collocation_type = "radau"
    mpc.settings.collocation_deg = 2
    mpc.settings.collocation_ni = 1
    mpc.settings.store_full_solution = True
    mpc.settings.supress_ipopt_output()
    mpc.scaling["_x", "T_R"] = 100
    mpc.scaling["_x", "T_K"] = 100
    mpc.scaling["_u", "Q_dot"] = 2000
    mpc.scaling["_u", "F"] = 100
    ref = model.tvp["C_b_ref"] if "C_b_ref" in model.tvp.keys() else 0.6
    mterm = (model.x["C_b"] - ref) ** 2
    lterm = (model.x["C_b"] - ref) ** 2
    mpc.set_objective(mterm=mterm, lterm=lterm)
    mpc.set_rterm(F=0.1, Q_dot=1e-3)
    mpc.bounds["lower", "_x", "C_a"] = 0.1
    mpc.bounds["lower", "_x", "C_b"] = 0.1
    mpc.bounds["lower", "_x", "T_R"] = 50
    mpc.bounds["lower", "_x", "T_K"] = 50
    mpc.bounds["upper", "_x", "C_a"] = 2
    mpc.bounds["upper", "_x", "C_b"] = 2
    mpc.bounds["upper", "_x", "T_K"] = 140
    mpc.bounds["lower", "_u", "F"] = 5
    mpc.bounds["lower", "_u", "Q_dot"] = -8500
    mpc.bounds["upper", "_u", "F"] = 100
    mpc.bounds["upper", "_u", "Q_dot"] = 0.0
    mpc.set_nl_cons("T_R", model.x["T_R"], ub=140, soft_constraint=soft, penalty_term_cons=1e2)
    mpc.set_uncertainty_values(alpha=np.array([1.0, 1.05, 0.95]), beta=np.array([1.0, 1.1, 0.9]))
    if tvp_fun is not None:
        template = mpc.get_tvp_template()

        def horizon_values(t_now):
            for k in range(mpc.settings.n_horizon + 1):
                template["_tvp", k, "C_b_ref"] = tvp_fun(t_now + k * mpc.settings.t_step)
            return template

        mpc.set_tvp_fun(horizon_values)
    if setup:
        mpc.setup()
    return mpc


@pytest.fixture(scope="module")
def dompc():
    model = cstr_model()
    return model, cstr_mpc(model)


@pytest.fixture(scope="module")
def converted(dompc) -> DoMPCConversion:
    model, mpc = dompc
    return from_do_mpc(model, mpc, soft_constraints="hard", name="cstr_dompc")


def _points(problem: snmpc.Problem, rng: np.random.Generator, n: int):
    lo = np.array([0.1, 0.1, 80.0, 80.0])
    hi = np.array([2.0, 2.0, 140.0, 140.0])
    for _ in range(n):
        x = rng.uniform(lo, hi)
        u = rng.uniform(problem.u_lb, problem.u_ub)
        w = rng.uniform([0.95, 0.9], [1.05, 1.1])
        u_prev = rng.uniform(problem.u_lb, problem.u_ub)
        yield x, u, w, u_prev


def test_names_bounds_scaling_and_settings_come_from_do_mpc(converted):
    p = converted.problem
    assert p.states == ("C_a", "C_b", "T_R", "T_K")
    assert p.inputs == ("F", "Q_dot")
    assert p.parameters == ("alpha", "beta")
    assert p.w_nominal.tolist() == [1.0, 1.0]  # do-mpc's first scenario is the nominal one
    assert (p.tau, p.horizon, p.name) == (0.005, 20, "cstr_dompc")
    assert p.u_lb.tolist() == [5.0, -8500.0] and p.u_ub.tolist() == [100.0, 0.0]
    assert p.x_lb.tolist() == [0.1, 0.1, 50.0, 50.0]
    assert p.x_ub.tolist() == [2.0, 2.0, np.inf, 140.0]
    assert p.x_scale.tolist() == [1.0, 1.0, 100.0, 100.0]
    assert p.u_scale.tolist() == [100.0, 2000.0]
    assert p.constraint_names == ("T_R",)
    # do-mpc's rterm acts on the scaled inputs: 0.1 (dF/100)^2 + 1e-3 (dQ/2000)^2
    np.testing.assert_allclose(p.move_penalty, [0.1 / 100**2, 1e-3 / 2000**2])
    # the same numbers as snmpc's own CSTR example, built from do-mpc's
    ours = cstr_problem(tr_max=140.0, r_f=0.0)
    np.testing.assert_allclose(p.move_penalty, ours.move_penalty)


def test_uncertainty_values_become_the_scenarios_and_a_sampler(converted):
    sc = converted.scenarios
    assert sc.shape == (9, 2)  # itertools.product of 3 x 3 values, nominal first
    assert sc[0].tolist() == [1.0, 1.0]
    assert {tuple(r) for r in sc.tolist()} == {
        (a, b) for a in (1.0, 1.05, 0.95) for b in (1.0, 1.1, 0.9)
    }
    draws = converted.sampler.sample(np.random.default_rng(0), 50)
    assert draws.shape == (50, 2)
    assert {tuple(r) for r in draws.tolist()} <= {tuple(r) for r in sc.tolist()}
    box = converted.box
    np.testing.assert_allclose(box.lower, [0.95, 0.9])
    np.testing.assert_allclose(box.upper, [1.05, 1.1])
    assert converted.problem.positive_parameters


def test_dynamics_costs_and_constraints_agree_with_do_mpc(dompc, converted):
    model, mpc = dompc
    p = converted.problem
    ours = cstr_problem(tr_max=140.0, r_f=0.0)  # snmpc's example with do-mpc's cost
    z, tvp, noise = ca.DM.zeros(0), ca.DM.zeros(0), ca.DM.zeros(0)
    scale = np.array([100.0, 2000.0])
    for x, u, w, u_prev in _points(p, np.random.default_rng(1), 25):
        xdot = np.asarray(model._rhs_fun(x, u, z, tvp, w, noise)).reshape(-1)
        np.testing.assert_allclose(np.asarray(p.f(x, u, w)).reshape(-1), xdot, rtol=1e-12)
        np.testing.assert_allclose(
            np.asarray(ours.f(x, u, w)).reshape(-1), xdot, rtol=1e-9, atol=1e-9
        )
        rterm = float(np.sum(np.array([0.1, 1e-3]) * ((u - u_prev) / scale) ** 2))
        lterm = float(mpc.lterm_fun(x, u, z, tvp, w))
        assert float(p.stage(x, u, w, u_prev)) == pytest.approx(lterm + rterm, rel=1e-12)
        assert float(p.terminal(x, w)) == pytest.approx(float(mpc.mterm_fun(x, tvp, w)))
        # do-mpc's constraint nl_cons(x) - eps <= ub, at eps = 0: ours is nl_cons - ub <= 0
        nl = float(mpc._nl_cons_fun(x, u, z, tvp, w, ca.DM.zeros(mpc.n_eps)))
        assert float(p.constraints(x, u, w)) == pytest.approx(nl - 140.0, rel=1e-12)
        assert float(p.stage(x, u, w, u_prev)) == pytest.approx(
            float(ours.stage(x, u, w, u_prev)), rel=1e-9
        )


def test_a_short_closed_loop_runs_on_the_converted_problem(converted):
    p = converted.problem.with_horizon(8)
    x0 = np.array([0.8, 0.5, 134.14, 130.0])  # do-mpc's initial state
    plant = snmpc.Plant(p, w=converted.scenarios[4])
    run = snmpc.simulate(snmpc.NominalMPC(p), plant, x0, n_steps=4, seed=0)
    assert run.attrs["stopped"] == ""
    assert run["x"].shape == (5, 4) and bool(run["success"].all())
    assert np.all(np.isfinite(run["x"].values))
    # the same loop on snmpc's own CSTR with do-mpc's cost and bound: the same run
    ours = cstr_problem(tr_max=140.0, r_f=0.0, horizon=8)
    again = snmpc.simulate(
        snmpc.NominalMPC(ours), snmpc.Plant(ours, w=converted.scenarios[4]), x0, n_steps=4
    )
    np.testing.assert_allclose(run["x"].values, again["x"].values, rtol=1e-5, atol=1e-6)


def test_the_mpc_may_be_converted_before_its_setup():
    model = cstr_model()
    converted = from_do_mpc(model, cstr_mpc(model, soft=False, setup=False))
    assert converted.problem.constraint_names == ("T_R",)
    assert converted.scenarios.shape == (9, 2)


def test_a_model_without_mpc_takes_the_rest_as_arguments():
    model = cstr_model()
    converted = from_do_mpc(
        model,
        tau=0.005,
        horizon=10,
        parameters={"alpha": 1.0, "beta": 1.0},
        u_lb=[5.0, -8500.0],
        u_ub=[100.0, 0.0],
        stage_cost=lambda x, u, w: (x[1] - 0.6) ** 2,
    )
    p = converted.problem
    assert (p.nx, p.nu, p.nw, p.nc, p.horizon) == (4, 2, 2, 0, 10)
    assert converted.scenarios.tolist() == [[1.0, 1.0]]


def test_bad_inputs_are_refused_with_their_name():
    with pytest.raises(TypeError, match="model must be a do_mpc.model.Model, got dict"):
        from_do_mpc({"x": 1})
    model = cstr_model()
    with pytest.raises(TypeError, match="mpc must be a do_mpc.controller.MPC, got str"):
        from_do_mpc(model, "mpc")
    with pytest.raises(ValueError, match=r"soft constraints \['T_R'\]"):
        from_do_mpc(model, cstr_mpc(model, setup=False))
    with pytest.raises(ValueError, match="soft_constraints must be one of"):
        from_do_mpc(model, cstr_mpc(model, setup=False), soft_constraints="soft")
    with pytest.raises(ValueError, match=r"time-varying parameters \['C_b_ref'\] have no values"):
        from_do_mpc(cstr_model(tvp=True), tau=1.0, horizon=2, stage_cost=lambda x, u, w: 0)
    with pytest.raises(ValueError, match="model_type='discrete' is not supported"):
        from_do_mpc(cstr_model("discrete"))
    with pytest.raises(ValueError, match="another do-mpc model"):
        from_do_mpc(cstr_model(), cstr_mpc(model, soft=False, setup=False))
    with pytest.raises(TypeError, match="without an mpc, give stage_cost"):
        from_do_mpc(model, tau=1.0, horizon=2)
    with pytest.raises(ValueError, match=r"u_ub\[1\]=inf of 'Q_dot' is not finite"):
        mpc = cstr_mpc(model, soft=False, setup=False)
        mpc.bounds["upper", "_u", "Q_dot"] = np.inf
        from_do_mpc(model, mpc)
    with pytest.raises(ValueError, match="missing \\['beta'\\]"):
        from_do_mpc(model, cstr_mpc(model, soft=False, setup=False), parameters={"alpha": 1})


def test_algebraic_states_are_refused():
    model = do_mpc.model.Model("continuous")
    x = model.set_variable("_x", "x")
    z = model.set_variable("_z", "z")
    model.set_rhs("x", -x + z)
    model.set_alg("z_eq", z - 2 * x)
    model.setup()
    with pytest.raises(ValueError, match="algebraic state"):
        from_do_mpc(model)


def test_a_missing_do_mpc_says_how_to_install_it(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "do_mpc", None)  # import do_mpc then fails
    with pytest.raises(ModuleNotFoundError, match=r'pip install "snmpc\[interop\]"'):
        from_do_mpc(object())


def test_the_readme_example_runs_as_written(dompc, monkeypatch, capsys):
    import re
    from pathlib import Path

    pytest.importorskip("fmpy", reason='fmpy is an extra: pip install "snmpc[interop]"')
    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    section = readme.split("## Models from do-mpc and FMUs", 1)[1]
    block = re.search(r"```py\n(.*?)```", section, flags=re.S).group(1)
    model, mpc = dompc
    namespace = {"model": model, "mpc": mpc}
    monkeypatch.chdir(root)  # the FMU's path is relative to the repository
    exec(compile(block, "README.md", "exec"), namespace)
    assert namespace["run"].attrs["stopped"] == ""
    assert namespace["controller"].problem is namespace["converted"].problem
    assert "nx=4, nu=2, nw=2" in capsys.readouterr().out


@pytest.mark.parametrize("symvar", ["SX", "MX"])
def test_vector_variables_and_mx_models_are_converted(symvar):
    model = do_mpc.model.Model("continuous", symvar)
    pos = model.set_variable("_x", "pos", shape=(2, 1))
    force = model.set_variable("_u", "f")
    a = model.set_variable("_p", "a")
    model.set_rhs("pos", ca.vertcat(pos[1], -a * pos[0] + force))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon, mpc.settings.t_step = 5, 0.1
    mpc.set_objective(lterm=ca.sumsqr(model.x["pos"]), mterm=ca.sumsqr(model.x["pos"]))
    mpc.set_rterm(f=0.1)
    mpc.bounds["lower", "_u", "f"], mpc.bounds["upper", "_u", "f"] = -1.0, 1.0
    mpc.set_nl_cons("pos", model.x["pos"], ub=np.array([2.0, np.inf]))  # inf: no bound
    mpc.set_uncertainty_values(a=[1.0, 2.0])
    converted = from_do_mpc(model, mpc)
    p = converted.problem
    assert p.states == ("pos_0", "pos_1") and p.constraint_names == ("pos_0",)
    assert converted.scenarios.tolist() == [[1.0], [2.0]]
    np.testing.assert_allclose(np.asarray(p.f([1.0, 2.0], [0.5], [2.0])).ravel(), [2.0, -1.5])
    assert float(p.constraints([3.0, 0.0], [0.0], [1.0])) == pytest.approx(1.0)
    assert p.move_penalty.tolist() == [0.1]


# -- time-varying parameters (tvp) as known signals ----------------------------------------


def _ref(t):
    """A setpoint schedule for C_b: 0.6 mol/L, then 0.7 from t = 0.01 h (module level: sent
    to other processes)."""
    return 0.6 if t < 0.01 - 1e-12 else 0.7


def test_a_tvp_in_the_cost_is_a_signal_and_agrees_with_do_mpc():
    model = cstr_model(tvp=True)
    mpc = cstr_mpc(model, soft=False, tvp_fun=_ref)
    p = from_do_mpc(model, mpc, signals={"C_b_ref": _ref}).problem
    assert p.signal_names == ("C_b_ref",) and p.parameters == ("alpha", "beta")
    z, noise = ca.DM.zeros(0), ca.DM.zeros(0)
    for x, u, w, u_prev in _points(p, np.random.default_rng(2), 10):
        for ref in (0.55, 0.7):
            wp = np.r_[w, ref]  # the model functions take (parameters, signals)
            lterm = float(mpc.lterm_fun(x, u, z, ref, w))
            rterm = float(np.sum([0.1, 1e-3] * ((u - u_prev) / [100.0, 2000.0]) ** 2))
            assert float(p.stage(x, u, wp, u_prev)) == pytest.approx(lterm + rterm, rel=1e-12)
            assert float(p.terminal(x, wp)) == pytest.approx(float(mpc.mterm_fun(x, ref, w)))
            xdot = np.asarray(model._rhs_fun(x, u, z, ref, w, noise)).ravel()
            np.testing.assert_allclose(np.asarray(p.f(x, u, wp)).ravel(), xdot, rtol=1e-12)
    np.testing.assert_array_equal(p.signal_values(0.0, 4).ravel(), [0.6, 0.6, 0.7, 0.7])
    # read from the MPC's tvp_fun when not given: its first stage at each time
    q = from_do_mpc(model, mpc).problem
    np.testing.assert_array_equal(q.signal_values(0.0, 4), p.signal_values(0.0, 4))
    np.testing.assert_array_equal(q.signal_values(0.0125, 3).ravel(), [0.7, 0.7, 0.7])


def test_a_tvp_held_at_a_constant_gives_the_run_of_the_constant_model():
    model = cstr_model(tvp=True)
    mpc = cstr_mpc(model, soft=False, setup=False)
    p = from_do_mpc(model, mpc, signals={"C_b_ref": 0.6}).problem.with_horizon(8)
    other = cstr_model()
    plain = from_do_mpc(other, cstr_mpc(other, soft=False, setup=False))
    q = plain.problem.with_horizon(8)
    x0 = np.array([0.8, 0.5, 134.14, 130.0])
    runs = [
        snmpc.simulate(snmpc.NominalMPC(pr), snmpc.Plant(pr), x0, n_steps=3, seed=0)
        for pr in (p, q)
    ]
    np.testing.assert_allclose(runs[0]["u"].values, runs[1]["u"].values, rtol=1e-7, atol=1e-9)
    # and a setpoint step reaches the predictions: the plan differs once the step is near
    step = from_do_mpc(model, mpc, signals={"C_b_ref": [[0.0, 0.6], [0.02, 0.8]]})
    pr = step.problem.with_horizon(8)
    run = snmpc.simulate(snmpc.NominalMPC(pr), snmpc.Plant(pr), x0, n_steps=3, seed=0)
    assert run.attrs["stopped"] == "" and bool(run["success"].all())
    assert not np.allclose(run["u"].values, runs[1]["u"].values, rtol=1e-3)


def _forced_oscillator(symvar: str = "SX"):
    """A mass on a spring pushed by a known external force (a vector tvp) and a bounded
    input; its position bounded through a constraint that the force's second component
    shifts."""
    model = do_mpc.model.Model("continuous", symvar)
    pos = model.set_variable("_x", "pos", shape=(2, 1))
    force = model.set_variable("_u", "f")
    a = model.set_variable("_p", "a")
    ext = model.set_variable("_tvp", "ext", shape=(2, 1))
    model.set_rhs("pos", ca.vertcat(pos[1], -a * pos[0] + force + ext[0]))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon, mpc.settings.t_step = 5, 0.1
    mpc.set_objective(lterm=ca.sumsqr(model.x["pos"] - ext[1]), mterm=ca.sumsqr(model.x["pos"]))
    mpc.set_rterm(f=0.1)
    mpc.bounds["lower", "_u", "f"], mpc.bounds["upper", "_u", "f"] = -1.0, 1.0
    mpc.set_nl_cons("pos", model.x["pos"][0] - ext[1], ub=2.0)
    mpc.set_uncertainty_values(a=[1.0, 2.0])
    return model, mpc


@pytest.mark.parametrize("symvar", ["SX", "MX"])
def test_a_vector_tvp_in_the_dynamics_and_a_constraint(symvar):
    model, mpc = _forced_oscillator(symvar)
    signals = {"ext_0": lambda t: np.sin(t), "ext_1": [[0.0, 0.0], [0.3, 0.5]]}
    p = from_do_mpc(model, mpc, signals=signals).problem
    assert p.signal_names == ("ext_0", "ext_1") and p.constraint_names == ("pos",)
    z = ca.DM.zeros(0)
    rng = np.random.default_rng(4)
    for _ in range(10):
        x, u, w, e = (
            rng.normal(size=2),
            rng.uniform(-1, 1, 1),
            [rng.uniform(1, 2)],
            rng.normal(size=2),
        )
        wp = np.r_[w, e]
        xdot = np.asarray(model._rhs_fun(x, u, z, e, w, ca.DM.zeros(0))).ravel()
        np.testing.assert_allclose(np.asarray(p.f(x, u, wp)).ravel(), xdot, rtol=1e-12)
        assert float(p.constraints(x, u, wp)) == pytest.approx(x[0] - e[1] - 2.0, rel=1e-12)
        lterm = float(mpc.lterm_fun(x, u, z, e, w))
        assert float(p.stage(x, u, wp, u)) == pytest.approx(lterm, rel=1e-12)
    values = p.signal_values(0.0, 5)
    np.testing.assert_allclose(values[:, 0], np.sin(0.1 * np.arange(5)))
    np.testing.assert_array_equal(values[:, 1], [0, 0, 0, 0.5, 0.5])
    run = snmpc.simulate(snmpc.NominalMPC(p), snmpc.Plant(p), [0.5, 0.0], n_steps=4, seed=0)
    assert run.attrs["stopped"] == "" and bool(run["success"].all())


def test_a_tvp_without_values_or_a_name_not_a_tvp_is_refused_in_one_line():
    model, mpc = _forced_oscillator()
    with pytest.raises(ValueError, match=r"time-varying parameters \['ext_1'\] have no values"):
        from_do_mpc(model, mpc, signals={"ext_0": 0.0})
    with pytest.raises(
        ValueError,
        match=r"signals names 'ext', not a time-varying parameter.*"
        r"its tvp are \['ext_0', 'ext_1'\]",
    ):
        from_do_mpc(model, mpc, signals={"ext": 0.0, "ext_0": 0.0, "ext_1": 0.0})
    with pytest.raises(ValueError, match=r"signals names 'ref'.*\(it has none\)"):
        plain = cstr_model()
        from_do_mpc(plain, cstr_mpc(plain, soft=False, setup=False), signals={"ref": 1.0})
    with pytest.raises(TypeError, match="signals must map tvp names to values, got list"):
        from_do_mpc(model, mpc, signals=[0.0, 0.0])
    with pytest.raises(ValueError, match=r"signal 'ext_0' at t=0.1 is nan"):
        p = from_do_mpc(model, mpc, signals={"ext_0": lambda t: np.nan if t else 0.0, "ext_1": 0.0})
        p.problem.signal_values(0.0, 3)
