"""The NLP forms of the scenario problem, built apart from any solver.

One problem with ``n_s`` scenario predictions that share a single input sequence. The
deterministic problem of the paper (its Section 3.1, solved for each sample) is the case
``n_s = 1`` with a quadratic slack penalty; the stochastic one (its Section 3.4) is
``n_s = n_cl`` with a linear penalty and per-scenario constraint margins. The state, the scenarios'
parameters, weights and margins are NLP parameters, so a new problem instance is a
re-solve, never a rebuild.

Two forms of the same problem, whose cost and constraints are the very same expressions
(both are built by :meth:`MultipleShootingForm._objective_and_constraints`):

* :class:`MultipleShootingForm` -- decision vector ``z = (vec U, vec X_1 .. X_ns, mu)``
  (scaled inputs, scaled shooting states of every scenario, slack), the dynamics as
  defect constraints, its bounds and its parameter vector;
* :class:`CondensedForm` -- ``z = (vec U, mu)``, the states substituted by the
  predictor's rollout, finite state bounds as constraints; with it the slack-eliminated
  objective, which every solver of the problem minimizes.

Nothing here solves: the solvers (``snmpc._solvers``) take a form and an
:class:`Instance` of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from ._problem import Problem
from ._validation import check_choice, check_nonnegative_real, check_positive_int

__all__ = [
    "StagewiseForm",
    "CondensedForm",
    "FAST_MAX_VIOLATION",
    "Guess",
    "Instance",
    "MultipleShootingForm",
    "PenaltyForm",
    "SlackMode",
]

SlackMode = Literal["scalar", "vector", "stepwise"]
PenaltyForm = Literal["quadratic", "linear"]

#: Largest constraint violation (scaled units) at which an SQP result is accepted, and
#: at which inputs count as feasible for :meth:`CondensedForm.objective`.
FAST_MAX_VIOLATION = 1e-8


class Buffered:
    """A CasADi Function called through preallocated arrays (``Function.buffer``).

    A call from Python converts every argument and result, much of what a call of a
    small function costs; through the buffer nothing is converted (benchmarks/README.md,
    "What each lever measured"). Dense inputs and outputs only; :attr:`res` holds views
    of the results, valid until the next call.
    """

    def __init__(self, f: ca.Function) -> None:
        dense = all(f.sparsity_in(i).is_dense() for i in range(f.n_in())) and all(
            f.sparsity_out(i).is_dense() for i in range(f.n_out())
        )
        if not dense:  # pragma: no cover - every function buffered here is dense
            raise ValueError(f"{f.name()} has a sparse input or output")
        self.function = f
        self._buf, self._eval = f.buffer()
        self.args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def set(self, *args: np.ndarray | None) -> None:
        """Write the inputs (column-major nonzeros; ``None`` keeps the current value)."""
        for dst, src in zip(self.args, args, strict=False):
            if src is not None:
                dst[:] = np.ravel(src)

    def __call__(self, *args: np.ndarray | None) -> list[np.ndarray]:
        """Evaluate at ``args`` (as :meth:`set`) and return the results."""
        self.set(*args)
        self._eval()
        return self.res

    def stats(self) -> dict[str, Any]:
        """The statistics of the last call."""
        return self._buf.stats()


@dataclass(frozen=True, kw_only=True)
class Guess:
    """A primal initial guess in physical units.

    Parameters
    ----------
    u : ndarray, shape (N, nu)
        Input sequence.
    x : ndarray, shape (n_s, N+1, nx)
        Predicted states at each scenario, ``x[:, 0]`` being the initial state; a
        single scenario is repeated for a transcription with more. With no scenario
        (shape ``(0, N+1, nx)``) the states are the rollout of ``u`` at each scenario,
        computed only if a solver needs them (the condensed SQP does not).
    slack : ndarray, optional
        Slack values; zero when omitted or of another size than the NLP's.
    extra : dict of str to ndarray, optional
        Solver warm-start data, ``lam_x0`` and ``lam_g0`` (the multipliers of the
        multiple-shooting NLP), passed to IPOPT when present.
    """

    u: np.ndarray
    x: np.ndarray
    slack: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def shifted(self, steps: int) -> Guess:
        """Drop the first ``steps`` periods and repeat the last input and state.

        Parameters
        ----------
        steps : int
            Sampling periods elapsed since the guess was made; ``<= 0`` returns the
            guess itself.

        Returns
        -------
        Guess
            The shifted inputs, states and the same slack, without ``extra`` (the
            multipliers belong to the unshifted problem).
        """
        if steps <= 0:
            return self
        n = self.u.shape[0]
        k = min(steps, n)
        u = np.concatenate([self.u[k:], np.repeat(self.u[-1:], k, axis=0)], axis=0)
        x = np.concatenate([self.x[:, k:], np.repeat(self.x[:, -1:], k, axis=1)], axis=1)
        return Guess(u=u, x=x, slack=self.slack)


@dataclass(frozen=True)
class Instance:
    """One instance of a form: the state, the scenarios and the NLP parameter vector.

    Parameters
    ----------
    x : ndarray, shape (nx,)
        Initial state.
    W : ndarray, shape (n_s, nw)
        Parameters of each scenario.
    par : ndarray
        The NLP parameter vector (:meth:`MultipleShootingForm.parameters`).
    u_prev : ndarray, shape (nu,)
        Input applied before the first period.
    """

    x: np.ndarray
    W: np.ndarray
    par: np.ndarray
    u_prev: np.ndarray


class _Bounded:
    """The bounds of a form's decision vector and constraints, read-only (copies)."""

    _lbz: np.ndarray
    _ubz: np.ndarray
    _lbg: np.ndarray
    _ubg: np.ndarray

    @property
    def lbz(self) -> np.ndarray:
        """Lower bounds of ``z`` (scaled; a copy)."""
        return self._lbz.copy()

    @property
    def ubz(self) -> np.ndarray:
        """Upper bounds of ``z`` (scaled; a copy)."""
        return self._ubz.copy()

    @property
    def lbg(self) -> np.ndarray:
        """Lower bounds of the constraints ``g`` (a copy)."""
        return self._lbg.copy()

    @property
    def ubg(self) -> np.ndarray:
        """Upper bounds of the constraints ``g`` (a copy)."""
        return self._ubg.copy()

    @property
    def bounds(self) -> dict[str, np.ndarray]:
        """``lbx``, ``ubx``, ``lbg`` and ``ubg`` as ``nlpsol`` takes them (copies)."""
        return {"lbx": self.lbz, "ubx": self.ubz, "lbg": self.lbg, "ubg": self.ubg}


