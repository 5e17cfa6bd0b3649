"""The ``snmpc`` command line: replay, simulate, campaign, report, reproduce."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
import numpy as np
from click.core import ParameterSource

from ._experiment import (
    CONTROLLERS,
    DEFAULT_PRESET,
    EXAMPLES,
    PRESETS,
    Settings,
    preset_settings,
)
from ._storage import atomic_write

_DEFAULTS = Settings()


class _PatientType(click.ParamType):
    name = "nominal|SEED"

    def convert(self, value: Any, param: Any, ctx: Any) -> int | None:
        if value is None or (isinstance(value, str) and value.lower() == "nominal"):
            return None
        try:
            seed = int(value)
        except (TypeError, ValueError):
            self.fail(
                f"patient must be 'nominal' or a non-negative integer, got {value!r}", param, ctx
            )
        if seed < 0:
            self.fail(
                f"patient must be 'nominal' or a non-negative integer, got {value!r}", param, ctx
            )
        return seed


PATIENT = _PatientType()


def _example_argument(f: Callable[..., Any]) -> Callable[..., Any]:
    return click.argument("example", type=click.Choice(EXAMPLES))(f)


def _settings_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """Every experiment setting as an option, defaulting to the paper's value."""
    d = _DEFAULTS
    options = [
        click.option(
            "--days",
            type=float,
            default=d.days,
            show_default=True,
            help="Simulated treatment duration in days.",
        ),
        click.option(
            "--n-clusters",
            type=int,
            default=d.n_clusters,
            show_default=True,
            help="n_cl: representatives (clusters) in the stochastic problem.",
        ),
        click.option(
            "--n-samples",
            type=int,
            default=d.n_samples,
            show_default=True,
            help="N_n: deterministic problems solved per update.",
        ),
        click.option(
            "--buffer-batches",
            type=int,
            default=d.buffer_batches,
            show_default=True,
            help="q: batches kept in the FIFO buffer (n_b = q * N_n).",
        ),
        click.option(
            "--eps-j",
            type=float,
            default=d.eps_j,
            show_default=True,
            help="epsilon_J in (0,1): weight (1-eps)/eps of the cost deviation terms.",
        ),
        click.option(
            "--eps-g",
            type=float,
            default=d.eps_g,
            show_default=True,
            help="epsilon_g in (0,1): constraint margin (1-eps)/eps * std(g*).",
        ),
        click.option(
            "--rho",
            type=float,
            default=d.rho,
            show_default=True,
            help="Slack penalty weight (rho*mu^2 deterministic, rho*mu stochastic).",
        ),
        click.option(
            "--rho-f",
            type=float,
            default=d.rho_f,
            show_default=True,
            help="Weight of the terminal tumor size x1(N).",
        ),
        click.option(
            "--rho-u",
            type=float,
            default=d.rho_u,
            show_default=True,
            help="Weight of the drug doses |u| in the cost.",
        ),
        click.option(
            "--sigma",
            type=float,
            default=d.sigma,
            show_default=True,
            help="Standard deviation of the multiplicative parameter noise nu.",
        ),
        click.option(
            "--apply-steps",
            type=int,
            default=d.apply_steps,
            show_default=True,
            help="m: inputs of each plan applied before the next update.",
        ),
        click.option(
            "--horizon",
            type=int,
            default=d.horizon,
            show_default=True,
            help="N: prediction horizon in sampling periods (tau = 0.2 day).",
        ),
        click.option(
            "--slack",
            type=click.Choice(["vector", "scalar"]),
            default=d.slack,
            show_default=True,
            help="One slack per constraint component, or one shared.",
        ),
        click.option(
            "--nominal-penalty",
            type=click.Choice(["quadratic", "linear"]),
            default=d.nominal_penalty,
            show_default=True,
            help="Slack penalty of the deterministic problems: rho*mu^2 or rho*mu.",
        ),
        click.option(
            "--stochastic-penalty",
            type=click.Choice(["quadratic", "linear"]),
            default=d.stochastic_penalty,
            show_default=True,
            help="Slack penalty of the stochastic problem: rho*mu^2 or rho*mu.",
        ),
        click.option(
            "--u-weights",
            type=(float, float),
            default=d.u_weights,
            show_default=True,
            help="Weights of u1 and u2 inside |u| in the cost.",
        ),
        click.option(
            "--constraint-unit",
            type=click.Choice(["normalized", "cells"]),
            default=d.constraint_unit,
            show_default=True,
            help="Unit of the constraint indicator g = x2_min - x2 (cells: 1e9 times larger).",
        ),
        click.option(
            "--preset",
            type=click.Choice(sorted(PRESETS)),
            default="literal",
            show_default=True,
            help="Named reading of the paper's settings (see REPRODUCTION.md); the options "
            "given explicitly override it.",
        ),
        click.option(
            "--seed",
            type=int,
            default=d.seed,
            show_default=True,
            help="Study seed: fixes patients and the controllers' own samples.",
        ),
        click.option(
            "--solver",
            default=d.solver,
            show_default=True,
            metavar="NAME",
            help="NLP solver: 'fast' (condensed SQP, kept only when it converges with the "
            "constraints satisfied, else IPOPT from the same guess; several times faster, and "
            "on non-convex problems now and then another local optimum: see "
            "benchmarks/README.md), 'ipopt' (the paper's solver) or another CasADi nlpsol "
            "plugin.",
        ),
        click.option(
            "--jobs",
            type=click.IntRange(min=1),
            default=1,
            show_default=True,
            help="Worker processes (speed only: the results do not depend on it).",
        ),
    ]
    for opt in reversed(options):
        f = opt(f)
    return f


