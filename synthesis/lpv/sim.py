"""``lpvlsim``: the time response of a gridded LPV plant, alone or in closed loop with an LPV controller,
along a parameter trajectory rho(t) (LPVTools' ``lpvlsim``).

    x'   = A(rho) x + B1(rho) w + B2(rho) u          z = C1(rho) x + D11(rho) w + D12(rho) u
    x_K' = A_K(rho, rho_dot) x_K + B_K(rho) y        y = C2(rho) x + D21(rho) w
    u    = C_K(rho) x_K + D_K(rho) y

Between the grid points the plant's matrices (:meth:`GriddedLPV.at`) and the controller's
(:meth:`LPVController.at`) follow one rule, the runtime's: piecewise affine in one parameter,
multilinear in the cell of a tensor grid of several. The equations are integrated by
``scipy.integrate.solve_ivp`` (LSODA by default, with the closed loop's A as the exact Jacobian: the
Wu et al. example has poles near -1000 beside -0.2), to ``rtol``/``atol``, and the outputs are evaluated
at the requested times. A sampled disturbance (an array) is linear between its samples, as in
python-control's ``forced_response``, so a frozen-rho run is the same ODE as that function's.
Not real-time safe (it allocates; it is an offline tool).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from synthesis.lpv.syn import LPVController
from synthesis.lpv.system import GriddedLPV, LPVError

__all__ = ["lpvlsim", "LPVSimResult", "RateBoundWarning", "DEFAULT_RTOL", "DEFAULT_ATOL"]

#: solve_ivp's tolerances: a frozen-rho run of the Wu et al. closed loop then matches python-control's
#: forced_response to 1e-6 (tests/test_lpv.py)
DEFAULT_RTOL = 1e-9
DEFAULT_ATOL = 1e-12
#: step of the central difference for d rho/dt when no ``rho_dot_of_t`` is given (relative to max(1, |t|))
RATE_DIFF_STEP = 1e-6


class RateBoundWarning(UserWarning):
    """The trajectory's d rho/dt leaves the plant's rate bounds (the certificate does not cover it)."""


@dataclass
class LPVSimResult:
    """The response at the times ``t`` (each array a row per time)."""

    t: NDArray[np.float64]
    z: NDArray[np.float64]     # (T, n_z) performance outputs
    y: NDArray[np.float64]     # (T, n_y) measurements
    u: NDArray[np.float64]     # (T, n_u) controls (0 without a controller)
    x: NDArray[np.float64]     # (T, n) plant state
    x_K: NDArray[np.float64]   # (T, n_K) controller state ((T, 0) without a controller)
    w: NDArray[np.float64]     # (T, n_w) the disturbance as applied
    rho: NDArray[np.float64]   # (T,) or (T, p)
    rho_dot: NDArray[np.float64]
    status: str                # solve_ivp's message
    max_rate_excess: float = 0.0  # largest amount by which d rho/dt left its bounds (0: within)
    seconds: float = 0.0
    extra: dict = field(default_factory=dict, repr=False)

    def l2_gain(self) -> float:
        """||z||_2 / ||w||_2 over the run (trapezoidal rule on the samples)."""
        num = np.trapezoid(np.sum(self.z ** 2, axis=1), self.t)
        den = np.trapezoid(np.sum(self.w ** 2, axis=1), self.t)
        return float(np.sqrt(num / den)) if den > 0 else float("nan")


def _vector(f, t: float, size: int, what: str) -> NDArray:
    v = np.atleast_1d(np.asarray(f(t), dtype=float)).ravel()
    if v.shape != (size,) or not np.all(np.isfinite(v)):
        raise LPVError(f"{what}({t:g}): expected {size} finite values, got {np.asarray(f(t)).tolist()}")
    return v


def _disturbance(w_of_t, t: NDArray, n_w: int) -> Callable[[float], NDArray]:
    if callable(w_of_t):
        return lambda s: _vector(w_of_t, s, n_w, "w_of_t")
    W = np.asarray(w_of_t, dtype=float)
    if W.ndim == 1 and n_w == 1:
        W = W[:, None]
    if W.shape != (len(t), n_w) or not np.all(np.isfinite(W)):
        raise LPVError(f"w_of_t: expected a function of t or finite samples of shape (len(t), n_w) = "
                       f"({len(t)}, {n_w}), got shape {W.shape}")
    return lambda s: np.array([np.interp(s, t, W[:, j]) for j in range(n_w)])


def lpvlsim(plant: GriddedLPV, K: LPVController | None, rho_of_t: Callable[[float], object], t, w_of_t,
            x0: NDArray | None = None, *, rho_dot_of_t: Callable[[float], object] | None = None,
            method: str = "LSODA", rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL) -> LPVSimResult:
    """Simulate ``plant`` (with ``K`` in the loop, or alone with u = 0 when ``K`` is None) along rho(t).

    Parameters
    ----------
    plant
        The gridded plant; with a controller its D22 must be 0.
    K
        The controller on the plant's parameter(s) (``lpvsyn(...).controller``), evaluated by
        ``K.at(rho(t), rho_dot(t))``; or None.
    rho_of_t
        t -> rho: a number (one parameter) or p values. Every value at the times ``t`` and between them
        must lie in the grid's range (per parameter); :class:`LPVError` names the range otherwise.
    t
        Increasing times (s) at which the response is returned; the run starts at ``t[0]``.
    w_of_t
        t -> the n_w exogenous inputs, or samples (len(t), n_w), linear between the samples.
    x0
        Initial state: the plant's (n,), or the closed loop's (n + n_K,) [x; x_K]; default 0.
    rho_dot_of_t
        t -> d rho/dt; default the central difference of ``rho_of_t`` (step 1e-6 max(1, |t|)). A rate
        outside the plant's rate bounds gives a :class:`RateBoundWarning` saying by how much (the run goes on;
        the synthesis' certificate does not cover it).
    method, rtol, atol
        ``solve_ivp``'s (the defaults are what the tests' 1e-6 agreement was measured with).

    Returns
    -------
    LPVSimResult
    """
    t = np.asarray(t, dtype=float).ravel()
    if t.size < 2 or not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
        raise LPVError(f"t: expected at least 2 finite, strictly increasing times, got {t.size} values")
    p = plant.n_params
    if p > 1 and not plant._interpolant.tensor:
        raise LPVError(f"plant: between its grid points a plant of {p} parameters is defined on a tensor grid only "
                       f"(multilinear); these {plant.n_points} points are scattered")
    nw, nu_, nz, ny, n = plant.n_w, plant.n_u, plant.n_z, plant.n_y, plant.n_states
    if K is not None:
        if K.B.shape[2] != ny or K.C.shape[1] != nu_:
            raise LPVError(f"K: expected {ny} inputs and {nu_} outputs (the plant's n_y, n_u), got "
                           f"{K.B.shape[2]} and {K.C.shape[1]}")
        if K.n_params != p:
            raise LPVError(f"K: expected a controller of {p} parameter(s) like the plant, got {K.n_params}")
        for i in range(plant.n_points):
            plant.partition(i)  # D22 = 0 (raises naming the point)
    nK = 0 if K is None else K.n_states

    def rho_at(s: float) -> NDArray:
        return _vector(rho_of_t, s, p, "rho_of_t")

    def rate_at(s: float) -> NDArray:
        if rho_dot_of_t is not None:
            return _vector(rho_dot_of_t, s, p, "rho_dot_of_t")
        h = RATE_DIFF_STEP * max(1.0, abs(s))
        return (rho_at(s + h) - rho_at(s - h)) / (2 * h)

    # the trajectory at the times and their midpoints: inside the grid, rate within its bounds
    probe = np.sort(np.concatenate([t, (t[1:] + t[:-1]) / 2]))
    R = np.array([rho_at(s) for s in probe])
    lo, hi = plant.points.min(axis=0), plant.points.max(axis=0)
    tol = 1e-12 * np.maximum(1.0, np.abs(hi - lo))
    for j in range(p):
        bad = np.flatnonzero((R[:, j] < lo[j] - tol[j]) | (R[:, j] > hi[j] + tol[j]))
        if bad.size:
            raise LPVError(f"rho_of_t: {plant.names[j]} = {R[bad[0], j]:g} at t = {probe[bad[0]]:g} is outside the "
                           f"grid's range [{lo[j]:g}, {hi[j]:g}]; expected a trajectory inside it")
    Rd = np.array([rate_at(s) for s in probe])
    bounds = plant.rate_bounds.reshape(p, 2)
    excess = np.maximum(bounds[:, 0] - Rd, Rd - bounds[:, 1])  # > 0 outside
    worst = float(excess.max())
    if worst > 0:
        k, j = np.unravel_index(int(np.argmax(excess)), excess.shape)
        warnings.warn(f"rho_dot leaves the rate bounds by up to {worst:.3g}: d{plant.names[j]}/dt = {Rd[k, j]:.4g} at "
                      f"t = {probe[k]:.4g}, bounds [{bounds[j, 0]:g}, {bounds[j, 1]:g}]; the synthesis' certificate "
                      f"does not cover this trajectory", RateBoundWarning, stacklevel=2)
    w_fn = _disturbance(w_of_t, t, nw)
    s0 = np.zeros(n + nK)
    if x0 is not None:
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.shape not in ((n,), (n + nK,)) or not np.all(np.isfinite(x0)):
            raise LPVError(f"x0: expected {n} (plant) or {n + nK} (plant and controller) finite values, got "
                           f"shape {x0.shape}")
        s0[:x0.size] = x0
    scalar = p == 1

    def loop(s: float):
        """(A_cl, B_cl, C_cl, D_cl) at time s; outputs [z; y; u]."""
        r, rd = rho_at(s), rate_at(s)
        A, B, C, D = plant.at(r[0] if scalar else r)
        B1, B2, C1, C2 = B[:, :nw], B[:, nw:], C[:nz], C[nz:]
        D11, D12, D21 = D[:nz, :nw], D[:nz, nw:], D[nz:, :nw]
        if K is None:
            Acl, Bcl = A, B1
            Ccl = np.vstack([C1, C2, np.zeros((nu_, n))])
            Dcl = np.vstack([D11, D21, np.zeros((nu_, nw))])
            return Acl, Bcl, Ccl, Dcl
        AK, BK, CK, DK = K.at(r[0] if scalar else r, rd[0] if scalar else rd)
        Acl = np.block([[A + B2 @ DK @ C2, B2 @ CK], [BK @ C2, AK]])
        Bcl = np.vstack([B1 + B2 @ DK @ D21, BK @ D21])
        Cu = np.hstack([DK @ C2, CK])
        Ccl = np.vstack([np.hstack([C1, np.zeros((nz, nK))]) + D12 @ Cu, np.hstack([C2, np.zeros((ny, nK))]), Cu])
        Du = DK @ D21
        Dcl = np.vstack([D11 + D12 @ Du, D21, Du])
        return Acl, Bcl, Ccl, Dcl

    def rhs(s, state):
        Acl, Bcl, _, _ = loop(s)
        return Acl @ state + Bcl @ w_fn(s)

    def jac(s, state):
        return loop(s)[0]

    import scipy.integrate

    t0 = time.perf_counter()
    kw = {"jac": jac} if method in ("LSODA", "Radau", "BDF") else {}
    sol = scipy.integrate.solve_ivp(rhs, (t[0], t[-1]), s0, method=method, t_eval=t, rtol=rtol, atol=atol, **kw)
    if not sol.success:
        raise LPVError(f"lpvlsim: the integration failed: {sol.message}")
    S = sol.y.T
    out = np.empty((len(t), nz + ny + nu_))
    W = np.array([w_fn(s) for s in t])
    for k, s in enumerate(t):
        _, _, Ccl, Dcl = loop(s)
        out[k] = Ccl @ S[k] + Dcl @ W[k]
    rho_t = np.array([rho_at(s) for s in t])
    rd_t = np.array([rate_at(s) for s in t])
    return LPVSimResult(t=t, z=out[:, :nz], y=out[:, nz:nz + ny], u=out[:, nz + ny:], x=S[:, :n], x_K=S[:, n:], w=W,
                        rho=rho_t[:, 0] if scalar else rho_t, rho_dot=rd_t[:, 0] if scalar else rd_t,
                        status=str(sol.message), max_rate_excess=max(worst, 0.0), seconds=time.perf_counter() - t0,
                        extra={"nfev": int(sol.nfev), "method": method})
