"""LMIs of polytopic H-infinity synthesis and analysis, in cvxpy.

Three problems, each over the vertices of a polytopic plant whose B2, C2, D12, D21 do not
depend on the scheduling parameter (true here, see ``synthesis.genplant``):

1. :func:`solve_rs` — existence of a quadratic H-inf controller of level gamma, in the
   projection form of Gahinet & Apkarian, "A linear matrix inequality approach to
   H-infinity control", Int. J. Robust Nonlinear Control 4 (1994), and Apkarian, Gahinet &
   Becker, "Self-scheduled H-infinity control of linear parameter-varying systems",
   Automatica 31 (1995): find R, S with, at every vertex i,

       [N_R 0; 0 I]' [A_i R + R A_i', R C1', B1; C1 R, -g I, D11; B1', D11', -g I] [N_R 0; 0 I] < 0
       [N_S 0; 0 I]' [A_i' S + S A_i, S B1, C1'; B1' S, -g I, D11'; C1, D11, -g I] [N_S 0; 0 I] < 0
       [R, alpha I; alpha I, S] >= 0,   R <= beta I,  S <= beta I,

   with N_R, N_S bases of the null spaces of [B2', D12'] and [C2, D21]. ``alpha > 1``
   keeps the eigenvalues of R S at least alpha^2 > 1, so that I - S R (which the
   controller reconstruction inverts) stays away from singular; ``beta`` bounds the
   Lyapunov variables.
2. :func:`reconstruct_vertex` — with X = S and Y = R fixed, the vertex controller
   follows from the change of variables of Scherer, Gahinet & Chilali, "Multiobjective
   output-feedback control via LMI optimization", IEEE TAC 42 (1997): the BRL is linear in
   (A^, B^, C^, D^), and so are the controller matrices for fixed M, N with
   N M' = I - X Y (``synthesis.gainsched.lyapunov_factors``). Both vertices use the same
   X, Y, M, N, so their controllers live in the same coordinates and any convex combination keeps the BRL with one common
   closed-loop Lyapunov matrix (the polytopic argument of Apkarian et al. 1995). Among
   the admissible controllers the one with the smallest ||A_K||_2 is taken: it bounds the
   controller's pole magnitudes, which a 5 kHz discretisation needs. When the solver fails on
   that extra LMI, the one with the smallest Frobenius norm (``VertexController.objective``).
3. :func:`brl_certificate` — the bounded real lemma of eq. 51 as an analysis LMI for
   given closed loops with one common X.
4. Bounded load rate (Apkarian & Adams, "Advanced gain-scheduling techniques for uncertain
   systems", IEEE TCST 6 (1998); Wu et al., "Induced L2-norm control for LPV systems with
   bounded parameter variation rates", IJRNC 6 (1996)): :func:`solve_rs_rate_bounded` with
   S(lam) affine in the normalised load and R constant on a load grid,
   :func:`reconstruct_rate_bounded` for the scheduled controller, and
   :func:`brl_rate_certificate` for its analysis. Gridded conditions: they hold at the grid
   loads; between them ``synthesis.lpv.certificate`` proves the BRL of the controller the runtime
   evaluates (the synthesis adds knots where it fails, ``synthesis.gainsched._refined``).

Strict inequalities are imposed with a margin ``eps`` well above the solver tolerance.
Every solution is checked a posteriori by computing the eigenvalues of the LMIs at the
returned values (:func:`rs_residual`, ...): a solver status other than optimal is
accepted only when that check passes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray
import scipy.linalg

from synthesis.genplant import Vertex
# the toolbox's building blocks (synthesis.lpv.core), re-exported here for the beam's modules
from synthesis.lpv.core import (DENSE, RECONSTRUCTION_GAP_TOL, SOLVERS, SolverChoice, _ACCEPTED, _brl,  # noqa: F401
                                _controller_from_hats, _embed, _hats_from_vector, _null_bases, _sgc_lmi, _sgc_shapes,
                                _sym, closed_loop, rs_balancing)

__all__ = ["SolverChoice", "RSSolution", "solve_rs", "rs_residual", "rs_balancing", "reconstruct_vertex",
           "solve_rs_rate_bounded", "RateBoundedSolution", "rate_bounded_residual", "reconstruct_rate_bounded",
           "RECONSTRUCTIONS", "brl_rate_certificate", "brl_rate_residual",
           "VertexController", "brl_certificate", "brl_residual", "closed_loop", "SOLVERS", "DENSE"]


def _r_block(v: Vertex, R, gamma: float, lib):
    """The projected R-LMI matrix at one vertex (``lib`` is cvxpy or numpy)."""
    m1, p1 = v.B1.shape[1], v.C1.shape[0]
    bmat = cp.bmat if lib is cp else np.block
    N_R, _ = _null_bases(v)
    M_R = bmat([[v.A @ R + R @ v.A.T, R @ v.C1.T, v.B1],
                [v.C1 @ R, -gamma * np.eye(p1), v.D11],
                [v.B1.T, v.D11.T, -gamma * np.eye(m1)]])
    T_R = scipy.linalg.block_diag(N_R, np.eye(m1))
    return T_R.T @ M_R @ T_R


def _s_block(v: Vertex, S, gamma: float, lib, S_dot=None):
    """The projected S-LMI matrix at one vertex; ``S_dot`` adds dS/dt to A' S + S A (rate-bounded case)."""
    m1, p1 = v.B1.shape[1], v.C1.shape[0]
    bmat = cp.bmat if lib is cp else np.block
    _, N_S = _null_bases(v)
    lyap = v.A.T @ S + S @ v.A if S_dot is None else v.A.T @ S + S @ v.A + S_dot
    M_S = bmat([[lyap, S @ v.B1, v.C1.T],
                [v.B1.T @ S, -gamma * np.eye(m1), v.D11.T],
                [v.C1, v.D11, -gamma * np.eye(p1)]])
    T_S = scipy.linalg.block_diag(N_S, np.eye(p1))
    return T_S.T @ M_S @ T_S


