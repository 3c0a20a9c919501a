"""FE model of the beam-column with piezo-elastic supports (paper section 3.1, eq. 1-9).

Euler-Bernoulli beam elements with cubic Hermite shape functions: ``n_elements`` on the
beam (paper: 32) and one on each axial extension, so ``n_elements + 2`` elements and
``n_elements + 3`` nodes. Node numbering is the paper's (1-based in the text, 0-based
in arrays): node 1 at x = -l_ext, node 2 at x = 0 (support A), the sensor node at
x_s = l_b/2 (paper: node 18), node N-1 at x = l_b (support B), node N at l_b + l_ext.

DOFs. Each node carries four DOFs ``[v, w, theta_v, theta_w]``: the lateral
displacements in y and z (mm) and the slopes ``theta_v = dv/dx``, ``theta_w = dw/dx``
(rad). Using slopes for both planes makes the two bending planes share identical
matrices; the 140-DOF matrices of the paper are assembled from one *plane* model
(DOFs ``[v, theta]`` per node) by :func:`plane_to_full`.

Equation of motion (eq. 1): ``M r'' + D_zeta r' + (K_e - F_x K_g) r = B_u0 u_b + B_d0 d``
with F_x > 0 compressive (N). ``K_g`` holds the consistent geometric stiffness of the
beam elements (the axial load passes through the membrane springs at nodes 2 and N-1,
not through the extensions) minus the load-proportional support stiffening of eq. 3, so
that ``K_e - F_x K_g`` contains ``+F_x k_l_g`` and ``+F_x k_r_g`` at the support DOFs.

Inputs and output. ``B_u0`` (eq. 5) puts the actuator force Theta (N/V) on the lateral
DOFs of the first and last node. ``B_d0`` (eq. 7) puts the disturbance moments M_d,y/z
(N mm) on the slope DOFs of the support nodes, +1 at A and -1 at B: equal and opposite
end moments that bow the beam into its first mode (our reading of eq. 7, whose printed
sign pattern is garbled). ``C_y0`` (eq. 8, 9) gives the bending strain on the +y/+z
surface at x_s, ``eps = -r_b v''(x_s)``, the curvature averaged over the two elements
that meet at the sensor node: a positive deflection gives a positive (tensile) strain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
import scipy.linalg

from synthesis.params import ModelParams

__all__ = ["FEModel", "PlaneFE", "build_plane_fe", "build_fe_model", "plane_to_full",
           "rayleigh_coefficients", "element_matrices"]


def element_matrices(EI: float, rhoA: float, L: float) -> tuple[NDArray, NDArray, NDArray]:
    """Element stiffness, consistent mass and consistent geometric stiffness (per N of compression).

    DOFs ``[v1, theta1, v2, theta2]``. Standard cubic Hermite element, e.g. Przemieniecki,
    *Theory of Matrix Structural Analysis* (1968), ch. 5 and 15.
    """
    k = EI / L**3 * np.array([[12, 6 * L, -12, 6 * L],
                              [6 * L, 4 * L**2, -6 * L, 2 * L**2],
                              [-12, -6 * L, 12, -6 * L],
                              [6 * L, 2 * L**2, -6 * L, 4 * L**2]], dtype=float)
    m = rhoA * L / 420.0 * np.array([[156, 22 * L, 54, -13 * L],
                                     [22 * L, 4 * L**2, 13 * L, -3 * L**2],
                                     [54, 13 * L, 156, -22 * L],
                                     [-13 * L, -3 * L**2, -22 * L, 4 * L**2]], dtype=float)
    g = 1.0 / (30.0 * L) * np.array([[36, 3 * L, -36, 3 * L],
                                     [3 * L, 4 * L**2, -3 * L, -L**2],
                                     [-36, -3 * L, 36, -3 * L],
                                     [3 * L, -L**2, -3 * L, 4 * L**2]], dtype=float)
    return k, m, g


def rayleigh_coefficients(omega_1: float, omega_3: float, zeta_1: float, zeta_3: float) -> tuple[float, float]:
    """Rayleigh damping ``D = alpha M + beta K_e`` from two modal damping ratios (eq. 2)."""
    f = 2.0 * omega_1 * omega_3 / (omega_3**2 - omega_1**2)
    alpha = f * (omega_3 * zeta_1 - omega_1 * zeta_3)
    beta = f * (-zeta_1 / omega_3 + zeta_3 / omega_1)
    return float(alpha), float(beta)


@dataclass(frozen=True)
class PlaneFE:
    """FE matrices of one bending plane, DOFs ``[v, theta]`` per node (2 per node).

    Attributes are in mm, N, s, t. ``B_u0`` is [n x 1] (N/V), ``B_d0`` [n x 1] (per N mm),
    ``C_y0`` [1 x n] (strain per mm). ``x_nodes`` in mm, ``sensor_node``, ``support_nodes``
    0-based node indices.
    """

    M: NDArray[np.float64]
    D_zeta: NDArray[np.float64]
    K_e: NDArray[np.float64]
    K_g: NDArray[np.float64]
    B_u0: NDArray[np.float64]
    B_d0: NDArray[np.float64]
    C_y0: NDArray[np.float64]
    x_nodes: NDArray[np.float64]
    sensor_node: int
    support_nodes: tuple[int, int]
    alpha: float
    beta: float

    @property
    def n_dof(self) -> int:
        return self.M.shape[0]

    def dof_v(self, node: int) -> int:
        """Index of the lateral displacement DOF of a (0-based) node."""
        return 2 * node

    def dof_theta(self, node: int) -> int:
        """Index of the slope DOF of a (0-based) node."""
        return 2 * node + 1


def build_plane_fe(p: ModelParams) -> PlaneFE:
    """Assemble the FE matrices of one bending plane (eq. 1-9) from the parameters."""
    n_b = p.n_elements
    n_el = n_b + 2
    n_nodes = n_el + 1
    n = 2 * n_nodes
    L_b = p.l_b / n_b
    EI_b = p.EI_b
    rhoA_b = p.rho_b_t_per_mm3 * np.pi * p.r_b**2
    EI_ext = p.E_ext * p.b_ext**4 / 12.0
    rhoA_ext = p.rho_ext_t_per_mm3 * p.b_ext**2

    x_nodes = np.concatenate(([-p.l_ext], np.linspace(0.0, p.l_b, n_b + 1), [p.l_b + p.l_ext]))
    M = np.zeros((n, n))
    K_e = np.zeros((n, n))
    K_g = np.zeros((n, n))
    for e in range(n_el):
        on_beam = 0 < e < n_el - 1
        L = L_b if on_beam else p.l_ext
        k, m, g = element_matrices(EI_b if on_beam else EI_ext, rhoA_b if on_beam else rhoA_ext, L)
        idx = np.arange(2 * e, 2 * e + 4)
        M[np.ix_(idx, idx)] += m
        K_e[np.ix_(idx, idx)] += k
        if on_beam:  # the axial load is carried by the beam between the membrane springs only
            K_g[np.ix_(idx, idx)] += g

    first, last = 0, n_nodes - 1
    sup_a, sup_b = 1, n_nodes - 2
    sensor = 1 + n_b // 2
    for node in (sup_a, sup_b):  # membrane springs, eq. 3: k = k_e + F_x k_g (stiffening)
        K_e[2 * node, 2 * node] += p.k_l_e
        K_e[2 * node + 1, 2 * node + 1] += p.k_r_e
        K_g[2 * node, 2 * node] -= p.k_l_g
        K_g[2 * node + 1, 2 * node + 1] -= p.k_r_g
    for node in (first, last):  # short-circuited stack actuators
        K_e[2 * node, 2 * node] += p.k_p
    K_e[2 * sensor, 2 * sensor] += p.k_s
    M[2 * sensor, 2 * sensor] += p.m_s_t

    B_u0 = np.zeros((n, 1))
    B_u0[2 * first, 0] = p.Theta
    B_u0[2 * last, 0] = p.Theta
    B_d0 = np.zeros((n, 1))
    B_d0[2 * sup_a + 1, 0] = 1.0
    B_d0[2 * sup_b + 1, 0] = -1.0

    # Curvature v'' at the sensor node from the two adjacent beam elements (xi = 1 of the
    # left element, xi = 0 of the right one), averaged.
    C_y0 = np.zeros((1, n))
    L = L_b
    dd_end = np.array([6.0, 2.0 * L, -6.0, 4.0 * L]) / L**2      # v'' at the element's right end
    dd_start = np.array([-6.0, -4.0 * L, 6.0, -2.0 * L]) / L**2  # v'' at the element's left end
    left = np.arange(2 * (sensor - 1), 2 * (sensor - 1) + 4)
    right = np.arange(2 * sensor, 2 * sensor + 4)
    C_y0[0, left] += 0.5 * dd_end
    C_y0[0, right] += 0.5 * dd_start
    C_y0 *= -p.r_b

    # Rayleigh damping from the unloaded first and third bending modes (eq. 2).
    w2 = scipy.linalg.eigh(K_e, M, eigvals_only=True, subset_by_index=[0, 2])
    omega = np.sqrt(w2)
    alpha, beta = rayleigh_coefficients(omega[0], omega[2], p.zeta_1, p.zeta_3)
    D_zeta = alpha * M + beta * K_e
    return PlaneFE(M=M, D_zeta=D_zeta, K_e=K_e, K_g=K_g, B_u0=B_u0, B_d0=B_d0, C_y0=C_y0,
                   x_nodes=x_nodes, sensor_node=sensor, support_nodes=(sup_a, sup_b),
                   alpha=alpha, beta=beta)


def plane_to_full(mat: NDArray, kind: str) -> NDArray:
    """Assemble a 4-DOF-per-node matrix of both planes from a 2-DOF-per-node plane matrix.

    ``kind`` is ``"square"`` (n x n), ``"input"`` (n x 1 -> 2n x 2, columns y, z) or
    ``"output"`` (1 x n -> 2 x 2n, rows y, z). Full DOF order per node: ``[v, w, theta_v, theta_w]``.
    """
    n = mat.shape[0] if kind != "output" else mat.shape[1]
    n_nodes = n // 2
    # plane DOF j of node i -> full index 4 i + 2 j + plane
    y_idx = np.array([4 * i + 2 * j for i in range(n_nodes) for j in range(2)])
    z_idx = y_idx + 1
    if kind == "square":
        out = np.zeros((2 * n, 2 * n))
        out[np.ix_(y_idx, y_idx)] = mat
        out[np.ix_(z_idx, z_idx)] = mat
    elif kind == "input":
        out = np.zeros((2 * n, 2))
        out[y_idx, 0] = mat[:, 0]
        out[z_idx, 1] = mat[:, 0]
    elif kind == "output":
        out = np.zeros((2, 2 * n))
        out[0, y_idx] = mat[0, :]
        out[1, z_idx] = mat[0, :]
    else:
        raise ValueError(f"kind must be 'square', 'input' or 'output', got {kind!r}")
    return out


@dataclass(frozen=True)
class FEModel:
    """The paper's full FE model, both planes (4 DOFs per node: 140 DOFs with 32 beam elements).

    ``B_u0``, ``B_d0`` are [n x 2] (columns y, z); ``C_y0`` is [2 x n] (rows y, z).
    """

    M: NDArray[np.float64]
    D_zeta: NDArray[np.float64]
    K_e: NDArray[np.float64]
    K_g: NDArray[np.float64]
    B_u0: NDArray[np.float64]
    B_d0: NDArray[np.float64]
    C_y0: NDArray[np.float64]
    plane: PlaneFE

    @property
    def n_dof(self) -> int:
        return self.M.shape[0]


def build_fe_model(p: ModelParams) -> FEModel:
    """The full two-plane FE model of eq. 1-9."""
    pl = build_plane_fe(p)
    return FEModel(M=plane_to_full(pl.M, "square"), D_zeta=plane_to_full(pl.D_zeta, "square"),
                   K_e=plane_to_full(pl.K_e, "square"), K_g=plane_to_full(pl.K_g, "square"),
                   B_u0=plane_to_full(pl.B_u0, "input"), B_d0=plane_to_full(pl.B_d0, "input"),
                   C_y0=plane_to_full(pl.C_y0, "output"), plane=pl)
