"""A study of one model: everything a Monte Carlo campaign needs, and nothing of any model.

An :class:`Experiment` holds the problem, the initial state (or a sampler of initial
states), the population of true plants, the duration and the inputs applied per update,
the settings of every controller (the paper's defaults), the controllers' own sampler,
the metrics of a run and the labels of the report. It is validated at construction, so a
bad value fails with its name before any work starts.

Seed streams. A study seed ``s`` fixes everything through :class:`numpy.random.SeedSequence`
children with fixed spawn keys, so that a run's randomness depends only on ``s`` and on the
run index, never on which worker runs it or in which order:

* run ``i``'s true plant: ``SeedSequence(s, spawn_key=(PLANT_STREAM, i))``;
* the controller's own samples in run ``i``:
  ``SeedSequence(s, spawn_key=(CONTROLLER_STREAM, i))``;
* run ``i``'s initial state, when it is drawn:
  ``SeedSequence(s, spawn_key=(INITIAL_STATE_STREAM, i))``;
* run ``i``'s signals, where the study draws them:
  ``SeedSequence(s, spawn_key=(SIGNAL_STREAM, i))``.

The plant's own draws (the problem's disturbances) come from a child of the controller's
seed (see :func:`snmpc.simulate`), the same under every controller.

The streams are independent, as in the paper (the plants and the controllers' samples are
"fired independently"); run ``i`` meets the same plant under every controller (paired runs).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import inspect
import json
import math
import re
import threading
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import xarray as xr

from .._certificate import Certificate
from .._controller import Clairvoyant, Controller, close_controller
from .._controllers import (
    BackoffMPC,
    CalibratedBackoffMPC,
    ClusteredMPC,
    FullScenarioMPC,
    NominalMPC,
    OracleMPC,
    RandomScenarioMPC,
    UnsupervisedMPC,
)
from .._estimation import check_estimator
from .._plant import Plant
from .._problem import Problem
from .._sampling import Sampler, as_sampler, parameter_sampler
from .._settings import (
    Settings,
    declarations,
    parameters_doc,
    resolve,
    setting_property,
    signature,
)
from .._simulate import PLANT_KEY, SUMMARY_KEYS, run_summary, run_summary_keys, simulate
from .._validation import (
    MAX_SAMPLES,
    MAX_STEPS,
    as_finite_vector,
    check_choice,
    check_cost_finite,
    check_limit,
    check_penalty_finite,
    check_positive_int,
    check_positive_real,
    check_real,
    short_repr,
)

__all__ = [
    "Experiment",
    "Presentation",
    "Metric",
    "BUILTIN_CONTROLLERS",
    "plant_seed",
    "controller_seed",
    "initial_state_seed",
]

PLANT_STREAM = 0
CONTROLLER_STREAM = 1
INITIAL_STATE_STREAM = 2
CALIBRATION_STREAM = 3  # the back-off's offline samples: one draw for the whole study
SIGNAL_STREAM = 4
#: Samples the back-off is calibrated on (see :meth:`snmpc.BackoffMPC.calibrate`).
BACKOFF_SAMPLES = 200

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.]*$")


def plant_seed(seed: int, index: int) -> np.random.SeedSequence:
    """Seed of run ``index``'s true plant in a study with seed ``seed``.

    Parameters
    ----------
    seed : int
        Study seed.
    index : int
        Run index.

    Returns
    -------
    numpy.random.SeedSequence
        ``SeedSequence(seed, spawn_key=(PLANT_STREAM, index))``.
    """
    return np.random.SeedSequence(seed, spawn_key=(PLANT_STREAM, index))


def controller_seed(seed: int, index: int) -> np.random.SeedSequence:
    """Seed of the controller's own draws in run ``index`` of a study with seed ``seed``.

    Parameters
    ----------
    seed : int
        Study seed.
    index : int
        Run index.

    Returns
    -------
    numpy.random.SeedSequence
        ``SeedSequence(seed, spawn_key=(CONTROLLER_STREAM, index))``.
    """
    return np.random.SeedSequence(seed, spawn_key=(CONTROLLER_STREAM, index))


def initial_state_seed(seed: int, index: int) -> np.random.SeedSequence:
    """Seed of run ``index``'s initial state (when it is drawn) in a study with seed ``seed``.

    Parameters
    ----------
    seed : int
        Study seed.
    index : int
        Run index.

    Returns
    -------
    numpy.random.SeedSequence
        ``SeedSequence(seed, spawn_key=(INITIAL_STATE_STREAM, index))``.
    """
    return np.random.SeedSequence(seed, spawn_key=(INITIAL_STATE_STREAM, index))


#: Seeds and run indices are stored as 64-bit integers (run files, summaries).
MAX_SEED = 2**63 - 1


def _check_seed(seed: Any) -> int:
    if (
        isinstance(seed, bool)
        or not isinstance(seed, int | np.integer)
        or not 0 <= seed <= MAX_SEED
    ):
        raise ValueError(f"seed must be an integer from 0 to 2**63 - 1, got {seed!r}")
    return int(seed)


def _check_index(index: Any) -> int | None:
    if index is None:
        return None
    if (
        isinstance(index, bool)
        or not isinstance(index, int | np.integer)
        or not 0 <= index <= MAX_SEED
    ):
        raise ValueError(
            f"run index must be None (nominal) or an integer from 0 to 2**63 - 1, got {index!r}"
        )
    return int(index)


@dataclass(frozen=True)
class Metric:
    """A figure of one closed loop, computed from its run Dataset.

    Parameters
    ----------
    name : str
        Key of the figure in ``runs.csv`` and the summaries (letters, digits, ``_``
        and ``.``, not starting with a digit).
    fn : callable
        ``fn(run)`` returns a real number from the run Dataset of :func:`snmpc.simulate`.
    label : str, default ""
        Description in the report; ``name`` when empty.
    unit : str, default ""
        Unit shown in the report.
    thresholds : tuple of float, default ()
        For each ``t``, the summaries add ``<name>_frac_below_<t>``: the share of runs
        whose value is below ``t``.

    Raises
    ------
    TypeError
        If ``fn`` is not callable, or a text is not a string.
    ValueError
        If ``name`` is not a plain name or a threshold is not finite.

    Examples
    --------
    >>> final_level = Metric(
    ...     "final_h2", lambda run: float(run["x"].sel(state="h2")[-1]), unit="m"
    ... )
    """

    name: str
    fn: Callable[[xr.Dataset], Any]
    label: str = ""
    unit: str = ""
    thresholds: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise ValueError(
                f"metric name must be a plain name (letters, digits, _ and .), got {self.name!r}"
            )
        if not callable(self.fn):
            raise TypeError(f"metric {self.name!r}: fn must be callable, got {self.fn!r}")
        for attr in ("label", "unit"):
            if not isinstance(getattr(self, attr), str):
                raise TypeError(f"metric {self.name!r}: {attr} must be a string")
        object.__setattr__(
            self,
            "thresholds",
            tuple(check_real(f"metric {self.name!r} threshold", t) for t in self.thresholds),
        )

    def __call__(self, run: xr.Dataset) -> float:
        """Return the figure of ``run``.

        Parameters
        ----------
        run : xarray.Dataset
            The run.

        Returns
        -------
        float
            ``fn(run)`` as a float.

        Raises
        ------
        TypeError
            If ``fn`` returns something that is not a real number.
        RuntimeError
            If ``fn`` raises: the message names the metric and the error.
        """
        try:
            value = self.fn(run)
        except Exception as exc:
            text = " ".join(str(exc).split())[:200]
            raise RuntimeError(f"metric {self.name!r} raised {type(exc).__name__}: {text}") from exc
        try:
            return float(np.asarray(value, dtype=float).item())
        except (TypeError, ValueError) as exc:
            raise TypeError(
                f"metric {self.name!r} must return a real number, got {type(value).__name__}"
            ) from exc

    def describe(self) -> dict[str, Any]:
        """Return the metric's presentation in plain JSON.

        Returns
        -------
        dict
            ``name``, ``label``, ``unit`` and ``thresholds``.
        """
        return {
            "name": self.name,
            "label": self.label or self.name,
            "unit": self.unit,
            "thresholds": list(self.thresholds),
        }


# -- built-in controllers ------------------------------------------------------------------

#: ``factory(experiment, n_jobs)`` builds a controller from an experiment's settings.
ControllerFactory = Callable[["Experiment", int], Controller]


def _nominal(e: Experiment, n_jobs: int) -> Controller:
    return NominalMPC(e.problem, settings=e.settings)


def _nominal_linear(e: Experiment, n_jobs: int) -> Controller:
    """The nominal MPC with the stochastic problem's exact (linear) slack penalty."""
    settings = e.settings.replace(deterministic_penalty=e.settings.stochastic_penalty)
    return NominalMPC(e.problem, name="nominal_linear", settings=settings)


