"""Every setting of the controllers and of a study, declared once.

A setting is a field of one of the frozen groups below (sampling, clustering, margins,
soft constraints, solving, timing, evaluation), declared with :func:`setting`: its default, its
constraint and a one-line doc. Everything else is generated from these declarations: the
validation (each group checks its fields at construction), the numpydoc text of the
constructors, their keyword shortcuts and signatures, the command-line options and the
fingerprint a stored study is compared by. A new setting is one declaration, plus the
code that uses it. The anchors are do-mpc's settings dataclasses and scikit-learn's
``_parameter_constraints``; unlike the latter, the constraint and the doc sit on the field.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._adaptive import AdaptiveSampleSize
from ._stochastic import MARGINS
from ._transcription import check_solver_options
from ._validation import (
    check_buffer_size,
    check_choice,
    check_nonnegative_int,
    check_nonnegative_real,
    check_open_unit,
    check_positive_int,
    check_positive_real,
    check_solver,
    check_timing,
)

__all__ = [
    "Settings",
    "Sampling",
    "Clustering",
    "Margins",
    "SoftConstraints",
    "Solving",
    "Timing",
    "Evaluation",
    "Declaration",
    "declarations",
]


# -- constraints -----------------------------------------------------------------------------
class Constraint:
    """What values a setting takes: checks and normalizes one, and describes itself.

    ``kind`` is the numpydoc type; ``cli`` tells the command line how to read the value
    (``"int"``, ``"float"``, ``"str"``, ``"bool"``, ``"count_or_auto"``, a tuple of
    choices, or ``None`` when it is set in Python or with ``--set`` only).
    """

    kind = "object"
    cli: Any = None

    def __call__(self, name: str, value: Any) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError


class Integer(Constraint):
    kind, cli = "int", "int"

    def __init__(self, low: int = 1) -> None:
        self.low = low

    def __call__(self, name: str, value: Any) -> int:
        return (check_positive_int if self.low == 1 else check_nonnegative_int)(name, value)


class Real(Constraint):
    """A finite real number: positive, non-negative, or in the open unit interval."""

    kind, cli = "float", "float"

    def __init__(self, where: str) -> None:
        self.check = {
            "positive": check_positive_real,
            "nonnegative": check_nonnegative_real,
            "unit": check_open_unit,
        }[where]

    def __call__(self, name: str, value: Any) -> float:
        return self.check(name, value)


class Options(Constraint):
    def __init__(self, *choices: str) -> None:
        self.choices = choices
        self.kind = "{" + ", ".join(f'"{c}"' for c in choices) + "}"
        self.cli = choices

    def __call__(self, name: str, value: Any) -> str:
        return check_choice(name, value, self.choices)


class Flag(Constraint):
    kind, cli = "bool", "bool"

    def __call__(self, name: str, value: Any) -> bool:
        if not isinstance(value, bool | np.bool_):
            raise TypeError(f"{name} must be a bool, got {value!r}")
        return bool(value)


class Optional(Constraint):
    """``None`` (the documented meaning of leaving the setting out) or ``inner``."""

    def __init__(self, inner: Constraint) -> None:
        self.inner = inner
        self.kind = f"{inner.kind}, optional"
        self.cli = inner.cli

    def __call__(self, name: str, value: Any) -> Any:
        return None if value is None else self.inner(name, value)


class SampleCount(Constraint):
    kind, cli = 'int, "auto" or AdaptiveSampleSize', "count_or_auto"

    def __call__(self, name: str, value: Any) -> int | str | AdaptiveSampleSize:
        if isinstance(value, AdaptiveSampleSize) or value == "auto":
            return value
        if isinstance(value, str):
            raise ValueError(f"{name} must be an integer or 'auto', got {value!r}")
        return check_positive_int(name, value)


class CountPair(Constraint):
    kind = "(int, int)"

    def __call__(self, name: str, value: Any) -> tuple[int, int]:
        if not (isinstance(value, Sequence) and not isinstance(value, str) and len(value) == 2):
            raise TypeError(f"{name} must be a pair (low, high), got {value!r}")
        low, high = (check_positive_int(name, v) for v in value)
        if low > high:
            raise ValueError(f"{name}=({low}, {high}): low exceeds high")
        return low, high


class Deviations(Constraint):
    """Non-negative finite standard deviations: one number for every component, or one
    per component (their count is checked where the components are known)."""

    kind = "float or tuple of float"
    cli = None

    def __call__(self, name: str, value: Any) -> float | tuple[float, ...]:
        if isinstance(value, np.ndarray):
            value = value.tolist() if value.ndim else value.item()
        if isinstance(value, Sequence) and not isinstance(value, str):
            if not len(value):
                raise ValueError(f"{name} must give at least one value, got {value!r}")
            return tuple(check_nonnegative_real(f"{name}[{i}]", v) for i, v in enumerate(value))
        return check_nonnegative_real(name, value)


class SolverName(Constraint):
    kind, cli = "str", "str"

    def __call__(self, name: str, value: Any) -> str:
        return check_solver(value)


class SolverOptions(Constraint):
    """A dict of solver options (checked against the solver by :class:`Settings`)."""

    kind = "dict, optional"

    def __call__(self, name: str, value: Any) -> dict[str, Any] | None:
        if value is None:
            return None
        if not isinstance(value, Mapping):
            raise TypeError(f"{name} must be a dict, got {type(value).__name__}")
        return dict(value)


@dataclass(frozen=True)
class Spec:
    """The declaration of one setting beside its field (see :func:`setting`)."""

    constraint: Constraint
    doc: str
    #: The version that introduced it: a study stored before ran with the default, so the
    #: fingerprint leaves the setting out while it has its default.
    since: str | None = None
    #: Whether it changes the runs: a stored study differing only in such settings is
    #: the same study (the certificate's, drawn on a stream of its own).
    changes_runs: bool = True


def setting(
    default: Any,
    constraint: Constraint,
    doc: str,
    *,
    since: str | None = None,
    changes_runs: bool = True,
) -> Any:
    """Declare a setting: the field of a group with its default, constraint and doc."""
    return field(
        default=default,
        metadata={"spec": Spec(constraint, " ".join(doc.split()), since, changes_runs)},
    )


# -- groups ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Group:
    """A frozen group of settings, each checked and normalized at construction."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = f.metadata["spec"].constraint(f.name, getattr(self, f.name))
            object.__setattr__(self, f.name, value)
        self.check()

    def check(self) -> None:
        """Run the checks that join several settings of the group (none by default)."""

    def replace(self, **changes: Any) -> Group:
        """Return a copy with some settings changed, checked again.

        Parameters
        ----------
        **changes : Any
            New values, by name.

        Returns
        -------
        Group
            The copy.
        """
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class Sampling(Group):
    """How many uncertainties each update draws, and how many batches it keeps."""

    n_samples: Any = setting(
        25,
        SampleCount(),
        """``N_n``, deterministic problems solved per update; ``"auto"`` grows it while the
        clustering of consecutive updates is unstable and shrinks it when it is stable,
        within ``n_samples_bounds`` (an :class:`~snmpc.clustering.AdaptiveSampleSize` of
        your own is taken as it is).""",
    )
    n_samples_bounds: tuple[int, int] = setting(
        (10, 50),
        CountPair(),
        """With ``n_samples="auto"``: the smallest and largest ``N_n``.""",
        since="0.2",
    )
    sample_budget_ms: float | None = setting(
        None,
        Optional(Real("positive")),
        """With ``n_samples="auto"``: the most a batch may cost, on the clock of
        ``iteration_ms`` and ``clock``.""",
        since="0.2",
    )
    buffer_batches: int = setting(
        4, Integer(), """``q``: batches kept in the FIFO buffer, ``n_b = q * N_n`` samples."""
    )
    buffer_reading: str = setting(
        "current",
        Options("current", "previous"),
        """Select from the buffer with the batch just solved (``"current"``), or from the
        ``q`` batches before it (``"previous"``, the paper's "available k-1 datasets"; the
        first update, with nothing before it, uses its own batch).""",
    )
    disturbances_known: bool = setting(
        False,
        Flag(),
        """Tell the scenario controllers the distribution of the problem's disturbances
        (its ``disturbance_sampler``): each sample of the batch, and so each scenario,
        then carries a disturbance sequence over the horizon; otherwise they predict
        with the disturbances' nominal values. Only for a problem with disturbances; a
        controller's own ``disturbance_sampler`` takes precedence.""",
        since="0.3",
    )

    def sample_size(self, timing: Timing) -> tuple[AdaptiveSampleSize | None, int, int]:
        """Return the policy of ``N_n`` and the smallest and largest batch.

        Parameters
        ----------
        timing : Timing
            The clock an adaptive policy's budget is measured on.

        Returns
        -------
        tuple
            The policy (``None`` for a fixed count; a fresh one each call, since a
            policy has a state), the smallest and the largest ``N_n``.
        """
        n = self.n_samples
        if isinstance(n, AdaptiveSampleSize):
            return n, n.low, n.high
        if n != "auto":
            return None, n, n
        low, high = self.n_samples_bounds
        policy = AdaptiveSampleSize(
            low,
            high,
            budget_ms=self.sample_budget_ms,
            iteration_ms=timing.iteration_ms,
            clock=timing.clock,
        )
        return policy, low, high


