"""The weighted generalised plant P_ol,w(F_x, s) of eq. 32-46, affine in F_x.

Inputs ``w_w = [d_w; n_w]`` (weighted disturbance moments and noise, eq. 44: d = W_d d_w,
n = W_n n_w) and ``u`` (V); outputs ``z_w = [W_y y_t; W_u u; W_r u]`` and ``y = C_y x + n`` (V);
``W_r`` is our roll-off weight (``synthesis.weights.W_r``; absent when ``W_r_p = 0``).
States per channel: ``[plant (17), W_n (p_n), W_y (p_y), W_r (p_r), x_i]``; ``x_i`` is the integrator of
``synthesis.integral``'s factor F_i = (s + w_i)/s (present when ``weights.I_fc_hz > 0`` and ``augmented``):
the synthesis' input ``u`` is then v, and the plant, W_u and W_r see ``F_i v``. Only the plant block depends
on F_x, so ``A(F_x) = A_e + F_x A_g`` exactly, with B, C, D constant: the polytopic
problem of section 4.3 has parameter-independent B_2, C_2, D_12, D_21, which is what
makes the vertex controllers interpolate to K(F_x) of eq. 48.

For channels y and z the generalised plant is block diagonal: inputs
``[d_y, d_z, n_y, n_z]`` and ``[u_y, u_z]``, outputs ``[y_t,y, y_t,z, u_t,y, u_t,z, r_t,y, r_t,z]`` and ``[y_y, y_z]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
import scipy.linalg

from rt_core.schedule import PiecewiseAffine
from synthesis.model.plant import LPVPlant, build_plant
from synthesis.integral import integral_gain
from synthesis.params import DesignParams
from synthesis.weights import W_n, W_r, W_y
from synthesis.lpv.core import Vertex  # noqa: F401  (the toolbox's partitioned state space, re-exported)

__all__ = ["GeneralizedPlant", "Vertex", "build_generalized_plant"]


@dataclass(frozen=True)
class GeneralizedPlant:
    """P_ol,w(F_x) with ``A(F_x) = A_e + F_x A_g``; everything else constant."""

    A_e: NDArray[np.float64]
    A_g: NDArray[np.float64]
    B1: NDArray[np.float64]
    B2: NDArray[np.float64]
    C1: NDArray[np.float64]
    C2: NDArray[np.float64]
    D11: NDArray[np.float64]
    D12: NDArray[np.float64]
    D21: NDArray[np.float64]
    n_channels: int
    plant: LPVPlant
    F_x_min: float
    F_x_max: float
    #: w_i (rad/s) of the integral factor F_i = (s + w_i)/s at the plant input (``synthesis.integral``), None without
    integral: float | None = None

    @property
    def order(self) -> int:
        return self.A_e.shape[0]

    @property
    def integrator_states(self) -> list[int]:
        """Indices of the integral factor's states x_i (the last state of each channel; empty without)."""
        if self.integral is None:
            return []
        per = self.order // self.n_channels
        return [per * (c + 1) - 1 for c in range(self.n_channels)]

    @property
    def schedule(self) -> PiecewiseAffine:
        """``A(F_x)`` as one affine segment on ``[F_x_min, F_x_max]`` (N); name ``"A"``, views of A_e, A_g.

        Built on each access (views, a few microseconds), so that the plant holds nothing but its fields.
        """
        return PiecewiseAffine(knots=[self.F_x_min, self.F_x_max], e={"A": self.A_e}, g={"A": self.A_g})

    def at(self, F_x: float) -> Vertex:
        """The generalised plant frozen at load F_x (N; not clamped: outside the range A(F_x) is extrapolated)."""
        (A,) = self.schedule.at(F_x, "A")
        return Vertex(A=A, B1=self.B1, B2=self.B2, C1=self.C1, C2=self.C2,
                      D11=self.D11, D12=self.D12, D21=self.D21)

    def vertices(self) -> tuple[Vertex, Vertex]:
        """The polytope's vertices at F_x_min and F_x_max (section 4.3)."""
        return self.at(self.F_x_min), self.at(self.F_x_max)


