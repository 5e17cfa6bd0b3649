"""The compiled condensed SQP and the compiled rollouts of a certificate (snmpc._jit):
compiled in the background, the same results bit for bit, and their cache, keyed per
problem."""

from __future__ import annotations

import os
import pickle
import re
import time

import casadi as ca
import numpy as np
import pytest

from snmpc import Certificate, GaussianSampler, _jit
from snmpc._calibration import Calibration
from snmpc.examples import cancer, tanks
from snmpc.examples.cancer import X0
from snmpc.nmpc import DeterministicNMPC, StochasticNMPC

STATES = [X0, np.array([0.8, 0.12, 0.6, 1.1]), np.array([0.3, 0.06, 0.2, 1.4])]
needs_gcc = pytest.mark.skipif(not _jit.enabled(), reason="no C compiler here")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(_jit.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    monkeypatch.setattr(_jit, "_warned", False)
    return tmp_path / "cache"


def _sqp(nmpc):
    return nmpc.transcription.backend.primary


def _job(nmpc):
    """The compile under way for ``nmpc``'s condensed SQP (``None`` when none is)."""
    return _sqp(nmpc)._current.copy.job


def _solves(nmpc, p, x0=X0, states=STATES):
    W = GaussianSampler(p.w_nominal).sample(np.random.default_rng(3), 3)
    plan = DeterministicNMPC(p, rho=1e3).solve(x0).guess.shifted(5).u
    tr = nmpc.transcription
    return [nmpc.solve(x, w, guess=tr.guess_from_inputs(x, w, plan)).u for x in states for w in W]


MODELS = {
    "cancer": lambda: (cancer.experiment(preset="paper"), X0, STATES),
    "tanks": lambda: (tanks.experiment(), tanks.X0, [tanks.X0, 0.8 * tanks.X0]),
}


def test_compiled_solver_gives_the_inputs_of_the_uncompiled_one_bit_for_bit(
    cache, monkeypatch, tmp_path
):
    s = cancer.experiment(preset="paper")
    p = s.problem
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv(_jit.JIT_ENV, "wait")  # compiled before the first solve
    gcc = _jit.enabled()
    compiled = DeterministicNMPC(p, rho=s.rho, solver="fast")
    assert _sqp(compiled).compiled == gcc
    assert list(work.iterdir()) == []  # no generated source left in the working folder
    monkeypatch.setenv(_jit.JIT_ENV, "0")
    plain = DeterministicNMPC(p, rho=s.rho, solver="fast")
    assert not _sqp(plain).compiled
    # with a C compiler the cache holds the compiled solver; without, nothing
    assert len(list(cache.glob("sqp-*.casadi"))) == (1 if gcc else 0)
    for a, b in zip(_solves(compiled, p), _solves(plain, p), strict=True):
        np.testing.assert_array_equal(a, b)


@needs_gcc
@pytest.mark.parametrize("model", sorted(MODELS))
def test_the_compile_runs_in_the_background_and_changes_no_result(cache, capfd, model):
    s, x0, states = MODELS[model]()
    p = s.problem
    nmpc = DeterministicNMPC(p, rho=s.rho, solver="fast")
    sqp = _sqp(nmpc)
    assert _job(nmpc) is None and not list(cache.glob("*"))  # asked at the first success
    assert nmpc.solve(x0).stats.method == "sqp"
    # the first solve did not wait for the compile: it runs, the solver is uncompiled
    assert not sqp.compiled and _job(nmpc) is not None
    assert _job(nmpc).process is not None  # this process started the compile
    err = capfd.readouterr().err
    assert err.count("compiling the fast solver") == 1 and "in the background" in err
    # a second controller of the same problem waits for that compile, starts no other
    twin = DeterministicNMPC(p, rho=s.rho, solver="fast")
    twin.solve(x0)
    assert _job(twin) is not None and _job(twin).process is None
    assert "compiling" not in capfd.readouterr().err
    before = _solves(nmpc, p, x0, states)  # uncompiled, while the compiler runs
    assert sqp.wait_compiled(timeout=600) and _sqp(twin).wait_compiled(timeout=60)
    after, other = _solves(nmpc, p, x0, states), _solves(twin, p, x0, states)
    for a, b, c in zip(before, after, other, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    entries = list(cache.glob("sqp-*"))
    assert sorted(e.name.split(".", 1)[1] for e in entries) == ["casadi", "casadi.seconds"]
    # another problem is another entry; its message estimates from this compile's time
    other = DeterministicNMPC(p, rho=2 * s.rho, solver="fast")
    _sqp(other).wait_compiled(timeout=0)  # asks for it without a solve
    assert re.search(r"in the background \(about \d+ s;", capfd.readouterr().err)
    _job(other).process.kill()  # not needed further
    _job(other).process.wait()


@needs_gcc
def test_a_second_build_loads_the_cache_and_a_damaged_entry_is_rebuilt(cache, monkeypatch):
    monkeypatch.setenv(_jit.JIT_ENV, "wait")
    s = cancer.experiment(preset="literal")
    p = s.problem
    first = DeterministicNMPC(p, rho=s.rho, solver="fast")
    entries = list(cache.glob("sqp-*.casadi"))
    assert len(entries) == 1
    stamp = entries[0].stat().st_mtime_ns
    monkeypatch.delenv(_jit.JIT_ENV)  # a cached entry is used at once in either mode
    second = DeterministicNMPC(p, rho=s.rho, solver="fast")
    assert _sqp(second).compiled
    assert entries[0].stat().st_mtime_ns == stamp  # loaded, not compiled again
    np.testing.assert_array_equal(_solves(first, p)[0], _solves(second, p)[0])
    entries[0].write_bytes(b"not a solver")
    monkeypatch.setenv(_jit.JIT_ENV, "wait")
    third = DeterministicNMPC(p, rho=s.rho, solver="fast")
    assert _sqp(third).compiled and entries[0].stat().st_size > 1000
    np.testing.assert_array_equal(_solves(first, p)[0], _solves(third, p)[0])


@needs_gcc
def test_a_failed_compile_is_recorded_once_and_the_solver_runs_uncompiled(cache, monkeypatch):
    monkeypatch.setattr(_jit, "FLAGS", ["-O1", "--no-such-gcc-flag"])
    s = tanks.experiment()
    nmpc = DeterministicNMPC(s.problem, rho=s.rho, solver="fast")
    assert nmpc.solve(tanks.X0).stats.method == "sqp"
    with pytest.warns(RuntimeWarning, match="compiling the fast solver failed"):
        assert not _sqp(nmpc).wait_compiled(timeout=120)
    assert _job(nmpc) is None
    (failed,) = cache.glob("sqp-*.failed")
    assert failed.read_text().strip()  # the reason
    assert not list(cache.glob("sqp-*.lock")) and not list(cache.glob("sqp-*.casadi"))
    # a later controller does not try again, and solves uncompiled
    monkeypatch.setattr(_jit, "_warned", False)
    again = DeterministicNMPC(s.problem, rho=s.rho, solver="fast")
    with pytest.warns(RuntimeWarning, match="failed before"):
        assert again.solve(tanks.X0).success
    assert _job(again) is None and not _sqp(again).compiled


@needs_gcc
def test_a_stale_lock_is_taken_over_and_a_vanished_compiler_is_noticed(cache, monkeypatch):
    s = tanks.experiment()
    monkeypatch.setenv(_jit.JIT_ENV, "0")
    plain = DeterministicNMPC(s.problem, rho=s.rho, solver="fast")
    path = _jit.entry(_sqp(plain).function)
    lock = path.with_name(path.name + ".lock")
    cache.mkdir(parents=True)
    # a lock another process holds now: wait for its entry, uncompiled meanwhile
    lock.write_bytes(b"")
    monkeypatch.delenv(_jit.JIT_ENV)
    waiter = DeterministicNMPC(s.problem, rho=s.rho, solver="fast")
    waiter.solve(tanks.X0)
    job = _job(waiter)
    assert job is not None and job.process is None and job.wait(timeout=0.3) is None
    lock.unlink()  # that process ended without an entry (killed)
    with pytest.warns(RuntimeWarning, match="stopped without a result"):
        assert not _sqp(waiter).wait_compiled(timeout=5)
    # a lock left by a compile killed long ago is taken over
    lock.write_bytes(b"")
    old = time.time() - 2 * _jit.STALE_LOCK_S
    os.utime(lock, (old, old))
    monkeypatch.setenv(_jit.JIT_ENV, "wait")
    taker = DeterministicNMPC(s.problem, rho=s.rho, solver="fast")
    assert _sqp(taker).compiled and not lock.exists()


@needs_gcc
@pytest.mark.parametrize("model", sorted(MODELS))
def test_a_problem_on_which_the_sqp_is_refused_is_not_compiled(cache, model):
    s, x0, _ = MODELS[model]()
    # one SQP iteration: every result is refused at its iteration limit
    nmpc = DeterministicNMPC(
        s.problem, rho=s.rho, solver="fast", solver_options={"sqp": {"max_iter": 1}}
    )
    for _ in range(3):
        sol = nmpc.solve(x0)
        assert sol.success and sol.stats.method == "ipopt-fallback"
    assert _job(nmpc) is None and not list(cache.glob("*"))


def test_only_deterministic_daqp_problems_are_compiled_and_the_switch_is_honoured(
    cache, monkeypatch
):
    p = cancer.experiment(preset="literal").problem
    assert DeterministicNMPC(p, solver="fast").transcription._compile
    assert not DeterministicNMPC(p, solver="ipopt").transcription._compile
    assert not StochasticNMPC(p, n_scenarios=3, solver="fast").transcription._compile
    own = DeterministicNMPC(p, solver="fast", solver_options={"sqp": {"jit": False}})
    assert not own.transcription._compile
    before = set(cache.glob("*"))
    monkeypatch.setenv(_jit.JIT_ENV, "0")
    assert not _jit.enabled()
    DeterministicNMPC(p, rho=7.0, solver="fast")  # a new problem, not in the cache
    assert set(cache.glob("*")) == before  # switched off: nothing compiled or stored


# ------------------------------------------------------------- rollouts of a certificate

ROLLOUT_STUDIES = {
    "cancer": lambda: cancer.experiment(preset="paper"),
    "tanks": lambda: tanks.experiment(),
}


@pytest.fixture(params=sorted(ROLLOUT_STUDIES))
def study(request):
    return ROLLOUT_STUDIES[request.param]()


def _cases(study, n: int, seed: int = 0):
    """States near the initial one, plans near the inputs' upper bounds, and draws of
    the belief: rollouts that violate on some draws and not on others."""
    p = study.problem
    rng = np.random.default_rng(seed)
    x0 = np.asarray(study.x0, dtype=float)
    cases = []
    for scale in (1.0, 0.7, 1.3):
        u = p.u_ub - 0.2 * (p.u_ub - p.u_lb) * rng.uniform(size=(p.horizon, p.nu))
        cases.append((scale * x0, u, study.sampler.sample(rng, n)))
    return cases


def _peaks(cert, cases):
    return [cert.peaks(x, u, W) for x, u, W in cases]


@needs_gcc
def test_compiled_rollouts_give_the_peaks_of_the_uncompiled_ones_bit_for_bit(cache, capfd, study):
    p = study.problem
    cert = Certificate(p, study.sampler, n_samples=300)
    # nothing is compiled at the construction: asked for at the first use
    assert not cert.compiled and cert._copy.job is None and not cache.exists()
    cases = _cases(study, 300)
    before = _peaks(cert, cases)
    assert not cert.compiled and cert._copy.job is not None  # compiling, uncompiled meanwhile
    err = capfd.readouterr().err
    assert err.count("compiling the rollouts of problem") == 1 and "background" in err
    plain = cert._all
    assert cert.wait_compiled(timeout=600) and cert._all is not plain  # swapped in
    after = _peaks(cert, cases)
    # the rollouts tell violating draws from the others, and tell them the same after
    counts = [cert.count(peaks) for peaks in before]
    assert any(0 < k < 300 for k in counts), counts
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)
    assert [cert.count(peaks) for peaks in after] == counts
    (entry,) = cache.glob("fn-*.casadi")
    stamp = entry.stat().st_mtime_ns
    # another certificate of the problem, of another size, loads the entry at once
    other = Certificate(p, study.sampler, n_samples=50)
    assert other.compiled and entry.stat().st_mtime_ns == stamp
    assert "compiling" not in capfd.readouterr().err
    x, u, W = cases[0]
    np.testing.assert_array_equal(other.peaks(x, u, W[:50]), before[0][:50])
    # a changed problem is another entry
    shorter = Certificate(p.with_horizon(p.horizon - 1), study.sampler)
    assert not shorter.wait_compiled(timeout=0)  # asks for it without a rollout
    assert "compiling the rollouts" in capfd.readouterr().err
    shorter._copy.job.process.kill()  # not needed further
    shorter._copy.job.process.wait()


@needs_gcc
def test_a_calibration_rolls_out_compiled_with_the_same_figures(cache, monkeypatch, study):
    monkeypatch.setenv(_jit.JIT_ENV, "wait")  # compiled before the first rollout
    compiled = Calibration(study.problem, study.sampler, eps=0.1, n_rollouts=400)
    assert compiled.rollouts.compiled
    monkeypatch.setenv(_jit.JIT_ENV, "0")
    plain = Calibration(study.problem, study.sampler, eps=0.1, n_rollouts=400)
    assert not plain.rollouts.wait_compiled(timeout=0)
    for x, u, _ in _cases(study, 1, seed=4):
        a = compiled.spread(x, u, np.random.default_rng(5))
        b = plain.spread(x, u, np.random.default_rng(5))
        assert np.all(np.isfinite(a)) and np.all(a > 0)  # the draws spread the peaks
        np.testing.assert_array_equal(a, b)


@needs_gcc
def test_a_pickled_certificate_rolls_out_uncompiled_until_it_has_its_own_copy(cache, monkeypatch):
    s = tanks.experiment()
    monkeypatch.setenv(_jit.JIT_ENV, "wait")
    cert = Certificate(s.problem, s.sampler, n_samples=200)
    assert cert.compiled
    monkeypatch.delenv(_jit.JIT_ENV)
    copy = pickle.loads(pickle.dumps(cert))
    assert not copy.compiled and copy._copy.job is None  # nothing of the compile travels
    x, u, W = _cases(s, 200)[0]
    np.testing.assert_array_equal(copy.peaks(x, u, W), cert.peaks(x, u, W))
    assert copy.compiled  # its first use found the entry in the cache


@needs_gcc
def test_a_failed_compile_leaves_the_rollouts_uncompiled_with_the_same_peaks(cache, monkeypatch):
    monkeypatch.setattr(_jit, "FLAGS", ["-O1", "--no-such-gcc-flag"])
    s = cancer.experiment(preset="paper")
    cert = Certificate(s.problem, s.sampler, n_samples=100)
    cases = _cases(s, 100)
    before = _peaks(cert, cases)
    with pytest.warns(RuntimeWarning, match="compiling the rollouts failed"):
        assert not cert.wait_compiled(timeout=300)
    (failed,) = cache.glob("fn-*.failed")
    assert failed.read_text().strip()
    for a, b in zip(before, _peaks(cert, cases), strict=True):
        np.testing.assert_array_equal(a, b)
    reason = failed.read_text().strip()
    assert _jit.contents()["failed"] == {failed.name.removesuffix(".failed"): reason}
    # a later certificate of the problem does not try again
    monkeypatch.setattr(_jit, "_warned", False)
    with pytest.warns(RuntimeWarning, match="rollouts of problem 'cancer' failed before"):
        again = Certificate(s.problem, s.sampler, n_samples=100)
        again.peaks(*cases[0])
    assert not again.compiled and again._copy.job is None


@pytest.mark.parametrize("name", sorted(ROLLOUT_STUDIES))
def test_switched_off_nothing_is_compiled_and_the_peaks_are_the_same(cache, monkeypatch, name):
    s = ROLLOUT_STUDIES[name]()
    off = Certificate(s.problem, s.sampler, n_samples=100, compile=False)
    monkeypatch.setenv(_jit.JIT_ENV, "0")
    env_off = Certificate(s.problem, s.sampler, n_samples=100)
    for x, u, W in _cases(s, 100):
        np.testing.assert_array_equal(off.peaks(x, u, W), env_off.peaks(x, u, W))
    assert not off.wait_compiled(0) and not env_off.wait_compiled(0)
    assert not cache.exists()  # nothing compiled or stored
    with pytest.raises(TypeError, match="compile must be True or False, got 'yes'"):
        Certificate(s.problem, s.sampler, compile="yes")


def test_the_cache_takes_plain_functions_of_sx_only_as_an_entry_of_their_own_kind(cache):
    x = ca.SX.sym("x")
    f = ca.Function("f", [x], [ca.sin(x)])
    assert _jit.entry(f, "fn").name.startswith("fn-")
    assert _jit.entry(f).name.startswith("sqp-")
    assert _jit.entry(f, "fn").stem[3:] == _jit.entry(f).stem[4:]  # one key, two kinds
    with pytest.raises(ValueError, match="kind must be one of .*got 'lib'"):
        _jit.entry(f, "lib")
    m = ca.MX.sym("m")
    g = ca.Function("g", [m], [ca.sin(m)])
    with pytest.raises(TypeError, match="only Functions of SX are compiled, got a MXFunction"):
        _jit.request(_jit.entry(g, "fn"), g)
    # the cache's listing and clearing cover both kinds
    cache.mkdir(parents=True)
    (cache / "fn-a.casadi").write_bytes(b"x" * 10)
    (cache / "sqp-b.casadi").write_bytes(b"x" * 20)
    (cache / "fn-c.casadi.failed").write_text("RuntimeError: no compiler\n")
    c = _jit.contents()
    assert (c["solvers"], c["functions"], c["bytes"]) == (1, 1, 30)
    assert c["failed"] == {"fn-c.casadi": "RuntimeError: no compiler"}
    assert _jit.clear() == 3 and list(cache.iterdir()) == []
