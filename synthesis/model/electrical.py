"""Electrical components of the plant (paper section 3.3, eq. 22-26), one channel each.

- ``G_rf``: analog elliptic low-pass reconstruction filter (paper: 6th order, 2200 Hz).
  The paper gives neither passband ripple nor stopband attenuation; they are the
  parameters ``rf_ripple_db`` (default 0.1 dB) and ``rf_attenuation_db`` (default 60 dB).
  The cut-off is the passband edge. The filter is normalised to unit DC gain (an
  even-order elliptic filter otherwise sits ``rf_ripple_db`` below 0 dB at DC).
- ``G_pa``: piezo amplifier, constant gain (30).
- ``G_sg``: strain gauge amplifier, gain ``G_sg`` (2e4 V per unit strain) with a
  Butterworth low-pass (7th order, 2000 Hz).
- ``G_rt``: the real-time platform's delay of ``delay_samples`` samples at ``f_s``
  (1.5 at 5 kHz = 0.3 ms), as a Pade approximation of order ``pade_order`` (2).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal

from synthesis.model.lti import SS, zpk_to_ss
from synthesis.params import ModelParams

__all__ = ["reconstruction_filter", "strain_amplifier_filter", "pade_delay", "pade_coefficients"]


def reconstruction_filter(p: ModelParams) -> SS:
    """Elliptic reconstruction filter G_rf (unit DC gain), input and output in V."""
    z, poles, _ = scipy.signal.ellip(p.rf_order, p.rf_ripple_db, p.rf_attenuation_db,
                                     2 * np.pi * p.rf_cutoff_hz, analog=True, output="zpk")
    return zpk_to_ss(z, poles, dc_gain=1.0)


def strain_amplifier_filter(p: ModelParams) -> SS:
    """Butterworth low-pass of the strain gauge amplifier (unit DC gain; the gain G_sg is applied outside)."""
    z, poles, _ = scipy.signal.butter(p.sg_order, 2 * np.pi * p.sg_cutoff_hz, analog=True, output="zpk")
    return zpk_to_ss(z, poles, dc_gain=1.0)


def pade_coefficients(order: int, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator (highest power first) of the [n/n] Pade approximant of exp(-s tau).

    c_k = (2n-k)! n! / ((2n)! k! (n-k)!), numerator sum (-1)^k c_k (s tau)^k, denominator
    sum c_k (s tau)^k (e.g. Golub & Van Loan, *Matrix Computations*, sec. 9.3).
    """
    n = order
    c = np.array([math.factorial(2 * n - k) * math.factorial(n)
                  / (math.factorial(2 * n) * math.factorial(k) * math.factorial(n - k)) * tau**k
                  for k in range(n + 1)])
    num = np.array([(-1) ** k * c[k] for k in range(n + 1)])[::-1]
    den = c[::-1]
    return num, den


def pade_delay(p: ModelParams) -> SS | None:
    """Pade approximation G_rt of the platform delay, or ``None`` without delay (order 0)."""
    if p.pade_order == 0 or p.delay_samples == 0.0:
        return None
    num, den = pade_coefficients(p.pade_order, p.delay_samples / p.f_s)
    return zpk_to_ss(np.roots(num), np.roots(den), dc_gain=1.0)
