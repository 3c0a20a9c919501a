"""The LPV example of Wu, Yang, Packard & Becker (1996), as LPVTools' "Grid_Synthesis" tutorial builds it.

Data: as Wu et al. 1996 and LPVTools' tutorial give them (plant, weights, interconnection, grid, rate bound,
basis). :func:`plant` returns the weighted interconnection as a :class:`GriddedLPV` with 8 states
(G 4, W_n 2, W_r 2), inputs [d_f, d_r (2), d_n (2), u (2)], outputs [W_u u (2), W_p (v - W_r d_r) (2),
y (2)]. LPVTools publishes ``normlpv = 0.9250`` for it: the back-off level at BackOffFactor 1.02
(docs/notes/lpvtools_grid_synthesis.md), so the minimum it found is about 0.925 / 1.02 = 0.907.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from synthesis.lpv.system import GriddedLPV, trig_basis

__all__ = ["plant", "plant_matrices", "PUBLISHED_NORMLPV", "PUBLISHED_BACKOFF", "GRID", "RATE_BOUND"]

#: LPVTools' Grid_Synthesis: ``[Klpv, normlpv] = lpvsyn(H, 2, 2, Xb, Yb, lpvsynOptions('BackOffFactor', 1.02))``
PUBLISHED_NORMLPV = 0.9250
PUBLISHED_BACKOFF = 1.02
GRID = np.linspace(-np.pi, np.pi, 7)
RATE_BOUND = 5.0  # |d rho/dt| <= 5 rad/s


def plant_matrices(rho: float) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """(A, B, C, D) of the weighted interconnection at rho (8 states, 7 inputs, 6 outputs)."""
    c, s = np.cos(rho), np.sin(rho)
    A_G = np.array([[0.75, 2.0, c, s], [0.0, 0.5, -s, c], [0.0, 0.0, -10.0, 0.0], [0.0, 0.0, 0.0, -10.0]])
    B_G = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]])  # [f, u1, u2]
    C_G = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    I2 = np.eye(2)
    # W_n = 10 (s + 10)/(s + 1000) = 10 - 9900/(s + 1000); W_r = 20/(s + 0.2)
    a_n, b_n, c_n, d_n = -1000.0, 1.0, -9900.0, 10.0
    a_r, b_r, c_r = -0.2, 1.0, 20.0
    n = 8
    A = np.zeros((n, n))
    A[:4, :4] = A_G
    A[4:6, 4:6] = a_n * I2
    A[6:8, 6:8] = a_r * I2
    # inputs: d_f (0), d_r (1, 2), d_n (3, 4), u (5, 6)
    B = np.zeros((n, 7))
    B[:4, 0] = B_G[:, 0]          # f = W_f d_f, W_f = 1
    B[:4, 5:7] = B_G[:, 1:3]
    B[6:8, 1:3] = b_r * I2
    B[4:6, 3:5] = b_n * I2
    # outputs: W_u u (0, 1), W_p (v - W_r d_r) (2, 3), y = v - W_r d_r + W_n d_n (4, 5)
    C = np.zeros((6, n))
    D = np.zeros((6, 7))
    D[0:2, 5:7] = I2 / 280.0
    C[2:4, :4] = C_G
    C[2:4, 6:8] = -c_r * I2
    C[4:6, :4] = C_G
    C[4:6, 6:8] = -c_r * I2
    C[4:6, 4:6] = c_n * I2
    D[4:6, 3:5] = d_n * I2
    return A, B, C, D


def plant(grid: NDArray | None = None, rate_bound: float = RATE_BOUND) -> GriddedLPV:
    """The tutorial's problem: grid linspace(-pi, pi, 7), |rho_dot| <= 5, basis {1, cos rho, sin rho}."""
    return GriddedLPV.from_function(plant_matrices, GRID if grid is None else grid, n_u=2, n_y=2,
                                    rate_bounds=(-rate_bound, rate_bound), basis=trig_basis, name="rho")
