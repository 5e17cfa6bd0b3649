"""The least tightening whose plan is certified, chosen at every update.

The margin rules of the scenario problem (``k(eps_g) * sqrt(var_g)``, paper Section
3.4) set the risk a controller takes by the factor ``k``, not by ``eps_g``: a large
factor makes the plan abstain, a small one lets it violate on many sampled plants. This
module replaces the factor by a search, at every update, for the least tightening of
the problem whose plan is *certified*: its probability of violating the constraints on
the controller's belief is below ``eps_g``, with confidence ``1 - beta``.

The family of tightenings. One parameter ``kappa >= 0`` scales a fixed array ``S``:
the constraints of scenario ``i`` are tightened by ``kappa * S[i, j]``, component ``j``
(the nominal problem has one scenario). ``S`` is in the constraint's own units, so that
``kappa`` has none and carries over from one update to the next and across models:

* ``S[:, j] = s_j``, the *spread of the plan*: the standard deviation of the
  largest value of constraint ``j`` along the horizon when the untightened problem's
  plan at the run's first update is rolled out on fresh draws of the belief. It is the
  quantity the tightening must absorb: how much the constraint of *one* input sequence
  moves with ``w``. It is zero only for a component that ``w`` does not move, which
  needs no tightening, so zero-variance selectors (random, all samples) and the
  nominal problem get a margin wherever there is uncertainty. Neither the
  within-cluster variances ``var_g`` nor the spread of ``g*`` over the buffer would do
  as the size: both are variances of each sample's *own* optimum, which sits on an
  active constraint (``g* = 0``) for most samples, so they vanish exactly where the
  constraint binds. ``s`` is kept for the run, so that ``kappa`` means the same margins
  from one update to the next and the previous choice is a good start: the spread of
  a later plan would not do, since a cautious plan's spread is smaller than a bold
  one's. With one constraint component the family is the same for any ``s > 0``;
  with several, ``s`` sets their ratios;
* with ``shape="variance"``, the selector's variances shape the margins across
  scenarios: ``S[i, j] = s_j * r_ij`` with ``r_ij`` proportional to
  ``sqrt(var_g[i, j])`` and of weighted mean one (a component without variance in any
  scenario has ``r = 1``, a scenario without variance the smallest ``r`` of the
  others). It keeps the paper's per-cluster structure, at the risk of putting the
  margin on clusters whose constraint is inactive.

The statistics. Each trial solves the problem at one ``kappa`` and rolls its plan out on
``n_rollouts`` *fresh* draws of the belief (one vectorized call, no solve); with ``k``
violating draws the plan is certified when the exact one-sided Clopper-Pearson bound of
``k`` in ``n_rollouts`` at confidence ``1 - beta / max_trials`` is at most ``eps``.
Whatever the search does with the verdicts, each trial's draws are independent of its
plan (drawn after it), so the chance that a given trial certifies a plan whose true
probability exceeds ``eps`` is at most ``beta / max_trials``; over at most
``max_trials`` trials (a union bound), the chance that *any* certified plan of the
update, the returned one included, exceeds ``eps`` is at most ``beta``.

What is guaranteed, and what is not. Guaranteed, at each update with confidence
``1 - beta`` over the calibration's draws: the returned plan, when ``certified``, has a
probability below ``eps`` of violating a constraint within the horizon, the parameters
drawn from the controller's belief and the plan applied open loop from the measured
state, with the known signals the controller predicted with, and the disturbances drawn
from the controller's belief about them when it has one (their nominal values
otherwise: a controller not told the disturbances calibrates blind to them). Not
guaranteed: the closed loop (the plan is re-planned at each update), a plant outside
the belief (model mismatch, disturbances the controller was not told of), the risk
beyond the horizon, and the updates whose search ran out of budget without a certified
plan (counted in the record). Those are measured, by a campaign and by an independent
certificate, not promised. Nor is it promised that the least certified ``kappa`` is
found: the search takes fewer violations for more tightening, which a margin the first
prediction steps cannot meet can undo (the slack of a component is shared by the whole
horizon, so it absorbs the margin everywhere); a narrow certified range can then be
missed, and the fallback is counted.

The search. It starts from the previous update's ``kappa`` (tightenings change slowly;
the first step from there is ``tol`` or a tenth of that ``kappa``), steps away from it,
doubling the step, until the verdict changes (a bracket), then narrows the bracket; each
solve is warm-started from the trial of nearest ``kappa``. The next ``kappa`` is where
the line through two trials' ``(kappa, eps_hat)`` meets a target share (the largest
share a trial certifies, less half its binomial noise), when the line says anything
(the shares differ by more than their noise) and the point lies where the step would
go, kept a quarter of the bracket off its ends; otherwise the step doubles, or the
bracket is halved. It stops when the bracket is narrower than ``tol``, or when a
certified plan's share is within one noise of the largest certifiable share (no trial
could tell a smaller tightening from it). When ``max_trials`` or ``time_budget`` runs
out it returns the least certified plan so far or, with none, the plan that violated
least (of equals, the most conservative: more tightening is not always safer, see
above), and the record says so.

The defaults. ``n_rollouts = 1000`` and ``max_trials = 8``: a trial certifies
``eps = 0.1`` at ``beta = 0.05`` with up to 76 violating rollouts, so the chosen plan
shows a share near 0.07 (100 rollouts with one trial would force 0.04); the rollouts
are one vectorized call and no solve, so a trial costs little more than its solve.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._certificate import Certificate, child_rng, clopper_pearson_upper, samples_to_certify
from ._clustering import ScenarioSet
from ._deterministic import DeterministicNMPC, Solution
from ._problem import Problem
from ._stochastic import ScenarioSolution, StochasticNMPC
from ._transcription import Guess
from ._validation import (
    check_choice,
    check_nonnegative_real,
    check_open_unit,
    check_positive_int,
    check_positive_real,
)

__all__ = [
    "SHAPES",
    "Calibration",
    "CalibrationRecord",
    "TighteningSearch",
    "calibration_rng",
    "plan_spread",
]

#: How the scale ``S`` is spread over the scenarios (see the module docstring).
SHAPES = ("spread", "variance")


@dataclass(frozen=True, kw_only=True)
class CalibrationRecord:
    """What the calibration of one update chose, and what it cost.

    Parameters
    ----------
    kappa : float
        The chosen tightening, in units of the scale ``S``.
    trials : int
        Plans solved and certified (each one solve and ``n_rollouts`` rollouts).
    extra_solves : int
        Solves beyond the one an uncalibrated update makes: ``trials - 1``, plus the
        untightened pilot solve of a run's first update.
    eps_hat : float
        Share of the chosen plan's rollouts that violated.
    eps_upper : float
        Its Clopper-Pearson bound at confidence ``1 - beta / max_trials``.
    certified : bool
        Whether ``eps_upper <= eps``.
    budget_exhausted : bool
        Whether the trial or time budget stopped the search before its bracket was
        narrower than ``tol``.
    fallback : bool
        Whether no trial was certified: the plan that violated least was returned.
    max_margin : float
        The largest entry of the chosen plan's margins ``kappa * S``.
    time : float
        Seconds the calibration took, solves included.
    """

    kappa: float
    trials: int
    extra_solves: int
    eps_hat: float
    eps_upper: float
    certified: bool
    budget_exhausted: bool
    fallback: bool
    max_margin: float
    time: float


@dataclass(frozen=True)
class _Trial:
    kappa: float
    candidate: Any
    violations: int
    n: int
    eps_upper: float
    certified: bool


class TighteningSearch:
    """The search for the least certified ``kappa``, on any problem (see the module docstring).

    Parameters
    ----------
    eps : float
        The level a plan is certified at (``eps_g``), in (0, 1).
    beta : float, default 0.05
        One minus the confidence, shared by the at most ``max_trials`` trials of a search.
    max_trials : int, default 8
        Trials per search (each a solve and its certificate).
    tol : float, default 0.1
        The search stops when the least certified and the largest uncertified ``kappa``
        are closer than this.
    step : float, default 0.5
        The first step away from the starting ``kappa`` (unless the search is told
        another); doubled at each step in the same direction.
    kappa_max : float, default 64
        The largest ``kappa`` tried.
    time_budget : float, optional
        Seconds: no new trial starts when the last one would not fit in what is left.

    Raises
    ------
    TypeError, ValueError
        If a setting is refused (the message names it).
    """

    def __init__(
        self,
        *,
        eps: float,
        beta: float = 0.05,
        max_trials: int = 8,
        tol: float = 0.1,
        step: float = 0.5,
        kappa_max: float = 64.0,
        time_budget: float | None = None,
    ) -> None:
        self.eps = check_open_unit("eps", eps)
        self.beta = check_open_unit("beta", beta)
        self.max_trials = check_positive_int("max_trials", max_trials)
        self.tol = check_positive_real("tol", tol)
        self.step = check_positive_real("step", step)
        self.kappa_max = check_positive_real("kappa_max", kappa_max)
        self.time_budget = (
            None if time_budget is None else check_positive_real("time_budget", time_budget)
        )
        self._rates: dict[int, tuple[float, float]] = {}

    @property
    def confidence(self) -> float:
        """The confidence of each trial's bound, ``1 - beta / max_trials``."""
        return 1.0 - self.beta / self.max_trials

    def certifiable_rate(self, n: int) -> tuple[float, float]:
        """The largest share of ``n`` rollouts a trial accepts, and its binomial noise.

        Parameters
        ----------
        n : int
            Rollouts per trial.

        Returns
        -------
        rate : float
            ``k_max / n``, ``k_max`` the most violations certified at ``eps``
            (``-1 / n`` when none is).
        noise : float
            ``sqrt(rate (1 - rate) / n)``: the standard deviation of the share a plan of
            that true probability shows.
        """
        if n not in self._rates:
            low, high = -1, n  # certified at low (none: -1), not at high
            while high - low > 1:
                mid = (low + high) // 2
                if clopper_pearson_upper(mid, n, self.confidence) <= self.eps:
                    low = mid
                else:
                    high = mid
            rate = low / n
            self._rates[n] = (rate, math.sqrt(max(rate, 0.0) * (1.0 - max(rate, 0.0)) / n))
        return self._rates[n]

    def samples_needed(self) -> int:
        """The fewest rollouts with which a trial can certify at all (none violating)."""
        return samples_to_certify(self.eps, self.beta / self.max_trials)

    def search(
        self,
        solve_at: Callable[[float, Any], Any],
        certify: Callable[[Any], tuple[int, int]],
        kappa_start: float,
        *,
        first_step: float | None = None,
    ) -> tuple[Any, CalibrationRecord]:
        """Find the least ``kappa`` whose plan is certified.

        Parameters
        ----------
        solve_at : callable
            ``solve_at(kappa, warm)``: the candidate plan at ``kappa``; ``warm`` is the
            candidate of the trial of nearest ``kappa`` (``None`` at the first trial),
            to warm-start from.
        certify : callable
            ``certify(candidate)``: ``(violations, rollouts)`` on fresh draws.
        kappa_start : float
            Where to start, typically the previous update's choice; clipped to
            ``[0, kappa_max]``.
        first_step : float, optional
            The first step away from ``kappa_start``; ``step`` when omitted. From the
            previous update's choice, ``tol`` is the step to take: the choice rarely
            moves far, and one step tells whether it can come down.

        Returns
        -------
        candidate
            The least certified candidate; with none, the one that violated least (of
            equals, the most conservative).
        CalibrationRecord
            The choice and its cost (``extra_solves`` is ``trials - 1``;
            ``max_margin`` is NaN: the search does not know the scale).
        """
        t0 = time.perf_counter()
        kappa = min(check_nonnegative_real("kappa_start", kappa_start), self.kappa_max)
        trials: list[_Trial] = []

        def run(k: float) -> _Trial:
            warm = min(trials, key=lambda t: abs(t.kappa - k)).candidate if trials else None
            candidate = solve_at(k, warm)
            violations, n = certify(candidate)
            upper = clopper_pearson_upper(violations, n, self.confidence)
            trial = _Trial(k, candidate, violations, n, upper, upper <= self.eps)
            trials.append(trial)
            return trial

        lo: float | None = None  # the largest kappa found uncertified
        hi: float | None = None  # the least kappa found certified
        step = self.step if first_step is None else check_positive_real("first_step", first_step)
        exhausted = False
        while True:
            trial = run(kappa)
            if trial.certified:
                hi = kappa if hi is None else min(hi, kappa)
            else:
                lo = kappa if lo is None else max(lo, kappa)
            rate, noise = self.certifiable_rate(trial.n)
            best = None if hi is None else next(t for t in trials if t.kappa == hi)
            if best is not None and (
                hi == 0.0
                or (lo is not None and hi - lo <= self.tol)
                or best.violations / best.n >= rate - noise
            ):
                break  # converged, or the plan takes the risk up to the noise of its estimate
            if hi is None and lo is not None and lo >= self.kappa_max:
                break  # the most conservative tightening allowed is not certified
            elapsed = time.perf_counter() - t0
            if len(trials) >= self.max_trials or (
                self.time_budget is not None and elapsed + elapsed / len(trials) > self.time_budget
            ):
                exhausted = True
                break
            target = rate - 0.5 * noise
            if lo is not None and hi is not None:
                # between the bracket's ends, where the line through them meets the target;
                # kept off the ends, so that the bracket shrinks by a quarter at least
                e_lo = next(t for t in trials if t.kappa == lo)
                guess = _secant(e_lo, best, target) if best is not None else None
                width = hi - lo
                if guess is None:
                    kappa = lo + 0.5 * width
                else:
                    kappa = min(max(guess, lo + 0.25 * width), hi - 0.25 * width)
                continue
            up = hi is None
            edge = lo if up else hi
            assert edge is not None
            far = min(edge + step, self.kappa_max) if up else max(edge - step, 0.0)
            # a line through the last two trials may say that the target is nearer, when
            # their shares differ by more than their noise
            guess = None
            if len(trials) >= 2:
                a, b = trials[-2], trials[-1]
                if abs(a.violations / a.n - b.violations / b.n) > 2.0 * noise:
                    guess = _secant(a, b, target)
            if guess is not None and min(edge, far) < guess < max(edge, far):
                # at least one resolution from the edge, never past the doubling step
                near = min(edge + self.tol, far) if up else max(edge - self.tol, far)
                far = max(guess, near) if up else min(guess, near)
            else:  # no better guess: the next step goes twice as far
                step *= 2.0
            kappa = far
        certified = [t for t in trials if t.certified]
        if certified:
            chosen = min(certified, key=lambda t: t.kappa)
        else:  # the plan that violated least; of equals, the most conservative
            chosen = min(trials, key=lambda t: (t.violations / t.n, -t.kappa))
        record = CalibrationRecord(
            kappa=chosen.kappa,
            trials=len(trials),
            extra_solves=len(trials) - 1,
            eps_hat=chosen.violations / chosen.n,
            eps_upper=chosen.eps_upper,
            certified=chosen.certified,
            budget_exhausted=exhausted,
            fallback=not certified,
            max_margin=math.nan,
            time=time.perf_counter() - t0,
        )
        return chosen.candidate, record

    def __repr__(self) -> str:
        return (
            f"TighteningSearch(eps={self.eps}, beta={self.beta}, "
            f"max_trials={self.max_trials}, tol={self.tol})"
        )


