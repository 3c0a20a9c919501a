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

    @property
    def certificate(self) -> dict:
        """What is certified: the grid points only. A gridded plant is known at its grid points; between
        them nothing is assumed of it, so no statement for every rho (``every_load`` false)."""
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
            gamma_rtol: float = 0.01, progress: Callable[[str, float], None] | None = None) -> LPVNormResult:
    """Induced L2 gain bound of lft(plant, K) on the plant's grid and rate bounds.

    ``quadratic``: one P for all rho (arbitrary rate). ``basis``: P's basis (default the plant's).
    The level is minimised in one solve; when that solve is not accepted, fixed levels are bisected
    from the largest frozen norm up, to ``gamma_rtol``.
    """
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
    seconds["total"] = time.perf_counter() - t_all
    return LPVNormResult(sol.gamma, sol.status, sol.certified, sol.residual, mf, bP.constant, seconds,
                         plant.n_points)