def _settings_from(kwargs: dict[str, Any], example: str) -> Settings:
    """The preset's settings, overridden by the options given on the command line."""
    ctx = click.get_current_context()
    keys = set(Settings.__dataclass_fields__)
    given = {
        k: v
        for k, v in kwargs.items()
        if k in keys and ctx.get_parameter_source(k) is not ParameterSource.DEFAULT
    }
    return preset_settings(kwargs.get("preset") or "literal", example=example, **given)


def _errors_as_messages(f: Callable[..., Any]) -> Callable[..., Any]:
    """Bad input ends the command with one line on stderr and exit status 1, no traceback."""

    @functools.wraps(f)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return f(*args, **kwargs)
        except (ValueError, TypeError, FileNotFoundError, KeyError) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise click.ClickException(msg) from None

    return wrapper


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="snmpc")
def main() -> None:
    """Stochastic NMPC by supervised clustering (M. Alamir), with CasADi.

    Run ``snmpc COMMAND --help`` for the options of each command.
    """


# -- replay -----------------------------------------------------------------------------
@main.command()
@_example_argument
@click.option(
    "--schedule",
    "schedule",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="CSV with columns t,u1,u2: one row per sampling period, t = 0, tau, 2 tau, ...; "
    "each row's input is held over [t, t+tau).",
)
@click.option(
    "--patient",
    type=PATIENT,
    default="nominal",
    show_default=True,
    help="'nominal' for the nominal parameters, or a patient index K: patient K of "
    "study --seed, drawn as w = (1+nu) w_bar, nu ~ N(0, sigma^2).",
)
@click.option(
    "--seed", type=int, default=0, show_default=True, help="Study seed the patient index refers to."
)
@click.option(
    "--sigma",
    type=float,
    default=_DEFAULTS.sigma,
    show_default=True,
    help="Standard deviation of nu when drawing a patient.",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="Output CSV with columns t,x1,...: the state from t=0 to the end of the last period.",
)
@_errors_as_messages
def replay(
    example: str, schedule: Path, patient: int | None, seed: int, sigma: float, out: Path
) -> None:
    """Apply a piecewise-constant input schedule to the plant and write the trajectory."""
    from ._experiment import initial_state, make_problem, patient_parameters
    from ._plant import Plant
    from ._schedule import read_schedule, trajectory_csv

    settings = Settings(example=example, sigma=sigma, seed=seed)
    problem = make_problem(settings)
    U = read_schedule(schedule, problem)
    w = patient_parameters(problem, patient, sigma, seed=seed)
    X = Plant(problem, w).run(initial_state(settings), U)
    atomic_write(out, trajectory_csv(X, problem.tau))
    click.echo(f"wrote {out}: {X.shape[0]} states, final x = {np.array2string(X[-1], precision=6)}")


