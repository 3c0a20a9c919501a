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

Infeasibility. When no iterate passes, the dual iterates are a candidate certificate of infeasibility,
checked here (:func:`certificate_radius`): Z_j >= 0 (negative eigenvalues cut off), sum_j <S0_j, Z_j>
< 0, and the adjoint sum_j <A_j[i], Z_j> small. Then for every x, sum_j <F_j(x), Z_j> = <S0, Z> +
x' A*(Z) < 0 while max_i |x_i| is below the radius 1/||A*(Z)||_1 (Z scaled to <S0, Z> = -1), so no
such x makes every F_j(x) positive semidefinite; the status is "infeasible" when that radius is at
least :data:`INFEASIBLE_RADIUS`. At 16 of the 21 fixed levels of the quadratic Wu et al. problem the
iterates' own candidates pass (radii 3e7 to 3e13). With the level a variable they do not (1e6: an
infeasible-start method's dual iterates grow along the ray only slowly, and a Phase I in the same
method stalled; measured), so a candidate that comes near enough is handed to CVXOPT's cone solver,
whose homogeneous embedding returns a ray, checked the same way (:func:`_infeasibility_verdict`).
Side by side on the shipped problems this method was faster than CVXOPT (``benchmarks.synthesis_bench
--dense-backends``), which is why it solves and CVXOPT only searches for certificates.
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
           "min_linear_lmi_cvxopt", "certificate_radius", "INFEASIBLE_RADIUS", "SmallSDPResult", "one_blas_thread"]

#: status "infeasible" needs a certificate that excludes every x with max_i |x_i| below this radius. The
#: variables of the package's problems are bounded well below it (R and S of the synthesis by beta_max = 1e6,
#: levels by 1e6 in the bisection); CVXOPT's certificates reached 9.5e7 on the level-free quadratic Wu et al.
#: problem and 3e8-4e9 at its fixed levels (measured, ``--dense-backends``)
INFEASIBLE_RADIUS = 1e7
#: CVXOPT's feasibility tolerance for the certificate search: at its default (1e-7) the level-free quadratic
#: Wu et al. certificate had a radius of about 1.5e7, at 1e-8 9.5e7 (measured)
_CERTIFICATE_FEASTOL = 1e-8
#: CVXOPT's iterations for it: the level-free quadratic Wu et al. certificate took 58, fixed levels 13-19
_CERTIFICATE_MAX_ITER = 80
#: the iterates' candidate certificate ratio up to which CVXOPT is asked for one (:func:`_infeasibility_verdict`)
_RAY_HINT = 1e-4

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
    status: str             # cvxpy-style name; "error" for a numerical stop, "infeasible" with a checked certificate
    seconds: float          # setup and solve
    iterations: int
    #: status "infeasible": no x with max_i |x_i| below this satisfies the LMIs (inf: a constant block fails);
    #: NaN for every other status
    certificate_radius: float = float("nan")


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

    Returns (x, status, iterations, ray); ``ray`` is (the smallest ||A*(Z)||_1 / -<S0, Z> of the dual iterates,
    inf if <S0, Z> stayed >= 0; those Z or None): a candidate certificate of infeasibility, its ratio the
    reciprocal of its radius (:func:`certificate_radius`; Z stays positive definite), small when the dual
    iterates move along a certificate. The statuses:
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
        return x, "infeasible", 0, (0.0, None)
    blocks = [b for b in blocks if len(b[2])]  # constant blocks: checked once, above
    if n == 0 or not blocks:
        return x, ("optimal" if n == 0 else "user_limit"), 0, (np.inf, None)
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
    ray = (np.inf, None)  # the smallest ||A*(Z)||_1 / -<S0, Z> of the iterates and their Z (see the Returns)

    def finish(it):
        if best is None:
            return x, "error", it, ray
        return best[0], ("optimal_inaccurate" if best[1] <= 1e3 * gap_tol else "user_limit"), it, ray

    Fx = F(x)
    scale = 1.0 + max(float(np.abs(S).max()) for S in Fx)
    Ss = []
    for S in Fx:
        lam = float(np.linalg.eigvalsh(S).min()) if np.all(np.isfinite(S)) else -np.inf
        if not np.isfinite(lam):
            return x, "error", 0, ray
        Ss.append(S + max(0.0, 0.1 * scale - lam) * np.eye(S.shape[0]) if lam < 0.1 * scale else S.copy())
    Zs = [np.eye(S.shape[0]) for S in Ss]
    obj_scale = 1.0 + float(np.abs(c).max()) + float(np.abs(Q).max())
    a = 1.0
    for it in range(1, max_iter + 1):
        try:
            Fx = F(x)
            r_p = [S - Fv for S, Fv in zip(Ss, Fx)]                   # S - F(x)
            adj_Z = Fadj(Zs)
            r_d = Q @ x + c - adj_Z
            dual = -sum(float(np.vdot(S0, Z)) for (S0, _, _), Z in zip(blocks, Zs))
            if dual > 0 and float(np.abs(adj_Z).sum()) / dual < ray[0]:  # Z > 0 throughout: a candidate certificate
                ray = (float(np.abs(adj_Z).sum()) / dual, Zs)
            mu = sum(float(np.vdot(S, Z)) for S, Z in zip(Ss, Zs)) / nu
            p_inf = max(float(np.abs(r).max()) for r in r_p) / scale
            d_inf = float(np.abs(r_d).max()) / obj_scale
            # F(x) itself must pass, not only the slack S: a relative residual of 1e-9 of entries of 1e4 left the
            # reconstruction's LMI 6e-6 short of its margin (measured)
            feasible = all(_positive_definite(Fv + slack * np.eye(Fv.shape[0]) if slack else Fv) for Fv in Fx)
            if feasible:
                if feasibility:
                    return x, "optimal", it, ray
                gap = nu * mu / max(1e-9, abs(objective(x)))
                # the dual residual grows again near the end of ill-conditioned problems (2e-5 measured); it only
                # loosens the gap as a bound, the constraints are what the Cholesky test checked
                best = (x, gap if d_inf <= 1e-4 else np.inf)
                if p_inf <= feas_tol and d_inf <= 1e-4 and gap <= gap_tol:
                    return x, "optimal", it, ray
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