class MultipleShootingForm(_Bounded):
    """The multiple-shooting NLP over ``n_scenarios`` predictions sharing one input sequence.

    Built once from the problem: CasADi expressions, decision vector layout, bounds,
    parameter vector and scaling; no solver. Its decision vector is
    ``z = (vec U, vec X_1, ..., vec X_ns, mu)``: the scaled inputs ``u / u_scale``
    period by period, the scaled states ``x(1..N) / x_scale`` of each scenario, and the
    slack. :attr:`condensed` gives the condensed form of the same problem.

    Parameters
    ----------
    problem : Problem
        The optimal control problem.
    n_scenarios : int
        Number of parallel predictions (1 for the deterministic problem).
    rho : float
        Slack penalty weight (>= 0).
    penalty : {"quadratic", "linear"}
        ``rho * sum(mu**2)`` or ``rho * sum(mu)``.
    slack : {"scalar", "vector", "stepwise"}, default "vector"
        One slack shared by every constraint component, one per component, or one per
        prediction step.
    """

    def __init__(
        self,
        problem: Problem,
        *,
        n_scenarios: int,
        rho: float,
        penalty: PenaltyForm,
        slack: SlackMode = "vector",
    ) -> None:
        if not isinstance(problem, Problem):
            raise TypeError(f"problem must be a snmpc.Problem, got {type(problem).__name__}")
        self.problem = problem
        self.n_scenarios = check_positive_int("n_scenarios", n_scenarios)
        self.rho = check_nonnegative_real("rho", rho)
        self.penalty = check_choice("penalty", penalty, ("quadratic", "linear"))
        self.slack_mode = check_choice("slack", slack, ("scalar", "vector", "stepwise"))
        self._build()

    # -- construction ------------------------------------------------------------------
    def _objective_and_constraints(
        self,
        U: ca.SX,
        mu: ca.SX,
        x0: ca.SX,
        W: ca.SX,
        prob: ca.SX,
        margin: ca.SX,
        u_prev: ca.SX,
        X: list[ca.SX] | None,
    ) -> tuple[ca.SX, list[ca.SX], list[np.ndarray], list[np.ndarray]]:
        """Cost and constraints of the NLP, in the multiple-shooting or the condensed form.

        With ``X`` (one ``(nx, N)`` block of scaled shooting states per scenario), the
        states are decision variables and the dynamics defects are constraints; with
        ``X=None`` each state is the predictor's step from the previous one, and
        finite state bounds become constraints. Cost, path constraints, margins and
        slack are the same expressions in both forms. ``u_prev`` is the input applied
        before the first period (physical units), seen by a stage cost with a move
        penalty only.
        """
        p = self.problem
        N, ns, nx, nc = p.horizon, self.n_scenarios, p.nx, p.nc
        xs, us = p.x_scale, p.u_scale
        if self.slack_mode == "stepwise":  # step k's slack relaxes all of step k's rows
            mu_step = [ca.repmat(mu[k], nc, 1) for k in range(N)] if nc else []
        else:
            mu_c = ca.repmat(mu, nc, 1) if self.n_slack == 1 else mu
            mu_step = [mu_c] * N
        x_bounded = np.flatnonzero(np.isfinite(p.x_lb) | np.isfinite(p.x_ub))
        g_parts: list[ca.SX] = []
        lbg: list[np.ndarray] = []
        ubg: list[np.ndarray] = []
        cost = ca.SX(0)
        at = self.stage_parameters
        for s in range(ns):
            w = W[:, s]
            xk = x0
            J = ca.SX(0)
            for k in range(N):
                uk = U[:, k] * us
                uk_prev = u_prev if k == 0 else U[:, k - 1] * us
                if X is None:
                    xn = p.step(xk, uk, at(w, k))
                    if x_bounded.size:
                        g_parts.append(xn[x_bounded.tolist()] / xs[x_bounded])
                        lbg.append(p.x_lb[x_bounded] / xs[x_bounded])
                        ubg.append(p.x_ub[x_bounded] / xs[x_bounded])
                else:
                    xn = X[s][:, k] * xs
                    g_parts.append((p.step(xk, uk, at(w, k)) - xn) / xs)
                    lbg.append(np.zeros(nx))
                    ubg.append(np.zeros(nx))
                J += p.stage(xn, uk, at(w, k + 1), uk_prev)
                if nc:
                    g_parts.append(p.constraints(xn, uk, at(w, k + 1)) + margin[:, s] - mu_step[k])
                    lbg.append(np.full(nc, -np.inf))
                    ubg.append(np.zeros(nc))
                xk = xn
            J += p.terminal(xk, at(w, N))
            cost += prob[s] * J
        if self.n_slack:
            cost += self.rho * (ca.sumsqr(mu) if self.penalty == "quadratic" else ca.sum1(mu))
        return cost, g_parts, lbg, ubg

    def stage_parameters(self, w: ca.SX, k: int) -> ca.SX:
        """What the model functions take at time index ``k`` (0 .. N) of scenario ``w``.

        A scenario's column is ``(w, p(t_0), ..., p(t_N), d(t_0), ..., d(t_{N-1}))``
        with the known signals ``p`` and the disturbances ``d``, so that every NLP form
        and solver sees one parameter column per scenario; this picks
        ``(w, p(t_k), d(t_k))`` (the last period's ``d`` at ``k = N``, where only a
        terminal cost reads the column, and not the disturbances). Without signals
        and disturbances it is ``w``.

        Parameters
        ----------
        w : casadi.SX, shape (nw_ext,)
            A scenario's parameter column.
        k : int
            Time index, 0 .. N.

        Returns
        -------
        casadi.SX, shape (nw + n_signals + n_disturbances,)
            The parameters, the signals at ``t_k``, then the disturbances over period
            ``k``.
        """
        p = self.problem
        if self.nw_ext == p.nw:
            return w
        nw, n, nd, N = p.nw, p.n_signals, p.n_disturbances, p.horizon
        parts = [w[:nw]]
        if n:
            parts.append(w[nw + k * n : nw + (k + 1) * n])
        if nd:
            j = nw + n * (N + 1) + min(k, N - 1) * nd
            parts.append(w[j : j + nd])
        return ca.vertcat(*parts)

    def scenarios(self, W: Any, signals: Any = None) -> np.ndarray:
        """The scenarios' parameter columns: each row of ``W``, the signals, the disturbances.

        Parameters
        ----------
        W : array_like, shape (n, nw) or (n, nw + N * n_disturbances)
            Parameters of each scenario, each followed by its disturbance sequence over
            the horizon where it has one (a controller told their distribution); the
            problem's nominal disturbances where not.
        signals : array_like, shape (N+1, n_signals), optional
            The known signals at ``t_0 .. t_N`` (``Problem.signal_values``); a
            problem with signals needs them.

        Returns
        -------
        ndarray, shape (n, nw_ext)
            ``W`` itself without signals and disturbances.

        Raises
        ------
        ValueError
            If ``W`` has another width, or the signals are missing or of another shape.
        """
        p = self.problem
        W = np.atleast_2d(np.asarray(W, float))
        if self.nw_ext == p.nw or W.shape[1] == self.nw_ext:  # nothing to add, or added
            return W
        N, nd = p.horizon, p.n_disturbances
        widths = (p.nw, p.nw + nd * N) if nd else (p.nw,)
        if W.shape[1] not in widths:
            raise ValueError(
                f"scenarios must have {' or '.join(map(str, widths))} columns (parameters"
                f"{', then disturbances over the horizon' if nd else ''}), got {W.shape[1]}"
            )
        parts = [W[:, : p.nw]]
        if p.n_signals:
            if signals is None:
                raise ValueError(
                    f"the problem has signals {list(p.signal_names)}: give their values "
                    "over the horizon (signals=problem.signal_values(t, N + 1))"
                )
            P = np.asarray(signals, float)
            if P.shape != (N + 1, p.n_signals):
                raise ValueError(f"signals must have shape ({N + 1}, {p.n_signals}), got {P.shape}")
            parts.append(np.tile(P.reshape(1, -1), (W.shape[0], 1)))
        if nd:
            parts.append(
                W[:, p.nw :] if W.shape[1] > p.nw
                else np.tile(p.d_nominal, (W.shape[0], N))
            )  # fmt: skip
        return np.hstack(parts)

    def _build(self) -> None:
        p = self.problem
        #: Width of a scenario's parameter column: ``nw``, the signals over the horizon,
        #: and the disturbances of its periods.
        self.nw_ext = p.nw + p.n_signals * (p.horizon + 1) + p.n_disturbances * p.horizon
        N, ns, nx, nu, nw, nc = p.horizon, self.n_scenarios, p.nx, p.nu, self.nw_ext, p.nc
        self.n_slack = 0 if nc == 0 else {"scalar": 1, "vector": nc, "stepwise": N}[self.slack_mode]
        xs, us = p.x_scale, p.u_scale

        U = ca.SX.sym("U", nu, N)
        X = [ca.SX.sym(f"X{s}", nx, N) for s in range(ns)]  # x(1..N), scaled
        mu = ca.SX.sym("mu", self.n_slack)
        x0 = ca.SX.sym("x0", nx)
        W = ca.SX.sym("W", nw, ns)
        prob = ca.SX.sym("p", ns)
        margin = ca.SX.sym("m", nc, ns)
        # The previous input is an NLP parameter only where the stage cost sees it, so
        # that every other problem keeps exactly its NLP (and its compiled solver).
        u_prev = ca.SX.sym("u_prev", nu) if p.uses_previous_input else ca.SX.zeros(nu)

        z = ca.vertcat(ca.vec(U), *[ca.vec(Xs) for Xs in X], mu)
        par = ca.vertcat(x0, ca.vec(W), prob, ca.vec(margin))
        if p.uses_previous_input:
            par = ca.vertcat(par, u_prev)
        # The cost and constraints of this form are built at their first use
        # (:meth:`_shooting`): only a solver of this form needs them, and the fast path
        # solves the condensed form unless it falls back.
        self._X, self._z = X, z
        self._shot: tuple[dict[str, ca.SX], np.ndarray, np.ndarray] | None = None

        x_lb = np.where(np.isfinite(p.x_lb), p.x_lb / xs, -np.inf)
        x_ub = np.where(np.isfinite(p.x_ub), p.x_ub / xs, np.inf)
        self._lbz = np.concatenate(
            [np.tile(p.u_lb / us, N), np.tile(x_lb, N * ns), np.zeros(self.n_slack)]
        )
        self._ubz = np.concatenate(
            [np.tile(p.u_ub / us, N), np.tile(x_ub, N * ns), np.full(self.n_slack, np.inf)]
        )
        self._nz = z.numel()
        self._sym = (U, mu, x0, W, prob, margin, u_prev, par)
        self._condensed: CondensedForm | None = None
        self._stagewise: StagewiseForm | None = None

        # Single-shooting rollout of the predictor: J* and g* are *defined* as J(u*, w)
        # and g(u*, w), so they are evaluated on the prediction from x, not on the
        # shooting variables, which differ from it when a solve stops early.
        x0r = ca.SX.sym("x0", nx)
        Ur = ca.SX.sym("U", nu, N)
        wr = ca.SX.sym("w", nw)
        upr = ca.SX.sym("u_prev", nu)
        xk = x0r
        Jr = ca.SX(0)
        traj = [x0r]
        cons = []
        at = self.stage_parameters
        for k in range(N):
            xk = p.step(xk, Ur[:, k], at(wr, k))
            traj.append(xk)
            Jr += p.stage(xk, Ur[:, k], at(wr, k + 1), upr if k == 0 else Ur[:, k - 1])
            cons.append(p.constraints(xk, Ur[:, k], at(wr, k + 1)))
        Jr += p.terminal(xk, at(wr, N))
        C = ca.horzcat(*cons) if nc else ca.SX(0, N)
        self.rollout = ca.Function(
            "rollout",
            [x0r, Ur, wr, upr],
            [ca.horzcat(*traj), Jr, C],
            ["x0", "U", "w", "u_prev"],
            ["X", "J", "C"],
        )
        # The same rollout at every scenario in one call (the rollout inlined n_s
        # times: the same operations, so the same values as n_s calls of it).
        Wr = ca.SX.sym("W", nw, ns)
        per = [self.rollout(x0r, Ur, Wr[:, s], upr) for s in range(ns)]
        self.rollout_all = ca.Function(
            "rollout_all",
            [x0r, Ur, Wr, upr],
            [
                ca.horzcat(*[r[0] for r in per]),
                ca.horzcat(*[r[1] for r in per]),
                ca.horzcat(*[r[2] for r in per]),
            ],
        )
        self._rollout_buf = Buffered(self.rollout_all)

    def _shooting(self) -> tuple[dict[str, ca.SX], np.ndarray, np.ndarray]:
        """The NLP of this form with its constraint bounds, built at the first call."""
        if self._shot is None:
            U, mu, x0, W, prob, margin, u_prev, par = self._sym
            cost, g_parts, lbg, ubg = self._objective_and_constraints(
                U, mu, x0, W, prob, margin, u_prev, self._X
            )
            nlp = {"x": self._z, "p": par, "f": cost, "g": ca.vertcat(*g_parts)}
            self._shot = (
                nlp,
                np.concatenate(lbg) if lbg else np.zeros(0),
                np.concatenate(ubg) if ubg else np.zeros(0),
            )
        return self._shot

    # -- read-only accessors -----------------------------------------------------------
    @property
    def nlp(self) -> dict[str, ca.SX]:
        """The NLP as ``nlpsol`` takes it: ``x`` (z), ``p``, ``f`` and ``g``."""
        return dict(self._shooting()[0])

    @property
    def lbg(self) -> np.ndarray:
        """Lower bounds of the constraints ``g`` (a copy)."""
        return self._shooting()[1].copy()

    @property
    def ubg(self) -> np.ndarray:
        """Upper bounds of the constraints ``g`` (a copy)."""
        return self._shooting()[2].copy()

    @property
    def n_z(self) -> int:
        """Length of the decision vector."""
        return self._nz

    @property
    def condensed(self) -> CondensedForm:
        """The condensed form of the same problem (built on first use, then kept)."""
        if self._condensed is None:
            self._condensed = CondensedForm(self)
        return self._condensed

    @property
    def stagewise(self) -> StagewiseForm:
        """The same problem ordered stage by stage, for structure-exploiting solvers.

        Built on first use, then kept; see :class:`StagewiseForm`.
        """
        if self._stagewise is None:
            self._stagewise = StagewiseForm(self)
        return self._stagewise

    # -- instances and guesses ---------------------------------------------------------
    def parameters(
        self,
        x: np.ndarray,
        W: np.ndarray,
        weights: np.ndarray,
        margins: np.ndarray,
        u_prev: np.ndarray | None = None,
    ) -> np.ndarray:
        """The NLP parameter vector of an instance.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        W : ndarray, shape (n_s, nw)
            Parameters of each scenario.
        weights : ndarray, shape (n_s,)
            Scenario probabilities.
        margins : ndarray, shape (n_s, nc)
            Constraint tightening of each scenario.
        u_prev : ndarray, shape (nu,), optional
            Input applied before the first period (a parameter only where the stage
            cost sees it).

        Returns
        -------
        ndarray
            ``(x, vec W^T, weights, vec margins^T[, u_prev])``.
        """
        # vec() of the (nw, n_s) and (nc, n_s) symbols stacks columns, i.e. scenarios,
        # which is the row-major flattening of the (n_s, nw) and (n_s, nc) arrays.
        parts = [x, W.reshape(-1), weights, np.asarray(margins, float).reshape(-1)]
        if self.problem.uses_previous_input:
            parts.append(self.problem.check_previous_input(u_prev))
        return np.concatenate(parts)

    def instance(
        self,
        x: np.ndarray,
        w: np.ndarray,
        *,
        weights: np.ndarray,
        margins: np.ndarray,
        u_prev: np.ndarray | None = None,
        signals: np.ndarray | None = None,
    ) -> Instance:
        """An :class:`Instance` to hand to a solver.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        w : ndarray, shape (n_s, nw)
            Parameters of each scenario.
        weights : ndarray, shape (n_s,)
            Scenario probabilities.
        margins : ndarray, shape (n_s, nc)
            Constraint tightening of each scenario.
        u_prev : ndarray, shape (nu,), optional
            Input applied before the first period;
            :meth:`Problem.default_previous_input` when omitted.
        signals : ndarray, shape (N+1, n_signals), optional
            The known signals over the horizon (needed where the problem has them).

        Returns
        -------
        Instance
            The state, the scenarios, the parameter vector and ``u_prev``.
        """
        p = self.problem
        W = self.scenarios(np.asarray(w, float).reshape(self.n_scenarios, -1), signals)
        u_prev = p.check_previous_input(u_prev)
        return Instance(x, W, self.parameters(x, W, weights, margins, u_prev), u_prev)

    def slack_start(self, guess: Guess) -> np.ndarray:
        """The guess's slack, or zeros when it has none of the right size.

        Parameters
        ----------
        guess : Guess
            A warm start.

        Returns
        -------
        ndarray, shape (n_slack,)
            Starting slack.
        """
        if guess.slack is not None and guess.slack.size == self.n_slack:
            return guess.slack
        return np.zeros(self.n_slack)

    def start(self, instance: Instance, guess: Guess) -> np.ndarray:
        """The guess as a point of this form, inside the bounds.

        Parameters
        ----------
        instance : Instance
            The instance solved (its state and scenarios roll the inputs out when the
            guess has no states).
        guess : Guess
            A warm start.

        Returns
        -------
        ndarray, shape (n_z,)
            ``z0``, clipped to the bounds.
        """
        p = self.problem
        ns = self.n_scenarios
        gx = guess.x
        if gx.shape[0] == 0:  # states left to the rollout of the inputs
            gx = self.predict(instance.x, guess.u, instance.W)[0]
        if gx.shape[0] != ns:  # a deterministic guess reused for several scenarios
            gx = np.repeat(gx[:1], ns, axis=0)
        z0 = np.concatenate(
            [
                (guess.u / p.u_scale).reshape(-1),
                (gx[:, 1:, :] / p.x_scale).reshape(-1),
                self.slack_start(guess),
            ]
        )
        return np.clip(z0, self._lbz, self._ubz)

    def split(self, z: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A point of this form in physical units: inputs, states and slack.

        Parameters
        ----------
        z : ndarray, shape (n_z,)
            A point of the form.
        x : ndarray, shape (nx,)
            The instance's initial state, put first in every prediction.

        Returns
        -------
        u : ndarray, shape (N, nu)
            Inputs, clipped to their bounds (IPOPT relaxes bounds by ~1e-8).
        X : ndarray, shape (n_s, N+1, nx)
            The shooting states of every scenario, ``x`` first.
        slack : ndarray, shape (n_slack,)
            Slack.
        """
        p = self.problem
        N, nu, nx, ns = p.horizon, p.nu, p.nx, self.n_scenarios
        U = np.clip(z[: nu * N].reshape(N, nu) * p.u_scale, p.u_lb, p.u_ub)
        Xs = z[nu * N : nu * N + nx * N * ns].reshape(ns, N, nx) * p.x_scale
        X = np.concatenate([np.broadcast_to(x, (ns, 1, nx)), Xs], axis=1)
        return U, X, z[nu * N + nx * N * ns :].copy()

    def initial_guess(self, x: np.ndarray, w: np.ndarray, signals: Any = None) -> Guess:
        """Inputs at mid-range, states from the rollout of that input at each scenario.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        w : ndarray, shape (nw,) or (n, nw)
            Parameters of each scenario.
        signals : array_like, shape (N+1, n_signals), optional
            The known signals over the horizon (needed where the problem has them).

        Returns
        -------
        Guess
            Mid-range inputs and their predicted states, one prediction per row of
            ``w``.
        """
        p = self.problem
        u_mid = np.clip(0.5 * (p.u_lb + p.u_ub), p.u_lb, p.u_ub)
        U = np.tile(u_mid, (p.horizon, 1))
        return self.guess_from_inputs(x, w, U, signals)

    def guess_from_inputs(
        self, x: np.ndarray, w: np.ndarray, U: np.ndarray, signals: Any = None
    ) -> Guess:
        """A guess that follows the predictor's rollout of ``U`` in every scenario.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        w : ndarray, shape (nw,) or (n, nw)
            Parameters of each scenario.
        U : ndarray, shape (N, nu)
            Input sequence.
        signals : array_like, shape (N+1, n_signals), optional
            The known signals over the horizon (needed where the problem has them).

        Returns
        -------
        Guess
            ``U`` and its predicted states ``(n, N+1, nx)``, without slack.
        """
        w2 = self.scenarios(w, signals)
        if w2.shape[0] == self.n_scenarios:
            return Guess(u=U, x=self.predict(x, U, w2)[0])
        up = self.problem.check_previous_input(None)  # the states do not depend on it
        xs = np.stack([np.asarray(self.rollout(x, U.T, wi, up)[0]).T for wi in w2])
        return Guess(u=U, x=xs)

    def predict(
        self,
        x: np.ndarray,
        U: np.ndarray,
        W: np.ndarray,
        u_prev: np.ndarray | None = None,
        signals: Any = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rollout of ``U`` at every scenario.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        U : ndarray, shape (N, nu)
            Input sequence.
        W : ndarray, shape (n_s, nw)
            Parameters of each scenario.
        u_prev : ndarray, shape (nu,), optional
            Input applied before the first period.
        signals : array_like, shape (N+1, n_signals), optional
            The known signals over the horizon (needed where the problem has them).

        Returns
        -------
        X : ndarray, shape (n_s, N+1, nx)
            Predicted states.
        J : ndarray, shape (n_s,)
            Cost of each scenario, without slack penalty.
        g : ndarray, shape (n_s, nc)
            Each constraint component's maximum over the horizon.
        """
        p = self.problem
        N, ns, nx, nc = p.horizon, self.n_scenarios, p.nx, p.nc
        up = p.check_previous_input(None) if u_prev is None else u_prev
        W = self.scenarios(W, signals)
        # Column-major nonzeros: U.T (nu, N) is U row by row, W.T (nw, n_s) W row by row;
        # X (nx, (N+1) n_s) comes back time step by time step, C (nc, N n_s) likewise.
        Xo, Jo, Co = self._rollout_buf(x, U, W, up)
        X = Xo.reshape(ns, N + 1, nx).copy()
        J = Jo.copy()
        g = Co.reshape(ns, N, nc).max(axis=1) if nc else np.zeros((ns, 0))
        return X, J, g

    def objective(
        self,
        x: np.ndarray,
        w: np.ndarray,
        *,
        weights: np.ndarray,
        margins: np.ndarray,
        u: np.ndarray,
        u_prev: np.ndarray | None = None,
        signals: Any = None,
    ) -> float:
        """The NLP's objective at inputs ``u``, with the slack at its best value for them.

        ``sum_i p_i J(u, w_i) + penalty(mu*)`` where ``mu*`` is the smallest slack that
        satisfies the (tightened) constraints along the rollouts of ``u``: the value
        every solver of this problem minimizes, so a fair measure of how good a
        returned ``u`` is, whatever its solver did with the slack (IPOPT may return a
        slack slightly below zero, within its bound relaxation).

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        w : ndarray, shape (n_s, nw)
            Parameters of each scenario.
        weights : ndarray, shape (n_s,)
            Scenario probabilities.
        margins : ndarray, shape (n_s, nc)
            Constraint tightening of each scenario.
        u : ndarray, shape (N, nu)
            Input sequence.
        u_prev : ndarray, shape (nu,), optional
            Input applied before the first period (see :meth:`instance`).
        signals : array_like, shape (N+1, n_signals), optional
            The known signals over the horizon (needed where the problem has them).

        Returns
        -------
        float
            The objective; ``inf`` if ``u`` violates a state bound on a rollout.
        """
        p = self.problem
        W = self.scenarios(np.asarray(w, float).reshape(self.n_scenarios, -1), signals)
        par = self.parameters(x, W, weights, margins, u_prev)
        phi, viol = self.condensed.objective((np.asarray(u) / p.u_scale).reshape(-1), par)
        return phi if viol <= FAST_MAX_VIOLATION else float("inf")

    def evaluate(
        self,
        x: np.ndarray,
        U: np.ndarray,
        w: np.ndarray,
        u_prev: np.ndarray | None = None,
        signals: Any = None,
    ) -> tuple[float, np.ndarray]:
        """``J(u, w)`` and ``g(u, w)`` (one entry per constraint component) from state ``x``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            Initial state.
        U : ndarray, shape (N, nu)
            Input sequence.
        w : ndarray, shape (nw,)
            Parameters.
        u_prev : ndarray, shape (nu,), optional
            Input applied before the first period (see :meth:`instance`).
        signals : array_like, shape (N+1, n_signals), optional
            The known signals over the horizon (needed where the problem has them).

        Returns
        -------
        cost : float
            ``J(u, w)`` on the rollout, without slack penalty.
        g : ndarray, shape (nc,)
            Each constraint component's maximum over the horizon.
        """
        w = self.scenarios(w, signals)[0]
        _, J, C = self.rollout(x, U.T, w, self.problem.check_previous_input(u_prev))
        C = np.asarray(C)
        g = C.max(axis=1) if C.size else np.zeros(0)
        return float(J), g


class CondensedForm(_Bounded):
    """The condensed NLP in ``z = (vec U, mu)``: the states are the predictor's rollout.

    Built from a :class:`MultipleShootingForm` (its :attr:`~MultipleShootingForm.condensed`)
    with the very same cost and constraint expressions; the finite state bounds become
    constraints. It also holds the slack-eliminated objective ``phi(U)``
    (:meth:`objective`), the value every solver of the problem minimizes.

    Parameters
    ----------
    form : MultipleShootingForm
        The multiple-shooting form it condenses.
    """

    def __init__(self, form: MultipleShootingForm) -> None:
        self.form = form
        p = form.problem
        self.problem = p
        self.n_slack = form.n_slack
        U, mu, x0, W, prob, margin, u_prev, par = form._sym
        cost, g_c, lbg_c, ubg_c = form._objective_and_constraints(
            U, mu, x0, W, prob, margin, u_prev, None
        )
        g = ca.vertcat(*g_c) if g_c else ca.SX(0, 1)
        nU = p.nu * p.horizon
        lbz, ubz, nz = form._lbz, form._ubz, form._nz
        self._lbz = np.concatenate([lbz[:nU], lbz[nz - self.n_slack :]])
        self._ubz = np.concatenate([ubz[:nU], ubz[nz - self.n_slack :]])
        self._lbg = np.concatenate(lbg_c) if lbg_c else np.zeros(0)
        self._ubg = np.concatenate(ubg_c) if ubg_c else np.zeros(0)
        self._build_vertex_check(U, mu, par, cost, g)
        self._nlp = {"x": ca.vertcat(ca.vec(U), mu), "p": par, "f": cost, "g": g}

    def _build_vertex_check(self, U: ca.SX, mu: ca.SX, par: ca.SX, cost: ca.SX, g: ca.SX) -> None:
        """The condensed objective with the slack at its optimum, at many inputs in one call.

        For inputs ``U`` the best slack is ``mu_j = max(0, max of the rows of g that
        contain mu_j, at mu = 0)`` (the penalty grows with ``mu``), so
        ``phi(U) = cost(U, mu*(U))`` is the objective the SQP minimizes, with the slack
        eliminated. Rows without a slack (state bounds) give a violation instead.
        """
        nU = U.numel()
        zero = ca.SX.zeros(self.n_slack)
        g0 = ca.substitute(g, mu, zero)
        pattern = np.asarray(ca.DM(ca.jacobian(g, mu).sparsity(), 1)) != 0
        if pattern.size:
            mu_star = ca.vertcat(
                *[ca.fmax(0, ca.mmax(g0[np.flatnonzero(col).tolist()])) for col in pattern.T]
            )
        else:
            mu_star = zero
        phi = ca.substitute(cost, mu, mu_star)
        free = np.flatnonzero(~pattern.any(axis=1)) if pattern.size else np.arange(g.numel())
        if free.size:
            gf = g0[free.tolist()]
            viol = ca.mmax(ca.fmax(gf - self._ubg[free], self._lbg[free] - gf))
        else:
            viol = ca.SX(0)
        zU = ca.vec(U)
        phi_f = ca.Function("vertex_objective", [zU, par], [phi, viol, mu_star])
        self.vertex_objective = phi_f
        # A few candidates per call (see CondensedSQP); the parameters are shared.
        self.vertex_batch = min(nU, 4)
        self._vertex_map = phi_f.map(self.vertex_batch, [False, True], [False, False, False])
        self._vertex_buf = Buffered(self._vertex_map)
        self._objective_buf = Buffered(phi_f)

    # -- read-only accessors -----------------------------------------------------------
    @property
    def nlp(self) -> dict[str, ca.SX]:
        """The NLP as ``nlpsol`` takes it: ``x`` (``(vec U, mu)``), ``p``, ``f``, ``g``."""
        return dict(self._nlp)

    @property
    def n_z(self) -> int:
        """Length of the decision vector, ``N nu + n_slack``."""
        return self._lbz.size

    # -- evaluations -------------------------------------------------------------------
    def start(self, guess: Guess) -> np.ndarray:
        """The guess's inputs and slack as a point of this form, inside the bounds.

        Parameters
        ----------
        guess : Guess
            A warm start (its states are not used).

        Returns
        -------
        ndarray, shape (n_z,)
            ``z0``, clipped to the bounds.
        """
        u = (guess.u / self.problem.u_scale).reshape(-1)
        z0 = np.concatenate([u, self.form.slack_start(guess)])
        return np.clip(z0, self._lbz, self._ubz)

    def objective(self, zu: np.ndarray, par: np.ndarray) -> tuple[float, float]:
        """The slack-eliminated objective ``phi`` at scaled inputs, and the violation.

        Parameters
        ----------
        zu : ndarray, shape (N nu,)
            Scaled inputs ``vec U``.
        par : ndarray
            The NLP parameter vector.

        Returns
        -------
        phi : float
            ``cost(U, mu*(U))``.
        violation : float
            Largest violation of a constraint the slack does not relax (state bounds).
        """
        phi, viol, _ = self._objective_buf(zu, par)
        return float(phi[0]), float(viol[0])

    def vertex_objectives(
        self, candidates: np.ndarray, par: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`objective` at ``vertex_batch`` scaled input vectors in one call.

        ``vertex_batch``, an attribute of the form, is ``min(N nu, 4)``.

        Parameters
        ----------
        candidates : ndarray, shape (vertex_batch, N nu)
            One scaled input vector per row.
        par : ndarray
            The NLP parameter vector, shared.

        Returns
        -------
        phi, violation : ndarray, shape (vertex_batch,)
            Objective and violation of each candidate (views, valid until the next
            call).
        mu : ndarray, shape (vertex_batch * n_slack,)
            The best slack of each, candidate by candidate.
        """
        phi, viol, mu = self._vertex_buf(candidates, par)
        return phi, viol, mu


class StagewiseForm:
    """The multiple-shooting NLP ordered stage by stage, as fatrop and HPIPM take it.

    Stage ``k`` has the states ``(x_k^1, ..., x_k^ns, v_k, mu_k)`` and, for ``k < N``,
    the controls ``(u_k, s_k)``:

    * ``x_k^s``, the scaled states of every scenario;
    * ``v_k = u_{k-1}`` (scaled as the inputs, ``v_0`` the input applied before the
      first period), only where the stage cost sees the previous input (a move
      penalty), so that its term of step ``k`` stays inside stage ``k``;
    * ``mu_k``, the slack of the modes ``"scalar"`` and ``"vector"``, carried from stage
      to stage by ``mu_{k+1} = mu_k``;
    * ``u_k``, the scaled inputs;
    * ``s_k``, the slack of step ``k`` in the mode ``"stepwise"`` (one per step, shared
      by the components of that step, as in the multiple-shooting form).

    Its constraints are first the dynamics to stage ``k+1`` (``v_{k+1} = u_k`` among
    them), then, at stage 0, ``x_0^s = x0`` and ``v_0 = u_prev``, then its path
    constraints ``c(F(x_k, u_k), u_k) + margin - mu_k <= 0`` (``- s_k`` in the mode
    ``"stepwise"``). The stage cost is written on ``F(x_k, u_k)``, so every term stays
    inside its stage. The same problem as the multiple-shooting form, with the same
    parameter vector (:meth:`MultipleShootingForm.parameters`), the same optima.

    Parameters
    ----------
    form : MultipleShootingForm
        The form it reorders.
    """

    def __init__(self, form: MultipleShootingForm) -> None:
        p = form.problem
        self.form = form
        self.problem = p
        N, ns, nx, nu, nc = p.horizon, form.n_scenarios, p.nx, p.nu, p.nc
        xs, us = p.x_scale, p.u_scale
        stepwise = form.slack_mode == "stepwise" and form.n_slack > 0
        nm = 0 if stepwise else form.n_slack  # slack carried as a state
        nsc = 1 if stepwise else 0  # slack of the step, a control
        nv = nu if p.uses_previous_input else 0
        _, _, x0, W, prob, margin, u_prev, par = form._sym
        X = [[ca.SX.sym(f"x{k}_{s}", nx) for s in range(ns)] for k in range(N + 1)]
        V = [ca.SX.sym(f"v{k}", nv) for k in range(N + 1)]
        M = [ca.SX.sym(f"mu{k}", nm) for k in range(N + 1)]
        U = [ca.SX.sym(f"u{k}", nu) for k in range(N)]
        S = [ca.SX.sym(f"s{k}", nsc) for k in range(N)]
        x_lb = np.where(np.isfinite(p.x_lb), p.x_lb / xs, -np.inf)
        x_ub = np.where(np.isfinite(p.x_ub), p.x_ub / xs, np.inf)
        z: list[ca.SX] = []
        lbz: list[np.ndarray] = []
        ubz: list[np.ndarray] = []
        g: list[ca.SX] = []
        lbg: list[np.ndarray] = []
        ubg: list[np.ndarray] = []
        J = [ca.SX(0) for _ in range(ns)]
        for k in range(N + 1):
            z += [*X[k], V[k], M[k]]
            free = np.full(nx, np.inf)
            # v_k is fixed by its equality (u_prev may lie outside the input bounds):
            # bounds on it would only add barrier terms to fatrop's iterations.
            lbz += [(-free if k == 0 else x_lb)] * ns + [np.full(nv, -np.inf), np.zeros(nm)]
            ubz += [(free if k == 0 else x_ub)] * ns + [np.full(nv, np.inf), np.full(nm, np.inf)]
            if k == N:
                break
            z += [U[k], S[k]]
            lbz += [p.u_lb / us, np.zeros(nsc)]
            ubz += [p.u_ub / us, np.full(nsc, np.inf)]
            uk = U[k] * us
            at = form.stage_parameters
            nxt = [p.step(X[k][s] * xs, uk, at(W[:, s], k)) for s in range(ns)]
            g.append(
                ca.vertcat(*X[k + 1], V[k + 1], M[k + 1])
                - ca.vertcat(*[xn / xs for xn in nxt], *([U[k]] if nv else []), M[k])
            )
            lbg.append(np.zeros(ns * nx + nv + nm))
            ubg.append(np.zeros(ns * nx + nv + nm))
            if k == 0:
                init = [X[0][s] - x0 / xs for s in range(ns)]
                if nv:
                    init.append(V[0] - u_prev / us)
                g.append(ca.vertcat(*init))
                lbg.append(np.zeros(ns * nx + nv))
                ubg.append(np.zeros(ns * nx + nv))
            if stepwise:
                mu_c = ca.repmat(S[k], nc, 1)
            else:
                mu_c = ca.repmat(M[k], nc, 1) if nm == 1 else M[k]
            # Without a move penalty the stage cost ignores its last argument.
            uk_prev = V[k] * us if nv else uk
            for s in range(ns):
                J[s] += p.stage(nxt[s], uk, at(W[:, s], k + 1), uk_prev)
                if nc:
                    g.append(p.constraints(nxt[s], uk, at(W[:, s], k + 1)) + margin[:, s] - mu_c)
                    lbg.append(np.full(nc, -np.inf))
                    ubg.append(np.zeros(nc))
        cost = ca.SX(0)
        for s in range(ns):
            cost += prob[s] * (J[s] + p.terminal(X[N][s] * xs, form.stage_parameters(W[:, s], N)))
        if form.n_slack:
            mu = ca.vertcat(*S) if stepwise else M[N]
            cost += form.rho * (ca.sumsqr(mu) if form.penalty == "quadratic" else ca.sum1(mu))
        self._nlp = {"x": ca.vertcat(*z), "p": par, "f": cost, "g": ca.vertcat(*g)}
        self._lbz, self._ubz = np.concatenate(lbz), np.concatenate(ubz)
        self._lbg, self._ubg = np.concatenate(lbg), np.concatenate(ubg)
        self._nv, self._nm, self._nsc = nv, nm, nsc
        #: Stages and their sizes (states, controls, path constraints), stage 0 to N.
        self.N = N
        self.nx = [ns * nx + nv + nm] * (N + 1)
        self.nu = [nu + nsc] * N + [0]
        self.ng = [ns * nx + nv + ns * nc] + [ns * nc] * (N - 1) + [0]

    @property
    def nlp(self) -> dict[str, ca.SX]:
        """The NLP as ``nlpsol`` takes it: ``x``, ``p``, ``f`` and ``g``, stage by stage."""
        return dict(self._nlp)

    @property
    def bounds(self) -> dict[str, np.ndarray]:
        """``lbx``, ``ubx``, ``lbg`` and ``ubg`` as ``nlpsol`` takes them (copies)."""
        return {
            "lbx": self._lbz.copy(),
            "ubx": self._ubz.copy(),
            "lbg": self._lbg.copy(),
            "ubg": self._ubg.copy(),
        }

    @property
    def equality(self) -> list[bool]:
        """Which constraints are equalities (the dynamics and the initial state)."""
        return [bool(v) for v in self._lbg == self._ubg]

    def start(self, instance: Instance, guess: Guess) -> np.ndarray:
        """The guess as a point of this form, inside the bounds.

        Parameters
        ----------
        instance : Instance
            The instance solved (its ``u_prev`` is ``v_0``).
        guess : Guess
            A warm start (states rolled out from its inputs when it has none).

        Returns
        -------
        ndarray
            ``z0``, clipped to the bounds.
        """
        f, p = self.form, self.problem
        N, ns = p.horizon, f.n_scenarios
        gx = guess.x
        if gx.shape[0] == 0:
            gx = f.predict(instance.x, guess.u, instance.W)[0]
        if gx.shape[0] != ns:
            gx = np.repeat(gx[:1], ns, axis=0)
        gx = gx.copy()
        gx[:, 0] = instance.x
        mu = f.slack_start(guess)
        mu_state = mu if self._nm else np.zeros(0)
        u = guess.u / p.u_scale
        v = np.concatenate([instance.u_prev[None, :] / p.u_scale, u], axis=0)[:, : self._nv]
        parts: list[np.ndarray] = []
        for k in range(N + 1):
            parts += [gx[s, k] / p.x_scale for s in range(ns)] + [v[k], mu_state]
            if k < N:
                parts += [u[k], mu[k : k + self._nsc]]
        return np.clip(np.concatenate(parts), self._lbz, self._ubz)

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A point of this form in physical units.

        Parameters
        ----------
        z : ndarray
            A point of the form.

        Returns
        -------
        u : ndarray, shape (N, nu)
            Inputs, clipped to their bounds.
        X : ndarray, shape (n_s, N+1, nx)
            States of every scenario.
        slack : ndarray, shape (n_slack,)
            The slack as :meth:`MultipleShootingForm.split` orders it: the last stage's
            ``mu_N``, or the ``s_k`` of every step.
        """
        p, ns = self.problem, self.form.n_scenarios
        N, nx, nu = p.horizon, p.nx, p.nu
        nv, nm, nsc = self._nv, self._nm, self._nsc
        n_state = ns * nx + nv + nm
        width = n_state + nu + nsc
        U = np.empty((N, nu))
        X = np.empty((ns, N + 1, nx))
        steps = np.empty(N * nsc)
        for k in range(N + 1):
            at = k * width
            X[:, k] = z[at : at + ns * nx].reshape(ns, nx) * p.x_scale
            if k < N:
                U[k] = z[at + n_state : at + n_state + nu] * p.u_scale
                steps[k * nsc : (k + 1) * nsc] = z[at + n_state + nu : at + width]
        if nsc:
            slack = steps
        else:
            at = N * width + ns * nx + nv
            slack = z[at : at + nm].copy()
        return np.clip(U, p.u_lb, p.u_ub), X, slack
