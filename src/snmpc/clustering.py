"""The buffer and the selection of representatives (Figure 1's FIFO-Buffer and Clustering).

* :class:`Batch` (with its :class:`BatchStats`), :class:`BufferData`, :class:`FIFOBuffer` --
  the solved samples of the last ``q`` updates;
* :class:`SupervisedClustering` (the paper's, on ``(u*, J*, g*)``) and
  :class:`UnsupervisedClustering` (on ``w``), scikit-learn-style estimators giving a
  :class:`ScenarioSet`; :func:`all_scenarios`, :func:`random_scenarios`;
* :class:`BatchedKMeans` -- their default clustering map: scikit-learn's KMeans with all
  its initializations computed together;
* the selection strategies of the scenario controllers: the :class:`Selector` protocol,
  :class:`SupervisedSelector`, :class:`UnsupervisedSelector`, :class:`RandomSelector`,
  :class:`AllSamplesSelector`, and :func:`check_selector`, the checks a selector of your
  own must pass;
* :class:`AdaptiveSampleSize` -- ``n_samples="auto"``: the batch size of each update,
  grown while the clustering of consecutive updates is unstable.
"""

from ._adaptive import AdaptiveSampleSize as AdaptiveSampleSize
from ._buffer import Batch as Batch
from ._buffer import BatchStats as BatchStats
from ._buffer import BufferData as BufferData
from ._buffer import FIFOBuffer as FIFOBuffer
from ._clustering import ScenarioSet as ScenarioSet
from ._clustering import SupervisedClustering as SupervisedClustering
from ._clustering import UnsupervisedClustering as UnsupervisedClustering
from ._clustering import all_scenarios as all_scenarios
from ._clustering import random_scenarios as random_scenarios
from ._kmeans import BatchedKMeans as BatchedKMeans
from ._selection import AllSamplesSelector as AllSamplesSelector
from ._selection import RandomSelector as RandomSelector
from ._selection import Selector as Selector
from ._selection import SupervisedSelector as SupervisedSelector
from ._selection import UnsupervisedSelector as UnsupervisedSelector
from ._selection import check_selector as check_selector

__all__ = [
    "AdaptiveSampleSize",
    "AllSamplesSelector",
    "Batch",
    "BatchedKMeans",
    "BatchStats",
    "BufferData",
    "FIFOBuffer",
    "RandomSelector",
    "ScenarioSet",
    "Selector",
    "SupervisedClustering",
    "SupervisedSelector",
    "UnsupervisedClustering",
    "UnsupervisedSelector",
    "all_scenarios",
    "check_selector",
    "random_scenarios",
]
