"""Settings declared once: every declaration reaches the controllers, the experiment, the
command line, the fingerprint and the docs, and nothing else needs writing."""

from __future__ import annotations

import inspect
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import snmpc
from snmpc import cli
from snmpc._settings import (
    RENAMED,
    CountPair,
    Deviations,
    Flag,
    Integer,
    Optional,
    Options,
    Real,
    SampleCount,
    Settings,
    SolverName,
    SolverOptions,
    declarations,
)
from snmpc.examples.cancer import experiment as cancer_experiment
from snmpc.examples.tanks import experiment as tanks_experiment

DECLARED = declarations()
SCENARIO = (snmpc.ClusteredMPC, snmpc.UnsupervisedMPC, snmpc.RandomScenarioMPC)
CONTROLLERS = (snmpc.NominalMPC, *SCENARIO, snmpc.FullScenarioMPC)


def _other(name: str, default=None):
    """A valid value of setting ``name`` other than ``default`` (its declared default when
    omitted), from its constraint."""
    d = DECLARED[name]
    c = d.spec.constraint
    default = d.default if default is None else default
    if isinstance(c, Optional):
        c = c.inner
    if isinstance(c, Options):
        return next(v for v in c.choices if v != default)
    if isinstance(c, Flag):
        return not default
    if isinstance(c, Integer | SampleCount):
        return (default if isinstance(default, int) else 0) + 2
    if isinstance(c, Real):
        return 0.2 if default == 0.1 else (2.5 if default is None else default * 2)
    if isinstance(c, CountPair):
        return (5, 20)
    if isinstance(c, Deviations):
        return 0.5 if default is None else default * 2
    if isinstance(c, SolverName):
        return "ipopt" if default == "fast" else "fast"
    if isinstance(c, SolverOptions):
        return {"ipopt.max_iter": 77}
    raise AssertionError(f"no example value for {name}: add its constraint here")


#: Settings that only make sense with another one.
_WITH = {"deadline_ms": {"iteration_ms": 3.0}, "async_refresh": {"mode": "async"}}


def _change(name: str, current=None) -> dict:
    return {name: _other(name, current), **_WITH.get(name, {})}


@pytest.fixture(scope="module", params=["tanks", "cancer"])
def study(request):
    make = {"tanks": tanks_experiment, "cancer": cancer_experiment}[request.param]
    return make().replace(duration=1.0)


def test_every_setting_is_declared_once_with_its_doc_and_a_valid_default():
    assert len(DECLARED) == len(set(DECLARED))
    for name, d in DECLARED.items():
        assert d.doc and d.doc[0].isupper() or d.doc.startswith(("`", "'", '"')), name
        # the default passes its own constraint, unchanged
        assert d.spec.constraint(name, d.default) == d.default, name


#: Settings refused on a problem without disturbances (tanks and cancer have none): the
#: same is asserted on problems with disturbances in tests/test_real_plants.py.
_NEEDS_DISTURBANCES = ("disturbances_known",)
#: Settings refused on a problem without outputs: asserted in tests/test_sensing.py.
_NEEDS_OUTPUTS = ("measurement_std",)


@pytest.mark.parametrize(
    "name", [n for n in DECLARED if n not in (*_NEEDS_DISTURBANCES, *_NEEDS_OUTPUTS)]
)
def test_a_setting_reaches_the_experiment_its_fingerprint_and_docs(study, name):
    current = getattr(study, name)
    changed = study.replace(**_change(name, current))
    assert getattr(changed, name) == getattr(changed.settings, name) == _other(name, current)
    fingerprint = json.loads(json.dumps(changed.to_dict(), default=repr))
    base = json.loads(json.dumps(study.to_dict(), default=repr))
    assert fingerprint[name] != base.get(name, DECLARED[name].default), name
    assert f"\n    {name} : " in snmpc.Experiment.__doc__
    assert name in inspect.signature(snmpc.Experiment).parameters


@pytest.mark.parametrize("cls", CONTROLLERS, ids=lambda c: c.__name__)
def test_a_controller_takes_exactly_the_settings_it_uses(study, cls):
    """Each keyword it takes reaches its settings, its signature and its docstring; a
    setting it does not use is refused by name."""
    p = study.problem
    extra = {} if cls is snmpc.NominalMPC else {"sampler": study.sampler}
    params = inspect.signature(cls).parameters
    for name in DECLARED:
        if name in cls._uses:
            assert name in params and f"\n    {name} : " in cls.__doc__, (cls, name)
        else:
            assert name not in params, (cls, name)
            with pytest.raises(TypeError, match=rf"does not use the setting '{name}'"):
                cls(p, **extra, **{name: _other(name)})
    # two of its settings, given as keywords, land in its settings
    chosen = [n for n in cls._uses if n not in ("solver", "solver_options", "apply_steps")][:2]
    ctrl = cls(p, **extra, **{n: _other(n) for n in chosen})
    try:
        assert all(getattr(ctrl.settings, n) == _other(n) for n in chosen)
    finally:
        ctrl.close()


@pytest.mark.parametrize("cls", CONTROLLERS, ids=lambda c: c.__name__)
def test_unknown_and_old_keywords_are_refused_by_name(study, cls):
    p = study.problem
    extra = {} if cls is snmpc.NominalMPC else {"sampler": study.sampler}
    with pytest.raises(TypeError, match=r"unknown keyword 'n_cluster'"):
        cls(p, **extra, n_cluster=3)
    for old, new in RENAMED.items():
        with pytest.raises(TypeError, match=rf"'{old}' is now called '{new}'"):
            cls(p, **extra, **{old: "linear"})


