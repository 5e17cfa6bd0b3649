"""The optimization problems of Figure 1: deterministic, batch and scenario NMPC.

* :class:`DeterministicNMPC` -- the paper's problem for one known parameter vector;
* :class:`BatchSolver` -- the ``N_n`` deterministic problems of one update, in parallel;
* :class:`StochasticNMPC` -- the scenario problem over the representatives, with the
  variance terms of the cost and the constraint margins;
* :class:`Solution`, :class:`ScenarioSolution`, :class:`SolverStats` -- what they return.
"""

from ._batch import BatchSolver as BatchSolver
from ._deterministic import DeterministicNMPC as DeterministicNMPC
from ._deterministic import Solution as Solution
from ._stochastic import ScenarioSolution as ScenarioSolution
from ._stochastic import StochasticNMPC as StochasticNMPC
from ._transcription import SolverStats as SolverStats

__all__ = [
    "BatchSolver",
    "DeterministicNMPC",
    "ScenarioSolution",
    "Solution",
    "SolverStats",
    "StochasticNMPC",
]
