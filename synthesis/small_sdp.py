"""Small dense LMI problems without a modelling layer: the smallest ||f(h)|| subject to L_j(h) <= -margin I.

The controller reconstructions are one such problem per grid point: a few hundred SGC variables,
two LMI blocks of 25-40 rows. Through cvxpy and Clarabel, a Wu et al. grid point took 0.9 s, and the
time was Clarabel's: ~30 ms per iteration on its sparse KKT system, which carries the dense PSD
scalings of both blocks (measured). Here the problem is given the way the LMI code already has it,
as numpy functions of the variable vector ``h`` that are affine in it; their coefficients are read
off by evaluating them at 0 and at the unit vectors (exact for affine functions), and a primal-dual
interior-point method (:func:`_pd_solve`: HKM direction, Mehrotra predictor-corrector, infeasible
start) works on the dense n x n Schur complement, a few milliseconds per iteration at n = 100:

    minimise ||f0 + F h||^2   subject to   -L_j(h) - margin I >= 0, every j

:func:`min_norm_lmi_clarabel` is the same problem through Clarabel (a second-order cone for the
norm), kept as the tests' cross-check. Nothing a solver returns is trusted: the caller re-checks the
LMIs by eigenvalues at the returned ``h``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

__all__ = ["affine_coefficients", "affine_lmi_blocks", "svec", "min_norm_lmi", "min_linear_lmi", "min_norm_lmi_clarabel",
           "SmallSDPResult", "one_blas_thread"]

#: Clarabel's status -> the cvxpy names the rest of the package uses
_STATUS = {"Solved": "optimal", "AlmostSolved": "optimal_inaccurate", "PrimalInfeasible": "infeasible",
           "AlmostPrimalInfeasible": "infeasible_inaccurate", "DualInfeasible": "unbounded",
           "MaxIterations": "user_limit", "MaxTime": "user_limit"}


def affine_coefficients(f: Callable[[NDArray], NDArray], n_vars: int) -> tuple[NDArray, NDArray]:
    """(f(0), F) with f(h) = f(0) + F h for an affine ``f`` of a vector of ``n_vars`` (F: (size, n_vars)).

    ``f`` returns an array of any shape; it is flattened (C order)."""
    f0 = np.asarray(f(np.zeros(n_vars)), dtype=float).ravel()
    F = np.empty((f0.size, n_vars))
    e = np.zeros(n_vars)
    for j in range(n_vars):
        e[j] = 1.0
        F[:, j] = np.asarray(f(e), dtype=float).ravel() - f0
        e[j] = 0.0
    return f0, F


def _svec_index(n: int) -> tuple[NDArray, NDArray, NDArray]:
    """(row, column, scale) of Clarabel's svec entries of an n x n symmetric matrix."""
    rows, cols = np.triu_indices(n)                 # row-major upper triangle ...
    order = np.lexsort((rows, cols))                # ... reordered column by column
    rows, cols = rows[order], cols[order]
    scale = np.where(rows == cols, 1.0, np.sqrt(2.0))
    return rows, cols, scale


def svec(S: NDArray) -> NDArray:
    """Clarabel's vectorisation of a symmetric matrix (upper triangle by columns, off-diagonals x sqrt 2)."""
    r, c, s = _svec_index(S.shape[0])
    return S[r, c] * s


@dataclass(frozen=True)
class SmallSDPResult:
    h: NDArray | None       # the solver's last iterate (None if it has none)
    status: str             # cvxpy-style name; "error" for a numerical stop
    seconds: float          # setup and solve
    iterations: int


def one_blas_thread():
    """A context in which numpy's and scipy's BLAS run on one thread.

    The matrices here are at most a few hundred rows; on this 2-core machine with the other core busy,
    OpenBLAS' second thread made a 217 x 217 Cholesky factorisation take 41 ms instead of about 0.5 ms
    and the Wu et al. minimiser 3.9 s instead of 1.8 s (measured); one thread is never slower at
    these sizes.
    """
    return threadpool_limits(limits=1, user_api="blas")


