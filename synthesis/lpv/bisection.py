"""The smallest level gamma at which a convex problem is feasible: one search for every synthesis and analysis.

``beamctl synthesize`` (both routes), ``synthesis.lpv.lpvsyn`` and ``synthesis.lpv.lpvnorm`` all ask the
same question of an LMI that is monotone in gamma (feasible at g, feasible above g): what is the smallest
level shown feasible, to a relative tolerance? A conic solver's "error" or an inaccurate answer that fails
the caller's eigenvalue check counts as "not shown feasible", so the result is always a certified level
``hi`` and a level ``lo`` below which nothing was shown.

Two starts:

- ``first``: a certified solution already in hand (e.g. the solve that minimised gamma; Clarabel often
  ends it "inaccurate" a little above the optimum). The first probe is then ``first.gamma / (1 + rtol)``:
  not feasible there, and the minimum is confirmed in one solve.
- ``start``: a level to try first; from there the search moves by factors of ``step`` down (while
  feasible) or up (while not) until it brackets the level, then bisects geometrically.

A known lower bound ``lo`` (e.g. the frozen LTI optimum, or the largest frozen H-inf norm of a closed loop)
replaces the downward search: no level below it can be feasible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

__all__ = ["Bracket", "smallest_level", "NoFeasibleLevel", "LevelFailed", "first_backoff"]


class NoFeasibleLevel(RuntimeError):
    """No level up to ``max_level`` was shown feasible within the solve budget."""


@dataclass
class Bracket:
    """What :func:`smallest_level` found: ``hi`` certified (``best`` its solution), ``lo`` not shown feasible."""

    lo: float
    hi: float
    best: Any
    n_solves: int
    levels: list[float] = field(default_factory=list)  # every level tried, in order


def smallest_level(check: Callable[[float], Any], *, rtol: float, ok: Callable[[Any], bool] | None = None,
                   first: Any = None, start: float = 1.0, lo: float = 0.0, step: float = 4.0,
                   max_solves: int = 30, max_level: float = 1e6, confirm_first: bool = True,
                   say: Callable[[str, float], None] | None = None) -> Bracket:
    """Smallest level ``g`` with ``ok(check(g))``, to ``hi / lo <= 1 + rtol``, in at most ``max_solves`` checks.

    Parameters
    ----------
    check
        ``check(g)`` solves the problem at level ``g`` and returns a solution object.
    ok
        Whether a solution is accepted (default: its ``feasible`` attribute).
    first
        An accepted solution with a ``gamma`` attribute, the first upper level (no check spent on it).
    confirm_first
        False: an accepted ``first`` is the answer (``n_solves`` 0, ``lo`` as given), no check below it.
    start
        The first level tried when ``first`` is not given or not accepted.
    lo
        A known lower bound (> 0), or 0 when none is known.
    step
        Factor of the bracketing moves (down while feasible, up while not).
    say
        ``say(message, fraction)`` progress callback.

    Raises
    ------
    NoFeasibleLevel
        When nothing up to ``max_level`` was accepted within the budget.
    """
    ok = ok or (lambda sol: bool(sol.feasible))
    say = say or (lambda msg, frac: None)
    levels: list[float] = []

    def attempt(g: float):
        levels.append(g)
        return check(g)

    hi, best = math.inf, None
    probe = None
    if first is not None and ok(first):
        hi, best = float(first.gamma), first
        if not confirm_first:
            return Bracket(lo=lo, hi=hi, best=best, n_solves=0, levels=[])
        probe = hi / (1 + rtol)
    else:
        g = start if lo <= 0 else max(start, lo * (1 + rtol))
        sol = attempt(g)
        if ok(sol):
            hi, best = g, sol
        else:
            lo = max(lo, g)
            while len(levels) < max_solves and g < max_level:
                g *= step
                sol = attempt(g)
                say(f"bracketing: gamma {g:.4g} {'feasible' if ok(sol) else 'not feasible'}", 0.1)
                if ok(sol):
                    hi, best = g, sol
                    break
                lo = g
        if not math.isfinite(hi):
            raise NoFeasibleLevel(f"no feasible gamma found up to {g:.3g} ({len(levels)} solves)")
    if lo <= 0:  # no lower bound: search down from hi (the first move by 1 + rtol after a certified ``first``)
        g = hi
        while len(levels) < max_solves:
            g = probe if probe is not None else g / step
            probe = None
            sol = attempt(g)
            if not ok(sol):
                lo = g
                break
            hi, best = g, sol
    while len(levels) < max_solves and lo > 0 and hi / lo > 1 + rtol:
        mid = max(probe, lo) if probe is not None else math.sqrt(lo * hi)
        probe = None
        sol = attempt(mid)
        if ok(sol):
            hi, best = mid, sol
        else:
            lo = mid
        say(f"bisection: gamma in [{lo:.5g}, {hi:.5g}]", 0.1 + 0.6 * min(1.0, len(levels) / 12.0))
    return Bracket(lo=lo, hi=hi, best=best, n_solves=len(levels), levels=levels)


class LevelFailed(RuntimeError):
    """This back-off level gave no controller; the message says why (:func:`first_backoff` moves on)."""


def first_backoff(factors, attempt: Callable[[float], Any], *, what: str,
                  on_failure: Callable[[float, str], None] | None = None) -> tuple[float, Any]:
    """The back-off loop of every synthesis: ``(b, attempt(b))`` for the first factor b of ``factors`` whose
    attempt (design level, balancing, reconstruction at b x the smallest level) does not raise
    :class:`LevelFailed`. When every one does, the error names ``what`` and each factor's reason."""
    from synthesis.lpv.core import SynthesisError

    failures = []
    for b in factors:
        try:
            return b, attempt(b)
        except LevelFailed as exc:
            failures.append(f"back-off {b:g}: {exc}")
            if on_failure is not None:
                on_failure(b, str(exc))
    raise SynthesisError(f"{what}: " + "; ".join(failures))