@dataclass(frozen=True)
class Clustering(Group):
    """How the buffer is clustered into representatives."""

    n_clusters: int = setting(
        3, Integer(), """``n_cl``, the number of representatives (clusters)."""
    )
    standardize: bool = setting(
        True,
        Flag(),
        """Z-score the clustering features (default) or cluster them in their own units.""",
    )
    n_init: int = setting(
        10,
        Integer(),
        """Initializations of the clustering's KMeans, the best of which is kept.""",
        since="0.2",
    )
    random_state: int = setting(
        0, Integer(low=0), """Seed of the clustering's KMeans.""", since="0.3"
    )


@dataclass(frozen=True)
class Margins(Group):
    """The variance terms of the scenario problem: how cautious it is."""

    eps_j: float = setting(
        0.1, Real("unit"), """``eps_J`` in (0, 1): level of the cost's variance terms."""
    )
    eps_g: float = setting(
        0.1,
        Real("unit"),
        """``eps_g`` in (0, 1): the probability of violating a constraint the margins are
        set for.""",
    )
    margin: str = setting(
        "paper",
        Options(*MARGINS, "calibrated"),
        """Margin rule: ``(1 - eps)/eps`` (paper), ``sqrt((1 - eps)/eps)`` (Cantelli) or
        ``Phi^-1(1 - eps)`` (Gaussian) times the within-cluster standard deviation, or
        ``"calibrated"``: at every update the least tightening whose plan is certified at
        ``eps_g`` on the belief (see :mod:`snmpc.nmpc`).""",
    )
    calibration_beta: float = setting(
        0.05,
        Real("unit"),
        """With ``margin="calibrated"``: one minus the confidence of an update's
        certificate, shared by its trials.""",
        since="0.3",
    )
    calibration_rollouts: int = setting(
        1000,
        Integer(),
        """With ``margin="calibrated"``: fresh draws of the belief each trial's plan is
        rolled out on.""",
        since="0.3",
    )
    calibration_trials: int = setting(
        8,
        Integer(),
        """With ``margin="calibrated"``: the most trials (a solve and its rollouts) of an
        update.""",
        since="0.3",
    )
    calibration_steps: int | None = setting(
        None,
        Optional(Integer()),
        """With ``margin="calibrated"``: the leading prediction steps whose violation a
        trial counts; ``None``, the whole horizon (a plan certified not to violate anywhere
        along it, which in closed loop is more cautious than ``eps_g`` per period), ``1``
        the next period only (the risk of the state the plan leads to first).""",
        since="0.3",
    )
    calibration_time_ms: float | None = setting(
        None,
        Optional(Real("positive")),
        """With ``margin="calibrated"``: the wall time an update's trials may take; the best
        plan so far is used when it runs out (the runs then depend on the machine).""",
        since="0.3",
    )


