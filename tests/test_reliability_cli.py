"""Bad input on the command line: one line, a non-zero exit, no traceback, nothing written.

Each row is a command a user or a fault harness typed, the words the one line must hold,
and what must not exist afterwards.
"""

from __future__ import annotations

import errno
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from snmpc import cli
from snmpc.cli import main

CASES = [
    # (id, arguments after "simulate tanks", words of the error)
    ("seed below zero", ["--seed", "-1"], "--seed"),
    ("seed beyond 64 bits", ["--seed", str(2**70)], "--seed"),
    ("run beyond 64 bits", ["--run", str(10**24)], "2**63 - 1"),
    ("a setting set twice", ["--set", "rho=1", "--set", "rho=2"], "rho is given twice"),
    ("a setting given twice", ["--rho", "3", "--set", "rho=2"], "rho is given twice"),
    ("a setting as nan", ["--set", "rho=nan"], "rho"),
    ("a pair with nan", ["--set", "n_samples_bounds=(nan,3)"], "n_samples_bounds"),
    ("an old name", ["--set", "batch_penalty=linear"], "batch_penalty"),
]


#: The examples' own parameters, refused by the example (before any run): (id, model,
#: arguments after "simulate MODEL", words of the error).
EXAMPLES = [
    ("a negative terminal weight", "cancer", ["--set", "rho_f=-1"],
     "rho_f must be a finite number >= 0"),
    ("a negative dose weight", "cancer", ["--set", "rho_u=-1"],
     "rho_u must be a finite number >= 0"),
    ("a dose weight as nan", "cancer", ["--set", "rho_u=nan"],
     "rho_u must be a finite number >= 0"),
    ("a weight pair with nan", "cancer", ["--set", "u_weights=nan,1"],
     "u_weights must be two finite"),
    ("a weight as text", "cancer", ["--set", "rho_f=abc"], "rho_f must be a number"),
    # weights at the edge of float64: the cost overflows, or is that one term alone
    ("a dose weight of 1e308", "cancer", ["--set", "rho_u=1e308"],
     "rho_u=1e+308 is more than 1/eps = 4.5e+15 times the tumor's weight"),
    ("an input weight near the largest float", "cancer", ["--set", "u_weights=1.7e308,1"],
     "u_weights[0]=1.7e+308 is more than 1/eps"),
    ("weights whose product is too large", "cancer",
     ["--set", "rho_u=1e10", "--set", "u_weights=1e10,1"],
     "rho_u * u_weights[0]=1e+20 is more than 1/eps"),
    ("a terminal weight beyond 1/eps", "cancer", ["--set", "rho_f=1e16"],
     "rho_f=1e+16 is more than 1/eps"),
    ("a reward weight of 1e308", "cstr", ["--set", "r_f=1e308"],
     "r_f=1e+308 is more than 1/eps = 4.5e+15 times the tracking error's weight"),
    ("a reward weight below -1/eps", "cstr", ["--set", "r_f=-1e20"],
     "r_f=-1e+20 is more than 1/eps"),
    ("a reward weight as nan", "cstr", ["--set", "r_f=nan"], "r_f must be a finite number"),
    ("a reward weight as text", "cstr", ["--set", "r_f=abc"], "r_f must be a number"),
]  # fmt: skip

#: A simulation of each model short enough that a case run by mistake fails quickly.
_SHORT = {"cancer": "0.4", "cstr": "0.01"}


@pytest.mark.parametrize(("model", "args", "words"), [c[1:] for c in EXAMPLES],
                         ids=[c[0] for c in EXAMPLES])  # fmt: skip
