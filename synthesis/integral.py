"""Integral action: an integrator at the controller output, augmented to the plant and kept in the controller.

The paper's W_y has a finite DC gain (1/W_y_a = 1000), so the loop gain at DC stays finite (|L(0)|
~ 10-40 on our designs) and a constant imperfection leaves a residual deflection of the passive value
over 1 + |L(0)|. Here the synthesis designs K' for the plant with the fixed factor
``F_i(s) = (s + w_i)/s`` in front of its input (``synthesis.genplant``, one state ``x_i`` per channel,
last) and the artifact carries ``K = F_i K'``: an integrator in every controller output, so |K(0)| and
|L(0)| are infinite unless K' has a zero at s = 0. K' cannot cancel the pole exactly (the closed loop
would keep a marginal hidden mode, which no strict LMI admits), but it can come close; the default
W_y_a (1e-4, 10x the paper's DC weight) makes the low-frequency performance bind, so a near-cancelling
K' costs gamma (measured: without it, |L(0)| at 1e-3 Hz fell to 26-31 on one synthesis).

Tried and measured worse: W_y_a -> 1e-5 alone (gamma ~9e3: the LMIs could not resolve a weight pole at
0.0126 rad/s), a leaky factor (s + w_i)/(s + w_leak) (cancelled: |L(0)| 25-49), and an integrator on
the measured strain as a second measurement (singular, gamma ~3e5 for a closed loop of norm 17).

Realisation of F_i per output channel: ``x_i' = v``, ``u = w_i x_i + v``. :func:`compose` appends the
integrator states after K' (last ``n_u`` states); :func:`peel` undoes it and checks the structure.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from synthesis.params import WeightParams

__all__ = ["integral_gain", "compose", "peel"]


def integral_gain(weights: WeightParams) -> float | None:
    """``w_i = 2 pi I_fc_hz`` in rad/s, or None when ``weights.I_fc_hz = 0`` (no integrator)."""
    return None if weights.I_fc_hz == 0 else 2 * math.pi * weights.I_fc_hz


def compose(A: NDArray, B: NDArray, C: NDArray, D: NDArray, w_i: float
            ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """``K = F_i K'``: states ``[x_K', x_i]`` (``x_i`` one per output): ``x_i' = v``, ``u = w_i x_i + v``."""
    n, nu = A.shape[0], C.shape[0]
    Ak = np.block([[A, np.zeros((n, nu))], [C, np.zeros((nu, nu))]])
    Bk = np.vstack([B, D])
    Ck = np.hstack([C, w_i * np.eye(nu)])
    return Ak, Bk, Ck, D.copy()


def peel(A: NDArray, B: NDArray, C: NDArray, D: NDArray, w_i: float, *, rtol: float = 1e-9
         ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """K' from ``K = F_i K'`` (:func:`compose`'s layout); ValueError if K does not have that structure.

    For the F_x coefficients (``*_g``) of an affine K pass ``w_i = 0`` (the factor does not depend on the load).
    """
    nu = C.shape[0]
    n = A.shape[0] - nu
    Kp = A[:n, :n], B[:n], C[:, :n], D
    expect = compose(*Kp, w_i)
    scale = max(1.0, *(float(np.abs(M).max()) for M in (A, B, C, D)))
    err = max(float(np.abs(a - e).max()) for a, e in zip((A, B, C, D), expect))
    if err > rtol * scale:
        raise ValueError(f"controller is not F_i K' with an integrator in each output, w_i = {w_i:g} rad/s "
                         f"(structure error {err:.3g}, tolerance {rtol * scale:.3g})")
    return Kp