def _oracle(e: Experiment, n_jobs: int) -> Controller:
    """The clairvoyant reference, with the stochastic problem's exact (linear) slack
    penalty: a quadratic one keeps a little slack on every active constraint, so that an
    oracle with it rides just over the bound and the bound would not be one."""
    settings = e.settings.replace(deterministic_penalty=e.settings.stochastic_penalty)
    return OracleMPC(e.problem, settings=settings)


def _backoff(e: Experiment, n_jobs: int) -> Controller:
    """The nominal MPC with a back-off calibrated offline for ``eps_g`` at the initial state."""
    delta = BackoffMPC.calibrate(
        e.problem,
        e.initial_state(None),
        e.sampler,
        eps_g=e.settings.eps_g,
        n_draws=BACKOFF_SAMPLES,
        seed=np.random.SeedSequence(0, spawn_key=(CALIBRATION_STREAM,)),
        settings=e.settings,
    )
    return BackoffMPC(e.problem, delta=delta, settings=e.settings)


def _scenario(cls: type) -> ControllerFactory:
    def factory(e: Experiment, n_jobs: int) -> Controller:
        return cls(e.problem, sampler=e.sampler, settings=e.settings, n_jobs=n_jobs)

    return factory


BUILTIN_CONTROLLERS: dict[str, ControllerFactory] = {
    "nominal": _nominal,
    "nominal_linear": _nominal_linear,
    "backoff": _backoff,
    "backoff_calibrated": lambda e, n: CalibratedBackoffMPC(
        e.problem, sampler=e.sampler, settings=e.settings
    ),
    "oracle": _oracle,
    "clustered": _scenario(ClusteredMPC),
    "full": _scenario(FullScenarioMPC),
    "random": _scenario(RandomScenarioMPC),
    "unsupervised": _scenario(UnsupervisedMPC),
}
#: The class of each built-in controller that its factory builds from the experiment's
#: settings as they are (``nominal_linear`` and ``oracle`` change them first: none).
_BUILTIN_CLASSES: dict[str, type] = {
    "nominal": NominalMPC,
    "backoff": BackoffMPC,
    "backoff_calibrated": CalibratedBackoffMPC,
    "clustered": ClusteredMPC,
    "full": FullScenarioMPC,
    "random": RandomScenarioMPC,
    "unsupervised": UnsupervisedMPC,
}


def controller_settings(name: str) -> frozenset[str] | None:
    """The settings a built-in controller takes: its class's keywords.

    A sweep runs a controller once for the grid points that differ only in settings it
    does not take.

    Parameters
    ----------
    name : str
        A controller name.

    Returns
    -------
    frozenset of str or None
        The keywords of the class that builds controller ``name`` from the experiment's
        settings as they are; ``None`` for a built-in variant that changes them
        (``nominal_linear``, ``oracle``) and for a name that is not a built-in
        controller's.
    """
    cls = _BUILTIN_CLASSES.get(name)
    return None if cls is None else frozenset(inspect.signature(cls).parameters)


#: What each built-in controller is, in one line (the command line's help).
CONTROLLER_HELP = {
    "nominal": "MPC with the nominal parameters",
    "nominal_linear": "the nominal MPC with the stochastic problem's linear slack penalty",
    "backoff": "the nominal MPC with a constant back-off calibrated for eps_g",
    "backoff_calibrated": "the nominal MPC with a back-off recalibrated at every update for eps_g",
    "oracle": "the nominal MPC told each plant's true parameters (no uncertainty), with "
    "the stochastic problem's linear slack penalty",
    "clustered": "the paper's SNMPC: supervised clustering on (u*, J*, g*)",
    "full": "every buffer sample as a scenario",
    "random": "n_cl random buffer samples",
    "unsupervised": "KMeans on w instead of on (u*, J*, g*)",
}


#: Per thread, the certificates built (a few: one per experiment in use).
_CERTIFICATES = threading.local()

# -- the experiment ------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Presentation:
    """How a study's report names and labels things; no run depends on it.

    Parameters
    ----------
    name : str, optional
        The study's name; the problem's when omitted.
    description : str, default ""
        One line shown by ``snmpc examples`` and in the report.
    labels, units : mapping of str to str, optional
        Display names and units of states, inputs, constraints and metrics, by name.
    time_unit : str, default ""
        The problem's time unit (report axes; ``duration`` is in it).
    run_label : str, default "run"
        What one run is called in the report (e.g. "plant" or "vehicle").
    typical_by : str, default "closed_loop_cost"
        The metric whose median run the report shows as typical.

    Raises
    ------
    TypeError
        If a text is not a string (``name`` and ``run_label`` non-empty), or ``labels``
        or ``units`` does not map strings to strings.
    """

    name: str | None = None
    description: str = ""
    labels: Mapping[str, str] = field(default_factory=dict)
    units: Mapping[str, str] = field(default_factory=dict)
    time_unit: str = ""
    run_label: str = "run"
    typical_by: str = "closed_loop_cost"

    def __post_init__(self) -> None:
        for k in ("name", "run_label", "typical_by"):
            value = getattr(self, k)
            if value is None and k == "name":
                continue
            if not isinstance(value, str) or not value.strip():
                raise TypeError(f"{k} must be a non-empty string, got {value!r}")
        for k in ("description", "time_unit"):
            if not isinstance(getattr(self, k), str):
                raise TypeError(f"{k} must be a string, got {getattr(self, k)!r}")
        for k in ("labels", "units"):
            value = {} if getattr(self, k) is None else getattr(self, k)
            if not isinstance(value, Mapping) or not all(
                isinstance(a, str) and isinstance(b, str) for a, b in value.items()
            ):
                raise TypeError(f"{k} must map names to strings, got {value!r}")
            object.__setattr__(self, k, dict(value))