def affine_lmi_blocks(lmis: Callable[[NDArray], Sequence[NDArray]], n_vars: int,
                      tol: float = 0.0) -> list[tuple[NDArray, NDArray, NDArray]]:
    """[(L0, A, idx)] per matrix of ``lmis``: L(x) = L0 + sum_k x[idx[k]] A[k], idx the variables it depends on.

    ``lmis`` is a numpy function affine in ``x`` (length ``n_vars``), evaluated at 0 and at the unit
    vectors; a variable whose coefficient in a block is zero (below ``tol`` x the largest) is left out
    of that block, which keeps the Schur complement's blocks as small as the problem's structure
    (an R-LMI does not depend on S).
    """
    base = [np.asarray(L, dtype=float) for L in lmis(np.zeros(n_vars))]
    coeffs = [[] for _ in base]
    e = np.zeros(n_vars)
    for j in range(n_vars):
        e[j] = 1.0
        for k, (L, L0) in enumerate(zip(lmis(e), base)):
            coeffs[k].append(np.asarray(L, dtype=float) - L0)
        e[j] = 0.0
    out = []
    for L0, cs in zip(base, coeffs):
        A = np.array(cs)
        A = (A + A.transpose(0, 2, 1)) / 2
        size = np.abs(A).reshape(n_vars, -1).max(axis=1)
        idx = np.flatnonzero(size > tol * max(float(size.max()), 1e-300))
        out.append(((L0 + L0.T) / 2, np.ascontiguousarray(A[idx]), idx))
    return out


def _positive_definite(S: NDArray) -> bool:
    if not np.all(np.isfinite(S)):  # numpy's Cholesky does not raise on NaN
        return False
    try:
        np.linalg.cholesky(S)
        return True
    except np.linalg.LinAlgError:
        return False


def _pd_solve(*args, **kwargs):
    # an unbounded or degenerate problem overflows in the last steps; the non-finite step is detected and
    # ended on (status "user_limit"/"error"), so numpy's warnings there say nothing more
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _pd_iterate(*args, **kwargs)