def _used_blocks(blocks, n: int) -> list:
    """The blocks as (S0, A, idx), the constant ones left out."""
    full = [b if len(b) == 3 else (b[0], b[1], np.arange(n)) for b in blocks]
    return [b for b in full if len(b[2])]


def _adjoint(blocks, Zs, n: int) -> NDArray:
    """A*(Z)_i = sum_j <A_j[i], Z_j>."""
    out = np.zeros(n)
    for (_, A, idx), Z in zip(blocks, Zs):
        out[idx] += A.reshape(len(idx), -1) @ Z.ravel()
    return out


def certificate_radius(blocks, Zs: Sequence[NDArray], n_vars: int) -> float:
    """How far a candidate dual ray ``Zs`` proves S0_j + sum_i x_i A_j[i] >= 0 (every j) impossible.

    ``blocks``: (S0, A, idx) as :func:`_pd_solve` takes them (constant blocks left out), ``Zs`` one
    symmetric matrix per block. Each Z_j is made positive semidefinite (its negative eigenvalues set to
    0) and the pair scaled to sum_j <S0_j, Z_j> = -1; with r = A*(Z), any x with every block positive
    semidefinite has 0 <= -1 + x'r <= -1 + max_i |x_i| ||r||_1. Returns 1 / ||r||_1 (inf if r = 0): no
    x with max_i |x_i| below it satisfies the LMIs; 0 when <S0, Z> >= 0 (no certificate).
    """
    Zc = []
    for Z in Zs:
        w, V = np.linalg.eigh((Z + Z.T) / 2)
        Zc.append((V * np.maximum(w, 0.0)) @ V.T)
    s = sum(float(np.vdot(S0, Z)) for (S0, _, _), Z in zip(blocks, Zc))
    if not (np.isfinite(s) and s < 0):
        return 0.0
    r1 = float(np.abs(_adjoint(blocks, Zc, n_vars)).sum()) / -s
    return np.inf if r1 == 0.0 else 1.0 / r1


