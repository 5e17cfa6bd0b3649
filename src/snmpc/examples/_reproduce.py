"""``snmpc reproduce``: the paper's cancer-therapy study, nominal against clustered SNMPC."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from ..cli import backend_options, errors_as_messages, out_path, run_and_echo
from .cancer import PRESETS

#: ``--quick``: a small version of the study for CI and demos (its wall time:
#: benchmarks/README.md, "The 100-patient study").
QUICK = {"patients": 4, "duration": 10.0}


@click.command()
@click.option(
    "--out",
    type=click.Path(file_okay=False),
    callback=out_path,
    required=True,
    help="Campaign folder; the report goes to OUT/report/report.md.",
)
@click.option(
    "--quick",
    is_flag=True,
    help=f"Small version: {QUICK['patients']} patients over {QUICK['duration']:g} days.",
)
@click.option(
    "--preset",
    type=click.Choice(sorted(PRESETS)),
    default="paper",
    show_default=True,
    help="Reading of the paper's settings: 'literal' is Section 4.2 as written, "
    "'paper' sets rho = 1e7 and |u| = u2 (REPRODUCTION.md says which claims each reproduces).",
)
@click.option(
    "--patients",
    type=click.IntRange(min=1),
    default=100,
    show_default=True,
    help="Number of patients (overridden by --quick).",
)
@click.option(
    "--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Study seed."
)
@click.option(
    "--solver",
    default="fast",
    show_default=True,
    metavar="NAME",
    help="NLP solver of every problem: 'fast' or 'ipopt' (the paper's; see benchmarks/README.md).",
)
@backend_options
@errors_as_messages
def reproduce(
    out: Path, quick: bool, preset: str, patients: int, seed: int, solver: str, **backend: Any
) -> None:
    """Run the paper's experiment (nominal against clustered SNMPC, 40 days) and its report."""
    from ..experiment import load_experiment, write_report

    parameters: dict[str, Any] = {"preset": preset, "solver": solver}
    if quick:
        parameters["duration"] = QUICK["duration"]
        patients = int(QUICK["patients"])
    if backend["jobs"] is None and not (backend["scheduler"] or backend["dask_local"]):
        backend["jobs"] = 2
    study = load_experiment("cancer", parameters)
    run_and_echo(study, ["nominal", "clustered"], patients, out, seed=seed, **backend)
    path = write_report(out)
    click.echo(f"wrote {path} and its figures")
