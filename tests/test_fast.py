"""``solver="fast"``: condensed SQP (DAQP / qpOASES) with acceptance check and IPOPT fallback.

Same optima as IPOPT from the same warm start, a rejected SQP falls back to IPOPT and
says so, results inside the bounds, the same closed loop, and no solve that depends on
the solves before it (after ``forget`` where the QP solver remembers).
"""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from solve_chains import warm_chain

from snmpc import ClusteredMPC, GaussianSampler, NominalMPC, Plant, simulate
from snmpc.cli import main
from snmpc.clustering import FIFOBuffer, SupervisedClustering
from snmpc.examples import cancer, tanks
from snmpc.examples.cancer import X0, cancer_problem
from snmpc.experiment import load_experiment
from snmpc.nmpc import BatchSolver, DeterministicNMPC, FastGate, Refusal, StochasticNMPC

# One process runs the module: its module fixtures (a preset's problem and solvers) are
# built once, not once per process.
pytestmark = pytest.mark.xdist_group("fast")

REL = 1e-6
#: States met in a cancer closed loop: start, chemo on, lymphocytes near their bound.
STATES = [X0, np.array([0.8, 0.12, 0.6, 1.1]), np.array([0.3, 0.06, 0.2, 1.4])]
PRESETS = ["literal", "paper"]
SOLVERS = ("ipopt", "fast")


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-12)


@pytest.fixture(scope="module", params=PRESETS)
def setting(request):
    """A preset's settings and problem (the literal reading and the paper's)."""
    s = cancer.experiment(preset=request.param)
    return s, s.problem


@pytest.fixture(scope="module")
def det_pair(setting):
    s, p = setting
    opts = {"rho": s.rho, "penalty": s.deterministic_penalty}
    return DeterministicNMPC(p, **opts), DeterministicNMPC(p, solver="fast", **opts)


def _det_objective(nmpc, x, w, u):
    return nmpc.transcription.objective(
        x, w[None, :], weights=np.ones(1), margins=np.zeros((1, nmpc.problem.nc)), u=u
    )


def _det_problems(p):
    """(state, parameters, warm start) as the batch makes them: a shifted plan."""
    W = GaussianSampler(p.w_nominal).sample(np.random.default_rng(11), 4)
    nominal = DeterministicNMPC(p, rho=1e3)
    out = []
    for x in STATES:
        plan = nominal.solve(x).guess.shifted(5).u
        out += [(x, w, plan) for w in W]
    return out


def test_deterministic_fast_has_the_ipopt_optimum(setting, det_pair):
    _, p = setting
    ipopt, fast = det_pair
    methods = []
    for x, w, u0 in _det_problems(p):
        a = ipopt.solve(x, w, guess=ipopt.transcription.guess_from_inputs(x, w, u0))
        b = fast.solve(x, w, guess=fast.transcription.guess_from_inputs(x, w, u0))
        assert a.success and b.success
        fa, fb = _det_objective(ipopt, x, w, a.u), _det_objective(ipopt, x, w, b.u)
        assert _rel(fb, fa) <= REL, (x, fa, fb, b.stats)
        # J* and g* are those of the returned inputs, as on the IPOPT path.
        cost, g = fast.transcription.evaluate(x, b.u, w)
        assert b.cost == pytest.approx(cost, rel=1e-12) and np.allclose(b.g, g, atol=1e-12)
        methods.append(b.stats.method)
    # The SQP path really is taken: a broken SQP that always falls back fails here.
    assert set(methods) <= {"sqp", "ipopt-fallback"}
    assert methods.count("sqp") >= 0.75 * len(methods), methods


def test_deterministic_cold_start_matches_too(det_pair, setting):
    _, p = setting
    ipopt, fast = det_pair
    a, b = ipopt.solve(X0), fast.solve(X0)
    fa = _det_objective(ipopt, X0, p.w_nominal, a.u)
    assert _rel(_det_objective(ipopt, X0, p.w_nominal, b.u), fa) <= REL