@dataclass(frozen=True)
class SoftConstraints(Group):
    """The soft constraints: ``c <= mu`` with a penalty on the slack ``mu >= 0``."""

    rho: float = setting(
        10.0, Real("nonnegative"), """Slack penalty weight of every controller's problems."""
    )
    deterministic_rho: float | None = setting(
        None,
        Optional(Real("nonnegative")),
        """Slack weight of the deterministic problems (the nominal MPC's and the batch's)
        when it differs from ``rho``.""",
        since="0.3",
    )
    deterministic_penalty: str = setting(
        "quadratic",
        Options("quadratic", "linear"),
        """Slack penalty of the nominal and batch problems: ``rho mu^2`` or ``rho mu``.""",
    )
    stochastic_penalty: str = setting(
        "linear",
        Options("quadratic", "linear"),
        """Slack penalty of the scenario problem: ``rho mu^2`` or ``rho mu``.""",
    )
    slack: str = setting(
        "vector",
        Options("vector", "scalar", "stepwise"),
        """One slack per constraint component, one shared, or one per prediction step.""",
    )

    @property
    def rho_deterministic(self) -> float:
        """The slack weight of the deterministic problems."""
        return self.rho if self.deterministic_rho is None else self.deterministic_rho


@dataclass(frozen=True)
class Solving(Group):
    """The NLP solver of every problem."""

    solver: str = setting(
        "ipopt",
        SolverName(),
        """NLP solver: ``"ipopt"`` (the paper's), ``"fast"`` (a condensed SQP kept only
        when it converges with the constraints satisfied, else IPOPT; see
        benchmarks/README.md), ``"fatrop"`` or another CasADi ``nlpsol`` plugin.""",
    )
    solver_options: dict[str, Any] | None = setting(
        None, SolverOptions(), """Options of the solver, for every problem."""
    )


