"""Finding an experiment by name: built-in ones, a study file, or a module of a package.

A *spec* names an experiment in one of three ways:

* a registered name, e.g. ``tanks``: the packages installed on the machine register
  experiments under the entry-point group ``snmpc.experiments`` (snmpc registers its
  examples there; a package of your own can add its studies the same way);
* ``path/to/file.py:NAME``: the object ``NAME`` of a Python file;
* ``package.module:NAME``: the object ``NAME`` of an importable module.

The object is an :class:`~snmpc.experiment.Experiment`, or a function returning one
whose keyword arguments are the study's own parameters (``snmpc ... --set NAME=VALUE``).
Parameters that the function does not take, and all parameters of a plain experiment,
must be experiment settings (``n_clusters``, ``duration``, ...): they are applied with
:meth:`Experiment.replace`.

The experiment comes back with its ``source`` set, so that a campaign folder records how
to load it again (``snmpc campaign --config DIR/campaign.json``).
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import importlib.util
import inspect
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ._experiment import SETTABLE, Experiment

__all__ = [
    "ENTRY_POINT_GROUP",
    "registered_experiments",
    "load_experiment",
    "parse_assignment",
]

ENTRY_POINT_GROUP = "snmpc.experiments"


def registered_experiments() -> dict[str, str]:
    """The registered experiments: name -> ``module:object`` (entry points).

    Returns
    -------
    dict of str to str
        Sorted by name.
    """
    from importlib.metadata import entry_points

    found = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    return dict(sorted(found.items()))


def describe(obj: Any) -> str:
    """The first line of an experiment's description, or of its factory's docstring."""
    if isinstance(obj, Experiment):
        text = obj.description or f"experiment {obj.name!r}"
    else:
        text = inspect.getdoc(obj) or ""
    return text.strip().splitlines()[0] if text.strip() else ""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _import_file(path: Path) -> Any:
    """Import a study file as a module of its own (its folder on ``sys.path``)."""
    if not path.is_file():
        raise ValueError(f"no study file {path}")
    digest = hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:12]
    mod_name = f"snmpc_study_{path.stem}_{digest}"
    spec = importlib.util.spec_from_file_location(mod_name, path)
    if spec is None or spec.loader is None:  # pragma: no cover - a .py path always loads
        raise ValueError(f"cannot import study file {path}")
    module = importlib.util.module_from_spec(spec)
    folder = str(path.resolve().parent)
    if folder not in sys.path:  # so that the file can import modules beside it
        sys.path.insert(0, folder)
    sys.modules[mod_name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        del sys.modules[mod_name]
        raise ValueError(f"cannot import study file {path}: {_one_line(exc, path)}") from None
    _pickle_by_value(module)
    return module


def _pickle_by_value(module: Any) -> None:
    """Let worker processes receive the file's functions by value: they cannot import it."""
    for name in ("cloudpickle", "joblib.externals.cloudpickle"):
        try:
            cp = importlib.import_module(name)
        except ImportError:  # pragma: no cover - both come with joblib and dask
            continue
        register = getattr(cp, "register_pickle_by_value", None)
        if register is not None:
            register(module)


def _one_line(exc: BaseException, path: Path | None = None) -> str:
    """The error in one line, with the line of the study file it came from."""
    text = " ".join(str(exc).split())
    where = ""
    if isinstance(exc, SyntaxError):
        text = " ".join(str(exc.msg).split())
        where = f" (line {exc.lineno})" if exc.lineno else ""
    elif path is not None:
        here = str(path.resolve())
        tb, line = exc.__traceback__, None
        while tb is not None:  # the innermost frame of the study file itself
            if str(Path(tb.tb_frame.f_code.co_filename).resolve()) == here:
                line = tb.tb_lineno
            tb = tb.tb_next
        where = f" (line {line})" if line is not None else ""
    name = type(exc).__name__
    return f"{name}: {text}{where}" if text else f"{name}{where}"


