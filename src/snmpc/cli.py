"""The ``snmpc`` command line: examples, replay, simulate, campaign, report, reproduce.

Every command that runs a model takes an EXPERIMENT: a registered name (``snmpc
examples`` lists them), ``path/to/file.py:NAME`` or ``package.module:NAME`` (see
:mod:`snmpc.experiment._loader`). Experiment settings are options (``--n-clusters``,
``--duration``, ...) that default to the experiment's own values; the study's own
parameters are set with ``--set NAME=VALUE``. ``reproduce`` is the paper's study, from the
cancer example.
"""

from __future__ import annotations

import errno
import functools
import importlib
import json
import logging
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from .experiment._storage import atomic_write


class _CountOrAuto(click.ParamType):
    name = "N|auto"

    def convert(self, value: Any, param: Any, ctx: Any) -> int | str:
        if isinstance(value, int) or value == "auto":
            return value
        try:
            return int(value)
        except (TypeError, ValueError):
            self.fail(f"expected an integer or 'auto', got {value!r}", param, ctx)


_COUNT_OR_AUTO = _CountOrAuto()


def _click_type(cli: Any) -> Any:
    """The click type of a setting's constraint (``None``: an on/off flag)."""
    if isinstance(cli, tuple):
        return click.Choice(list(cli))
    return {"int": int, "float": float, "str": str, "count_or_auto": _COUNT_OR_AUTO}.get(cli)


def _setting_options() -> list[tuple[str, str, Any, str]]:
    """Every declared setting that the command line can read, as ``(name, flag, type,
    help)``, with ``--duration`` and ``--horizon`` before them; ``None`` keeps the
    experiment's value."""
    from ._settings import declarations

    out: list[tuple[str, str, Any, str]] = [
        ("duration", "--duration", float, "Simulated time of a run, in the problem's time unit."),
        ("horizon", "--horizon", int, "N: prediction horizon in sampling periods."),
    ]
    for name, d in declarations().items():
        cli = d.spec.constraint.cli
        if cli is None:
            continue
        flag = "--" + name.replace("_", "-")
        if cli == "bool":
            flag = f"{flag}/--no-{name.replace('_', '-')}"
        doc = re.sub(r":\w+:`~?(?:[\w]+\.)*([\w]+)`", r"\1", d.doc).replace("``", "")
        out.append((name, flag, None if cli == "bool" else _click_type(cli), doc))
    return out


_SETTING_OPTIONS = _setting_options()


def out_path(ctx: Any, param: Any, value: Any) -> Path | None:
    """``--out`` as a path; the empty one (a silent write into the current folder) refused."""
    if value is None:
        return None
    if not str(value).strip():
        raise click.ClickException(
            f"--{param.name} needs a path: the empty one would write into the current folder"
        )
    return Path(value)


#: A seed or a run index is stored as a 64-bit integer (in run files and summaries).
SEED = click.IntRange(min=0, max=2**63 - 1)


class _RunType(click.ParamType):
    name = "nominal|K"

    def convert(self, value: Any, param: Any, ctx: Any) -> int | None:
        if value is None or (isinstance(value, str) and value.lower() == "nominal"):
            return None
        try:
            index = int(value)
        except (TypeError, ValueError):
            index = -1
        if not 0 <= index < 2**63:
            self.fail(
                f"run must be 'nominal' or an integer from 0 to 2**63 - 1, got {value!r}",
                param,
                ctx,
            )
        return index


RUN = _RunType()


def _controllers_help(lead: str) -> str:
    """The built-in controllers, one clause each, from the experiment's own descriptions."""
    from .experiment._experiment import CONTROLLER_HELP

    return (
        lead
        + "; ".join(f"{k}: {v}" for k, v in CONTROLLER_HELP.items())
        + "; or a controller of the experiment's own."
    )


def _experiment_argument(required: bool = True) -> Callable[..., Any]:
    return click.argument("experiment", required=required, metavar="EXPERIMENT")


def _settings_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """Every experiment setting as an option, plus ``--set`` for the study's own."""
    options = [
        click.option(
            "--set",
            "assignments",
            multiple=True,
            metavar="NAME=VALUE",
            help="A parameter of the experiment (e.g. --set preset=paper for cancer) or any "
            "experiment setting; VALUE is read as a Python literal, else as text. Repeatable.",
        )
    ]
    for name, flag, kind, help_text in _SETTING_OPTIONS:
        extra = {} if kind is None else {"type": kind}  # None: an on/off flag
        options.append(
            click.option(
                flag, name, default=None, help=help_text + " [default: the experiment's]", **extra
            )
        )
    for opt in reversed(options):
        f = opt(f)
    return f


