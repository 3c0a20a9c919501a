"""``lpvnorm``: an upper bound of the induced L2 gain of a gridded LPV closed loop (rate-bounded BRL).

The closed loop of a plant and a controller on the plant's grid (the controller interpolated
there if its own grid differs), P(rho) on the plant's basis (or a given one), the BRL imposed at
every grid point and both extreme rates (``synthesis.lpv.lmis.analysis_lmi``), g minimised in one
solve and re-checked by eigenvalues. Beside it, the largest frozen-rho H-inf norm on the same
grid (python-control), a lower bound of any such upper bound.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from synthesis.lpv.bisection import NoFeasibleLevel, smallest_level
from synthesis.lpv.core import SolverChoice, closed_loop
from synthesis.lpv.lmis import Basis, analysis_lmi
from synthesis.lpv.syn import LPVController
from synthesis.lpv.system import GriddedLPV, LPVError, diagonal_scaling

__all__ = ["lpvnorm", "LPVNormResult", "closed_loops", "frozen_hinf"]


@dataclass
class LPVNormResult:
    gamma: float            # certified upper bound (NaN when the LMI was not solved)
    status: str
    certified: bool
    residual: float
    max_frozen_hinf: float  # largest frozen-rho H-inf norm on the grid (NaN when not computed)
    quadratic: bool
    seconds: dict = field(default_factory=dict)
    n_points: int = 0  # grid points the analysis holds at
    interval: dict | None = None  # the proof for every rho (``between="affine"``), else None

    @property
    def certificate(self) -> dict:
        """What is certified. By default the grid points only: a gridded plant is known at its grid points,
        and between them nothing is assumed of it (``every_load`` false). With ``between="affine"`` (the
        plant affine between its grid points) the proof for every rho of the grid's range, when it holds."""
        if self.interval is not None:
            return {**self.interval, "points": self.n_points}
        return {"every_load": False, "method": "grid points (the plant is known there only)",
                "level": self.gamma if self.certified else float("nan"), "points": self.n_points}

    def summary(self) -> dict:
        return {"gamma": self.gamma, "status": self.status, "certified": self.certified, "residual": self.residual,
                "certificate": self.certificate,
                "max_frozen_hinf": self.max_frozen_hinf, "quadratic": self.quadratic,
                "seconds": self.seconds.get("total"), "seconds_by_stage": dict(self.seconds)}


def closed_loops(plant: GriddedLPV, K: LPVController, rates) -> list[list[tuple]]:
    """The closed loop (A, B, C, D) at every grid point: one per rate when K depends on the rate."""
    if K.B.shape[2] != plant.n_y or K.C.shape[1] != plant.n_u:
        raise LPVError(f"controller has {K.B.shape[2]} inputs and {K.C.shape[1]} outputs; the plant has "
                       f"n_y = {plant.n_y} measurements and n_u = {plant.n_u} controls")
    out = []
    for i, r in enumerate(plant.rho):
        v = plant.partition(i)
        per = rates if K.rate_dependent else (0.0,)
        out.append([closed_loop(v, *K.at(r if plant.n_params > 1 else float(r), nu)) for nu in per])
    return out


def frozen_hinf(loops: list[list[tuple]]) -> float:
    """Largest H-inf norm of the frozen closed loops (inf if one is unstable)."""
    import control

    worst = 0.0
    for per in loops:
        for A, B, C, D in per:
            if np.linalg.eigvals(A).real.max() >= 0:
                return float("inf")
            worst = max(worst, float(control.norm(control.ss(A, B, C, D), p="inf", tol=1e-6)))
    return worst


