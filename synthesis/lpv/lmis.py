"""The gridded, rate-bounded LMIs of LPV synthesis and analysis (cvxpy), for any plant on a grid.

Synthesis (projection form; Wu, Yang, Packard & Becker, IJRNC 6, 1996; Apkarian & Adams, IEEE
TCST 6, 1998). Find R(rho) = sum_k r_k(rho) R_k and S(rho) = sum_k s_k(rho) S_k such that at every
grid point rho_i and every extreme rate nu of d rho/dt:

    N_R' [A R + R A' - nu dR/drho, R C1', B1; C1 R, -g I, D11; B1', D11', -g I] N_R < 0
    N_S' [A' S + S A + nu dS/drho, S B1, C1'; B1' S, -g I, D11'; C1, D11, -g I] N_S < 0
    [R, alpha I; alpha I, S] >= 0,   R, S <= beta I

(N_R, N_S: bases of the null spaces of [B2', D12'] and [C2, D21], ``synthesis.lpv.core``). The LMIs
are affine in nu, so the two rate bounds cover every rate in between; they are imposed on the
grid only (a gridded condition, as in LPVTools). For p parameters nu dR/drho is sum_j nu_j dR/drho_j,
imposed at the vertices nu of the rate box (:class:`Basis`). A basis with zero derivatives makes a matrix
constant; both constant is the quadratic (arbitrary-rate) problem. The LMIs are linear in g too,
so g is either minimised (one solve) or fixed (feasibility, for bisection and back-off).

Controller (:func:`reconstruct`): for fixed R, S, one constant M and N(rho) = (I - S R) M'^-1, the
change of variables of Scherer, Gahinet & Chilali (1997) at every grid point, with the rate terms
of the closed-loop Lyapunov matrix: Pi_1' dP/dt Pi_1 = [[-dR/dt, -dR/dt S], [-S dR/dt, dS/dt]].
The controller is rate independent when R is constant; otherwise A_K(rho, nu) = A_K0 + nu A_K1.

Analysis (:func:`analysis_lmi`): the bounded real lemma with P(rho) = sum_k p_k(rho) P_k,

    [dP/dt + A' P + P A, P B, C'; B' P, -g I, D'; C, D, -g I] < 0,   P > 0

at every grid point and extreme rate, g minimised: an upper bound of the induced L2 gain for
parameter trajectories on the grid's range with the rate bounds (gridded).

Every solution is re-checked with numpy eigenvalues at the returned values; nothing the solver
reports is trusted on its own.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray
import scipy.linalg

from synthesis.lpv.small_sdp import min_linear_lmi, min_norm_lmi
from synthesis.lpv.core import (_ACCEPTED, DENSE, RECONSTRUCTION_GAP_TOL, SolverChoice, Vertex, _brl, _closed_loop_lyapunov,
                                 _controller_from_hats, _embed, _hats_from_vector, _null_bases, _sgc_lmi, _sgc_shapes, _sym)

__all__ = ["Basis", "GridLMISolution", "solve_synthesis_lmi", "synthesis_residual", "reconstruct", "reconstruct_explicit",
           "GridController", "analysis_lmi", "analysis_residual", "AnalysisSolution"]


@dataclass(frozen=True)
class Basis:
    """Basis functions of one Lyapunov matrix on the grid: ``values`` (N, k) and ``derivs`` (N, k) for one
    parameter, (N, k, p) for p (``derivs[i, k, j]`` = d basis_k / d rho_j at point i).

    Rates: a number for one parameter, a (p,) vertex of the rate box for several; the rate term of X(rho)
    at point i is :meth:`rate_at` with ``nu``: sum_k (derivs[i, k, :] @ nu) X_k (for one parameter
    nu sum_k derivs[i, k] X_k, as it always was).
    """

    values: NDArray[np.float64]
    derivs: NDArray[np.float64]

    @property
    def k(self) -> int:
        return self.values.shape[1]

    @property
    def constant(self) -> bool:
        return not np.any(self.derivs)

    @property
    def n_params(self) -> int:
        return 1 if self.derivs.ndim == 2 else self.derivs.shape[2]

    @classmethod
    def constant_on(cls, n_points: int, n_params: int = 1) -> "Basis":
        return cls(np.ones((n_points, 1)), np.zeros((n_points, 1) + ((n_params,) if n_params > 1 else ())))

    def take(self, points: Sequence[int]) -> "Basis":
        """The basis at the grid points ``points`` only."""
        idx = np.asarray(points, dtype=int)
        return Basis(self.values[idx], self.derivs[idx])

    def at(self, mats: Sequence, i: int):
        """sum_k values[i, k] mats[k] (numpy arrays or cvxpy expressions)."""
        return _combination(mats, self.values[i], skip_zeros=False)

    def rate_at(self, mats: Sequence, i: int, nu=None):
        """d/d rho of :meth:`at`: sum_k derivs[i, k] mats[k] (multiply by d rho/dt for the time derivative);
        for p > 1 parameters the list of the p partial derivatives. With ``nu``, the rate term itself:
        nu times that (one parameter), sum_k (derivs[i, k, :] @ nu) mats[k] (several)."""
        if self.derivs.ndim == 2:
            d = _combination(mats, self.derivs[i])
            return d if nu is None else nu * d
        if nu is None:
            return [_combination(mats, self.derivs[i, :, j]) for j in range(self.derivs.shape[2])]
        return _combination(mats, self.derivs[i] @ np.asarray(nu, dtype=float))

    def rates_at(self, i: int, rates: Sequence) -> tuple:
        """The rates of ``rates`` whose rate terms at point i differ: (0.0,) where every derivative is 0;
        for p > 1 one vertex per distinct derivs[i] @ nu (a parameter the basis does not depend on at
        point i adds no LMIs)."""
        if not np.any(self.derivs[i]):
            return (0.0,)
        if self.derivs.ndim == 2:
            return tuple(rates)
        out, seen = [], set()
        for nu in rates:
            key = tuple((self.derivs[i] @ (np.zeros(self.derivs.shape[2]) + np.asarray(nu, dtype=float))).tolist())
            if key not in seen:
                seen.add(key)
                out.append(nu)
        return tuple(out)


def _combination(mats: Sequence, w: NDArray, skip_zeros: bool = True):
    """sum_k w[k] mats[k]; with ``skip_zeros=False`` every term after the first is kept, so that S0 + 0 S1 is
    the expression the beam's problems were built with before this module (the same cvxpy problem)."""
    if skip_zeros:
        terms = [float(c) * M for c, M in zip(w, mats) if c != 0.0]
        if not terms:
            return np.zeros(mats[0].shape)
    else:
        terms = [mats[0] if w[0] == 1.0 else float(w[0]) * mats[0]] + [float(c) * M for c, M in zip(w[1:], mats[1:])]
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def _is_zero(M) -> bool:
    if isinstance(M, list):  # the partial derivatives of p > 1 parameters
        return all(_is_zero(m) for m in M)
    return isinstance(M, np.ndarray) and not np.any(M)


