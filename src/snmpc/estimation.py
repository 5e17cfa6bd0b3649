"""State estimation: what stands between a plant's sensors and its controller.

A problem with ``outputs`` is measured through them (``snmpc.Plant.measure``);
:func:`snmpc.simulate` hands each measurement to an ``Estimator`` and the
controller acts on its estimate. ``ExtendedKalmanFilter`` runs on the problem's own
model (the default); ``StateFeedback`` passes the exact state through; any object
with ``reset(x0, seed)`` and ``estimate(y, u, t)`` is an estimator of one's own.
"""

from ._estimation import Estimator as Estimator
from ._estimation import ExtendedKalmanFilter as ExtendedKalmanFilter
from ._estimation import StateFeedback as StateFeedback
from ._estimation import check_estimator as check_estimator

__all__ = ["Estimator", "ExtendedKalmanFilter", "StateFeedback", "check_estimator"]