def _parameters(kwargs: dict[str, Any]) -> dict[str, Any]:
    """The ``--set`` assignments and the setting options given, as one dict."""
    from .experiment import parse_assignment

    params: dict[str, Any] = {}
    for text in kwargs.pop("assignments", ()) or ():
        name, value = parse_assignment(text)
        if name in params and params[name] != value:
            raise ValueError(
                f"--set {name} is given twice: {name}={params[name]!r} and {name}={value!r}"
            )
        params[name] = value
    for key, flag, _, _ in _SETTING_OPTIONS:
        value = kwargs.pop(key, None)
        if value is None:
            continue
        if key in params and params[key] != value:
            raise ValueError(
                f"{key} is given twice: {flag.split('/')[0]} {value} and --set {key}={params[key]}"
            )
        params[key] = value
    return params


def _load(spec: str, kwargs: dict[str, Any]) -> Any:
    from .experiment import load_experiment

    return load_experiment(spec, _parameters(kwargs))


def _os_message(exc: OSError) -> str:
    """An OS error in one line that names the path: ``cannot write PATH: Permission denied``."""
    what = exc.strerror or type(exc).__name__
    if exc.filename is not None:
        return f"cannot use {exc.filename}: {what}"
    return f"{what}" if what else str(exc)


def _quiet_stdout() -> None:
    """Send what is left for a broken stdout (a full disk, a closed pipe) to /dev/null, so
    that the interpreter's last flush prints no traceback."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # pragma: no cover - no stdout at all
        pass


def errors_as_messages(f: Callable[..., Any]) -> Callable[..., Any]:
    """Bad input ends the command with one line on stderr and exit status 1, no traceback.

    An interrupt ends it with exit status 130 (SIGINT) or 143 (SIGTERM); what was stored
    before it is kept and ``--resume`` continues a campaign.
    """

    @functools.wraps(f)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from ._interrupt import Terminated

        try:
            return f(*args, **kwargs)
        except (ValueError, TypeError, FileNotFoundError, KeyError) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise click.ClickException(msg) from None
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EPIPE) and exc.filename is None:
                _quiet_stdout()  # stdout itself is what failed
            raise click.ClickException(_os_message(exc)) from None
        except (KeyboardInterrupt, Terminated) as exc:
            raise _interrupted(exc) from None

    return wrapper


def _interrupted(exc: BaseException) -> click.exceptions.Exit:
    """Say that a signal stopped the command, in one line; the exit that ends it (130 for
    SIGINT, 143 for SIGTERM)."""
    from ._interrupt import Terminated

    name = "SIGTERM" if isinstance(exc, Terminated) else "SIGINT"
    click.echo(
        f"Error: interrupted ({name}); what was stored before is kept "
        "(a campaign continues with --resume)",
        err=True,
    )
    return click.exceptions.Exit(143 if isinstance(exc, Terminated) else 130)


class _Group(click.Group):
    """A group whose plug-in commands are imported only when used (``module:attr``)."""

    lazy = {"reproduce": "snmpc.examples._reproduce:reproduce"}

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted([*super().list_commands(ctx), *self.lazy])

    # Ctrl-C while the arguments are read or a command is imported: click would print
    # "Aborted!" and exit with 1, as for a closed input
    def make_context(self, *args: Any, **kwargs: Any) -> click.Context:
        try:
            return super().make_context(*args, **kwargs)
        except KeyboardInterrupt as exc:
            raise _interrupted(exc) from None

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt as exc:
            raise _interrupted(exc) from None

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name in self.lazy:
            module, _, attr = self.lazy[name].partition(":")
            return getattr(importlib.import_module(module), attr)
        return super().get_command(ctx, name)


_EPILOG = (
    "Environment: SNMPC_CACHE_DIR is the folder of the compiled fast solvers, one per "
    "problem (default ~/.cache/snmpc), compiled in the background; SNMPC_JIT=0 runs them "
    "uncompiled (slower, the same results), SNMPC_JIT=wait compiles before the first solve."
)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]}, epilog=_EPILOG)
@click.version_option(package_name="snmpc")
def main() -> None:
    """Stochastic NMPC by supervised clustering (M. Alamir), with CasADi.

    EXPERIMENT is a registered name (see `snmpc examples`), path/to/file.py:NAME or
    package.module:NAME. Run `snmpc COMMAND --help` for the options of each command.
    """
    log = logging.getLogger("snmpc")
    if not any(isinstance(h, _Echo) for h in log.handlers):
        log.addHandler(_Echo())  # the library's warnings (damaged runs, large campaigns)
        log.propagate = False


class _Echo(logging.Handler):
    """Log records as lines on the stderr of the moment (click's, in tests)."""

    def emit(self, record: logging.LogRecord) -> None:
        click.echo(f"snmpc: {record.getMessage()}", err=True)


# -- examples ---------------------------------------------------------------------------
@main.command()
@errors_as_messages
def examples() -> None:
    """List the registered experiments, one line each."""
    from .experiment._loader import describe, registered_experiments

    for name, target in registered_experiments().items():
        module, _, attr = target.partition(":")
        try:
            text = describe(getattr(importlib.import_module(module), attr))
        except Exception as exc:  # a broken plug-in must not hide the others
            text = f"(cannot be loaded: {type(exc).__name__})"
        click.echo(f"{name:<12} {text}")


# -- cache ------------------------------------------------------------------------------
@main.command()
@click.option(
    "--clear",
    is_flag=True,
    help="Remove the compiled solvers and rollouts (compiled again if used).",
)
@errors_as_messages
def cache(clear: bool) -> None:
    """Show (or clear) the cache of compiled code: the fast solvers and the certificate's
    rollouts, one entry per problem."""
    from . import _jit

    if clear:
        click.echo(f"removed {_jit.clear()} files from {_jit.cache_dir()}")
        return
    c = _jit.contents()
    click.echo(
        f"{c['folder']}: {c['solvers']} compiled solvers, {c['functions']} compiled "
        f"rollouts, {c['bytes'] / 2**20:.1f} MiB; "
        f"{c['compiling']} compiling now; compiling "
        + ("on" if _jit.enabled() else f"off ({_jit.JIT_ENV}=0 or no gcc)")
    )
    for name, reason in c["failed"].items():
        click.echo(f"failed: {name}: {reason}")


# -- replay -----------------------------------------------------------------------------
@main.command()
@_experiment_argument()
@click.option(
    "--schedule",
    "schedule",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="CSV with columns t,u1,u2,...: one row per sampling period, t = 0, tau, 2 tau, ...; "
    "each row's input is held over [t, t+tau).",
)
@click.option(
    "--run",
    "index",
    type=RUN,
    default="nominal",
    show_default=True,
    help="'nominal' for the nominal parameters, or a run index K: the true plant of run K "
    "of study --seed (as in campaigns), with the run's signals and disturbances.",
)
@click.option(
    "--seed", type=SEED, default=0, show_default=True, help="Study seed the run index refers to."
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False),
    callback=out_path,
    required=True,
    help="Output CSV with columns t and the states: from t=0 to the end of the last period.",
)
@_settings_options
@errors_as_messages
def replay(
    experiment: str, schedule: Path, index: int | None, seed: int, out: Path, **kwargs: Any
) -> None:
    """Apply a piecewise-constant input schedule to a plant and write the trajectory.

    The plant is the run's own (its true parameters, the signals a study draws per run,
    the disturbances its closed loop met), so a stored run's inputs give its states.
    """
    import numpy as np

    from ._schedule import read_schedule, trajectory_csv
    from .experiment._storage import check_writable

    study = _load(experiment, kwargs)
    problem = study.problem
    U = read_schedule(schedule, problem)
    check_writable(out.parent)
    # the run's own plant: its signals, its parameters and its disturbances' draws
    X = study.run_plant(index, seed).run(study.initial_state(index, seed), U)
    atomic_write(out, trajectory_csv(X, problem.tau, problem.states))
    click.echo(f"wrote {out}: {X.shape[0]} states, final x = {np.array2string(X[-1], precision=6)}")