def _pd_iterate(blocks, Q, c, const, x, max_iter, gap_tol, feas_tol, feasibility=False, slack=0.0):
    """Primal-dual interior point (HKM direction, Mehrotra predictor-corrector, infeasible start) for

        minimise 1/2 x' Q x + c' x + const   subject to   S_j = S0_j + sum_i x_i A_j[i]  positive definite, every j

    The Newton system is the n x n Schur complement Q + sum_j G_j G_j' with G_j[i] = R_j' A_j[i] L_j
    (S_j^-1 = R_j R_j', Z_j = L_j L_j'), formed with two large matrix products per block and solved by
    a Jacobi-scaled Cholesky: for a few hundred variables that is milliseconds, where a sparse conic
    solver's KKT system with the dense PSD scalings takes tens. A block may be ``(S0, A, idx)``, A[k]
    the coefficient of x[idx[k]].

    Returns (x, status, iterations):
    - "optimal": small residuals, a duality gap below ``gap_tol`` x |objective| (floored at 1e-9), and
      every S0_j + A_j(x) + ``slack`` I itself passes a Cholesky test (feasibility mode: the first x that
      passes). An optimum on the boundary is approached from either side, so a caller that built a
      margin into S0 passes a small fraction of it as ``slack`` (the LMIs then hold with the rest);
    - "optimal_inaccurate": it stalled, ran out of iterations or of numerical precision, and the last
      iterate that passed the Cholesky test had a gap within 1e3 x ``gap_tol``: that iterate;
    - "user_limit": the same, farther from the optimum (e.g. an unbounded objective): that iterate;
    - "infeasible": a block without variables is not positive definite;
    - "error": no iterate passed (x is the last one).
    """
    n = x.size
    blocks = [b if len(b) == 3 else (b[0], b[1], np.arange(n)) for b in blocks]
    if not all(_positive_definite(S0) for S0, _, idx in blocks if len(idx) == 0):
        return x, "infeasible", 0
    blocks = [b for b in blocks if len(b[2])]  # constant blocks: checked once, above
    if n == 0 or not blocks:
        return x, ("optimal" if n == 0 else "user_limit"), 0
    nu = sum(S0.shape[0] for S0, _, _ in blocks)

    def F(xv):
        return [S0 + np.tensordot(xv[idx], A, axes=1) for S0, A, idx in blocks]

    def Fadj(Zs):  # A*(Z)_i = sum_j <A_j[i], Z_j>
        out = np.zeros(n)
        for (_, A, idx), Z in zip(blocks, Zs):
            out[idx] += A.reshape(len(idx), -1) @ Z.ravel()
        return out

    def sym(M):
        return (M + M.T) / 2

    def objective(xv):
        return float(0.5 * xv @ Q @ xv + c @ xv + const)

    def max_step(P, D):
        """Largest a > 0 with P + a D positive semidefinite (P positive definite; inf if every a is)."""
        Ci = np.linalg.inv(np.linalg.cholesky(P))
        lam = float(np.linalg.eigvalsh(sym(Ci @ D @ Ci.T)).min())
        return np.inf if lam >= 0.0 else -1.0 / lam

    best = None  # (x, gap ratio) of the last iterate whose F(x) passed the Cholesky test

    def finish(it):
        if best is None:
            return x, "error", it
        return best[0], ("optimal_inaccurate" if best[1] <= 1e3 * gap_tol else "user_limit"), it

    Fx = F(x)
    scale = 1.0 + max(float(np.abs(S).max()) for S in Fx)
    Ss = []
    for S in Fx:
        lam = float(np.linalg.eigvalsh(S).min()) if np.all(np.isfinite(S)) else -np.inf
        if not np.isfinite(lam):
            return x, "error", 0
        Ss.append(S + max(0.0, 0.1 * scale - lam) * np.eye(S.shape[0]) if lam < 0.1 * scale else S.copy())
    Zs = [np.eye(S.shape[0]) for S in Ss]
    obj_scale = 1.0 + float(np.abs(c).max()) + float(np.abs(Q).max())
    a = 1.0
    for it in range(1, max_iter + 1):
        try:
            Fx = F(x)
            r_p = [S - Fv for S, Fv in zip(Ss, Fx)]                   # S - F(x)
            r_d = Q @ x + c - Fadj(Zs)
            mu = sum(float(np.vdot(S, Z)) for S, Z in zip(Ss, Zs)) / nu
            p_inf = max(float(np.abs(r).max()) for r in r_p) / scale
            d_inf = float(np.abs(r_d).max()) / obj_scale
            # F(x) itself must pass, not only the slack S: a relative residual of 1e-9 of entries of 1e4 left the
            # reconstruction's LMI 6e-6 short of its margin (measured)
            feasible = all(_positive_definite(Fv + slack * np.eye(Fv.shape[0]) if slack else Fv) for Fv in Fx)
            if feasible:
                if feasibility:
                    return x, "optimal", it
                gap = nu * mu / max(1e-9, abs(objective(x)))
                # the dual residual grows again near the end of ill-conditioned problems (2e-5 measured); it only
                # loosens the gap as a bound, the constraints are what the Cholesky test checked
                best = (x, gap if d_inf <= 1e-4 else np.inf)
                if p_inf <= feas_tol and d_inf <= 1e-4 and gap <= gap_tol:
                    return x, "optimal", it
            if it > 1 and a < 1e-4:  # stalled (the last iterates of an ill-conditioned problem)
                return finish(it)
            Sinv = [np.linalg.inv(S) for S in Ss]
            H = Q.copy()
            for (S0, A, idx), Si, Z in zip(blocks, Sinv, Zs):
                m = S0.shape[0]
                R = np.linalg.cholesky(sym(Si))              # S^-1 = R R'
                L = np.linalg.cholesky(sym(Z))               # Z = L L'
                Gi = (R.T @ A @ L).reshape(len(idx), m * m)   # R' A_i L
                H[np.ix_(idx, idx)] += Gi @ Gi.T              # tr(A_i S^-1 A_j Z)
            d = 1.0 / np.sqrt(np.maximum(np.diag(H), 1e-300))
            try:
                cf = scipy.linalg.cho_factor(H * d[:, None] * d[None, :])
                solve = lambda rhs: d * scipy.linalg.cho_solve(cf, d * rhs)  # noqa: E731
            except np.linalg.LinAlgError:
                Hs = H * d[:, None] * d[None, :] + 1e-12 * np.eye(n)
                solve = lambda rhs: d * np.linalg.lstsq(Hs, d * rhs, rcond=None)[0]  # noqa: E731

            def direction(Ts):
                rhs = -r_d + Fadj([T + sym(Si @ r @ Z) for T, Si, r, Z in zip(Ts, Sinv, r_p, Zs)])
                dx = solve(rhs)
                if not np.all(np.isfinite(dx)):
                    raise FloatingPointError("non-finite Newton step")
                dS = [Fv - S0 - r for Fv, (S0, _, _), r in zip(F(dx), blocks, r_p)]  # A(dx) - r_p
                dZ = [T - sym(Si @ dSj @ Z) for T, Si, dSj, Z in zip(Ts, Sinv, dS, Zs)]
                return dx, dS, dZ

            def step(dS, dZ):
                return min([max_step(S, D) for S, D in zip(Ss, dS)] + [max_step(Z, D) for Z, D in zip(Zs, dZ)])

            # predictor (sigma = 0), then the corrector with sigma = (mu_aff / mu)^3 and the second-order term
            dx_a, dS_a, dZ_a = direction([-Z for Z in Zs])
            a = min(1.0, step(dS_a, dZ_a))
            mu_a = sum(float(np.vdot(S + a * D, Z + a * E)) for S, D, Z, E in zip(Ss, dS_a, Zs, dZ_a)) / nu
            sigma = min(1.0, (mu_a / mu) ** 3)
            dx, dS, dZ = direction([sigma * mu * Si - Z - sym(Si @ D @ E)
                                    for Si, Z, D, E in zip(Sinv, Zs, dS_a, dZ_a)])
            # a full step where 5 % short of the boundary allows it: it removes the primal residual at once (at
            # 0.95 of a capped step the residual and mu shrank alike, and F(x) itself never passed near an
            # active constraint; measured on a 1 x 1 LMI)
            a = min(1.0, 0.95 * step(dS, dZ))
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):  # out of numerical precision
            return finish(it)
        x = x + a * dx
        Ss = [sym(S + a * D) for S, D in zip(Ss, dS)]
        Zs = [sym(Z + a * D) for Z, D in zip(Zs, dZ)]
    return finish(max_iter)