def _secant(a: _Trial, b: _Trial, target: float) -> float | None:
    """Where the line through two trials' ``(kappa, eps_hat)`` reaches ``target``.

    ``None`` when the line does not fall (more tightening, fewer violations) or the
    two trials share their ``kappa``.
    """
    ea, eb = a.violations / a.n, b.violations / b.n
    if a.kappa == b.kappa or (eb - ea) / (b.kappa - a.kappa) >= 0.0:
        return None
    return a.kappa + (target - ea) * (b.kappa - a.kappa) / (eb - ea)


def plan_spread(peaks: np.ndarray) -> np.ndarray:
    """The spread ``s_j`` of a plan: the standard deviation of each column of its peaks.

    Parameters
    ----------
    peaks : ndarray, shape (n, nc)
        The largest value of each constraint component along the horizon, per draw
        (:meth:`Certificate.peaks`); NaN where the model blew up.

    Returns
    -------
    ndarray, shape (nc,)
        Over the finite draws; 1 (the constraint's own unit) for a component with
        fewer than two, whose spread is unknown, not zero.
    """
    s = np.ones(peaks.shape[1])
    for j in range(peaks.shape[1]):
        col = peaks[:, j][np.isfinite(peaks[:, j])]
        if col.size >= 2:
            s[j] = float(np.std(col))
    return s


