"""What every gallery page does with its model: a small campaign, its table, one plant's
closed loops overlaid.

The gallery's pages are executed at every build of the site, inside the test suite: the
campaigns are cut down (short runs, few samples, three plants) to show each model's
behaviour in seconds, not to measure it; the stored studies linked from each page do.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd
import xarray as xr

import snmpc

# A page solves a few hundred problems: too few to pay for compiling the fast solver in
# the background while they run (the compile competes for the build's two cores).
os.environ.setdefault("SNMPC_JIT", "0")

#: The controllers a page compares on the same plants: the nominal MPC, the nominal MPC
#: with a constant back-off of its constraint, the paper's clustered SNMPC.
CONTROLLERS = ("nominal", "backoff", "clustered")
#: The figures of a controller in the campaign's table.
COLUMNS = {
    "violation_rate": "runs with a violation",
    "step_violation_rate_max": "worst period's share of violating plants",
    "closed_loop_cost_median": "median closed-loop cost",
    "update_ms_mean": "mean update (ms)",
}


def small(study: snmpc.Experiment, **changes) -> snmpc.Experiment:
    """The study cut down for a page: few samples per update, one batch in the buffer,
    a small certificate; ``changes`` (a shorter ``duration``, ...) on top."""
    return study.replace(**{"n_samples": 6, "buffer_batches": 1, "certify_samples": 20, **changes})


def campaign(study: snmpc.Experiment, n_runs: int = 3, out: str = "campaign") -> pd.DataFrame:
    """Run the controllers on the same ``n_runs`` plants; their figures, one row each."""
    # in this process: a page's few runs do not pay for starting worker processes
    summary = snmpc.run_campaign(study, list(CONTROLLERS), n_runs, out, jobs=1, progress=False)
    table = pd.DataFrame(summary["controllers"]).T
    metrics = [f"{m.name}_median" for m in study.metrics if f"{m.name}_median" in table]
    shown = table[[*COLUMNS, *metrics]].rename(columns=COLUMNS)
    return shown.astype(float).round(4)


def parameters(study: snmpc.Experiment, n: int = 3) -> pd.DataFrame:
    """The nominal parameters and the first ``n`` true plants of the study, side by side."""
    names = list(study.problem.parameters)
    rows = {"nominal": study.problem.w_nominal}
    rows.update({f"plant {k}": study.plant_parameters(k) for k in range(n)})
    return pd.DataFrame(rows, index=names).T


def _label(study: snmpc.Experiment, name: str) -> str:
    label = study.labels.get(name, name)
    unit = study.units.get(name)
    return f"{label} ({unit})" if unit and unit not in label else label


def closed_loop(study: snmpc.Experiment, out: str = "campaign", run: int = 0):
    """Every controller's closed loop on plant ``run`` of the campaign in ``out``, overlaid:
    the states with their bounds, the inputs, and each constraint (``c <= 0`` holds)."""
    runs = {c: xr.load_dataset(Path(out) / "runs" / c / f"run_{run:04d}.nc") for c in CONTROLLERS}
    p = study.problem
    panels = [*p.states, *p.inputs, *p.constraint_names]
    ncols = 3
    nrows = -(-len(panels) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(10, 2.4 * nrows), squeeze=False)
    time_label = f"time ({study.time_unit})" if study.time_unit else "time"
    for ax, name in zip(axes.flat, panels, strict=False):
        for c, ds in runs.items():
            if name in p.states:
                ax.plot(ds["time"], ds["x"].sel(state=name), label=c)
            elif name in p.inputs:
                ax.step(ds["step"], ds["u"].sel(input=name), where="post", label=c)
            else:  # c(x(i), u(i-1)): at the end of each period
                ax.plot(ds["step"] + p.tau, ds["c"].sel(constraint=name), label=c)
        if name in p.constraint_names:
            ax.axhline(0.0, color="k", lw=0.8, ls="--")
            ax.set_title(f"constraint {_label(study, name)}", fontsize=9)
            ax.set_ylabel("c (<= 0 holds)", fontsize=8)
        else:
            ax.set_title(_label(study, name), fontsize=9)
        ax.set_xlabel(time_label, fontsize=8)
        ax.tick_params(labelsize=8)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    w_true = runs[CONTROLLERS[0]]["w_true"].values
    w = ", ".join(f"{n} = {v:.3g}" for n, v in zip(p.parameters, w_true, strict=True))
    fig.suptitle(f"plant {run}: {w}", fontsize=10)
    fig.tight_layout()
    return fig


__all__ = ["CONTROLLERS", "campaign", "closed_loop", "parameters", "small"]
