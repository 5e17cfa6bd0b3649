"""A chance-constraint certificate of a plan, at every update, for any model.

After a controller has chosen its input sequence ``U``, :class:`Certificate` draws
``N_v`` fresh parameter vectors from the controller's sampler (a generator of its own:
the controller's samples do not change) and rolls ``U`` out from the measured state for
each of them (rollouts, no solves; one vectorized CasADi call). The plan violates the
constraints in a sample when some component exceeds the tolerance somewhere on the
horizon. With ``k`` violating samples of ``N_v``:

* ``eps_hat = k / N_v``, the empirical probability that the plan violates;
* ``eps_upper``, the exact one-sided Clopper-Pearson bound: with probability at least
  ``1 - beta`` over the draw, the true probability is below it. It is the ``1 - beta``
  quantile of ``Beta(k + 1, N_v - k)``.

How many samples. With no violating sample the bound is ``1 - beta^(1/N_v)``, so
certifying a level ``eps`` with zero violations needs
``N_v >= ln(1/beta) / ln(1/(1 - eps))``: 29 samples for ``eps = 0.1`` and
``beta = 0.05``, 59 for ``eps = 0.05``, 459 for ``eps = 0.01`` (``beta = 0.01``).
A few violations need more: the bound is then
the ``1 - beta`` quantile above.

The certificate is of the *prediction*: it says how the plan fares on the model with the
controller's uncertainty about the parameters (and the disturbances' law, below), not on
the true plant (which a campaign measures).

Known signals and disturbances. On a problem with known signals the rollouts of an
update at time ``t`` read them as the controller's prediction does: the period from
``t + k tau`` holds the signals' values at its start, and the constraints of the state
it reaches read them at ``t + (k + 1) tau``; :meth:`Certificate.check` takes ``t`` (or
the values over the horizon) for that, the same for every draw. On a problem with
disturbances each draw is a parameter vector *and* a disturbance sequence over the
horizon (``Problem.disturbance_sequences``: a value per period, or one held over the
horizon with ``disturbance_every="run"``), drawn by default from the problem's own
``disturbance_sampler``, the law the plant draws from: the plan is judged against the
disturbances it will meet, whatever the controller was told of them.

The rollouts run on CasADi's SX virtual machine until a compiled copy of them is at
hand (``snmpc._jit``: compiled in a background process at the first use, cached on disk
per problem), then on that copy, which computes the same bits: when it arrives changes
how fast a certificate (or a calibrated update, which rolls out many) is, never its
figures.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from ._compiled import CompiledCopy
from ._problem import Problem
from ._sampling import as_sampler, parameter_sampler
from ._validation import check_open_unit, check_positive_int, check_positive_real, check_real

__all__ = ["Certificate", "certificate_rng", "clopper_pearson_upper", "samples_to_certify"]


def clopper_pearson_upper(k: int, n: int, confidence: float) -> float:
    """The one-sided upper bound of a probability from ``k`` events in ``n`` trials.

    Parameters
    ----------
    k : int
        Events.
    n : int
        Trials, >= 1.
    confidence : float
        ``1 - beta``: ``P(p <= bound) >= confidence`` whatever ``p``.

    Returns
    -------
    float
        The ``confidence`` quantile of ``Beta(k + 1, n - k)``; 1 when ``k = n``.
    """
    if k >= n:
        return 1.0
    from scipy.stats import beta

    return float(beta.ppf(confidence, k + 1, n - k))


def samples_to_certify(eps: float, beta: float) -> int:
    """The fewest samples that certify ``eps`` at confidence ``1 - beta`` with none violating.

    Parameters
    ----------
    eps : float
        The probability level to certify, in (0, 1).
    beta : float
        One minus the confidence, in (0, 1).

    Returns
    -------
    int
        ``ceil(ln(1/beta) / ln(1/(1 - eps)))``.
    """
    eps, beta = check_open_unit("eps", eps), check_open_unit("beta", beta)
    # less a hair: a ratio that is an integer up to round-off needs no extra sample
    return int(np.ceil(np.log(1.0 / beta) / np.log(1.0 / (1.0 - eps)) - 1e-9))


class Certificate:
    """The certificate of a plan: its violation probability on sampled models, with a bound.

    Parameters
    ----------
    problem : Problem
        The controller's problem (its predictor and constraints).
    sampler : Sampler or callable
        What the controller believes about ``w``; drawn from a generator of its own.
    n_samples : int, default 100
        ``N_v``, the fresh samples of each update (see the module docstring for how many
        a level needs).
    beta : float, default 0.05
        One minus the confidence of the bound.
    tol : float, default 1e-4
        A constraint value above it counts as a violation.
    eps : float, default 0.1
        The level a plan is *certified* at when ``eps_upper <= eps`` (``eps_g``).
    compile : bool, default True
        Whether to roll out with a compiled copy once there is one (see the module
        docstring; without a C compiler or with ``SNMPC_JIT=0`` nothing is compiled).
        The figures are the same either way.
    disturbance_sampler : Sampler, callable or "nominal", optional
        For a problem with disturbances, the law each draw's disturbance sequence comes
        from: ``None`` for the problem's own ``disturbance_sampler`` (the plant's law),
        a :class:`Sampler` or ``fn(rng, n)`` of ``n_disturbances``-vectors (a belief of
        one's own), or ``"nominal"`` for the nominal values held over the horizon (what
        a controller not told them predicts with). Refused for a problem without
        disturbances.

    Raises
    ------
    TypeError, ValueError
        If a setting is refused (the message names it).
    """

    def __init__(
        self,
        problem: Problem,
        sampler: Any,
        *,
        n_samples: int = 100,
        beta: float = 0.05,
        tol: float = 1e-4,
        eps: float = 0.1,
        compile: bool = True,
        disturbance_sampler: Any = None,
    ) -> None:
        if not isinstance(compile, bool):
            raise TypeError(f"compile must be True or False, got {compile!r}")
        self.problem = problem
        self.sampler = parameter_sampler(sampler, problem, "sampler")
        #: The law of the draws' disturbance sequences (``None``: none, or the nominal
        #: values).
        self.disturbance_sampler = _disturbance_law(problem, disturbance_sampler)
        self.n_samples = check_positive_int("n_samples", n_samples)
        self.beta = check_open_unit("beta", beta)
        self.tol = check_positive_real("tol", tol)
        self.eps = check_open_unit("eps", eps)
        p = problem
        N, ns, nd = p.horizon, p.n_signals, p.n_disturbances
        x0 = ca.SX.sym("x0", p.nx)
        U = ca.SX.sym("U", p.nu, N)
        # a draw: its parameters, then its disturbance sequence (period by period)
        w = ca.SX.sym("w", p.nw + nd * N)
        P = ca.SX.sym("P", ns, N + 1)  # the signals at t .. t + N tau, the same for all

        def at(k: int) -> ca.SX:  # what the model functions take at time index k
            if not ns and not nd:
                return w
            d = w[p.nw + min(k, N - 1) * nd : p.nw + (min(k, N - 1) + 1) * nd]
            return p.stage_parameters(w[: p.nw], P[:, k], d if nd else None)

        x, steps = x0, []
        for k in range(N):
            x = p.step(x, U[:, k], at(k))
            steps.append(p.constraints(x, U[:, k], at(k + 1)))
        # every step's values, reduced in numpy: a running fmax would drop a NaN (a model
        # that blows up on a sample), which must count against the plan
        C = ca.horzcat(*steps) if p.nc else ca.SX(0, N)
        # without signals the function (and its compiled copy's cache entry) is the
        # rollout of the parameters alone
        self._one = ca.Function("g_all", [x0, U, w, P] if ns else [x0, U, w], [C])
        self._all = self._mapped(self._one)
        self._compile = compile and p.nc > 0
        self._copy = self._new_copy()
        if self._copy.prepare(self._one):  # cached, or SNMPC_JIT=wait: before the first use
            self._adopt(self._copy.request(self._one))

    def _mapped(self, one: ca.Function) -> ca.Function:
        """``one`` (a rollout on one draw) on ``n_samples`` draws, in one call: the state,
        the plan and the signals are the same for every draw."""
        return one.map(self.n_samples, [True, True, False] + [True] * (one.n_in() - 3), [False])

    def _new_copy(self) -> CompiledCopy:
        """The compiled copy of the rollouts, not asked for yet."""
        label = f"problem {self.problem.name!r}"
        return CompiledCopy(self._one, {}, label=label, enabled=self._compile, what="the rollouts")

    def _adopt(self, compiled: ca.Function | None) -> None:
        """Roll out with the compiled copy from now on (it gives the same bits)."""
        if compiled is not None:
            self._all = self._mapped(compiled)

    def _refresh(self) -> None:
        """Ask for the compiled copy at the first use; swap it in when it is ready."""
        self._adopt(self._copy.arrived(self._one))

    @property
    def compiled(self) -> bool:
        """Whether the rollouts run on the compiled copy."""
        return self._copy.compiled

    def wait_compiled(self, timeout: float | None = None) -> bool:
        """Wait for the compiled rollouts (asked for now if they were not) and use them.

        Parameters
        ----------
        timeout : float, optional
            The longest wait, in seconds; ``None`` waits for the compile to end.

        Returns
        -------
        bool
            Whether the rollouts now run compiled (:attr:`compiled`).
        """
        self._adopt(self._copy.awaited(self._one, timeout))
        return self.compiled

    def __getstate__(self) -> dict[str, Any]:
        # Another process rolls out uncompiled until it has its own copy (from the
        # cache): a compile under way does not travel, and a library written out of a
        # pickle would bypass the cache's turns.
        state = dict(self.__dict__)
        state["_all"] = self._mapped(self._one)
        state["_copy"] = self._new_copy()
        return state

    def check(
        self,
        x: np.ndarray,
        u: np.ndarray,
        rng: np.random.Generator,
        *,
        t: float | None = None,
        signals: Any = None,
    ) -> dict[str, float]:
        """Certify the plan ``u`` at state ``x`` on fresh samples drawn from ``rng``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The measured state.
        u : ndarray, shape (N, nu)
            The plan.
        rng : numpy.random.Generator
            The certificate's own generator.
        t : float, optional
            Time of the update (units of ``tau``): the rollouts read the problem's
            signals from it on. Needed, or ``signals``, where the problem has signals;
            not used where it has none.
        signals : array_like, shape (N+1, n_signals), optional
            The signals at ``t .. t + N tau`` instead (``Problem.signal_values``): the
            values the controller predicted with, where its signals are another
            problem's (``follow_signals``).

        Returns
        -------
        dict of str to float
            ``eps_hat`` (the share of samples on which the plan violates), ``eps_upper``
            (its Clopper-Pearson bound), ``certified`` (1.0 when ``eps_upper <= eps``)
            and ``time`` (seconds).

        Raises
        ------
        ValueError
            If ``x`` or ``u`` does not have the problem's shape or is not finite, or
            the signals are missing, given for a problem without them, given twice,
            or of another shape.
        """
        t0 = time.perf_counter()
        p = self.problem
        x = p.check_state(x, "x")
        u = np.asarray(u, dtype=float)
        if u.shape != (p.horizon, p.nu):
            raise ValueError(
                f"the plan to certify must have shape {(p.horizon, p.nu)}, got {u.shape}"
            )
        if not np.all(np.isfinite(u)):
            raise ValueError("the plan to certify is not finite")
        if t is not None:
            t = check_real("t", t)
            if signals is not None:
                raise ValueError("give the update's time t or its signals, not both")
            if p.n_signals:
                signals = p.signal_values(t, p.horizon + 1)
        elif p.n_signals and signals is None:
            raise ValueError(
                f"problem {p.name!r} has signals {list(p.signal_names)}: give the update's "
                "time (check(x, u, rng, t=...)) or signals=problem.signal_values(t, N + 1)"
            )
        k = self.count(self.draw_peaks(x, u, rng, signals=self.check_signals(signals)))
        upper = clopper_pearson_upper(k, self.n_samples, 1.0 - self.beta)
        return {
            "eps_hat": k / self.n_samples,
            "eps_upper": upper,
            "certified": float(upper <= self.eps),
            "time": time.perf_counter() - t0,
        }

    def check_signals(self, signals: Any) -> np.ndarray | None:
        """Return ``signals`` as the problem's values over the horizon, checked.

        Parameters
        ----------
        signals : array_like, shape (N+1, n_signals), or None
            The signals at ``t .. t + N tau``; ``None`` for a problem without signals.

        Returns
        -------
        ndarray, shape (N+1, n_signals), or None
            As floats; ``None`` without signals.

        Raises
        ------
        ValueError
            If they are missing where the problem has signals, given where it has
            none, or of another shape, or not finite.
        """
        p = self.problem
        if not p.n_signals:
            if signals is not None:
                raise ValueError(f"signals given, but problem {p.name!r} has no signals")
            return None
        if signals is None:
            raise ValueError(
                f"problem {p.name!r} has signals {list(p.signal_names)}: give their values "
                "over the horizon (signals=problem.signal_values(t, N + 1))"
            )
        P = np.asarray(signals, dtype=float)
        if P.shape != (p.horizon + 1, p.n_signals):
            raise ValueError(
                f"signals must have shape {(p.horizon + 1, p.n_signals)}, got {P.shape}"
            )
        if not np.all(np.isfinite(P)):
            raise ValueError("the signals over the horizon are not finite")
        return P

    def draw_peaks(
        self, x: np.ndarray, u: np.ndarray, rng: np.random.Generator, *, signals: Any = None
    ) -> np.ndarray:
        """Roll the plan out on ``n_samples`` fresh draws: :meth:`peaks` on them.

        Each draw is a parameter vector of ``sampler`` and, for a problem with
        disturbances drawn from a law (:attr:`disturbance_sampler`), a disturbance
        sequence over the horizon drawn after all of them
        (``Problem.disturbance_sequences``).

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The state the plan starts from (checked by the caller).
        u : ndarray, shape (N, nu)
            The plan (checked by the caller).
        rng : numpy.random.Generator
            The generator the draws come from.
        signals : ndarray, shape (N+1, n_signals), optional
            The signals over the horizon (:meth:`check_signals`); needed where the
            problem has signals.

        Returns
        -------
        ndarray, shape (n_samples, nc)
            What :meth:`peaks` returns.
        """
        W = self.sampler.sample(rng, self.n_samples)
        if self.disturbance_sampler is not None:
            D = self.problem.disturbance_sequences(rng, self.n_samples, self.disturbance_sampler)
            W = np.hstack([W, D])
        return self.peaks(x, u, W, signals=signals)

    def peaks(
        self, x: np.ndarray, u: np.ndarray, W: np.ndarray, *, signals: Any = None
    ) -> np.ndarray:
        """The largest value along the horizon of each constraint component, per sample.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The state the plan starts from (checked by the caller).
        u : ndarray, shape (N, nu)
            The plan (checked by the caller).
        W : ndarray, shape (n_samples, nw) or (n_samples, nw + N * n_disturbances)
            The parameter vectors to roll the plan out with, each followed by its
            disturbance sequence over the horizon where the problem has disturbances
            (their nominal values where it is not).
        signals : ndarray, shape (N+1, n_signals), optional
            The signals over the horizon (:meth:`check_signals`); needed where the
            problem has signals.

        Returns
        -------
        ndarray, shape (n_samples, nc)
            NaN where the model blew up on a sample, so that :meth:`count` counts it.

        Raises
        ------
        ValueError
            If ``W`` has another width, or the signals are missing or of another shape.
        """
        p = self.problem
        P = self.check_signals(signals)
        if p.n_disturbances:
            wide = p.nw + p.n_disturbances * p.horizon
            if W.shape[1] == p.nw:
                W = np.hstack([W, np.tile(p.d_nominal, (W.shape[0], p.horizon))])
            elif W.shape[1] != wide:
                raise ValueError(
                    f"the draws must have {p.nw} or {wide} columns (parameters, then "
                    f"disturbances over the horizon), got {W.shape[1]}"
                )
        if not p.nc:
            return np.zeros((self.n_samples, 0))
        self._refresh()
        args = (x, u.T, W.T) if P is None else (x, u.T, W.T, P.T)
        G = np.asarray(self._all(*args)).reshape(p.nc, self.n_samples, p.horizon)
        # np.max keeps a NaN (a running fmax would drop it)
        return np.max(G, axis=2).T

    def count(self, peaks: np.ndarray) -> int:
        """The samples on which the plan violates: some peak above ``tol``, or a NaN.

        Parameters
        ----------
        peaks : ndarray, shape (n, nc)
            What :meth:`peaks` returns.

        Returns
        -------
        int
            The rows with an entry that is not ``<= tol``.
        """
        return int(np.sum(~np.all(peaks <= self.tol, axis=1)))

    def __repr__(self) -> str:
        return f"Certificate(n_samples={self.n_samples}, beta={self.beta}, eps={self.eps})"


def _disturbance_law(problem: Problem, sampler: Any) -> Any:
    """The sampler of a certificate's disturbance sequences: the problem's for ``None``,
    ``None`` for ``"nominal"`` (and for a problem without disturbances)."""
    if not problem.n_disturbances:
        if sampler is not None:
            raise ValueError(
                f"disturbance_sampler given, but problem {problem.name!r} has no disturbances"
            )
        return None
    if sampler is None or sampler is problem.disturbance_sampler:  # checked already
        return problem.disturbance_sampler
    if isinstance(sampler, str):
        if sampler != "nominal":
            raise ValueError(
                f"disturbance_sampler must be a sampler, fn(rng, n) or 'nominal', got {sampler!r}"
            )
        return None
    return as_sampler(
        sampler, problem.n_disturbances, "disturbance_sampler", what="disturbances",
        names=problem.disturbance_names,
    )  # fmt: skip


def certificate_rng(seed: int | np.random.SeedSequence | None) -> np.random.Generator:
    """The certificate's generator for a run whose controller is seeded with ``seed``.

    A child of the controller's seed on a key of its own, so that certifying changes
    none of the controller's draws.
    """
    return child_rng(seed, 7)


def child_rng(seed: int | np.random.SeedSequence | None, key: int) -> np.random.Generator:
    """A generator of its own for a run seeded with ``seed``: its child on spawn key ``key``.

    Fresh entropy when ``seed`` is ``None``. Each user of a run's randomness besides the
    controller (the certificate: 7, the calibration: 8) has its key, so that none of
    them changes the draws of another.
    """
    if seed is None:
        return np.random.default_rng()
    seq = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    spawn_key = (*seq.spawn_key, key)
    return np.random.default_rng(np.random.SeedSequence(seq.entropy, spawn_key=spawn_key))