def _variance_shape(scenarios: ScenarioSet) -> np.ndarray:
    """``r_ij``: ``sqrt(var_g)`` of weighted mean one per component (module docstring)."""
    sd = np.sqrt(scenarios.var_g)
    r = np.ones_like(sd)
    for j in range(sd.shape[1]):
        mean = float(np.sum(scenarios.weights * sd[:, j]))
        if mean > 0.0:
            r[:, j] = sd[:, j] / mean
            positive = r[:, j] > 0.0
            r[~positive, j] = r[positive, j].min()
    return r


class Calibration:
    """The calibrated tightening of a scenario or nominal problem, one update at a time.

    Holds the search's settings, the rollouts that certify, and the ``kappa`` of the
    previous update (where the next search starts). Its draws come from the generator
    the caller passes, a child of the run's controller seed on a key of its own (as the
    controllers build it), so that calibrating changes none of the controller's draws
    and an independent certificate never sees the calibration's samples.

    Parameters
    ----------
    problem : Problem
        The controller's problem.
    sampler : Sampler or callable
        The controller's belief about ``w``.
    eps : float
        ``eps_g``, the probability of violation a plan is certified at.
    beta : float, default 0.05
        One minus the confidence of the update's certificate, all trials together.
    n_rollouts : int, default 1000
        Fresh draws per trial (and for the pilot plan's spread).
    max_trials : int, default 8
        Trials per update.
    tol : float, default 0.1
        Resolution of ``kappa`` (in spreads of the plan); the first step from the
        previous update's choice is the larger of it and a tenth of that choice.
    step : float, default 0.5
        The first step of the bracket at a run's first update.
    kappa_init : float, default 1.0
        Where the first update's search starts.
    kappa_max : float, default 64
        The largest ``kappa`` tried.
    steps : int, optional
        The leading prediction steps whose violation a trial counts, at most the
        horizon; ``None`` counts the whole horizon. The tightening still applies to the
        whole horizon (its scale is the spread of the whole horizon's peaks): only what
        is certified changes, the violation of the first ``steps`` predicted states.
    time_budget : float, optional
        Seconds per update for the search.
    shape : {"spread", "variance"}, default "spread"
        How the scale is spread over the scenarios (see the module docstring).
    violation_tol : float, default 1e-4
        A constraint value above it counts as a violation (as in :class:`Certificate`).
    disturbance_sampler : Sampler or callable, optional
        For a problem with disturbances, what the controller believes about them: each
        rollout then carries a disturbance sequence over the horizon drawn from it
        (``Problem.disturbance_sequences``). Without it the rollouts hold their nominal
        values, which is all a controller not told the disturbances knows: it
        calibrates blind to them, and its certified plans say nothing of the plant's
        disturbances (an independent :class:`Certificate`, on the plant's law by
        default, does).

    Raises
    ------
    TypeError, ValueError
        If a setting is refused (the message names it), including ``n_rollouts`` too
        few to certify ``eps`` at ``beta / max_trials`` even with no violation.

    Notes
    -----
    On a problem with known signals each update passes the signals it predicted with
    (``signals=`` of :meth:`solve_scenarios` and :meth:`solve_nominal`): the trials'
    solves and their rollouts read the same values.
    """

    def __init__(
        self,
        problem: Problem,
        sampler: Any,
        *,
        eps: float,
        beta: float = 0.05,
        n_rollouts: int = 1000,
        max_trials: int = 8,
        tol: float = 0.1,
        step: float = 0.5,
        kappa_init: float = 1.0,
        kappa_max: float = 64.0,
        steps: int | None = None,
        time_budget: float | None = None,
        shape: str = "spread",
        violation_tol: float = 1e-4,
        disturbance_sampler: Any = None,
    ) -> None:
        self.search = TighteningSearch(
            eps=eps,
            beta=beta,
            max_trials=max_trials,
            tol=tol,
            step=step,
            kappa_max=kappa_max,
            time_budget=time_budget,
        )
        n_rollouts = check_positive_int("n_rollouts", n_rollouts)
        need = self.search.samples_needed()
        if n_rollouts < need:
            raise ValueError(
                f"n_rollouts={n_rollouts} cannot certify eps={eps} at confidence "
                f"1 - beta/max_trials = {self.search.confidence:.4g}: it needs at least {need}"
            )
        self.kappa_init = check_nonnegative_real("kappa_init", kappa_init)
        if self.kappa_init > self.search.kappa_max:
            raise ValueError(f"kappa_init={kappa_init} exceeds kappa_max={kappa_max}")
        self.shape = check_choice("shape", shape, SHAPES)
        self.problem = problem
        # the controller's belief about the disturbances, else their nominal values
        law = disturbance_sampler
        if law is None and problem.n_disturbances:
            law = "nominal"
        self.rollouts = Certificate(
            problem, sampler, n_samples=n_rollouts, beta=beta, tol=violation_tol, eps=eps,
            disturbance_sampler=law,
        )  # fmt: skip
        self.n_rollouts = n_rollouts
        if steps is not None:
            steps = check_positive_int("steps", steps)
            if steps > problem.horizon:
                raise ValueError(
                    f"steps={steps} exceeds the horizon of problem {problem.name!r} "
                    f"({problem.horizon})"
                )
        #: The leading prediction steps a trial certifies (``None``: the whole horizon).
        self.steps = steps
        self._counted = (
            self.rollouts
            if steps is None or steps == problem.horizon
            else Certificate(
                problem.with_horizon(steps), sampler, n_samples=n_rollouts, beta=beta,
                tol=violation_tol, eps=eps, disturbance_sampler=law,
            )
        )  # fmt: skip
        #: The previous update's choice (``None`` before the first, or after :meth:`reset`).
        self.kappa: float | None = None
        #: ``s``, the spread of the run's first untightened plan (``None`` before it).
        self.spread_: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the previous ``kappa`` and the spread: a new run starts afresh."""
        self.kappa = None
        self.spread_ = None

    # -- the pieces ---------------------------------------------------------------------
    def spread(
        self, x: np.ndarray, u: np.ndarray, rng: np.random.Generator, *, signals: Any = None
    ) -> np.ndarray:
        """Return ``s``, the spread of plan ``u``'s constraints on ``n_rollouts`` fresh draws.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The measured state.
        u : ndarray, shape (N, nu)
            The plan.
        rng : numpy.random.Generator
            The calibration's generator.
        signals : array_like, shape (N+1, n_signals), optional
            The known signals over the horizon (needed where the problem has them).

        Returns
        -------
        ndarray, shape (nc,)
            Per constraint component, the standard deviation of its largest value along
            the horizon.
        """
        P = self.rollouts.check_signals(signals)
        return plan_spread(self.rollouts.draw_peaks(x, np.asarray(u, dtype=float), rng, signals=P))

    def scale(self, spread: np.ndarray, scenarios: ScenarioSet | None = None) -> np.ndarray:
        """Return ``S``, the scale of the tightenings, from the spread.

        Parameters
        ----------
        spread : ndarray, shape (nc,)
            ``s``, see :meth:`spread`.
        scenarios : ScenarioSet, optional
            The representatives (``None`` for the nominal problem).

        Returns
        -------
        ndarray
            Shape ``(n, nc)``, or ``(1, nc)`` for the nominal problem.
        """
        spread = np.asarray(spread, dtype=float)[None, :]
        if scenarios is None:
            return spread
        if self.shape == "spread":
            return np.repeat(spread, scenarios.n, axis=0)
        return spread * _variance_shape(scenarios)

    def violations(
        self, x: np.ndarray, u: np.ndarray, rng: np.random.Generator, *, signals: Any = None
    ) -> tuple[int, int]:
        """Count the fresh draws on which plan ``u`` violates a constraint.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The measured state.
        u : ndarray, shape (N, nu)
            The plan.
        rng : numpy.random.Generator
            The calibration's generator.
        signals : array_like, shape (N+1, n_signals), optional
            The known signals over the horizon (needed where the problem has them).

        Returns
        -------
        tuple of int
            ``(k, n_rollouts)``: the violating draws, and the draws.
        """
        u = np.asarray(u, dtype=float)
        counted, n = self._counted, self._counted.problem.horizon
        P = self.rollouts.check_signals(signals)
        peaks = counted.draw_peaks(x, u[:n], rng, signals=None if P is None else P[: n + 1])
        return counted.count(peaks), self.n_rollouts

    def _run(
        self,
        solve: Callable[[np.ndarray, Guess | None], Any],
        x: np.ndarray,
        template: ScenarioSet | None,
        rng: np.random.Generator,
        guess: Guess | None,
        signals: np.ndarray | None,
    ) -> tuple[Any, CalibrationRecord]:
        t0 = time.perf_counter()
        pilot_solves = 0
        if self.spread_ is None:  # the run's first update: the untightened plan is the pilot
            nc = self.problem.nc
            n = 1 if template is None else template.n
            pilot = solve(np.zeros((n, nc)), guess)
            guess, pilot_solves = pilot.guess, 1
            self.spread_ = self.spread(x, pilot.u, rng, signals=signals)
        S = self.scale(self.spread_, template)

        def solve_at(kappa: float, warm: Any) -> Any:
            return solve(kappa * S, guess if warm is None else warm.guess)

        if self.kappa is None:
            start, first_step = self.kappa_init, None
        else:
            # tightenings change slowly, in proportion to their size
            start, first_step = self.kappa, max(self.search.tol, 0.1 * self.kappa)
        best, record = self.search.search(
            solve_at,
            lambda c: self.violations(x, c.u, rng, signals=signals),
            start,
            first_step=first_step,
        )
        self.kappa = record.kappa
        record = CalibrationRecord(
            kappa=record.kappa,
            trials=record.trials,
            extra_solves=record.extra_solves + pilot_solves,
            eps_hat=record.eps_hat,
            eps_upper=record.eps_upper,
            certified=record.certified,
            budget_exhausted=record.budget_exhausted,
            fallback=record.fallback,
            max_margin=float(np.max(record.kappa * S)) if S.size else 0.0,
            time=time.perf_counter() - t0,
        )
        return best, record

    # -- the two problems ---------------------------------------------------------------
    def solve_scenarios(
        self,
        nmpc: StochasticNMPC,
        x: Any,
        scenarios: ScenarioSet,
        rng: np.random.Generator,
        *,
        guess: Guess | None = None,
        u_prev: Any = None,
        signals: Any = None,
    ) -> tuple[ScenarioSolution, CalibrationRecord]:
        """The scenario problem at its least certified tightening ``kappa * S``.

        Parameters
        ----------
        nmpc : StochasticNMPC
            The scenario problem (its margin rule is not used: the margins are
            ``kappa * S``; its cost's variance terms are).
        x : array_like, shape (nx,)
            The measured state.
        scenarios : ScenarioSet
            The update's representatives.
        rng : numpy.random.Generator
            The calibration's own generator (a child of the controller's seed).
        guess : Guess, optional
            The warm start (the previous plan, shifted) of the first trial.
        u_prev : array_like, shape (nu,), optional
            Input applied last on the plant.
        signals : array_like, shape (N+1, n_signals), optional
            The known signals over the horizon, for the solves and the rollouts alike
            (needed where the problem has them).

        Returns
        -------
        ScenarioSolution
            The chosen solve (its ``margins`` are ``kappa * S``).
        CalibrationRecord
            The choice and its cost.
        """
        if not isinstance(nmpc, StochasticNMPC):
            raise TypeError(f"nmpc must be a StochasticNMPC, got {type(nmpc).__name__}")
        x = self.problem.check_state(x)
        P = self.rollouts.check_signals(signals)

        def solve(M: np.ndarray, warm: Guess | None) -> ScenarioSolution:
            return nmpc.solve(x, scenarios, guess=warm, u_prev=u_prev, margins=M, signals=P)

        return self._run(solve, x, scenarios, rng, guess, P)

    def solve_nominal(
        self,
        nmpc: DeterministicNMPC,
        x: Any,
        rng: np.random.Generator,
        *,
        w: Any = None,
        guess: Guess | None = None,
        u_prev: Any = None,
        signals: Any = None,
    ) -> tuple[Solution, CalibrationRecord]:
        """The nominal problem with its least certified back-off ``kappa * s``.

        The back-off baseline recalibrated at every update, instead of once offline.

        Parameters
        ----------
        nmpc : DeterministicNMPC
            The nominal problem (its constant tightening is replaced).
        x : array_like, shape (nx,)
            The measured state.
        rng : numpy.random.Generator
            The calibration's own generator (a child of the controller's seed).
        w : array_like, shape (nw,), optional
            The parameters the controller believes in; nominal when omitted.
        guess : Guess, optional
            The warm start of the first trial.
        u_prev : array_like, shape (nu,), optional
            Input applied last on the plant.
        signals : array_like, shape (N+1, n_signals), optional
            The known signals over the horizon, for the solves and the rollouts alike
            (needed where the problem has them).

        Returns
        -------
        Solution
            The chosen solve.
        CalibrationRecord
            The choice and its cost.
        """
        if not isinstance(nmpc, DeterministicNMPC):
            raise TypeError(f"nmpc must be a DeterministicNMPC, got {type(nmpc).__name__}")
        x = self.problem.check_state(x)
        P = self.rollouts.check_signals(signals)

        def solve(M: np.ndarray, warm: Guess | None) -> Solution:
            return nmpc.solve(x, w, guess=warm, u_prev=u_prev, tightening=M[0], signals=P)

        return self._run(solve, x, None, rng, guess, P)

    def __repr__(self) -> str:
        s = self.search
        return (
            f"Calibration(eps={s.eps}, beta={s.beta}, n_rollouts={self.n_rollouts}, "
            f"max_trials={s.max_trials}, steps={self.steps}, shape={self.shape!r})"
        )


def calibration_rng(seed: int | np.random.SeedSequence | None) -> np.random.Generator:
    """The calibration's generator for a run whose controller is seeded with ``seed``.

    A child of the seed on a key of its own (the certificate's is another), so that
    calibrating changes none of the controller's draws and the run's independent
    certificate never sees the calibration's samples.
    """
    return child_rng(seed, 8)