# -- simulate ---------------------------------------------------------------------------
@main.command()
@_example_argument
@click.option(
    "--controller",
    type=click.Choice(CONTROLLERS),
    default="nominal",
    show_default=True,
    help="nominal: MPC with nominal parameters; clustered: the paper's supervised-"
    "clustering SNMPC; full: every buffer sample as a scenario; random: n_cl random "
    "buffer samples; unsupervised: KMeans on w instead of on (u*, J*, g*).",
)
@click.option(
    "--patient",
    type=PATIENT,
    default="nominal",
    show_default=True,
    help="'nominal' or a patient index K (patient K of study --seed, as in campaigns).",
)
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("out"),
    show_default=True,
    help="Output folder: trajectory.csv, summary.json, run.nc and trajectory.png.",
)
@_settings_options
@_errors_as_messages
def simulate(
    example: str, controller: str, patient: int | None, out: Path, jobs: int, **kwargs: Any
) -> None:
    """Run one closed loop and write its trajectory, summary and figure.

    With --jobs N the N_n deterministic problems of each update are solved in N
    worker processes.
    """
    from ._campaign import summarize_runs
    from ._experiment import controller_seed, make_problem, patient_parameters, run_closed_loop
    from ._plotting import plot_run
    from ._schedule import run_csv
    from ._storage import write_run

    settings = _settings_from(kwargs, example)
    problem = make_problem(settings)
    w = patient_parameters(problem, patient, settings.sigma, seed=settings.seed)
    run = run_closed_loop(
        settings, controller, w, seed=controller_seed(settings.seed, patient or 0), n_jobs=jobs
    )
    summary = {
        "settings": settings.to_dict(),
        "controller": controller,
        "patient": "nominal" if patient is None else patient,
        **summarize_runs([run]),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "trajectory.csv", run_csv(run))
    write_run(out / "run.nc", run)
    plot_run(run, out / "trajectory.png")
    atomic_write(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    click.echo(json.dumps({k: v for k, v in summary.items() if k != "settings"}, indent=2))
    click.echo(f"wrote {out}/trajectory.csv, summary.json, run.nc, trajectory.png")


# -- campaign ---------------------------------------------------------------------------
def _controller_list(value: str) -> list[str]:
    names = [v.strip() for v in value.split(",") if v.strip()]
    if not names:
        raise click.BadParameter("give at least one controller name")
    bad = [n for n in names if n not in CONTROLLERS]
    if bad:
        raise click.BadParameter(
            f"unknown controller {bad[0]!r}; choose among {', '.join(CONTROLLERS)}"
        )
    if len(set(names)) != len(names):
        raise click.BadParameter(f"controller names repeat: {value!r}")
    return names


def _backend_options(f: Callable[..., Any]) -> Callable[..., Any]:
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
        help="Run on an existing dask.distributed cluster (e.g. tcp://host:8786).",
    )(f)
    f = click.option(
        "--resume",
        is_flag=True,
        help="Keep the runs already stored in --out and compute only the missing ones.",
    )(f)
    f = click.option("--no-progress", is_flag=True, help="Do not show the progress bar.")(f)
    return f


def _campaign_backend(jobs: int, scheduler: str | None, dask_local: int | None) -> int:
    # --jobs sizes the joblib pool; with Dask the cluster decides, so it must stay 1.
    return 1 if (scheduler or dask_local) else jobs