@dataclass(frozen=True)
class Timing(Group):
    """When inputs are applied and how much time a batch may take."""

    apply_steps: int = setting(
        1,
        Integer(),
        """``m``: inputs of each plan applied before the next update (the paper: 5), at most
        the horizon.""",
    )
    mode: str = setting(
        "sync",
        Options("sync", "async"),
        """``"sync"``: each batch solved after the measurement; ``"async"``: the next
        batch solved by background workers while the plant runs, at the predicted
        state.""",
        since="0.2",
    )
    deadline_ms: float | None = setting(
        None,
        Optional(Real("positive")),
        """Budget of each batch in ms: the samples solved by then are used, the rest
        missed and counted.""",
        since="0.2",
    )
    iteration_ms: float | None = setting(
        None,
        Optional(Real("positive")),
        """Simulated clock of ``deadline_ms``: modelled ms per solver iteration of a
        batch (needed with ``deadline_ms`` unless ``clock="wall"``).""",
        since="0.2",
    )
    clock: str = setting(
        "simulated",
        Options("simulated", "wall"),
        """What measures ``deadline_ms``: the simulated clock (deterministic) or the wall
        clock (a real plant; runs then depend on the machine).""",
        since="0.2",
    )
    async_refresh: bool = setting(
        False,
        Flag(),
        """With ``mode="async"``: solve each update's batch again at the measured state, in
        the background, for the buffer of the later updates.""",
        since="0.2",
    )

    def check(self) -> None:
        """Refuse a deadline on the simulated clock without its ``iteration_ms``."""
        check_timing(self.mode, self.deadline_ms, self.iteration_ms, self.clock)