def _scenarios(p, s, x):
    W = s.sampler.sample(np.random.default_rng(5), 25)
    batch, _ = BatchSolver(p, rho=s.rho, penalty=s.deterministic_penalty).solve(x, W)
    buffer = FIFOBuffer(4)
    buffer.push(batch)
    return SupervisedClustering(3, random_state=0).fit(buffer.data()).scenarios_


@pytest.mark.parametrize("state", [0, 1])
def test_stochastic_fast_has_the_ipopt_optimum(setting, state):
    s, p = setting
    x = STATES[state]
    sc = _scenarios(p, s, x)
    opts = {"n_scenarios": 3, "rho": s.rho, "penalty": s.stochastic_penalty}
    ipopt, fast = StochasticNMPC(p, **opts), StochasticNMPC(p, solver="fast", **opts)
    first = ipopt.solve(x, sc)
    guess = first.guess.shifted(1)  # a warm start as the controller makes it
    a, b = ipopt.solve(x, sc, guess=guess), fast.solve(x, sc, guess=guess)
    assert a.success and b.success
    assert b.stats.method == "sqp", b.stats
    tr = ipopt.transcription
    M = ipopt.margins(sc)

    def obj(u):
        return tr.objective(x, sc.w, weights=sc.weights, margins=M, u=u)

    assert _rel(obj(b.u), obj(a.u)) <= REL
    np.testing.assert_allclose(b.cost, a.cost, rtol=1e-5)
    # Every scenario's constraint, tightened, holds within the slack.
    assert np.all(b.g + b.margins <= b.slack + 1e-8)


def test_forced_sqp_failure_falls_back_to_ipopt_and_says_so():
    p = cancer_problem()
    W = GaussianSampler(p.w_nominal).sample(np.random.default_rng(2), 3)
    ipopt = DeterministicNMPC(p)
    broken = DeterministicNMPC(p, solver="fast", solver_options={"sqp": {"max_iter": 1}})
    for w in W:
        a, b = ipopt.solve(X0, w), broken.solve(X0, w)
        assert b.stats.method == "ipopt-fallback" and a.stats.method == "ipopt"
        assert b.stats.refusal is Refusal.ITERATION_LIMIT and a.stats.refusal is Refusal.NONE
        assert b.success and b.stats.status == a.stats.status
        # The fallback is the IPOPT solve from the same guess: the same result.
        np.testing.assert_array_equal(b.u, a.u)
        assert b.cost == a.cost and "lam_x0" in b.guess.extra
    batch, stats = BatchSolver(p, solver="fast", solver_options={"sqp": {"max_iter": 1}}).solve(
        X0, W
    )
    assert stats.n_fallback == len(W) and batch.n_failed == 0
    _, stats = BatchSolver(p, solver="fast").solve(X0, W)
    assert stats.n_fallback < len(W)


def test_sqp_that_raises_is_caught_and_falls_back(monkeypatch):
    p = cancer_problem()
    nmpc = DeterministicNMPC(p, solver="fast")

    class Raising:
        def __call__(self, *args):
            raise RuntimeError("NaN detected")

        def stats(self):  # pragma: no cover - never reached
            return {}

    monkeypatch.setattr(nmpc.transcription.sqp, "_sqp", Raising())
    sol = nmpc.solve(X0)
    assert sol.success and sol.stats.method == "ipopt-fallback"
    assert sol.stats.refusal is Refusal.EVALUATION_ERROR


def test_fast_result_respects_the_bounds(det_pair, setting):
    _, p = setting
    _, fast = det_pair
    for x, w, u0 in _det_problems(p):
        sol = fast.solve(x, w, guess=fast.transcription.guess_from_inputs(x, w, u0))
        assert np.all(sol.u >= p.u_lb) and np.all(sol.u <= p.u_ub)
        assert np.all(sol.slack >= 0)
        assert np.all(sol.g <= sol.slack + 1e-8)
        p.check_inputs(sol.u)
        # The predicted states are the predictor's rollout of the plan.
        X, _, _ = fast.transcription.rollout(x, sol.u.T, w, p.default_previous_input())
        np.testing.assert_allclose(sol.x, np.asarray(X).T, rtol=1e-9, atol=1e-12)


