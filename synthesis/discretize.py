"""The 5 kHz discrete controller, affine in F_x, and its anti-windup gain.

Method: the two continuous vertex controllers live in one state coordinate system (they
come from the same X, Y, M, N). Each is discretised with the bilinear (Tustin)
transformation, optionally pre-warped at ``f_prewarp_hz``, and the discrete matrices are
interpolated affinely between the vertices: ``A_d(F_x) = A_d,e + F_x A_d,g`` etc., the same
shape as eq. 48, so the runtime interpolates continuous and discrete matrices alike.
Tustin of an interpolated controller is not exactly the interpolation of Tustin vertex
controllers; ``beamctl verify`` measures the resulting mismatch against the continuous
K(F_x) below 500 Hz on a load grid (``discretization_mismatch``).

Tustin maps the open left half plane into the unit disc, so a stable continuous closed
loop maps to a stable discrete controller pole set; fast controller poles are not aliased
but compressed towards z = -1, which is why the synthesis bounds ||A_K||.

Anti-windup: the runtime updates ``x+ = A_d x + B_d y + L_w (u_applied - u)`` (docs/runtime.md).
``L_w`` is the dual discrete LQR gain of (A_d, C_d) at each vertex, so that while
saturated the controller runs as an observer driven by the applied output with
``A_d - L_w C_d`` Schur stable (:func:`saturated_radius`); it is interpolated like the other
matrices, and ``synthesis.export`` adds knots where the interpolation is not stable.
"""

from __future__ import annotations

import math
import numpy as np
from numpy.typing import NDArray
import scipy.linalg

from rt_core.schedule import PiecewiseAffine

__all__ = ["tustin", "anti_windup_gain", "saturated_radius", "affine_through"]


def tustin(A: NDArray, B: NDArray, C: NDArray, D: NDArray, Ts: float, f_prewarp_hz: float | None = None
           ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Bilinear transformation s = c (z - 1)/(z + 1), c = 2/Ts, or w_p / tan(w_p Ts / 2) with pre-warping.

    ``K_d(e^{j w Ts}) = K_c(j c tan(w Ts / 2))``: exact at DC and, with pre-warping, at w_p.
    """
    c = 2.0 / Ts if f_prewarp_hz is None else 2 * math.pi * f_prewarp_hz / math.tan(math.pi * f_prewarp_hz * Ts)
    n = A.shape[0]
    E = np.eye(n) - A / c
    Ad = np.linalg.solve(E, np.eye(n) + A / c)
    EB = np.linalg.solve(E, B)
    Bd = 2.0 / c * EB  # so that Cd (zI - Ad)^-1 Bd + Dd reproduces K_c at s = c (z-1)/(z+1)
    Cd = np.linalg.solve(E.T, C.T).T
    Dd = D + C @ EB / c
    return Ad, Bd, Cd, Dd


def affine_through(F0: float, M0: NDArray, F1: float, M1: NDArray) -> tuple[NDArray, NDArray]:
    """``(M_e, M_g)`` with ``M_e + F M_g`` equal to M0 at F0 and M1 at F1 (loads in N, ``F0 < F1``).

    One matrix of :meth:`rt_core.schedule.PiecewiseAffine.affine` (new, writable arrays).
    """
    p = PiecewiseAffine.affine(F0, {"M": M0}, F1, {"M": M1})
    return np.array(p.e["M"][0]), np.array(p.g["M"][0])


def anti_windup_gain(Ad: NDArray, Cd: NDArray, r: float = 1.0) -> NDArray[np.float64]:
    """Dual discrete LQR gain L with ``Ad - L Cd`` Schur stable (Q = I, R = r I in the controller's coordinates)."""
    n, m = Ad.shape[0], Cd.shape[0]
    P = scipy.linalg.solve_discrete_are(Ad.T, Cd.T, np.eye(n), r * np.eye(m))
    return Ad @ P @ Cd.T @ np.linalg.inv(Cd @ P @ Cd.T + r * np.eye(m))


def saturated_radius(Ad: NDArray, Cd: NDArray, Lw: NDArray) -> float:
    """Spectral radius of ``Ad - Lw Cd``, the controller's dynamics while its output saturates (< 1: stable)."""
    return float(np.abs(np.linalg.eigvals(Ad - Lw @ Cd)).max())