@dataclass(frozen=True)
class Evaluation(Group):
    """How a study meets and judges a run: the plants' sensors, the violation tolerance
    and the certificate."""

    measurement_std: float | tuple[float, ...] | None = setting(
        None,
        Optional(Deviations()),
        """The standard deviation of the noise of each plant's sensors, in the units of
        the problem's outputs: one number for every output or one per output (a problem
        with ``outputs`` only). The controllers then act on the estimator's estimate
        (the extended Kalman filter by default); ``None`` measures the outputs exactly.""",
        since="0.3",
    )

    violation_tol: float = setting(
        1e-4,
        Real("positive"),
        """A plant constraint value above it counts as a violation (units of ``c``).""",
    )
    certify_samples: int = setting(
        100,
        Integer(low=0),
        """``N_v``: every plan is certified on that many fresh samples of the belief at the
        level ``eps_g``; 0 turns the certificate off.""",
        changes_runs=False,
    )
    certify_beta: float = setting(
        0.05,
        Real("unit"),
        """One minus the confidence of the certificate's bound.""",
        changes_runs=False,
    )


#: The groups of :class:`Settings`, by attribute name.
GROUPS: dict[str, type[Group]] = {
    "sampling": Sampling,
    "clustering": Clustering,
    "margins": Margins,
    "soft": SoftConstraints,
    "solving": Solving,
    "timing": Timing,
    "evaluation": Evaluation,
}


@dataclass(frozen=True)
class Declaration:
    """One setting as declared.

    Parameters
    ----------
    name : str
        Its name, the same in Python, on the command line and in stored files.
    group : str
        The attribute of :class:`Settings` holding its group.
    default : Any
        Its default.
    spec : Spec
        Its constraint, doc and history.
    """

    name: str
    group: str
    default: Any
    spec: Spec

    @property
    def doc(self) -> str:
        return self.spec.doc

    def numpydoc(self, indent: str = "    ") -> str:
        """Return the setting's entry in a numpydoc Parameters section.

        Parameters
        ----------
        indent : str, default "    "
            The indentation of the entry's first line.

        Returns
        -------
        str
            The entry.
        """
        kind = self.spec.constraint.kind
        default = "" if self.default is None else f", default {_show(self.default)}"
        if self.default is None and not kind.endswith("optional"):
            default = ", optional"
        text = textwrap.wrap(
            self.spec.doc, 88 - len(indent) - 4, break_long_words=False, break_on_hyphens=False
        )
        body = "\n".join(f"{indent}    {line}" for line in text)
        return f"{indent}{self.name} : {kind}{default}\n{body}"


def _show(value: Any) -> str:
    return f'"{value}"' if isinstance(value, str) else repr(value)


def declarations() -> dict[str, Declaration]:
    """Every setting, by name, in the order of its group and its declaration."""
    out: dict[str, Declaration] = {}
    for gname, group in GROUPS.items():
        for f in dataclasses.fields(group):
            if f.name in out:  # pragma: no cover - a declaration error, caught by the tests
                raise TypeError(f"setting {f.name!r} is declared twice")
            out[f.name] = Declaration(f.name, gname, f.default, f.metadata["spec"])
    return out


_DECLARATIONS = declarations()

#: Names settings had before they were given one name everywhere: refused with the new one.
RENAMED = {
    "penalty": "deterministic_penalty",
    "batch_penalty": "deterministic_penalty",
    "batch_rho": "deterministic_rho",
}