# -- simulate ---------------------------------------------------------------------------
@main.command()
@_experiment_argument()
@click.option(
    "--controller",
    default="nominal",
    show_default=True,
    help=_controllers_help("One controller: "),
)
@click.option(
    "--run",
    "index",
    type=RUN,
    default="nominal",
    show_default=True,
    help="'nominal' or a run index K (run K of study --seed, as in campaigns).",
)
@click.option(
    "--seed", type=SEED, default=0, show_default=True, help="Study seed the run index refers to."
)
@click.option(
    "--jobs",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Processes solving the batch of each update (speed only: same results).",
)
@click.option(
    "--out",
    type=click.Path(file_okay=False),
    callback=out_path,
    default="out",
    show_default=True,
    help="Output folder: trajectory.csv, summary.json, run.nc and trajectory.png.",
)
@_settings_options
@errors_as_messages
def simulate(
    experiment: str,
    controller: str,
    index: int | None,
    seed: int,
    jobs: int,
    out: Path,
    **kwargs: Any,
) -> None:
    """Run one closed loop and write its trajectory, figures and summary."""
    from .experiment._storage import check_writable

    study = _load(experiment, kwargs)
    if controller not in study.controller_names:
        raise ValueError(
            f"unknown controller {controller!r}; choose one of {', '.join(study.controller_names)}"
        )
    for kept in ("campaign.json", "sweep.json"):
        if (out / kept).exists():
            raise ValueError(
                f"--out {out} holds a {kept.split('.')[0]} ({kept}): a simulation would "
                "overwrite its summary; choose another folder"
            )
    created = not out.exists()
    check_writable(out)  # before the work: a closed loop may take long
    try:
        _simulate_into(out, study, controller, index, seed, jobs)
    except BaseException:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # nothing of this run is left behind, not even its folder
        raise


