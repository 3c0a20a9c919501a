"""``lpvsyn``: rate-bounded (or quadratic) H-inf output-feedback synthesis for a gridded LPV plant.

The route, as in LPVTools' ``lpvsyn`` with its default ``BackOff`` method:

1. The smallest level g_min of the synthesis LMIs (``synthesis.lpv.lmis``): g is a variable of
   the same SDP, minimised in one solve and re-checked by eigenvalues. If the solver's optimum
   fails that check, a bisection on the fixed-level problem from there (``SynthesisOptions``'
   bisection of ``synthesis.lpv.bisection``) finds it instead.
2. Back-off: at g = ``backoff`` x g_min, the solution that maximises the smallest eigenvalue of
   [R, I; I, S] (the best-conditioned I - S R), so that the controller is well conditioned.
3. The controller at every grid point by explicit formulas from R(rho), S(rho) (``lmis.reconstruct_explicit``,
   as LPVTools), smooth in rho so that its matrices interpolate; one small SDP per grid point
   (``lmis.reconstruct``) for the quadratic problem and where the formulas do not apply. Rate independent
   when R is constant
   (``constant_R=True``, or the quadratic problem).

``gamma`` of the result is the certified level of the controller (the back-off level);
``gamma_min`` is what LPVTools calls ``Info.MinGamma``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from rt_core.schedule import PiecewiseAffine
from synthesis.lpv.bisection import LevelFailed, NoFeasibleLevel, first_backoff, smallest_level
from synthesis.lpv.core import SolverChoice, SynthesisError, Vertex, lyapunov_factors, rs_balancing
from synthesis.lpv.lmis import Basis, GridController, reconstruct, reconstruct_explicit, solve_synthesis_lmi
from synthesis.lpv.system import GridInterpolant, GriddedLPV, LPVError, diagonal_scaling
from synthesis.lpv.small_sdp import one_blas_thread

__all__ = ["lpvsyn", "controller_on", "min_gamma", "lti_lower_bound", "LPVSynResult", "LPVController", "DEFAULT_BACKOFF"]

#: LPVTools' tutorial uses 1.02; its default is 1.15. The back-off buys the controller's conditioning.
DEFAULT_BACKOFF = 1.02
_NAMES = ("A", "A_rate", "B", "C", "D")


@dataclass(frozen=True)
class LPVController:
    """A controller on the grid ``rho``: ``x_K' = (A + rho_dot A_rate) x_K + B y``, ``u = C x_K + D y``.

    Between grid points the matrices are interpolated linearly (:meth:`at`); a gridded design is
    certified at the grid points (``lpvnorm`` on a denser grid measures in between).

    Several parameters: ``rho`` (N, p), ``A_rate`` (N, n_K, n_K, p) and ``A_K = A + sum_j rho_dot_j
    A_rate[..., j]``; between the points of a tensor grid the matrices are interpolated multilinearly
    (:class:`synthesis.lpv.system.GridInterpolant`); scattered points are evaluated at the points only.
    """

    rho: NDArray[np.float64]
    A: NDArray[np.float64]
    B: NDArray[np.float64]
    C: NDArray[np.float64]
    D: NDArray[np.float64]
    A_rate: NDArray[np.float64]
    name: str = "rho"

    @property
    def n_states(self) -> int:
        return self.A.shape[1]

    @property
    def rate_dependent(self) -> bool:
        return bool(np.any(self.A_rate))

    @property
    def n_params(self) -> int:
        return 1 if np.ndim(self.rho) == 1 else np.shape(self.rho)[1]

    def at(self, rho, rate=0.0) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """(A_K, B_K, C_K, D_K) at parameter value ``rho`` and rate ``rate`` (d rho/dt).

        One parameter: numbers, the knots interpolated piecewise affinely (the runtime's rule, extrapolated
        with the end segment outside the grid). Several: p values each (a rate of 0 may be given as the
        number 0), multilinear on a tensor grid; scattered points only at the points themselves
        (:class:`LPVError` elsewhere, naming what is accepted)."""
        if self.n_params > 1:
            nu = np.zeros(self.n_params) + np.asarray(rate, dtype=float)
            if nu.shape != (self.n_params,):
                raise LPVError(f"rate: expected {self.n_params} values (d rho_j/dt) or 0, got shape {np.shape(rate)}")
            A, A_rate, B, C, D = self._grid.at(rho, _NAMES)
            if A_rate.ndim == 2:  # stored (N, n_K, n_K): a rate-independent controller only
                if np.any(A_rate):
                    raise LPVError(f"A_rate: expected shape (N, n_K, n_K, p) for p = {self.n_params} parameters, "
                                   f"got {np.shape(self.A_rate)}")
                return A, B, C, D
            return A + A_rate @ nu, B, C, D
        if len(self.rho) == 1:
            A, A_rate, B, C, D = (getattr(self, k)[0] for k in _NAMES)
        else:
            A, A_rate, B, C, D = self._schedule.at(float(np.asarray(rho, dtype=float).reshape(())), _NAMES)
        return A + float(np.asarray(rate, dtype=float).reshape(())) * A_rate, B, C, D

    @functools.cached_property
    def _grid(self) -> GridInterpolant:
        return GridInterpolant(self.rho, {k: getattr(self, k) for k in _NAMES})

    @functools.cached_property
    def _schedule(self) -> PiecewiseAffine:
        return PiecewiseAffine.through(self.rho, [{k: getattr(self, k)[i] for k in _NAMES} for i in range(len(self.rho))])

    def to_control(self, rho: float, rate: float = 0.0):
        """The frozen controller at ``rho`` (and ``rate``) as a python-control ``StateSpace``."""
        import control

        return control.ss(*self.at(rho, rate))

    @classmethod
    def from_grid(cls, rho: NDArray, k: GridController, name: str = "rho") -> "LPVController":
        return cls(rho=np.asarray(rho, dtype=float), A=k.A, B=k.B, C=k.C, D=k.D, A_rate=k.A_rate, name=name)


@dataclass
class LPVSynResult:
    """What :func:`lpvsyn` found."""

    gamma: float            # certified level of ``controller`` (the back-off level)
    gamma_min: float        # smallest level of the LMIs found (LPVTools' Info.MinGamma)
    status: str             # "optimal", "verified_inaccurate" (accepted after the eigenvalue check)
    controller: LPVController
    backoff_used: float
    quadratic: bool
    constant_R: bool
    residuals: tuple        # largest closed-loop BRL eigenvalue per grid point (< 0)
    coupling_margin: float  # smallest eigenvalue of [R, alpha I; alpha I, S] at the design level
    gamma_lti: float = float("nan")  # largest frozen-rho LTI optimum on the grid (hinfsyn): a lower bound
    seconds: dict = field(default_factory=dict)
    log: list = field(default_factory=list)
    lyapunov: dict = field(default_factory=dict, repr=False)  # R_k, S_k, M, the bases: for analysis and tests

    @property
    def n_states(self) -> int:
        return self.controller.n_states

    def summary(self) -> dict:
        return {"gamma": self.gamma, "gamma_min": self.gamma_min, "gamma_lti": self.gamma_lti, "status": self.status,
                "seconds": self.seconds.get("total"), "seconds_by_stage": dict(self.seconds),
                "n_states": self.n_states, "backoff": self.backoff_used, "quadratic": self.quadratic,
                "constant_R": self.constant_R, "rate_dependent_controller": self.controller.rate_dependent,
                "coupling_margin": self.coupling_margin, "max_brl_residual": max(self.residuals),
                "grid": self.controller.rho.tolist(), "solves": self.log}


def _normalised(parts: list[Vertex]) -> tuple[list[Vertex], list[NDArray], list[NDArray]]:
    """Controls and measurements rescaled so that D12 has orthonormal columns and D21 orthonormal rows.

    ``u = T_u u~``, ``y~ = T_y y`` at each grid point (LPVTools' ``orthog4syn`` does the same): the
    closed loops are the same set, and the LMIs' null-space bases no longer mix states and outputs
    at ratios like 1 : 2800 (the Wu et al. example's D12 = I/280 made Clarabel stop with a numerical
    error at its first iteration, measured). The controller found for the rescaled plant is
    ``K = T_u K~ T_y``.
    """
    out, T_u, T_y = [], [], []
    for i, v in enumerate(parts):
        U, sv, Vt = np.linalg.svd(v.D12, full_matrices=False)
        if v.D12.shape[0] < v.D12.shape[1] or sv.min() <= 1e-12 * max(1.0, sv.max()):
            raise LPVError(f"D12 at grid point {i} has rank < n_u = {v.D12.shape[1]} (singular values {sv.tolist()}): "
                           f"every control must reach the performance outputs z (weight the controls)")
        U2, sv2, V2t = np.linalg.svd(v.D21, full_matrices=False)
        if v.D21.shape[1] < v.D21.shape[0] or sv2.min() <= 1e-12 * max(1.0, sv2.max()):
            raise LPVError(f"D21 at grid point {i} has rank < n_y = {v.D21.shape[0]} (singular values "
                           f"{sv2.tolist()}): every measurement needs noise from w (add a sensor noise input)")
        Tu = Vt.T / sv
        Ty = (U2 / sv2).T
        T_u.append(Tu)
        T_y.append(Ty)
        out.append(Vertex(A=v.A, B1=v.B1, B2=v.B2 @ Tu, C1=v.C1, C2=Ty @ v.C2, D11=v.D11, D12=v.D12 @ Tu,
                          D21=Ty @ v.D21))
    return out, T_u, T_y


def _state_scaling(parts: list[Vertex]) -> NDArray[np.float64]:
    """Diagonal state similarity (x = T x~, powers of 2) that balances |A|, |B|, |C| over the grid.

    The closed loops and the synthesis' optimum do not depend on the plant's state coordinates, but the
    conic solver does: on the Wu et al. example (states from a pole at -1000 to one at -0.2) Clarabel's
    minimising solve stalled at 1.110 unscaled and reached 0.914 (certified) scaled, measured. The
    controller's matrices do not depend on it either (its input and output are u and y); the Lyapunov
    matrices R, S of the result are in the scaled coordinates (``lyapunov["T"]`` includes it).
    """
    d = diagonal_scaling([(v.A, np.hstack([v.B1, v.B2]), np.vstack([v.C1, v.C2])) for v in parts])
    return np.diag(d)


def _distinct_points(plant: GriddedLPV) -> tuple[list[int], list[int]]:
    """(grid points with distinct data, for each grid point the position of its twin in that list).

    Two grid points whose plant matrices, basis values and basis derivatives agree to 1e-12 (relative;
    1e-14 absolute) impose the same LMIs: a periodic parameter gridded over a full period (the Wu et
    al. example: rho = -pi and pi, where sin differs by 2e-16) has one. They are solved once; the controller is the same at both.
    """
    keep: list[int] = []
    where: list[int] = []
    data = [np.concatenate([plant.A[i].ravel(), plant.B[i].ravel(), plant.C[i].ravel(), plant.D[i].ravel(),
                            plant.basis[i], plant.basis_deriv[i].ravel()]) for i in range(plant.n_points)]
    for i, d in enumerate(data):
        for j, k in enumerate(keep):
            if np.allclose(d, data[k], rtol=1e-12, atol=1e-14):
                where.append(j)
                break
        else:
            where.append(len(keep))
            keep.append(i)
    return keep, where


def _unscaled(k: GridController, T_u: list[NDArray], T_y: list[NDArray]) -> GridController:
    """The controller of the plant before :func:`_normalised`: B_K T_y, T_u C_K, T_u D_K T_y."""
    B = np.stack([Bk @ Ty for Bk, Ty in zip(k.B, T_y)])
    C = np.stack([Tu @ Ck for Ck, Tu in zip(k.C, T_u)])
    D = np.stack([Tu @ Dk @ Ty for Dk, Tu, Ty in zip(k.D, T_u, T_y)])
    return dataclasses.replace(k, B=B, C=C, D=D)


class LPVInfeasible(SynthesisError):
    """The synthesis LMIs are infeasible: the solver returned a certificate of infeasibility (a verdict, not a
    numerical failure). ``status`` is "infeasible"; ``certificate_radius``: the certificate excludes every
    solution whose entries (R, S and the level) are below it in magnitude (NaN when the solver is reached
    through cvxpy, whose certificate is the solver's own)."""

    status = "infeasible"

    def __init__(self, message: str, certificate_radius: float = float("nan")):
        super().__init__(message)
        self.certificate_radius = float(certificate_radius)


def _problem_name(bR, bS) -> str:
    if bR.constant and bS.constant:
        return "quadratic"
    return "rate-bounded (constant R)" if bR.constant else "rate-bounded"


def _radius_text(radius: float, what: str) -> str:
    return f"; it excludes every solution whose entries, {what}, are below {radius:.2g} in magnitude" \
        if math.isfinite(radius) else ""


def _feasible(parts, bR, bS, rates, g, beta_max, choice, log):
    sol = solve_synthesis_lmi(parts, bR, bS, rates, g, beta_max=beta_max, solver=choice)
    log.append({"stage": "feasibility", "gamma": g, "status": sol.status, "feasible": sol.feasible,
                "seconds": sol.seconds, **({"certificate_radius": sol.certificate_radius} if sol.infeasible else {})})
    return sol


def _min_gamma(parts, bR, bS, rates, plant, choice, beta_max, gamma_rtol, say, log, seconds, points=None,
               confirm=False):
    """(gamma_min, its solution, the LTI bound): a lower bound from the frozen LTI problems, an upper one
    from one minimising solve. Its level is taken when the eigenvalue check certifies it; with
    ``confirm`` (or when the solve was not accepted) the fixed-level problem runs between the bounds
    (:func:`synthesis.lpv.bisection.smallest_level`): a certified minimum is confirmed by one check at
    level / (1 + gamma_rtol)."""
    t0 = time.perf_counter()
    lo = lti_lower_bound(plant, points)
    seconds["lti_bound"] = time.perf_counter() - t0
    say(f"frozen LTI lower bound {lo:.5g}; minimising gamma", 0.05)
    first = solve_synthesis_lmi(parts, bR, bS, rates, None, beta_max=beta_max, solver=choice)
    log.append({"stage": "min_gamma", "gamma": first.gamma, "status": first.status, "feasible": first.feasible,
                "seconds": first.seconds, "build_seconds": first.build_seconds,
                **({"certificate_radius": first.certificate_radius} if first.infeasible else {})})
    if first.feasible and (first.status == "optimal" or not confirm):
        return first.gamma, first, lo
    if first.infeasible:  # the level is a variable of this problem: no level works, nothing to bisect
        raise LPVInfeasible(f"lpvsyn: the {_problem_name(bR, bS)} LMIs are infeasible at every level: the solver "
                            f"returned a certificate of infeasibility (level free"
                            f"{_radius_text(first.certificate_radius, 'the level included')})",
                            first.certificate_radius)
    start = first.gamma if math.isfinite(first.gamma) and first.gamma > lo else max(2 * lo, 1.0)
    try:
        b = smallest_level(lambda g: _feasible(parts, bR, bS, rates, g, beta_max, choice, log), rtol=gamma_rtol,
                           first=first, start=start, lo=lo, step=2.0, max_solves=40, say=say)
    except NoFeasibleLevel as exc:
        last = log[-1]
        if last["status"] == "infeasible":  # feasible at g means feasible above g: every level up to it fails
            radius = last.get("certificate_radius", float("nan"))
            raise LPVInfeasible(f"lpvsyn: the {_problem_name(bR, bS)} LMIs are infeasible at every level up to "
                                f"{last['gamma']:.3g}: the solver returned a certificate of infeasibility at that "
                                f"level{_radius_text(radius, 'R and S')} ({exc})", radius) from None
        raise SynthesisError(f"lpvsyn: {exc}; last: {last}") from None
    return b.hi, b.best, lo


def min_gamma(plant: GriddedLPV, *, quadratic: bool = False, constant_R: bool = False, solver: str = "dense",
              eps: float = 1e-6, beta_max: float = 1e6, gamma_rtol: float = 0.01,
              confirm_minimum: bool = False) -> tuple[float, float]:
    """(gamma_min, frozen LTI bound) of :func:`lpvsyn`'s first stage, without the controller."""
    keep, _ = _distinct_points(plant)
    parts, _, _ = _normalised(plant.partitions())
    T_x = _state_scaling(parts)
    parts = [parts[i].transformed(T_x) for i in keep]
    bR, bS = (b.take(keep) for b in bases_of(plant, quadratic, constant_R))
    rates = (0.0,) if bS.constant and bR.constant else plant.rates
    g, _, lo = _min_gamma(parts, bR, bS, rates, plant, SolverChoice(solver, eps, robust_kkt=True), beta_max,
                          gamma_rtol, lambda m, f: None, [], {}, keep, confirm_minimum)
    return g, lo


def lti_lower_bound(plant: GriddedLPV, points: Sequence[int] | None = None) -> float:
    """max over the grid (or ``points``) of python-control's hinfsyn optimum: no LPV level can be below it
    (0 if unavailable)."""
    import control

    best = 0.0
    with one_blas_thread():  # slycot's sb10ad on one BLAS thread: 3 s instead of 8-10 s beside a busy core (measured)
        for i in (range(plant.n_points) if points is None else points):
            try:
                _, _, g, _ = control.hinfsyn(plant.frozen(i), plant.n_y, plant.n_u)
            except Exception:  # hinfsyn's own assumptions (e.g. a stabilisability test) are not ours: no bound
                continue
            if math.isfinite(float(g)):
                best = max(best, float(g))
    return best


def controller_on(result: LPVSynResult, plant: GriddedLPV, *, levels: tuple[float, ...] = (1.0, 1.05, 1.1, 1.25, 1.5, 2.0)
                  ) -> tuple[LPVController, NDArray[np.float64]]:
    """The controller of ``result`` with its knots at the grid points of ``plant`` (e.g. a denser grid).

    ``plant`` is the same LPV plant on another grid, with its basis values there (build it with the
    same function and basis). R(rho), S(rho) are the synthesis' own, evaluated on the new grid's basis
    values, and each point gets the controller of the route ``result`` took
    (:func:`synthesis.lpv.lmis.reconstruct_explicit`, the default: formulas, no solve; or the per-point
    SDP of :func:`synthesis.lpv.lmis.reconstruct`) at the design level, or at the first of ``levels`` x
    gamma where the closed-loop BRL still holds (between the design's grid points the gridded LMIs need
    not hold at gamma itself). At the design's own grid points the knots are the design's controller.
    This is knot refinement: :meth:`LPVController.at` interpolates the knots linearly, as the runtime
    does, and a denser set of knots follows R(rho), S(rho) and the plant more closely (docs/lpv.md).

    Returns ``(controller, level per point)``; the level is the closed loop's certified frozen bound
    there. Raises SynthesisError naming the first point where no level works (refine the design grid).
    """
    ly = result.lyapunov
    if not ly["basis_S"].constant and plant.n_basis != ly["basis_S"].k:
        raise LPVError(f"plant has {plant.n_basis} basis functions, the design {ly['basis_S'].k}")
    parts, T_u, T_y = _normalised(plant.partitions())
    T = ly["T"]
    bR, bS = bases_of(plant, result.quadratic, result.constant_R)
    rates = ly["rates"]
    choice = SolverChoice("clarabel", 1e-6, robust_kkt=True)
    explicit = ly.get("controller_route", "explicit") == "explicit"
    ks, used = [], []
    for i, v in enumerate(parts):
        one_R = Basis(bR.values[i:i + 1], bR.derivs[i:i + 1])
        one_S = Basis(bS.values[i:i + 1], bS.derivs[i:i + 1])
        for f in levels:
            try:
                if explicit:
                    ks.append(reconstruct_explicit([v.transformed(T)], one_R, one_S, rates, f * result.gamma,
                                                   ly["R"], ly["S"]))
                else:
                    ks.append(reconstruct([v.transformed(T)], one_R, one_S, rates, f * result.gamma, ly["R"], ly["S"],
                                          ly["M"], solver=choice))
                used.append(f * result.gamma)
                break
            except RuntimeError:
                continue
        else:
            raise SynthesisError(f"controller_on: no controller up to {levels[-1]} x gamma at {plant.point_text(i)}: "
                                 f"the design does not hold there; refine the design grid")
    k = GridController(A=np.concatenate([c.A for c in ks]), B=np.concatenate([c.B for c in ks]),
                       C=np.concatenate([c.C for c in ks]), D=np.concatenate([c.D for c in ks]),
                       A_rate=np.concatenate([c.A_rate for c in ks]), residuals=tuple(r for c in ks for r in c.residuals),
                       statuses=tuple(st for c in ks for st in c.statuses), seconds=sum(c.seconds for c in ks))
    return LPVController.from_grid(plant.rho, _unscaled(k, T_u, T_y), plant.name), np.array(used)


def bases_of(plant: GriddedLPV, quadratic: bool, constant_R: bool) -> tuple[Basis, Basis]:
    """(basis of R, basis of S) for a synthesis on ``plant``."""
    N, p = plant.n_points, plant.n_params
    bS = Basis.constant_on(N, p) if quadratic or plant.quadratic else Basis(plant.basis, plant.basis_deriv)
    bR = Basis.constant_on(N, p) if constant_R or bS.constant else bS
    return bR, bS


def lpvsyn(plant: GriddedLPV, *, quadratic: bool = False, backoff: float = DEFAULT_BACKOFF,
           backoff_retry: tuple[float, ...] = (1.1, 1.5), constant_R: bool = False, solver: str = "dense",
           eps: float = 1e-6, beta_max: float = 1e6, gamma_rtol: float = 0.01, confirm_minimum: bool = False,
           progress: Callable[[str, float], None] | None = None) -> LPVSynResult:
    """Rate-bounded (default) or quadratic (``quadratic=True``) H-inf synthesis on the plant's grid.

    Parameters
    ----------
    plant
        The generalised plant (controls last ``n_u`` inputs, measurements last ``n_y`` outputs, D22 = 0),
        its rate bounds and the basis of the Lyapunov matrices.
    quadratic
        Ignore the basis and the rate bound: one Lyapunov matrix, arbitrarily fast rho(t).
    backoff
        The design level is ``backoff * gamma_min`` (>= 1; LPVTools' BackOffFactor). Then each of
        ``backoff_retry`` if the controller reconstruction fails at a level.
    constant_R
        Keep R (the matrix of the LMI projected on the control null space) constant: the controller
        then does not depend on d rho/dt. Default False: R and S share the plant's basis, as in
        LPVTools, and the controller's A depends affinely on the rate.
    solver, eps
        ``"dense"`` (default: ``synthesis.lpv.small_sdp``'s interior-point method on the dense problem; on the
        Wu et al. example 6.5 s for gamma 0.9234, where Clarabel through cvxpy took 11 s for 0.9325,
        measured), ``"clarabel"`` or ``"scs"`` (through cvxpy); margin on the strict LMIs.
    beta_max
        Bound on R and S (X, Y in LPVTools, which bounds them by 1e6 too).
    gamma_rtol
        Relative tolerance of the fallback bisection, when the minimising solve is not accepted.
    confirm_minimum
        Also when the minimising solve is accepted but not "optimal" (Clarabel's "AlmostSolved"), check
        the level gamma_min / (1 + gamma_rtol) and bisect on if it is feasible. Default False: the
        certified minimiser's level is gamma_min. On the Wu et al. example that check took 3.9 s and
        ended in "error" (measured), which confirms nothing; the controller's level (the back-off) is
        certified either way.

    Raises
    ------
    LPVInfeasible
        (a SynthesisError, ``status`` "infeasible") When the solver proves the LMIs infeasible: the
        minimising solve (the level a variable: no level works), or the highest level the search tried.
    SynthesisError
        When no level up to 1e6 is shown feasible otherwise, or the controller cannot be reconstructed at
        any back-off.
    """
    if not (math.isfinite(backoff) and backoff >= 1.0) or any(not b >= 1.0 for b in backoff_retry):
        raise ValueError(f"backoff: expected a number >= 1, got {backoff} (retries {backoff_retry})")
    say = progress or (lambda msg, frac: None)
    choice = SolverChoice(solver, eps, robust_kkt=True)
    t_all = time.perf_counter()
    keep, where = _distinct_points(plant)
    parts, T_u, T_y = _normalised(plant.partitions())
    T_x = _state_scaling(parts)
    parts = [parts[i].transformed(T_x) for i in keep]  # the LMIs on the distinct grid points
    bR_all, bS_all = bases_of(plant, quadratic, constant_R)
    bR, bS = bR_all.take(keep), bS_all.take(keep)
    rates = (0.0,) if bS.constant and bR.constant else plant.rates
    seconds: dict[str, float] = {}
    log: list[dict] = []

    def feasible(g: float):
        return _feasible(parts, bR, bS, rates, g, beta_max, choice, log)

    # 1. the smallest level
    t0 = time.perf_counter()
    g_min, best, lo = _min_gamma(parts, bR, bS, rates, plant, choice, beta_max, gamma_rtol, say, log, seconds,
                                 keep, confirm_minimum)
    seconds["min_gamma"] = time.perf_counter() - t0
    say(f"gamma_min = {g_min:.5g}", 0.5)

    # 2-3. back-off and controller
    t0 = time.perf_counter()
    def attempt(b: float) -> dict:
        g_d = b * g_min
        design = solve_synthesis_lmi(parts, bR, bS, rates, g_d, beta_max=beta_max, maximize_coupling=True,
                                     solver=choice)
        log.append({"stage": "backoff", "gamma": g_d, "status": design.status, "feasible": design.feasible,
                    "seconds": design.seconds, "coupling_margin": design.coupling_margin})
        if not design.feasible:  # the maximisation was not accepted: any feasible point at this level
            design = feasible(g_d)
        if not design.feasible:
            raise LevelFailed(f"the LMIs at {g_d:.5g} were not solved ({design.status})")
        # reconstruct where R and S are equal and diagonal at the middle grid point (the beam's route does
        # the same): M and N then share the conditioning of I - S R evenly
        mid = where[plant.n_points // 2]
        T, _ = rs_balancing(bR.at(design.R, mid), bS.at(design.S, mid))
        Ti = np.linalg.inv(T)
        parts_b = [v.transformed(T) for v in parts]
        R_b = tuple(Ti @ R @ Ti.T for R in design.R)
        S_b = tuple(T.T @ S @ T for S in design.S)
        M, _ = lyapunov_factors(bS.at(S_b, mid), bR.at(R_b, mid))
        t1 = time.perf_counter()
        try:  # explicit formulas: smooth in rho, so the matrices can be interpolated (docs/lpv.md)
            if bR.constant and bS.constant:
                # quadratic: lpvnorm's margins (1e-7) certified the explicit controller of the 2-point Wu example at
                # only 2.815 = 1.135 x its level (2.4957 with margin 1e-9), the per-point SDP's at 2.4987 (measured)
                raise RuntimeError("quadratic problem: the per-point SDP")
            ctrl, route = reconstruct_explicit(parts_b, bR, bS, rates, g_d, R_b, S_b), "explicit"
            log.append({"stage": "controller", "route": route, "gamma": g_d, "seconds": ctrl.seconds})
        except RuntimeError as exc:  # e.g. ||D11|| >= gamma: one small SDP per grid point instead
            log.append({"stage": "controller", "route": "explicit", "gamma": g_d, "failed": str(exc)})
            try:
                ctrl, route = reconstruct(parts_b, bR, bS, rates, g_d, R_b, S_b, M, solver=choice), "per-point SDP"
                log.append({"stage": "controller", "route": route, "gamma": g_d, "seconds": ctrl.seconds})
            except RuntimeError as exc2:
                raise LevelFailed(f"{exc}; {exc2}") from None
        finally:
            seconds["reconstruction"] = time.perf_counter() - t1
        return dict(g_d=g_d, design=design, T=T, R_b=R_b, S_b=S_b, M=M, ctrl=ctrl, route=route)

    b, got = first_backoff((backoff, *backoff_retry), attempt, what="lpvsyn: no controller")
    g_d, design, T, R_b, S_b, M, ctrl, route = (got[k] for k in ("g_d", "design", "T", "R_b", "S_b", "M", "ctrl",
                                                                  "route"))
    ctrl = ctrl.take(where)  # back on every grid point
    seconds["backoff"] = time.perf_counter() - t0 - seconds.get("reconstruction", 0.0)
    seconds["total"] = time.perf_counter() - t_all
    say(f"controller at gamma = {g_d:.5g}", 1.0)
    statuses = {design.status, best.status, *(st for st in ctrl.statuses if st != "explicit")}  # formulas: no solver
    return LPVSynResult(
        gamma=g_d, gamma_min=g_min, status="optimal" if statuses == {"optimal"} else "verified_inaccurate",
        controller=LPVController.from_grid(plant.rho, _unscaled(ctrl, T_u, T_y), plant.name), backoff_used=b,
        quadratic=bS.constant and bR.constant, constant_R=bR.constant, residuals=ctrl.residuals,
        coupling_margin=float(design.coupling_margin), seconds=seconds, log=log, gamma_lti=lo,
        lyapunov={"R": R_b, "S": S_b, "M": M, "T": T_x @ T, "basis_R": bR_all, "basis_S": bS_all, "rates": rates,
                  "P_cl": ctrl.P_cl, "controller_route": route})
