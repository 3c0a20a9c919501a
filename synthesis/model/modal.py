"""Reduced modal model of the beam-column (paper section 3.2, eq. 10-21).

The FE model is projected on its first bending mode of each plane computed at the
constant axial load F_x,m (eq. 10, 11). Each mode shape is normalised to unit lateral
displacement at the sensor position x_s, so the modal coordinate q (mm) is the mid-span
deflection (our reading of the paper, consistent with Table 2 and Fig. 8 reporting q in mm).

The static correction of eq. 15/16 is printed as ``C_y0 [K_e^-1 - Phi K_e,m Phi^T] B``;
dimensionally it must be ``C_y0 [K_e^-1 - Phi K_e,m^-1 Phi^T] B``: the residual flexibility
of the truncated modes. That is what is implemented. Eq. 17 calls the disturbance
feedthrough D_d,b and eq. 16 D_d,m: the same matrix (here ``D_d_b``).

The two planes are identical and decoupled, so everything is computed for one plane
(scalars per mode) and :meth:`ModalModel.state_space` assembles the requested channels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
import scipy.linalg

from synthesis.model.fe import PlaneFE, build_plane_fe
from synthesis.params import ModelParams, ParameterError

__all__ = ["ModalModel", "build_modal_model", "fe_mode", "design_beam_block", "residual_flexibility"]


def fe_mode(fe: PlaneFE, F_x: float, index: int = 0) -> tuple[float, NDArray[np.float64]]:
    """Eigenfrequency (rad/s) and mode shape of eq. 10 at load F_x (N), unit displacement at x_s.

    Raises
    ------
    ValueError
        If the mode has no displacement at x_s (an even mode) or F_x is at or above the
        FE critical load (the eigenvalue is not positive).
    """
    w2, V = scipy.linalg.eigh(fe.K_e - F_x * fe.K_g, fe.M, subset_by_index=[index, index])
    phi = V[:, 0]
    at_sensor = phi[fe.dof_v(fe.sensor_node)]
    if abs(at_sensor) < 1e-9 * np.abs(phi).max():
        raise ValueError(f"mode {index} at F_x = {F_x} N has no lateral displacement at x_s "
                         "(antisymmetric mode): it cannot be normalised to the sensor")
    if w2[0] <= 0.0:
        raise ValueError(f"F_x = {F_x} N is at or above the FE critical load: mode {index} is not oscillatory")
    return float(np.sqrt(w2[0])), phi / at_sensor


def residual_flexibility(fe: PlaneFE, Phi: NDArray[np.float64]) -> tuple[float, float]:
    """Static strain at x_s of the modes not in the basis ``Phi`` (columns): eq. 15/16, misprint corrected.

    ``C_y0 [K_e^-1 - Phi (Phi' K_e Phi)^-1 Phi'] [B_u0, B_d0]``, i.e. (strain per V, strain per N mm).
    """
    B = np.hstack([fe.B_u0, fe.B_d0])
    G = scipy.linalg.cho_solve(scipy.linalg.cho_factor(fe.K_e), B) - Phi @ np.linalg.solve(Phi.T @ fe.K_e @ Phi, Phi.T @ B)
    D_u, D_d = (fe.C_y0 @ G)[0]
    return float(D_u), float(D_d)


@dataclass(frozen=True)
class ModalModel:
    """One-mode-per-plane modal model (eq. 12-21), scalars for one plane.

    Units: q in mm, M_m in t, K_e_m in N/mm, K_g_m in 1/mm (per N of load), D_zeta_m in
    N s/mm, B_u_m in N/V, B_d_m in 1/mm (per N mm of moment), C_y_m in strain/mm,
    D_u_b in strain/V, D_d_b in strain/(N mm).
    """

    F_x_m: float
    phi: NDArray[np.float64]
    M_m: float
    D_zeta_m: float
    K_e_m: float
    K_g_m: float
    B_u_m: float
    B_d_m: float
    C_y_m: float
    D_u_b: float
    D_d_b: float

    @property
    def critical_load(self) -> float:
        """F_x,cr of eq. 31: ``det(K_e,m - F_x K_g,m) = 0`` (N)."""
        return self.K_e_m / self.K_g_m

    def first_resonance_hz(self, F_x: float | NDArray) -> NDArray[np.float64]:
        """omega_1(F_x) / 2 pi of eq. 30 in Hz (NaN at and above the critical load)."""
        k = self.K_e_m - np.asarray(F_x, dtype=float) * self.K_g_m
        with np.errstate(invalid="ignore"):
            return np.where(k > 0, np.sqrt(np.abs(k) / self.M_m) / (2 * np.pi), np.nan)

    def state_space_affine(self) -> dict[str, NDArray[np.float64]]:
        """Eq. 19/20 for one plane: ``A_b(F_x) = A_b_e + F_x A_b_g``, states ``[q, q']``.

        Returns a dict with ``A_b_e, A_b_g, B_u_b, B_d_b, C_y_b, D_u_b, D_d_b`` (2x2, 2x1, 1x2, 1x1).
        """
        A_e = np.array([[0.0, 1.0], [-self.K_e_m / self.M_m, -self.D_zeta_m / self.M_m]])
        A_g = np.array([[0.0, 0.0], [self.K_g_m / self.M_m, 0.0]])
        return dict(A_b_e=A_e, A_b_g=A_g,
                    B_u_b=np.array([[0.0], [self.B_u_m / self.M_m]]),
                    B_d_b=np.array([[0.0], [self.B_d_m / self.M_m]]),
                    C_y_b=np.array([[self.C_y_m, 0.0]]),
                    D_u_b=np.array([[self.D_u_b]]), D_d_b=np.array([[self.D_d_b]]))


def build_modal_model(p: ModelParams, fe: PlaneFE | None = None) -> ModalModel:
    """Project the FE model on its first mode at F_x,m with static correction (eq. 10-18).

    With ``p.design_model_fit == 1`` (the default) the projection's stiffness, load coefficient,
    input gains and feedthroughs are then fitted to the FE response (:func:`fit_to_fe_response`).
    """
    fe = build_plane_fe(p) if fe is None else fe
    try:
        _, phi = fe_mode(fe, p.F_x_m)
    except ValueError as exc:
        raise ParameterError(f"parameter 'F_x_m': the modal basis load must give an oscillatory first mode "
                             f"that moves at x_s ({exc})") from exc
    M_m = float(phi @ fe.M @ phi)
    K_e_m = float(phi @ fe.K_e @ phi)
    K_g_m = float(phi @ fe.K_g @ phi)
    D_m = float(phi @ fe.D_zeta @ phi)
    B_u_m = float(phi @ fe.B_u0[:, 0])
    B_d_m = float(phi @ fe.B_d0[:, 0])
    C_y_m = float(fe.C_y0[0] @ phi)
    D_u_b, D_d_b = residual_flexibility(fe, phi[:, None])
    mm = ModalModel(F_x_m=p.F_x_m, phi=phi, M_m=M_m, D_zeta_m=D_m, K_e_m=K_e_m, K_g_m=K_g_m,
                    B_u_m=B_u_m, B_d_m=B_d_m, C_y_m=C_y_m, D_u_b=D_u_b, D_d_b=D_d_b)
    if p.design_model_fit == 1:
        if p.design_modes != 1:
            raise ParameterError("parameter 'design_model_fit': 1 (fitted to the FE response) needs design_modes = 1, "
                                 f"got design_modes = {p.design_modes}; set design_model_fit = 0 (the paper's projection) "
                                 "to use design_modes = 2")
        mm = fit_to_fe_response(mm, fe, design_top_N=p.F_x_max)[0]
    return mm


#: Loads (N) and frequencies (Hz) on which :func:`fit_to_fe_response` matches the FE response.
FIT_LOADS_N = (337.0, 1000.0, 2000.0, 2600.0, 3000.0, 3400.0, 3700.0)
FIT_FREQUENCIES_HZ = (0.0, 20.0, 50.0, 80.0, 100.0, 120.0, 150.0, 200.0, 250.0, 300.0)
#: N, the full FE model's critical load with the paper's parameters (``beamctl model --json``), for which
#: ``FIT_LOADS_N`` were chosen (their top, 3700 N, is 0.966 F_x,cr).
FIT_REFERENCE_F_X_CR_N = 3831.1721268195333


def fit_loads_N(fe: PlaneFE, design_top_N: float | None = None) -> NDArray[np.float64]:
    """The loads of :func:`fit_to_fe_response` for this FE model: ``FIT_LOADS_N`` scaled by its F_x,cr,
    and the design range's top ``design_top_N`` (N) when it lies above them.

    Another geometry buckles elsewhere (a 600 mm beam at ~2260 N); unscaled, the fit would match
    buckled responses. Within 1e-6 of the paper beam's F_x,cr the listed loads are kept exactly. The
    top of the design range is where the loop has the least margin (beyond F_x,cr, open-loop unstable):
    a fit that stops below it leaves the model's gain there 20-40 % off the FE's (measured at 4000-4300 N
    with the fit to 3700 N), which the controller pays for with stability.
    """
    from synthesis.model.analysis import fe_critical_load  # analysis imports this module

    ratio = fe_critical_load(fe) / FIT_REFERENCE_F_X_CR_N
    loads = np.array(FIT_LOADS_N) if (not math.isfinite(ratio) or abs(ratio - 1.0) < 1e-6) else np.array(FIT_LOADS_N) * ratio
    if design_top_N is not None and design_top_N > loads[-1]:
        loads = np.append(loads, float(design_top_N))
    return loads


def fe_strain_response(fe: PlaneFE, F_x: float, f_hz, B: NDArray[np.float64]) -> NDArray[np.complex128]:
    """Strain at x_s per unit input ``B`` (a column of B_u0 or B_d0) of the full FE model at load F_x (N)."""
    K = fe.K_e - F_x * fe.K_g
    return np.array([fe.C_y0[0] @ np.linalg.solve(K - w ** 2 * fe.M + 1j * w * fe.D_zeta, B)
                     for w in 2 * np.pi * np.asarray(f_hz, dtype=float)])


def fit_to_fe_response(mm: ModalModel, fe: PlaneFE, design_top_N: float | None = None) -> tuple[ModalModel, dict]:
    """The one-mode model with K_e,m, K_g,m, B_u,m, B_d,m, D_u,b, D_d,b fitted to the FE response.

    Why: the projection at F_x,m with the elastic static correction (eq. 15/16) is exact at F_x = 0
    and at DC only; under load its actuator-to-strain gain is off by up to 20 % at DC (1000-3000 N)
    and its zero between the first and the third mode is misplaced, so near F_x,cr the truth plant's
    gain at 100-150 Hz is 1.07-1.26x the model's, which a controller tuned to the model pays for with
    stability. Six scale factors on those parameters (M_m, D_zeta,m and C_y,m keep the projection's
    values, so q from strains, eq. 53, is unchanged) minimise the log-magnitude error against the
    FE at :func:`fit_loads_N` (with the design range's top ``design_top_N``) x ``FIT_FREQUENCIES_HZ``
    (both inputs). The form stays
    ``A(F_x) = A_e + F_x A_g`` with constant input and output matrices.

    Returns the fitted model and ``{"scale": the six factors, "rms_log_error": fitted,
    "rms_log_error_projection": the projection's, "loads_N": the fit loads}``.
    """
    import scipy.optimize

    F = fit_loads_N(fe, design_top_N)
    w = 2 * np.pi * np.array(FIT_FREQUENCIES_HZ)
    target = {"u": np.array([fe_strain_response(fe, Fi, FIT_FREQUENCIES_HZ, fe.B_u0[:, 0]) for Fi in F]),
              "d": np.array([fe_strain_response(fe, Fi, FIT_FREQUENCIES_HZ, fe.B_d0[:, 0]) for Fi in F])}

    def response(x: NDArray, path: str) -> NDArray:
        k, g = x[0] * mm.K_e_m, x[1] * mm.K_g_m
        num, feed = ((x[2] * mm.B_u_m, x[3] * mm.D_u_b) if path == "u" else (x[4] * mm.B_d_m, x[5] * mm.D_d_b))
        den = k - F[:, None] * g - (w ** 2)[None, :] * mm.M_m + 1j * w[None, :] * mm.D_zeta_m
        return mm.C_y_m * num / den + feed

    def residual(x: NDArray) -> NDArray:
        return np.concatenate([(np.log(np.abs(response(x, p))) - np.log(np.abs(target[p]))).ravel()
                               for p in ("u", "d")])

    x0 = np.ones(6)
    sol = scipy.optimize.least_squares(residual, x0)
    x = sol.x
    fitted = ModalModel(F_x_m=mm.F_x_m, phi=mm.phi, M_m=mm.M_m, D_zeta_m=mm.D_zeta_m, K_e_m=x[0] * mm.K_e_m,
                        K_g_m=x[1] * mm.K_g_m, B_u_m=x[2] * mm.B_u_m, B_d_m=x[4] * mm.B_d_m, C_y_m=mm.C_y_m,
                        D_u_b=x[3] * mm.D_u_b, D_d_b=x[5] * mm.D_d_b)
    info = {"scale": [float(v) for v in x], "rms_log_error": float(np.sqrt(np.mean(sol.fun ** 2))),
            "rms_log_error_projection": float(np.sqrt(np.mean(residual(x0) ** 2))), "loads_N": F.tolist()}
    return fitted, info


def design_beam_block(p: ModelParams, modal: ModalModel, fe: PlaneFE | None = None) -> dict[str, NDArray[np.float64]]:
    """The beam block of the design model for ``p.design_modes`` modes per plane.

    ``design_modes = 1``: :meth:`ModalModel.state_space_affine` (the paper's model, states ``[q, q']``).
    ``design_modes = 2``: the first and the third bending mode (the second symmetric one; the
    second mode is antisymmetric and has no strain at x_s), both at F_x,m and normalised to unit
    displacement at x_s, states ``[q_1, q_3, q_1', q_3']``. The load enters through the 2x2
    projection of K_g, so both frequencies and their coupling follow F_x affinely; the static
    correction then covers only the modes above the third. Same keys as ``state_space_affine``,
    plus ``C_q1_b`` (1 x n) selecting q_1.
    """
    if p.design_modes == 1:
        out = modal.state_space_affine()
        out["C_q1_b"] = np.array([[1.0, 0.0]])
        return out
    fe = build_plane_fe(p) if fe is None else fe
    try:
        _, phi3 = fe_mode(fe, p.F_x_m, index=2)
    except ValueError as exc:
        raise ParameterError(f"parameter 'design_modes': the third FE mode at F_x_m = {p.F_x_m} N cannot be "
                             f"used as the second design mode ({exc}); use design_modes = 1") from exc
    Phi = np.column_stack([modal.phi, phi3])
    M = Phi.T @ fe.M @ Phi
    K_e = Phi.T @ fe.K_e @ Phi
    K_g = Phi.T @ fe.K_g @ Phi
    D = Phi.T @ fe.D_zeta @ Phi
    D_u_b, D_d_b = residual_flexibility(fe, Phi)  # the modes above the third
    Mi = np.linalg.inv(M)
    Z, I = np.zeros((2, 2)), np.eye(2)
    return dict(A_b_e=np.block([[Z, I], [-Mi @ K_e, -Mi @ D]]), A_b_g=np.block([[Z, Z], [Mi @ K_g, Z]]),
                B_u_b=np.vstack([np.zeros((2, 1)), Mi @ (Phi.T @ fe.B_u0)]),
                B_d_b=np.vstack([np.zeros((2, 1)), Mi @ (Phi.T @ fe.B_d0)]),
                C_y_b=np.hstack([fe.C_y0 @ Phi, np.zeros((1, 2))]),
                D_u_b=np.array([[D_u_b]]), D_d_b=np.array([[D_d_b]]), C_q1_b=np.array([[1.0, 0.0, 0.0, 0.0]]))