def test_the_examples_own_bad_parameters_fail_in_one_line(tmp_path, model, args, words):
    out = tmp_path / "sim"
    result = CliRunner().invoke(
        main, ["simulate", model, "--duration", _SHORT[model], *args, "--out", str(out)]
    )
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert words in result.output and len(result.output.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize(("args", "words"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_fails_in_one_line_and_writes_nothing(tmp_path, args, words):
    out = tmp_path / "sim"
    result = CliRunner().invoke(
        main, ["simulate", "tanks", "--duration", "4", *args, "--out", str(out)]
    )
    assert result.exit_code != 0
    assert "Traceback" not in result.output
    lines = [line for line in result.output.strip().splitlines() if line.strip()]
    assert any(words in line for line in lines), result.output
    assert not out.exists()


#: A slack weight whose Hessian overflows float64: every solve would fail (setting, words).
_OVERFLOWS = [
    (["--set", "rho=1e308"], "rho=1e+308 overflows float64 in the Hessian 2*rho"),
    (["--set", "deterministic_rho=1e308"], "deterministic_rho=1e+308 overflows float64"),
    (["--set", "stochastic_penalty=quadratic", "--set", "deterministic_penalty=linear",
      "--set", "rho=1e308"], "rho=1e+308 overflows float64"),
]  # fmt: skip


@pytest.mark.parametrize("command", ["simulate", "campaign"])
@pytest.mark.parametrize(("model", "duration"), [("tanks", "4"), ("bioreactor", "2")])
@pytest.mark.parametrize(("args", "words"), _OVERFLOWS, ids=["rho", "deterministic", "stochastic"])
def test_a_slack_weight_that_overflows_is_refused_before_any_run(
    tmp_path, command, model, duration, args, words
):
    out = tmp_path / "o"
    more = ["--runs", "1", "--no-progress"] if command == "campaign" else []
    result = CliRunner().invoke(
        main, [command, model, "--duration", duration, *more, *args, "--out", str(out)]
    )
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert words in result.output and len(result.output.strip().splitlines()) == 1
    assert not out.exists()


def test_a_linear_slack_weight_near_the_largest_float_is_kept():
    # rho mu has the derivative rho: finite, so the study is built (and its solves may fail)
    from snmpc.examples import tanks

    e = tanks.experiment().replace(rho=1e308, deterministic_penalty="linear")
    assert e.settings.rho == 1e308


@pytest.mark.parametrize("kept", ["campaign.json", "sweep.json"])
def test_a_simulation_does_not_write_into_a_campaign_or_a_sweep(tmp_path, kept):
    folder = tmp_path / "study"
    folder.mkdir()
    (folder / kept).write_text("{}")
    (folder / "summary.json").write_text('{"stored": true}')
    result = CliRunner().invoke(
        main, ["simulate", "tanks", "--duration", "4", "--out", str(folder)]
    )
    assert result.exit_code == 1
    assert f"holds a {kept.split('.')[0]}" in result.output
    assert json.loads((folder / "summary.json").read_text()) == {"stored": True}
    assert sorted(p.name for p in folder.iterdir()) == sorted([kept, "summary.json"])


def test_a_full_disk_names_the_folder_and_leaves_no_empty_one(tmp_path, monkeypatch):
    from snmpc.experiment import _storage

    def full(folder, writers):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(_storage, "atomic_write_set", full)
    out = tmp_path / "sim"
    result = CliRunner().invoke(main, ["simulate", "tanks", "--duration", "4", "--out", str(out)])
    assert result.exit_code == 1
    assert f"cannot use {out}: No space left on device" in result.output
    assert not out.exists()


def test_the_seed_type_bounds_every_command():
    """Every command's --seed is the same bounded type."""
    for name in ("replay", "simulate", "campaign", "sweep"):
        command = main.get_command(None, name)
        seeds = [p for p in command.params if "--seed" in p.opts]
        assert seeds and all(p.type is cli.SEED for p in seeds), name
    assert Path(cli.__file__).read_text().count("type=SEED") >= 4


#: The ``snmpc`` script as pip writes it, with a real SIGINT sent to itself the moment a
#: given module starts to import (a Ctrl-C at that point of the start-up, without timing).
_SIGINT_AT = """
import os, signal, sys

class SigintAt:
    def __init__(self, module):
        self.module = module

    def find_spec(self, name, path=None, target=None):
        if name == self.module:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None

sys.meta_path.insert(0, SigintAt(sys.argv.pop(1)))
from snmpc_launcher import main
sys.exit(main())
"""


@pytest.mark.parametrize(
    ("module", "args", "words"),
    [
        # the library's import (scikit-learn, under snmpc's controllers), then the CLI's own
        ("sklearn", ["simulate", "tanks"], "while starting; nothing was done"),
        ("click", ["campaign", "cancer"], "while starting; nothing was done"),
        # a command imported while the arguments are read; an experiment while it is loaded
        ("snmpc.examples._reproduce", ["reproduce", "--help"], "interrupted (SIGINT)"),
        ("snmpc.examples.tanks", ["simulate", "tanks"], "interrupted (SIGINT)"),
    ],
)
def test_ctrl_c_at_any_point_of_the_start_up_exits_130_in_one_line(tmp_path, module, args, words):
    import subprocess
    import sys

    out = tmp_path / "o"
    res = subprocess.run(
        [sys.executable, "-c", _SIGINT_AT, module, *args, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 130, res.stderr
    assert "Traceback" not in res.stderr and "Aborted" not in res.stderr, res.stderr
    assert words in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not out.exists()


def test_the_snmpc_script_is_the_launcher():
    from importlib.metadata import entry_points

    (script,) = [e for e in entry_points(group="console_scripts") if e.name == "snmpc"]
    assert script.value == "snmpc_launcher:main"
