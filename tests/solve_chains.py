"""Solves of a sequence of problems, each warm-started from the previous solution."""

from __future__ import annotations


def warm_chain(nmpc, problems):
    """Solve ``(x, scenarios)`` in order, each from the last success shifted by a period."""
    guess, out = None, []
    for x, sc in problems:
        sol = nmpc.solve(x, sc, guess=guess)
        guess = sol.guess.shifted(1) if sol.success else None
        out.append(sol)
    return out
