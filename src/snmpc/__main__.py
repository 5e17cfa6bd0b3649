"""``python -m snmpc``: the command line, for environments without the ``snmpc`` script."""

from .cli import main

if __name__ == "__main__":  # pragma: no cover - run as a module
    main(prog_name="snmpc")
