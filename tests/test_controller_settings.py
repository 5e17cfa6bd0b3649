"""The settings each built-in controller takes, from the registry that builds it: what a
sweep relies on to run a controller once where the grid does not touch its settings."""

from __future__ import annotations

import inspect

import pytest

from snmpc.examples import cancer, tanks
from snmpc.experiment import BUILTIN_CONTROLLERS
from snmpc.experiment._experiment import controller_settings


@pytest.mark.parametrize("model", [cancer, tanks])
def test_every_built_in_controller_but_a_variant_says_the_settings_it_takes(model):
    study = model.experiment().replace(n_samples=2, certify_samples=0)
    for name in BUILTIN_CONTROLLERS:
        takes = controller_settings(name)
        if name in ("nominal_linear", "oracle"):  # built with settings changed first
            assert takes is None
            ctrl = study.controller(name)
            assert ctrl.settings.deterministic_penalty == study.stochastic_penalty, name
            ctrl.close()
            continue
        ctrl = study.controller(name)  # the class that builds it takes exactly these
        assert takes == frozenset(inspect.signature(type(ctrl)).parameters), name
    assert controller_settings("constant") is None  # the experiment's own