class Settings:
    """All the settings of the controllers and of a study, in frozen groups.

    ``Settings(eps_g=0.2, n_clusters=5)`` sets settings by name (each is declared in
    one group, see :func:`declarations`); ``Settings(margins=Margins(...))`` sets a
    group whole. Every setting reads as an attribute (``settings.eps_g``); a copy
    with changes is :meth:`replace`. Validated at construction: a bad value fails with
    its name before any work starts, an unknown name is refused by name.

    Parameters
    ----------
    sampling, clustering, margins, soft, solving, timing, evaluation : Group, optional
        The groups; their defaults when omitted.
    {settings}

    Raises
    ------
    TypeError
        If a name is no setting, or a value has the wrong type.
    ValueError
        If a value is out of its range or a choice is unknown.
    """

    __slots__ = tuple(GROUPS)

    def __init__(self, **values: Any) -> None:
        groups = {g: values.pop(g, None) for g in GROUPS}
        for gname, value in groups.items():
            cls = GROUPS[gname]
            if value is None:
                value = cls()
            elif not isinstance(value, cls):
                raise TypeError(f"{gname} must be a {cls.__name__}, got {type(value).__name__}")
            object.__setattr__(self, gname, value)
        by_group: dict[str, dict[str, Any]] = {}
        for name, value in values.items():
            by_group.setdefault(_declared(name, "Settings").group, {})[name] = value
        for gname, changes in by_group.items():
            object.__setattr__(self, gname, getattr(self, gname).replace(**changes))
        self._check()

    def _check(self) -> None:
        s: Any = self
        if s.solver_options is not None:
            # tried on a one-variable problem, so that a bad option fails here, with its
            # name, without building (or compiling) a solver of the model
            for penalty in {s.deterministic_penalty, s.stochastic_penalty}:
                check_solver_options(s.solver, s.solver_options, penalty)

    def __setattr__(self, name: str, value: Any) -> None:
        raise dataclasses.FrozenInstanceError(f"cannot assign to field {name!r}")

    def replace(self, **values: Any) -> Settings:
        """Return a copy with some settings (or groups) changed, checked again.

        Parameters
        ----------
        sampling, clustering, margins, soft, solving, timing, evaluation : Group, optional
            Groups to replace whole.
        {settings}

        Returns
        -------
        Settings
            The copy; these settings are unchanged.

        Raises
        ------
        TypeError
            If a name is no setting.
        ValueError
            If a value is refused.
        """
        current = {g: getattr(self, g) for g in GROUPS if g not in values}
        return Settings(**current, **values)

    def check_buffer(self, n_clusters: int | None = None) -> None:
        """Refuse more representatives than the smallest buffer holds.

        Parameters
        ----------
        n_clusters : int, optional
            The representatives; ``n_clusters`` of these settings when omitted.

        Raises
        ------
        ValueError
            If they exceed ``buffer_batches`` times the smallest ``N_n``.
        """
        _, low, _ = self.sampling.sample_size(self.timing)
        check_buffer_size(
            self.n_clusters if n_clusters is None else n_clusters,  # type: ignore[attr-defined]
            low,
            self.buffer_batches,  # type: ignore[attr-defined]
        )

    def to_dict(self) -> dict[str, Any]:
        """Return every setting by name.

        Returns
        -------
        dict
            Name to value, in the order of the declarations.
        """
        return {n: getattr(self, n) for n in _DECLARATIONS}

    def fingerprint(self) -> dict[str, Any]:
        """Return the settings a stored study is identified by.

        A setting newer than the first stored studies is left out while it has its
        default, which is what those studies ran with.

        Returns
        -------
        dict
            Name to value.
        """
        return {
            n: getattr(self, n)
            for n, d in _DECLARATIONS.items()
            if d.spec.since is None or not _same(getattr(self, n), d.default)
        }

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Settings):
            return NotImplemented
        return all(getattr(self, g) == getattr(other, g) for g in GROUPS)

    def __hash__(self) -> int:  # pragma: no cover - settings are not used as keys
        return hash(tuple(getattr(self, g) for g in GROUPS))

    def __repr__(self) -> str:
        changed = [
            f"{n}={getattr(self, n)!r}"
            for n, d in _DECLARATIONS.items()
            if not _same(getattr(self, n), d.default)
        ]
        return f"Settings({', '.join(changed)})"

    def __reduce__(self) -> Any:
        return (_settings_from_groups, (tuple(getattr(self, g) for g in GROUPS),))


def _settings_from_groups(groups: tuple[Group, ...]) -> Settings:
    return Settings(**dict(zip(GROUPS, groups, strict=True)))


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    try:
        return bool(a == b)
    except Exception:  # pragma: no cover - objects without a boolean ==
        return a is b