def min_norm_lmi(lmis: Callable[[NDArray], Sequence[NDArray]], objective: Callable[[NDArray], NDArray], n_vars: int,
                 *, margin: float, gap_tol: float = 1e-6, max_iter: int = 100, x0: NDArray | None = None,
                 ) -> SmallSDPResult:
    """min ||objective(h)||_2 (Frobenius for a matrix) subject to every matrix of ``lmis(h)`` <= -margin I.

    ``lmis`` and ``objective`` are numpy functions affine in ``h`` (length ``n_vars``); the matrices of
    ``lmis`` are symmetrised. :func:`_pd_solve` from ``x0`` (default 0; need not be feasible), stopped
    when the duality gap is below ``gap_tol`` x ||objective||^2 and the residuals are small, or after
    ``max_iter`` iterations (status "user_limit"). ``h`` is None only for status "error"; whether
    the LMIs hold at ``h`` is for the caller to check.
    """
    with one_blas_thread():
        return _min_norm_lmi(lmis, objective, n_vars, margin, gap_tol, max_iter, x0)


def _min_norm_lmi(lmis, objective, n_vars, margin, gap_tol, max_iter, x0) -> SmallSDPResult:
    t_start = time.perf_counter()
    lin = affine_lmi_blocks(lmis, n_vars)
    f0, F = affine_coefficients(objective, n_vars)
    x = np.zeros(n_vars) if x0 is None else np.asarray(x0, dtype=float).copy()
    # ||f0 + F h||^2 / w = 1/2 h' Q h + c' h + const, w its value at the start (so that it is about 1 there)
    r = f0 + F @ x
    # floored by F's size: an objective that is 0 at the start must not blow the scaling up
    w = 1.0 / max(float(r @ r), float(np.sum(F * F)) / max(n_vars, 1), 1e-300)
    blocks = [(-L0 - margin * np.eye(L0.shape[0]), -A, idx) for L0, A, idx in lin]
    # the optimum lies on the LMIs' boundary: 1e-3 of the margin may be spent on approaching it from outside
    h, status, its = _pd_solve(blocks, 2.0 * w * (F.T @ F), 2.0 * w * (F.T @ f0), w * float(f0 @ f0), x, max_iter,
                               gap_tol, 1e-9, slack=1e-3 * margin)
    return SmallSDPResult(h=h if status not in ("error", "infeasible") else None, status=status,
                          seconds=time.perf_counter() - t_start, iterations=its)


