"""The shape of the package's code: the largest modules and the longest functions.

    python scripts/code_shape.py [SRC]      # default: src/snmpc

Prints the five largest modules (lines) and the five longest functions or methods
(lines from ``def`` to the end of the body), to compare two trees side by side.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path


def main(src: Path) -> None:
    modules, functions = [], []
    for path in sorted(src.rglob("*.py")):
        text = path.read_text()
        rel = str(path.relative_to(src))
        modules.append((len(text.splitlines()), rel))
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                functions.append((node.end_lineno - node.lineno + 1, f"{rel}:{node.name}"))
    print("largest modules (lines):")
    for n, name in sorted(modules, reverse=True)[:5]:
        print(f"  {n:5d}  {name}")
    print("longest functions (lines):")
    for n, name in sorted(functions, reverse=True)[:5]:
        print(f"  {n:5d}  {name}")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "src/snmpc"))