#: The fields of the presentation, also keywords of :class:`Experiment`.
PRESENTATION = tuple(f.name for f in dataclasses.fields(Presentation))
#: The presentation's settings a parameter (``--set``) can change: its texts.
_PRESENTATION = tuple(n for n in PRESENTATION if n not in ("labels", "units"))
_DECLARED = tuple(declarations())
#: The settings a parameter (``--set``) can change: the declared settings, the run's
#: length, start and horizon, and the presentation; the others are objects (the problem,
#: samplers, metrics) or records, set in Python.
SETTABLE = ("x0", "duration", "horizon", "u_prev", *_DECLARED, *_PRESENTATION)


@dataclass(frozen=True, init=False, eq=False)
class Experiment:
    """Everything a closed-loop study of one model needs.

    Parameters
    ----------
    problem : Problem
        The optimal control problem of every controller (and the plants' model).
    x0 : array_like, Sampler or callable
        The initial state of every run, or a sampler of initial states (an object
        with ``nw == nx`` and ``sample(rng, n)``, or a function ``fn(rng, n)``) drawn
        per run from a stream of its own. A fixed state must lie inside the state
        bounds.
    duration : float
        Simulated time of a run, in the problem's time unit; rounded up to whole
        sampling periods.
    plants : Sampler or callable
        The population of true plants: draws one true parameter vector per run, from
        its own seed stream.
    sampler : Sampler or callable
        What the controllers believe: draws the ``N_n`` samples of every update.
    settings : Settings, optional
        The settings of every controller and of the evaluation (:class:`~snmpc.Settings`,
        the paper's defaults); the keywords listed at the end change some of them.
    u_prev : array_like, optional
        The input applied before a run, from which a move penalty measures the first
        move; zero clipped to the input bounds when omitted.
    metrics : sequence of Metric or callable, or mapping of str to callable, default ()
        Figures of a run added to the built-in ones (closed-loop cost, violations per
        constraint, times, counts; see :func:`snmpc.run_summary`). A callable's name
        is its ``__name__`` (a mapping's key).
    controllers : mapping of str to callable, optional
        Controllers of your own beside the built-in ones: ``factory(experiment,
        n_jobs)`` returns a :class:`~snmpc.Controller`.
    presentation : Presentation, optional
        How the report names things (``Presentation``); its fields are keywords
        too (``name``, ``description``, ``labels``, ``units``, ``time_unit``,
        ``run_label``, ``typical_by``) and read as attributes of the experiment.
    name, description, labels, units, time_unit, run_label, typical_by : optional
        The presentation's fields one by one (``Presentation``): each changes the
        one of ``presentation``.
    signals : mapping of str to callable, optional
        Signals of the problem drawn per run (a meal time, a load profile), by name:
        ``fn(rng)`` returns the run's source of that signal (a number, a function of
        time or a table, as ``Problem(signals=...)`` takes), drawn from the
        :class:`numpy.random.Generator` of the run's own stream (``SIGNAL_STREAM``).
        Each run's controller predicts with them and its plant moves with them; the
        run records their values per period as ``p (step, signal)``.
    estimator : Estimator, optional
        What turns the plant's measurements into the state the controllers act on, for a
        problem with ``outputs`` (an object with ``reset(x0, seed)`` and ``estimate(y,
        u, t)``, see ``snmpc.estimation``); each run works on a copy of it. The
        extended Kalman filter on the problem's model, tuned to ``measurement_std``, when
        omitted.
    parameters : mapping, optional
        The parameters the experiment was built with (recorded, not used).
    source : mapping, optional
        Where it was loaded from (set by :func:`~snmpc.experiment.load_experiment`;
        ``snmpc campaign --config`` loads it again from there).
    {settings}

    Raises
    ------
    TypeError
        If a value has the wrong type: ``problem`` is not a :class:`~snmpc.Problem`, a
        sampler is neither a sampler nor a function, a count is not an integer, a
        metric or a controller factory is not callable, or a keyword is no setting.
    ValueError
        If a value is out of its range, a sampler draws vectors of the wrong width,
        ``x0`` lies outside the state bounds, ``apply_steps`` exceeds the horizon,
        ``n_clusters`` exceeds ``n_b``, a choice is unknown, names repeat, or
        ``disturbances_known=True`` is set for a problem without disturbances.

    Examples
    --------
    >>> import snmpc
    >>> from snmpc.examples.tanks import tanks_problem
    >>> problem = tanks_problem()
    >>> box = snmpc.UniformSampler.relative(problem.w_nominal, 0.2)
    >>> study = snmpc.Experiment(
    ...     problem=problem, x0=[0.1, 0.1], duration=120.0, apply_steps=1,
    ...     plants=box, sampler=box,
    ... )
    >>> study.n_steps
    60
    """

    problem: Problem
    x0: Any
    duration: float
    plants: Any
    sampler: Any
    settings: Settings
    u_prev: Any
    metrics: tuple[Metric, ...]
    controllers: Mapping[str, ControllerFactory]
    presentation: Presentation
    parameters: Mapping[str, Any]
    source: Mapping[str, Any] | None
    signals: Mapping[str, Callable[[np.random.Generator], Any]]
    estimator: Any
    #: Identifies this experiment in the per-worker cache of built controllers: a
    #: :meth:`replace` makes a new experiment, hence a new token; pickling keeps it.
    token: str = field(repr=False)
    #: The digests of its samplers and functions, made where the study's source is at
    #: hand (a worker that gets the experiment by value cannot read its functions).
    identity: Mapping[str, Any] = field(repr=False)

    def __init__(
        self,
        *,
        problem: Problem,
        x0: Any,
        duration: float,
        plants: Any,
        sampler: Any,
        settings: Settings | None = None,
        u_prev: Any = None,
        metrics: Any = (),
        controllers: Mapping[str, ControllerFactory] | None = None,
        presentation: Presentation | None = None,
        parameters: Mapping[str, Any] | None = None,
        source: Mapping[str, Any] | None = None,
        signals: Mapping[str, Callable[[np.random.Generator], Any]] | None = None,
        estimator: Any = None,
        **shortcuts: Any,
    ) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - frozen dataclass
        shown = {k: shortcuts.pop(k) for k in PRESENTATION if k in shortcuts}
        if presentation is None:
            presentation = Presentation()
        elif not isinstance(presentation, Presentation):
            raise TypeError(
                f"presentation must be a snmpc.experiment.Presentation, got "
                f"{type(presentation).__name__}"
            )
        set_("presentation", dataclasses.replace(presentation, **shown) if shown else presentation)
        set_("settings", resolve("Experiment", _DECLARED, settings, shortcuts))
        given = {
            "problem": problem, "x0": x0, "duration": duration, "plants": plants,
            "sampler": sampler, "u_prev": u_prev, "metrics": metrics,
            "controllers": {} if controllers is None else controllers,
            "parameters": {} if parameters is None else parameters, "source": source,
            "signals": {} if signals is None else signals, "estimator": estimator,
        }  # fmt: skip
        for k, v in given.items():
            set_(k, v)
        self._validate()

    def _validate(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - frozen dataclass
        p = self.problem
        if not isinstance(p, Problem):
            raise TypeError(f"problem must be a snmpc.Problem, got {type(p).__name__}")
        if isinstance(self.x0, Sampler) or callable(self.x0):
            set_("x0", as_sampler(self.x0, p.nx, "x0", what="states"))
        else:
            x0 = p.check_state(self.x0, "x0")
            outside = np.flatnonzero((x0 < p.x_lb) | (x0 > p.x_ub))
            if outside.size:
                j = int(outside[0])
                raise ValueError(
                    f"x0[{j}]={x0[j]} of {p.states[j]!r} is outside its state bounds "
                    f"[{p.x_lb[j]}, {p.x_ub[j]}]"
                )
            set_("x0", x0)
        set_("duration", check_positive_real("duration", self.duration))
        if self.duration / p.tau > MAX_STEPS:
            raise ValueError(
                f"duration={self.duration} is {self.duration / p.tau:.3g} sampling periods "
                f"of tau={p.tau}: too long to simulate (at most {MAX_STEPS})"
            )
        if self.settings.apply_steps > p.horizon:
            raise ValueError(
                f"apply_steps={self.settings.apply_steps} exceeds the horizon {p.horizon}"
            )
        for role in ("plants", "sampler"):
            set_(role, parameter_sampler(getattr(self, role), p, role))
        if p.positive_parameters:
            for k in ("plants", "sampler"):
                _check_positive(p, getattr(self, k).sample(np.random.default_rng(1), 64), k)
        # a cost or a slack penalty that overflows float64 fails every solve of every run
        if isinstance(self.x0, Sampler):
            drawn = p.check_state(self.x0.sample(np.random.default_rng(1), 1)[0], "x0 (drawn)")
            check_cost_finite(p, drawn, "x0 (drawn)")
        else:
            check_cost_finite(p, self.x0, "x0")
        s = self.settings
        check_penalty_finite(
            "rho" if s.deterministic_rho is None else "deterministic_rho",
            s.rho if s.deterministic_rho is None else s.deterministic_rho,
            s.deterministic_penalty,
        )
        check_penalty_finite("rho", s.rho, s.stochastic_penalty)
        check_limit(
            "certify_samples", self.settings.certify_samples, MAX_SAMPLES, "certificate samples"
        )
        # the policy checks its own settings, and the buffer is checked at its smallest
        self.settings.check_buffer()
        if self.u_prev is not None:
            u = as_finite_vector("u_prev", self.u_prev, p.nu)
            set_("u_prev", p.check_inputs(u[None, :], "u_prev")[0])
        set_("metrics", _metrics(self.metrics))
        if not isinstance(self.controllers, Mapping):
            raise TypeError(
                "controllers must map names to factories factory(experiment, n_jobs), got "
                f"{type(self.controllers).__name__}"
            )
        for cname, factory in self.controllers.items():
            if not isinstance(cname, str) or not _NAME.match(cname):
                raise ValueError(f"controller name must be a plain name, got {cname!r}")
            if cname in BUILTIN_CONTROLLERS:
                raise ValueError(f"controller name {cname!r} is a built-in controller's")
            if not callable(factory):
                raise TypeError(f"controller {cname!r}: factory must be callable, got {factory!r}")
        set_("controllers", dict(self.controllers))
        if self.presentation.name is None:
            set_("presentation", dataclasses.replace(self.presentation, name=p.name))
        metric_names = list(self.metric_names())
        known = {*p.states, *p.inputs, *p.constraint_names, *metric_names}
        for k in ("labels", "units"):
            unknown = sorted(set(getattr(self.presentation, k)) - known)
            if unknown:
                raise ValueError(
                    f"{k} names {unknown[0]!r}, which is no state, input, constraint or "
                    f"metric of the experiment; the names are {', '.join(sorted(known))}"
                )
        if self.typical_by not in metric_names:
            raise ValueError(
                f"typical_by {self.typical_by!r} is not a metric; choose one of "
                f"{', '.join(metric_names)}"
            )
        if not isinstance(self.parameters, Mapping):
            raise TypeError(f"parameters must be a mapping, got {type(self.parameters).__name__}")
        set_("parameters", dict(self.parameters))
        if self.source is not None and not isinstance(self.source, Mapping):
            raise TypeError(f"source must be a mapping, got {type(self.source).__name__}")
        set_("signals", _drawn_signals(self, p))
        _check_sensing(self)
        if self.settings.disturbances_known and not p.n_disturbances:
            raise ValueError(
                f"disturbances_known=True, but problem {p.name!r} has no disturbances for "
                "the scenario controllers to be told"
            )
        set_("token", uuid.uuid4().hex)
        set_("identity", {
            "plants_draws": _draws_digest(self.plants),
            "sampler_draws": _draws_digest(self.sampler),
            "x0_draws": _draws_digest(self.x0),
            "metrics_code": [
                [m.name, list(m.thresholds), _code_digest(m.fn)] for m in self.metrics
            ],
            "controllers_code": {k: _code_digest(f) for k, f in self.controllers.items()},
        })  # fmt: skip
        if self.signals:  # only then: the records of studies without them are unchanged
            self.identity["signals_code"] = {k: _code_digest(f) for k, f in self.signals.items()}
        if self.estimator is not None:
            self.identity["estimator"] = {
                "repr": repr(self.estimator),
                "code": _code_digest(type(self.estimator)),
            }

    # -- derived ---------------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        """Sampling periods of a run: ``duration / tau`` rounded up.

        Returns
        -------
        int
            The number of periods.
        """
        return int(math.ceil(self.duration / self.problem.tau - 1e-9))

    @property
    def controller_names(self) -> tuple[str, ...]:
        """Names :meth:`controller` builds: the built-in ones, then the experiment's own.

        Returns
        -------
        tuple of str
            ``nominal``, ``nominal_linear``, ``backoff``, ``clustered``, ``full``,
            ``random``, ``unsupervised``, then the keys of ``controllers``.
        """
        return (*BUILTIN_CONTROLLERS, *self.controllers)

    def metric_names(self) -> tuple[str, ...]:
        """Return the names of the distribution metrics of a run, built-in ones first.

        Returns
        -------
        tuple of str
            ``closed_loop_cost``, per constraint ``min_margin_<c>``,
            ``violation_steps_<c>``, ``violation_time_<c>``, ``violation_max_<c>``; for
            a problem with outputs, per state ``estimate_rmse_<x>`` (the root mean square
            of the estimate's error over the run, in the state's unit); then the
            experiment's own metrics.
        """
        per_constraint = [
            f"{kind}_{c}"
            for c in self.problem.constraint_names
            for kind in ("min_margin", "violation_steps", "violation_time", "violation_max")
        ]
        return (
            "closed_loop_cost",
            *per_constraint,
            *_estimate_names(self.problem),
            *(m.name for m in self.metrics),
        )

    def replace(self, **changes: Any) -> Experiment:
        """Return a copy with some fields changed, validated again.

        ``horizon=N`` is accepted too: the problem is replaced by
        ``problem.with_horizon(N)``.

        Parameters
        ----------
        **changes : Any
            New values of fields, by name.

        Returns
        -------
        Experiment
            The copy; this experiment is unchanged.

        Raises
        ------
        TypeError
            If a name is neither a field nor a setting, or a new value has the wrong type.
        ValueError
            If a new value is refused, as by :class:`Experiment`.
        """
        if "horizon" in changes:
            problem = changes.pop("problem", self.problem)
            changes["problem"] = problem.with_horizon(changes.pop("horizon"))
        own = {f.name for f in dataclasses.fields(self)} - {"token", "identity"}
        unknown = sorted(set(changes) - own - set(_DECLARED) - set(PRESENTATION))
        if unknown:
            raise TypeError(
                f"unknown experiment setting {unknown[0]!r}; the settings are "
                f"{', '.join(sorted(own | set(_DECLARED) | set(PRESENTATION) | {'horizon'}))}"
            )
        values = {k: getattr(self, k) for k in own}
        shortcuts = {k: changes.pop(k) for k in list(changes) if k in _DECLARED}
        shown = {k: changes.pop(k) for k in list(changes) if k in PRESENTATION}
        values.update(changes)
        values["settings"] = values["settings"].replace(**shortcuts)
        values["presentation"] = dataclasses.replace(values["presentation"], **shown)
        return Experiment(**values)

    # -- building and running --------------------------------------------------------------
    def controller(self, name: str, *, n_jobs: int = 1) -> Controller:
        """Build controller ``name`` with the experiment's settings.

        Parameters
        ----------
        name : str
            One of :attr:`controller_names`.
        n_jobs : int, default 1
            Processes solving the batch of a scenario controller (speed only).

        Returns
        -------
        Controller
            A new controller; call ``close`` (or use it in a ``with`` block, for the
            scenario controllers) to stop its worker processes.

        Raises
        ------
        ValueError
            If ``name`` is not a controller of this experiment.
        """
        check_choice("controller", name, self.controller_names)
        n_jobs = check_positive_int("n_jobs", n_jobs)
        factory = BUILTIN_CONTROLLERS.get(name) or self.controllers[name]
        ctrl = factory(self, n_jobs)
        if not isinstance(ctrl, Controller):
            raise TypeError(
                f"controller factory {name!r} returned {type(ctrl).__name__}, not a controller "
                "(reset(seed) and plan(x, t, u_prev=...))"
            )
        return ctrl

    def plant_parameters(self, index: int | None, seed: int = 0) -> np.ndarray:
        """The true parameters of run ``index`` of study ``seed`` (nominal for ``None``).

        Parameters
        ----------
        index : int or None
            Run index; ``None`` for the problem's nominal parameters.
        seed : int, default 0
            Study seed.

        Returns
        -------
        ndarray, shape (nw,)
            One draw of ``plants`` from :func:`plant_seed`.

        Raises
        ------
        ValueError
            If ``index`` or ``seed`` is not a non-negative integer.
        """
        index, seed = _check_index(index), _check_seed(seed)
        if index is None:
            return self.problem.w_nominal.copy()
        rng = np.random.default_rng(plant_seed(seed, index))
        w = self.plants.sample(rng, 1)[0]
        if self.problem.positive_parameters:
            _check_positive(self.problem, w[None, :], f"plants (run {index})")
        return w

    def initial_state(self, index: int | None, seed: int = 0) -> np.ndarray:
        """The initial state of run ``index`` (run 0's for ``None``) of study ``seed``.

        Parameters
        ----------
        index : int or None
            Run index; ``None`` for the nominal run, which starts as run 0.
        seed : int, default 0
            Study seed.

        Returns
        -------
        ndarray, shape (nx,)
            ``x0``, or one draw of the ``x0`` sampler from :func:`initial_state_seed`.

        Raises
        ------
        ValueError
            If ``index`` or ``seed`` is not a non-negative integer.
        """
        index, seed = _check_index(index), _check_seed(seed)
        if not isinstance(self.x0, Sampler):
            return np.array(self.x0, copy=True)
        rng = np.random.default_rng(initial_state_seed(seed, index or 0))
        return self.problem.check_state(self.x0.sample(rng, 1)[0], "x0 (drawn)")

    def run(
        self,
        controller: str | Controller,
        index: int | None = None,
        *,
        seed: int = 0,
        n_jobs: int = 1,
    ) -> xr.Dataset:
        """Run one closed loop: run ``index`` of study ``seed`` under ``controller``.

        Parameters
        ----------
        controller : str or Controller
            A name of :attr:`controller_names` (built here and closed at the end), or a
            controller (reset by the run, left open).
        index : int or None, default None
            Run index: its true plant, initial state and controller seed; ``None`` for
            the nominal plant (with run 0's initial state and controller seed).
        seed : int, default 0
            Study seed.
        n_jobs : int, default 1
            Batch processes of a controller built here.

        Returns
        -------
        xarray.Dataset
            The run of :func:`snmpc.simulate`, with the attrs ``run`` (-1 for the
            nominal plant), ``study_seed`` and ``experiment``.

        Raises
        ------
        ValueError
            If ``controller`` is not a controller of this experiment, or ``index`` or
            ``seed`` is not a non-negative integer.
        """
        idx, seed = _check_index(index), _check_seed(seed)
        plant = self.run_plant(idx, seed)
        w, problem = plant.w, plant.problem
        x0 = self.initial_state(idx, seed)
        ctrl = (
            self.controller(controller, n_jobs=n_jobs)
            if isinstance(controller, str)
            else controller
        )
        if isinstance(ctrl, Clairvoyant):  # a reference told the plant it controls
            ctrl.reveal(w)
        if problem is not self.problem:
            follow = getattr(ctrl, "follow_signals", None)
            if not callable(follow):
                raise TypeError(
                    f"the study draws the signals {list(self.signals)} per run, but its "
                    f"controller {type(ctrl).__name__} has no follow_signals(problem)"
                )
            follow(problem)
        try:
            run = simulate(
                ctrl,
                plant,
                x0,
                n_steps=self.n_steps,
                apply_steps=self.apply_steps,
                seed=controller_seed(seed, idx or 0),
                u_prev=self.u_prev,
                violation_tol=self.violation_tol,
                certificate=self.certificate(ctrl.problem.horizon),
                estimator=self._run_estimator(problem),
            )
        finally:
            if problem is not self.problem:
                ctrl.follow_signals(self.problem)  # type: ignore[attr-defined]
            if isinstance(controller, str):  # built here: stopped here
                close_controller(ctrl)
        if problem is not self.problem:
            n = run.sizes["step"]
            run["p"] = (("step", "signal"), problem.signal_values(0.0, n))
            run.coords["signal"] = list(problem.signal_names)
        run.attrs["run"] = -1 if idx is None else idx
        run.attrs["study_seed"] = seed
        run.attrs["experiment"] = self.name
        return run

    def _run_estimator(self, problem: Problem) -> Any:
        """A copy of the study's estimator for one run, predicting with its signals."""
        if self.estimator is None:
            return None
        est = copy.deepcopy(self.estimator)
        if problem is not self.problem:
            est.follow_signals(problem)
        return est

    def run_problem(self, index: int | None, seed: int = 0) -> Problem:
        """The problem of run ``index`` of study ``seed``: its drawn signals in place.

        Parameters
        ----------
        index : int or None
            Run index; ``None`` for the nominal run, which draws as run 0.
        seed : int, default 0
            Study seed.

        Returns
        -------
        Problem
            ``problem`` itself where the study draws no signals, else
            ``problem.with_signals`` of one draw of each from the run's stream.

        Raises
        ------
        ValueError
            If ``index`` or ``seed`` is not a non-negative integer.
        """
        index, seed = _check_index(index), _check_seed(seed)
        if not self.signals:
            return self.problem
        seq = np.random.SeedSequence(seed, spawn_key=(SIGNAL_STREAM, index or 0))
        return _draw_signals(self, np.random.default_rng(seq))

    def run_plant(self, index: int | None, seed: int = 0) -> Plant:
        """The true plant of run ``index`` of study ``seed``, as its closed loop meets it.

        Its problem is :meth:`run_problem` (the run's drawn signals), its parameters
        :meth:`plant_parameters`, and its own draws (the problem's disturbances) come
        from the child of the run's controller seed that :func:`snmpc.simulate` gives
        the plant: the run's inputs applied to it (``snmpc replay``) give the run's
        states, under every controller.

        Parameters
        ----------
        index : int or None
            Run index; ``None`` for the nominal plant, which draws as run 0.
        seed : int, default 0
            Study seed.

        Returns
        -------
        Plant
            A new plant.

        Raises
        ------
        ValueError
            If ``index`` or ``seed`` is not a non-negative integer.
        """
        index, seed = _check_index(index), _check_seed(seed)
        run_seed = controller_seed(seed, index or 0)
        draws = np.random.SeedSequence(run_seed.entropy, spawn_key=(*run_seed.spawn_key, PLANT_KEY))
        std = self.settings.measurement_std
        return Plant(
            self.run_problem(index, seed),
            self.plant_parameters(index, seed),
            seed=draws,
            measurement_std=None if std is None else np.broadcast_to(std, self.problem.ny),
        )

    def certificate(self, horizon: int | None = None) -> Certificate | None:
        """The certificate of every plan of this experiment's runs (``None`` when off).

        One per thread and horizon, built on first use (its rollouts are one compiled
        CasADi map).

        Parameters
        ----------
        horizon : int, optional
            The horizon of the plans to certify (a controller of one's own may plan over
            another than the problem's); the problem's when omitted.

        Returns
        -------
        Certificate or None
            On ``certify_samples`` samples of ``sampler``, at the level ``eps_g``, with
            the confidence ``1 - certify_beta`` and the tolerance ``violation_tol``; for
            a problem with disturbances each sample carries a sequence of them drawn
            from the problem's ``disturbance_sampler``, the law the plants draw from,
            whatever the controllers are told. A run's update is certified with the
            signals its controller predicted with (:func:`snmpc.simulate`).
        """
        if not self.certify_samples or not self.problem.nc:
            return None
        n = self.problem.horizon if horizon is None else check_positive_int("horizon", horizon)
        cache = _CERTIFICATES.__dict__.setdefault("built", {})
        key = (self.token, n)
        cert = cache.get(key)
        if cert is None:
            problem = self.problem if n == self.problem.horizon else self.problem.with_horizon(n)
            cert = Certificate(
                problem,
                self.sampler,
                n_samples=self.certify_samples,
                beta=self.certify_beta,
                tol=self.violation_tol,
                eps=self.eps_g,
            )
            if len(cache) >= 8:
                cache.pop(next(iter(cache)))
            cache[key] = cert
        return cert

    def metrics_of(self, run: xr.Dataset) -> dict[str, float]:
        """Return every figure of one run: :func:`snmpc.run_summary`, then the experiment's.

        Parameters
        ----------
        run : xarray.Dataset
            A run of this experiment.

        Returns
        -------
        dict of str to float
            The built-in figures, then one entry per metric of ``metrics``.
        """
        out: dict[str, float] = run_summary(run)
        if self.problem.has_outputs:
            out.update(_estimate_errors(run, self.problem))
        for m in self.metrics:
            out[m.name] = m(run)
        return out

    # -- description -----------------------------------------------------------------------
    def shown(self) -> dict[str, Any]:
        """Return what a report shows of the experiment, in plain JSON.

        Returns
        -------
        dict
            ``name``, ``description``, ``labels``, ``units``, ``time_unit``,
            ``run_label``, ``typical_by``, the problem's ``states``, ``inputs`` and
            ``constraints``, and ``metrics``: per distribution metric its name, label,
            unit and thresholds.
        """
        p = self.problem
        builtin = [Metric("closed_loop_cost", _nan, label="Closed-loop cost")]
        for c in p.constraint_names:
            label, unit = self.labels.get(c, c), self.units.get(c, "")
            builtin += [
                Metric(f"min_margin_{c}", _nan, label=f"Smallest margin of {label}", unit=unit),
                Metric(f"violation_steps_{c}", _nan, label=f"Periods violating {label}"),
                Metric(
                    f"violation_time_{c}",
                    _nan,
                    label=f"Time violating {label}",
                    unit=self.time_unit,
                ),
                Metric(
                    f"violation_max_{c}", _nan, label=f"Largest violation of {label}", unit=unit
                ),
            ]
        builtin += [
            Metric(
                name, _nan, label=f"RMS error of the estimate of {self.labels.get(x, x)}",
                unit=self.units.get(x, ""),
            )
            for x, name in zip(p.states, _estimate_names(p), strict=False)
        ]  # fmt: skip
        return {
            "name": self.name,
            "description": self.description,
            "labels": dict(self.labels),
            "units": dict(self.units),
            "time_unit": self.time_unit,
            "run_label": self.run_label,
            "typical_by": self.typical_by,
            "states": list(p.states),
            "inputs": list(p.inputs),
            "constraints": list(p.constraint_names),
            "metrics": [
                {**m.describe(), "unit": m.unit or self.units.get(m.name, "")}
                for m in (*builtin, *self.metrics)
            ],
            "figures": [
                *run_summary_keys(p.constraint_names),
                *_estimate_names(p),
                *(m.name for m in self.metrics),
            ],
            "problem": (
                f"{p.name}: states {', '.join(p.states)}; inputs {', '.join(p.inputs)}; "
                f"uncertain {', '.join(p.parameters) or 'nothing'}; constraints "
                f"{', '.join(p.constraint_names) or 'none'}; tau {p.tau:g}"
                f"{' ' + self.time_unit if self.time_unit else ''}, horizon {p.horizon}, "
                f"{p.substeps} RK4 substeps"
            ),
        }

    def to_dict(self) -> dict[str, Any]:
        """Return the experiment's settings in plain JSON, to store and to compare.

        A resumed campaign must be the same study as the stored one, so the dictionary
        identifies what a run depends on: the problem by its
        :meth:`~snmpc.Problem.fingerprint`; samplers by their ``repr`` (memory
        addresses left out) and a digest of a fixed draw (``<name>_draws``), which
        tells two data sets or two functions apart; the metrics and the controllers
        of one's own by name and a digest of their source code (``metrics_code``,
        ``controllers_code``).

        Returns
        -------
        dict
            One entry per field (``metrics`` and ``controllers`` by name), the problem
            summarized, and ``n_steps``.
        """
        p = self.problem
        x0 = self.x0.tolist() if isinstance(self.x0, np.ndarray) else _describe(self.x0)
        return _jsonable(
            {
                "name": self.name,
                "problem": {
                    "name": p.name,
                    "states": list(p.states),
                    "inputs": list(p.inputs),
                    "parameters": dict(zip(p.parameters, p.w_nominal.tolist(), strict=True)),
                    "constraints": list(p.constraint_names),
                    "tau": p.tau,
                    "horizon": p.horizon,
                    "fingerprint": p.fingerprint(),
                },
                "x0": x0,
                "duration": self.duration,
                "n_steps": self.n_steps,
                "plants": _describe(self.plants),
                "sampler": _describe(self.sampler),
                "u_prev": None if self.u_prev is None else self.u_prev.tolist(),
                **self.settings.fingerprint(),
                "metrics": [m.name for m in self.metrics],
                "controllers": list(self.controllers),
                "parameters": dict(self.parameters),
                **self.identity,
            }
        )

    def __repr__(self) -> str:
        return (
            f"Experiment(name={self.name!r}, problem={self.problem!r}, "
            f"duration={self.duration}, apply_steps={self.apply_steps})"
        )


Experiment.__init__.__signature__ = signature(  # type: ignore[attr-defined]
    [
        p
        for name, p in inspect.signature(Experiment.__init__).parameters.items()
        if name != "self" and p.kind is not p.VAR_KEYWORD
    ]
    + [
        inspect.Parameter(
            f.name,
            inspect.Parameter.KEYWORD_ONLY,
            default=(f.default if f.default is not dataclasses.MISSING else None),
        )
        for f in dataclasses.fields(Presentation)
    ],
    _DECLARED,
)


# The presentation's fields read as attributes of the experiment (``experiment.labels``).
def _shown_property(name: str) -> property:
    def get(self: Experiment) -> Any:
        return getattr(self.presentation, name)

    get.__doc__ = f"The presentation's ``{name}`` (``Presentation``)."
    return property(get)


for _name in PRESENTATION:
    setattr(Experiment, _name, _shown_property(_name))
# Every setting reads as an attribute of the experiment (``experiment.eps_g``), and its
# doc joins the class's: both generated from the declarations.
for _name in _DECLARED:
    setattr(Experiment, _name, setting_property(_name, "settings"))
Experiment.__doc__ = (Experiment.__doc__ or "").replace("    {settings}", parameters_doc(_DECLARED))


def setting_defaults() -> dict[str, Any]:
    """What a study stored before a setting existed ran with: every default, by name.

    Returns
    -------
    dict
        The defaults of the declared settings and of the experiment's own fields.
    """
    return {
        k: p.default
        for k, p in inspect.signature(Experiment.__init__).parameters.items()
        if p.kind is p.KEYWORD_ONLY
        and p.default is not inspect.Parameter.empty
        and k not in ("settings", "controllers", "presentation", "labels", "units", "parameters")
    }


_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def _describe(obj: Any) -> str:
    """``repr(obj)`` without memory addresses, which differ from one process to the next."""
    return _ADDRESS.sub("", repr(obj))


def _draws_digest(sampler: Any) -> str | None:
    """A digest of a fixed draw: equal for samplers that draw the same values.

    Written to 10 significant digits, so that a last-bit difference of the arithmetic
    (another BLAS) does not tell equal samplers apart.
    """
    if not isinstance(sampler, Sampler):
        return None
    W = np.asarray(sampler.sample(np.random.default_rng(20251215), 16), dtype=float)
    text = ",".join(f"{v:.10g}" for v in W.ravel())
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _code_digest(fn: Any) -> str:
    """A digest of what a callable computes: its source code, and the values it carries.

    Sources are compared rather than bytecode, which changes with the Python version. A
    ``functools.partial`` adds its arguments; an object with ``__call__`` its class's
    source and its repr; a class its source.
    """
    parts: list[str] = []

    def add(obj: Any, depth: int = 0) -> None:
        if depth > 3:
            parts.append(_describe(obj))
            return
        if isinstance(obj, functools.partial):
            add(obj.func, depth + 1)
            parts.append(_describe((obj.args, sorted(obj.keywords.items()))))
            return
        target = getattr(obj, "__func__", obj)
        if inspect.isfunction(target) or inspect.isclass(target):
            parts.append(_source(target))
            if inspect.isfunction(target):
                closure = [c.cell_contents for c in target.__closure__ or () if _filled(c)]
                parts.append(_describe((target.__defaults__, target.__kwdefaults__, closure)))
            return
        if inspect.isbuiltin(target) or not callable(target):
            parts.append(_describe(target))
            return
        parts.append(_source(type(target)))  # a callable object: its class, its state
        parts.append(_describe(target))

    try:
        add(fn)
    except Exception:  # a digest must never stop a study: fall back on the repr
        parts = [_describe(fn)]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def _filled(cell: Any) -> bool:
    try:
        cell.cell_contents  # noqa: B018 - an empty cell raises
    except ValueError:
        return False
    return True


def _source(obj: Any) -> str:
    try:
        return inspect.getsource(obj)
    except Exception:  # no file (a REPL, a file edited since), or a tokenizer error
        code = getattr(obj, "__code__", None)
        if code is None:
            return _describe(obj)
        return f"{code.co_code.hex()} {_describe(code.co_consts)} {code.co_names}"


def _estimate_names(p: Problem) -> tuple[str, ...]:
    """The figures of the estimate's error: one per state, for a problem with outputs."""
    return tuple(f"estimate_rmse_{x}" for x in p.states) if p.has_outputs else ()


def _estimate_errors(run: xr.Dataset, p: Problem) -> dict[str, float]:
    """Per state, the root mean square of ``x_estimate - x`` over the run's periods (NaN
    for a run that acted on the exact state)."""
    names = _estimate_names(p)
    if "x_estimate" not in run:
        return dict.fromkeys(names, math.nan)
    err = run["x_estimate"].values - run["x"].values
    seen = np.all(np.isfinite(err), axis=1)  # the periods the controller acted on
    rms = np.sqrt(np.mean(err[seen] ** 2, axis=0)) if seen.any() else np.full(p.nx, np.nan)
    return {name: float(v) for name, v in zip(names, rms, strict=True)}


def _check_sensing(e: Experiment) -> None:
    """The sensors' noise and the estimator: only for a problem with outputs, one noise
    level for every output or one per output."""
    p, std = e.problem, e.settings.measurement_std
    if not p.has_outputs:
        for name, value in (("measurement_std", std), ("estimator", e.estimator)):
            if value is not None:
                raise ValueError(
                    f"{name}={short_repr(value)} given, but problem {p.name!r} has no "
                    "outputs: its controllers measure the exact state (give the problem "
                    "outputs=[...])"
                )
        return
    if isinstance(std, tuple) and len(std) not in (1, p.ny):
        raise ValueError(
            f"measurement_std={list(std)} gives {len(std)} values for the {p.ny} outputs "
            f"{list(p.output_names)} of problem {p.name!r}: give one, or one per output"
        )
    if e.estimator is None:
        return
    check_estimator(e.estimator)
    own = getattr(e.estimator, "problem", None)
    if isinstance(own, Problem) and (own.states, own.output_names) != (p.states, p.output_names):
        raise ValueError(
            f"estimator={short_repr(e.estimator)} is built on problem {own.name!r} measuring "
            f"{list(own.output_names)}, but problem {p.name!r} measures {list(p.output_names)}"
        )
    if e.signals and not callable(getattr(e.estimator, "follow_signals", None)):
        raise TypeError(
            f"the study draws the signals {list(e.signals)} per run, but its estimator "
            f"{type(e.estimator).__name__} has no follow_signals(problem)"
        )
    try:
        copy.deepcopy(e.estimator)
    except Exception as exc:
        raise TypeError(
            f"estimator={short_repr(e.estimator)} cannot be copied for each run: {exc}"
        ) from None


def _drawn_signals(e: Experiment, p: Problem) -> dict[str, Any]:
    """The study's ``signals`` checked: the problem's, callables, a trial draw finite."""
    if not isinstance(e.signals, Mapping):
        raise TypeError(f"signals must map signal names to fn(rng), got {type(e.signals).__name__}")
    for name, fn in e.signals.items():
        if name not in p.signal_names:
            raise ValueError(
                f"signals names {name!r}, which is no signal of problem {p.name!r}; its "
                f"signals are {list(p.signal_names)}"
            )
        if not callable(fn):
            raise TypeError(f"signal {name!r}: fn(rng) must be callable, got {fn!r}")
    drawn = dict(e.signals)
    if drawn:  # a trial draw over a run and a horizon beyond it
        object.__setattr__(e, "signals", drawn)
        n = int(math.ceil(e.duration / p.tau - 1e-9)) + p.horizon + 1
        _draw_signals(e, np.random.default_rng(1)).signal_values(0.0, n)
    return drawn


def _draw_signals(e: Experiment, rng: np.random.Generator) -> Problem:
    sources = {}
    for name, fn in e.signals.items():
        try:
            sources[name] = fn(rng)
        except Exception as exc:
            raise type(exc)(f"signal {name!r}: fn(rng) failed: {exc}") from None
    return e.problem.with_signals(sources)


def _check_positive(problem: Problem, W: np.ndarray, what: str) -> None:
    """Refuse a draw that changes the sign of a parameter declared positive."""
    bad = np.argwhere(W <= 0)
    if bad.size:
        i, j = (int(v) for v in bad[0])
        raise ValueError(
            f"{what} drew {problem.parameters[j]}={W[i, j]:g} <= 0, but the problem's "
            "parameters are positive (Problem(positive_parameters=True)): narrow the "
            "distribution, or declare signed parameters"
        )


def _nan(run: xr.Dataset) -> float:  # placeholder fn of the built-in metrics' descriptions
    return math.nan


#: Names of the built-in figures of :func:`snmpc.run_summary` that are not per constraint.
_RESERVED = frozenset(SUMMARY_KEYS)


def _metrics(value: Any) -> tuple[Metric, ...]:
    """The experiment's metrics as a tuple of :class:`Metric`, names checked."""
    if isinstance(value, Mapping):
        items = [v if isinstance(v, Metric) else Metric(k, v) for k, v in value.items()]
    elif isinstance(value, str) or not isinstance(value, Sequence | tuple | list):
        raise TypeError(
            f"metrics must be a sequence of Metric or callables, or a mapping, got {value!r}"
        )
    else:
        items = []
        for v in value:
            if isinstance(v, Metric):
                items.append(v)
            elif callable(v):
                items.append(Metric(getattr(v, "__name__", ""), v))
            else:
                raise TypeError(f"a metric must be a Metric or a callable, got {v!r}")
    names = [m.name for m in items]
    for n in names:
        if n in _RESERVED or n.startswith(("min_margin_", "violation_", "estimate_rmse_")):
            raise ValueError(f"metric name {n!r} is taken by a built-in figure")
        if names.count(n) > 1:
            raise ValueError(f"metric name {n!r} repeats")
    return tuple(items)


def _jsonable(value: Any) -> Any:
    """``value`` with numpy scalars and arrays, tuples and odd objects made plain JSON."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return repr(value)


def experiment_json(experiment: Experiment) -> str:
    """The experiment's :meth:`~Experiment.to_dict` as compact JSON (a run attribute)."""
    return json.dumps(experiment.to_dict(), sort_keys=True)
