"""Linear check of a controller against the truth plant: closed-loop spectral radius at frozen loads.

Without the voltage limit and with F_x frozen, the sampled truth plant (exact discretisation, the
emulator's delay: by default 1.5 samples, u_k held over [t_k+1, t_k+2)) and the discrete
controller of the artifact form one linear system. Its spectral radius below 1 means the lock-step
emulation is stable at that load; above 1, the frequency of the dominant eigenvalue says which
mode escapes (e.g. spillover of the third bending mode, which the one-mode design model lacks).
"""

from __future__ import annotations

import math

import numpy as np

from hil.emulator import _discretise
from hil.truth import TruthModel
from synthesis.model.lti import freqresp

__all__ = ["closed_loop_radius", "loop_gain", "sampled_plane"]


def sampled_plane(model: TruthModel, loads_N) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """One plane of the truth plant sampled exactly at each load (N), with the emulator's delay.

    Returns ``(Phi, Gu_early, Gu_late, C, m)``: ``z_k+1 = Phi z_k + Gu_early u_k-m-1 + Gu_late u_k-m``,
    ``y_k = C z_k`` (:meth:`hil.truth.TruthModel.delay`: m whole samples and a fraction on the RK4 grid).
    """
    T = 1.0 / model.params.f_s
    m, j, _ = model.delay()
    Phi, Gu, _, _, Gu_late = _discretise(model, np.asarray(loads_N, float), T,
                                         late_fraction=1.0 - j / model.substeps())
    Gu_early = Gu - Gu_late if j else np.zeros_like(Gu)
    C = np.zeros(Phi.shape[1])
    C[model.rf.n + 2 * model.n_modes:] = model.sg.C[0]
    return Phi, Gu_early, Gu_late, C, m


def closed_loop_radius(model: TruthModel, art, loads_N: list[float]) -> list[dict]:
    """Spectral radius and frequency (Hz) of the dominant closed-loop eigenvalue at each load (N).

    The emulator's delay (:meth:`hil.truth.TruthModel.delay`, m whole samples and j of N sub-steps)
    enters as a line of past outputs: ``z_k+1 = Phi z_k + Gu_early u_k-m-1 + Gu_late u_k-m``.
    """
    T = 1.0 / model.params.f_s
    Phi, Gu_early, Gu_late, C, m = sampled_plane(model, loads_N)
    nz = Phi.shape[1]
    nw = m + 1  # stored past outputs u_k-1 .. u_k-m-1, two channels each
    out = []
    for i, F in enumerate(loads_N):
        Ad, Bd, Cd, Dd = art.discrete_at(float(min(max(F, art.F_x_min), art.F_x_max)))  # the runtime clamps F_x
        nc = Ad.shape[0]
        N = 2 * nz + nc + 2 * nw
        c = slice(2 * nz, 2 * nz + nc)
        Cy = np.zeros((2, N))
        for p in range(2):
            Cy[p, p * nz:(p + 1) * nz] = C
        U = Dd @ Cy  # u_k as a function of the state
        U[:, c] += Cd

        def w(idx: int) -> np.ndarray:  # the row map of u_k-idx (idx = 0: the output now)
            if idx == 0:
                return U
            R = np.zeros((2, N))
            R[:, 2 * nz + nc + 2 * (idx - 1):2 * nz + nc + 2 * idx] = np.eye(2)
            return R

        A = np.zeros((N, N))
        for p in range(2):
            s = slice(p * nz, (p + 1) * nz)
            A[s, s] = Phi[i]
            A[s] += np.outer(Gu_late[i], w(m)[p]) + np.outer(Gu_early[i], w(m + 1)[p])
        A[c] = Bd @ Cy
        A[c, c] += Ad
        for idx in range(1, nw + 1):  # u_k-idx at k+1 is u_k-idx+1 at k
            A[2 * nz + nc + 2 * (idx - 1):2 * nz + nc + 2 * idx] = w(idx - 1)
        ev = np.linalg.eigvals(A)
        k = int(np.argmax(np.abs(ev)))
        out.append({"F_x_N": float(F), "radius": float(abs(ev[k])),
                    "frequency_hz": float(abs(np.angle(ev[k])) / (2 * math.pi * T))})
    return out


def loop_gain(model: TruthModel, art, F_x: float, f_hz) -> tuple[np.ndarray, np.ndarray]:
    """``(K, L)`` at frequencies ``f_hz`` (Hz): the artifact's continuous controller K(F_x) (y channel,
    V/V) and the loop gain L = K P_truth with the truth plant's u -> y response (delay included).

    |L| < 1 through the third mode's band (818-1019 Hz) is what the roll-off weight W_r is for.
    """
    f = np.asarray(f_hz, float)
    K = freqresp(*art.continuous_at(min(max(F_x, art.F_x_min), art.F_x_max)), 2 * np.pi * f)[:, 0, 0]  # clamped
    return K, K * model.frequency_response_u_to_y(F_x, f)
