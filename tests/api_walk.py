"""What the API tests walk: the modules users import from, and a class's own members."""

from __future__ import annotations

import snmpc
import snmpc.clustering
import snmpc.experiment
import snmpc.interop
import snmpc.nmpc
import snmpc.realtime
import snmpc.settings

#: The modules whose ``__all__`` users import from.
MODULES_OF_THE_API = (
    snmpc, snmpc.nmpc, snmpc.clustering, snmpc.experiment, snmpc.realtime, snmpc.interop,
    snmpc.settings,
)  # fmt: skip


def own_members(cls):
    """A class's members with those of its private snmpc bases (which users never see)."""
    members = {}
    for klass in reversed(cls.__mro__):
        private = klass.__module__.startswith("snmpc") and klass.__name__.startswith("_")
        if klass is cls or private:
            members.update(vars(klass))
    return members.items()
