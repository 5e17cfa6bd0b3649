"""The compiled condensed SQP (snmpc._jit): the same results bit for bit, and its cache."""

from __future__ import annotations

import numpy as np
import pytest

from snmpc import GaussianSampler, _jit
from snmpc.examples import cancer
from snmpc.examples.cancer import X0
from snmpc.nmpc import DeterministicNMPC, StochasticNMPC

STATES = [X0, np.array([0.8, 0.12, 0.6, 1.1]), np.array([0.3, 0.06, 0.2, 1.4])]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(_jit.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.delenv(_jit.JIT_ENV, raising=False)
    return tmp_path / "cache"


def _solves(nmpc, p):
    W = GaussianSampler(p.w_nominal).sample(np.random.default_rng(3), 3)
    plan = DeterministicNMPC(p, rho=1e3).solve(X0).guess.shifted(5).u
    tr = nmpc.transcription
    return [nmpc.solve(x, w, guess=tr.guess_from_inputs(x, w, plan)).u for x in STATES for w in W]


def test_compiled_solver_gives_the_inputs_of_the_uncompiled_one_bit_for_bit(
    cache, monkeypatch, tmp_path
):
    s = cancer.experiment(preset="paper")
    p = s.problem
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    compiled = DeterministicNMPC(p, rho=s.rho, solver="fast")
    assert list(work.iterdir()) == []  # no generated source left in the working folder
    monkeypatch.setenv(_jit.JIT_ENV, "0")
    plain = DeterministicNMPC(p, rho=s.rho, solver="fast")
    monkeypatch.delenv(_jit.JIT_ENV)
    # with a C compiler the cache holds the compiled solver; without, nothing
    assert len(list(cache.glob("sqp-*.casadi"))) == (1 if _jit.enabled() else 0)
    for a, b in zip(_solves(compiled, p), _solves(plain, p), strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_second_build_loads_the_cache_and_a_damaged_entry_is_rebuilt(cache):
    s = cancer.experiment(preset="literal")
    p = s.problem
    first = DeterministicNMPC(p, rho=s.rho, solver="fast")
    entries = list(cache.glob("sqp-*.casadi"))
    if not _jit.enabled():  # no C compiler here: the uncompiled path, and no cache
        assert entries == []
        return
    assert len(entries) == 1
    stamp = entries[0].stat().st_mtime_ns
    second = DeterministicNMPC(p, rho=s.rho, solver="fast")
    assert entries[0].stat().st_mtime_ns == stamp  # loaded, not compiled again
    np.testing.assert_array_equal(_solves(first, p)[0], _solves(second, p)[0])
    entries[0].write_bytes(b"not a solver")
    third = DeterministicNMPC(p, rho=s.rho, solver="fast")
    assert entries[0].stat().st_size > 1000
    np.testing.assert_array_equal(_solves(first, p)[0], _solves(third, p)[0])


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
