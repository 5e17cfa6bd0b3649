"""The benchmark models beside the paper's: a reactor, a cart-pole and a bioreactor.

For each of ``snmpc.examples.cstr``, ``cartpole`` and ``bioreactor``: the problem builds
with the documented names, the experiment is registered and documented, the nominal
NMPC solves from the initial state, and a few closed-loop updates of the nominal and
of the clustered controller run without a failed solve, the nominal one with its path
constraint active (the smallest margin of the nominal plant near zero: the constraint
shapes the plan, neither idle nor given up).
"""

from __future__ import annotations

import numpy as np
import pytest
from numpydoc.validate import validate

import snmpc
from snmpc.examples import bioreactor, cartpole, cstr
from snmpc.experiment import load_experiment, registered_experiments
from snmpc.nmpc import DeterministicNMPC

# One process runs the module: each model's experiment (a module fixture) is built once,
# not once per process.
pytestmark = pytest.mark.xdist_group("models")

MODULES = {"cstr": cstr, "cartpole": cartpole, "bioreactor": bioreactor}

#: The problem's names: states, inputs, parameters, constraints.
NAMES = {
    "cstr": (("cA", "cB", "TR", "TK"), ("F", "Q"), ("alpha", "beta"), ("TR_max",)),
    "cartpole": (
        ("p", "theta", "v", "omega"),
        ("F",),
        ("m", "l", "b"),
        ("swing_pos", "swing_neg"),
    ),
    "bioreactor": (("X", "S", "P", "V"), ("F",), ("mu_m", "Y_x", "S_in"), ("biomass_max",)),
}

#: A few updates in which the nominal controller meets its constraint, and how close to
#: zero (in the constraint's own units: K, mrad, thousandths) the smallest margin of
#: the nominal plant must come. The bioreactor reaches its biomass limit after about
#: 80 h from do-mpc's initial state; the short run starts on the way there (a state of
#: the nominal closed loop at 78 h, rounded).
SHORT = {
    "cstr": ({"duration": 0.075}, 0.05),  # 15 periods of 18 s
    "cartpole": ({"duration": 0.5}, 1.0),  # 10 periods of 50 ms
    "bioreactor": ({"duration": 8.0, "x0": [3.56, 0.25, 0.62, 123.4]}, 1.0),  # 8 periods of 1 h
}

#: The clustered controller, small: 4 samples per update, a buffer of 2 batches, 2 clusters.
SMALL = {"n_samples": 4, "buffer_batches": 2, "n_clusters": 2, "certify_samples": 10}


@pytest.fixture(scope="module", params=sorted(MODULES))
def model(request):
    """Name, module and default experiment of one model."""
    name = request.param
    return name, MODULES[name], MODULES[name].experiment()


def test_the_problem_builds_with_its_names_bounds_and_finite_dynamics(model):
    name, module, study = model
    problem = getattr(module, f"{name}_problem")()
    states, inputs, parameters, constraints = NAMES[name]
    assert isinstance(problem, snmpc.Problem) and problem.name == name
    assert (problem.states, problem.inputs) == (states, inputs)
    assert (problem.parameters, problem.constraint_names) == (parameters, constraints)
    assert 10 <= problem.horizon <= 20
    np.testing.assert_array_equal(problem.w_nominal, list(module.NOMINAL.values()))
    x0 = study.x0
    assert np.all((x0 >= problem.x_lb) & (x0 <= problem.x_ub))
    u_mid = 0.5 * (problem.u_lb + problem.u_ub)
    assert np.all(np.isfinite(np.asarray(problem.f(x0, u_mid, problem.w_nominal))))
    assert study.problem.fingerprint() == problem.fingerprint()
    assert study.apply_steps == 1 and study.metrics


def test_the_experiment_is_registered_and_documented(model):
    name, module, _ = model
    assert registered_experiments()[name] == f"snmpc.examples.{name}:experiment"
    assert load_experiment(name).name == name
    assert module.__doc__ and "References" in module.__doc__
    for fn in ("experiment", f"{name}_problem"):
        report = validate(f"snmpc.examples.{name}.{fn}")
        checked = {"GL08", "PR01", "PR02", "SS01", "GL02", "GL03"}
        assert not [e for e in report["errors"] if e[0] in checked], (fn, report["errors"])


def test_the_nominal_nmpc_solves_from_the_initial_state(model):
    _, _, study = model
    problem = study.problem
    sol = DeterministicNMPC(problem).solve(study.x0)
    assert sol.success, sol.stats
    assert sol.u.shape == (problem.horizon, problem.nu)
    assert np.all(sol.u >= problem.u_lb - 1e-9) and np.all(sol.u <= problem.u_ub + 1e-9)
    assert np.all(np.isfinite(sol.x)) and np.isfinite(sol.cost) and np.all(np.isfinite(sol.g))


@pytest.mark.parametrize("controller", ["nominal", "clustered"])
def test_a_short_closed_loop_runs_and_the_constraint_is_active(model, controller):
    name, _, study = model
    changes, tol = SHORT[name]
    short = study.replace(**changes, **(SMALL if controller == "clustered" else {}))
    run = short.run(controller)
    summary = snmpc.run_summary(run)
    assert summary["n_updates"] == short.n_steps
    assert summary["failed_solves"] == 0 and summary["failed_samples"] == 0
    assert bool(run["success"].all())
    margins = [summary[f"min_margin_{c}"] for c in short.problem.constraint_names]
    assert np.all(np.isfinite(margins))
    if controller == "nominal":
        assert abs(min(margins)) <= tol, margins
    else:
        assert summary["certificate_checks"] == short.n_steps
        assert np.all(run["info_n_scenarios"].values <= SMALL["n_clusters"])
