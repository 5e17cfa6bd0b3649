"""Studies of any model: experiments, Monte Carlo campaigns, their storage and reports.

* :class:`Experiment` -- everything a study of one model needs (problem, initial state,
  true plants, duration, settings and sampler, metrics; its ``Presentation``, how
  the report names things);
  :class:`Metric` -- a figure of a run added to the built-in ones;
* :func:`load_experiment` -- an experiment by registered name, ``file.py:NAME`` or
  ``package.module:NAME``; :func:`registered_experiments` lists the names;
* :func:`run_campaign` -- every controller on the same (paired) runs, one stored file
  per run, on joblib or Dask, resumable; :func:`summarize` rebuilds the summary of a
  campaign folder and :func:`write_report` its figures and Markdown report;
* :func:`run_sweep` -- a campaign at every point of a :class:`Grid` of settings, the
  runs paired across points, the summaries as one dataset (:func:`load_sweep`);
  :func:`recommend` -- the selection rule; :func:`plot_sweep` -- its figures;
* :func:`plant_seed`, :func:`controller_seed`, :func:`initial_state_seed` -- the seed
  streams of a run.

This layer sits above the controllers and the closed loop, which know nothing of it.
"""

from ._campaign import run_campaign as run_campaign
from ._experiment import BUILTIN_CONTROLLERS as BUILTIN_CONTROLLERS
from ._experiment import Experiment as Experiment
from ._experiment import Metric as Metric
from ._experiment import Presentation as Presentation
from ._experiment import controller_seed as controller_seed
from ._experiment import initial_state_seed as initial_state_seed
from ._experiment import plant_seed as plant_seed
from ._folder import Campaign as Campaign
from ._folder import load_campaign as load_campaign
from ._loader import load_experiment as load_experiment
from ._loader import parse_assignment as parse_assignment
from ._loader import registered_experiments as registered_experiments
from ._report import write_report as write_report
from ._summary import summarize as summarize
from ._summary import summarize_records as summarize_records
from ._sweep import Grid as Grid
from ._sweep import load_sweep as load_sweep
from ._sweep import plot_sweep as plot_sweep
from ._sweep import recommend as recommend
from ._sweep import run_sweep as run_sweep

__all__ = [
    "BUILTIN_CONTROLLERS",
    "Campaign",
    "Experiment",
    "Presentation",
    "Grid",
    "Metric",
    "controller_seed",
    "initial_state_seed",
    "load_campaign",
    "load_experiment",
    "load_sweep",
    "parse_assignment",
    "plant_seed",
    "plot_sweep",
    "recommend",
    "registered_experiments",
    "run_campaign",
    "run_sweep",
    "summarize",
    "summarize_records",
    "write_report",
]