def test_nominal_closed_loop_applies_the_same_inputs():
    p = cancer_problem()
    plant = Plant(p, GaussianSampler(p.w_nominal).sample(np.random.default_rng(7), 1)[0])
    runs = [
        simulate(NominalMPC(p, solver=s), plant, X0, duration=6.0, apply_steps=5) for s in SOLVERS
    ]
    np.testing.assert_allclose(runs[1]["u"].values, runs[0]["u"].values, atol=1e-5)


def test_clustered_closed_loop_applies_the_same_inputs():
    p = cancer_problem()
    plant = Plant(p, GaussianSampler(p.w_nominal).sample(np.random.default_rng(1), 1)[0])
    runs = {}
    for solver in SOLVERS:
        ctrl = ClusteredMPC(p, sampler=GaussianSampler(p.w_nominal), n_samples=10, solver=solver)
        runs[solver] = simulate(ctrl, plant, X0, duration=4.0, apply_steps=5, seed=3)
    a, b = runs["ipopt"], runs["fast"]
    assert a.sizes["update"] == 4
    np.testing.assert_allclose(b["u"].values, a["u"].values, atol=1e-5)
    # The fallbacks are recorded in the run (0 or more per update), with ipopt not.
    assert "info_batch_fallbacks" in b and "info_fallback" in b
    assert "info_batch_fallbacks" not in a
    assert np.all(b["info_batch_fallbacks"].values <= 10)


@pytest.mark.parametrize("study", [cancer.experiment, tanks.experiment], ids=["cancer", "tanks"])
def test_experiments_take_the_solver(study):
    e = study().replace(solver="fast", n_samples=4, buffer_batches=1)
    assert e.to_dict()["solver"] == "fast"
    assert e.controller("nominal").nmpc.transcription.fast
    ctrl = e.controller("clustered")
    assert ctrl.batch._local.transcription.fast and ctrl.stochastic.transcription.fast
    assert not e.replace(solver="ipopt").controller("full").stochastic.transcription.fast
    with pytest.raises(ValueError, match="unknown solver 'no-such-solver'"):
        e.replace(solver="no-such-solver")
    with pytest.raises(TypeError, match="solver must be a string"):
        e.replace(solver=3)


def test_cli_has_a_solver_option(tmp_path):
    res = CliRunner().invoke(main, ["simulate", "--help"])
    assert res.exit_code == 0 and "--solver" in res.output and "fast" in res.output
    res = CliRunner().invoke(
        main, ["simulate", "cancer", "--solver", "nope", "--duration", "1", "--out", str(tmp_path)]
    )
    assert res.exit_code == 1 and "unknown solver" in res.output


