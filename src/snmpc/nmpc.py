"""The optimization problems of Figure 1: deterministic, batch and scenario NMPC.

* :class:`DeterministicNMPC` -- the paper's problem for one known parameter vector;
* :class:`BatchSolver` -- the ``N_n`` deterministic problems of one update, in parallel;
* :class:`StochasticNMPC` -- the scenario problem over the representatives, with the
  variance terms of the cost and the constraint margins; :data:`MARGINS` and
  :func:`margin_factor` -- the margin rules (the paper's ``(1 - eps)/eps``, Cantelli's
  ``sqrt((1 - eps)/eps)``, the Gaussian ``Phi^-1(1 - eps)``);
* :class:`Solution`, :class:`ScenarioSolution`, :class:`SolverStats` -- what they return;
  :class:`Refusal` -- why ``solver="fast"`` refused its condensed SQP's result;
  :class:`FastGate` -- when it tries that SQP at all.
"""

from ._batch import BatchSolver as BatchSolver
from ._deterministic import DeterministicNMPC as DeterministicNMPC
from ._deterministic import Solution as Solution
from ._stochastic import MARGINS as MARGINS
from ._stochastic import ScenarioSolution as ScenarioSolution
from ._stochastic import StochasticNMPC as StochasticNMPC
from ._stochastic import margin_factor as margin_factor
from ._transcription import FastGate as FastGate
from ._transcription import Refusal as Refusal
from ._transcription import SolverStats as SolverStats

__all__ = [
    "MARGINS",
    "BatchSolver",
    "DeterministicNMPC",
    "FastGate",
    "Refusal",
    "ScenarioSolution",
    "Solution",
    "SolverStats",
    "StochasticNMPC",
    "margin_factor",
]