def _nonzero(nu) -> bool:
    """A rate (a number, or a (p,) vertex) that is not 0."""
    return bool(np.any(nu))


def _times(nu, d):
    """The rate term nu d/drho: ``nu * d`` for one parameter, sum_j nu_j d[j] for a list of p partial derivatives."""
    if isinstance(d, list):
        return _combination(d, np.zeros(len(d)) + np.asarray(nu, dtype=float))
    return nu * d


def _rate_matrix(f, d, shape) -> NDArray:
    """f(dX/drho) (one parameter), or f(dX/drho_j) stacked on a last axis (several); 0 where d is 0."""
    if isinstance(d, list):
        return np.stack([f(dj) if not _is_zero(dj) else np.zeros(shape) for dj in d], axis=-1)
    return f(d) if not _is_zero(d) else np.zeros(shape)


class _Projected:
    """The projected R- and S-LMI of one grid point, with the null-space bases computed once."""

    def __init__(self, v: Vertex):
        self.v = v
        self.N_R, self.N_S = _null_bases(v)
        m1, p1 = v.B1.shape[1], v.C1.shape[0]
        self.T_R = scipy.linalg.block_diag(self.N_R, np.eye(m1))
        self.T_S = scipy.linalg.block_diag(self.N_S, np.eye(p1))

    def r_block(self, R, R_dot, gamma, lib):
        v = self.v
        m1, p1 = v.B1.shape[1], v.C1.shape[0]
        bmat = cp.bmat if lib is cp else np.block
        lyap = v.A @ R + R @ v.A.T if _is_zero(R_dot) else v.A @ R + R @ v.A.T - R_dot
        M = bmat([[lyap, R @ v.C1.T, v.B1],
                  [v.C1 @ R, -gamma * np.eye(p1), v.D11],
                  [v.B1.T, v.D11.T, -gamma * np.eye(m1)]])
        return self.T_R.T @ M @ self.T_R

    def s_block(self, S, S_dot, gamma, lib):
        v = self.v
        m1, p1 = v.B1.shape[1], v.C1.shape[0]
        bmat = cp.bmat if lib is cp else np.block
        lyap = v.A.T @ S + S @ v.A if _is_zero(S_dot) else v.A.T @ S + S @ v.A + S_dot
        M = bmat([[lyap, S @ v.B1, v.C1.T],
                  [v.B1.T @ S, -gamma * np.eye(m1), v.D11.T],
                  [v.C1, v.D11, -gamma * np.eye(p1)]])
        return self.T_S.T @ M @ self.T_S


def _synthesis_blocks(proj: Sequence[_Projected], R_k, S_k, bR: Basis, bS: Basis, rates: Sequence[float], gamma,
                      lib, r_points: Sequence[int] | None = None) -> list:
    """Every projected LMI matrix: per grid point, one per distinct rate term (a constant matrix needs one).

    ``r_points``: the grid points of the R-LMIs when R is constant (all by default); a plant affine in
    rho needs them at the two ends only (the LMI is then affine in rho), as the beam's problem.
    """
    out = []
    if r_points is not None and bR.constant:  # R-LMIs at the given points, then the S-LMIs everywhere
        R = bR.at(R_k, 0)
        out += [proj[i].r_block(R, np.zeros(R.shape), gamma, lib) for i in r_points]
        for i, pj in enumerate(proj):
            out += [pj.s_block(bS.at(S_k, i), bS.rate_at(S_k, i, nu) if _nonzero(nu) else np.zeros(pj.v.A.shape),
                               gamma, lib) for nu in bS.rates_at(i, rates)]
        return out
    for i, pj in enumerate(proj):
        R, S = bR.at(R_k, i), bS.at(S_k, i)
        # which rate terms exist follows from the basis, not from the values (the dense solver reads the
        # blocks off at x = 0, where every value is zero); for p > 1 parameters one per distinct rate term
        r_rates, s_rates = bR.rates_at(i, rates), bS.rates_at(i, rates)
        out += [pj.r_block(R, bR.rate_at(R_k, i, nu) if _nonzero(nu) else np.zeros(R.shape), gamma, lib)
                for nu in r_rates]
        out += [pj.s_block(S, bS.rate_at(S_k, i, nu) if _nonzero(nu) else np.zeros(S.shape), gamma, lib)
                for nu in s_rates]
    return out