def _rs_blocks(v: Vertex, R, S, gamma: float, lib) -> tuple:
    """The two projected LMI matrices at one vertex (``lib`` is cvxpy or numpy)."""
    return _r_block(v, R, gamma, lib), _s_block(v, S, gamma, lib)


@dataclass(frozen=True)
class RSSolution:
    """Outcome of :func:`solve_rs`: status, the variables (None unless accepted), timing, residual."""

    status: str
    gamma: float
    R: NDArray[np.float64] | None
    S: NDArray[np.float64] | None
    seconds: float
    residual: float  # largest eigenvalue of the LMIs at the returned values (< 0 when accepted)

    @property
    def feasible(self) -> bool:
        return self.R is not None


def rs_residual(vertices: Sequence[Vertex], gamma: float, R: NDArray, S: NDArray, alpha: float = 1.0) -> float:
    """Largest eigenvalue over all LMIs of :func:`solve_rs` (negative: all strictly satisfied).

    The coupling LMI enters with the opposite sign (its smallest eigenvalue must be >= 0).
    """
    worst = -np.inf
    for v in vertices:
        for L in _rs_blocks(v, R, S, gamma, np):
            worst = max(worst, float(np.linalg.eigvalsh((L + L.T) / 2).max()))
    n = R.shape[0]
    coupling = np.block([[R, alpha * np.eye(n)], [alpha * np.eye(n), S]])
    worst = max(worst, -float(np.linalg.eigvalsh(coupling).min()))
    return worst


def solve_rs(vertices: Sequence[Vertex], gamma: float, *, alpha: float = 1.0, beta_max: float = 1e6,
             solver: SolverChoice = SolverChoice()) -> RSSolution:
    """Feasibility of the projected H-inf LMIs at level ``gamma`` with common R, S (see module doc).

    A solution is accepted only if the LMIs hold at the returned values with margin
    ``solver.eps / 10`` (checked with numpy eigenvalues, not trusted from the solver).
    """
    n = vertices[0].n
    R = cp.Variable((n, n), symmetric=True)
    S = cp.Variable((n, n), symmetric=True)
    cons = []
    for v in vertices:
        for L in _rs_blocks(v, R, S, gamma, cp):
            cons.append(_sym(L) << -solver.eps * np.eye(L.shape[0]))
    cons.append(cp.bmat([[R, alpha * np.eye(n)], [alpha * np.eye(n), S]]) >> 0)
    cons += [R << beta_max * np.eye(n), S << beta_max * np.eye(n)]
    t0 = time.perf_counter()
    status = solver.solve(cp.Problem(cp.Minimize(0), cons))
    dt = time.perf_counter() - t0
    if status in _ACCEPTED and R.value is not None:
        Rv, Sv = (R.value + R.value.T) / 2, (S.value + S.value.T) / 2
        res = rs_residual(vertices, gamma, Rv, Sv, alpha)
        if res < -solver.eps / 10:
            return RSSolution(status, gamma, Rv, Sv, dt, res)
        return RSSolution(f"{status}_rejected", gamma, None, None, dt, res)
    return RSSolution(status, gamma, None, None, dt, float("nan"))