def test_a_better_neighbouring_vertex_restarts_the_sqp():
    # A problem met in a closed loop of the paper's settings: from this shifted plan the
    # SQP alone stops at a bang-bang optimum whose chemotherapy starts one period later
    # than IPOPT's (0.36 % worse); the vertex check moves it to IPOPT's optimum.
    s = cancer.experiment(preset="paper")
    p = s.problem
    x = np.array(
        [0.1861261887392682, 0.18577190698231277, 1.8812842476366656e-06, 1.040827558797533]
    )
    w = np.array([
        2.5179421229797533e-01, 8.4409752038661263e-15, 6.1756581094717259e-10,
        5.5635431655127299e-01, 1.1720880543302278e-02, 6.4729977269527950e-01,
        1.0121476367666990e07, 8.7329094598492374e-01, 1.7109549741029014e-02,
        4.0790362701038856e-02, 1.4144825332546199e-11, 9.2671636157844162e-01,
        1.4449534278848980e07,
    ])  # fmt: skip
    u0 = np.column_stack([
        [4.999937, 4.999919, 4.999886, 4.999813] + [4.999446] * 6,
        [1e-05, 3.7e-05, 0.999856, 0.017575] + [1.7e-05] * 6,
    ])  # fmt: skip
    ipopt = DeterministicNMPC(p, rho=s.rho)
    fast = DeterministicNMPC(p, rho=s.rho, solver="fast")
    tr = fast.transcription
    guess = tr.guess_from_inputs(x, w, u0)
    a, b = ipopt.solve(x, w, guess=guess), fast.solve(x, w, guess=guess)
    assert b.stats.method == "sqp"
    par = tr.form.parameters(x, w[None, :], np.ones(1), np.zeros((1, 1)))
    cf = tr.form.condensed
    z0 = np.clip(np.append((u0 / p.u_scale).reshape(-1), 0.0), cf.lbz, cf.ubz)
    alone = tr.sqp.once(z0, par)
    assert alone is not None
    f_alone = _det_objective(fast, x, w, alone[0][:-1].reshape(p.horizon, p.nu) * p.u_scale)
    f_ipopt, f_fast = _det_objective(fast, x, w, a.u), _det_objective(fast, x, w, b.u)
    assert f_alone > f_ipopt * (1 + 1e-3)
    assert _rel(f_fast, f_ipopt) <= REL


def _solve_all(nmpc, problems):
    tr = nmpc.transcription
    return [nmpc.solve(x, w, guess=tr.guess_from_inputs(x, w, u0)).u for x, w, u0 in problems]


