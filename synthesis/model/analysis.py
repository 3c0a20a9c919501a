"""Critical loads and first resonance frequencies (paper eq. 30, 31 and the full FE model)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
import scipy.linalg

from synthesis.model.fe import PlaneFE
from synthesis.model.modal import ModalModel

__all__ = ["fe_critical_load", "fe_first_resonance_hz", "modal_first_resonance_hz"]


def fe_critical_load(fe: PlaneFE) -> float:
    """Lowest buckling load of the full FE model (N): smallest F_x > 0 with det(K_e - F_x K_g) = 0.

    Solved as the symmetric-definite problem ``K_g phi = mu K_e phi`` (K_e is positive
    definite, K_g is indefinite because of the support stiffening), F_x,cr = 1 / max(mu).
    """
    mu = scipy.linalg.eigh(fe.K_g, fe.K_e, eigvals_only=True)
    if mu.max() <= 0.0:
        return float("inf")
    return float(1.0 / mu.max())


def fe_first_resonance_hz(fe: PlaneFE, F_x: float | NDArray) -> NDArray[np.float64]:
    """First bending eigenfrequency of the full FE model (eq. 10) in Hz at each load; NaN when buckled."""
    loads = np.atleast_1d(np.asarray(F_x, dtype=float))
    out = np.empty(loads.shape)
    for i, F in enumerate(loads):
        w2 = scipy.linalg.eigh(fe.K_e - F * fe.K_g, fe.M, eigvals_only=True, subset_by_index=[0, 0])[0]
        out[i] = np.sqrt(w2) / (2 * np.pi) if w2 > 0 else np.nan
    return out


def modal_first_resonance_hz(modal: ModalModel, F_x: float | NDArray) -> NDArray[np.float64]:
    """First resonance of the modal model, eq. 30, in Hz; NaN at and above F_x,cr."""
    return np.atleast_1d(modal.first_resonance_hz(F_x))


