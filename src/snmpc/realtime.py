"""Real-time operation: a plant on its own clock, and what a deadline leaves out.

* :class:`WallClockPlant` -- a :class:`~snmpc.Plant` run in wall-clock time in a thread,
  an input taking effect when it arrives;
* :func:`run_realtime` -- one closed loop of a controller's loop API (``start()``,
  ``update(x, t)``, ``close()``) against it, recorded as :func:`snmpc.simulate` records;
* :class:`Deadline` -- the budget of a batch, on the simulated or the wall clock (what a
  scenario controller's ``deadline_ms`` builds).

The scenario controllers' ``mode="async"`` (solve the next batch while the plant runs)
and ``deadline_ms`` are settings of :class:`~snmpc.ScenarioMPC`.
"""

from ._batch import Deadline as Deadline
from ._realtime import WallClockPlant as WallClockPlant
from ._realtime import run_realtime as run_realtime

__all__ = ["Deadline", "WallClockPlant", "run_realtime"]
