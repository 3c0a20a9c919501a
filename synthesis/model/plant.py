"""The LPV beam-column plant with electrical components (paper eq. 26-28).

Per channel (y or z) the signal chain of Fig. 4 is::

    u (V) -> G_rf -> G_pa -> u_b (V) -> G_b(F_x) -> y_b (strain) -> G_sg -> G_rt -> y (V)
                               d (N mm) ---^

so the state of one channel is ``[x_rf (rf_order), q (mm), q' (mm/s), x_sg (sg_order),
x_rt (pade_order)]`` (with ``design_modes = 2``: ``q = [q_1, q_3]``, see
:func:`synthesis.model.modal.design_beam_block`). Only the beam block depends on F_x, and only affinely, so
``A(F_x) = A_e + F_x A_g`` holds exactly (eq. 28); ``B_u``, ``B_d`` and ``C_y`` are constant
and the plant is strictly proper (eq. 27, the Butterworth filter has no feedthrough).
Two channels are assembled block-diagonally (eq. 26: P = diag(P_y, P_z)), channel y first.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
import scipy.linalg

from synthesis.model.electrical import pade_delay, reconstruction_filter, strain_amplifier_filter
from synthesis.model.lti import freqresp
from synthesis.model.modal import ModalModel, build_modal_model, design_beam_block
from synthesis.params import ModelParams

__all__ = ["LPVPlant", "build_plant"]


@dataclass(frozen=True)
class LPVPlant:
    """``x' = (A_e + F_x A_g) x + B_u u + B_d d``, ``y = C_y x`` (eq. 27, 28).

    Units: u in V (real-time output), d in N mm (disturbance moments), y in V
    (strain-amplifier output as sampled). ``C_q`` maps the state to the modal displacement q
    (mm). The beam strain at the amplifier input is ``y_b = C_yb x + D_yb_u u + D_yb_d d``
    (eq. 19 with the static correction). ``blocks`` names the state slices of channel 0
    (``rf, beam, sg, rt``); channel k is offset by k times the channel order.
    ``C_yt`` is the performance output y_t of the synthesis (V): the measured strain ``C_y`` (eq. 42).
    """

    A_e: NDArray[np.float64]
    A_g: NDArray[np.float64]
    B_u: NDArray[np.float64]
    B_d: NDArray[np.float64]
    C_y: NDArray[np.float64]
    C_q: NDArray[np.float64]
    C_yt: NDArray[np.float64]
    C_yb: NDArray[np.float64]
    D_yb_u: NDArray[np.float64]
    D_yb_d: NDArray[np.float64]
    n_channels: int
    blocks: dict[str, slice]
    F_x_min: float
    F_x_max: float
    modal: ModalModel = field(repr=False)

    @property
    def order(self) -> int:
        """Number of states of the whole plant."""
        return self.A_e.shape[0]

    def A(self, F_x: float) -> NDArray[np.float64]:
        """System matrix A(F_x) = A_e + F_x A_g (eq. 28), F_x in N."""
        return self.A_e + F_x * self.A_g

    def freqresp_u_to_y(self, F_x: float, f_hz: NDArray) -> NDArray[np.complex128]:
        """P(F_x, j 2 pi f) of eq. 29, shape (len(f), n_channels, n_channels), V/V."""
        return freqresp(self.A(F_x), self.B_u, self.C_y, np.zeros((self.n_channels,) * 2),
                        2 * np.pi * np.asarray(f_hz, dtype=float))

    def freqresp_d_to_y(self, F_x: float, f_hz: NDArray) -> NDArray[np.complex128]:
        """d -> y (V per N mm), the open-loop path of Fig. 7 before weighting."""
        return freqresp(self.A(F_x), self.B_d, self.C_y, np.zeros((self.n_channels,) * 2),
                        2 * np.pi * np.asarray(f_hz, dtype=float))

    def channel(self, k: int) -> "LPVPlant":
        """The single-channel plant of channel k (0 = y, 1 = z)."""
        if not 0 <= k < self.n_channels:
            raise ValueError(f"channel must be in [0, {self.n_channels - 1}], got {k}")
        n = self.order // self.n_channels
        s = slice(k * n, (k + 1) * n)
        return LPVPlant(A_e=self.A_e[s, s], A_g=self.A_g[s, s], B_u=self.B_u[s, k:k + 1],
                        B_d=self.B_d[s, k:k + 1], C_y=self.C_y[k:k + 1, s], C_q=self.C_q[k:k + 1, s], C_yt=self.C_yt[k:k + 1, s],
                        C_yb=self.C_yb[k:k + 1, s], D_yb_u=self.D_yb_u[k:k + 1, k:k + 1], D_yb_d=self.D_yb_d[k:k + 1, k:k + 1], n_channels=1,
                        blocks=self.blocks, F_x_min=self.F_x_min, F_x_max=self.F_x_max, modal=self.modal)


def _channel(p: ModelParams, modal: ModalModel) -> tuple[dict[str, NDArray], dict[str, slice]]:
    """Matrices of one channel (y = z)."""
    rf = reconstruction_filter(p).scaled(p.G_pa)          # u -> u_b (V at the actuator)
    bss = design_beam_block(p, modal)
    sg = strain_amplifier_filter(p).scaled(p.G_sg)         # y_b (strain) -> V
    rt = pade_delay(p)
    n_rf, n_b, n_sg = rf.n, bss["A_b_e"].shape[0], sg.n
    n_rt = 0 if rt is None else rt.n
    n = n_rf + n_b + n_sg + n_rt
    blocks = {"rf": slice(0, n_rf), "beam": slice(n_rf, n_rf + n_b),
              "sg": slice(n_rf + n_b, n_rf + n_b + n_sg), "rt": slice(n_rf + n_b + n_sg, n)}
    A_e = np.zeros((n, n))
    A_g = np.zeros((n, n))
    B_u = np.zeros((n, 1))
    B_d = np.zeros((n, 1))
    r, b, s, t = blocks["rf"], blocks["beam"], blocks["sg"], blocks["rt"]
    # reconstruction filter and amplifier
    A_e[r, r] = rf.A
    B_u[r] = rf.B
    # beam: input u_b = C_rf x_rf + D_rf u (D_rf != 0 for an even-order elliptic filter)
    A_e[b, b] = bss["A_b_e"]
    A_g[b, b] = bss["A_b_g"]
    A_e[b, r] = bss["B_u_b"] @ rf.C
    B_u[b] = bss["B_u_b"] @ rf.D
    B_d[b] = bss["B_d_b"]
    # strain at the amplifier input: y_b = C_y,b x_b + D_u,b u_b + D_d,b d (eq. 19)
    C_yb = np.zeros((1, n))
    C_yb[:, b] = bss["C_y_b"]
    C_yb[:, r] = bss["D_u_b"] @ rf.C
    D_yb_u = bss["D_u_b"] @ rf.D
    D_yb_d = bss["D_d_b"]
    # strain gauge amplifier (strictly proper Butterworth)
    A_e[s, s] = sg.A
    A_e[s, :] += sg.B @ C_yb
    B_u[s] += sg.B @ D_yb_u
    B_d[s] += sg.B @ D_yb_d
    C_sg = np.zeros((1, n))
    C_sg[:, s] = sg.C  # sg.D == 0
    if rt is not None:
        A_e[t, t] = rt.A
        A_e[t, :] += rt.B @ C_sg
        C_y = rt.D @ C_sg
        C_y[:, t] += rt.C
    else:
        C_y = C_sg
    C_q = np.zeros((1, n))
    C_q[:, b] = bss["C_q1_b"]
    # y_t is the measured strain for both design models: the paper reports q from strains (eq. 53),
    # and a q_1-only y_t (tried with design_modes = 2) left ~0.02 mm of strain-q uncontrolled at DC.
    C_yt = C_y
    return dict(A_e=A_e, A_g=A_g, B_u=B_u, B_d=B_d, C_y=C_y, C_q=C_q, C_yt=C_yt, C_yb=C_yb,
                D_yb_u=np.asarray(D_yb_u), D_yb_d=np.asarray(D_yb_d)), blocks


def build_plant(p: ModelParams, n_channels: int = 2, modal: ModalModel | None = None) -> LPVPlant:
    """Build the LPV plant P(F_x, s) of eq. 26-28 for one (y) or two (y, z) channels."""
    if n_channels not in (1, 2):
        raise ValueError(f"n_channels must be 1 or 2, got {n_channels}")
    modal = build_modal_model(p) if modal is None else modal
    ch, blocks = _channel(p, modal)
    def diag(key: str) -> NDArray:
        return scipy.linalg.block_diag(*([ch[key]] * n_channels))
    return LPVPlant(A_e=diag("A_e"), A_g=diag("A_g"), B_u=diag("B_u"), B_d=diag("B_d"), C_y=diag("C_y"),
                    C_q=diag("C_q"), C_yt=diag("C_yt"), C_yb=diag("C_yb"), D_yb_u=diag("D_yb_u"), D_yb_d=diag("D_yb_d"), n_channels=n_channels,
                    blocks=blocks, F_x_min=p.F_x_min, F_x_max=p.F_x_max, modal=modal)
