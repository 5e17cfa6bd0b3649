"""The two collaborators of the condensed SQP, alone: the Hessian choice and the compiled copy.

``tests/test_fast.py`` and ``tests/test_jit.py`` check them through the solver on the
models; here each rule is checked on counts and cache states chosen to sit on either side
of it.
"""

from __future__ import annotations

import casadi as ca
import pytest

from snmpc import _jit
from snmpc._compiled import CompiledCopy
from snmpc._hessian import HESSIAN_CALIBRATION, HESSIAN_MARGIN, HessianChoice
from snmpc.nmpc import CondensedSQP

# Instructions per iteration: limited-memory 10, exact 30 (an exact iteration costs 3).
WORK = (10, 30)


def _exact(n, calls):
    """An exact-Hessian solve of ``n`` iterations (``None``: refused), counted in ``calls``."""

    def solve():
        calls.append(n)
        return n

    return solve


def test_a_choice_that_does_not_count_keeps_its_own_hessian_and_takes_no_trial():
    for own in ("limited-memory", "exact"):
        choice = HessianChoice(own)
        assert choice.hessian == own
        choice.reset()
        assert choice.hessian == own
        with pytest.raises(RuntimeError, match="takes no trials"):
            choice.trial(5, _exact(1, []))


def test_the_exact_hessian_is_chosen_when_its_counted_work_is_below_the_margin():
    # the limited-memory SQP: 60 iterations (600); the exact one: 10 (300), just at the
    # margin -- chosen; 11 (330) -- not
    assert HESSIAN_MARGIN == 2.0  # the counts below sit on either side of it
    for n, chosen in ((10, True), (11, False)):
        choice, calls = HessianChoice(work=WORK, max_iter=100), []
        assert choice.hessian is None
        verdicts = [choice.trial(60, _exact(n, calls)) for _ in range(HESSIAN_CALIBRATION)]
        assert verdicts[:-1] == [None] * (HESSIAN_CALIBRATION - 1)  # undecided till the last
        assert verdicts[-1] is chosen
        assert choice.hessian == ("exact" if chosen else "limited-memory")
        assert calls == [n] * HESSIAN_CALIBRATION


def test_a_trial_the_exact_hessian_cannot_win_or_is_refused_on_decides_at_once():
    # 5 limited-memory iterations (50) are less than the margin times one exact (60):
    # the exact SQP is not even solved
    choice, calls = HessianChoice(work=WORK, max_iter=100), []
    assert choice.trial(5, _exact(1, calls)) is None
    assert choice.hessian == "limited-memory" and calls == []
    # a refused exact trial, after an undecided one
    choice = HessianChoice(work=WORK, max_iter=100)
    assert choice.trial(60, _exact(10, calls)) is None and choice.hessian is None
    assert choice.trial(60, _exact(None, calls)) is None
    assert choice.hessian == "limited-memory" and calls == [10, None]


def test_a_refused_limited_memory_trial_counts_its_iteration_limit():
    # refused: counted as max_iter = 100 iterations (1000), so an exact SQP of 16
    # iterations (480, times the margin 960) wins; with 17 (1020) it would not
    for n, chosen in ((16, True), (17, False)):
        choice = HessianChoice(work=WORK, max_iter=100)
        verdicts = [choice.trial(None, _exact(n, [])) for _ in range(HESSIAN_CALIBRATION)]
        assert verdicts[-1] is chosen


def test_reset_makes_a_counting_choice_undecided_again():
    choice = HessianChoice(work=WORK, max_iter=100)
    for _ in range(HESSIAN_CALIBRATION):
        choice.trial(60, _exact(10, []))
    assert choice.hessian == "exact"
    choice.reset()
    assert choice.hessian is None
    # the earlier trials are forgotten: a full calibration again
    assert choice.trial(60, _exact(11, [])) is None and choice.hessian is None


def _nlp():
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    return {"x": x, "p": p, "f": (x[0] - p) ** 2 + ca.exp(x[1]) * x[0] ** 2, "g": x[0] + x[1]}