def lpvnorm(plant: GriddedLPV, K: LPVController, *, quadratic: bool = False, basis: Basis | None = None,
            solver: str = "dense", eps: float = 1e-7, x_min: float = 1e-6,
            gamma_rtol: float = 0.01, progress: Callable[[str, float], None] | None = None,
            between: str = "grid") -> LPVNormResult:
    """Induced L2 gain bound of lft(plant, K) on the plant's grid and rate bounds.

    ``quadratic``: one P for all rho (arbitrary rate). ``basis``: P's basis (default the plant's).
    The level is minimised in one solve; when that solve is not accepted, fixed levels are bisected
    from the largest frozen norm up, to ``gamma_rtol``.

    ``between``: what is known of the plant between its grid points. ``"grid"`` (default): nothing; the
    certificate holds at the grid points. ``"affine"``: the plant is affine in rho between them (e.g. a
    model A(rho) = A_0 + rho A_1 gridded); then, one parameter and a controller that does not depend on
    the rate, the BRL with P(rho) interpolated affinely between the grid values of the solution is proven
    for every rho of the range (``synthesis.lpv.certificate``), or the result says where it fails.
    """
    if between not in ("grid", "affine"):
        raise LPVError(f"between: expected 'grid' or 'affine', got {between!r}")
    say = progress or (lambda msg, frac: None)
    t_all = time.perf_counter()
    bP = basis or (Basis.constant_on(plant.n_points) if quadratic or plant.quadratic
                   else Basis(plant.basis, plant.basis_deriv))
    rates = (0.0,) if bP.constant and not K.rate_dependent else plant.rates
    loops = closed_loops(plant, K, rates)
    seconds = {}
    t0 = time.perf_counter()
    # frozen norms at rate 0 only: a frozen loop at a non-zero rate need not even be stable (its BRL has
    # the dP/dt term; measured on the Wu et al. example: one at rho_dot = +5 has a pole at +0.13)
    say(f"frozen H-inf norms at {plant.n_points} grid points", 0.05)
    mf = frozen_hinf(closed_loops(plant, K, (0.0,)))
    seconds["frozen"] = time.perf_counter() - t0
    if not np.isfinite(mf):
        seconds["total"] = time.perf_counter() - t_all
        return LPVNormResult(float("nan"), "unstable frozen closed loop", False, float("nan"), mf, bP.constant, seconds,
                             plant.n_points)
    choice = SolverChoice(solver, eps, retry_robust=True)
    t0 = time.perf_counter()
    # balanced state coordinates (the bound is coordinate free): unbalanced, a quadratic Wu et al. loop that its
    # design certifies at 2.50 came out at 3.43
    d = diagonal_scaling([lp for per in loops for lp in per])
    loops = [[(A * d[None, :] / d[:, None], B / d[:, None], C * d[None, :], D) for A, B, C, D in per] for per in loops]
    say(f"analysis LMI, level minimised (largest frozen norm {mf:.4g})", 0.2)
    first = analysis_lmi(loops, bP, rates, None, x_min=x_min, solver=choice)
    if first.infeasible:  # the level was a variable: no level works, no bisection
        seconds["lmi"] = time.perf_counter() - t0
        seconds["total"] = time.perf_counter() - t_all
        return LPVNormResult(float("nan"), "infeasible", False, float("nan"), mf, bP.constant, seconds, plant.n_points)
    if first.certified and first.status == "optimal":  # a converged minimum, certified: no bisection
        seconds["lmi"] = time.perf_counter() - t0
        seconds["total"] = time.perf_counter() - t_all
        return LPVNormResult(first.gamma, first.status, True, first.residual, mf, bP.constant, seconds, plant.n_points)
    # the minimising solve ends inaccurate above the optimum (2.76 against 2.51 certified by a fixed level,
    # measured): bisect fixed levels between the largest frozen norm and it (or a level found by doubling)
    tried = []

    def check(g: float):
        say(f"analysis LMI at level {g:.5g} (solve {len(tried) + 2})", min(0.95, 0.4 + 0.05 * len(tried)))
        tried.append(analysis_lmi(loops, bP, rates, g, x_min=x_min, solver=choice))
        return tried[-1]

    try:
        sol = smallest_level(check, rtol=gamma_rtol, ok=lambda a: a.certified, first=first,
                             start=1.5 * mf if mf > 0 else 1.0, lo=mf, step=2.0, max_solves=40).best
    except NoFeasibleLevel:
        sol = tried[-1]  # not certified: reported as such
    seconds["lmi"] = time.perf_counter() - t0
    interval = (_interval_proof(plant, K, bP, sol, d, say,
                                lambda g: analysis_lmi(loops, bP, rates, g, x_min=x_min, solver=choice))
                if between == "affine" else None)
    seconds["total"] = time.perf_counter() - t_all
    return LPVNormResult(sol.gamma, sol.status, sol.certified, sol.residual, mf, bP.constant, seconds,
                         plant.n_points, interval)


