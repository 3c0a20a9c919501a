"""Gain-scheduled H-infinity synthesis of the paper's controller (section 4.3).

Two formulations share the route below. ``SynthesisOptions.load_rate_N_per_s = None`` is the
paper's: quadratic performance for arbitrarily fast F_x(t), one Lyapunov matrix, vertex
controllers interpolated affinely. A number (the default, 1e5 N/s) bounds |dF_x/dt|: the
Lyapunov matrix S is affine in the load, the LMIs hold on ``rate_grid`` loads, bisection and
back-off (``rate_backoff``) run on that problem, and step 6 gives one controller per grid load,
scheduled piecewise affinely between them (:func:`_synthesize_rate_bounded`, docs/synthesis.md).

The numerical route, in order (each step's reason in its comment; steps 4-6 as written are the
arbitrary-rate ones):

1. Weighted generalised plant at the two vertices F_x,min and F_x,max (``synthesis.genplant``).
2. Frequency scaling s = omega_0 s~ (default omega_0 = 2 pi 400 rad/s, the weights' corner):
   brings the filter poles (~1.4e4 rad/s) and the buckling mode to O(1); the H-inf norm
   is invariant. Measurement scaling y~ = y / |W_n(inf)| so that D21 has unit norm.
3. One common state coordinate system for both vertices: the balanced realisation of the
   scaled plant at F_x,min (stable there), states with Hankel singular values below
   ``hsv_rtol`` times the largest dropped. The same transformation at both vertices keeps
   A(F_x) affine.
4. Bisection on gamma over the feasibility problem :func:`synthesis.lmi.solve_rs`
   (Clarabel answers fixed-gamma feasibility cleanly where minimising gamma ends
   inaccurate). A solver failure counts as "not shown feasible".
5. Back-off: gamma_design = ``backoff`` x gamma_bisection (then each of ``backoff_retry`` if the
   design-level LMI fails; the one used is ``SynthesisResult.backoff_used``), solved again in the coordinates
   that balance the bisection's R and S against each other, with ``R S >= alpha^2`` and
   ``R, S <= beta``: this keeps I - X Y well conditioned for the reconstruction.
6. Vertex controllers from :func:`synthesis.lmi.reconstruct_vertex` with common X, Y, M, N,
   so that K(F_x) is their affine interpolation (eq. 48).
7. Back to physical units: u (V) = K(F_x, s) y (V), time in s.

Every accepted LMI solution is re-checked with numpy eigenvalues; ``beamctl verify``
then checks the result against the unreduced plant without trusting any of this.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray
import scipy.linalg

from synthesis.lpv.bisection import LevelFailed, NoFeasibleLevel, first_backoff, smallest_level
from synthesis.discretize import affine_through
from synthesis.genplant import GeneralizedPlant, Vertex, build_generalized_plant
from synthesis.lmi import (RECONSTRUCTIONS, RSSolution, SolverChoice, VertexController, reconstruct_rate_bounded, reconstruct_vertex,
                           rs_balancing, solve_rs, solve_rs_rate_bounded)
from synthesis.params import DEFAULT_LOAD_RATE_N_PER_S, DesignParams
from synthesis.lpv.core import SynthesisError, _closed_loop_lyapunov, lyapunov_factors  # noqa: F401  (the toolbox's)

__all__ = ["SynthesisOptions", "SynthesisResult", "SynthesisError", "synthesize", "design_coordinates", "bisect_gamma",
           "balanced_truncation_transform", "lyapunov_factors", "DEFAULT_LOAD_RATE_N_PER_S"]


@dataclass(frozen=True)
class SynthesisOptions:
    """Numerical settings of :func:`synthesize` (defaults are the ones the shipped controller uses)."""

    solver: str = "clarabel"
    eps: float = 1e-6            # margin on strict LMIs (solver tolerances are 1e-8)
    omega_0: float = 2 * math.pi * 400.0   # rad/s, frequency scaling
    hsv_rtol: float = 1e-5       # drop states with Hankel singular value < hsv_rtol * largest
    gamma_start: float = 1.0     # first gamma tried by the bracketing search
    gamma_rtol: float = 0.01     # bisection stops when hi/lo < 1 + gamma_rtol
    max_bisections: int = 30     # definite bound on the number of feasibility solves in bisection
    backoff: float = 1.15        # gamma_design = backoff * gamma_bisection (closer to the optimum: more damping of
                                 # the truth plant's third mode, measured; see docs/synthesis.md)
    backoff_retry: tuple[float, ...] = (1.5,)  # tried in order when the design-level LMI fails at ``backoff``
    alpha: float = 1.2           # R S >= alpha^2 I at the design gamma
    beta_max: float = 1e6        # bound on R, S during bisection (balanced coordinates)
    beta_interior: tuple[float, ...] = (1e4, 1e5, 1e6)  # bounds tried for the interior solution
    beta_design: tuple[float, ...] = (1e3, 3e3, 1e4, 3e4, 1e5, 1e6)  # bounds tried, in order, with alpha
    # A number (default 1e5 N/s): |dF_x/dt| <= load_rate_N_per_s, Lyapunov matrix affine in F_x, LMIs
    # on ``rate_grid`` equally spaced loads; the controller is scheduled piecewise-affinely on those
    # loads. The paper's step has a peak rate of 5.5e4 N/s, its ramp 20 N/s (docs/synthesis.md).
    # None: quadratic performance for arbitrarily fast F_x(t), one Lyapunov matrix, one affine
    # controller (the paper's formulation, ~5x more conservative here).
    load_rate_N_per_s: float | None = DEFAULT_LOAD_RATE_N_PER_S
    rate_grid: int = 7           # loads of the gridded LMIs = knots of the exported schedule (>= 2)
    # back-offs tried in order by the rate-bounded branch: its controller LMI (SGC variables affine
    # in the load, both rate signs) fails closer to the optimum (measured: Clarabel "error" at 1.15)
    rate_backoff: tuple[float, ...] = (1.5, 2.0, 3.0)
    # bounded-rate route: the level minimised in one solve (Clarabel with its robust KKT settings; the
    # defaults end in "error" on this problem, measured), instead of bracketing from gamma_start: 1 solve
    # instead of 11 on the defaults (measured); False: the bracketing search only
    minimise_gamma: bool = True
    # with minimise_gamma: also check level / (1 + gamma_rtol), and bisect on if it is feasible. On the
    # defaults that check took 6.9 s and ended in "error" (confirms nothing; measured), so it is off
    confirm_minimum: bool = False
    # bounded-rate route: the controller reconstruction's objective, the largest ||A_K(lam_i)|| over the grid
    # in the spectral norm (the dense solver, 13.9 s on the defaults) or the Frobenius norm (Clarabel, 49 s:
    # the shipped controller_default.npz's); synthesis.lmi.reconstruct_rate_bounded, docs/synthesis.md
    reconstruction: str = "spectral"
    # bounded-rate route: knots added (halving the segments whose proof fails, the controller evaluated by
    # the reconstruction formula there) until the BRL at ``certify_level`` x gamma is proven for every load
    # with the controller the runtime evaluates (affine between knots; synthesis.lpv.certificate), up to
    # ``max_knots``; False: the knots are the rate grid's
    refine_knots: bool = True
    certify_level: float = 1.01
    max_knots: int = 33

    def __post_init__(self) -> None:
        if self.backoff < 1.0 or any(b < 1.0 for b in self.backoff_retry):
            raise ValueError(f"backoff and backoff_retry must be >= 1, got {self.backoff}, {self.backoff_retry}")
        if not self.rate_backoff or any(b < 1.0 for b in self.rate_backoff):
            raise ValueError(f"rate_backoff must be a non-empty list of numbers >= 1, got {self.rate_backoff}")
        if self.alpha < 1.0:
            raise ValueError(f"alpha must be >= 1, got {self.alpha}")
        if not 0 < self.hsv_rtol < 1:
            raise ValueError(f"hsv_rtol must be in (0, 1), got {self.hsv_rtol}")
        SolverChoice(self.solver, self.eps)  # validates solver name and eps
        if self.reconstruction not in RECONSTRUCTIONS:
            raise ValueError(f"reconstruction must be one of {RECONSTRUCTIONS}, got {self.reconstruction!r}")
        if self.load_rate_N_per_s is not None and not (math.isfinite(self.load_rate_N_per_s)
                                                       and self.load_rate_N_per_s > 0):
            raise ValueError(f"load_rate_N_per_s must be a finite number > 0 N/s (or None: arbitrary rate), "
                             f"got {self.load_rate_N_per_s}")
        if isinstance(self.rate_grid, bool) or not isinstance(self.rate_grid, int) or self.rate_grid < 2:
            raise ValueError(f"rate_grid must be an integer >= 2 loads, got {self.rate_grid!r}")


@dataclass
class SynthesisResult:
    """What :func:`synthesize` found. Controller matrices are per vertex, physical units (s, V).

    ``controllers[0]`` is K at F_x_min, ``controllers[1]`` at F_x_max; K(F_x) is their affine
    interpolation. A rate-bounded result (``options.load_rate_N_per_s``) has one controller per
    knot in ``knots`` (N) instead, and K(F_x) is piecewise affine between them. ``gamma`` is the certified design level (LMI at the back-off),
    ``gamma_bisection`` the smallest level shown feasible, ``gamma_infeasible`` the largest
    shown (or left) infeasible during bisection (a lower bound of the quadratic optimum
    for this reduced plant, up to solver accuracy).
    """

    gamma: float
    gamma_bisection: float
    gamma_infeasible: float
    solver: str
    status: str
    n_channels: int
    F_x_min: float
    F_x_max: float
    controllers: list[VertexController]
    plant_order: int
    design_order: int
    hankel_singular_values: list[float]
    cond_I_minus_XY: float
    sigma_RS: tuple[float, float]
    projection: dict  # W (k x n), V (n x k): design state x_d = W x_s, x_s ~ V x_d (x_s: scaled plant state), omega_0, y_scale, X_cl
    beta_used: float
    seconds: dict[str, float] = field(default_factory=dict)
    backoff_used: float = float("nan")  # gamma / gamma_bisection: options.backoff or one of backoff_retry
    knots: list[float] = field(default_factory=list)  # loads (N) of ``controllers`` when more than the two vertices
    bisection: list[dict] = field(default_factory=list)
    options: SynthesisOptions = field(default_factory=SynthesisOptions)

    @property
    def schedule_knots(self) -> list[float]:
        """Loads (N) at which ``controllers`` are given: the vertices, or the rate-bounded grid."""
        return list(self.knots) if self.knots else [self.F_x_min, self.F_x_max]

    @property
    def order(self) -> int:
        """Number of controller states."""
        return self.controllers[0].A.shape[0]

    def affine(self) -> dict[str, NDArray[np.float64]]:
        """Eq. 48 matrices: ``A_e, A_g, ..., D_g`` with ``A_c(F_x) = A_e + F_x A_g`` (physical units).

        Only for the affine (two-vertex) result; a rate-bounded one is piecewise affine.
        """
        if len(self.controllers) != 2:
            raise ValueError(f"affine() needs the two vertex controllers, this result has {len(self.controllers)} "
                             f"knots (rate-bounded: piecewise affine)")
        k0, k1 = self.controllers
        out = {}
        for name in "ABCD":
            out[f"{name}_e"], out[f"{name}_g"] = affine_through(self.F_x_min, getattr(k0, name),
                                                                self.F_x_max, getattr(k1, name))
        return out

    def summary(self) -> dict:
        """JSON-ready summary (no matrices)."""
        return {"gamma": self.gamma, "gamma_bisection": self.gamma_bisection,
                "gamma_infeasible": self.gamma_infeasible, "solver": self.solver, "status": self.status,
                "n_channels": self.n_channels, "order": self.order, "plant_order": self.plant_order,
                "design_order": self.design_order, "cond_I_minus_XY": self.cond_I_minus_XY,
                "sigma_RS": list(self.sigma_RS), "beta_used": self.beta_used,
                "controller_norm_A": [k.norm_A for k in self.controllers],
                "backoff_used": self.backoff_used, "knots_N": self.schedule_knots,
                "load_rate_N_per_s": self.options.load_rate_N_per_s,
                "reconstruction_objective": [k.objective for k in self.controllers],
                "residuals": {"vertex_brl": [k.residual for k in self.controllers]},
                "seconds": dict(self.seconds), "bisection": list(self.bisection), "options": asdict(self.options)}


def balanced_truncation_transform(v: Vertex) -> tuple[NDArray, NDArray]:
    """Balancing similarity of a stable vertex from its gramians over all inputs and outputs.

    Square-root method (Laub, Heath, Paige & Ward, IEEE TAC 32, 1987). Returns (T, hsv)
    with x = T x_bal; the balanced states are ordered by decreasing Hankel singular value.
    """
    if np.linalg.eigvals(v.A).real.max() >= 0:
        raise SynthesisError("the balancing vertex must be stable (use F_x_min below the critical load)")
    B = np.hstack([v.B1, v.B2])
    C = np.vstack([v.C1, v.C2])
    Wc = scipy.linalg.solve_continuous_lyapunov(v.A, -B @ B.T)
    Wo = scipy.linalg.solve_continuous_lyapunov(v.A.T, -C.T @ C)
    Lc = np.linalg.cholesky((Wc + Wc.T) / 2)
    Lo = np.linalg.cholesky((Wo + Wo.T) / 2)
    U, hsv, Vt = np.linalg.svd(Lo.T @ Lc)
    return Lc @ Vt.T @ np.diag(hsv ** -0.5), hsv


def design_coordinates(gp: GeneralizedPlant, options: SynthesisOptions) -> tuple[list[Vertex], dict]:
    """Scaled, balanced, truncated vertices for the LMIs, and the data to map the controller back."""
    y_scale = float(np.abs(gp.D21).max())  # |W_n(inf)|: unit-norm D21 in scaled units
    # Balance before the measurement scaling: balancing with C2 / y_scale under-weights the
    # measured output and gave Lyapunov variables ~100x more spread (cond(I - XY) ~1e12 vs ~1e7).
    v0 = gp.at(gp.F_x_min).scaled(options.omega_0, 1.0)
    ii = gp.integrator_states
    if not ii:
        T, hsv = balanced_truncation_transform(v0)
        keep = int(np.sum(hsv > options.hsv_rtol * hsv[0]))
    else:
        # the integral factor's states are marginal (no gramian): balance and truncate the rest, which
        # is the plant without F_i, and keep x_i as they are, after the kept balanced states
        rest = [i for i in range(gp.order) if i not in ii]
        keep_rest = np.eye(gp.order)[:, rest]  # selects the states without F_i
        T_r, hsv = balanced_truncation_transform(v0.projected(keep_rest.T, keep_rest))
        k_r = int(np.sum(hsv > options.hsv_rtol * hsv[0]))
        T = np.zeros((gp.order, gp.order))
        cols = list(range(k_r)) + list(range(k_r + len(ii), gp.order))
        T[np.ix_(rest, cols)] = T_r
        # scale each x_i so that its input and output couplings are of one size (balanced like the
        # rest): unscaled, B2 is ~0.02 and C1 ~38 on x_i, and the bounded-rate controller LMI failed
        # with solver status 'error' at every back-off (measured)
        for c, i in enumerate(ii):
            b, cz = float(np.abs(v0.B2[i]).max()), float(np.linalg.norm(v0.C1[:, i]))
            T[i, k_r + c] = math.sqrt(b / cz) if b > 0 and cz > 0 else 1.0
        keep = k_r + len(ii)
    design = [v.scaled(options.omega_0, y_scale).transformed(T, keep) for v in gp.vertices()]
    Ti = np.linalg.inv(T)
    return design, {"y_scale": y_scale, "hsv": hsv, "keep": keep, "W": Ti[:keep, :], "V": T[:, :keep]}


def _to_physical(k: VertexController, omega_0: float, y_scale: float) -> VertexController:
    """Undo s = omega_0 s~ and y~ = y / y_scale: K(s) = K~(s / omega_0) / y_scale."""
    r = math.sqrt(omega_0)
    return VertexController(A=k.A * omega_0, B=k.B * r / y_scale, C=k.C * r, D=k.D / y_scale,
                            status=k.status, norm_A=k.norm_A * omega_0, residual=k.residual, seconds=k.seconds,
                            objective=k.objective)


def bisect_gamma(verts: list[Vertex], options: SynthesisOptions, solver: SolverChoice | None = None,
                 say: Callable[[str, float], None] | None = None,
                 solve: Callable[[float], Any] | None = None,
                 first: Any = None, confirm_first: bool = True) -> tuple[float, float, "RSSolution", list[dict]]:
    """Bracket, then bisect (geometrically) the smallest gamma at which :func:`solve_rs` is feasible
    (:func:`synthesis.lpv.bisection.smallest_level`).

    ``solve(gamma)`` replaces :func:`solve_rs` (e.g. the rate-bounded problem); it returns an
    object with ``feasible``, ``status`` and ``seconds``. ``first``: a solution of the problem with
    gamma minimised; when accepted, its level is the first upper bound and the first check sits at
    ``first.gamma / (1 + options.gamma_rtol)`` (one check confirms it), instead of the bracketing
    search from ``options.gamma_start``; ``confirm_first=False``: no check, ``first`` is the answer
    (``lo`` is then 0: nothing was shown infeasible).

    At most ``options.max_bisections`` feasibility solves (``first`` not counted). Returns ``(lo, hi, best, log)``:
    ``hi`` the smallest gamma shown feasible (``best`` its solution), ``lo`` the largest not
    shown feasible (infeasible or a solver failure), ``log`` one dict per solve.

    Raises
    ------
    SynthesisError
        If no gamma up to 1e6 is feasible within the solve budget.
    """
    solver = solver or SolverChoice(options.solver, options.eps)
    log: list[dict] = []
    solve = solve or (lambda g: solve_rs(verts, g, beta_max=options.beta_max, solver=solver))

    def attempt(g: float):
        sol = solve(g)
        log.append({"gamma": g, "status": sol.status, "feasible": sol.feasible, "seconds": sol.seconds})
        return sol

    if first is not None:
        log.append({"gamma": first.gamma, "status": first.status, "feasible": first.feasible,
                    "seconds": first.seconds, "stage": "min_gamma"})
    try:
        b = smallest_level(attempt, rtol=options.gamma_rtol, first=first, start=options.gamma_start,
                           max_solves=options.max_bisections, confirm_first=confirm_first, say=say)
    except NoFeasibleLevel as exc:
        raise SynthesisError(f"{exc}; last: {log[-1]}") from None
    return b.lo, b.hi, b.best, log


def synthesize(design: DesignParams, *, n_channels: int = 1, options: SynthesisOptions = SynthesisOptions(),
               progress: Callable[[str, float], None] | None = None) -> SynthesisResult:
    """Gain-scheduled H-inf synthesis (paper section 4.3): at the two load vertices for an arbitrary
    load rate, on ``options.rate_grid`` loads for a bounded one (the default, see the module docstring).

    Parameters
    ----------
    design
        Model and weight parameters.
    n_channels
        1: synthesise the y channel (the z channel is identical; assemble with
        :func:`synthesis.export.two_channel`). 2: the full 2x2 problem.
    options
        Numerical settings, see :class:`SynthesisOptions`.
    progress
        Called as ``progress(message, fraction_done)``.

    Raises
    ------
    SynthesisError
        No feasible gamma up to 1e6, or the design-level problem failed at every bound tried.
    """
    say = progress or (lambda msg, frac: None)
    solver = SolverChoice(options.solver, options.eps)
    t_all = time.perf_counter()
    seconds: dict[str, float] = {}

    t0 = time.perf_counter()
    gp = build_generalized_plant(design, n_channels)
    verts, coords = design_coordinates(gp, options)
    seconds["model"] = time.perf_counter() - t0
    say(f"generalised plant: {gp.order} states, {coords['keep']} kept for synthesis", 0.05)

    if options.load_rate_N_per_s is not None:
        return _synthesize_rate_bounded(gp, verts, coords, n_channels, options, solver, say, seconds, t_all)

    # --- bracket and bisect gamma on the feasibility problem ---
    t0 = time.perf_counter()
    lo, hi, best, log = bisect_gamma(verts, options, solver, say)
    seconds["bisection"] = time.perf_counter() - t0

    # --- back-off with conditioning constraints: R S >= alpha^2 I, R, S <= beta I ---
    # First an interior solution at the design level (the bisection's last one sits on the
    # boundary, where R and S are extreme), then, in the coordinates that balance its R and S
    # against each other, the smallest beta on the list that admits R S >= alpha^2 I.
    t0 = time.perf_counter()
    verts_b = verts

    def solve(vs, g, alpha, beta):
        return solve_rs(vs, g, alpha=alpha, beta_max=beta, solver=solver)

    def attempt(backoff: float):
        gamma_d = backoff * hi
        verts, T2, final, beta_used = _design_level(verts_b, gamma_d, solve, lambda sol: sol.S, best, options, log)
        if final is None:
            raise LevelFailed(f"design-level LMI failed at every bound {options.beta_design}: "
                              f"{log[-len(options.beta_design):]}")
        return gamma_d, verts, T2, final, beta_used

    backoff, (gamma_d, verts, T2, final, beta_used) = first_backoff(
        (options.backoff, *options.backoff_retry), attempt, what="arbitrary-rate synthesis",
        on_failure=lambda b, msg: say(f"design level gamma = {b * hi:.4g} failed; backing off further", 0.75))
    # Reconstruct in the coordinates where R = S = diag(sigma): M and N are then diagonal
    # and share the conditioning of I - X Y evenly.
    T3, _ = rs_balancing(final.R, final.S)
    T3_inv = np.linalg.inv(T3)
    bal = [v.transformed(T3) for v in verts]
    R_bal = T3_inv @ final.R @ T3_inv.T
    S_bal = T3.T @ final.S @ T3
    seconds["design_lmi"] = time.perf_counter() - t0
    say(f"design level gamma = {gamma_d:.4g}", 0.8)

    # --- vertex controllers with common X, Y, M, N ---
    t0 = time.perf_counter()
    X, Y = (S_bal + S_bal.T) / 2, (R_bal + R_bal.T) / 2
    k = X.shape[0]
    M, N = lyapunov_factors(X, Y)
    ctrls = []
    for v in bal:
        kc = reconstruct_vertex(v, X, Y, M, N, gamma_d, solver)
        if kc.residual >= 0:
            raise SynthesisError(f"reconstructed vertex controller violates its BRL (residual {kc.residual:.3g})")
        ctrls.append(_to_physical(kc, options.omega_0, coords["y_scale"]))
    seconds["reconstruction"] = time.perf_counter() - t0
    X_cl = _closed_loop_lyapunov(X, Y, M, N)
    seconds["total"] = time.perf_counter() - t_all
    say("vertex controllers reconstructed", 1.0)
    sig = np.sqrt(np.clip(np.linalg.eigvals(X @ Y).real, 0, None))
    return SynthesisResult(
        gamma=gamma_d, gamma_bisection=hi, gamma_infeasible=lo, solver=options.solver,
        status="optimal" if all(c.status == "optimal" for c in ctrls) and final.status == "optimal"
        else "verified_inaccurate",
        n_channels=n_channels, F_x_min=gp.F_x_min, F_x_max=gp.F_x_max, controllers=ctrls,
        plant_order=gp.order, design_order=k, hankel_singular_values=[float(h) for h in coords["hsv"]],
        cond_I_minus_XY=float(np.linalg.cond(np.eye(k) - X @ Y)), sigma_RS=(float(sig.min()), float(sig.max())),
        beta_used=beta_used, seconds=seconds, bisection=log, options=options, backoff_used=backoff,
        projection={"W": np.linalg.inv(T2 @ T3) @ coords["W"], "V": coords["V"] @ T2 @ T3,
                    "omega_0": options.omega_0, "y_scale": coords["y_scale"], "X_cl": X_cl})


def _design_level(verts: list[Vertex], gamma_d: float, solve: Callable, balance_S: Callable, start, options,
                  log: list[dict]) -> tuple[list[Vertex], NDArray, Any, float]:
    """Steps 4 of the route at ``gamma_d``, shared by the quadratic and the rate-bounded branch.

    An interior solution (the first of ``options.beta_interior`` that admits one, else ``start``),
    the coordinates T2 that balance its R against ``balance_S(solution)``, then the smallest
    ``options.beta_design`` that admits R S >= alpha^2 I there. ``solve(vertices, gamma, alpha, beta)``
    is the feasibility problem. Returns ``(vertices in T2, T2, solution or None, beta or NaN)``.
    """
    for beta in options.beta_interior:
        interior = solve(verts, gamma_d, 1.0, beta)
        log.append({"gamma": gamma_d, "status": interior.status, "feasible": interior.feasible,
                    "seconds": interior.seconds, "stage": "interior", "beta": beta})
        if interior.feasible:
            start = interior
            break
    T2, _ = rs_balancing(start.R, balance_S(start))
    vb = [v.transformed(T2) for v in verts]
    for beta in options.beta_design:
        sol = solve(vb, gamma_d, options.alpha, beta)
        log.append({"gamma": gamma_d, "status": sol.status, "feasible": sol.feasible, "seconds": sol.seconds,
                    "stage": "design", "beta": beta, "alpha": options.alpha})
        if sol.feasible:
            return vb, T2, sol, beta
    return vb, T2, None, float("nan")


def _synthesize_rate_bounded(gp: GeneralizedPlant, verts: list[Vertex], coords: dict, n_channels: int,
                             options: SynthesisOptions, solver: SolverChoice, say, seconds: dict,
                             t_all: float) -> SynthesisResult:
    """The rate-bounded branch of :func:`synthesize` (``options.load_rate_N_per_s`` set).

    Same route as the quadratic one: bisection, then at ``rate_backoff[i] * gamma_bisection`` an interior
    solution, the coordinates that balance R against S at the middle load, the conditioning
    constraints, and the controller (:func:`synthesis.lmi.reconstruct_rate_bounded`), here
    evaluated at every grid load; a back-off that fails at any stage moves on to the next one.
    """
    rate = options.load_rate_N_per_s / (options.omega_0 * (gp.F_x_max - gp.F_x_min))  # d lam / d(scaled time)
    grid = options.rate_grid

    def solve(vs, g, alpha, beta):
        return solve_rs_rate_bounded(vs, g, rate=rate, grid=grid, alpha=alpha, beta_max=beta, solver=solver)

    t0 = time.perf_counter()
    first = None
    if options.minimise_gamma:
        say("minimising gamma", 0.1)
        first = solve_rs_rate_bounded(verts, None, rate=rate, grid=grid, beta_max=options.beta_max,
                                      solver=dataclasses.replace(solver, robust_kkt=True))
    lo, hi, best, log = bisect_gamma(verts, options, solver, say,
                                     solve=lambda g: solve(verts, g, 1.0, options.beta_max), first=first,
                                     confirm_first=options.confirm_minimum)
    seconds["bisection"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    def attempt(backoff: float):
        gamma_d = backoff * hi
        vb, T2, final, beta_used = _design_level(verts, gamma_d, solve, lambda sol: sol.S0 + 0.5 * sol.S1, best,
                                                 options, log)
        if final is None:
            raise LevelFailed(f"design-level LMI failed at every bound {options.beta_design}")
        M, _ = lyapunov_factors(final.S0 + 0.5 * final.S1, final.R)
        try:
            ctrl = reconstruct_rate_bounded(vb, final.R, final.S0, final.S1, M, gamma_d, rate=rate, grid=grid,
                                            solver=solver, objective=options.reconstruction)
        except RuntimeError as exc:
            raise LevelFailed(str(exc)) from None
        return gamma_d, vb, T2, final, beta_used, ctrl

    backoff, (gamma_d, vb, T2, final, beta_used, ctrl) = first_backoff(options.rate_backoff, attempt,
                                                                        what="rate-bounded synthesis failed")
    seconds["design_lmi"] = time.perf_counter() - t0
    lams = np.linspace(0.0, 1.0, grid)
    proof = None
    if options.refine_knots:
        t1 = time.perf_counter()
        ctrl, lams, proof = _refined(vb, ctrl, lams, rate, options.certify_level * gamma_d, options.max_knots, say)
        seconds["knot_refinement"] = time.perf_counter() - t1
    say(f"design level gamma = {gamma_d:.4g} (|dF_x/dt| <= {options.load_rate_N_per_s:g} N/s)", 0.9)
    knots = [float(gp.F_x_min + lam * (gp.F_x_max - gp.F_x_min)) for lam in lams]
    knots[0], knots[-1] = float(gp.F_x_min), float(gp.F_x_max)  # exact ends: the artifact checks them
    ctrls = []
    for i, res in enumerate(ctrl.residuals):
        A_K, B_K, C_K, D_K = ctrl.A[i], ctrl.B[i], ctrl.C[i], ctrl.D[i]
        kc = VertexController(A=A_K, B=B_K, C=C_K, D=D_K, status=ctrl.statuses[i], norm_A=float(np.linalg.norm(A_K, 2)),
                              residual=res, seconds=ctrl.seconds / len(lams), objective=options.reconstruction)
        ctrls.append(_to_physical(kc, options.omega_0, coords["y_scale"]))
    seconds["reconstruction"] = ctrl.seconds
    k = final.R.shape[0]
    X_cl = [ctrl.P_cl[0], ctrl.P_cl[-1]]  # the closed-loop Lyapunov matrix at lam = 0 and 1 (affine in lam)
    X_of = lambda lam: final.S0 + lam * final.S1  # noqa: E731
    conds = [float(np.linalg.cond(np.eye(k) - X_of(lam) @ final.R)) for lam in lams]
    sig = np.sqrt(np.clip(np.linalg.eigvals(X_of(0.5) @ final.R).real, 0, None))
    seconds["total"] = time.perf_counter() - t_all
    say("scheduled controllers reconstructed", 1.0)
    return SynthesisResult(
        gamma=gamma_d, gamma_bisection=hi, gamma_infeasible=lo, solver=options.solver,
        status="optimal" if set(ctrl.statuses) == {"optimal"} and final.status == "optimal" else "verified_inaccurate",
        n_channels=n_channels, F_x_min=gp.F_x_min, F_x_max=gp.F_x_max, controllers=ctrls,
        plant_order=gp.order, design_order=k, hankel_singular_values=[float(h) for h in coords["hsv"]],
        cond_I_minus_XY=max(conds), sigma_RS=(float(sig.min()), float(sig.max())),
        beta_used=beta_used, seconds=seconds, bisection=log, options=options, backoff_used=backoff, knots=knots,
        projection={"W": np.linalg.inv(T2) @ coords["W"], "V": coords["V"] @ T2,
                    "omega_0": options.omega_0, "y_scale": coords["y_scale"], "X_cl": X_cl[0], "X_cl_1": X_cl[1],
                    "rate_scaled": rate, "grid": lams, "interval_proof": proof})


def _refined(verts: list[Vertex], ctrl, lams: NDArray, rate: float, level: float, max_knots: int, say):
    """The controller on knots where the BRL at ``level`` is proven for every load between them
    (``synthesis.lpv.certificate.refine_knots``), with the affine P_cl(lam) of the reconstruction.

    Returns (GridController on the knots, knots (normalised loads), proof summary). The proof runs in
    coordinates where P_cl(1/2) = I (a congruence: the BRL's sign is the same, its bound tighter).
    """
    from synthesis.lmi import _interpolated, closed_loop
    from synthesis.lpv.certificate import brl_matrix, identity_coordinates, refine_knots
    from synthesis.lpv.lmis import GridController

    P0, P1 = ctrl.P_cl[0], ctrl.P_cl[-1] - ctrl.P_cl[0]
    T, Ti = identity_coordinates(P0 + 0.5 * P1)  # positive definite: the reconstruction's Lyapunov matrix

    def loop_at(lam):
        A, B, C, D = closed_loop(_interpolated(verts[0], verts[1], lam), *ctrl.at(lam))
        return Ti @ A @ T, Ti @ B, C @ T, D

    knots, margins = refine_knots(lams, loop_at, lambda lam: T.T @ (P0 + lam * P1) @ T, (rate, -rate), level,
                                  max_knots=max_knots, progress=lambda m: say(f"knot refinement: {m}", 0.85))
    Ks = [ctrl.at(k) for k in knots]
    proven = all(m > 0 for m, _ in margins)
    worst = int(np.argmin([m for m, _ in margins]))
    proof = {"proven": proven, "level": level, "knots": len(knots), "min_margin": float(margins[worst][0]),
             "worst_lam": float(margins[worst][1])}
    say(f"knot refinement: {len(knots)} knots, BRL at {level:.4g} proven for every load: {proven}", 0.88)
    k = GridController(A=np.stack([K[0] for K in Ks]), B=np.stack([K[1] for K in Ks]), C=np.stack([K[2] for K in Ks]),
                       D=np.stack([K[3] for K in Ks]), A_rate=np.zeros((len(knots),) + Ks[0][0].shape),
                       residuals=tuple(max(float(np.linalg.eigvalsh(brl_matrix(*loop_at(lam), T.T @ (P0 + lam * P1) @ T,
                                                                                T.T @ P1 @ T, nu, level)).max())
                                           for nu in (rate, -rate)) for lam in knots),
                       statuses=(ctrl.statuses[0],) * len(knots), seconds=ctrl.seconds,
                       P_cl=tuple(P0 + lam * P1 for lam in knots), at=ctrl.at)
    return k, np.asarray(knots), proof