def _coupling_points(bR: Basis, bS: Basis, points: Sequence[int] | None = None) -> Sequence[int]:
    """Grid points at which [R, alpha I; alpha I, S] >= 0 is imposed: one when both are constant, else
    ``points`` (e.g. the two ends when the bases are affine in rho) or every grid point."""
    if bR.constant and bS.constant:
        return range(1)
    return range(len(bR.values)) if points is None else points


@dataclass(frozen=True)
class GridLMISolution:
    """Outcome of :func:`solve_synthesis_lmi`: R_k, S_k (None unless accepted), the level, status and check."""

    status: str
    gamma: float
    R: tuple | None
    S: tuple | None
    seconds: float
    residual: float  # largest eigenvalue of all LMIs at the returned values (< 0 when accepted); NaN without values
    coupling_margin: float = float("nan")  # smallest eigenvalue of [R, alpha I; alpha I, S] over the grid
    alpha: float = 1.0  # the alpha of that coupling
    build_seconds: float = 0.0
    #: status "infeasible" (dense solver): the checked certificate excludes every solution whose entries (the
    #: level included when it is a variable) are below this in magnitude; NaN otherwise
    certificate_radius: float = float("nan")

    @property
    def feasible(self) -> bool:
        return self.R is not None

    @property
    def infeasible(self) -> bool:
        """The solver proved the LMIs infeasible (a certificate of infeasibility), not merely unsolved."""
        return self.status == "infeasible"

    def R_at(self, bR: Basis, i: int) -> NDArray:
        return bR.at(self.R, i)

    def S_at(self, bS: Basis, i: int) -> NDArray:
        return bS.at(self.S, i)


def synthesis_residual(parts: Sequence[Vertex], bR: Basis, bS: Basis, rates, gamma: float, R_k, S_k,
                       alpha: float = 1.0, proj=None, r_points=None, coupling_points=None) -> tuple[float, float]:
    """(largest eigenvalue of the projected LMIs, smallest eigenvalue of the coupling) at given values."""
    proj = proj or [_Projected(v) for v in parts]
    worst = max(float(np.linalg.eigvalsh((L + L.T) / 2).max())
                for L in _synthesis_blocks(proj, R_k, S_k, bR, bS, rates, gamma, np, r_points))
    n = parts[0].n
    I = np.eye(n)
    coupling = min(float(np.linalg.eigvalsh(np.block([[bR.at(R_k, i), alpha * I], [alpha * I, bS.at(S_k, i)]])).min())
                   for i in _coupling_points(bR, bS, coupling_points))
    return worst, coupling


def solve_synthesis_lmi(parts: Sequence[Vertex], bR: Basis, bS: Basis, rates: Sequence[float],
                        gamma: float | None, *, alpha: float = 1.0, beta_max: float = 1e6,
                        maximize_coupling: bool = False, solver: SolverChoice = SolverChoice(),
                        r_points: Sequence[int] | None = None,
                        coupling_points: Sequence[int] | None = None) -> GridLMISolution:
    """The synthesis LMIs of the module docstring at level ``gamma`` (feasibility), or with ``gamma=None``
    the smallest level (g a variable, minimised in the same solve).

    ``maximize_coupling``: at a fixed ``gamma``, maximise t in [R, alpha I; alpha I, S] >= t I
    instead of a plain feasibility problem (LPVTools' back-off stage, ``MaxFeas``): I - S R then
    stays far from singular for the controller reconstruction. (Maximising alpha itself ended in a
    Clarabel numerical error on the Wu et al. example at every back-off, measured.) A solution is accepted only if every LMI holds at
    the returned values with margin ``solver.eps / 10``; with g minimised, the accepted level is
    the returned one (a solver's inaccurate optimum that fails the check is rejected).
    ``r_points``, ``coupling_points``: see :func:`_synthesis_blocks` and :func:`_coupling_points`.
    """
    if solver.name == DENSE:
        return _solve_synthesis_lmi_dense(parts, bR, bS, rates, gamma, alpha, beta_max, maximize_coupling, solver,
                                          r_points, coupling_points)
    t_build = time.perf_counter()
    n = parts[0].n
    proj = [_Projected(v) for v in parts]
    R_k = [cp.Variable((n, n), symmetric=True) for _ in range(bR.k)]
    S_k = [cp.Variable((n, n), symmetric=True) for _ in range(bS.k)]
    g = cp.Variable(nonneg=True) if gamma is None else float(gamma)
    cons = [_sym(L) << -solver.eps * np.eye(L.shape[0])
            for L in _synthesis_blocks(proj, R_k, S_k, bR, bS, rates, g, cp, r_points)]
    I = np.eye(n)
    t = cp.Variable() if maximize_coupling else None
    cpts = list(_coupling_points(bR, bS, coupling_points))
    for i in cpts:
        R, S = bR.at(R_k, i), bS.at(S_k, i)
        cons.append(cp.bmat([[R, alpha * I], [alpha * I, S]]) >> (t * np.eye(2 * n) if t is not None else 0))
        if not (bS.constant and i != cpts[0]):
            cons.append(S << beta_max * I)
    cons += [bR.at(R_k, i) << beta_max * I for i in (cpts[:1] if bR.constant else cpts)]
    if t is not None:
        objective = cp.Maximize(t)
    elif gamma is None:
        objective = cp.Minimize(g)
    else:
        objective = cp.Minimize(0)
    problem = cp.Problem(objective, cons)
    build = time.perf_counter() - t_build
    t0 = time.perf_counter()
    status = solver.solve(problem)
    dt = time.perf_counter() - t0
    g_val = float(gamma) if gamma is not None else (float(g.value) if g.value is not None else float("nan"))
    if status not in _ACCEPTED or R_k[0].value is None or not np.isfinite(g_val):
        return GridLMISolution(status, g_val, None, None, dt, float("nan"), build_seconds=build)
    Rv = tuple((X.value + X.value.T) / 2 for X in R_k)
    Sv = tuple((X.value + X.value.T) / 2 for X in S_k)
    res, coup = synthesis_residual(parts, bR, bS, rates, g_val, Rv, Sv, alpha, proj, r_points, coupling_points)
    if res < -solver.eps / 10 and coup >= 0:
        return GridLMISolution(status, g_val, Rv, Sv, dt, res, coup, alpha, build_seconds=build)
    return GridLMISolution(f"{status}_rejected", g_val, None, None, dt, res, coup, alpha, build_seconds=build)