def _cvxopt_solve(blocks, Q, c, n: int, *, gap_tol: float, feas_tol: float, max_iter: int):
    """min 1/2 x'Qx + c'x subject to S0_j + sum_i x_i A_j[i] >= 0 by CVXOPT (conelp, or coneqp when Q != 0).

    Returns (x or None, CVXOPT's status, iterations, Z per block or None, the blocks used). Variables that no
    block holds are fixed at 0 (CVXOPT needs [G] of full column rank; their cost makes the problem
    unbounded, which the caller's status says).
    """
    import cvxopt
    from cvxopt import solvers

    blocks = _used_blocks(blocks, n)
    used = np.unique(np.concatenate([idx for _, _, idx in blocks])) if blocks else np.zeros(0, dtype=int)
    col = np.full(n, -1)
    col[used] = np.arange(used.size)
    rows = sum(S0.shape[0] ** 2 for S0, _, _ in blocks)
    G, h, at = np.zeros((rows, used.size)), np.zeros(rows), 0
    for S0, A, idx in blocks:
        m = S0.shape[0]
        # s = h - G x = F(x); a symmetric matrix in column-major order is its row-major ravel
        G[at:at + m * m, col[idx]] = -A.reshape(len(idx), m * m).T
        h[at:at + m * m] = S0.ravel()
        at += m * m
    dims = {"l": 0, "q": [], "s": [S0.shape[0] for S0, _, _ in blocks]}
    opts = {"show_progress": False, "maxiters": int(max_iter), "abstol": 1e-12, "reltol": float(gap_tol),
            "feastol": float(feas_tol)}
    cu = cvxopt.matrix(np.asarray(c, dtype=float)[used])
    if Q is not None and np.any(Q):
        sol = solvers.coneqp(cvxopt.matrix(np.asarray(Q, dtype=float)[np.ix_(used, used)]), cu, cvxopt.matrix(G),
                             cvxopt.matrix(h), dims, options=opts)
    else:
        sol = solvers.conelp(cu, cvxopt.matrix(G), cvxopt.matrix(h), dims, options=opts)
    x = None
    if sol["x"] is not None:
        x = np.zeros(n)
        x[used] = np.asarray(sol["x"]).ravel()
    Zs = None
    if sol["z"] is not None:
        z, Zs, at = np.asarray(sol["z"]).ravel(), [], 0
        for S0, _, _ in blocks:
            m = S0.shape[0]
            Z = z[at:at + m * m].reshape(m, m)  # column-major lower triangle: the upper one of this view
            Zs.append(np.triu(Z) + np.triu(Z, 1).T)
            at += m * m
    return x, sol["status"], int(sol["iterations"]), Zs, blocks


