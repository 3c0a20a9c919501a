"""Small, explicit state-space helpers used to build the plant with a known state order.

python-control would do these connections too, but the LPV plant must stay exactly
affine in F_x with a documented state order (which block each state belongs to), so the
interconnections are written out here as the textbook block formulas.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
import scipy.linalg

__all__ = ["SS", "series", "zpk_to_ss", "freqresp"]


@dataclass(frozen=True)
class SS:
    """A continuous LTI system ``x' = A x + B u, y = C x + D u`` (plain arrays)."""

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    C: NDArray[np.float64]
    D: NDArray[np.float64]

    @property
    def n(self) -> int:
        return self.A.shape[0]

    def scaled(self, gain: float) -> "SS":
        """The system followed by a constant gain."""
        return SS(self.A, self.B, gain * self.C, gain * self.D)


def series(first: SS, second: SS) -> SS:
    """``second`` after ``first`` (y = G2 G1 u); states ordered [first, second]."""
    n1, n2 = first.n, second.n
    A = np.block([[first.A, np.zeros((n1, n2))], [second.B @ first.C, second.A]])
    B = np.vstack([first.B, second.B @ first.D])
    C = np.hstack([second.D @ first.C, second.C])
    D = second.D @ first.D
    return SS(A, B, C, D)


def _section(poles: NDArray, zeros: NDArray) -> SS:
    """One first- or second-order section with unit DC gain, in a well-scaled real form."""
    if len(poles) == 1:
        p = poles[0].real
        if len(zeros):
            z = zeros[0].real
            # (s - z)/(s - p) * (p/z) has unit DC gain
            g = p / z
            A, B, C, D = np.array([[p]]), np.array([[1.0]]), np.array([[g * (p - z)]]), np.array([[g]])
        else:
            A, B, C, D = np.array([[p]]), np.array([[1.0]]), np.array([[-p]]), np.array([[0.0]])
    else:
        p = poles[0] if poles[0].imag >= 0 else poles[1]
        sigma, omega = p.real, abs(p.imag)
        a1, a0 = -2.0 * sigma, sigma**2 + omega**2
        if len(zeros) == 2:
            c = np.real(np.poly(zeros))  # s^2 + c1 s + c0
            g = a0 / c[2]
            b2, b1, b0 = g, g * c[1], g * c[2]
        elif len(zeros) == 1:
            z = zeros[0].real
            g = -a0 / z
            b2, b1, b0 = 0.0, g, -g * z
        else:
            b2, b1, b0 = 0.0, 0.0, a0
        r1, r0 = b1 - b2 * a1, b0 - b2 * a0  # strictly proper remainder r1 s + r0
        # A = [[sigma, omega], [-omega, sigma]], B = [0, 1]^T: C (sI-A)^-1 B = (c2 s + c1 omega - c2 sigma)/den
        c2 = r1
        c1 = (r0 + c2 * sigma) / omega
        A = np.array([[sigma, omega], [-omega, sigma]])
        B = np.array([[0.0], [1.0]])
        C = np.array([[c1, c2]])
        D = np.array([[b2]])
    # balance input and output scaling of the section (similarity transform, same transfer function)
    s = np.sqrt(max(np.linalg.norm(C), 1e-300) / max(np.linalg.norm(B), 1e-300))
    return SS(A, B * s, C / s, D)


def zpk_to_ss(zeros: NDArray, poles: NDArray, dc_gain: float = 1.0) -> SS:
    """Cascade realisation of a stable SISO filter from its zeros and poles.

    Poles are grouped into conjugate pairs, each paired with the zero pair nearest in
    frequency (the usual second-order-section pairing), each section normalised to unit
    DC gain, the whole scaled to ``dc_gain``. Every section uses the real form
    ``[[sigma, omega], [-omega, sigma]]`` rather than a companion form, whose entries of
    order omega^2 (~1e8 for these filters) would ruin the conditioning.
    """
    poles = np.asarray(poles, dtype=complex)
    zeros = np.asarray(zeros, dtype=complex)
    if np.any(poles.real >= 0):
        raise ValueError("zpk_to_ss: all poles must be in the open left half plane")
    if len(zeros) > len(poles):
        raise ValueError("zpk_to_ss: improper filter (more zeros than poles)")
    cpx = sorted([p for p in poles if p.imag > 0], key=lambda p: abs(p))
    real_p = sorted([p for p in poles if p.imag == 0], key=lambda p: abs(p))
    zc = sorted([z for z in zeros if z.imag > 0], key=lambda z: abs(z))
    zr = [z for z in zeros if z.imag == 0]
    sections: list[SS] = []
    # pair the highest-frequency zero pairs with the highest-Q (highest-frequency) poles
    zc_iter = list(zc)
    for p in reversed(cpx):
        zpair = []
        if zc_iter:
            z = zc_iter.pop()
            zpair = [z, np.conj(z)]
        elif len(zr) >= 2:
            zpair = [zr.pop(), zr.pop()]
        elif zr:
            zpair = [zr.pop()]
        sections.append(_section(np.array([p, np.conj(p)]), np.array(zpair)))
    for p in real_p:
        zsec = [zr.pop()] if zr else []
        sections.append(_section(np.array([p]), np.array(zsec)))
    if zc_iter or zr:
        raise ValueError("zpk_to_ss: zeros left over after pairing (unsupported structure)")
    sys = sections[0]
    for sec in sections[1:]:
        sys = series(sys, sec)
    return sys.scaled(dc_gain)


def freqresp(A: NDArray, B: NDArray, C: NDArray, D: NDArray, omega: NDArray) -> NDArray[np.complex128]:
    """Frequency response ``C (j w I - A)^-1 B + D`` for each w (rad/s); shape (len(w), p, m).

    Uses a Hessenberg reduction once, then one solve per frequency.
    """
    H, Q = scipy.linalg.hessenberg(A, calc_q=True)
    Bh = Q.T @ B
    Ch = C @ Q
    n = A.shape[0]
    out = np.empty((len(omega), C.shape[0], B.shape[1]), dtype=complex)
    eye = np.eye(n)
    for i, w in enumerate(np.asarray(omega, dtype=float)):
        out[i] = Ch @ np.linalg.solve(1j * w * eye - H, Bh) + D
    return out