def _triu_unpacker(n: int, counts: int):
    """(entries per matrix, unpack): ``unpack(x)`` -> ``counts`` symmetric n x n matrices from the upper
    triangles at the front of ``x`` (the dense problems' variables)."""
    iu = np.triu_indices(n)
    ns = len(iu[0])

    def unpack(x):
        out = []
        for k in range(counts):
            M = np.zeros((n, n))
            M[iu] = x[k * ns:(k + 1) * ns]
            out.append(M + M.T - np.diag(np.diag(M)))
        return out

    return ns, unpack


def _unit(n_vars: int, i: int, sign: float = 1.0) -> NDArray:
    c = np.zeros(n_vars)
    c[i] = sign
    return c


def _solve_synthesis_lmi_dense(parts, bR: Basis, bS: Basis, rates, gamma, alpha, beta_max, maximize_coupling,
                               solver: SolverChoice, r_points, coupling_points) -> GridLMISolution:
    """:func:`solve_synthesis_lmi` by :func:`synthesis.lpv.small_sdp.min_linear_lmi` (``solver.name == "dense"``).

    The same LMIs, from the same numpy block functions the residual check uses: the variables are the
    upper triangles of R_k and S_k, then g (when minimised) and t (when the coupling is maximised).
    On the Wu et al. example the minimising solve took 1.8 s and reached g = 0.90526 (LMIs holding
    with margin 1.0002e-6), where Clarabel through cvxpy took 4.3 s for 0.91420 ("AlmostSolved");
    measured.
    """
    t_build = time.perf_counter()
    n = parts[0].n
    proj = [_Projected(v) for v in parts]
    kR, kS = bR.k, bS.k
    ns, mats = _triu_unpacker(n, kR + kS)
    i_g = (kR + kS) * ns
    n_vars = i_g + (gamma is None) + bool(maximize_coupling)
    i_t = n_vars - 1 if maximize_coupling else None
    I = np.eye(n)
    cpts = list(_coupling_points(bR, bS, coupling_points))
    eps = solver.eps
    slack = 1e-3 * eps  # what the dense solver may violate by (an optimum on the boundary, approached from outside)

    def unpack(x):
        RS = mats(x)
        return RS[:kR], RS[kR:], (float(x[i_g]) if gamma is None else float(gamma))

    def lmis(x):  # every matrix must be negative definite
        R_k, S_k, g = unpack(x)
        out = [_sym_np(L) + eps * np.eye(L.shape[0]) for L in _synthesis_blocks(proj, R_k, S_k, bR, bS, rates, g, np,
                                                                                   r_points)]
        t = float(x[i_t]) if i_t is not None else 0.0
        # the non-strict constraints get the solver's slack as their margin (it may spend that much)
        for i in cpts:
            R, S = bR.at(R_k, i), bS.at(S_k, i)
            out.append((t + slack) * np.eye(2 * n) - np.block([[R, alpha * I], [alpha * I, S]]))
            if not (bS.constant and i != cpts[0]):
                out.append(S - (beta_max - slack) * I)
        out += [bR.at(R_k, i) - (beta_max - slack) * I for i in (cpts[:1] if bR.constant else cpts)]
        return out + ([np.array([[slack - g]])] if gamma is None else [])

    c = _unit(n_vars, i_g) if gamma is None else _unit(n_vars, i_t, -1.0) if i_t is not None else None
    build = time.perf_counter() - t_build
    # the coupling margin is a preference (a duality gap of 1e-3 of it); the level itself to 1e-7
    out = min_linear_lmi(lmis, c, n_vars, gap_tol=RECONSTRUCTION_GAP_TOL if i_t is not None else 1e-7, slack=slack)
    dt = out.seconds
    if out.h is None or out.status not in _ACCEPTED:  # as the cvxpy branches: a solution the solver accepts
        return GridLMISolution(out.status, float(gamma) if gamma is not None else float("nan"), None, None, dt,
                               float("nan"), build_seconds=build, certificate_radius=out.certificate_radius)
    R_k, S_k, g_val = unpack(out.h)
    Rv, Sv = tuple(R_k), tuple(S_k)
    res, coup = synthesis_residual(parts, bR, bS, rates, g_val, Rv, Sv, alpha, proj, r_points, coupling_points)
    if res < -eps / 10 and coup >= 0:
        return GridLMISolution(out.status, g_val, Rv, Sv, dt, res, coup, alpha, build_seconds=build)
    return GridLMISolution(f"{out.status}_rejected", g_val, None, None, dt, res, coup, alpha, build_seconds=build)