def _resolve(spec: str) -> tuple[Any, dict[str, Any]]:
    """The object a spec names, and where it came from."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"experiment must be a name or MODULE:NAME or FILE.py:NAME, got {spec!r}")
    registered = registered_experiments()
    source: dict[str, Any] = {"spec": spec}
    if ":" not in spec:
        if spec not in registered:
            names = ", ".join(registered) or "none"
            raise ValueError(
                f"unknown experiment {spec!r}; give a registered name ({names}), "
                "path/to/file.py:NAME or package.module:NAME"
            )
        target = registered[spec]
    else:
        target = spec
    where, _, name = target.rpartition(":")
    if not where or not name.isidentifier():
        raise ValueError(f"experiment {spec!r} must end in :NAME, the object to load")
    if where.endswith(".py"):
        path = Path(where).expanduser()
        module = _import_file(path)
        source.update(path=str(path.resolve()), sha256=_sha256(path))
        origin = str(path)
    else:
        try:
            module = importlib.import_module(where)
        except Exception as exc:
            raise ValueError(f"cannot import module {where!r}: {_one_line(exc)}") from None
        origin = f"module {where!r}"
    if not hasattr(module, name):
        defined = sorted(
            k for k, v in vars(module).items() if isinstance(v, Experiment) or inspect.isfunction(v)
        )
        hint = f"; it defines {', '.join(defined)}" if defined else ""
        raise ValueError(f"{origin} has no {name!r}{hint}")
    return getattr(module, name), source


def load_experiment(spec: str, parameters: Mapping[str, Any] | None = None) -> Experiment:
    """Load the experiment a spec names, with some parameters set.

    Parameters
    ----------
    spec : str
        A registered name, ``path/to/file.py:NAME`` or ``package.module:NAME`` (see the
        module docstring).
    parameters : mapping, optional
        The study's own parameters (keyword arguments of a factory function) and
        experiment settings (applied with :meth:`Experiment.replace`).

    Returns
    -------
    Experiment
        The experiment, its ``source`` recording ``spec`` and ``parameters`` (and, for a
        file, its absolute path and SHA-256).

    Raises
    ------
    ValueError
        If the spec names nothing, the file or module does not import (the message
        gives the error and its line), or a parameter is refused.
    TypeError
        If the object is neither an experiment nor a function returning one, or a
        parameter is neither the function's nor an experiment setting.
    """
    params = dict(parameters or {})
    obj, source = _resolve(spec)
    if isinstance(obj, Experiment):
        _check_names(spec, params, set())
        experiment = obj.replace(**params) if params else obj
    elif callable(obj):
        try:
            sig = inspect.signature(obj)
        except (TypeError, ValueError):  # pragma: no cover - a builtin callable
            sig = None
        takes_all = sig is None or any(
            p.kind is inspect.Parameter.VAR_KEYWORD for p in sig.parameters.values()
        )
        own = {
            k: v
            for k, v in params.items()
            if takes_all or (sig is not None and k in sig.parameters)
        }
        if not takes_all and sig is not None:
            _check_names(spec, params, set(sig.parameters))
        try:
            experiment = obj(**own)
        except Exception as exc:  # the study's own bug: one line, with its line
            raise ValueError(f"{spec} raised {_one_line(exc, _source_file(obj, source))}") from None
        if not isinstance(experiment, Experiment):
            raise TypeError(f"{spec} returned {type(experiment).__name__}, not a snmpc.Experiment")
        rest = {k: v for k, v in params.items() if k not in own}
        if rest:
            experiment = experiment.replace(**rest)
    else:
        raise TypeError(
            f"{spec} is a {type(obj).__name__}, not a snmpc.Experiment (or a function "
            "returning one)"
        )
    source["parameters"] = params
    return experiment.replace(source=source)


def _source_file(obj: Any, source: Mapping[str, Any]) -> Path | None:
    """The file whose lines an error of the factory ``obj`` is told by."""
    if "path" in source:  # the study file, also for a factory it imported
        return Path(source["path"])
    try:
        found = inspect.getsourcefile(obj)
    except TypeError:  # pragma: no cover - a builtin callable
        return None
    return Path(found) if found else None


def _check_names(spec: str, params: Mapping[str, Any], own: set[str]) -> None:
    """Refuse a parameter that is neither the factory's own nor an experiment setting.

    Fields of :class:`Experiment` outside ``SETTABLE`` (``problem``, ``source``,
    ``parameters``, ...) are not settings: they are the study itself, or its record.
    """
    for name in params:
        if name in own or name in SETTABLE:
            continue
        if own:
            where = f"{spec} takes {', '.join(sorted(own))}"
        else:
            where = (
                f"{spec} is an experiment object (a function returning one can take "
                "parameters of its own)"
            )
        raise TypeError(
            f"unknown parameter {name!r}: {where}; the experiment settings are "
            f"{', '.join(SETTABLE)}"
        )


def parse_assignment(text: str) -> tuple[str, Any]:
    """Parse ``NAME=VALUE``: the value as a Python literal (number, tuple, ...) or a string.

    Parameters
    ----------
    text : str
        The assignment, e.g. ``rho=1e7``, ``u_weights=0,1`` or ``preset=paper``.

    Returns
    -------
    tuple
        ``(name, value)``.

    Raises
    ------
    ValueError
        If ``text`` has no ``=`` or an empty name.
    """
    name, sep, raw = text.partition("=")
    name = name.strip()
    if not sep or not name.isidentifier():
        raise ValueError(f"--set takes NAME=VALUE, got {text!r}")
    raw = raw.strip()
    try:
        value = ast.literal_eval(_NonFinite().visit(ast.parse(raw, mode="eval")))
    except (ValueError, SyntaxError, TypeError):
        value = raw
    return name, value


class _NonFinite(ast.NodeTransformer):
    """``nan`` and ``inf`` as numbers (a Python literal has no such names), so that
    ``--set rho=nan`` is refused as a number by the setting it names, not read as text."""

    def visit_Name(self, node: ast.Name) -> ast.AST:  # noqa: N802 - ast's naming
        if node.id.lower() in ("nan", "inf"):
            return ast.copy_location(ast.Constant(float(node.id)), node)
        return node
