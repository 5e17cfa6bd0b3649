"""State estimation: the state a controller acts on, from the measurements of a plant.

A closed loop with sensors measures the outputs ``y = output(x, u, w, p)`` of the plant,
with noise, not its state; an estimator turns them into the state the controller plans
from. The contract is do-mpc's (an estimator takes the latest measurement and returns
the current state), with the input and the time passed explicitly rather than held in
a simulator's history:

* ``reset(x0, seed)`` at the start of a run, ``x0`` being the prior mean of the state
  at the first measurement;
* ``estimate(y, u, t)`` once per sampling period, ``y`` measured at ``t`` and ``u`` the
  input held over the period before (``None`` at the first call, which has none).

``ExtendedKalmanFilter`` is the filter on the problem's own discrete model, its
derivatives from CasADi; ``StateFeedback`` returns the measurement as the state,
the loop of a problem without outputs (or whose outputs are its states).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import casadi as ca
import numpy as np
from scipy import linalg

from ._problem import Problem
from ._validation import as_finite_vector, check_real, short_repr

__all__ = ["Estimator", "ExtendedKalmanFilter", "StateFeedback", "check_estimator"]

#: Relative tolerance on the time between two estimates, one sampling period.
_PERIOD_RTOL = 1e-6


@runtime_checkable
# The (*args, **kwargs) signature numpydoc reads here is typing.Protocol's placeholder
# __init__: a protocol is never instantiated, so there is no parameter to document.
class Estimator(Protocol):  # numpydoc ignore=PR01
    """What a closed loop asks of a state estimator (implement it to replace the EKF).

    An estimator may also expose ``covariance``, an ``(nx, nx)`` array, the covariance
    of the error of its latest estimate; a loop that records it reads it with
    ``getattr(estimator, "covariance", None)``.
    """

    def reset(self, x0: np.ndarray, seed: Any) -> None:
        """Start a run.

        Parameters
        ----------
        x0 : ndarray, shape (nx,)
            Prior mean of the state at the time of the first measurement.
        seed : int, SeedSequence or None
            Seed of any random draw the estimator makes in the run.
        """
        ...

    def estimate(self, y: np.ndarray, u: np.ndarray | None, t: float) -> np.ndarray:
        """Return the state estimate at ``t``, after the measurement taken at ``t``.

        Parameters
        ----------
        y : ndarray, shape (ny,)
            The measurement at ``t`` (the state itself, ``(nx,)``, for a problem
            without outputs).
        u : ndarray, shape (nu,), or None
            The input held over the sampling period that ended at ``t``; ``None`` at
            the first call after :meth:`reset`.
        t : float
            Time of the measurement; one sampling period after the previous call's.

        Returns
        -------
        ndarray, shape (nx,)
            The estimate of the state at ``t``.
        """
        ...


def check_estimator(estimator: Any) -> Estimator:
    """Return ``estimator`` if it has the methods of ``Estimator``, or raise.

    Parameters
    ----------
    estimator : object
        An object with ``reset(x0, seed)`` and ``estimate(y, u, t)``.

    Returns
    -------
    Estimator
        ``estimator`` itself.

    Raises
    ------
    TypeError
        If ``estimator`` lacks one of the two methods (named in the message).
    """
    missing = [m for m in ("reset", "estimate") if not callable(getattr(estimator, m, None))]
    if missing:
        raise TypeError(
            "estimator must have the methods reset(x0, seed) and estimate(y, u, t); "
            f"{type(estimator).__name__} {short_repr(estimator)} lacks {', '.join(missing)}"
        )
    return estimator


class _FollowsSignals:
    """``follow_signals`` of an estimator that holds its problem as ``problem``."""

    problem: Problem

    def follow_signals(self, problem: Problem) -> None:
        """Predict from now on with the signals of ``problem`` (a run's drawn signals).

        Parameters
        ----------
        problem : Problem
            This estimator's problem with other signal sources (``Problem.with_signals``).

        Raises
        ------
        ValueError
            If ``problem`` is another model than the estimator's.
        """
        if (
            not isinstance(problem, Problem)
            or problem.f is not self.problem.f
            or problem.output_names != self.problem.output_names
        ):
            raise ValueError(
                f"follow_signals takes the estimator's problem {self.problem.name!r} with other "
                f"signals, got {short_repr(problem)}"
            )
        self.problem = problem


class ExtendedKalmanFilter(_FollowsSignals):
    """The extended Kalman filter on the problem's own discrete model.

    Over each sampling period the state follows the problem's one-period step (its RK4
    predictor, at the filter's parameters ``w`` and the known signals of the period)
    plus a process noise ``N(0, diag(process_std**2))``, in the units of the states;
    each measurement is ``output(x, u, w, p)`` plus a noise
    ``N(0, diag(measurement_std**2))``. The Jacobians of the step and of the output
    with respect to the state are CasADi's, compiled once at construction into
    functions that pickle with the filter (to the worker processes of a campaign).

    At each call the filter predicts the state from the previous estimate over the
    period that ended (``P = A P A' + Q``), then corrects it with the measurement; the
    covariance is updated in Joseph's form, ``(I - K C) P (I - K C)' + K R K'``, which
    keeps it symmetric positive definite where the short form loses it to rounding.

    The estimate is not held within the problem's state bounds: they bound the states
    the controller may plan, which the true plant can leave (a disturbance, a model
    error), and an estimate clipped at a bound the plant has crossed stays there while
    its innovations grow and its covariance does not say so. A state at which the model
    cannot be evaluated is refused instead (``FloatingPointError``).

    Parameters
    ----------
    problem : Problem
        A problem with outputs; its step, output map and signals are the filter's model.
    measurement_std : float or array_like, shape (ny,)
        Standard deviation of the noise of each output (one value for all), each > 0.
    process_std : float or array_like, shape (nx,)
        Standard deviation of the noise added to each state over one sampling period,
        each >= 0 (0: the model is trusted exactly).
    initial_std : float or array_like, shape (nx,)
        Standard deviation of the prior of each state at the first measurement, each
        > 0.
    w : array_like, shape (nw,), optional
        Parameters of the filter's model; the problem's nominal ones when omitted.

    Attributes
    ----------
    covariance : ndarray, shape (nx, nx)
        Covariance of the error of the latest estimate (the prior's before the first).
    innovation : ndarray, shape (ny,)
        ``y - output(x_pred)`` of the latest measurement, ``x_pred`` the state predicted
        for its time; NaN before the first.
    innovation_covariance : ndarray, shape (ny, ny)
        Its covariance as the filter models it, ``C P_pred C' + R``; NaN before the first.

    Raises
    ------
    TypeError
        If ``problem`` is not a :class:`Problem`, or a standard deviation or ``w`` is
        not numeric.
    ValueError
        If ``problem`` has no outputs, a standard deviation has the wrong length, is
        not finite or not positive (negative for ``process_std``), or ``w`` does not
        have ``nw`` finite entries.
    """

    def __init__(
        self,
        problem: Problem,
        *,
        measurement_std: Any,
        process_std: Any,
        initial_std: Any,
        w: Any = None,
    ) -> None:
        if not isinstance(problem, Problem):
            raise TypeError(f"problem must be a snmpc.Problem, got {type(problem).__name__}")
        if not problem.has_outputs:
            raise ValueError(
                f"problem {problem.name!r} has no outputs, so nothing to filter: give it "
                "outputs and an output_map, or use StateFeedback (the exact state)"
            )
        self.problem = problem
        self.w = problem.w_nominal.copy() if w is None else problem.check_parameters(w, "w")
        self.measurement_std = _as_std(
            "measurement_std", measurement_std, problem.output_names, "output", zero=False
        )
        self.process_std = _as_std("process_std", process_std, problem.states, "state", zero=True)
        self.initial_std = _as_std("initial_std", initial_std, problem.states, "state", zero=False)
        self._R = np.diag(self.measurement_std**2)
        self._Q = np.diag(self.process_std**2)
        self._P0 = np.diag(self.initial_std**2)
        self._predict, self._measure = _linearizations(problem)
        self._x: np.ndarray | None = None  # the latest estimate; None before reset
        self._t: float | None = None  # the time of the latest estimate; None before the first
        self.covariance = self._P0.copy()
        self._clear_innovation()

    def _clear_innovation(self) -> None:
        ny = self.problem.ny
        self.innovation = np.full(ny, np.nan)
        self.innovation_covariance = np.full((ny, ny), np.nan)

    def reset(self, x0: Any, seed: Any = None) -> None:
        """Start a run from the prior ``N(x0, diag(initial_std**2))``.

        Parameters
        ----------
        x0 : array_like, shape (nx,)
            Prior mean of the state at the first measurement.
        seed : int, SeedSequence or None, optional
            Checked and unused: the filter draws nothing.

        Raises
        ------
        TypeError
            If ``x0`` is not numeric or ``seed`` is not a seed.
        ValueError
            If ``x0`` does not have ``nx`` finite entries.
        """
        p = self.problem
        x0 = p.check_state(x0, "x0")
        _check_seed(seed)
        self._x = x0
        self._t = None
        self.covariance = self._P0.copy()
        self._clear_innovation()

    def estimate(self, y: Any, u: Any, t: Any) -> np.ndarray:
        """Predict over the period that ended at ``t``, correct with ``y``, return the state.

        Parameters
        ----------
        y : array_like, shape (ny,)
            The measurement at ``t``.
        u : array_like, shape (nu,), or None
            The input held over the period that ended at ``t``, inside the input bounds;
            ``None`` at the first call after :meth:`reset` (the prior is then corrected
            without a prediction). The output map is evaluated with it (at the first
            call, with the problem's default previous input).
        t : float
            Time of the measurement: one sampling period after the previous call's.
            The signals of the period that ended are those of the period starting at
            the previous call's time; the output map's, those starting at ``t``.

        Returns
        -------
        ndarray, shape (nx,)
            The estimate at ``t`` (a copy).

        Raises
        ------
        RuntimeError
            If :meth:`reset` was not called first.
        TypeError
            If ``y``, ``u`` or ``t`` is not numeric.
        ValueError
            If ``y`` does not have ``ny`` finite entries; ``u`` is ``None`` after the
            first call, given at the first, has the wrong length, a value that is not
            finite or outside its bounds; or ``t`` is not finite or not one sampling
            period after the previous call's time.
        FloatingPointError
            If the model's prediction or output from the estimate is not finite; the
            filter is then left as it was before the call.
        """
        if self._x is None:
            raise RuntimeError("call reset(x0, seed) before estimate(y, u, t)")
        p = self.problem
        y = as_finite_vector("y", y, p.ny)
        t = check_real("t", t)
        if self._t is None:
            if u is not None:
                raise ValueError(
                    f"u must be None at the first estimate after reset (no input was held "
                    f"before it), got {short_repr(u)}"
                )
            x_pred, P_pred = self._x, self.covariance
            u_out = p.default_previous_input()
        else:
            u_out = _check_input(p, u, t)
            if abs(t - self._t - p.tau) > _PERIOD_RTOL * p.tau:
                raise ValueError(
                    f"t={t} is {t - self._t:g} after the previous estimate's t={self._t}, not "
                    f"one sampling period tau={p.tau}: estimate once per period"
                )
            s_prev = p.signal_values(self._t, 1)[0]
            x_next, A = self._predict(self._x, u_out, self.w, s_prev)
            x_pred = np.asarray(x_next).reshape(-1)
            A = np.asarray(A)
            _check_finite("the model's step", x_pred, self._x, u_out, A)
            P_pred = A @ self.covariance @ A.T + self._Q
        y_pred, C = self._measure(x_pred, u_out, self.w, p.signal_values(t, 1)[0])
        y_pred = np.asarray(y_pred).reshape(-1)
        C = np.asarray(C)
        _check_finite("the output map", y_pred, x_pred, u_out, C)
        S = C @ P_pred @ C.T + self._R
        S = (S + S.T) / 2
        innovation = y - y_pred
        gain = linalg.cho_solve(linalg.cho_factor(S), C @ P_pred).T  # P C' S^-1, S > 0
        x_new = x_pred + gain @ innovation
        joseph = np.eye(p.nx) - gain @ C
        P_new = joseph @ P_pred @ joseph.T + gain @ self._R @ gain.T
        self._x, self._t = x_new, t
        self.covariance = (P_new + P_new.T) / 2
        self.innovation, self.innovation_covariance = innovation, S
        return x_new.copy()

    def __repr__(self) -> str:
        return (
            f"ExtendedKalmanFilter(problem={self.problem.name!r}, "
            f"measurement_std={self.measurement_std.tolist()}, "
            f"process_std={self.process_std.tolist()}, initial_std={self.initial_std.tolist()}, "
            f"w={self.w.tolist()})"
        )


class StateFeedback(_FollowsSignals):
    """The measurement is the state: the loop of a problem that measures its state exactly.

    For a problem without outputs the closed loop passes the plant's state as ``y``;
    for one whose outputs are its states (``y = x``, in their order) it passes the
    measured outputs, returned as they are, noise included.

    Parameters
    ----------
    problem : Problem
        A problem without outputs or whose output map is the identity of its states.

    Raises
    ------
    TypeError
        If ``problem`` is not a :class:`Problem`.
    ValueError
        If the problem's outputs are not its states.
    """

    def __init__(self, problem: Problem) -> None:
        if not isinstance(problem, Problem):
            raise TypeError(f"problem must be a snmpc.Problem, got {type(problem).__name__}")
        if problem.has_outputs and not _outputs_are_states(problem):
            raise ValueError(
                f"StateFeedback returns the measurement as the state, but the outputs "
                f"{list(problem.output_names)} of problem {problem.name!r} are not its states "
                f"{list(problem.states)}: use ExtendedKalmanFilter or an estimator of your own"
            )
        self.problem = problem
        self._t: float | None = None

    def reset(self, x0: Any, seed: Any = None) -> None:
        """Start a run; the prior is checked and not used.

        Parameters
        ----------
        x0 : array_like, shape (nx,)
            Prior mean of the state (the measurement replaces it).
        seed : int, SeedSequence or None, optional
            Checked and unused: nothing is drawn.

        Raises
        ------
        TypeError
            If ``x0`` is not numeric or ``seed`` is not a seed.
        ValueError
            If ``x0`` does not have ``nx`` finite entries.
        """
        self.problem.check_state(x0, "x0")
        _check_seed(seed)
        self._t = None

    def estimate(self, y: Any, u: Any, t: Any) -> np.ndarray:
        """Return the measurement as the state.

        Parameters
        ----------
        y : array_like, shape (nx,)
            The measured state at ``t``.
        u : array_like, shape (nu,), or None
            The input held over the period that ended at ``t`` (checked, unused);
            ``None`` at the first call.
        t : float
            Time of the measurement (checked, unused).

        Returns
        -------
        ndarray, shape (nx,)
            A float copy of ``y``.

        Raises
        ------
        TypeError
            If ``y``, ``u`` or ``t`` is not numeric.
        ValueError
            If ``y`` does not have ``nx`` finite entries, ``t`` is not finite, or ``u``
            is given and has the wrong length, a value that is not finite or outside
            its bounds.
        """
        x = self.problem.check_state(y, "y")
        t = check_real("t", t)
        if u is not None:
            _check_input(self.problem, u, t)
        self._t = t
        return x

    def __repr__(self) -> str:
        return f"StateFeedback(problem={self.problem.name!r})"


def _linearizations(problem: Problem) -> tuple[ca.Function, ca.Function]:
    """The step and the output with their Jacobians in the state, as CasADi Functions.

    Of ``(x, u, w, p)``, the signals ``p`` apart from the parameters ``w``. On SX symbols
    when the problem's functions are SX (the step and the output are then expanded into
    one expression graph each, the cheapest to evaluate), else on MX.
    """
    step, output = problem.step, problem.output
    sym = ca.SX if step.is_a("SXFunction") and output.is_a("SXFunction") else ca.MX
    x, u, w, s = _symbols(problem, sym)
    wp = problem.stage_parameters(w, s)
    x_next, y = step(x, u, wp), output(x, u, wp)
    names = ["x", "u", "w", "p"]
    predict = ca.Function(
        "ekf_predict", [x, u, w, s], [x_next, ca.jacobian(x_next, x)], names, ["x_next", "A"]
    )
    measure = ca.Function("ekf_output", [x, u, w, s], [y, ca.jacobian(y, x)], names, ["y", "C"])
    return predict, measure


def _symbols(problem: Problem, sym: type) -> list[Any]:
    """Symbols of the state, the input, the parameters and the signals."""
    sizes = (problem.nx, problem.nu, problem.nw, problem.n_signals)
    return [sym.sym(n, k) for n, k in zip(("x", "u", "w", "p"), sizes, strict=True)]


def _outputs_are_states(problem: Problem) -> bool:
    """Whether ``output(x, u, w, p) == x`` for every argument (an identity map).

    The output is affine with the Jacobian ``[I 0]`` and zero at zero exactly when it is
    ``x``; the Jacobian is checked to depend on no argument, then evaluated.
    """
    if problem.ny != problem.nx:
        return False
    sym = ca.SX if problem.output.is_a("SXFunction") else ca.MX
    args = _symbols(problem, sym)
    x, u, w, s = args
    y = problem.output(x, u, problem.stage_parameters(w, s))
    z = ca.vertcat(*args)
    jac = ca.jacobian(y, z)
    if ca.depends_on(jac, z):
        return False
    check = ca.Function("identity", [z], [y, jac])
    y0, j0 = (np.asarray(v) for v in check(np.zeros(z.numel())))
    expected = np.hstack([np.eye(problem.nx), np.zeros((problem.nx, z.numel() - problem.nx))])
    return bool(np.all(y0 == 0) and np.array_equal(j0, expected))


def _as_std(name: str, value: Any, labels: tuple[str, ...], kind: str, *, zero: bool) -> np.ndarray:
    """Standard deviations, one per label (a scalar for all), finite and > 0 (>= 0)."""
    n = len(labels)
    arr = as_finite_vector(name, [value] * n if np.ndim(value) == 0 else value, n)
    bad = np.flatnonzero(arr < 0 if zero else arr <= 0)
    if bad.size:
        j = int(bad[0])
        bound = ">= 0" if zero else "> 0"
        raise ValueError(
            f"{name}[{j}]={arr[j]} (of {kind} {labels[j]!r}) must be {bound}: it is a "
            "standard deviation"
        )
    return arr


def _check_input(problem: Problem, u: Any, t: float) -> np.ndarray:
    if u is None:
        raise ValueError(
            f"u is None at t={t}: after the first estimate, give the input held over the "
            "period that ended"
        )
    u = as_finite_vector("u", u, problem.nu)
    return problem.check_inputs(u[None, :])[0]


def _check_seed(seed: Any) -> None:
    try:
        np.random.default_rng(seed)
    except (TypeError, ValueError):
        raise TypeError(
            f"seed must be None, a non-negative integer or a numpy SeedSequence, got {seed!r}"
        ) from None


def _check_finite(what: str, value: np.ndarray, x: np.ndarray, u: np.ndarray, jac: Any) -> None:
    if not (np.all(np.isfinite(value)) and np.all(np.isfinite(jac))):
        raise FloatingPointError(
            f"{what} from the estimate x={x.tolist()} with u={u.tolist()} is not finite: "
            f"{value.tolist()}"
        )
