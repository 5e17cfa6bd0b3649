"""Models brought in from where users have them: do-mpc models and FMUs.

* :func:`from_do_mpc` -- a do-mpc model and its MPC's settings (cost, bounds,
  nonlinear constraints, sampling period, horizon, uncertainty values, time-varying
  parameters as known signals) as an :class:`snmpc.Problem`, returned in a
  :class:`DoMPCConversion` with a sampler of do-mpc's parameter scenarios;
* :class:`FMUPlant` -- an FMU (FMI 2 or 3, model exchange, read with fmpy) as the
  true plant of a closed loop, wherever a :class:`snmpc.Plant` goes.

do-mpc and fmpy are optional (``pip install "snmpc[interop]"``); they are imported
only when these are called.
"""

from ._dompc import DoMPCConversion as DoMPCConversion
from ._dompc import from_do_mpc as from_do_mpc
from ._fmu import FMUPlant as FMUPlant

__all__ = ["DoMPCConversion", "FMUPlant", "from_do_mpc"]
