"""snmpc: stochastic nonlinear MPC by supervised clustering (M. Alamir's method).

The public API follows the boxes of the paper's Figure 1:

* :class:`Problem` — the optimal control problem with uncertain parameters ``w``;
* samplers (:class:`GaussianSampler`, :class:`UniformSampler`, :class:`DataSampler`) —
  new uncertainties;
* :class:`DeterministicNMPC` — one deterministic problem per sample;
* :class:`Plant` and :func:`simulate` — the system and the closed loop;
* :class:`NominalMPC` — the baseline controller.
"""

from ._controller import TIMING_PARTS, Controller, NominalMPC, Plan
from ._deterministic import DeterministicNMPC, Solution
from ._plant import Plant
from ._problem import Problem
from ._sampling import DataSampler, GaussianSampler, Sampler, UniformSampler
from ._simulate import VIOLATION_TOL, run_summary, simulate
from ._transcription import Guess, ScenarioTranscription, SolverStats

__version__ = "0.1.0"

__all__ = [
    "Controller",
    "DataSampler",
    "DeterministicNMPC",
    "GaussianSampler",
    "Guess",
    "NominalMPC",
    "Plan",
    "Plant",
    "Problem",
    "Sampler",
    "ScenarioTranscription",
    "Solution",
    "SolverStats",
    "TIMING_PARTS",
    "UniformSampler",
    "VIOLATION_TOL",
    "run_summary",
    "simulate",
]