# --- controller ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class GridController:
    """The controller at the grid points: ``A_K[i] + nu A_K_rate[i]``, ``B_K[i]``, ``C_K[i]``, ``D_K[i]``.

    ``A_K_rate`` is zero when R is constant (a rate-independent controller). ``residuals[i]`` is the
    largest eigenvalue of the closed-loop rate-bounded BRL at grid point i over both rates (< 0: holds).
    """

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    C: NDArray[np.float64]
    D: NDArray[np.float64]
    A_rate: NDArray[np.float64]
    residuals: tuple
    statuses: tuple
    seconds: float
    P_cl: tuple = field(default=(), repr=False)  # closed-loop Lyapunov matrix at each grid point
    # the controller of the reconstruction formula at any parameter value, where the route has one
    # (the beam's bounded-rate reconstruction: normalised load in [0, 1]); None otherwise
    at: Callable | None = field(default=None, repr=False, compare=False)

    @property
    def rate_dependent(self) -> bool:
        return bool(np.any(self.A_rate))

    @property
    def n_states(self) -> int:
        return self.A.shape[1]

    def take(self, points: Sequence[int]) -> "GridController":
        """The controller at the grid points ``points`` (indices may repeat: duplicated grid points)."""
        idx = [int(i) for i in points]
        return GridController(A=self.A[idx], B=self.B[idx], C=self.C[idx], D=self.D[idx], A_rate=self.A_rate[idx],
                              residuals=tuple(self.residuals[i] for i in idx),
                              statuses=tuple(self.statuses[i] for i in idx), seconds=self.seconds,
                              P_cl=tuple(self.P_cl[i] for i in idx) if self.P_cl else ())


def _sgc_with_rates(v: Vertex, X, Y, gamma: float, hats, dX, dY, nu: float, lib):
    """SGC LMI (``synthesis.lpv.core._sgc_lmi``) plus nu * [[-dY, 0], [0, dX]] on its Lyapunov blocks (for p > 1
    parameters dX, dY are lists of partial derivatives and nu a vertex: sum_j nu_j [[-dY_j, 0], [0, dX_j]])."""
    L = _sgc_lmi(v, X, Y, gamma, *hats, lib)
    size, n = L.shape[0], v.n
    if _nonzero(nu) and not _is_zero(dY):
        L = L + _embed(_times(-nu, dY), size, 0)
    if _nonzero(nu) and not _is_zero(dX):
        L = L + _embed(_times(nu, dX), size, n)
    return L


def reconstruct(parts: Sequence[Vertex], bR: Basis, bS: Basis, rates: Sequence[float], gamma: float, R_k, S_k,
                M: NDArray, *, solver: SolverChoice = SolverChoice()) -> GridController:
    """The controller at every grid point for fixed R(rho), S(rho) and a constant M (see the module docstring).

    One small SDP per grid point: SGC variables that meet the BRL at both rates, the smallest
    ||[A_K, B_K; C_K, D_K]||_F among them (unique, so continuous from grid point to grid point; it
    bounds the controller's pole magnitudes for a later discretisation too).
    Raises RuntimeError when a solve fails or a BRL does not hold a posteriori.
    """
    n = parts[0].n
    A_l, B_l, C_l, D_l, A_r, res_l, st_l, P_l = [], [], [], [], [], [], [], []
    t_all = 0.0
    MinvT = np.linalg.inv(M.T)
    x0 = None
    for i, v in enumerate(parts):
        X, Y = bS.at(S_k, i), bR.at(R_k, i)
        dX, dY = bS.rate_at(S_k, i), bR.rate_at(R_k, i)
        N = (np.eye(n) - X @ Y) @ MinvT
        use_rates = rates if not (_is_zero(dX) and _is_zero(dY)) else (0.0,)
        # the dense solver returns points that hold with the margin by construction (a Cholesky test); if it
        # finds none, smaller margins (the synthesis LMIs guarantee some margin, not this one); each point
        # starts from the previous point's solution
        for margin in (solver.eps, solver.eps / 10, solver.eps / 100):
            hv, status, worst, dt = _reconstruct_point(v, X, Y, M, N, gamma, dX, dY, use_rates, margin, solver,
                                                       RECONSTRUCTION_GAP_TOL, x0)
            t_all += dt
            if hv is not None and worst < 0:
                break
        if hv is None:
            raise RuntimeError(f"controller reconstruction failed at grid point {i}: solver status {status!r}")
        if not worst < 0:
            raise RuntimeError(f"controller reconstruction at grid point {i}: the BRL does not hold a posteriori "
                               f"(largest eigenvalue {worst:.3g}, solver status {status!r})")
        x0 = np.concatenate([h.ravel() for h in hv])
        AK, BK, CK, DK = _controller_from_hats(v, X, Y, M, N, *hv)
        # A^ = A^_var + nu S dR/drho (the -S dR/dt of the Lyapunov term moved into the variable)
        AK_rate = _rate_matrix(lambda d: np.linalg.inv(N) @ (X @ d) @ MinvT, dY, (n, n))
        A_l.append(AK); B_l.append(BK); C_l.append(CK); D_l.append(DK); A_r.append(AK_rate)
        res_l.append(worst); st_l.append(status)
        P_l.append(_closed_loop_lyapunov(X, Y, M, N))
    return GridController(A=np.stack(A_l), B=np.stack(B_l), C=np.stack(C_l), D=np.stack(D_l), A_rate=np.stack(A_r),
                          residuals=tuple(res_l), statuses=tuple(st_l), seconds=t_all, P_cl=tuple(P_l))