def _interpolated(v0: Vertex, v1: Vertex, lam: float) -> Vertex:
    return Vertex(A=(1 - lam) * v0.A + lam * v1.A, B1=v0.B1, B2=v0.B2, C1=v0.C1, C2=v0.C2, D11=v0.D11,
                  D12=v0.D12, D21=v0.D21)


def _as_gridded(vertices: Sequence[Vertex], grid: NDArray, rate: float):
    """The beam's two-vertex problem on the general LPV API: the grid's plants, R constant, S(lam) = S0 + lam S1.

    Returns (parts, basis of R, basis of S, rates, the two end points): the R-LMIs and the coupling
    are imposed at the ends only (A, S affine in lam, R constant: the LMIs are affine in lam there).
    """
    from synthesis.lpv.lmis import Basis  # synthesis.lpv builds on this module; imported when used

    v0, v1 = vertices
    lams = np.asarray(grid, dtype=float)
    parts = [_interpolated(v0, v1, float(lam)) for lam in lams]
    bS = Basis(np.column_stack([np.ones_like(lams), lams]), np.column_stack([np.zeros_like(lams), np.ones_like(lams)]))
    return parts, Basis.constant_on(len(lams)), bS, (rate, -rate), (0, len(lams) - 1)


@dataclass(frozen=True)
class RateBoundedSolution:
    """Outcome of :func:`solve_rs_rate_bounded`: status, R and S(lam) = S0 + lam S1 (None unless accepted)."""

    status: str
    gamma: float
    R: NDArray[np.float64] | None
    S0: NDArray[np.float64] | None
    S1: NDArray[np.float64] | None
    seconds: float
    residual: float  # largest eigenvalue of all LMIs at the returned values (< 0 when accepted), NaN without values

    @property
    def feasible(self) -> bool:
        return self.R is not None


def rate_bounded_residual(vertices: Sequence[Vertex], gamma: float, rate: float, grid: NDArray, R: NDArray,
                          S0: NDArray, S1: NDArray, alpha: float = 1.0) -> float:
    """Largest eigenvalue over all LMIs of :func:`solve_rs_rate_bounded` at given values (negative: all hold)."""
    from synthesis.lpv.lmis import synthesis_residual

    parts, bR, bS, rates, ends = _as_gridded(vertices, grid, rate)
    worst, coupling = synthesis_residual(parts, bR, bS, rates, gamma, (R,), (S0, S1), alpha, r_points=ends,
                                         coupling_points=ends)
    return max(worst, -coupling)


