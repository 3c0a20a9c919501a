"""Frequency-dependent H-infinity weights of the paper (section 4.2, eq. 44-46, Table 1)."""

from __future__ import annotations

import numpy as np

from synthesis.model.lti import SS, series
from synthesis.params import WeightParams

__all__ = ["weight_eq46", "W_n", "W_y", "W_r"]


def weight_eq46(a: float, b: float, p: int, omega_c: float) -> SS:
    """``W(s) = ((b^(-1/p) s + w_c) / (s + w_c a^(1/p)))^p`` (eq. 46) as a cascade of p first-order sections.

    ``|W(0)| = 1/a`` and ``|W(inf)| = 1/b``; ``omega_c`` in rad/s. Each section is
    ``(k s + w_c)/(s - p0) = k + (w_c + k p0)/(s - p0)`` with ``k = b^(-1/p)``, ``p0 = -w_c a^(1/p)``.
    """
    k = b ** (-1.0 / p)
    pole = -omega_c * a ** (1.0 / p)
    r = omega_c + k * pole
    sec = SS(np.array([[pole]]), np.array([[1.0]]), np.array([[r]]), np.array([[k]]))
    sys = sec
    for _ in range(p - 1):
        sys = series(sys, sec)
    return sys


def W_n(w: WeightParams) -> SS:
    """Noise weight W_n (high-pass, Table 1): n = W_n n_w, V per unit weighted noise."""
    return weight_eq46(w.W_n_a, w.W_n_b, w.W_n_p, 2 * np.pi * w.W_n_fc_hz)


def W_y(w: WeightParams) -> SS:
    """Output weight W_y (near-integral low-pass, Table 1), 1/V."""
    return weight_eq46(w.W_y_a, w.W_y_b, w.W_y_p, 2 * np.pi * w.W_y_fc_hz)


def W_r(w: WeightParams) -> SS | None:
    """Roll-off weight W_r on the control voltage (high-pass, our addition), 1/V; None when ``W_r_p = 0``.

    It makes the synthesis keep |K S| small where the design model stops being valid: the
    one-mode model with its static correction sees a flat u -> y gain of ~0.2 V/V above 500 Hz,
    the FE beam has its third bending mode there (818-1019 Hz over the load range, 10-18 V/V
    at the resonance). Without it the controller's loop gain stays above 1 up to ~1.2 kHz.
    """
    if w.W_r_p == 0:
        return None
    return weight_eq46(w.W_r_a, w.W_r_b, w.W_r_p, 2 * np.pi * w.W_r_fc_hz)