def _reconstruct_point(v: Vertex, X, Y, M, N, gamma: float, dX, dY, use_rates, margin: float,
                       solver: SolverChoice, gap_tol: float, x0=None):
    """One grid point of :func:`reconstruct`: (SGC values or None, status, largest BRL eigenvalue, seconds).

    Solved by :func:`synthesis.lpv.small_sdp.min_norm_lmi`, a dense primal-dual method (Clarabel took 0.8 s per Wu
    et al. grid point, ~30 ms per iteration on its sparse KKT system; measured), whatever ``solver.name``
    is; ``x0``: a starting point (the SGC variables, flattened). The returned point is judged by the
    eigenvalue check.
    """
    shapes = _sgc_shapes(v)

    def hats_of(h):
        return _hats_from_vector(h, shapes)

    def lmis(h):
        hv = hats_of(h)
        return [_sym_np(_sgc_with_rates(v, X, Y, gamma, hv, dX, dY, nu, np)) for nu in use_rates]

    # the smallest controller [A_K B_K; C_K D_K] (Frobenius): strictly convex in the SGC variables, so the
    # solution is unique and moves continuously with the data from one grid point to the next (M constant,
    # N(rho) smooth), which is what makes interpolating the matrices between grid points meaningful;
    # minimising ||A_K|| alone left B_K, C_K free to jump (an unstable interpolated loop on the Wu et al.
    # example, measured)
    def controller(h):
        return np.block(list(map(list, _pairs(_controller_from_hats(v, X, Y, M, N, *hats_of(h))))))

    n_vars = int(sum(a * b for a, b in shapes))
    out = min_norm_lmi(lmis, controller, n_vars, margin=margin, gap_tol=gap_tol, x0=x0)
    if out.h is None or out.status not in _ACCEPTED:  # as the cvxpy branches: a solution the solver accepts
        return None, out.status, float("nan"), out.seconds
    worst = max(float(np.linalg.eigvalsh(L).max()) for L in lmis(out.h))
    return hats_of(out.h), out.status, worst, out.seconds


def _central_hats(v: Vertex, X: NDArray, Y: NDArray, gamma: float) -> tuple | None:
    """SGC variables (A^, B^, C^, D^) in closed form from X = S(rho), Y = R(rho) at one point, or None.

    The explicit route of Gahinet (Automatica 32, 1996) and Apkarian & Adams (1998), which LPVTools'
    ``lpvsyn`` takes, written in the SGC variables of :func:`synthesis.lpv.core._sgc_lmi` with D^ = 0:
    with G = [[-g I, D11'], [D11, -g I]] < 0 (the w and z blocks), the Schur complement of the SGC LMI
    on G splits into the state-feedback part (rows Y), quadratic in C^, and the filter part (rows X),
    quadratic in B^. C^ and B^ are their minimisers (in the matrix order: each part is then the smallest
    the projected R- resp. S-LMI allows, hence negative whenever those hold), and A^ cancels the
    remaining coupling of the two. The rate terms of :func:`_sgc_with_rates` sit on the diagonal, so
    the same variables serve every rate. None when ||D11|| >= g (G is not negative definite; D^ = 0
    does not do then).
    """
    m1, p1 = v.B1.shape[1], v.C1.shape[0]
    G = np.block([[-gamma * np.eye(m1), v.D11.T], [v.D11, -gamma * np.eye(p1)]])
    if np.linalg.eigvalsh(G).max() >= 0:
        return None
    Gi = np.linalg.inv(G)
    g11, g21, g22 = Gi[:m1, :m1], Gi[m1:, :m1], Gi[m1:, m1:]
    # state-feedback part: const + C^' Q C^ + C^' E + E' C^, smallest at C^ = -Q^-1 E
    Q = -v.D12.T @ g22 @ v.D12
    E = v.B2.T - v.D12.T @ (g21 @ v.B1.T + g22 @ v.C1 @ Y)
    Ch = -np.linalg.solve(Q, E)
    # filter part: const + B^ Q_s B^' + B^ E_s + E_s' B^', smallest at B^ = -E_s' Q_s^-1
    Qs = -v.D21 @ g11 @ v.D21.T
    Es = v.C2 - v.D21 @ (X @ v.B1 @ g11 + v.C1.T @ g21).T
    Bh = -np.linalg.solve(Qs, Es).T
    Dh = np.zeros((v.B2.shape[1], v.C2.shape[0]))
    c = np.vstack([v.B1.T, v.C1 @ Y + v.D12 @ Ch])          # rows w, z of the Y column
    e = np.vstack([v.B1.T @ X + v.D21.T @ Bh.T, v.C1])      # rows w, z of the X column
    Ah = -v.A.T + e.T @ Gi @ c
    return Ah, Bh, Ch, Dh


