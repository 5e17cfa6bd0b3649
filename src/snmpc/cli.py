"""The ``snmpc`` command line: replay, simulate, campaign, report, reproduce."""

from __future__ import annotations

import functools
import json
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
import numpy as np

from ._experiment import CONTROLLERS, EXAMPLES, Settings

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
            "--seed",
            type=int,
            default=d.seed,
            show_default=True,
            help="Study seed: fixes patients and the controllers' own samples.",
        ),
        click.option(
            "--jobs", type=int, default=d.jobs, show_default=True, help="Worker processes."
        ),
    ]
    for opt in reversed(options):
        f = opt(f)
    return f


def _settings_from(kwargs: dict[str, Any], example: str) -> Settings:
    keys = {f for f in Settings.__dataclass_fields__}
    return Settings(example=example, **{k: v for k, v in kwargs.items() if k in keys})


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


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
    _atomic_write_text(out, trajectory_csv(X, problem.tau))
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
def simulate(example: str, controller: str, patient: int | None, out: Path, **kwargs: Any) -> None:
    """Run one closed loop and write its trajectory, summary and figure."""
    from ._campaign import summarize_runs
    from ._experiment import controller_seed, make_problem, patient_parameters, run_closed_loop
    from ._plotting import plot_run
    from ._schedule import run_csv
    from ._storage import write_run

    settings = _settings_from(kwargs, example)
    problem = make_problem(settings)
    w = patient_parameters(problem, patient, settings.sigma, seed=settings.seed)
    run = run_closed_loop(
        settings, controller, w, seed=controller_seed(settings.seed, patient or 0)
    )
    summary = {
        "settings": settings.to_dict(),
        "controller": controller,
        "patient": "nominal" if patient is None else patient,
        **summarize_runs([run]),
    }
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write_text(out / "trajectory.csv", run_csv(run))
    write_run(out / "run.nc", run)
    plot_run(run, out / "trajectory.png")
    _atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    click.echo(json.dumps({k: v for k, v in summary.items() if k != "settings"}, indent=2))
    click.echo(f"wrote {out}/trajectory.csv, summary.json, run.nc, trajectory.png")


def main_entry() -> None:  # pragma: no cover - console script shim
    main(prog_name="snmpc")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
