"""Lint, format and docstrings of the public API are part of the test suite."""

from __future__ import annotations

import enum
import inspect
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from api_walk import MODULES_OF_THE_API, own_members
from numpydoc.validate import validate

ROOT = Path(__file__).resolve().parents[1]
# Checked numpydoc rules: a docstring exists, every parameter is documented and none that
# does not exist, and the sections parse.
CHECKS = {"GL08", "PR01", "PR02", "SS01", "GL02", "GL03"}


def _ruff(*args: str) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("ruff")
    cmd = [exe] if exe else [sys.executable, "-m", "ruff"]
    return subprocess.run([*cmd, *args], cwd=ROOT, capture_output=True, text=True)


def test_ruff_lint_passes():
    res = _ruff("check", "src", "tests", "benchmarks")
    assert res.returncode == 0, res.stdout + res.stderr


def test_ruff_format_is_applied():
    res = _ruff("format", "--check", "src", "tests", "benchmarks")
    assert res.returncode == 0, res.stdout + res.stderr


def _public_objects():
    for module in MODULES_OF_THE_API:
        for name in module.__all__:
            obj = getattr(module, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                yield f"{module.__name__}.{name}", obj
                if inspect.isclass(obj):
                    for meth, member in own_members(obj):
                        if not meth.startswith("_") and inspect.isfunction(member):
                            yield f"{module.__name__}.{name}.{meth}", member
    from snmpc.examples import cancer, tanks

    for module in (cancer, tanks):
        yield f"{module.__name__}.experiment", module.experiment


_PUBLIC = dict(_public_objects())


@pytest.mark.parametrize("qualname", sorted(_PUBLIC))
def test_public_docstrings_follow_numpydoc(qualname):
    obj = _PUBLIC[qualname]
    if inspect.isclass(obj) and obj.__module__ == "typing":
        pytest.fail(f"{qualname} is not a class of snmpc")
    report = validate(f"{obj.__module__}.{obj.__qualname__}")
    errors = [(code, msg) for code, msg in report["errors"] if code in CHECKS]
    if isinstance(obj, enum.EnumMeta):
        # An enumeration is not constructed by users: its signature is the metaclass's.
        errors = [(code, msg) for code, msg in errors if code != "PR01"]
        assert all(isinstance(m.value, str) and m.value for m in obj), qualname
    assert not errors, f"{qualname}: {errors}"
