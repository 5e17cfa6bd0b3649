"""The paper's controller (Figure 1) and the scenario baselines it is compared against.

Every update of a :class:`ClusteredMPC` runs the boxes of Figure 1 in order::

    sampler.sample  ->  BatchSolver.solve  ->  FIFOBuffer.push  ->  select (clustering)
        ->  StochasticNMPC.solve  ->  Plan (first inputs to the plant)

The baselines differ only in the selection step: :class:`FullScenarioMPC` keeps every
buffer sample, :class:`RandomScenarioMPC` draws ``n_cl`` of them, and
:class:`UnsupervisedMPC` clusters on ``w`` instead of on the labels.
"""

from __future__ import annotations

import contextlib
import re
import textwrap
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ._batch import BatchSolver
from ._buffer import BufferData, FIFOBuffer
from ._clustering import (
    ScenarioSet,
    SupervisedClustering,
    UnsupervisedClustering,
    all_scenarios,
    random_scenarios,
)
from ._controller import Plan, _Fallback
from ._problem import Problem
from ._sampling import GaussianSampler, Sampler
from ._stochastic import StochasticNMPC
from ._validation import check_buffer_size, check_positive_int

if TYPE_CHECKING:
    from ._experiment import Settings

__all__ = [
    "ClusteredMPC",
    "FullScenarioMPC",
    "RandomScenarioMPC",
    "UnsupervisedMPC",
    "make_stochastic_controller",
]


_THREADPOOLS: Any = None


def _one_thread() -> contextlib.AbstractContextManager[Any]:
    """Run native code (KMeans' OpenMP loops, BLAS) on one thread inside the block.

    KMeans on a buffer of a few hundred samples gains nothing from threads, and its
    OpenMP threads compete with the batch workers and with other runs on the same cores
    (benchmarks/README.md); joblib's workers of a campaign already run it on one thread.
    """
    global _THREADPOOLS
    if _THREADPOOLS is None:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # pragma: no cover - scikit-learn depends on it
            _THREADPOOLS = False
        else:
            _THREADPOOLS = ThreadpoolController()
    if _THREADPOOLS is False:  # pragma: no cover
        return contextlib.nullcontext()
    return _THREADPOOLS.limit(limits=1)