def _channel(design: DesignParams, plant: LPVPlant, augmented: bool) -> dict[str, NDArray]:
    w = design.weights
    wn, wy, wr = W_n(w), W_y(w), W_r(w)
    w_i = integral_gain(w) if augmented else None
    n_p, n_n, n_y, n_r = plant.order, wn.n, wy.n, (wr.n if wr is not None else 0)
    n_i = 1 if w_i is not None else 0
    N = n_p + n_n + n_y + n_r + n_i
    p, nn = slice(0, n_p), slice(n_p, n_p + n_n)
    yy, rr = slice(n_p + n_n, n_p + n_n + n_y), slice(n_p + n_n + n_y, N - n_i)
    n_z = 3 if wr is not None else 2
    A_e = np.zeros((N, N))
    A_g = np.zeros((N, N))
    A_e[p, p] = plant.A_e
    A_g[p, p] = plant.A_g
    A_e[nn, nn] = wn.A
    A_e[yy, yy] = wy.A
    A_e[yy, p] = wy.B @ plant.C_yt         # W_y is driven by the performance output y_t = C_yt x
    B1 = np.zeros((N, 2))
    B1[p, 0:1] = plant.B_d * w.W_d         # d = W_d d_w
    B1[nn, 1:2] = wn.B                     # n = W_n n_w
    B2 = np.zeros((N, 1))
    B2[p] = plant.B_u
    C1 = np.zeros((n_z, N))
    C1[0:1, p] = wy.D @ plant.C_yt
    C1[0:1, yy] = wy.C
    D12 = np.zeros((n_z, 1))
    D12[1, 0] = w.W_u
    if wr is not None:                     # r_t = W_r u
        A_e[rr, rr] = wr.A
        B2[rr] = wr.B
        C1[2:3, rr] = wr.C
        D12[2, 0] = wr.D[0, 0]
    C2 = np.zeros((1, N))
    C2[0, p] = plant.C_y[0]
    C2[0, nn] = wn.C[0]
    D21 = np.array([[0.0, wn.D[0, 0]]])
    if w_i is not None:                    # u = F_i v: x_i' = v, u = w_i x_i + v
        ii = N - 1
        B2[ii, 0] = 1.0                    # every block driven by u also sees w_i x_i
        A_e[p, ii] = plant.B_u[:, 0] * w_i
        C1[1, ii] = w.W_u * w_i
        if wr is not None:
            A_e[rr, ii] = wr.B[:, 0] * w_i
            C1[2, ii] = wr.D[0, 0] * w_i
    return dict(A_e=A_e, A_g=A_g, B1=B1, B2=B2, C1=C1, C2=C2, D11=np.zeros((n_z, 2)), D12=D12, D21=D21)


def build_generalized_plant(design: DesignParams, n_channels: int = 1, *, augmented: bool = True) -> GeneralizedPlant:
    """The weighted generalised plant of eq. 35/37 for one channel (y) or two (y, z).

    ``augmented``: with the integral factor F_i in front of the plant input when the weights ask for one
    (``weights.I_fc_hz > 0``): the plant the synthesis solves for, whose controller is K'. False: the plant
    that K = F_i K', the controller that runs, is checked against (``beamctl verify``).
    """
    if n_channels not in (1, 2):
        raise ValueError(f"n_channels must be 1 or 2, got {n_channels}")
    plant = build_plant(design.model, n_channels=1)
    ch = _channel(design, plant, augmented)
    if n_channels == 1:
        mats = ch
    else:
        bd = scipy.linalg.block_diag
        # block-diagonal, then reorder the signal groups: w = [d_y, d_z, n_y, n_z],
        # z = [yt_y, yt_z, ut_y, ut_z(, rt_y, rt_z)]
        w_perm = [0, 2, 1, 3]
        n_z = ch["C1"].shape[0]
        z_perm = [c * n_z + i for i in range(n_z) for c in range(2)]
        mats = {k: bd(ch[k], ch[k]) for k in ("A_e", "A_g", "B2", "C2", "D12", "D21", "B1", "C1", "D11")}
        mats["B1"] = mats["B1"][:, w_perm]
        mats["C1"] = mats["C1"][z_perm, :]
        mats["D12"] = mats["D12"][z_perm, :]
        mats["D11"] = mats["D11"][np.ix_(z_perm, w_perm)]
        mats["D21"] = mats["D21"][:, w_perm]
    return GeneralizedPlant(**mats, n_channels=n_channels, plant=build_plant(design.model, n_channels),
                            F_x_min=design.model.F_x_min, F_x_max=design.model.F_x_max,
                            integral=integral_gain(design.weights) if augmented else None)
