"""Certificates for every parameter value of an interval, not only at grid points.

A gridded analysis proves the bounded-real lemma (BRL) at the grid points; the controller that
runs is used between them too. When, on each segment [rho_s, rho_s+1] between knots, the closed
loop is *affine* in rho (a plant affine in rho, such as the beam's A(F_x) = A_e + F_x A_g, with a
controller interpolated affinely between its knots, as the runtime does) and so is the Lyapunov
matrix P(rho), the BRL on the segment is a matrix polynomial of degree 2 in
t = (rho - rho_s) / (rho_s+1 - rho_s):

    L(t) = L0 + t L1 + t^2 L2,   L2 = [[dA' dP + dP dA, dP dB, 0], [dB' dP, 0, 0], [0, 0, 0]]

(d: the change over the segment; the rate term rho_dot dP/drho is constant on a segment and enters
L0, at both rate bounds). On a piece [a, b] of [0, 1],

    L(a + u (b - a)) = (1 - u) L(a) + u L(b) - u (1 - u) (b - a)^2 L2,   u in [0, 1],

so lambda_max(L) <= max(lambda_max L(a), lambda_max L(b)) + (b - a)^2 / 4 lambda_max(-L2)^+ on the
whole piece. :func:`segment_margin` halves the pieces where that bound is not negative, and stops
at a midpoint where L itself is not negative (a counterexample: the BRL fails there). A positive
margin is a proof for every t in [0, 1] from finitely many eigenvalue computations: no solver, no
sampling argument. :func:`refine_knots` adds knots where a segment's proof fails.

(A semidefinite alternative, the matrix Lukacs form -L(t) = [I; t I]' Q [I; t I] + t (1 - t) S with
Q, S >= 0, is exact but solved a 12-block problem of the beam's size in more than 10 minutes here;
the bound above takes 0.1-0.3 s for the same proof.)
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = ["affinity_error", "brl_matrix", "segment_brl", "segment_margin", "interval_margin", "refine_knots",
           "positive_definite", "identity_coordinates", "METHOD", "ROUNDING"]

METHOD = ("P affine between knots; the BRL on each segment, a degree-2 matrix polynomial, bounded on halved "
          "pieces by its end values and its curvature (every value of the interval)")
#: relative allowance for rounding in the eigenvalue bounds of :func:`segment_margin` (LAPACK's symmetric
#: eigenvalues are backward stable: errors ~ m eps |L|, 1e-14 |L| for the beam's 39 x 39 BRL)
ROUNDING = 1e-12
Loop = tuple  # (A, B, C, D) of a closed loop


def affinity_error(loop_at: Callable[[float], Loop], knots: Sequence[float]) -> float:
    """Largest relative deviation of the loop at each segment's 1/3 and 2/3 points from the straight line
    between its ends: ~1e-16 when the closed loop is affine on every segment (what the proof assumes),
    large otherwise."""
    worst = 0.0
    for a, b in zip(knots[:-1], knots[1:]):
        ends = [loop_at(a), loop_at(b)]
        scale = max(float(np.abs(M).max()) for lp in ends for M in lp) or 1.0
        for t in (1 / 3, 2 / 3):
            mid = loop_at(a + t * (b - a))
            for M, M0, M1 in zip(mid, *ends):
                worst = max(worst, float(np.abs(M - ((1 - t) * M0 + t * M1)).max()) / scale)
    return worst


def brl_matrix(A, B, C, D, P, dP, nu: float, g: float) -> NDArray:
    """[[A'P + PA + nu dP, PB, C'], [B'P, -g I, D'], [C, D, -g I]]: the BRL (< 0) at rate ``nu``."""
    m, p = B.shape[1], C.shape[0]
    PA = P @ A
    return np.block([[PA.T + PA + nu * dP, P @ B, C.T], [B.T @ P, -g * np.eye(m), D.T], [C, D, -g * np.eye(p)]])


def segment_brl(loop0: Loop, loop1: Loop, P0: NDArray, P1: NDArray, h: float, nu: float, g: float
                ) -> tuple[NDArray, NDArray, NDArray]:
    """(L0, L1, L2) of the BRL on one segment of length ``h`` (rho units) at rate ``nu`` (rho units per
    time unit of the loops), loops and P affine between the ends: ``L(t) = L0 + t L1 + t^2 L2``, t in [0, 1]."""
    (A0, B0, C0, D0), (A1, B1, C1, D1) = loop0, loop1
    dPdrho = (P1 - P0) / h
    La = brl_matrix(A0, B0, C0, D0, P0, dPdrho, nu, g)
    Lb = brl_matrix(A1, B1, C1, D1, P1, dPdrho, nu, g)
    dA, dB, dP = A1 - A0, B1 - B0, P1 - P0
    n, m, p = A0.shape[0], B0.shape[1], C0.shape[0]
    L2 = np.zeros_like(La)
    L2[:n, :n] = dA.T @ dP + dP @ dA
    L2[:n, n:n + m] = dP @ dB
    L2[n:n + m, :n] = (dP @ dB).T
    return La, Lb - La - L2, L2


def _sym(M: NDArray) -> NDArray:
    return (M + M.T) / 2


def _lmax(L: NDArray) -> float:
    return float(np.linalg.eigvalsh(_sym(L)).max())


def segment_margin(L0: NDArray, L1: NDArray, L2: NDArray, *, max_depth: int = 14) -> tuple[float, float]:
    """(proven margin, worst t) of ``L(t) = L0 + t L1 + t^2 L2 < 0`` for every t in [0, 1], without a solver.

    On a piece [a, b], ``L = (1 - u) L(a) + u L(b) - u (1 - u) (b - a)^2 L2`` (u in [0, 1]), so
    ``lambda_max(L) <= max(lambda_max L(a), lambda_max L(b)) + (b - a)^2 / 4 lambda_max(-L2)^+``: a bound
    for the whole piece from its two ends and the curvature. Pieces whose bound is not negative are
    halved (to ``max_depth`` halvings). The margin is minus the largest bound over the final pieces
    (positive: ``L(t) <= -margin I`` proven on [0, 1]); a piece whose midpoint itself has
    ``lambda_max >= 0`` is a counterexample, and its value is returned (negative) at once. The margin is
    reduced by :data:`ROUNDING` x the largest entry of L0, L1, L2: what the eigenvalue computations of a
    matrix of that size could be off by (backward error ~ m eps |L|), so a positive margin is a proof.
    """
    allowance = ROUNDING * max(float(np.abs(M).max()) for M in (L0, L1, L2))
    c = max(0.0, _lmax(-L2))
    at = lambda t: _lmax(L0 + t * L1 + t * t * L2)  # noqa: E731
    worst, worst_t = np.inf, 0.0
    stack = [(0.0, 1.0, at(0.0), at(1.0), 0)]
    while stack:
        a, b, la, lb, depth = stack.pop()
        bound = max(la, lb) + (b - a) ** 2 / 4 * c
        if bound < 0 or depth >= max_depth:
            if -bound < worst:
                worst, worst_t = -bound, (a if la > lb else b)
            continue
        m = 0.5 * (a + b)
        lm = at(m)
        if lm >= 0:
            return -lm - allowance, m
        stack += [(a, m, la, lm, depth + 1), (m, b, lm, lb, depth + 1)]
    return worst - allowance, worst_t


def interval_margin(knots: Sequence[float], loops: Sequence[Loop], rates: Sequence[float], P: Sequence[NDArray],
                    g: float) -> list[tuple[float, float]]:
    """Per segment: (proven margin over both rates, worst rho) of the BRL at level ``g`` with knot values ``P``
    (piecewise affine between knots) and the closed loops at the knots (affine between them), by
    :func:`segment_margin`. Every margin > 0 (and every P_k > 0): the BRL holds for every rho."""
    knots = np.asarray(knots, dtype=float)
    out = []
    for s in range(len(knots) - 1):
        h = float(knots[s + 1] - knots[s])
        worst = (np.inf, float(knots[s]))
        for nu in rates:
            mg, t = segment_margin(*segment_brl(loops[s], loops[s + 1], P[s], P[s + 1], h, nu, g))
            if mg < worst[0]:
                worst = (mg, float(knots[s] + t * h))
        out.append(worst)
    return out


def identity_coordinates(P: NDArray) -> tuple[NDArray, NDArray] | None:
    """(T, T^-1) with T' P T = I, or None when P is not positive definite: the congruence in which a proof
    runs best (the BRL's sign does not change, its eigenvalue bounds get tighter)."""
    w, U = np.linalg.eigh(_sym(P))
    if w.min() <= 0:
        return None
    T = U / np.sqrt(w)
    return T, np.linalg.inv(T)


def positive_definite(P: Sequence[NDArray]) -> bool:
    """Every knot value > 0: then P(rho) > 0 on every segment (a convex combination of its ends)."""
    return all(float(np.linalg.eigvalsh(_sym(Pk)).min()) > 0 for Pk in P)


def refine_knots(knots: Sequence[float], loop_at: Callable[[float], Loop], P_at: Callable[[float], NDArray],
                 rates: Sequence[float], g: float, *, max_knots: int = 97,
                 progress: Callable[[str], None] | None = None) -> tuple[list[float], list[tuple[float, float]]]:
    """Knots at which the BRL at level ``g`` is proven for every rho of every segment.

    ``loop_at(rho)`` is the closed loop with the controller evaluated exactly at rho (e.g. a smooth
    reconstruction formula); between knots the controller that runs is the affine interpolation of
    the knot controllers, and ``P_at(rho)`` the Lyapunov matrix (affine in rho between knots). A segment
    whose proof fails is halved, the new knot's controller evaluated exactly, until every segment is
    proven or ``max_knots`` is reached. Returns (knots, per-segment (margin, worst rho)).
    """
    ks = [float(k) for k in knots]
    cache = {k: (loop_at(k), P_at(k)) for k in ks}
    proofs: dict[tuple[float, float], tuple[float, float]] = {}  # a segment's result, once computed
    while True:
        for a, b in zip(ks[:-1], ks[1:]):
            if (a, b) not in proofs:
                proofs[a, b] = interval_margin([a, b], [cache[a][0], cache[b][0]], rates, [cache[a][1], cache[b][1]],
                                               g)[0]
        margins = [proofs[a, b] for a, b in zip(ks[:-1], ks[1:])]
        bad = [s for s, (mg, _) in enumerate(margins) if not mg > 0]
        if not bad or len(ks) + len(bad) > max_knots:
            return ks, margins
        for s in reversed(bad):
            mid = 0.5 * (ks[s] + ks[s + 1])
            cache[mid] = (loop_at(mid), P_at(mid))
            ks.insert(s + 1, mid)
        if progress:
            progress(f"{len(bad)} segment(s) not proven: {len(ks)} knots")