def _simulate_into(
    out: Path, study: Any, controller: str, index: int | None, seed: int, jobs: int
) -> None:
    from ._plotting import plot_run
    from ._schedule import run_csv
    from .experiment._storage import ENGINE, atomic_write_set
    from .experiment._task import finite_or_none

    run = study.run(controller, index, seed=seed, n_jobs=jobs)
    metrics = {k: finite_or_none(v) for k, v in study.metrics_of(run).items()}
    summary = {
        "experiment": study.to_dict(),
        "source": study.source,
        "controller": controller,
        "run": "nominal" if index is None else index,
        "seed": seed,
        **metrics,
    }
    fig = plot_run(run, labels=study.labels, units=study.units, time_unit=study.time_unit)
    summary_text = json.dumps(summary, indent=2, default=repr) + "\n"
    try:
        atomic_write_set(  # all four files, or none
            out,
            {
                "trajectory.csv": lambda tmp: Path(tmp).write_text(run_csv(run)),
                "run.nc": lambda tmp: run.to_netcdf(tmp, mode="w", engine=ENGINE),
                "trajectory.png": lambda tmp: fig.savefig(tmp, format="png", dpi=110),
                "summary.json": lambda tmp: Path(tmp).write_text(summary_text),
            },
        )
    except OSError as exc:
        if exc.filename is None:  # the library writing a temporary file does not say where
            exc.filename = str(out)
        raise
    if run.attrs.get("stopped"):
        click.echo(f"the run ended early: {run.attrs['stopped']}", err=True)
    shown = [m["name"] for m in study.shown()["metrics"]]
    bad = [k for k in shown if k in metrics and metrics[k] is None]
    if bad:
        click.echo(f"not a finite number (null in summary.json): {', '.join(bad)}", err=True)
    click.echo(json.dumps({k: v for k, v in summary.items() if k not in ("experiment", "source")}))
    click.echo(f"wrote {out}/trajectory.csv, summary.json, run.nc, trajectory.png", err=True)


# -- campaign ---------------------------------------------------------------------------
def _controller_list(value: str) -> list[str]:
    names = [v.strip() for v in value.split(",") if v.strip()]
    if not names:
        raise click.BadParameter("give at least one controller name")
    if len(set(names)) != len(names):
        raise click.BadParameter(f"controller names repeat: {value!r}")
    return names


