"""synthesis.lpv.bisection.smallest_level: the one search every synthesis and analysis uses.

The checks here are exact thresholds (feasible iff g >= G), so every count and level is known in
advance; the solvers' side is tested through the syntheses (tests/test_synthesis.py, test_lpv.py).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from synthesis.lpv.bisection import NoFeasibleLevel, smallest_level


def threshold(G: float):
    """check(g): feasible iff g >= G."""
    def check(g: float):
        return SimpleNamespace(gamma=g, feasible=g >= G, status="optimal" if g >= G else "infeasible")
    return check


@pytest.mark.parametrize("G", [1e-3, 0.37, 1.0, 4.68, 250.0])
def test_brackets_and_bisects_to_the_tolerance(G):
    b = smallest_level(threshold(G), rtol=0.01, start=1.0)
    assert b.lo < G <= b.hi <= G * 1.01 + 1e-15 and b.hi / b.lo <= 1.01
    assert b.best.feasible and b.best.gamma == b.hi and b.n_solves == len(b.levels) <= 30


def test_a_certified_first_solution_is_confirmed_by_one_check():
    G = 4.68
    first = SimpleNamespace(gamma=G * 1.004, feasible=True)  # a minimising solve ended a little above
    b = smallest_level(threshold(G), rtol=0.01, first=first)
    assert b.n_solves == 1 and b.levels == [pytest.approx(G * 1.004 / 1.01)]
    assert b.best is first and b.hi == first.gamma and b.lo == b.levels[0]


def test_an_unconfirmed_first_solution_is_the_answer_without_a_check():
    first = SimpleNamespace(gamma=5.0, feasible=True)
    b = smallest_level(threshold(4.68), rtol=0.01, first=first, lo=0.7, confirm_first=False)
    assert b.n_solves == 0 and b.levels == [] and b.best is first and (b.lo, b.hi) == (0.7, 5.0)
    # not accepted: the search runs as without it
    b = smallest_level(threshold(4.68), rtol=0.01, first=SimpleNamespace(gamma=5.0, feasible=False),
                       confirm_first=False)
    assert b.n_solves > 0 and 4.68 <= b.hi <= 4.68 * 1.01


def test_a_first_solution_far_above_walks_down_then_bisects():
    G = 1.0
    b = smallest_level(threshold(G), rtol=0.01, first=SimpleNamespace(gamma=3.0, feasible=True))
    assert b.lo < G <= b.hi <= 1.01 and b.n_solves <= 12


def test_a_known_lower_bound_replaces_the_downward_search():
    G, lo = 0.9128, 0.7983  # the Wu et al. example: frozen LTI bound and the rate-bounded minimum
    b = smallest_level(threshold(G), rtol=0.01, first=SimpleNamespace(gamma=1.106, feasible=True), lo=lo)
    assert b.lo < G <= b.hi <= G * 1.01 and all(g > lo for g in b.levels)
    n = math.ceil(math.log2(math.log(1.106 / lo) / math.log(1.01)))
    assert b.n_solves <= n + 1


def test_an_unaccepted_first_is_ignored_and_the_search_starts_at_start():
    b = smallest_level(threshold(2.0), rtol=0.05, first=SimpleNamespace(gamma=float("nan"), feasible=False),
                       start=1.0, step=2.0)
    assert b.levels[:2] == [1.0, 2.0] and 2.0 <= b.hi <= 2.1


def test_the_budget_is_a_hard_limit_and_no_level_raises():
    with pytest.raises(NoFeasibleLevel, match="no feasible gamma found up to"):
        smallest_level(threshold(1e9), rtol=0.01, start=1.0, max_solves=5)
    b = smallest_level(threshold(1.0), rtol=1e-9, start=1.0, max_solves=7)
    assert b.n_solves == 7 and b.hi == 1.0


def test_a_custom_acceptance():
    check = lambda g: SimpleNamespace(gamma=g, certified=g >= 2.5)  # noqa: E731
    b = smallest_level(check, rtol=0.01, ok=lambda s: s.certified, start=3.75, lo=2.0, step=2.0)
    assert 2.5 <= b.hi <= 2.5 * 1.01 and b.best.certified


def test_first_backoff_takes_the_first_level_that_works_and_names_every_failure():
    from synthesis.lpv.bisection import LevelFailed, first_backoff
    from synthesis.lpv.core import SynthesisError

    seen = []

    def attempt(b):
        if b < 1.5:
            raise LevelFailed(f"nothing at {b}")
        return 10 * b

    assert first_backoff((1.02, 1.1, 1.5, 2.0), attempt, what="x", on_failure=lambda b, m: seen.append(b)) == (1.5, 15.0)
    assert seen == [1.02, 1.1]
    with pytest.raises(SynthesisError, match=r"y: back-off 1.02: nothing at 1.02; back-off 1.1: nothing at 1.1"):
        first_backoff((1.02, 1.1), attempt, what="y")