#: levels (x the certified one) at which :func:`_interval_proof` tries the proof for every rho
INTERVAL_LEVELS = (1.0, 1.01, 1.05, 1.1)


def _interval_proof(plant: GriddedLPV, K: LPVController, bP: Basis, sol, d: NDArray, say,
                    resolve: Callable[[float], object]) -> dict:
    """The BRL for every rho of the grid's range, the plant and K affine between grid points, P interpolated
    affinely between the solution's grid values (its slopes the rate term): ``synthesis.lpv.certificate``.

    First with the P of the certified level; that one sits on the LMIs' boundary at the grid points, with no
    room between them, so then with the P of a fixed-level solve (``resolve(g)``) at each of
    :data:`INTERVAL_LEVELS` above it, an interior point."""
    from synthesis.lpv.certificate import METHOD, affinity_error, interval_margin, positive_definite

    out = {"every_load": False, "method": "plant affine between grid points; " + METHOD, "level": float("nan")}
    if plant.n_params != 1 or not sol.certified or plant.n_points < 2:
        why = ("several parameters" if plant.n_params != 1 else "no level certified on the grid" if not sol.certified
               else "one grid point")
        return {**out, "interval_error": f"not attempted: {why}"}
    say("proof for every rho between the grid points", 0.97)
    rho = np.asarray(plant.rho, dtype=float)

    def loop_at(r: float):  # the plant between grid points, affinely (the runtime's rule)
        A, B, C, D = closed_loop(plant.partition_at(float(r)), *K.at(float(r), 0.0))
        return A * d[None, :] / d[:, None], B / d[:, None], C * d[None, :], D

    affine = affinity_error(loop_at, rho)
    if not affine < 1e-9:
        return {**out, "affinity_error": affine,
                "interval_error": f"the closed loop is not affine between grid points (deviation {affine:.2g}): "
                                  f"the plant's B2, C2, D12 or D21 depend on rho"}
    if K.rate_dependent:  # its A depends on d rho/dt: the loop is one per rate, not what the proof takes
        return {**out, "affinity_error": affine, "interval_error": "not attempted: a rate-dependent controller"}
    loops = [loop_at(float(r)) for r in rho]
    rates = tuple(float(np.ravel(r)[0]) for r in plant.rates) if not bP.constant else (0.0,)
    candidates = [(1.0, sol)] + [(f, None) for f in INTERVAL_LEVELS[1:]]
    best = None  # (margin, worst rho) of the candidate that came closest
    for f, cand in candidates:
        cand = cand if cand is not None else resolve(f * sol.gamma)
        if cand.P is None:
            continue
        P = [bP.at(cand.P, i) for i in range(plant.n_points)]
        if not positive_definite(P):
            continue
        margins = interval_margin(rho, loops, rates, P, f * sol.gamma)
        s = int(np.argmin([m for m, _ in margins]))
        if margins[s][0] > 0:
            return {**out, "every_load": True, "level": f * sol.gamma, "interval_min_margin": float(margins[s][0]),
                    "interval_worst_rho": float(margins[s][1]), "affinity_error": affine}
        if best is None or margins[s][0] > best[0]:
            best = margins[s]
    if best is None:
        return {**out, "affinity_error": affine, "interval_error": "no positive definite P at the levels tried"}
    return {**out, "interval_min_margin": float(best[0]), "interval_worst_rho": float(best[1]),
            "affinity_error": affine, "interval_error": f"not proven up to {INTERVAL_LEVELS[-1]} x the level: fails "
                                                        f"near rho = {best[1]:.4g}"}