def backend_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """The options choosing where a campaign runs, shared by ``campaign`` and plug-ins."""
    f = click.option(
        "--jobs",
        type=click.IntRange(min=1),
        default=None,
        help="joblib worker processes [default: 1] (speed only: the results do not depend "
        "on it); not with Dask.",
    )(f)
    f = click.option(
        "--dask-local",
        type=click.IntRange(min=1),
        default=None,
        help="Start a local Dask cluster of N single-threaded worker processes and run there.",
    )(f)
    f = click.option(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="Run on an existing dask.distributed cluster (e.g. tcp://host:8786); its "
        "workers must see the output folder.",
    )(f)
    f = click.option(
        "--resume",
        is_flag=True,
        help="Keep the runs already stored in --out and compute only the missing ones "
        "(without it, the stored runs of these controllers are deleted and run again).",
    )(f)
    f = click.option("--no-progress", is_flag=True, help="Do not show the progress bar.")(f)
    return f


def run_and_echo(
    experiment: Any, controllers: list[str], n_runs: int, out: Path, **kw: Any
) -> None:
    """Run a campaign and print one line of figures per controller."""
    from .experiment import run_campaign

    jobs = kw.pop("jobs")
    if jobs is not None and (kw["scheduler"] or kw["dask_local"]):
        raise ValueError(
            "--jobs sizes the joblib pool; with --scheduler or --dask-local leave it out"
        )
    summary = run_campaign(
        experiment,
        controllers,
        n_runs,
        out,
        jobs=jobs or 1,
        scheduler=kw["scheduler"],
        dask_local=kw["dask_local"],
        resume=kw["resume"],
        progress=not kw["no_progress"],
        seed=kw["seed"],
    )
    echo_summary(summary, out)


def echo_summary(summary: dict[str, Any], out: Path) -> None:
    """One line of the main figures per controller, then where the files are."""
    from .experiment import load_campaign
    from .experiment._report import shown_metrics

    keys = ["n_runs", "failed_runs", "violation_rate", "solve_ms_mean", "update_ms_mean"]
    keys += ["failed_solves"]
    for m in shown_metrics(load_campaign(out).presentation):
        keys.append(f"{m['name']}_median")
        keys += [f"{m['name']}_frac_below_{t:g}" for t in m.get("thresholds", [])]
    for name, figures in summary["controllers"].items():
        shown = {
            k: (round(figures[k], 4) if isinstance(figures[k], float) else figures[k])
            for k in keys
            if k in figures
        }
        click.echo(f"{name}: {json.dumps(shown)}")
    click.echo(f"wrote {out}/summary.json and {out}/runs.csv", err=True)
    finished = 0
    metrics = [m["name"] for m in load_campaign(out).presentation.get("metrics", [])]
    for name, figures in summary["controllers"].items():
        finished += figures["n_runs"]
        bad = {m: figures.get(f"{m}_not_finite") for m in metrics}
        bad = {m: n for m, n in bad.items() if n}
        if bad:
            counts = ", ".join(f"{n} {m}" for m, n in bad.items())
            click.echo(
                f"{name}: of its {figures['n_runs']} run(s), not a finite number: {counts} "
                "(null in runs.csv, left out of the medians)",
                err=True,
            )
        if figures.get("failed_runs"):
            click.echo(
                f"{name}: {figures['failed_runs']} run(s) failed (see runs.csv); the first, "
                f"{figures['first_error']}",
                err=True,
            )
    if not finished:
        raise click.ClickException(f"no run of the campaign in {out} finished")