class ClusteredMPC:
    """Stochastic NMPC by supervised clustering (the paper's controller).

    Parameters
    ----------
    problem : Problem
        The optimal control problem.
    sampler : Sampler, optional
        Draws the ``N_n`` new uncertainties of each update; the paper's multiplicative
        Gaussian with ``sigma = 0.2`` around the nominal values when omitted.
    n_clusters : int, default 3
        ``n_cl``, the number of representatives in the stochastic problem.
    n_samples : int, default 25
        ``N_n``, deterministic problems solved per update.
    buffer_batches : int, default 4
        ``q``; the buffer holds ``n_b = q * N_n`` samples.
    eps_j, eps_g : float, default 0.1
        Confidence parameters of the cost and constraint variance terms.
    rho : float, default 10
        Slack penalty weight, in the batch problems (``rho mu^2``) and in the
        stochastic one (``rho mu``) unless ``batch_rho`` is given.
    batch_rho : float, optional
        Separate slack weight for the batch problems.
    batch_penalty, stochastic_penalty : {"quadratic", "linear"}
        Penalty forms (paper: quadratic in the batch, linear in the stochastic problem).
    slack : {"vector", "scalar"}, default "vector"
        One slack per constraint component, or one shared.
    clusterer : object with ``fit_predict``, optional
        Replaces KMeans inside the supervised clustering.
    random_state : int, default 0
        Seed of the default KMeans.
    n_jobs : int, default 1
        Worker processes for the batch solves.
    solver : str, default "ipopt"
        CasADi ``nlpsol`` plugin for every problem, or ``"fast"``: a condensed SQP
        kept only when it converges with the constraints satisfied, else IPOPT (the
        plan's ``info`` then counts the fallbacks: ``batch_fallbacks`` and
        ``fallback`` for the stochastic solve).
    solver_options : dict, optional
        Its options, for every problem.

    Raises
    ------
    TypeError
        If ``problem`` is not a :class:`Problem`, ``sampler`` has no ``sample``
        method, ``clusterer`` has no ``fit_predict`` method, or a count is not an
        integer.
    ValueError
        If a count is below one, ``n_clusters`` exceeds the buffer size ``n_b``, the
        sampler draws another number of parameters than the problem has, or
        ``eps_j`` or ``eps_g`` is outside (0, 1).
    """

    name = "clustered"

    def __init__(
        self,
        problem: Problem,
        *,
        sampler: Sampler | None = None,
        n_clusters: int = 3,
        n_samples: int = 25,
        buffer_batches: int = 4,
        eps_j: float = 0.1,
        eps_g: float = 0.1,
        rho: float = 10.0,
        batch_rho: float | None = None,
        batch_penalty: str = "quadratic",
        stochastic_penalty: str = "linear",
        slack: str = "vector",
        clusterer: Any = None,
        random_state: int = 0,
        n_jobs: int = 1,
        solver: str = "ipopt",
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(problem, Problem):
            raise TypeError(f"problem must be a snmpc.Problem, got {type(problem).__name__}")
        self.problem = problem
        self.n_clusters = check_positive_int("n_clusters", n_clusters)
        self.n_samples = check_positive_int("n_samples", n_samples)
        self.buffer_batches = check_positive_int("buffer_batches", buffer_batches)
        n_b = check_buffer_size(self.n_clusters, self.n_samples, self.buffer_batches)
        self.sampler = sampler if sampler is not None else GaussianSampler(problem.w_nominal)
        if not isinstance(self.sampler, Sampler):
            raise TypeError(f"sampler must have a sample(rng, n) method, got {sampler!r}")
        if self.sampler.nw != problem.nw:
            raise ValueError(
                f"sampler draws {self.sampler.nw} parameters, the problem has {problem.nw}"
            )
        if clusterer is not None and not callable(getattr(clusterer, "fit_predict", None)):
            raise TypeError(f"clusterer must have a fit_predict method, got {clusterer!r}")
        self.clusterer = clusterer
        self.random_state = random_state
        self.solver = solver
        common = {"slack": slack, "solver": solver, "solver_options": solver_options}
        self.stochastic = StochasticNMPC(
            problem,
            n_scenarios=self._n_scenarios(n_b),
            eps_j=eps_j,
            eps_g=eps_g,
            rho=rho,
            penalty=stochastic_penalty,
            **common,
        )
        self.batch = BatchSolver(
            problem,
            n_jobs=n_jobs,
            rho=rho if batch_rho is None else batch_rho,
            penalty=batch_penalty,
            **common,
        )
        self.buffer = FIFOBuffer(self.buffer_batches)
        self._memory = _Fallback(problem)
        self._rng = np.random.default_rng(0)

    # -- the selection step, the only part the baselines change --------------------------
    def _n_scenarios(self, n_b: int) -> int:
        return self.n_clusters

    def _select(self, data: BufferData) -> ScenarioSet:
        return (
            SupervisedClustering(
                self.n_clusters, clusterer=self.clusterer, random_state=self.random_state
            )
            .fit(data)
            .scenarios_
        )

    # -- controller interface ------------------------------------------------------------
    def reset(self, seed: int | np.random.SeedSequence | None = None) -> None:
        """Empty the buffer, forget the warm start, and re-seed the controller's generator.

        Parameters
        ----------
        seed : int, SeedSequence or None, optional
            Seed of the generator behind every draw of the controller: the sampler's
            ``N_n`` uncertainties at each update (and the random selection of
            :class:`RandomScenarioMPC`); fresh entropy when ``None``.
        """
        self.buffer.clear()
        self._memory.reset()
        self._rng = np.random.default_rng(seed)
        self.batch.forget()
        self.stochastic.forget()

    def plan(self, x: np.ndarray, t: float) -> Plan:
        """Run one update of Figure 1 at state ``x`` and time ``t``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            State measured on the plant; every deterministic and the stochastic
            problem start from it.
        t : float
            Time of the update since the start of the run (units of ``problem.tau``);
            tells how far to shift the previous plan for the warm start and the
            fallback, and stamps the batch pushed into the buffer.

        Returns
        -------
        Plan
            The plan; its ``info`` holds ``failed_samples`` (batch solves that failed),
            ``buffer_size``, ``n_scenarios``, ``objective`` (of the stochastic problem)
            and ``max_margin`` (largest constraint tightening).

        Raises
        ------
        TypeError
            If ``x`` is not numeric.
        ValueError
            If ``x`` does not have ``nx`` finite entries.
        """
        t0 = time.perf_counter()
        p = self.problem
        x = p.check_state(x)
        prev = self._memory.shifted_guess(t)
        W = self.sampler.sample(self._rng, self.n_samples)
        batch, batch_stats = self.batch.solve(x, W, t=t, u_guess=None if prev is None else prev.u)
        self.buffer.push(batch)
        t1 = time.perf_counter()
        if len(self.buffer):
            with _one_thread():
                scenarios = self._select(self.buffer.data())
        else:  # every sample failed so far: fall back on the nominal parameters
            scenarios = ScenarioSet(
                w=p.w_nominal[None, :],
                weights=np.ones(1),
                var_cost=np.zeros(1),
                var_g=np.zeros((1, p.nc)),
            )
        t2 = time.perf_counter()
        sol = self.stochastic.solve(x, scenarios, guess=prev)
        u = self._memory.settle(t, sol.success, sol.u, sol.guess)
        t3 = time.perf_counter()
        return Plan(
            u=u,
            success=sol.success,
            status=sol.stats.status,
            iterations=sol.stats.iterations,
            slack=sol.slack,
            timings={
                "batch": t1 - t0,
                "clustering": t2 - t1,
                "solve": sol.stats.solve_time,
                "update": t3 - t0,
            },
            info={
                "failed_samples": batch_stats["n_failed"],
                "buffer_size": float(len(self.buffer)),
                "n_scenarios": float(scenarios.n),
                "objective": sol.objective,
                "max_margin": float(sol.margins.max()) if sol.margins.size else 0.0,
                **self._fast_info(batch_stats, sol.stats.method),
            },
        )

    def _fast_info(self, batch_stats: dict[str, float], method: str) -> dict[str, float]:
        """With ``solver="fast"``: how many solves the IPOPT fallback made (else nothing)."""
        if self.solver != "fast":
            return {}
        return {
            "batch_fallbacks": batch_stats["n_fallback"],
            "fallback": float(method == "ipopt-fallback"),
        }

    def close(self) -> None:
        """Stop the batch worker processes."""
        self.batch.close()

    def __enter__(self) -> ClusteredMPC:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _baseline_doc(summary: str, **changes: str) -> str:
    """:class:`ClusteredMPC`'s docstring with another summary and some parameters redescribed.

    The baselines take the same arguments; only what an argument does differs, so their
    docstrings are derived rather than copied.
    """
    doc = ClusteredMPC.__doc__ or ""
    head, _, rest = doc.partition("\n\n")
    params, _, tail = rest.partition("\n\n    Raises\n")
    entries = re.split(r"\n(?=    \S)", params.split("----------\n", 1)[1])
    out = []
    for entry in entries:
        name = entry.split(" : ")[0].strip()
        if name in changes:
            entry = (
                entry.split("\n")[0]
                + "\n"
                + textwrap.fill(
                    changes.pop(name), width=88, initial_indent=" " * 8, subsequent_indent=" " * 8
                )
            )
        out.append(entry)
    if changes:
        raise ValueError(f"no such parameter in ClusteredMPC's docstring: {sorted(changes)}")
    return (
        f"{summary}\n\n    Parameters\n    ----------\n" + "\n".join(out) + "\n\n"
        "    Raises\n    ------\n    TypeError, ValueError\n"
        "        Where :class:`ClusteredMPC` raises them.\n    "
    )


_NO_CLUSTERING = {
    "eps_j, eps_g": "Confidence parameters of the variance terms; without effect here, since "
    "the scenarios carry zero variances.",
    "clusterer": "Not used (only checked): no clustering takes place.",
}


class UnsupervisedMPC(ClusteredMPC):
    __doc__ = _baseline_doc(
        "Baseline: KMeans on the samples ``w`` themselves instead of on ``(u*, J*, g*)``.",
        n_clusters="``n_cl``, the number of clusters of the samples ``w``.",
        clusterer="Replaces KMeans inside the unsupervised clustering.",
    )

    name = "unsupervised"

    def _select(self, data: BufferData) -> ScenarioSet:
        return (
            UnsupervisedClustering(
                self.n_clusters, clusterer=self.clusterer, random_state=self.random_state
            )
            .fit(data)
            .scenarios_
        )


class RandomScenarioMPC(ClusteredMPC):
    __doc__ = _baseline_doc(
        "Baseline: ``n_cl`` buffer samples drawn at random, equal weights, no variance terms.",
        n_clusters="``n_cl``, the number of buffer samples drawn at each update (every sample "
        "while the buffer holds fewer).",
        **_NO_CLUSTERING,
        random_state="Not used; the draw comes from the generator seeded by :meth:`reset`.",
    )

    name = "random"

    def _select(self, data: BufferData) -> ScenarioSet:
        return random_scenarios(data, self.n_clusters, self._rng)


class FullScenarioMPC(ClusteredMPC):
    __doc__ = _baseline_doc(
        "Baseline: every buffer sample is a scenario with weight ``1/n_b`` (no clustering).\n\n"
        "    The costly method the paper avoids: the stochastic NLP has ``n_b`` predictions.",
        n_clusters="Not used for the selection; still checked not to exceed ``n_b``.",
        **_NO_CLUSTERING,
        random_state="Not used.",
    )

    name = "full"

    def _n_scenarios(self, n_b: int) -> int:
        return n_b

    def _select(self, data: BufferData) -> ScenarioSet:
        return all_scenarios(data)


_CLASSES: dict[str, type[ClusteredMPC]] = {
    cls.name: cls for cls in (ClusteredMPC, UnsupervisedMPC, RandomScenarioMPC, FullScenarioMPC)
}


def make_stochastic_controller(
    name: str, problem: Problem, settings: Settings, *, n_jobs: int = 1
) -> ClusteredMPC:
    """Build one of the scenario controllers from experiment settings."""
    cls = _CLASSES[name]
    return cls(
        problem,
        sampler=GaussianSampler(problem.w_nominal, sigma=settings.sigma),
        n_clusters=settings.n_clusters,
        n_samples=settings.n_samples,
        buffer_batches=settings.buffer_batches,
        eps_j=settings.eps_j,
        eps_g=settings.eps_g,
        rho=settings.rho,
        batch_penalty=settings.nominal_penalty,
        stochastic_penalty=settings.stochastic_penalty,
        slack=settings.slack,
        n_jobs=n_jobs,
        solver=settings.solver,
    )
