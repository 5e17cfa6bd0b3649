"""snmpc: stochastic nonlinear MPC by supervised clustering (M. Alamir's method).

The names a user meets, from a model to a study:

* :class:`Problem` -- the optimal control problem with uncertain parameters ``w``;
* samplers -- :class:`GaussianSampler`, :class:`UniformSampler`, :class:`DataSampler`
  (or any :class:`Sampler`, or a function ``fn(rng, n)``);
* their settings -- :class:`Settings`, every setting declared once in the groups of
  :mod:`snmpc.settings`;
* controllers -- :class:`ClusteredMPC` (the paper's), the baselines :class:`NominalMPC`,
  :class:`BackoffMPC`, :class:`CalibratedBackoffMPC`, :class:`FullScenarioMPC`,
  :class:`RandomScenarioMPC`,
  :class:`UnsupervisedMPC`, the references :class:`OracleMPC` (told the true plant)
  and :class:`ConstantInputs`, and
  :class:`ScenarioMPC` for a selection rule of your own; the :class:`Controller`
  protocol and its :class:`Plan`;
* the closed loop -- :class:`Plant`, :func:`simulate`, :func:`run_summary`, the
  estimators of ``snmpc.estimation``,
  :func:`plot_run`, and the :class:`Certificate` of every plan's chance constraint;
* studies -- :class:`Experiment`, :class:`Metric`, :func:`run_campaign`,
  :func:`write_report`.

The boxes of Figure 1 in detail are in :mod:`snmpc.nmpc` (deterministic, batch and
scenario problems) and :mod:`snmpc.clustering` (buffer, clustering, selectors); the
study layer in :mod:`snmpc.experiment`; the paper's cancer study and a two-tank process
in :mod:`snmpc.examples` (not imported by ``import snmpc``).
"""

from ._certificate import Certificate as Certificate
from ._controller import Controller as Controller
from ._controller import Plan as Plan
from ._controllers import BackoffMPC as BackoffMPC
from ._controllers import CalibratedBackoffMPC as CalibratedBackoffMPC
from ._controllers import ClusteredMPC as ClusteredMPC
from ._controllers import ConstantInputs as ConstantInputs
from ._controllers import FullScenarioMPC as FullScenarioMPC
from ._controllers import NominalMPC as NominalMPC
from ._controllers import OracleMPC as OracleMPC
from ._controllers import RandomScenarioMPC as RandomScenarioMPC
from ._controllers import ScenarioMPC as ScenarioMPC
from ._controllers import UnsupervisedMPC as UnsupervisedMPC
from ._plant import Plant as Plant
from ._plotting import plot_run as plot_run
from ._problem import Problem as Problem
from ._sampling import DataSampler as DataSampler
from ._sampling import GaussianSampler as GaussianSampler
from ._sampling import Sampler as Sampler
from ._sampling import UniformSampler as UniformSampler
from ._settings import Settings as Settings
from ._simulate import run_summary as run_summary
from ._simulate import simulate as simulate
from .experiment import Experiment as Experiment
from .experiment import Metric as Metric
from .experiment import run_campaign as run_campaign
from .experiment import write_report as write_report

__version__ = "0.2.0"

__all__ = [
    "BackoffMPC",
    "CalibratedBackoffMPC",
    "Certificate",
    "ClusteredMPC",
    "ConstantInputs",
    "Controller",
    "DataSampler",
    "Experiment",
    "FullScenarioMPC",
    "GaussianSampler",
    "Metric",
    "NominalMPC",
    "OracleMPC",
    "Plan",
    "Plant",
    "Problem",
    "RandomScenarioMPC",
    "Sampler",
    "ScenarioMPC",
    "Settings",
    "UniformSampler",
    "UnsupervisedMPC",
    "plot_run",
    "run_campaign",
    "run_summary",
    "simulate",
    "write_report",
]
