"""The optimization problems of Figure 1: deterministic, batch and scenario NMPC.

* :class:`DeterministicNMPC` -- the paper's problem for one known parameter vector;
* :class:`BatchSolver` -- the ``N_n`` deterministic problems of one update, in parallel;
* :class:`StochasticNMPC` -- the scenario problem over the representatives, with the
  variance terms of the cost and the constraint margins; :data:`MARGINS` and
  :func:`margin_factor` -- the margin rules (the paper's ``(1 - eps)/eps``, Cantelli's
  ``sqrt((1 - eps)/eps)``, the Gaussian ``Phi^-1(1 - eps)``);
* :class:`Calibration` -- ``margin="calibrated"``: at every update the least tightening
  whose plan is certified at ``eps_g`` on the belief, and :class:`CalibrationRecord`,
  what it chose and cost. Guaranteed, at each update with confidence ``1 - beta`` over
  the calibration's own draws: a certified plan violates a constraint within the horizon
  with probability at most ``eps_g`` when the parameters follow the controller's belief
  and the plan is applied open loop from the measured state (the repeated trials of one
  update accounted for by a union bound). Not guaranteed, and measured by a study
  instead: the closed loop, a plant outside the belief, the risk beyond the horizon, and
  the updates whose search ends without a certified plan (counted);
* :class:`Solution`, :class:`ScenarioSolution`, :class:`SolverStats` -- what they return;
  :class:`Refusal` -- why ``solver="fast"`` refused its condensed SQP's result;
  :class:`FastGate` -- when it tries that SQP at all;
* the solver layer under them: the NLP forms :class:`MultipleShootingForm`, its
  :class:`CondensedForm` and :class:`StagewiseForm` (the problem description, no
  solver), and the solvers behind one interface (:class:`Solver`: ``setup(form)``, then
  ``solve(form, instance, guess)`` gives an :class:`Outcome`) -- :class:`IpoptSolver`
  (any ``nlpsol`` plugin on the multiple-shooting form), :class:`CondensedSQP` (the
  condensed SQP, which refuses doubtful results), :class:`StructuredSolver` (fatrop on
  the stage-wise form, ``solver="fatrop"``) and :class:`Fallback` (one solver tried,
  another where it refuses: ``solver="fast"`` is
  ``Fallback(CondensedSQP(), IpoptSolver())``).
"""

from ._batch import BatchSolver as BatchSolver
from ._calibration import Calibration as Calibration
from ._calibration import CalibrationRecord as CalibrationRecord
from ._deterministic import DeterministicNMPC as DeterministicNMPC
from ._deterministic import Solution as Solution
from ._nlp import CondensedForm as CondensedForm
from ._nlp import Instance as Instance
from ._nlp import MultipleShootingForm as MultipleShootingForm
from ._nlp import StagewiseForm as StagewiseForm
from ._solvers import CondensedSQP as CondensedSQP
from ._solvers import Fallback as Fallback
from ._solvers import FastGate as FastGate
from ._solvers import IpoptSolver as IpoptSolver
from ._solvers import Outcome as Outcome
from ._solvers import Refusal as Refusal
from ._solvers import Solver as Solver
from ._solvers import SolverStats as SolverStats
from ._solvers import StructuredSolver as StructuredSolver
from ._stochastic import MARGINS as MARGINS
from ._stochastic import ScenarioSolution as ScenarioSolution
from ._stochastic import StochasticNMPC as StochasticNMPC
from ._stochastic import margin_factor as margin_factor

__all__ = [
    "MARGINS",
    "BatchSolver",
    "Calibration",
    "CalibrationRecord",
    "CondensedForm",
    "CondensedSQP",
    "DeterministicNMPC",
    "Fallback",
    "FastGate",
    "Instance",
    "IpoptSolver",
    "MultipleShootingForm",
    "Outcome",
    "Refusal",
    "ScenarioSolution",
    "Solution",
    "Solver",
    "SolverStats",
    "StagewiseForm",
    "StructuredSolver",
    "StochasticNMPC",
    "margin_factor",
]