def reconstruct_explicit(parts: Sequence[Vertex], bR: Basis, bS: Basis, rates: Sequence[float], gamma: float,
                         R_k, S_k) -> GridController:
    """The controller at every point from R(rho), S(rho) by explicit formulas: no LMI solve, smooth in rho.

    At each point the SGC variables of :func:`_central_hats`, and the controller in the coordinates
    where M = Y = R(rho) and N = R^-1 - S (the controller's state estimates the plant's; LPVTools'
    formulas use the same): C_K is the state-feedback gain C^ R^-1, and the matrices are smooth
    functions of rho because R, S and the plant are, with no per-point solve and no per-point
    factorisation. The per-point SDP of :func:`reconstruct` lands on the LMIs' boundary in coordinates
    (I - S R) M'^-1 of its own, so neighbouring A_K differed by 46-521 % and interpolating
    them was unstable at every in-between point of the Wu et al. example; these differ by 53-61 % and
    interpolate stably (measured; docs/lpv.md).

    Rate terms: with a constant M_0 = R(rho_i) the change of variables needs A_K += nu N^-1 S dR/drho M_0'^-1;
    going over to M = R(rho) is the controller state transformation T(rho) = M_0' R(rho)^-1, which adds
    -T^-1 dT/dt = nu dR/drho R^-1 (T = I at rho_i). Together A_K_rate = N^-1 R^-1 dR/drho R^-1.

    ``residuals`` are the largest eigenvalues of the SGC form of the closed-loop BRL at both rates, as
    :func:`reconstruct` checks. Raises RuntimeError naming the first point where the formulas do not
    give a controller that meets the BRL (then :func:`reconstruct` can be tried).
    """
    t0 = time.perf_counter()
    A_l, B_l, C_l, D_l, A_r, res_l, P_l = [], [], [], [], [], [], []
    for i, v in enumerate(parts):
        X, Y = bS.at(S_k, i), bR.at(R_k, i)
        dX, dY = bS.rate_at(S_k, i), bR.rate_at(R_k, i)
        hv = _central_hats(v, X, Y, gamma)
        if hv is None:
            raise RuntimeError(f"explicit controller at grid point {i}: ||D11|| >= gamma = {gamma:.5g}")
        use_rates = rates if not (_is_zero(dX) and _is_zero(dY)) else (0.0,)
        worst = max(float(np.linalg.eigvalsh(_sym_np(_sgc_with_rates(v, X, Y, gamma, hv, dX, dY, nu, np))).max())
                    for nu in use_rates)
        if not worst < 0:
            raise RuntimeError(f"explicit controller at grid point {i}: the BRL does not hold (largest eigenvalue "
                               f"{worst:.3g} at gamma = {gamma:.5g})")
        Yi = np.linalg.inv(Y)
        N = Yi - X
        AK, BK, CK, DK = _controller_from_hats(v, X, Y, Y, N, *hv)
        A_l.append(AK); B_l.append(BK); C_l.append(CK); D_l.append(DK)
        A_r.append(_rate_matrix(lambda d: np.linalg.solve(N, Yi @ d @ Yi), dY, AK.shape))
        res_l.append(worst)
        P_l.append(_closed_loop_lyapunov(X, Y, Y, N))
    return GridController(A=np.stack(A_l), B=np.stack(B_l), C=np.stack(C_l), D=np.stack(D_l), A_rate=np.stack(A_r),
                          residuals=tuple(res_l), statuses=("explicit",) * len(parts),
                          seconds=time.perf_counter() - t0, P_cl=tuple(P_l))


def _pairs(k: tuple) -> tuple:
    A, B, C, D = k
    return ((A, B), (C, D))


def _sym_np(L: NDArray) -> NDArray:
    return (L + L.T) / 2


# --- analysis -----------------------------------------------------------------------------------

#: iterations of the dense solver when the analysis LMI's level is minimised: on the Wu example it reaches its
#: limit without the duality gap closing (100 iterations, 7.5 s) while its iterates certify a level within 1 %
ANALYSIS_MAX_ITER = 40

@dataclass(frozen=True)
class AnalysisSolution:
    """Outcome of :func:`analysis_lmi`: the certified level (NaN unless accepted), P_k, status and check."""

    status: str
    gamma: float
    P: tuple | None
    seconds: float
    residual: float
    build_seconds: float = 0.0
    #: status "infeasible" (dense solver): the radius of the checked certificate (see GridLMISolution); NaN otherwise
    certificate_radius: float = float("nan")

    @property
    def certified(self) -> bool:
        return self.P is not None

    @property
    def infeasible(self) -> bool:
        """The solver proved the BRL infeasible (a certificate of infeasibility; at a given level, or at every
        level when the level was minimised), not merely unsolved."""
        return self.status == "infeasible"


def _analysis_blocks(loops: Sequence[Sequence[tuple]], bP: Basis, rates, P_k, gamma, lib) -> list:
    """BRL matrices: ``loops[i][j]`` is the closed loop at grid point i and rate ``rates[j]``."""
    out = []
    for i, per_rate in enumerate(loops):
        P = bP.at(P_k, i)
        moving = bool(np.any(bP.derivs[i]))  # from the basis, not the values (see _synthesis_blocks)
        for j, nu in enumerate(rates if (len(per_rate) > 1 or moving) else (0.0,)):
            A, B, C, D = per_rate[j if len(per_rate) > 1 else 0]
            L = _brl(A, B, C, D, P, gamma, lib)
            if _nonzero(nu) and moving:
                L = L + _embed(bP.rate_at(P_k, i, nu), L.shape[0], 0)
            out.append(L)
    return out


def analysis_residual(loops, bP: Basis, rates, P_k, gamma: float, x_min: float = 0.0,
                      positivity_points: Sequence[int] | None = None) -> float:
    """Largest eigenvalue of all BRLs and of x_min I - P(rho_i) at given values (negative: certified)."""
    worst = max(float(np.linalg.eigvalsh(_sym_np(L)).max()) for L in _analysis_blocks(loops, bP, rates, P_k, gamma, np))
    for i in (range(len(loops)) if positivity_points is None else positivity_points):
        worst = max(worst, x_min - float(np.linalg.eigvalsh(bP.at(P_k, i)).min()))
    return worst