def _infeasibility_verdict(blocks, n: int, status: str, c: NDArray, ray: tuple = (0.0, None)) -> tuple[str, float]:
    """(status, certificate radius): "error" becomes "infeasible" when a certificate passes
    :func:`certificate_radius` at :data:`INFEASIBLE_RADIUS`; any other status is returned as it is (the
    radius inf for "infeasible", a constant block that fails, else NaN).

    First the candidate of the iterates (``ray`` from :func:`_pd_solve`): at the fixed levels of the
    quadratic Wu et al. problem it reached ratios of 3.5e-14 to 1.5e-5, radii up to 3e13, and it costs
    nothing. If it falls short but its ratio is at most :data:`_RAY_HINT`, CVXOPT searches (with the
    problem's linear cost ``c``, as the level-free problem needs: without it CVXOPT ran out of its
    iterations there, with it it returned a ray in 58; with no cost when the linear part alone is
    unbounded, a quadratic objective left out). Measured ratios: 1.2e-6 on the level-free quadratic Wu
    et al. problem; 0.16 to inf on the feasible Wu et al. solves; on failed analysis solves where CVXOPT
    found certificates 1.3e-8 to 5.5e-4, and where it found none (100 iterations, ~4.7 s each) 6.6e-5
    to 1.5, so the hint keeps most of that cost off solves that would end in "error" anyway.
    """
    if status != "error":
        return status, (np.inf if status == "infeasible" else float("nan"))
    ratio, Zs = ray
    if Zs is not None:
        radius = certificate_radius(_used_blocks(blocks, n), Zs, n)
        if radius >= INFEASIBLE_RADIUS:
            return "infeasible", radius
    if not ratio <= _RAY_HINT:
        return status, float("nan")
    costs = [np.asarray(c, dtype=float), np.zeros(n)] if np.any(c) else [np.zeros(n)]
    for cost in costs:
        try:
            _, st, _, Zc, used = _cvxopt_solve(blocks, None, cost, n, gap_tol=1e-7, feas_tol=_CERTIFICATE_FEASTOL,
                                               max_iter=_CERTIFICATE_MAX_ITER)
        except (ValueError, ArithmeticError):  # CVXOPT's rank test or a singular KKT system: no verdict
            break
        if st == "primal infeasible" and Zc is not None:
            radius = certificate_radius(used, Zc, n)
            if radius >= INFEASIBLE_RADIUS:
                return "infeasible", radius
        if st != "dual infeasible":  # the cost-free search only for a linear part that is unbounded alone
            break
    return status, float("nan")