@main.command()
@_experiment_argument(required=False)
@click.option(
    "--controllers",
    default="nominal,clustered",
    show_default=True,
    help=_controllers_help("Comma-separated controllers, run on the same (paired) runs: "),
)
@click.option(
    "--runs",
    type=click.IntRange(min=1),
    default=None,
    help="Number of runs per controller (run k: the k-th true plant of the study seed) "
    "[default: 100].",
)
@click.option(
    "--seed",
    type=SEED,
    default=None,
    help="Study seed: fixes the true plants, initial states and controllers' samples [default: 0].",
)
@click.option(
    "--out",
    type=click.Path(file_okay=False),
    callback=out_path,
    default=None,
    help="Campaign folder: campaign.json, runs/<controller>/run_<k>.nc, runs.csv, "
    "summary.json (with --config: the config's folder by default).",
)
@click.option(
    "--config",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Run the campaign a campaign.json describes again (its experiment, parameters, "
    "controllers, runs and seed), into --out or its own folder.",
)
@backend_options
@_settings_options
@errors_as_messages
def campaign(
    experiment: str | None,
    controllers: str,
    runs: int | None,
    seed: int | None,
    out: Path | None,
    config: Path | None,
    **kwargs: Any,
) -> None:
    """Run a Monte Carlo closed-loop study: every controller on every run.

    Each run is stored atomically the moment it ends; --resume after an interruption
    skips the stored runs and ends with the same results.
    """
    backend = {
        k: kwargs.pop(k) for k in ("jobs", "scheduler", "dask_local", "resume", "no_progress")
    }
    if config is not None:
        study, names, n_runs, seed, out = _from_config(
            config, experiment, kwargs, runs, seed, out, controllers
        )
    else:
        if experiment is None:
            raise ValueError("give an EXPERIMENT (or --config DIR/campaign.json)")
        if out is None:
            raise ValueError("give --out, the campaign folder")
        study = _load(experiment, kwargs)
        names = _controller_list(controllers)
        n_runs = 100 if runs is None else runs
        seed = 0 if seed is None else seed
    run_and_echo(study, names, n_runs, out, seed=seed, **backend)


def _from_config(
    config: Path,
    experiment: str | None,
    kwargs: dict[str, Any],
    runs: int | None,
    seed: int | None,
    out: Path | None,
    controllers: str,
) -> tuple[Any, list[str], int, int, Path]:
    """The campaign a stored campaign.json describes, loaded again from its source."""
    from .experiment import load_experiment
    from .experiment._folder import SOURCE_COPY, load_campaign
    from .experiment._storage import file_sha256

    if not config.is_file():
        raise FileNotFoundError(f"no campaign file {config}")
    given = [k for k, v in kwargs.items() if v not in (None, ())]
    ctx = click.get_current_context()
    explicit_controllers = ctx.get_parameter_source("controllers") is not (
        click.core.ParameterSource.DEFAULT
    )
    if experiment is not None or given or runs is not None or seed is not None:
        raise ValueError(
            "--config runs the stored campaign as it was: give no EXPERIMENT, settings, "
            "--runs or --seed with it"
        )
    stored = load_campaign(config.parent)
    if stored.source is None:
        raise ValueError(
            f"{config} does not say where its experiment comes from (it was run from an "
            "Experiment built in Python): load it with snmpc.experiment.load_experiment"
        )
    spec = stored.source["spec"]
    path = stored.source.get("path")
    if path is not None:
        copy = config.parent / SOURCE_COPY
        if not Path(path).is_file() or file_sha256(path) != stored.source.get("sha256"):
            if not copy.is_file():
                raise ValueError(f"the study file {path} is gone or changed, and {copy} is missing")
            click.echo(f"{path} is gone or changed: using the copy {copy}", err=True)
            spec = f"{copy}:{spec.rpartition(':')[2]}"
    study = load_experiment(spec, stored.source.get("parameters", {}))
    names = _controller_list(controllers) if explicit_controllers else stored.controllers
    return study, names, stored.n_runs, stored.seed, out or config.parent


# -- report -----------------------------------------------------------------------------
@main.command()
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path))
@errors_as_messages
def report(directory: Path) -> None:
    """Write the figures and the Markdown report of a campaign folder (into DIRECTORY/report)."""
    from .experiment import write_report

    path = write_report(directory)
    click.echo(f"wrote {path} and its figures")


def _grid(values: tuple[str, ...]) -> dict[str, Any]:
    from .experiment import parse_assignment

    axes: dict[str, Any] = {}
    for text in values:
        name, value = parse_assignment(text)
        if name in axes:
            raise ValueError(f"--grid {name} is given twice")
        if isinstance(value, str) and "," in value:  # text values: margin=paper,cantelli
            value = tuple(parse_assignment(f"{name}={part}")[1] for part in value.split(","))
        axes[name] = value if isinstance(value, (tuple, list)) else (value,)
    if not axes:
        raise ValueError("give at least one --grid NAME=V1,V2,...")
    return axes


@main.command()
@_experiment_argument()
@click.option(
    "--grid",
    "grid_values",
    multiple=True,
    metavar="NAME=V1,V2,...",
    help="A setting to vary and its values (n_clusters, n_samples, buffer_batches, eps_g, "
    "...). Repeatable: the points are every combination.",
)
@click.option(
    "--controllers",
    default="clustered",
    show_default=True,
    help="Comma-separated controllers run at every point (add full for the cost yardstick "
    "of --recommend).",
)
@click.option("--runs", type=click.IntRange(min=1), default=20, show_default=True,
              help="Runs per controller and point, the same plants at every point.")  # fmt: skip
