"""The README's examples run as written: the model, the study file and its command line."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README, flags=re.S)


def _bash_blocks() -> list[str]:
    return re.findall(r"```bash\n(.*?)\n```", README, flags=re.S)


def test_readme_example_runs_the_clustered_controller_in_closed_loop(capsys):
    blocks = [b for b in _python_blocks() if not b.startswith("# my_study.py")]
    assert len(blocks) == 2
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    exec(compile(blocks[1], "README.md", "exec"), namespace)  # its settings, declared once
    assert namespace["clustered"].settings == namespace["settings"]
    assert namespace["nominal"].settings.eps_g == 0.2
    run = namespace["run"]
    assert run.attrs["controller"] == "clustered"
    assert int(run.sizes["update"]) == 12  # 6 h / (2 x 0.25 h)
    T = run["x"].sel(state="T").values
    assert T[0] == 15.0 and T[-1] > 19.0  # the room was heated towards 21 degC
    assert np.all(run["u"].values >= 0.0) and np.all(run["u"].values <= 1.0)
    assert capsys.readouterr().out.strip()  # it printed its result


def test_your_own_study_runs_as_written(tmp_path):
    study = [b for b in _python_blocks() if b.startswith("# my_study.py")]
    assert len(study) == 1
    (tmp_path / "my_study.py").write_text(study[0])
    command = next(b for b in _bash_blocks() if b.startswith("snmpc campaign my_study.py"))
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    res = subprocess.run(
        command, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert (tmp_path / "study" / "report" / "report.md").is_file()
    summary = json.loads((tmp_path / "study" / "summary.json").read_text())
    # the figures the README quotes are the ones this command prints (the times aside)
    quoted = re.search(r"this prints, in \d+ s,\n\n```\n(.*?)\n```", README, flags=re.S)
    assert quoted is not None
    for line in quoted.group(1).splitlines():
        name, _, figures = line.partition(": ")
        figures = json.loads(figures)
        s = summary["controllers"][name]
        for key, value in figures.items():
            if "_ms_" not in key:
                assert s[key] == pytest.approx(value, rel=1e-3, abs=1e-4), (name, key)
        printed = next(x for x in res.stdout.splitlines() if x.startswith(f"{name}: "))
        assert set(json.loads(printed.partition(": ")[2])) == set(figures)


def test_readme_opens_with_the_two_commands_and_ci_runs_the_test_one():
    commands = _bash_blocks()[:2]
    assert commands[0].startswith("python -m pip install . && snmpc reproduce --quick")
    assert "pytest" in commands[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert commands[1] in ci.splitlines()