def test_deterministic_solves_do_not_depend_on_the_solves_before(setting):
    # The batch of a controller is split between processes by n_jobs: a solve that
    # depended on what its solver had solved before would make n_jobs change results.
    s, p = setting
    problems = _det_problems(p)
    opts = {"rho": s.rho, "penalty": s.deterministic_penalty, "solver": "fast"}
    forward = _solve_all(DeterministicNMPC(p, **opts), problems)
    backward = _solve_all(DeterministicNMPC(p, **opts), problems[::-1])[::-1]
    for a, b in zip(forward, backward, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not DeterministicNMPC(p, **opts).transcription.remembers


def test_forget_makes_a_hot_starting_qp_solver_start_afresh(setting):
    # qpOASES hot-starts from the previous call's working set; forget() rebuilds the SQP
    # (bounds included), after which it solves as a new solver does.
    s, p = setting
    problems = _det_problems(p)
    opts = {
        "rho": s.rho,
        "penalty": s.deterministic_penalty,
        "solver": "fast",
        "solver_options": {"sqp": {"qpsol": "qpoases", "qpsol_options": {"printLevel": "none"}}},
    }
    used = DeterministicNMPC(p, **opts)
    assert used.transcription.remembers
    _solve_all(used, problems[::-1])
    used.transcription.forget()
    again = _solve_all(used, problems)
    for a, b in zip(again, _solve_all(DeterministicNMPC(p, **opts), problems), strict=True):
        np.testing.assert_array_equal(a, b)


def test_forget_gives_the_stochastic_solves_of_a_new_solver():
    # qpOASES (the linear penalty's QP solver) hot-starts from the previous call: solved
    # after another problem, a problem comes out different in its last digits; after
    # forget() it comes out as from a new solver.
    s = cancer.experiment(preset="paper")
    p = s.problem
    opts = {"n_scenarios": 3, "rho": s.rho, "penalty": s.stochastic_penalty, "solver": "fast"}
    problems = []
    for x in STATES:
        sc = _scenarios(p, s, x)
        problems.append((x, sc, StochasticNMPC(p, **opts).solve(x, sc).guess.shifted(1)))

    def solve(nmpc, k):
        x, sc, guess = problems[k]
        return nmpc.solve(x, sc, guess=guess).u

    used = StochasticNMPC(p, **opts)
    assert used.transcription.remembers
    hot_differs = []
    for k in range(len(problems)):
        fresh = solve(StochasticNMPC(p, **opts), k)
        solve(used, (k + 1) % len(problems))
        hot_differs.append(not np.array_equal(solve(used, k), fresh))
        solve(used, (k + 1) % len(problems))
        used.forget()
        np.testing.assert_array_equal(solve(used, k), fresh)
    assert any(hot_differs)  # else this test would not show that forget() matters


def test_the_clustered_controller_forgets_on_reset():
    p = cancer_problem()
    ctrl = ClusteredMPC(p, sampler=GaussianSampler(p.w_nominal), n_samples=5, solver="fast")
    sto = ctrl.stochastic.transcription
    assert sto.sqp_options["qpsol"] == "qpoases" and sto.remembers
    assert ctrl.batch._local.transcription.sqp_options["qpsol"] == "daqp"
    before, batch_before = sto.sqp._sqp, ctrl.batch._local.transcription.sqp._sqp
    ctrl.reset(0)
    assert sto.sqp._sqp is not before  # a fresh qpOASES memory
    assert ctrl.batch._local.transcription.sqp._sqp is batch_before  # DAQP: nothing to forget


# --- the gate: a path that keeps being refused stops being tried ---------------------


def test_gate_calibrates_then_probes_ever_less_often_then_reopens():
    gate = FastGate(window=4, min_acceptance=0.5, probe_every=3, calibrate=2, probe_max=6)
    assert gate.attempts(5).all()  # calibrating: every solve tries
    gate.record(np.ones(2, bool), np.array([True, False]))
    assert gate.open  # one of two accepted: at the threshold
    gate.record(np.ones(1, bool), np.zeros(1, bool))
    assert not gate.open and gate.acceptance == pytest.approx(1 / 3)
    # Probing: a refused probe doubles the interval (3, then 6, at most 6), counted
    # across calls of any size, one probe per call at most.
    tried = []
    for n in (2, 1, 4, 3, 5, 2):
        mask = gate.attempts(n)
        assert mask.sum() <= 1
        gate.record(mask, np.zeros(n, bool))
        tried += mask.tolist()
    assert [i for i, t in enumerate(tried) if t] == [2, 8, 14]
    assert gate.probe_interval == 6
    # An accepted probe reopens it, and it calibrates again.
    while not gate.open:
        mask = gate.attempts(1)
        gate.record(mask, mask)
    assert gate.acceptance == 1.0 and gate.attempts(3).all() and gate.probe_interval == 3
    gate.reset()
    assert np.isnan(gate.acceptance) and gate.open


def test_a_calibrating_gate_follows_a_closed_prior():
    prior = FastGate(calibrate=2)
    gate = FastGate(prior=prior)
    assert gate.open
    prior.record(np.ones(2, bool), np.zeros(2, bool))
    assert not prior.open and not gate.open  # the batch refused: so does the scenario one
    gate.record(np.array([True]), np.array([True]))  # ... until its own probe pays
    assert gate.open


@pytest.mark.parametrize(
    "kwargs, word",
    [({"window": 0}, "window"), ({"min_acceptance": 1.5}, "min_acceptance"),
     ({"probe_every": -1}, "probe_every"), ({"calibrate": 30}, "calibrate=30"),
     ({"probe_max": 5}, "probe_max=5"), ({"prior": "batch"}, "prior")],
)  # fmt: skip
def test_gate_rejects_bad_settings(kwargs, word):
    with pytest.raises((ValueError, TypeError), match=word):
        FastGate(**kwargs)


def _always_refused(problem):
    """Options under which the SQP stops on its iteration limit: always refused."""
    return {"solver": "fast", "solver_options": {"sqp": {"max_iter": 1}}}


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_a_refused_sqp_stops_being_tried_and_ipopt_gives_the_same_result(model, request):
    p = request.getfixturevalue(model)
    ipopt = DeterministicNMPC(p)
    fast = DeterministicNMPC(p, **_always_refused(p))
    W = GaussianSampler(p.w_nominal, sigma=0.05).sample(np.random.default_rng(3), 30)
    refusals = []
    for w in W:
        b = fast.solve(_x0(model), w)
        refusals.append(b.stats.refusal)
        # Refused or skipped, IPOPT solves from the same guess: the plain solver's result.
        np.testing.assert_array_equal(b.u, ipopt.solve(_x0(model), w).u)
        assert b.success
    # Three refusals close the gate; the 20th solve after that probes, in vain.
    IL, SK = Refusal.ITERATION_LIMIT, Refusal.SKIPPED
    assert refusals == [IL] * 3 + [SK] * 19 + [IL] + [SK] * 7
    fast.forget()  # a new run calibrates afresh
    assert fast.solve(_x0(model), W[0]).stats.refusal is Refusal.ITERATION_LIMIT


def _x0(model):
    return X0 if model == "cancer" else tanks.X0


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_the_batch_gate_decides_in_sample_order_whatever_the_workers(model, request):
    p = request.getfixturevalue(model)
    W = GaussianSampler(p.w_nominal, sigma=0.05).sample(np.random.default_rng(4), 13)
    runs = {}
    for jobs in (1, 2):
        with BatchSolver(p, n_jobs=jobs, **_always_refused(p)) as b:
            runs[jobs] = [b.solve(_x0(model), W) for _ in range(4)]
    for (b1, s1), (b2, s2) in zip(runs[1], runs[2], strict=True):
        np.testing.assert_array_equal(b1.u, b2.u)
        assert s1.refusals == s2.refusals
        assert s1.n_fallback + s1.n_sqp_skipped == len(W)
    stats = [s for _, s in runs[1]]
    # A batch is planned as a whole: the first calibrates (13 refusals close the gate),
    # the 20th solve after it probes (in the third batch), the next probe is 40 later.
    assert [s.refusals for s in stats] == [
        {"ITERATION_LIMIT": 13},
        {"SKIPPED": 13},
        {"ITERATION_LIMIT": 1, "SKIPPED": 12},
        {"SKIPPED": 13},
    ]
    assert stats[2].n_fallback == 1 and stats[2].n_sqp_skipped == 12


@pytest.mark.parametrize("model", ["cancer", "tanks"])
def test_the_scenario_problem_follows_the_batch_that_was_refused(model, request):
    # The batch's N_n refusals of the first update close its gate; the scenario solve of
    # that update then goes to IPOPT straight away instead of calibrating on its own.
    p = request.getfixturevalue(model)
    ctrl = ClusteredMPC(p, sampler=GaussianSampler(p.w_nominal, sigma=0.05), n_samples=4,
                        buffer_batches=1, n_clusters=2, **_always_refused(p))  # fmt: skip
    ctrl.reset(0)
    plan = ctrl.plan(_x0(model), 0.0)
    assert plan.report.batch_fallbacks == 4 and plan.report.batch_sqp_skipped == 0
    assert plan.report.sqp_skipped == 1 and plan.report.fallback == 0
    ctrl.reset(0)  # a new run calibrates afresh, batch first
    assert ctrl.plan(_x0(model), 0.0).report.batch_fallbacks == 4


def test_a_closed_gate_keeps_probing_batches_longer_than_its_interval():
    # An exact match of the probe tick could be skipped over by a long batch, and the
    # gate would never probe again.
    gate = FastGate()
    probes = []
    for _ in range(12):
        mask = gate.attempts(60)
        probes.append(int(mask.sum()))
        gate.record(mask, np.zeros(60, bool))
    # intervals 20, 40, 80, 160, 320 solves: probes in batches 2, 3, 4, 7 and 12
    assert probes == [60, 1, 1, 1, 0, 0, 1, 0, 0, 0, 0, 1]
    for _ in range(6):  # the next probe, within 320 solves, is accepted: it reopens
        mask = gate.attempts(60)
        gate.record(mask, mask)
    assert gate.open


# --- the Hessian of the scenario problems' SQP (hessian="auto") ----------------------


def _closed_loop_scenarios(model, n):
    """``n`` scenario problems of a nominal closed loop of ``model``, with warm starts
    as the controller makes them (the previous scenario solution shifted)."""
    s = load_experiment(model)
    p = s.problem
    plant = Plant(p, s.plant_parameters(0, 0))
    sampler, rng = s.sampler, np.random.default_rng(3)
    nominal = DeterministicNMPC(p, rho=s.rho, penalty=s.deterministic_penalty)
    buffer = FIFOBuffer(s.buffer_batches)
    x, out = s.initial_state(0, 0), []
    for _ in range(n):
        batch, _ = BatchSolver(p, rho=s.rho, penalty=s.deterministic_penalty).solve(
            x, sampler.sample(rng, 8)
        )
        buffer.push(batch)
        scenarios = SupervisedClustering(3, random_state=0).fit(buffer.data()).scenarios_
        out.append((x.copy(), scenarios))
        x = plant.run(x, np.clip(nominal.solve(x).u[: s.apply_steps], p.u_lb, p.u_ub))[-1]
    return s, out


@pytest.mark.parametrize(
    ("model", "chosen"),
    [("cartpole", "exact"), ("bioreactor", "exact"), ("cancer", "limited-memory"),
     ("tanks", "limited-memory")],
)  # fmt: skip
def test_the_scenario_sqp_chooses_its_hessian_by_counted_work(model, chosen):
    from snmpc._solvers import HESSIAN_CALIBRATION

    s, problems = _closed_loop_scenarios(model, HESSIAN_CALIBRATION + 3)
    p = s.problem
    opts = {"n_scenarios": 3, "rho": s.rho, "penalty": s.stochastic_penalty}
    auto = StochasticNMPC(p, solver="fast", **opts)
    lbfgs = StochasticNMPC(
        p, solver="fast", solver_options={"sqp": {"hessian_approximation": "limited-memory"}},
        **opts,
    )  # fmt: skip
    ipopt = StochasticNMPC(p, **opts)
    sqp = auto.transcription.sqp
    assert sqp.hessian is None and lbfgs.transcription.sqp.hessian == "limited-memory"
    a, b = warm_chain(auto, problems), warm_chain(lbfgs, problems)
    assert sqp.hessian == chosen
    k = HESSIAN_CALIBRATION
    for x, y in zip(a[:k], b[:k], strict=True):  # while choosing: the limited-memory results
        np.testing.assert_array_equal(x.u, y.u)
    if chosen == "limited-memory":
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x.u, y.u)
    tr, guess = ipopt.transcription, None
    for (x, sc), sol in zip(problems, a, strict=True):
        ref = ipopt.solve(x, sc, guess=guess)
        guess = sol.guess.shifted(1)
        M = ipopt.margins(sc)
        f = tr.objective(x, sc.w, weights=sc.weights, margins=M, u=sol.u)
        f_ref = tr.objective(x, sc.w, weights=sc.weights, margins=M, u=ref.u)
        assert f <= f_ref + 1e-6 * abs(f_ref) or sol.stats.method == "ipopt-fallback"
    # forget() chooses again: a run after it equals a new solver's
    auto.forget()
    assert sqp.hessian is None
    fresh = StochasticNMPC(p, solver="fast", **opts)
    for x, y in zip(warm_chain(auto, problems), warm_chain(fresh, problems),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(x.u, y.u)


def test_the_hessian_choice_is_checked_and_left_to_a_user_who_sets_it():
    from snmpc._solvers import CondensedSQP

    with pytest.raises(ValueError, match="hessian must be 'auto' or 'limited-memory'"):
        CondensedSQP(hessian="newton")
    s = tanks.experiment()
    own = StochasticNMPC(
        s.problem, n_scenarios=3, rho=s.rho, penalty="linear", solver="fast",
        solver_options={"sqp": {"hessian_approximation": "exact"}},
    )  # fmt: skip
    assert own.transcription.sqp.hessian == "exact"  # no choosing: as the user set it
    assert own.transcription.sqp._current.calls.exact is None
