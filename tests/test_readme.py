"""The README's Python example runs as written, and its commands are the CI's."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README, flags=re.S)


def test_readme_example_runs_the_clustered_controller_in_closed_loop(capsys):
    blocks = _python_blocks()
    assert len(blocks) == 1
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    run = namespace["run"]
    assert run.attrs["controller"] == "clustered"
    assert int(run.sizes["update"]) == 12  # 6 h / (2 x 0.25 h)
    T = run["x"].sel(state="T").values
    assert T[0] == 15.0 and T[-1] > 19.0  # the room was heated towards 21 degC
    assert np.all(run["u"].values >= 0.0) and np.all(run["u"].values <= 1.0)
    assert capsys.readouterr().out.strip()  # it printed its result


def test_readme_opens_with_the_two_commands_and_ci_runs_the_test_one():
    commands = re.findall(r"```bash\n(.*?)\n```", README, flags=re.S)[:2]
    assert commands[0].startswith("python -m pip install . && snmpc reproduce --quick")
    assert "pytest" in commands[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert commands[1] in ci.splitlines()
