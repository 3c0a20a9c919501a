"""Step-compute benchmark helpers: the compiled timing harness and the baselines it is compared with."""

from __future__ import annotations

import numpy as np
from numba import njit

from rt_core._native import now_ns
from rt_core.artifact import ControllerArtifact
from rt_core.kernel import step_kernel


@njit(nogil=True)
def time_compiled_steps(mats, lims, x, Y, F, U, work, dt_out, ts):  # pragma: no cover - compiled
    """Step len(F) samples in compiled code, timing each step with clock_gettime (ns into dt_out)."""
    u = U[0]
    for k in range(F.shape[0]):
        u = U[k]
        t0 = now_ns(ts)
        step_kernel(mats, lims, x, Y[k], F[k], u, work)
        dt_out[k] = now_ns(ts) - t0


@njit(nogil=True)
def clock_overhead(dt_out, ts):  # pragma: no cover - compiled
    """Two back-to-back clock reads, the floor of every compiled per-step figure (ns into dt_out)."""
    for k in range(dt_out.shape[0]):
        t0 = now_ns(ts)
        dt_out[k] = now_ns(ts) - t0


class NumpyStep:
    """The same controller step written per sample with numpy (interpolate, matmul, clip, anti-windup)."""

    def __init__(self, art: ControllerArtifact, u_limit_V: float) -> None:
        self.art = art
        self.ulim = u_limit_V
        n, nu = art.n_states, art.n_u
        self.Lw_e = art.Lw_e if art.Lw_e is not None else np.zeros((n, nu))
        self.Lw_g = art.Lw_g if art.Lw_g is not None else np.zeros((n, nu))

    def __call__(self, x: np.ndarray, y: np.ndarray, F_x: float) -> tuple[np.ndarray, np.ndarray]:
        a = self.art
        F = min(max(F_x, a.F_x_min), a.F_x_max)
        u_uns = (a.Cd_e + F * a.Cd_g) @ x + (a.Dd_e + F * a.Dd_g) @ y
        u = np.clip(u_uns, -self.ulim, self.ulim)
        x_next = (a.Ad_e + F * a.Ad_g) @ x + (a.Bd_e + F * a.Bd_g) @ y + (self.Lw_e + F * self.Lw_g) @ (u - u_uns)
        return x_next, u


def scipy_step(art: ControllerArtifact, x: np.ndarray, y: np.ndarray, F_x: float) -> tuple[np.ndarray, np.ndarray]:
    """One sample with ``scipy.signal.dlsim`` on the controller frozen at F_x (no saturation)."""
    from scipy import signal

    F = min(max(F_x, art.F_x_min), art.F_x_max)
    Ad, Bd, Cd, Dd = art.discrete_at(F)
    _, yout, xout = signal.dlsim((Ad, Bd, Cd, Dd, art.Ts), np.vstack([y, y]), t=[0.0, art.Ts], x0=x)
    return xout[1], yout[0]


def control_step(art: ControllerArtifact, x: np.ndarray, y: np.ndarray, F_x: float) -> tuple[np.ndarray, np.ndarray]:
    """One sample with ``control.forced_response`` on the controller frozen at F_x (no saturation)."""
    import control

    F = min(max(F_x, art.F_x_min), art.F_x_max)
    sys_ = control.ss(*art.discrete_at(F), art.Ts)
    r = control.forced_response(sys_, T=[0.0, art.Ts], U=np.column_stack([y, y]), X0=x, return_x=True)
    return np.asarray(r.states)[:, 1], np.asarray(r.outputs)[:, 0]