def min_norm_lmi(lmis: Callable[[NDArray], Sequence[NDArray]], objective: Callable[[NDArray], NDArray], n_vars: int,
                 *, margin: float, gap_tol: float = 1e-6, max_iter: int = 100, x0: NDArray | None = None,
                 ) -> SmallSDPResult:
    """min ||objective(h)||_2 (Frobenius for a matrix) subject to every matrix of ``lmis(h)`` <= -margin I.

    ``lmis`` and ``objective`` are numpy functions affine in ``h`` (length ``n_vars``); the matrices of
    ``lmis`` are symmetrised. :func:`_pd_solve` from ``x0`` (default 0; need not be feasible), stopped
    when the duality gap is below ``gap_tol`` x ||objective||^2 and the residuals are small, or after
    ``max_iter`` iterations (status "user_limit"). ``h`` is None only for statuses "error" and "infeasible"
    (a checked certificate, as :func:`min_linear_lmi`); whether the LMIs hold at ``h`` is for the caller to check.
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
    h, status, its, ray = _pd_solve(blocks, 2.0 * w * (F.T @ F), 2.0 * w * (F.T @ f0), w * float(f0 @ f0), x,
                                    max_iter, gap_tol, 1e-9, slack=1e-3 * margin)
    status, radius = _infeasibility_verdict(blocks, n_vars, status, F.T @ f0, ray)
    return SmallSDPResult(h=h if status not in ("error", "infeasible") else None, status=status,
                          seconds=time.perf_counter() - t_start, iterations=its, certificate_radius=radius)


def min_linear_lmi(lmis: Callable[[NDArray], Sequence[NDArray]], c: NDArray | None, n_vars: int, *,
                   gap_tol: float = 1e-7, max_iter: int = 100, x0: NDArray | None = None,
                   slack: float = 0.0) -> SmallSDPResult:
    """min c'x subject to every matrix of ``lmis(x)`` negative definite (margins are the caller's: L + eps I).

    ``c=None``: a feasibility problem; it stops at the first iterate where every matrix passes a Cholesky
    test (status "optimal"). Otherwise :func:`_pd_solve` to a duality gap of ``gap_tol`` x |c'x| (floored
    at 1e-9); its statuses are documented there, and "error" (no iterate passed) becomes "infeasible" when a
    certificate of infeasibility is found and checked (module docstring; ``certificate_radius`` of the result).
    ``slack``: a violation the answer may have (the caller built a larger margin into ``lmis``: pass a small
    fraction of it). ``h`` is None only for statuses "error" and "infeasible"; the caller checks the LMIs at it.
    """
    t_start = time.perf_counter()
    with one_blas_thread():
        blocks = [(-L0, -A, idx) for L0, A, idx in affine_lmi_blocks(lmis, n_vars)]
        x = np.zeros(n_vars) if x0 is None else np.asarray(x0, dtype=float).copy()
        cc = np.zeros(n_vars) if c is None else np.asarray(c, dtype=float)
        h, status, its, ray = _pd_solve(blocks, np.zeros((n_vars, n_vars)), cc, 0.0, x, max_iter, gap_tol, 1e-9,
                                        feasibility=c is None, slack=slack)
        status, radius = _infeasibility_verdict(blocks, n_vars, status, cc, ray)
    return SmallSDPResult(h=h if status not in ("error", "infeasible") else None, status=status,
                          seconds=time.perf_counter() - t_start, iterations=its, certificate_radius=radius)


#: CVXOPT's status -> the names of :func:`_pd_solve`
_CVXOPT_STATUS = {"optimal": "optimal", "primal infeasible": "infeasible", "dual infeasible": "unbounded",
                  "unknown": "user_limit"}


def min_linear_lmi_cvxopt(lmis: Callable[[NDArray], Sequence[NDArray]], c: NDArray | None, n_vars: int, *,
                          gap_tol: float = 1e-7, feas_tol: float = 1e-8, max_iter: int = 100) -> SmallSDPResult:
    """:func:`min_linear_lmi` by CVXOPT's cone solver (the tests' and the benchmark's cross-check).

    Statuses: CVXOPT's, renamed ("optimal", "infeasible", "unbounded", "user_limit" for its "unknown");
    "infeasible" only when its dual ray also passes :func:`certificate_radius` at :data:`INFEASIBLE_RADIUS`
    (else "infeasible_inaccurate"). ``h`` is CVXOPT's x; whether the LMIs hold there is the caller's check.
    """
    t_start = time.perf_counter()
    with one_blas_thread():
        blocks = [(-L0, -A, idx) for L0, A, idx in affine_lmi_blocks(lmis, n_vars)]
        if not all(_positive_definite(S0) for S0, _, idx in blocks if len(idx) == 0):
            return SmallSDPResult(None, "infeasible", time.perf_counter() - t_start, 0, np.inf)
        cc = np.zeros(n_vars) if c is None else np.asarray(c, dtype=float)
        x, st, its, Zs, used = _cvxopt_solve(blocks, None, cc, n_vars, gap_tol=gap_tol, feas_tol=feas_tol,
                                             max_iter=max_iter)
        status, radius = _CVXOPT_STATUS.get(st, "error"), float("nan")
        if status == "infeasible":
            radius = certificate_radius(used, Zs, n_vars)
            status = "infeasible" if radius >= INFEASIBLE_RADIUS else "infeasible_inaccurate"
    return SmallSDPResult(h=x if status in ("optimal", "user_limit") else None, status=status,
                          seconds=time.perf_counter() - t_start, iterations=its, certificate_radius=radius)


def min_norm_lmi_clarabel(lmis: Callable[[NDArray], Sequence[NDArray]], objective: Callable[[NDArray], NDArray],
                          n_vars: int, *, margin: float, gap_tol: float = 1e-8, feas_tol: float = 1e-8,
                          max_iter: int = 300, robust_kkt: bool = True) -> SmallSDPResult:
    """:func:`min_norm_lmi` by Clarabel through its standard form (a cross-check in the tests; ~30 ms per
    iteration at 100 variables and two 25 x 25 blocks, against ~5 ms for :func:`_pd_solve`, measured).

    ``robust_kkt``: chordal decomposition off, static regularisation 1e-6, the settings
    :class:`synthesis.lpv.core.SolverChoice` uses for the gridded problems. The status is Clarabel's.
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