def test_the_experiment_refuses_unknown_settings_by_name(study):
    with pytest.raises(TypeError, match=r"unknown keyword 'eps_gg'"):
        snmpc.Experiment(
            problem=study.problem, x0=study.x0, duration=1.0, plants=study.plants,
            sampler=study.sampler, eps_gg=0.1,
        )  # fmt: skip
    with pytest.raises(TypeError, match=r"unknown experiment setting 'eps_gg'"):
        study.replace(eps_gg=0.1)
    with pytest.raises(ValueError, match=r"eps_g must lie in \(0, 1\), got 1.5"):
        study.replace(eps_g=1.5)


def test_one_settings_object_serves_every_controller_of_a_study(study):
    """The experiment hands its settings whole to each controller it builds."""
    changed = study.replace(n_clusters=2, eps_g=0.2, rho=50.0, deterministic_penalty="linear")
    for name in ("nominal", "clustered", "random", "unsupervised"):
        ctrl = changed.controller(name)
        try:
            assert ctrl.settings == changed.settings
        finally:
            ctrl.close()
    nominal = changed.controller("nominal")
    assert nominal.nmpc.transcription.penalty == "linear"
    clustered = changed.controller("clustered")
    assert clustered.stochastic.eps_g == 0.2 and clustered.n_clusters == 2
    clustered.close()


def test_every_command_line_setting_is_an_option_with_its_doc():
    command = cli.main.get_command(None, "campaign")
    flags = {o: p for p in command.params for o in p.opts}
    for name, d in DECLARED.items():
        if d.spec.constraint.cli is None:
            continue
        option = flags["--" + name.replace("_", "-")]
        assert option.name == name
        words = " ".join(d.doc.replace("``", "").split()[:4])
        assert option.help.startswith(words), (name, option.help)


def test_a_setting_given_on_the_command_line_reaches_the_stored_study(tmp_path):
    out = tmp_path / "sim"
    result = CliRunner().invoke(
        cli.main,
        ["simulate", "tanks", "--duration", "4", "--eps-g", "0.3", "--deterministic-rho",
         "20", "--no-standardize", "--out", str(out)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    stored = json.loads((out / "summary.json").read_text())["experiment"]
    assert stored["eps_g"] == 0.3 and stored["deterministic_rho"] == 20.0
    assert stored["standardize"] is False


def test_settings_objects_are_frozen_checked_and_compared_by_value():
    s = Settings(eps_g=0.2, n_clusters=4)
    assert s.margins.eps_g == 0.2 and s.clustering.n_clusters == 4
    assert s == Settings(n_clusters=4, eps_g=0.2) and s != Settings()
    assert s.replace(eps_g=0.1) == Settings(n_clusters=4)
    with pytest.raises(AttributeError):
        s.eps_g = 0.3  # type: ignore[misc]
    with pytest.raises(TypeError, match="margins must be a Margins"):
        Settings(margins=0.1)
    with pytest.raises(ValueError, match="clock='wall' measures"):
        Settings(clock="wall", iteration_ms=1.0)
    with pytest.raises(ValueError, match=r"n_samples_bounds=\(9, 3\): low exceeds high"):
        Settings(n_samples_bounds=(9, 3))
    # a study stored before a later setting existed keeps its identity
    assert "random_state" not in Settings().fingerprint()
    assert Settings(random_state=3).fingerprint()["random_state"] == 3
    assert np.isclose(Settings(rho=2.0).soft.rho_deterministic, 2.0)


_NEW_SETTING = '''
    test_only_gain: float = setting(
        0.5, Real("positive"), """A setting declared by the test, and nowhere else."""
    )
'''


def test_one_declaration_is_all_a_new_setting_needs(tmp_path):
    """A copy of the package with one more declaration: the new setting is a keyword of
    the scenario controllers and of the experiment, an option of the command line, an
    entry of the fingerprint and of the docs, without another line written."""
    package = Path(snmpc.__file__).parent
    copy = tmp_path / "snmpc"
    shutil.copytree(package, copy, ignore=shutil.ignore_patterns("__pycache__"))
    source = (copy / "_settings.py").read_text()
    anchor = "class Margins(Group):\n"
    i = source.index(anchor)
    j = source.index("\n\n\n@dataclass", i)
    (copy / "_settings.py").write_text(source[:j] + "\n" + _NEW_SETTING + source[j:])
    script = textwrap.dedent(
        """
        import inspect, json
        import snmpc
        from snmpc import cli
        from snmpc.examples.tanks import experiment
        assert snmpc.__file__.startswith(COPY)
        e = experiment().replace(test_only_gain=2.0)
        problem, sampler = e.problem, e.sampler
        c = snmpc.ClusteredMPC(problem, sampler=sampler, test_only_gain=3.0)
        command = cli.main.get_command(None, "campaign")
        print(json.dumps({
            "experiment": e.test_only_gain,
            "fingerprint": e.to_dict()["test_only_gain"],
            "controller": c.settings.test_only_gain,
            "signature": "test_only_gain" in inspect.signature(snmpc.ClusteredMPC).parameters,
            "docs": "test_only_gain : float, default 0.5" in snmpc.ClusteredMPC.__doc__,
            "experiment_docs": "test_only_gain : float" in snmpc.Experiment.__doc__,
            "cli": any("--test-only-gain" in p.opts for p in command.params),
        }))
        c.close()
        """
    ).replace("COPY", repr(str(copy)))
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    reached = json.loads(done.stdout.strip().splitlines()[-1])
    assert reached == {
        "experiment": 2.0, "fingerprint": 2.0, "controller": 3.0, "signature": True,
        "docs": True, "experiment_docs": True, "cli": True,
    }  # fmt: skip