def min_linear_lmi(lmis: Callable[[NDArray], Sequence[NDArray]], c: NDArray | None, n_vars: int, *,
                   gap_tol: float = 1e-7, max_iter: int = 100, x0: NDArray | None = None,
                   slack: float = 0.0) -> SmallSDPResult:
    """min c'x subject to every matrix of ``lmis(x)`` negative definite (margins are the caller's: L + eps I).

    ``c=None``: a feasibility problem; it stops at the first iterate where every matrix passes a Cholesky
    test (status "optimal"). Otherwise :func:`_pd_solve` to a duality gap of ``gap_tol`` x |c'x| (floored
    at 1e-9); its statuses are documented there. ``slack``: a violation the answer may have (the caller
    built a larger margin into ``lmis``: pass a small fraction of it).
    ``h`` is None only for status "error"; the caller checks the LMIs at it.
    """
    t_start = time.perf_counter()
    with one_blas_thread():
        blocks = [(-L0, -A, idx) for L0, A, idx in affine_lmi_blocks(lmis, n_vars)]
        x = np.zeros(n_vars) if x0 is None else np.asarray(x0, dtype=float).copy()
        cc = np.zeros(n_vars) if c is None else np.asarray(c, dtype=float)
        h, status, its = _pd_solve(blocks, np.zeros((n_vars, n_vars)), cc, 0.0, x, max_iter, gap_tol, 1e-9,
                                   feasibility=c is None, slack=slack)
    return SmallSDPResult(h=h if status not in ("error", "infeasible") else None, status=status,
                          seconds=time.perf_counter() - t_start, iterations=its)


def min_norm_lmi_clarabel(lmis: Callable[[NDArray], Sequence[NDArray]], objective: Callable[[NDArray], NDArray],
                          n_vars: int, *, margin: float, gap_tol: float = 1e-8, feas_tol: float = 1e-8,
                          max_iter: int = 300, robust_kkt: bool = True) -> SmallSDPResult:
    """:func:`min_norm_lmi` by Clarabel through its standard form (a cross-check in the tests; ~30 ms per
    iteration at 100 variables and two 25 x 25 blocks, against ~5 ms for :func:`_pd_solve`, measured).

    ``robust_kkt``: chordal decomposition off, static regularisation 1e-6, the settings
    :class:`synthesis.lmi.SolverChoice` uses for the gridded problems. The status is Clarabel's.
    """
    import clarabel

    t0 = time.perf_counter()
    sizes = [L.shape[0] for L in lmis(np.zeros(n_vars))]
    L0, LF = affine_coefficients(lambda h: np.concatenate([L.ravel() for L in lmis(h)]), n_vars)
    b_parts, A_parts, at = [], [], 0
    for m in sizes:
        r, c, s = _svec_index(m)
        flat = at + r * m + c
        # s = b - A h = svec(-L(h) - margin I)
        b_parts.append(s * (-L0[flat] - margin * (r == c)))
        A_parts.append(s[:, None] * LF[flat])
        at += m * m
    f0, F = affine_coefficients(objective, n_vars)
    # min t subject to ||f0 + F h|| <= t (a second-order cone: s = [t; f0 + F h] = b - A [h; t]); not the
    # squared norm as a quadratic objective, whose P = F'F squares F's condition number (1e17 at a grid
    # point of the Wu et al. example, where N^-1 and M^-1 make the controller ill-conditioned in h)
    n_cols = n_vars + 1
    A = sp.vstack([sp.csc_matrix(np.hstack([a, np.zeros((a.shape[0], 1))])) for a in A_parts]
                  + [sp.csc_matrix(np.vstack([np.hstack([np.zeros(n_vars), [-1.0]]),
                                              np.hstack([-F, np.zeros((F.shape[0], 1))])]))]).tocsc()
    b = np.concatenate(b_parts + [np.concatenate([[0.0], f0])])
    q = np.zeros(n_cols)
    q[-1] = 1.0
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = gap_tol
    settings.tol_feas = feas_tol
    settings.max_iter = max_iter
    if robust_kkt:
        settings.chordal_decomposition_enable = False
        settings.static_regularization_constant = 1e-6
    solver = clarabel.DefaultSolver(sp.csc_matrix((n_cols, n_cols)), q, A, b,
                                    [clarabel.PSDTriangleConeT(m) for m in sizes] + [clarabel.SecondOrderConeT(1 + f0.size)],
                                    settings)
    sol = solver.solve()
    status = _STATUS.get(str(sol.status).split(".")[-1], "error")
    h = np.asarray(sol.x, dtype=float)[:n_vars] if sol.x is not None and len(sol.x) == n_cols else None
    if h is not None and not np.all(np.isfinite(h)):
        h = None
    return SmallSDPResult(h=h, status=status, seconds=time.perf_counter() - t0, iterations=int(sol.iterations))
