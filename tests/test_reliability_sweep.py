"""A sweep refuses, before its first point, what every point's campaign would refuse of
its arguments: the checks are the campaign's own (``check_campaign``)."""

from __future__ import annotations

import importlib

import pytest

from snmpc.experiment import _backends, run_sweep


def _study(model: str):
    return importlib.import_module(f"snmpc.examples.{model}").experiment(duration=4.0)


@pytest.mark.parametrize("model", ["tanks", "bioreactor"])
@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"dask_local": 2}, "dask_local needs dask.distributed, which is not installed"),
        ({"scheduler": " "}, "scheduler must be a Dask scheduler address"),
        ({"controllers": ["nominal", "mpc"]}, "unknown controller 'mpc'"),
        ({"n_runs": 0}, "n_runs must be >= 1"),
        ({"seed": -1}, "seed must be a non-negative integer"),
    ],
    ids=["no dask", "blank scheduler", "unknown controller", "no runs", "negative seed"],
)
def test_a_sweep_refuses_what_its_campaigns_would_before_writing(
    tmp_path, monkeypatch, model, kwargs, words
):
    monkeypatch.setattr(_backends, "has_dask", lambda: False)
    args = {"controllers": ["nominal"], "n_runs": 1, **kwargs}
    out = tmp_path / "s"
    with pytest.raises(ValueError, match=words):
        run_sweep(_study(model), {"n_clusters": [1, 2]}, out_dir=out, progress=False, **args)
    assert not out.exists()
