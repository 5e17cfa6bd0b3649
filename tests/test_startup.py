"""What a fast-path solver builds when: the dear builds wait until they are needed.

``solver="fast"`` builds its IPOPT fallback (and the multiple-shooting NLP it solves) at
the first fallback, and the scenario problems' exact-Hessian SQP (``hessian="auto"``)
when the choice of Hessian counts its trials, not when the solver is made. Each test
checks that the build is not done at construction, is done once when first needed, and
that the solves give the same bits as with every build made at construction.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from solve_chains import warm_chain

from snmpc import Plant
from snmpc._hessian import HESSIAN_CALIBRATION, HessianChoice
from snmpc.clustering import FIFOBuffer, SupervisedClustering
from snmpc.experiment import load_experiment
from snmpc.nmpc import BatchSolver, DeterministicNMPC, StochasticNMPC


@pytest.fixture
def builds(monkeypatch):
    """The names of the ``nlpsol`` Functions built from here on, in order."""
    names: list[str] = []
    build = ca.nlpsol

    def counted(name, *args, **kwargs):
        names.append(name)
        return build(name, *args, **kwargs)

    monkeypatch.setattr(ca, "nlpsol", counted)
    return names


def _states(s, n):
    """``n`` states of a nominal closed loop of experiment ``s`` (run 0)."""
    p = s.problem
    plant, nominal = Plant(p, s.plant_parameters(0, 0)), DeterministicNMPC(p, rho=s.rho)
    x, out = s.initial_state(0, 0), []
    for _ in range(n):
        out.append(x.copy())
        x = plant.run(x, np.clip(nominal.solve(x).u[: s.apply_steps], p.u_lb, p.u_ub))[-1]
    return out


@pytest.mark.parametrize("model", ["cstr", "cartpole"])
def test_the_ipopt_fallback_is_built_at_the_first_fallback_and_solves_the_same(model, builds):
    s = load_experiment(model)
    p = s.problem
    states, W = _states(s, 2), s.sampler.sample(np.random.default_rng(5), 2)
    opts = {"rho": s.rho, "penalty": s.deterministic_penalty, "solver": "fast"}
    builds.clear()
    lazy = DeterministicNMPC(p, **opts)
    assert "snmpc_nlp" not in builds  # IPOPT's NLP: not at construction
    assert lazy.transcription.backend.secondary.function is None
    assert lazy.transcription.form._shot is None  # nor its expressions
    eager = DeterministicNMPC(p, **opts)
    assert eager.transcription.solver is not None  # asked for: built now
    builds.clear()
    for k, (x, w) in enumerate(zip(states, W, strict=True)):
        if k == 0:  # an accepted SQP needs no fallback; a refused one builds it
            a = lazy.solve(x, w, try_sqp=True)
            unbuilt = lazy.transcription.backend.secondary.function is None
            assert unbuilt == (a.stats.method == "sqp"), a.stats
        a, b = lazy.solve(x, w, try_sqp=False), eager.solve(x, w, try_sqp=False)
        assert a.stats.method == b.stats.method == "ipopt-fallback"
        assert builds == ["snmpc_nlp"]  # built once, at the first fallback
        assert lazy.transcription.form._shot is not None
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.slack, b.slack)


@pytest.mark.parametrize("model", ["cancer", "building"])
def test_the_condensed_nlp_is_the_same_whether_or_not_the_shooting_nlp_came_first(model):
    from snmpc._nlp import MultipleShootingForm

    p = load_experiment(model).problem

    def condensed_function(shooting_first):
        form = MultipleShootingForm(p, n_scenarios=2, rho=10.0, penalty="linear")
        if shooting_first:
            assert form.nlp["g"].numel() == form.lbg.size > 0
        nlp = form.condensed.nlp
        return ca.Function("f", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]]).serialize()

    # the same expressions in the same order: the same bits, and the same cache entry
    assert condensed_function(True) == condensed_function(False)


@pytest.mark.parametrize("model", ["tanks", "bioreactor"])
def test_a_refused_fallback_option_is_still_named_at_construction(model, builds):
    p = load_experiment(model).problem
    with pytest.raises(ValueError, match="refused its options: No such IPOPT option: nonexistent"):
        DeterministicNMPC(p, solver="fast", solver_options={"ipopt.nonexistent": 1})
    assert "snmpc_nlp" not in builds  # found on a one-variable problem


def _scenario_problems(s, n, n_cl=3):
    """``n`` scenario problems (state, representatives) of a nominal closed loop."""
    p, rng, buffer, out = s.problem, np.random.default_rng(3), FIFOBuffer(s.buffer_batches), []
    for x in _states(s, n):
        batch, _ = BatchSolver(p, rho=s.rho, penalty=s.deterministic_penalty).solve(
            x, s.sampler.sample(rng, 8)
        )
        buffer.push(batch)
        out.append((x, SupervisedClustering(n_cl, random_state=0).fit(buffer.data()).scenarios_))
    return out


def _eager(nmpc):
    """Make ``nmpc``'s Hessian choice count each trial at once, its exact SQP built now."""
    sqp = nmpc.transcription.sqp
    state = sqp._state
    state.choice = HessianChoice.counted(
        state.calls.function, sqp._exact_sqp(), state.options["max_iter"]
    )
    return nmpc


@pytest.mark.parametrize(("model", "chosen"), [("cartpole", "exact"), ("tanks", "limited-memory")])
def test_the_exact_hessian_sqp_is_built_when_the_choice_counts_and_chooses_the_same(
    model, chosen, builds
):
    s = load_experiment(model)
    problems = _scenario_problems(s, HESSIAN_CALIBRATION + 2)
    opts = {"n_scenarios": 3, "rho": s.rho, "penalty": "linear", "solver": "fast"}
    builds.clear()
    lazy = StochasticNMPC(s.problem, **opts)
    sqp = lazy.transcription.sqp
    assert "snmpc_fast_exact" not in builds and sqp._state.calls.exact_function is None
    assert sqp._state.choice.late
    eager = _eager(StochasticNMPC(s.problem, **opts))
    builds.clear()
    a, guess = [], None
    for k, (x, sc) in enumerate(problems):
        a.append(lazy.solve(x, sc, guess=guess))
        guess = a[-1].guess.shifted(1) if a[-1].success else None
        # every solve here tries the SQP: the last trial is the calibration's last solve
        built = builds.count("snmpc_fast_exact")
        assert built == (0 if k < HESSIAN_CALIBRATION - 1 else 1), (k, builds)
    assert sqp.hessian == chosen
    b = warm_chain(eager, problems)
    assert sqp.hessian == eager.transcription.sqp.hessian == chosen
    for x, y in zip(a, b, strict=True):
        assert x.stats.method == y.stats.method
        np.testing.assert_array_equal(x.u, y.u)
        np.testing.assert_array_equal(x.slack, y.slack)
    # forget() chooses again from the trials of the next run, with the twin built once
    lazy.forget()
    eager.forget()
    c, d = warm_chain(lazy, problems), warm_chain(eager, problems)
    assert builds.count("snmpc_fast_exact") == 1
    for x, y in zip(c, d, strict=True):
        np.testing.assert_array_equal(x.u, y.u)