def solve_rs_rate_bounded(vertices: Sequence[Vertex], gamma: float | None, *, rate: float, grid: int = 7,
                          alpha: float = 1.0, beta_max: float = 1e6,
                          solver: SolverChoice = SolverChoice()) -> RateBoundedSolution:
    """Is level ``gamma`` reachable when F_x(t) varies at a bounded rate? (parameter-dependent Lyapunov).

    The quadratic problem of :func:`solve_rs` holds for arbitrarily fast F_x(t). Here S depends
    affinely on the normalised load, ``S(lam) = S0 + lam S1`` (lam = 0, 1 at the two vertices), R is
    constant, and ``|d lam/dt| <= rate`` (in the vertices' time unit, e.g. scaled time); the S-LMI
    then gains the term ``+-rate S1`` and is imposed on ``grid`` equally spaced loads (a gridded
    condition: it is not a proof between the grid points). With S1 = 0 it is the quadratic problem,
    so it is feasible whenever :func:`solve_rs` is. ``alpha`` and ``beta_max`` as in :func:`solve_rs`
    (imposed at both ends, which covers the segment: the constraints are affine in lam). A solution
    is accepted only if every LMI holds at the returned values with margin ``solver.eps / 10``.
    R constant is what keeps the controller free of dF_x/dt (:func:`reconstruct_rate_bounded`).
    ``gamma=None``: the level is a variable and minimised; the returned ``gamma`` is then the level
    found (accepted only if the LMIs hold there).
    This is the general gridded LPV problem (``synthesis.lpv.lmis.solve_synthesis_lmi``) with the
    bases {1} for R and {1, lam} for S.
    """
    from synthesis.lpv.lmis import solve_synthesis_lmi

    if rate < 0:
        raise ValueError(f"rate must be >= 0, got {rate}")
    if grid < 2:
        raise ValueError(f"grid must be >= 2 points, got {grid}")
    parts, bR, bS, rates, ends = _as_gridded(vertices, np.linspace(0.0, 1.0, grid), rate)
    sol = solve_synthesis_lmi(parts, bR, bS, rates, gamma, alpha=alpha, beta_max=beta_max, solver=solver,
                              r_points=ends, coupling_points=ends)
    if not sol.feasible:
        return RateBoundedSolution(sol.status, sol.gamma, None, None, None, sol.seconds, sol.residual)
    (R,), (S0, S1) = sol.R, sol.S
    return RateBoundedSolution(sol.status, sol.gamma, R, S0, S1, sol.seconds, sol.residual)


#: the beam's joint controller reconstructions (:func:`reconstruct_rate_bounded`)
RECONSTRUCTIONS = ("spectral", "frobenius")