def _sqp(nlp, **options):
    quiet = {"print_header": False, "print_iteration": False, "print_status": False}
    return ca.nlpsol("s", "sqpmethod", nlp, {"qpsol": "qrqp", **quiet, **options})


def test_the_counted_choice_counts_the_instructions_of_an_iteration():
    nlp = _nlp()
    lbfgs, exact = _sqp(nlp, hessian_approximation="limited-memory"), _sqp(nlp)
    choice = HessianChoice.counted(lbfgs, exact, max_iter=7)
    per_lbfgs = sum(
        lbfgs.get_function(k).n_instructions() for k in ("nlp_fg", "nlp_grad", "nlp_jac_fg")
    )
    assert choice.work == (per_lbfgs, per_lbfgs + exact.get_function("nlp_hess_l").n_instructions())
    assert choice.work[0] > 0 and choice.work[1] > choice.work[0]
    assert choice.hessian is None and choice.max_iter == 7


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(_jit.CACHE_ENV, str(tmp_path))
    monkeypatch.setenv(_jit.JIT_ENV, "1")
    monkeypatch.setattr(_jit, "enabled", lambda: True)
    return tmp_path


def _copy(nlp, enabled=True):
    return CompiledCopy(nlp, {}, label="problem 'test'", enabled=enabled)


def test_a_disabled_copy_is_never_asked_for(cache, monkeypatch):
    monkeypatch.setattr(_jit, "request", lambda *a, **k: pytest.fail("asked"))
    nlp = _nlp()
    copy = _copy(nlp, enabled=False)
    assert not copy.unasked and not copy.prepare(_sqp(nlp))
    assert copy.request(_sqp(nlp)) is None
    assert not copy.compiled and copy.job is None and copy.reload() is None


def test_a_cached_copy_is_asked_for_at_the_build_and_taken_at_once(cache, monkeypatch):
    nlp = _nlp()
    plain = _sqp(nlp)
    copy = _copy(nlp)
    assert copy.unasked and not copy.prepare(plain)  # not cached: asked at a success
    # cached (here: the plain solver saved in its entry)
    path = _jit.entry(plain)
    plain.save(str(path))
    asked = []
    request = _jit.request
    monkeypatch.setattr(_jit, "request", lambda *a, **k: asked.append(a[0]) or request(*a, **k))
    copy = _copy(nlp)
    assert copy.prepare(plain)
    got = copy.request(plain)
    assert isinstance(got, ca.Function) and copy.compiled and copy.path == path
    assert asked == [path] and not copy.unasked
    assert copy.request(plain) is None and asked == [path]  # asked once only
    again = copy.reload()
    assert isinstance(again, ca.Function) and again is not got


def test_a_compile_under_way_is_adopted_when_done_and_given_up_when_failed(cache, monkeypatch):
    nlp = _nlp()
    plain = _sqp(nlp)
    for ready in (True, False):
        job = _jit.Compile(cache / f"entry-{ready}.casadi", None, "test")
        monkeypatch.setattr(_jit, "request", lambda *a, job=job, **k: job)
        copy = _copy(nlp)
        assert copy.request(plain) is None and copy.job is job and not copy.compiled
        job.poll = lambda: None  # still compiling
        assert copy.poll() is None and copy.job is job
        if ready:
            job.poll = lambda: plain
            assert copy.poll() is plain
            assert copy.compiled and copy.path == job.path and copy.job is None
        else:
            job.done = True  # failed: poll gives nothing, from now on
            assert not copy.due
            assert copy.poll() is None and copy.job is None and not copy.compiled
        assert copy.poll() is None and copy.wait(0) is None  # nothing left to wait for


def test_the_sqp_reads_its_parts_and_needs_a_form_before_solving():
    sqp = CondensedSQP()
    assert sqp.options is None and sqp.function is None and not sqp.compile
    assert not sqp.compiled and sqp.hessian == "limited-memory" and not sqp.wait_compiled(0)
    sqp.forget()  # nothing set up: nothing to forget
    with pytest.raises(RuntimeError, match="setup"):
        sqp.once(None, None)