def analysis_lmi(loops: Sequence[Sequence[tuple]], bP: Basis, rates: Sequence[float], gamma: float | None = None, *,
                 x_min: float = 1e-6, x_max: float | None = None, solver: SolverChoice = SolverChoice(),
                 positivity_points: Sequence[int] | None = None) -> AnalysisSolution:
    """The rate-bounded BRL on the grid: minimise g (``gamma=None``) or check a given level.

    ``loops[i]``: a list of closed loops (A, B, C, D) at grid point i: one (a rate-independent
    controller), or one per rate of ``rates`` (a controller that depends on d rho/dt).
    P(rho_i) >= x_min I at every grid point, or at ``positivity_points`` (the two ends suffice for an
    affine basis). With ``gamma`` given, a feasibility problem at that level.
    """
    if solver.name == DENSE:
        return _analysis_lmi_dense(loops, bP, rates, gamma, x_min, x_max, solver, positivity_points)
    t_build = time.perf_counter()
    n = loops[0][0][0].shape[0]
    P_k = [cp.Variable((n, n), symmetric=True) for _ in range(bP.k)]
    g = cp.Variable(nonneg=True) if gamma is None else float(gamma)
    use_rates, use_loops = rates, loops
    cons = []
    for i in (range(1) if bP.constant else positivity_points if positivity_points is not None else range(len(loops))):
        P = _combination(P_k, bP.values[i])  # P0 (not P0 + 0 P1) at lam = 0: the beam's problem as it was built
        cons.append(P >> x_min * np.eye(n))
        if x_max is not None:
            cons.append(P << x_max * np.eye(n))
    cons += [_sym(L) << -solver.eps * np.eye(L.shape[0]) for L in _analysis_blocks(use_loops, bP, use_rates, P_k, g, cp)]
    problem = cp.Problem(cp.Minimize(g) if gamma is None else cp.Minimize(0), cons)
    build = time.perf_counter() - t_build
    t0 = time.perf_counter()
    status = solver.solve(problem)
    dt = time.perf_counter() - t0
    g_val = float(gamma) if gamma is not None else (float(g.value) if g.value is not None else float("nan"))
    if status not in _ACCEPTED or P_k[0].value is None or not np.isfinite(g_val):
        return AnalysisSolution(status, float("nan"), None, dt, float("nan"), build)
    Pv = tuple(_sym_np(P.value) for P in P_k)
    return _checked(use_loops, bP, use_rates, Pv, g_val, gamma is None, positivity_points, status, dt, build)


#: levels (x the solver's) at which a minimiser on the LMIs' boundary is accepted, the first that checks
_BOUNDARY_FACTORS = (1.0, 1 + 1e-6, 1 + 1e-4, 1 + 1e-3, 1 + 1e-2)


def _checked(loops, bP: Basis, rates, Pv, g_val: float, minimised: bool, positivity_points, status: str,
             seconds: float, build: float) -> AnalysisSolution:
    """The solution at the smallest level that the eigenvalue check certifies: ``g_val`` itself, or, when the
    level was minimised (an optimum on the boundary, the solver's accuracy), slightly above it; else rejected."""
    res = None
    for factor in (_BOUNDARY_FACTORS if minimised else (1.0,)):
        res_f = analysis_residual(loops, bP, rates, Pv, g_val * factor, positivity_points=positivity_points)
        res = res_f if res is None else res
        if res_f < 0:
            return AnalysisSolution(status, g_val * factor, Pv, seconds, res_f, build)
    return AnalysisSolution(f"{status}_rejected", float("nan"), None, seconds, res, build)


def _analysis_lmi_dense(loops, bP: Basis, rates, gamma, x_min, x_max, solver: SolverChoice,
                        positivity_points) -> AnalysisSolution:
    """:func:`analysis_lmi` by :func:`synthesis.lpv.small_sdp.min_linear_lmi` (``solver.name == "dense"``): the
    upper triangles of P_k, then g when it is minimised."""
    t_build = time.perf_counter()
    n = loops[0][0][0].shape[0]
    ns, mats = _triu_unpacker(n, bP.k)
    n_vars = bP.k * ns + (gamma is None)
    I = np.eye(n)
    slack = 1e-3 * solver.eps  # as in _solve_synthesis_lmi_dense

    def unpack(x):
        return mats(x), (float(x[-1]) if gamma is None else float(gamma))

    def lmis(x):  # every matrix negative definite
        P_k, g = unpack(x)
        out = []
        for i in (range(1) if bP.constant else positivity_points if positivity_points is not None
                  else range(len(loops))):
            P = bP.at(P_k, i)
            out.append(x_min * I - P)
            if x_max is not None:
                out.append(P - (x_max - slack) * I)
        out += [_sym_np(L) + solver.eps * np.eye(L.shape[0]) for L in _analysis_blocks(loops, bP, rates, P_k, g, np)]
        return out + ([np.array([[slack - g]])] if gamma is None else [])

    c = _unit(n_vars, n_vars - 1) if gamma is None else None
    build = time.perf_counter() - t_build
    out = min_linear_lmi(lmis, c, n_vars, slack=slack, max_iter=ANALYSIS_MAX_ITER if gamma is None else 100)
    # as the cvxpy branches: a solution the solver accepts; and, minimising, the last iterate of one stopped at its
    # iteration limit, which the eigenvalue check below certifies or not (lpvnorm then confirms its level by one
    # fixed-level solve at level / 1.01, instead of bisecting from the frozen bound: 19 s -> see docs/lpv.md)
    if out.h is None or (out.status not in _ACCEPTED and not (gamma is None and out.status == "user_limit")):
        return AnalysisSolution(out.status, float("nan"), None, out.seconds, float("nan"), build,
                                out.certificate_radius)
    P_k, g_val = unpack(out.h)
    Pv = tuple(P_k)
    return _checked(loops, bP, rates, Pv, g_val, gamma is None, positivity_points, out.status, out.seconds, build)