def setting_property(name: str, holder: str) -> property:
    """A read-only attribute that reads setting ``name`` from attribute ``holder`` (a group
    of :class:`Settings`, or the settings of an object that has them), with its doc."""

    def get(self: Any) -> Any:
        return getattr(getattr(self, holder), name)

    get.__doc__ = _DECLARATIONS[name].doc
    return property(get)


def signature(leading: Sequence[inspect.Parameter], uses: Iterable[str]) -> inspect.Signature:
    """A constructor's signature: ``self``, its own parameters, then its settings as
    keywords with their defaults."""
    params = [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD), *leading]
    params += [
        inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, default=_DECLARATIONS[n].default)
        for n in uses
    ]
    return inspect.Signature(params)


for _name, _d in _DECLARATIONS.items():
    setattr(Settings, _name, setting_property(_name, _d.group))
# The signatures name every group and setting they take (any other name is refused).
_GROUP_KEYWORDS = [
    inspect.Parameter(g, inspect.Parameter.KEYWORD_ONLY, default=None) for g in GROUPS
]
Settings.__init__.__signature__ = signature(_GROUP_KEYWORDS, _DECLARATIONS)  # type: ignore[attr-defined]
Settings.replace.__signature__ = signature(  # type: ignore[attr-defined]
    _GROUP_KEYWORDS, _DECLARATIONS
).replace(return_annotation="Settings")


def _declared(name: str, owner: str) -> Declaration:
    """The declaration of setting ``name``; an unknown or renamed one refused by name."""
    if name in RENAMED:
        raise TypeError(f"{owner}: {name!r} is now called {RENAMED[name]!r}")
    try:
        return _DECLARATIONS[name]
    except KeyError:
        raise TypeError(
            f"{owner} got an unknown keyword {name!r}; the settings are {', '.join(_DECLARATIONS)}"
        ) from None


def resolve(
    owner: str, uses: Iterable[str], settings: Any, shortcuts: Mapping[str, Any]
) -> Settings:
    """The settings of a constructor: ``settings`` with the keyword shortcuts applied.

    Raises
    ------
    TypeError
        If ``settings`` is not a :class:`Settings`, or a keyword is no setting, is one
        the owner does not use, or is an old name.
    """
    if settings is None:
        settings = Settings()
    elif not isinstance(settings, Settings):
        raise TypeError(f"{owner}: settings must be a snmpc.Settings, got {settings!r}")
    used = set(uses)
    for name in shortcuts:
        d = _declared(name, owner)
        if name not in used:
            raise TypeError(
                f"{owner} does not use the setting {name!r} (a {d.group} setting); its "
                f"settings are {', '.join(n for n in _DECLARATIONS if n in used)}"
            )
    return settings.replace(**shortcuts) if shortcuts else settings


def settings_not_changing_runs() -> tuple[str, ...]:
    """The settings no run depends on (the certificate's, drawn on a stream of its own)."""
    return tuple(n for n, d in _DECLARATIONS.items() if not d.spec.changes_runs)


def names(*groups: str) -> tuple[str, ...]:
    """The names of the settings of some groups, in declaration order."""
    return tuple(n for n, d in _DECLARATIONS.items() if d.group in groups)


def parameters_doc(uses: Iterable[str], indent: str = "    ") -> str:
    """The numpydoc entries of some settings, for a constructor's docstring."""
    return "\n".join(_DECLARATIONS[n].numpydoc(indent) for n in uses)


# The docstrings of the groups and of Settings, generated from the declarations.
_RAISES = """

    Raises
    ------
    TypeError
        If a value has the wrong type.
    ValueError
        If a value is out of its range or a choice is unknown.
    """
for _gname, _group in GROUPS.items():
    _group.__doc__ = (
        f"{(_group.__doc__ or '').strip()}\n\n    Parameters\n    ----------\n"
        f"{parameters_doc(names(_gname))}{_RAISES}"
    )
Settings.__doc__ = (Settings.__doc__ or "").replace("    {settings}", parameters_doc(_DECLARATIONS))
Settings.replace.__doc__ = (Settings.replace.__doc__ or "").replace(
    "        {settings}", parameters_doc(_DECLARATIONS, "        ")
)
