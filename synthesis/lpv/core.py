"""The building blocks the LPV toolbox and the beam's synthesis share: one partitioned state-space type,
the solver choice, the closed loop, the bounded-real-lemma and change-of-variables matrices.

- :class:`Vertex`: a generalised plant frozen at one parameter value, partitioned (w, u; z, y), D22 = 0.
- :class:`SolverChoice`: which conic solver (cvxpy's Clarabel or SCS, or the dense one of
  :mod:`synthesis.lpv.small_sdp`) and the margin of strict LMIs.
- :func:`closed_loop`: lft of a :class:`Vertex` with a controller (A_K, B_K, C_K, D_K).
- The projection lemma's null-space bases, the SGC change of variables (Scherer, Gahinet & Chilali 1997)
  and the controller it gives back, the factorisation N M' = I - X Y and the closed-loop Lyapunov matrix.

Nothing here knows the beam: ``synthesis.genplant``, ``synthesis.lmi`` and ``synthesis.gainsched``
import these names from here.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray
import scipy.linalg

__all__ = ["Vertex", "SolverChoice", "SynthesisError", "SOLVERS", "DENSE", "closed_loop", "rs_balancing",
           "lyapunov_factors"]


@dataclass(frozen=True)
class Vertex:
    """The generalised plant frozen at one load: ``x' = A x + B1 w + B2 u``, ``z = C1 x + D11 w + D12 u``,
    ``y = C2 x + D21 w`` (D22 = 0)."""

    A: NDArray[np.float64]
    B1: NDArray[np.float64]
    B2: NDArray[np.float64]
    C1: NDArray[np.float64]
    C2: NDArray[np.float64]
    D11: NDArray[np.float64]
    D12: NDArray[np.float64]
    D21: NDArray[np.float64]

    @property
    def n(self) -> int:
        return self.A.shape[0]

    def transformed(self, T: NDArray, keep: int | None = None) -> "Vertex":
        """State similarity x = T x_new, optionally keeping only the first ``keep`` new states."""
        k = self.n if keep is None else keep
        return self.projected(np.linalg.inv(T)[:k, :], T[:, :k])

    def projected(self, W: NDArray, V: NDArray) -> "Vertex":
        """Petrov-Galerkin projection ``x_new = W x``, ``x ~ V x_new`` (W V = I): A -> W A V, B -> W B, C -> C V."""
        return Vertex(A=W @ self.A @ V, B1=W @ self.B1, B2=W @ self.B2, C1=self.C1 @ V, C2=self.C2 @ V,
                      D11=self.D11, D12=self.D12, D21=self.D21)

    def scaled(self, omega_0: float, y_scale: float) -> "Vertex":
        """Frequency scaling s = omega_0 s~ (H-inf norm invariant) and measurement scaling y~ = y / y_scale."""
        r = np.sqrt(omega_0)
        return Vertex(A=self.A / omega_0, B1=self.B1 / r, B2=self.B2 / r, C1=self.C1 / r,
                      C2=self.C2 / (r * y_scale), D11=self.D11, D12=self.D12, D21=self.D21 / y_scale)


#: Accepted solver names (lower case, as on the command line) -> cvxpy solver.
SOLVERS = {"clarabel": "CLARABEL", "scs": "SCS"}


#: the package's own dense interior-point method (``synthesis.lpv.small_sdp``), for the problems that have a
#: dense form (the gridded LPV synthesis LMIs, ``synthesis.lpv.lmis``); not a cvxpy solver
DENSE = "dense"


# Clarabel: tolerances an order below the LMI margins; SCS: its accuracy is lower, so the
# margins below are sized for it and every result is checked a posteriori anyway.
_SOLVER_OPTIONS = {
    "clarabel": dict(tol_gap_abs=1e-8, tol_gap_rel=1e-8, tol_feas=1e-8, max_iter=300),
    "scs": dict(eps_abs=1e-7, eps_rel=1e-7, max_iters=200_000),
}


_ACCEPTED = ("optimal", "optimal_inaccurate")


#: duality-gap tolerance of the controller reconstructions (:meth:`SolverChoice.solve`): their objective, the
#: smallest controller, only needs to be near its minimum; their LMIs are checked by eigenvalues
RECONSTRUCTION_GAP_TOL = 1e-3


@dataclass(frozen=True)
class SolverChoice:
    """Which conic solver to use and the LMI margin ``eps`` for strict inequalities."""

    name: str = "clarabel"
    eps: float = 1e-6
    #: Clarabel's KKT settings for gridded LPV problems (``synthesis.lpv``): chordal decomposition off and
    #: static regularisation 1e-6 instead of 1e-8. With the defaults, Clarabel stopped with a numerical
    #: error at its first iteration on two grid points of the Wu et al. example (at every gamma), and
    #: solved it with either change (measured). False keeps the beam's problems as they were solved.
    robust_kkt: bool = False
    #: with the default KKT settings, retry a solve that ended in "error" once with the robust ones (the
    #: robust settings cost accuracy on analysis LMIs: residuals of +1e-6 where the defaults certify, measured)
    retry_robust: bool = False

    def __post_init__(self) -> None:
        if self.name not in SOLVERS and self.name != DENSE:
            raise ValueError(f"solver must be one of {sorted([*SOLVERS, DENSE])}, got {self.name!r}")
        if not (0 < self.eps < 1e-2):
            raise ValueError(f"eps must be in (0, 1e-2), got {self.eps}")

    def solve(self, problem: cp.Problem, objective_tol: float | None = None) -> str:
        """Solve; a solver crash is reported as status ``"error"`` instead of an exception.

        ``objective_tol``: Clarabel's duality-gap tolerance (absolute and relative) for a problem whose
        objective is a preference among feasible points, not the answer (the controller reconstructions:
        the smallest controller). Feasibility keeps its 1e-8 and the caller's eigenvalue check. With the
        1e-8 gap, the default synthesis' reconstruction at back-off 1.5 ended in "NumericalError" at a
        relative gap of 8.9e-5 with residuals of 4e-10 (a valid controller, discarded); on a design level
        0.06 % higher it stalled at 1.8e-4 (measured), hence 1e-3.
        """
        if self.name == DENSE:
            raise ValueError("solver 'dense' solves the gridded LPV synthesis LMIs only; this problem needs "
                             f"one of {sorted(SOLVERS)}")
        status = self._solve(problem, self.robust_kkt, objective_tol)
        if status == "error" and self.retry_robust and not self.robust_kkt and self.name == "clarabel":
            status = self._solve(problem, True, objective_tol)
        return status

    def _solve(self, problem: cp.Problem, robust_kkt: bool, objective_tol: float | None = None) -> str:
        try:
            with warnings.catch_warnings():
                # "solution may be inaccurate": every accepted solution is re-checked by the caller
                warnings.simplefilter("ignore", UserWarning)
                opts = dict(_SOLVER_OPTIONS[self.name])
                if self.name == "clarabel" and robust_kkt:
                    opts.update(chordal_decomposition_enable=False, static_regularization_constant=1e-6)
                if self.name == "clarabel" and objective_tol is not None:
                    opts.update(tol_gap_abs=objective_tol, tol_gap_rel=objective_tol)
                problem.solve(solver=SOLVERS[self.name], **opts)
        except cp.SolverError:
            return "error"
        return str(problem.status)


def _sym(M: cp.Expression) -> cp.Expression:
    return (M + M.T) / 2


def _null_bases(v: Vertex) -> tuple[NDArray, NDArray]:
    N_R = scipy.linalg.null_space(np.hstack([v.B2.T, v.D12.T]))
    N_S = scipy.linalg.null_space(np.hstack([v.C2, v.D21]))
    return N_R, N_S


def _embed(P, size: int, at: int = 0):
    """A size x size matrix, zero but for P on the diagonal block starting at row/column ``at``.

    numpy for a numpy P, cvxpy for an expression; it adds a dX/dt term to the Lyapunov block of an
    LMI: the (2, 2) block of the SGC LMI (``at = n``) or the (1, 1) block of the BRL (``at = 0``).
    """
    n = P.shape[0]
    if isinstance(P, np.ndarray):
        out = np.zeros((size, size))
        out[at:at + n, at:at + n] = P
        return out
    Z = np.zeros
    after = size - at - n
    return cp.bmat([[Z((at, at)), Z((at, n)), Z((at, after))],
                    [Z((n, at)), P, Z((n, after))],
                    [Z((after, at)), Z((after, n)), Z((after, after))]])


def rs_balancing(R: NDArray, S: NDArray) -> tuple[NDArray, NDArray]:
    """Similarity T with T^-1 R T^-T = T' S T = diag(sigma): the coordinates where R and S are equal.

    Returns (T, sigma); sigma^2 are the (coordinate-free) eigenvalues of R S.
    """
    L_R = np.linalg.cholesky(R)
    L_S = np.linalg.cholesky(S)
    U, sigma, Vt = np.linalg.svd(L_S.T @ L_R)
    return L_R @ Vt.T @ np.diag(sigma ** -0.5), sigma


def _sgc_lmi(v: Vertex, X: NDArray, Y: NDArray, gamma: float, Ah, Bh, Ch, Dh, lib):
    m1, p1 = v.B1.shape[1], v.C1.shape[0]
    bmat = cp.bmat if lib is cp else np.block
    A, B1, B2, C1, C2, D11, D12, D21 = v.A, v.B1, v.B2, v.C1, v.C2, v.D11, v.D12, v.D21
    M11 = A @ Y + Y @ A.T + B2 @ Ch + (B2 @ Ch).T
    M21 = Ah + (A + B2 @ Dh @ C2).T
    M22 = A.T @ X + X @ A + Bh @ C2 + (Bh @ C2).T
    M31 = (B1 + B2 @ Dh @ D21).T
    M32 = (X @ B1 + Bh @ D21).T
    M41 = C1 @ Y + D12 @ Ch
    M42 = C1 + D12 @ Dh @ C2
    M43 = D11 + D12 @ Dh @ D21
    return bmat([[M11, M21.T, M31.T, M41.T],
                 [M21, M22, M32.T, M42.T],
                 [M31, M32, -gamma * np.eye(m1), M43.T],
                 [M41, M42, M43, -gamma * np.eye(p1)]])


def _sgc_shapes(v: Vertex) -> tuple:
    """Shapes of the SGC variables (A^, B^, C^, D^) of a vertex."""
    n, p2, m2 = v.n, v.C2.shape[0], v.B2.shape[1]
    return (n, n), (n, p2), (m2, n), (m2, p2)


def _hats_from_vector(h: NDArray, shapes: tuple) -> tuple:
    """The SGC variables of ``shapes`` from one flat vector (the dense solvers' variables), in order."""
    cuts = np.cumsum([a * b for a, b in shapes])[:-1]
    return tuple(part.reshape(sh) for part, sh in zip(np.split(h, cuts), shapes))


def _controller_from_hats(v: Vertex, X, Y, M, N, Ah, Bh, Ch, Dh):
    """Controller matrices from the SGC variables (affine in them for fixed X, Y, M, N)."""
    N_inv = np.linalg.inv(N)
    M_invT = np.linalg.inv(M.T)
    D_K = Dh
    C_K = (Ch - D_K @ v.C2 @ Y) @ M_invT
    B_K = N_inv @ (Bh - X @ v.B2 @ D_K)
    A_K = N_inv @ (Ah - N @ B_K @ v.C2 @ Y - X @ v.B2 @ C_K @ M.T - X @ (v.A + v.B2 @ D_K @ v.C2) @ Y) @ M_invT
    return A_K, B_K, C_K, D_K


def closed_loop(v: Vertex, A_K: NDArray, B_K: NDArray, C_K: NDArray, D_K: NDArray
                ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Lower LFT of a vertex and a controller (eq. 36, 50), D22 = 0; states [plant, controller]."""
    A = np.block([[v.A + v.B2 @ D_K @ v.C2, v.B2 @ C_K], [B_K @ v.C2, A_K]])
    B = np.vstack([v.B1 + v.B2 @ D_K @ v.D21, B_K @ v.D21])
    C = np.hstack([v.C1 + v.D12 @ D_K @ v.C2, v.D12 @ C_K])
    D = v.D11 + v.D12 @ D_K @ v.D21
    return A, B, C, D


def _brl(A, B, C, D, X, gamma, lib):
    bmat = cp.bmat if lib is cp else np.block
    m, p = B.shape[1], C.shape[0]
    return bmat([[A.T @ X + X @ A, X @ B, C.T],
                 [B.T @ X, -gamma * np.eye(m), D.T],
                 [C, D, -gamma * np.eye(p)]])


class SynthesisError(RuntimeError):
    """The synthesis could not produce a controller (infeasible up to the bound, or a numerical failure)."""


def lyapunov_factors(X: NDArray, Y: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """M, N with ``N M' = I - X Y``, the factorisation :func:`synthesis.lmi.reconstruct_vertex` needs.

    Split evenly through the SVD of ``I - Y X = M N'`` (its transpose), so that M and N share
    the conditioning of I - X Y. The order matters when X and Y do not commute: with
    ``M N' = I - X Y`` instead, the reconstructed closed loop is not the one the LMI certified
    (measured: unstable, max real part +3.2e3 in scaled time, on a vertex in non-balanced
    coordinates). In the coordinates :func:`synthesize` uses, X and Y are diagonal up to
    round-off and both orders agree.
    """
    U, sv, Vt = np.linalg.svd(np.eye(X.shape[0]) - Y @ X)
    return U * np.sqrt(sv), Vt.T * np.sqrt(sv)


def _closed_loop_lyapunov(X: NDArray, Y: NDArray, M: NDArray, N: NDArray) -> NDArray[np.float64]:
    """The closed-loop Lyapunov matrix of the change of variables: X_cl Pi_1 = Pi_2 (Scherer et al. 1997).

    Pi_1 = [[Y, I], [M', 0]], Pi_2 = [[I, X], [0, N']] for the factorisation N M' = I - X Y
    of :func:`lyapunov_factors`; states ordered [plant, controller].
    """
    k = X.shape[0]
    I, Z = np.eye(k), np.zeros((k, k))
    Pi1 = np.block([[Y, I], [M.T, Z]])
    Pi2 = np.block([[I, X], [Z, N.T]])
    X_cl = np.linalg.solve(Pi1.T, Pi2.T).T
    return (X_cl + X_cl.T) / 2
