"""The ``snmpc`` script: the command line of :mod:`snmpc.cli`, Ctrl-C included at start-up.

Apart from the ``snmpc`` package because importing anything of it imports the library
first (numpy, CasADi, scikit-learn: seconds), and an interrupt during that import would
reach the interpreter as a traceback. Here it ends the script with one line on stderr and
exit status 130, as an interrupt of a command does.
"""

from __future__ import annotations

import sys

__all__ = ["main"]

#: Exit status of a command interrupted by SIGINT (128 + 2), as shells report it.
INTERRUPTED = 130


def main() -> int:
    """Run the ``snmpc`` command line; return its exit status."""
    try:
        from snmpc.cli import main as command_line
    except KeyboardInterrupt:
        print("Error: interrupted (SIGINT) while starting; nothing was done", file=sys.stderr)
        return INTERRUPTED
    return command_line()
