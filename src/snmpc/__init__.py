"""snmpc: stochastic nonlinear MPC by supervised clustering (M. Alamir's method).

The public API follows the boxes of the paper's Figure 1:

* :class:`Problem` -- the optimal control problem with uncertain parameters ``w``;
* sampling -- :class:`GaussianSampler`, :class:`UniformSampler`, :class:`DataSampler`;
* the batch of deterministic problems -- :class:`DeterministicNMPC`, :class:`BatchSolver`
  (giving a :class:`Batch`);
* the FIFO buffer -- :class:`FIFOBuffer` (giving :class:`BufferData`);
* supervised clustering -- :class:`SupervisedClustering` (giving a :class:`ScenarioSet`);
* the stochastic NMPC -- :class:`StochasticNMPC`;
* the plant and the closed loop -- :class:`Plant`, :func:`simulate`.

The controllers assemble these boxes: :class:`ClusteredMPC` (the paper's), its baselines
:class:`NominalMPC`, :class:`FullScenarioMPC`, :class:`RandomScenarioMPC` and
:class:`UnsupervisedMPC`. Studies over many plants: :func:`run_campaign`,
:func:`write_report`.
"""

from ._batch import BatchSolver
from ._buffer import Batch, BufferData, FIFOBuffer
from ._campaign import run_campaign, summarize, summarize_runs
from ._clustering import (
    ScenarioSet,
    SupervisedClustering,
    UnsupervisedClustering,
    all_scenarios,
    random_scenarios,
)
from ._controller import TIMING_PARTS, Controller, NominalMPC, Plan
from ._controllers import ClusteredMPC, FullScenarioMPC, RandomScenarioMPC, UnsupervisedMPC
from ._deterministic import DeterministicNMPC, Solution
from ._experiment import PRESETS, Settings, preset_settings
from ._plant import Plant
from ._plotting import plot_run
from ._problem import Problem
from ._report import write_report
from ._sampling import DataSampler, GaussianSampler, Sampler, UniformSampler
from ._simulate import VIOLATION_TOL, run_summary, simulate
from ._stochastic import ScenarioSolution, StochasticNMPC
from ._transcription import Guess, ScenarioTranscription, SolverStats

__version__ = "0.1.0"

__all__ = [
    "Batch",
    "BatchSolver",
    "BufferData",
    "ClusteredMPC",
    "Controller",
    "DataSampler",
    "DeterministicNMPC",
    "FIFOBuffer",
    "FullScenarioMPC",
    "GaussianSampler",
    "Guess",
    "NominalMPC",
    "PRESETS",
    "Plan",
    "Plant",
    "Problem",
    "RandomScenarioMPC",
    "Sampler",
    "ScenarioSet",
    "ScenarioSolution",
    "ScenarioTranscription",
    "Settings",
    "Solution",
    "SolverStats",
    "StochasticNMPC",
    "SupervisedClustering",
    "TIMING_PARTS",
    "UniformSampler",
    "UnsupervisedClustering",
    "UnsupervisedMPC",
    "VIOLATION_TOL",
    "all_scenarios",
    "plot_run",
    "preset_settings",
    "random_scenarios",
    "run_campaign",
    "run_summary",
    "simulate",
    "summarize",
    "summarize_runs",
    "write_report",
]