def reconstruct_rate_bounded(vertices: Sequence[Vertex], Y: NDArray, X0: NDArray, X1: NDArray, M: NDArray,
                             gamma: float, *, rate: float, grid: int = 7, solver: SolverChoice = SolverChoice(),
                             objective: str = "spectral"):
    """The scheduled controller for fixed Y = R, X(lam) = S0 + lam S1 (from :func:`solve_rs_rate_bounded`).

    SGC variables affine in lam (``hats0 + lam hats1``), the rate-bounded BRL imposed on the grid for
    both signs of the rate; among the admissible ones, the smallest largest norm of A_K(lam_i) over the
    grid (bounds the controller's pole magnitudes, which the 5 kHz discretisation needs):
    - ``objective="spectral"`` (default): ||A_K||_2 < t as the LMI [[-t I, A_K], [A_K', -t I]] < 0,
      on the dense interior-point solver (``synthesis.lpv.small_sdp``): 19 iterations, 13.9 s on the
      default design level;
    - ``"frobenius"``: ||A_K||_F, a second-order cone, in cvxpy and Clarabel (49 s there): the route
      of the shipped ``controller_default.npz``.

    With Y constant, M constant and N(lam) = (I - X(lam) Y) M'^-1, Pi_1 = [[Y, I], [M', 0]] is
    constant: the congruence of the closed-loop BRL with Pi_1 turns dX_cl/dt into diag(0, dX/dt) and
    the controller never needs dF_x/dt. The controller is rational in lam (through N(lam)^-1), which is
    why the artifact holds it as a piecewise-affine schedule on the grid's knots. Returns the
    ``synthesis.lpv.lmis.GridController`` at the grid loads (design coordinates; ``P_cl`` the
    closed-loop Lyapunov matrix at each, affine in lam). Raises RuntimeError when the solver fails or
    the BRLs do not hold a posteriori.

    (Per grid load, the LPV API's ``synthesis.lpv.lmis.reconstruct`` is 4x faster but gave a controller
    whose step peak ratio in ``beamctl demo`` was 0.296 against 0.163 and 0.214 for the joint ones;
    measured, docs/synthesis.md.)
    """
    from synthesis.gainsched import _closed_loop_lyapunov  # gainsched builds on this module
    from synthesis.lpv.lmis import GridController
    from synthesis.lpv.small_sdp import min_linear_lmi

    if objective not in RECONSTRUCTIONS:
        raise ValueError(f"objective: expected one of {RECONSTRUCTIONS}, got {objective!r}")
    t0 = time.perf_counter()
    v0, v1 = vertices
    n = v0.n
    shapes = _sgc_shapes(v0)
    n_h = int(sum(a * b for a, b in shapes))
    lams = np.linspace(0.0, 1.0, grid)
    parts = [_interpolated(v0, v1, float(lam)) for lam in lams]
    Xs = [X0 + lam * X1 for lam in lams]
    MinvT = np.linalg.inv(M.T)
    Ns = [(np.eye(n) - X @ Y) @ MinvT for X in Xs]

    def hats_at(h0, h1, lam):
        return tuple(a + lam * b for a, b in zip(h0, h1))

    def brls(h0, h1, lib):
        """Per grid load and rate sign: the SGC LMI with the rate term (must be < 0)."""
        out = []
        for lam, v, X in zip(lams, parts, Xs):
            L = _sgc_lmi(v, X, Y, gamma, *hats_at(h0, h1, lam), lib)
            L = _sym(L) if lib is cp else (L + L.T) / 2
            out += [L + _embed(sign * rate * X1, L.shape[0], n) for sign in (1.0, -1.0)]
        return out

    def A_K_at(h0, h1, i):
        return _controller_from_hats(parts[i], Xs[i], Y, M, Ns[i], *hats_at(h0, h1, lams[i]))[0]

    if objective == "spectral":
        def split(x):
            return _hats_from_vector(x[:n_h], shapes), _hats_from_vector(x[n_h:2 * n_h], shapes)

        I_n = np.eye(n)
        slack = 1e-3 * solver.eps  # what the dense solver may spend of the margin (see synthesis.lpv.small_sdp)

        def lmis(x):  # every matrix negative definite; x = (hats0, hats1, t)
            h0, h1 = split(x)
            t = x[-1]
            out = [L + solver.eps * np.eye(L.shape[0]) for L in brls(h0, h1, np)]
            for i in range(grid):
                A_K = A_K_at(h0, h1, i)
                out.append(np.block([[(slack - t) * I_n, A_K], [A_K.T, (slack - t) * I_n]]))
            return out

        c = np.zeros(2 * n_h + 1)
        c[-1] = 1.0
        sol = min_linear_lmi(lmis, c, 2 * n_h + 1, gap_tol=RECONSTRUCTION_GAP_TOL, slack=slack)
        status = sol.status
        if sol.h is None or status not in _ACCEPTED:
            raise RuntimeError(f"rate-bounded controller reconstruction failed: solver status {status!r}")
        h0, h1 = split(sol.h)
    else:
        h0 = tuple(cp.Variable(sh) for sh in shapes)
        h1 = tuple(cp.Variable(sh) for sh in shapes)
        cons = [L << -solver.eps * np.eye(L.shape[0]) for L in brls(h0, h1, cp)]
        norms = [cp.norm(A_K_at(h0, h1, i), "fro") for i in range(grid)]
        status = solver.solve(cp.Problem(cp.Minimize(cp.maximum(*norms)), cons), objective_tol=RECONSTRUCTION_GAP_TOL)
        if status not in _ACCEPTED or h0[0].value is None:
            raise RuntimeError(f"rate-bounded controller reconstruction failed: solver status {status!r}")
        h0, h1 = tuple(h.value for h in h0), tuple(h.value for h in h1)
    L_all = brls(h0, h1, np)
    residuals = tuple(max(float(np.linalg.eigvalsh(L).max()) for L in L_all[2 * i:2 * i + 2]) for i in range(grid))
    if not max(residuals) < 0:
        raise RuntimeError(f"rate-bounded controller reconstruction: the gridded BRL does not hold a posteriori "
                           f"(largest eigenvalue {max(residuals):.3g}, solver status {status!r})")
    Ks = [_controller_from_hats(v, X, Y, M, N, *hats_at(h0, h1, lam)) for lam, v, X, N in zip(lams, parts, Xs, Ns)]

    def controller_at(lam: float) -> tuple:
        """(A_K, B_K, C_K, D_K) of the reconstruction formula at any normalised load (not only the grid)."""
        X = X0 + lam * X1
        N = (np.eye(n) - X @ Y) @ MinvT
        return _controller_from_hats(_interpolated(v0, v1, lam), X, Y, M, N, *hats_at(h0, h1, lam))

    return GridController(A=np.stack([k[0] for k in Ks]), B=np.stack([k[1] for k in Ks]),
                          C=np.stack([k[2] for k in Ks]), D=np.stack([k[3] for k in Ks]),
                          A_rate=np.zeros((grid, n, n)), residuals=residuals, statuses=(status,) * grid,
                          seconds=time.perf_counter() - t0,
                          P_cl=tuple(_closed_loop_lyapunov(X, Y, M, N) for X, N in zip(Xs, Ns)), at=controller_at)


