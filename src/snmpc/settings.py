"""The settings of the controllers and of a study, in frozen groups, each declared once.

``snmpc.Settings(eps_g=0.2, n_clusters=5)`` sets settings by name; the groups below set
them by topic; :func:`declarations` lists every setting with its group, default,
constraint and doc, from which the constructors' keywords and docs, the command-line
options and a stored study's fingerprint are generated.
"""

from ._settings import Clustering as Clustering
from ._settings import Declaration as Declaration
from ._settings import Evaluation as Evaluation
from ._settings import Margins as Margins
from ._settings import Sampling as Sampling
from ._settings import Settings as Settings
from ._settings import SoftConstraints as SoftConstraints
from ._settings import Solving as Solving
from ._settings import Timing as Timing
from ._settings import declarations as declarations

__all__ = [
    "Clustering",
    "Declaration",
    "Evaluation",
    "Margins",
    "Sampling",
    "Settings",
    "SoftConstraints",
    "Solving",
    "Timing",
    "declarations",
]