@click.option("--seed", type=SEED, default=0, show_default=True,
              help="Study seed.")  # fmt: skip
@click.option(
    "--out",
    type=click.Path(file_okay=False),
    callback=out_path,
    required=True,
    help="Sweep folder: sweep.json, points/<point>/ (a campaign each), sweep.nc, figures/.",
)
@click.option("--recommend", is_flag=True,
              help="Print the point the selection rule picks, with the evidence.")  # fmt: skip
@click.option("--eps", type=float, default=None,
              help="Violation level of --recommend [default: the experiment's eps_g].")  # fmt: skip
@click.option("--cost-within", type=float, default=0.05, show_default=True,
              help="Relative cost margin over the yardstick, for --recommend.")  # fmt: skip
@click.option("--budget-ms", type=float, default=None,
              help="Largest mean update time of --recommend, in ms.")  # fmt: skip
@click.option(
    "--criterion",
    type=click.Choice(["step", "run"]),
    default="step",
    show_default=True,
    help="Violation figure --recommend bounds: the worst period's share of violating "
    "plants (step) or the share of runs that ever violate (run).",
)
@backend_options
@_settings_options
@errors_as_messages
def sweep(
    experiment: str,
    grid_values: tuple[str, ...],
    controllers: str,
    runs: int,
    seed: int,
    out: Path,
    recommend: bool,
    eps: float | None,
    cost_within: float,
    budget_ms: float | None,
    criterion: str,
    **kwargs: Any,
) -> None:
    """Run a campaign at every point of a grid of settings and compare them.

    The plants are paired across points. Writes one campaign per point, sweep.nc (every
    summary figure over the grid, with its interval) and figures; --resume continues.
    """
    from .experiment._sweep import Grid, check_rule, plot_sweep, run_sweep
    from .experiment._sweep import recommend as pick

    backend = {k: kwargs.pop(k) for k in ("jobs", "scheduler", "dask_local", "resume")}
    progress = not kwargs.pop("no_progress")
    if backend["jobs"] is not None and (backend["scheduler"] or backend["dask_local"]):
        raise ValueError(
            "--jobs sizes the joblib pool; with --scheduler or --dask-local leave it out"
        )
    grid = Grid(_grid(grid_values))
    study = _load(experiment, kwargs)
    names = _controller_list(controllers)
    if recommend:  # its arguments are checked before the sweep runs, not after
        pick_eps = study.eps_g if eps is None else eps
        check_rule(pick_eps, cost_within, budget_ms, criterion, "clustered", names)
    ds = run_sweep(study, grid, names, runs, out, seed=seed, jobs=backend["jobs"] or 1,
                   scheduler=backend["scheduler"], dask_local=backend["dask_local"],
                   resume=backend["resume"], progress=progress)  # fmt: skip
    plot_sweep(ds, out / "figures")
    for point in grid.points():
        # by position: a grid of mixed values (10, 25, "auto") has text coordinates
        figures = ds.isel({k: list(grid.axes[k]).index(v) for k, v in point.items()})
        for name in names:
            f = figures.sel(controller=name)
            click.echo(
                f"{Grid.folder(point)} {name}: violation_rate {float(f['violation_rate']):.3f} "
                f"[{float(f['violation_rate_ci95_low']):.3f}, "
                f"{float(f['violation_rate_ci95_high']):.3f}], closed_loop_cost_median "
                f"{float(f['closed_loop_cost_median']):.4g}, update_ms_mean "
                f"{float(f['update_ms_mean']):.1f}"
            )
    click.echo(f"wrote {out}/sweep.nc and {out}/figures", err=True)
    if recommend:
        choice = pick(ds, eps=pick_eps, cost_within=cost_within, budget_ms=budget_ms,
                      criterion=criterion)  # fmt: skip
        click.echo(f"rule: {choice['rule']}")
        for folder, r in choice["evidence"].items():
            verdict = "PASS" if r["passes"] else "fail"
            click.echo(f"  {verdict} {folder}: {r['text']}")
        if choice["point"] is None:
            click.echo(
                "recommended: none of the points meets the rule (without any violation, "
                f"{choice['runs_needed']} runs are needed to show a level of {pick_eps:g})"
            )
        else:
            click.echo(f"recommended: {Grid.folder(choice['point'])}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