@dataclass(frozen=True)
class VertexController:
    """One vertex controller ``x_K' = A x_K + B y``, ``u = C x_K + D y`` and how it was found."""

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    C: NDArray[np.float64]
    D: NDArray[np.float64]
    status: str
    norm_A: float
    residual: float
    seconds: float
    objective: str = "spectral"  # "spectral": min ||A_K||_2; "frobenius": the fallback, min ||A_K||_F


def reconstruct_vertex(v: Vertex, X: NDArray, Y: NDArray, M: NDArray, N: NDArray, gamma: float,
                       solver: SolverChoice = SolverChoice()) -> VertexController:
    """The vertex controller with the smallest ||A_K||_2 that meets the BRL at ``gamma`` with X, Y fixed
    (the smallest ||A_K||_F if the solver fails on the spectral-norm LMI; see ``objective``).

    ``N M' = I - X Y`` must hold (``M``, ``N`` shared by all vertices; the order matters when X and
    Y do not commute, see :func:`synthesis.gainsched.lyapunov_factors`).
    """
    n, p2, m2 = v.n, v.C2.shape[0], v.B2.shape[1]
    Ah = cp.Variable((n, n))
    Bh = cp.Variable((n, p2))
    Ch = cp.Variable((m2, n))
    Dh = cp.Variable((m2, p2))
    L = _sgc_lmi(v, X, Y, gamma, Ah, Bh, Ch, Dh, cp)
    A_K, *_ = _controller_from_hats(v, X, Y, M, N, Ah, Bh, Ch, Dh)
    t = cp.Variable()
    brl = _sym(L) << -solver.eps * np.eye(L.shape[0])
    # Objectives in order of preference: the spectral norm of A_K (bounds its pole magnitudes);
    # if the solver fails on that extra LMI (it does near the conditioning limits), the
    # Frobenius norm (a second-order cone, better conditioned, bounds the spectral norm too).
    attempts = [(cp.Minimize(t), [brl, cp.bmat([[t * np.eye(n), A_K], [A_K.T, t * np.eye(n)]]) >> 0]),
                (cp.Minimize(cp.norm(A_K, "fro")), [brl])]
    t0 = time.perf_counter()
    statuses = []
    for objective, cons in attempts:
        status = solver.solve(cp.Problem(objective, cons))
        statuses.append(status)
        if status in _ACCEPTED and Ah.value is not None:
            break
    dt = time.perf_counter() - t0
    if status not in _ACCEPTED or Ah.value is None:
        raise RuntimeError(f"controller reconstruction failed: solver status {statuses!r} "
                           f"(minimum spectral norm, then minimum Frobenius norm of A_K)")
    vals = [Ah.value, Bh.value, Ch.value, Dh.value]
    Lv = _sgc_lmi(v, X, Y, gamma, *vals, np)
    res = float(np.linalg.eigvalsh((Lv + Lv.T) / 2).max())
    A_K, B_K, C_K, D_K = _controller_from_hats(v, X, Y, M, N, *vals)
    return VertexController(A=A_K, B=B_K, C=C_K, D=D_K, status=status, norm_A=float(np.linalg.norm(A_K, 2)),
                            residual=res, seconds=dt, objective=("spectral", "frobenius")[len(statuses) - 1])


def brl_residual(closed_loops: Sequence[tuple], X: NDArray, gamma: float) -> float:
    """Largest eigenvalue of the eq. 51 matrices at all closed loops and of -X (negative: certified)."""
    worst = float(-np.linalg.eigvalsh(X).min())
    for A, B, C, D in closed_loops:
        L = _brl(A, B, C, D, X, gamma, np)
        worst = max(worst, float(np.linalg.eigvalsh((L + L.T) / 2).max()))
    return worst