@main.command()
@_example_argument
@click.option(
    "--controllers",
    default="nominal,clustered",
    show_default=True,
    help="Comma-separated controllers, run on the same (paired) patients: "
    + ", ".join(CONTROLLERS)
    + ".",
)
@click.option(
    "--patients",
    type=click.IntRange(min=1),
    default=100,
    show_default=True,
    help="Number of patients (patient k is drawn from the study seed, as in simulate).",
)
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Campaign folder: runs/<controller>/patient_<k>.nc, runs.csv, summary.json.",
)
@_backend_options
@_settings_options
@_errors_as_messages
def campaign(
    example: str,
    controllers: str,
    patients: int,
    out: Path,
    jobs: int,
    scheduler: str | None,
    dask_local: int | None,
    resume: bool,
    no_progress: bool,
    **kwargs: Any,
) -> None:
    """Run a Monte Carlo closed-loop study: every controller on every patient.

    Each run is stored atomically the moment it ends; --resume after an interruption
    skips the stored runs and ends with the same results.
    """
    from ._campaign import run_campaign

    settings = _settings_from(kwargs, example)
    summary = run_campaign(
        settings,
        _controller_list(controllers),
        patients,
        out,
        jobs=_campaign_backend(jobs, scheduler, dask_local),
        scheduler=scheduler,
        dask_local=dask_local,
        resume=resume,
        progress=not no_progress,
    )
    _echo_summary(summary, out)


def _echo_summary(summary: dict[str, Any], out: Path) -> None:
    for name, figures in summary["controllers"].items():
        shown = {
            k: (round(v, 4) if isinstance(v, float) else v)
            for k, v in figures.items()
            if k
            in (
                "n_runs",
                "violation_rate",
                "solve_ms_mean",
                "update_ms_mean",
                "failed_solves",
                "terminal_tumor_median",
                "terminal_tumor_frac_below_0.01",
            )
        }
        click.echo(f"{name}: {json.dumps(shown)}")
    click.echo(f"wrote {out}/summary.json and {out}/runs.csv")


# -- report -----------------------------------------------------------------------------
@main.command()
@click.argument("directory", type=click.Path(file_okay=False, path_type=Path))
@_errors_as_messages
def report(directory: Path) -> None:
    """Write the figures and the Markdown report of a campaign folder (into DIRECTORY/report)."""
    from ._report import write_report

    path = write_report(directory)
    click.echo(f"wrote {path} and its figures")


# -- reproduce --------------------------------------------------------------------------
#: ``--quick``: a small version of the study for CI and demos (under two minutes).
QUICK = {"patients": 4, "days": 10.0}


@main.command()
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Campaign folder; the report goes to OUT/report/report.md.",
)
@click.option(
    "--quick",
    is_flag=True,
    help=f"Small version: {QUICK['patients']} patients over {QUICK['days']:g} days.",
)
@click.option(
    "--preset",
    type=click.Choice(sorted(PRESETS)),
    default=DEFAULT_PRESET,
    show_default=True,
    help="Reading of the paper's settings: 'literal' is Section 4.2 as written, "
    "'paper' the smallest change that reproduces its claims (REPRODUCTION.md).",
)
@click.option(
    "--patients",
    type=click.IntRange(min=1),
    default=100,
    show_default=True,
    help="Number of patients (overridden by --quick).",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Study seed.")
@click.option(
    "--jobs", type=click.IntRange(min=1), default=2, show_default=True, help="Worker processes."
)
@click.option(
    "--solver",
    default=_DEFAULTS.solver,
    show_default=True,
    metavar="NAME",
    help="NLP solver of every problem: 'fast' or 'ipopt' (the paper's; see simulate --help).",
)
@_backend_options
@_errors_as_messages
def reproduce(
    out: Path,
    quick: bool,
    preset: str,
    patients: int,
    seed: int,
    jobs: int,
    solver: str,
    scheduler: str | None,
    dask_local: int | None,
    resume: bool,
    no_progress: bool,
) -> None:
    """Run the paper's experiment (nominal against clustered SNMPC, 40 days) and its report."""
    from ._campaign import run_campaign
    from ._report import write_report

    overrides: dict[str, Any] = {"seed": seed, "solver": solver}
    if quick:
        overrides["days"] = QUICK["days"]
        patients = int(QUICK["patients"])
    settings = preset_settings(preset, **overrides)
    summary = run_campaign(
        settings,
        ["nominal", "clustered"],
        patients,
        out,
        jobs=_campaign_backend(jobs, scheduler, dask_local),
        scheduler=scheduler,
        dask_local=dask_local,
        resume=resume,
        progress=not no_progress,
    )
    _echo_summary(summary, out)
    path = write_report(out)
    click.echo(f"wrote {path} and its figures")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
