"""The truth plant of the HIL emulator: parameters, FE-based multi-mode model, static response.

The emulator's plant is of higher fidelity than the design model of ``synthesis.model.plant``:

- the FE beam-column of :mod:`synthesis.model.fe` reduced to ``n_modes`` bending modes **per plane**
  (default 4, at least 3, up to every DOF of the plane: the full FE model), mass-normalised
  eigenvectors of eq. 10 at ``F_x_m``; the stiffness ``K_e - F_x(t) K_g`` is projected on that basis
  once and evaluated with the current load at every integration stage (so the modes couple as the
  load moves away from ``F_x_m``), plus the residual flexibility of the truncated modes in the strain
  output (as eq. 15/16 do for the design model; zero for the full model);
- the electrical parts as continuous dynamics: elliptic reconstruction filter, x ``G_pa``, the stack
  voltage limit ``V_p_limit_V`` (not given by the paper, see :class:`PlantParams`), force ``Theta``
  (inside ``B_u0``); strain -> ``G_sg`` -> Butterworth low-pass;
- imperfection moments ``d = (M_0 + e F_x) [cos theta, sin theta]`` (N mm) at the supports (eq. 7),
  ``M_0`` and ``e`` calibrated by :mod:`hil.calibration`, never typed in;
- measurement noise on y and on the load cell, seeded.

The two planes are identical and uncoupled (the circular section has no preferred direction); only
the imperfection direction makes them differ.

A plant parameter file is TOML: the model parameters as top-level keys (the same keys as the design
model, see docs/model.md; the plant may differ from the design model) and a ``[plant]`` table with
the keys of :class:`PlantParams`. Every key is optional; unknown keys are errors.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from synthesis.model.electrical import reconstruction_filter, strain_amplifier_filter
from synthesis.model.fe import PlaneFE, build_plane_fe
from synthesis.model.lti import SS, freqresp
from synthesis.model.modal import build_modal_model, residual_flexibility
from synthesis.params import ModelParams, ParameterError, declare as _p, from_mapping as _from_mapping, validate_fields as _validate_fields

__all__ = ["PlantParams", "PlantConfig", "TruthModel", "build_truth_model", "load_plant_config",
           "DEFAULT_PLANT_PARAMS", "RK4_OMEGA_H_MAX"]

#: the defaults written out as a commented example file (tests check it equals the defaults)
DEFAULT_PLANT_PARAMS = Path(__file__).with_name("data") / "plant_default.toml"

#: largest |lambda| h accepted for one RK4 sub-step. RK4 is stable to |lambda h| ~ 2.8 on the real
#: axis; its local relative error on a mode is ~ (|lambda| h)^5 / 120, 2e-5 at 0.3, so the fastest
#: continuous pole (the strain amplifier's Butterworth, 1.26e4 rad/s) stays accurate to ~1e-5.
RK4_OMEGA_H_MAX = 0.3


@dataclass(frozen=True)
class PlantParams:
    """Emulator-only parameters (TOML table ``[plant]``). Units in the names.

    ``V_p_limit_V``: the paper does not give the actuator voltage limit. PI P-887 stacks run from
    -30 V to +120 V; with a +45 V bias the symmetric swing is +-75 V at the stack, i.e. +-2.5 V of
    real-time output before the x30 amplifier. ``noise_y_V`` is the rms of white noise added to each
    sampled strain-amplifier voltage (1 mV, about 1.2e-4 mm of q; our choice), ``noise_F_N`` the rms
    of the load cell noise (1 N; our choice).
    """

    n_modes: int = _p(4, "", 3, 10_000, integer=True,
                      doc="bending modes per plane of the truth model (>= 3; at least the plane's DOFs = full FE)")
    V_p_limit_V: float = _p(75.0, "V", 0.0, lo_open=True, doc="stack actuator voltage limit (+-), at the stack")
    direction_deg: float = _p(16.0, "deg", -360.0, 360.0, doc="direction of the imperfection moments from +y")
    noise_y_V: float = _p(1.0e-3, "V", 0.0, doc="rms of the white noise on each sampled y (V)")
    noise_F_N: float = _p(1.0, "N", 0.0, doc="rms of the white noise on the load cell (N)")
    seed: int = _p(0, "", 0, 2**63 - 1, integer=True, doc="seed of the measurement noise")
    min_substeps: int = _p(8, "", 1, 100_000, integer=True,
                           doc="minimum RK4 sub-steps per sample (more are taken if the fastest pole needs them)")
    omega_3_scale: float = _p(1.0, "", 0.25, 4.0,
                              doc="scale of the third bending mode's frequency at F_x_m, through its modal mass "
                                  "(stiffness, static response and calibration unchanged; damping ratio kept): a "
                                  "robustness axis for the spillover mode the one-mode design model lacks")

    def __post_init__(self) -> None:
        _validate_fields(self, "plant.")

    def to_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)


#: model keys a plant file may not set: the emulator does not apply them (they shape the design model or
#: the synthesis only); each with what to use instead
UNAPPLIED_MODEL_KEYS = {
    "design_modes": "it shapes the design model only",
    "design_model_fit": "it shapes the design model only",
    "pade_order": "the emulator applies the delay itself (delay_samples); the Pade order is the design model's",
    "F_x_min": "the ramp starts at 337 N (hil.profiles) and the truth plant has no load range",
    "V_p_limit_V": "the stack limit of the emulator is plant.V_p_limit_V (the [plant] table)",
}
#: the emulator's delay range, samples: at least the ZOH's half sample, at most what its delay line holds
DELAY_SAMPLES_RANGE = (0.5, 8.5)

#: N, the rig's maximum axial load (paper section 2): the emulated plant's F_x_max, where the ramp
#: ends. The design model's default upper vertex is lower (4300 N, docs/synthesis.md).
RIG_F_X_MAX_N = 5000.0


def _rig_model(**keys: Any) -> ModelParams:
    return ModelParams.from_dict({"F_x_max": RIG_F_X_MAX_N, **keys})


@dataclass(frozen=True)
class PlantConfig:
    """A whole plant parameter file: the beam-column (``model``) and the emulator (``plant``).

    Model keys default to the design model's, except ``F_x_max``: the rig's 5000 N."""

    model: ModelParams = dataclasses.field(default_factory=_rig_model)
    plant: PlantParams = dataclasses.field(default_factory=PlantParams)
    source: str = "defaults"

    def __post_init__(self) -> None:
        lo, hi = DELAY_SAMPLES_RANGE
        d = self.model.delay_samples
        if not lo <= d <= hi:
            raise ParameterError(f"parameter 'delay_samples' in plant parameters: expected a number in [{lo}, {hi}] "
                                 f"samples (the emulator's delay line), got {d!r}")

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "dict") -> "PlantConfig":
        """Build from a parsed TOML mapping; unknown keys and tables raise :class:`ParameterError`."""
        tables = {k: v for k, v in data.items() if isinstance(v, dict)}
        flat = {k: v for k, v in data.items() if not isinstance(v, dict)}
        unknown = sorted(set(tables) - {"plant"})
        if unknown:
            raise ParameterError(f"unknown table(s) {unknown} in plant parameters; accepted tables: ['plant'] "
                                 f"(model parameters are top-level keys)")
        for key in sorted(set(flat) & set(UNAPPLIED_MODEL_KEYS)):
            raise ParameterError(f"parameter {key!r} in plant parameters: the emulator does not apply it "
                                 f"({UNAPPLIED_MODEL_KEYS[key]}); remove it from the plant file")
        return cls(model=_rig_model(**flat),
                   plant=_from_mapping(PlantParams, tables.get("plant", {}), "plant."), source=source)

    def with_seed(self, seed: int | None) -> "PlantConfig":
        """This configuration with ``plant.seed`` replaced (``None``: unchanged)."""
        if seed is None:
            return self
        return dataclasses.replace(self, plant=dataclasses.replace(self.plant, seed=seed))

    def to_dict(self) -> dict[str, Any]:
        """The plant file's content (loadable with :meth:`from_dict`): the model keys the emulator applies
        and the ``[plant]`` table."""
        out: dict[str, Any] = {k: v for k, v in self.model.to_dict().items() if k not in UNAPPLIED_MODEL_KEYS}
        out["plant"] = self.plant.to_dict()
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def load_plant_config(path: str | Path | None = None) -> PlantConfig:
    """Load a plant parameter TOML file; ``None`` gives the defaults (the same as ``hil/data/plant_default.toml``).

    Raises
    ------
    ParameterError
        Missing or unreadable file, invalid TOML, unknown key or table, wrong type, out of range.
    """
    if path is None:
        return PlantConfig()
    from synthesis.params import read_toml

    source = str(path)
    data = read_toml(path, "plant parameter file")
    return PlantConfig.from_dict(data, source=source)


@dataclass(frozen=True)
class TruthModel:
    """Matrices of one plane of the truth plant (both planes are identical), mm, N, s, t, V.

    Per plane the integrated state is ``x = [eta (n), eta' (n), x_sg (n_sg)]`` with the
    mass-normalised modal coordinates ``eta`` (with ``plant.omega_3_scale`` != 1 the third one's modal mass is
    1 / scale^2, so its rows of the matrices are scaled and K_e_m, K_g_m are not symmetric); the reconstruction
    filter's state ``x_rf (n_rf)`` is
    propagated exactly (it is linear and driven by the held u). With ``V_p`` the limited stack voltage::

        eta'' = -(K_e_m - F_x K_g_m) eta - D_m eta' + b_u V_p + b_d d
        y_b   = c_strain . eta + r_u V_p + r_d d                      (strain at x_s)
        x_sg' = A_sg x_sg + B_sg y_b,      y = C_sg . x_sg             (V)
        V_p   = clip(G_pa (C_rf . x_rf + D_rf u), -V_p_limit, +V_p_limit)
        q_true = c_mid . eta                                           (mid-span deflection, mm)

    ``C_y_m`` is the design model's modal output (eq. 18) used by eq. 53 to report q from strains.
    """

    config: PlantConfig
    n_modes: int
    omega_m: NDArray[np.float64]  # rad/s, at F_x_m
    K_e_m: NDArray[np.float64]
    K_g_m: NDArray[np.float64]
    D_m: NDArray[np.float64]
    b_u: NDArray[np.float64]
    b_d: NDArray[np.float64]
    c_strain: NDArray[np.float64]
    c_mid: NDArray[np.float64]
    r_u: float
    r_d: float
    rf: SS
    sg: SS
    C_y_m: float
    fe_critical_load_N: float
    phi: NDArray[np.float64] = dataclasses.field(repr=False)

    @property
    def params(self) -> ModelParams:
        return self.config.model

    @property
    def plant(self) -> PlantParams:
        return self.config.plant

    @property
    def n_state(self) -> int:
        """Integrated states per plane (beam and strain amplifier)."""
        return 2 * self.n_modes + self.sg.n

    def continuous_matrix(self, F_x: float) -> NDArray[np.float64]:
        """The linear state matrix of ``[eta, eta', x_sg]`` at load F_x (N), for step-size choice and checks."""
        n, ns = self.n_modes, self.sg.n
        A = np.zeros((2 * n + ns, 2 * n + ns))
        A[:n, n:2 * n] = np.eye(n)
        A[n:2 * n, :n] = -(self.K_e_m - F_x * self.K_g_m)
        A[n:2 * n, n:2 * n] = -self.D_m
        A[2 * n:, :n] = np.outer(self.sg.B[:, 0], self.c_strain)
        A[2 * n:, 2 * n:] = self.sg.A
        return A

    def substeps(self) -> int:
        """RK4 sub-steps per sample: at least ``min_substeps``, more when the fastest pole needs it."""
        T = 1.0 / self.params.f_s
        rho = max(float(np.max(np.abs(np.linalg.eigvals(self.continuous_matrix(F))))) for F in (0.0, self.params.F_x_max))
        return max(self.plant.min_substeps, int(math.ceil(rho * T / RK4_OMEGA_H_MAX)))

    def delay(self) -> tuple[int, int, float]:
        """The emulator's delay ``(m, j, d_eff)``: ``delay_samples`` d quantised to 1/N sample (N RK4 sub-steps).

        The output computed from sensor frame k acts from ``t_k + (d - 0.5) T``, held for one sample
        (the ZOH adds the other half sample): ``d - 0.5 = m + j / N`` with m whole samples and j
        sub-steps; ``d_eff = 0.5 + m + j / N`` is the delay the emulator applies (recorded as
        ``effective_delay_samples``). The default 1.5 is m = 1, j = 0 exactly.
        """
        nsub = self.substeps()
        steps = int(round((self.params.delay_samples - 0.5) * nsub))
        m, j = divmod(steps, nsub)
        return m, j, 0.5 + steps / nsub

    def frequency_response_u_to_y(self, F_x: float, f_hz: NDArray) -> NDArray[np.complex128]:
        """Linear u -> y response of one plane at load F_x (N), frequencies in Hz (V/V, no voltage limit).

        Real-time output u -> G_rf -> G_pa -> beam (all modes, residual flexibility) -> G_sg, and the
        emulator's effective delay (:meth:`delay`, 1.5 samples by default) as exp(-d s T) (sampled at
        t_k, u_k held from t_k + (d - 0.5) T).
        """
        p = self.params
        w = 2 * np.pi * np.asarray(f_hz, float)
        rf, sg = (freqresp(g.A, g.B, g.C, g.D, w)[:, 0, 0] for g in (self.rf, self.sg))
        Kb = self.K_e_m - F_x * self.K_g_m
        beam = np.array([self.c_strain @ np.linalg.solve(-wi * wi * np.eye(self.n_modes) + 1j * wi * self.D_m + Kb,
                                                         self.b_u) for wi in w]) + self.r_u
        return sg * beam * p.G_pa * rf * np.exp(-1j * self.delay()[2] * w / p.f_s)

    def static_gains(self, F_x: float) -> tuple[float, float]:
        """Static response per N mm of disturbance moment at load F_x (N), u = 0.

        Returns ``(q_strain_mm, q_true_mm)`` per N mm: q reported from the steady strain by eq. 53
        (y / (G_sg C_y_m), the filters have unit DC gain) and the true mid-span deflection.
        """
        K = self.K_e_m - F_x * self.K_g_m
        eta = np.linalg.solve(K, self.b_d)
        y_b = float(self.c_strain @ eta) + self.r_d
        return y_b / self.C_y_m, float(self.c_mid @ eta)


def _mass_normalised_modes(fe: PlaneFE, F_x_m: float, n_modes: int) -> tuple[NDArray, NDArray]:
    w2, V = scipy.linalg.eigh(fe.K_e - F_x_m * fe.K_g, fe.M, subset_by_index=[0, n_modes - 1])
    if w2[0] <= 0.0:
        raise ParameterError(f"parameter 'F_x_m': expected a load below the FE critical load, got {F_x_m} N")
    # sign convention: positive mid-span deflection for modes that move there
    s = fe.dof_v(fe.sensor_node)
    for j in range(n_modes):
        if V[s, j] < 0.0:
            V[:, j] *= -1.0
    return np.sqrt(w2), V


def build_truth_model(config: PlantConfig | None = None) -> TruthModel:
    """Build the truth plant's matrices from a plant configuration (default: shipped parameters).

    Raises
    ------
    ParameterError
        ``plant.n_modes`` larger than the plane's DOFs, or a modal basis load at/above buckling.
    """
    config = load_plant_config() if config is None else config
    p = config.model
    fe = build_plane_fe(p)
    n = config.plant.n_modes
    if n > fe.n_dof:
        raise ParameterError(f"parameter 'plant.n_modes': expected an integer in [3, {fe.n_dof}] "
                             f"(the plane has {fe.n_dof} DOFs with n_elements = {p.n_elements}), got {n}")
    omega, phi = _mass_normalised_modes(fe, p.F_x_m, n)
    K_e_m = phi.T @ fe.K_e @ phi
    K_g_m = phi.T @ fe.K_g @ phi
    D_m = phi.T @ fe.D_zeta @ phi
    b_u, b_d = phi.T @ fe.B_u0[:, 0], phi.T @ fe.B_d0[:, 0]
    s3 = config.plant.omega_3_scale
    if s3 != 1.0:
        # the third mode's modal mass becomes 1/s3^2: its equation is multiplied by s3^2, so at F_x_m
        # (K_e_m - F_x_m K_g_m = diag(omega^2)) omega_3 becomes s3 omega_3 exactly, while the stiffness and
        # so the static response (and the calibration) stay as they are. The damping is the symmetric
        # T D T, T_33 = s3^-1/2, times the new inverse mass: the damping ratio of the mode is kept.
        r = np.ones(n)
        r[2] = s3 * s3
        t = np.ones(n)
        t[2] = 1.0 / math.sqrt(s3)
        K_e_m, K_g_m = r[:, None] * K_e_m, r[:, None] * K_g_m
        D_m = r[:, None] * (t[:, None] * D_m * t[None, :])
        b_u, b_d = r * b_u, r * b_d
        omega = omega.copy()
        omega[2] *= s3
    r_u, r_d = residual_flexibility(fe, phi)  # of the truncated modes
    if n == fe.n_dof:
        r_u = r_d = 0.0  # the full model has no truncated modes (the difference above is round-off)
    w2_cr = scipy.linalg.eigh(fe.K_g, fe.K_e, eigvals_only=True)
    # only C_y,m (q from strains, eq. 53) is used, which the FE fit keeps: take the plain projection
    design = build_modal_model(p.replace(design_model_fit=0), fe)
    return TruthModel(
        config=config, n_modes=n, omega_m=omega, K_e_m=K_e_m, K_g_m=K_g_m,
        D_m=D_m, b_u=b_u, b_d=b_d,
        c_strain=(fe.C_y0 @ phi)[0], c_mid=phi[fe.dof_v(fe.sensor_node)].copy(),
        r_u=float(r_u), r_d=float(r_d), rf=reconstruction_filter(p), sg=strain_amplifier_filter(p).scaled(p.G_sg),
        C_y_m=design.C_y_m, fe_critical_load_N=float(1.0 / np.max(w2_cr)), phi=phi)