def brl_certificate(closed_loops: Sequence[tuple], gamma: float, *, solver: SolverChoice = SolverChoice(),
                    x_min: float = 1e-6, x_max: float | None = None) -> tuple[bool, str, float, NDArray | None]:
    """Solve eq. 51 for one common X > 0 at all given closed loops (analysis, no controller variables).

    Returns (certified, solver status, residual, X). Certified means the LMIs hold at the
    returned X, recomputed with numpy eigenvalues.
    """
    n = closed_loops[0][0].shape[0]
    X = cp.Variable((n, n), symmetric=True)
    cons = [X >> x_min * np.eye(n)]
    if x_max is not None:  # an upper bound costs one more PSD cone (4x slower here) and is rarely needed
        cons.append(X << x_max * np.eye(n))
    for A, B, C, D in closed_loops:
        L = _brl(A, B, C, D, X, gamma, cp)
        cons.append(_sym(L) << -solver.eps * np.eye(L.shape[0]))
    status = solver.solve(cp.Problem(cp.Minimize(0), cons))
    if status not in _ACCEPTED or X.value is None:
        return False, status, float("nan"), None
    Xv = (X.value + X.value.T) / 2
    res = brl_residual(closed_loops, Xv, gamma)
    return res < 0, status, res, Xv


def brl_rate_residual(closed_loops: Sequence[tuple], grid: NDArray, P0: NDArray, P1: NDArray, gamma: float,
                      rate: float) -> float:
    """Largest eigenvalue of the rate-bounded BRL (both signs) at the gridded closed loops, and of -P(lam).

    ``closed_loops[i]`` is the loop at normalised load ``grid[i]``; P(lam) = P0 + lam P1, dP/dt = +-rate P1.
    Negative: certified on the grid.
    """
    from synthesis.lpv.lmis import analysis_residual

    bP, loops = _affine_analysis(closed_loops, grid)
    worst = max(-float(np.linalg.eigvalsh(P0 + lam * P1).min()) for lam in (0.0, 1.0))
    return max(worst, analysis_residual(loops, bP, (rate, -rate), (P0, P1), gamma, positivity_points=()))


def _affine_analysis(closed_loops: Sequence[tuple], grid: NDArray):
    from synthesis.lpv.lmis import Basis

    lams = np.asarray(grid, dtype=float)
    bP = Basis(np.column_stack([np.ones_like(lams), lams]), np.column_stack([np.zeros_like(lams), np.ones_like(lams)]))
    return bP, [[tuple(lp)] for lp in closed_loops]


def brl_rate_certificate(closed_loops: Sequence[tuple], grid: NDArray, gamma: float, rate: float, *,
                         solver: SolverChoice = SolverChoice(), x_min: float = 1e-6
                         ) -> tuple[bool, str, float, tuple[NDArray, NDArray] | None]:
    """Analysis LMI: P(lam) = P0 + lam P1 > 0 with the rate-bounded BRL at every gridded closed loop.

    The analysis counterpart of :func:`solve_rs_rate_bounded` (gridded, both signs of the rate): the
    general ``synthesis.lpv.lmis.analysis_lmi`` at level ``gamma`` with the basis {1, lam}, P > 0 at
    both ends (affine in lam). Returns (certified, solver status, residual, (P0, P1)); certified means
    the LMIs hold at the returned values, recomputed with numpy eigenvalues.
    """
    from synthesis.lpv.lmis import analysis_lmi

    lams = np.asarray(grid, dtype=float)
    bP, loops = _affine_analysis(closed_loops, lams)
    ends = [int(np.argmin(lams)), int(np.argmax(lams))]
    sol = analysis_lmi(loops, bP, (rate, -rate), gamma, x_min=x_min, solver=solver, positivity_points=ends)
    if sol.P is None:
        return False, sol.status, sol.residual, None
    P0, P1 = sol.P
    return True, sol.status, brl_rate_residual(closed_loops, lams, P0, P1, gamma, rate), (P0, P1)
