"""The truth plant of the HIL emulator: parameters, FE-based modal model, static response.

The emulator's plant is of higher fidelity than the design model of ``synthesis.model.plant``:

- the FE beam-column of :mod:`synthesis.model.fe` in the basis of **all** its modes of one plane
  (mass-normalised eigenvectors of eq. 10 at ``F_x_m``). ``n_modes`` of them are integrated
  dynamically: the first bending modes that the stacks, the imperfection or the strain gauge couple
  to (the symmetric ones: 117, 933, 2483, 4763, 7775 Hz at 2500 N; the antisymmetric ones are
  exactly uncoupled from every input and output). Every other mode enters by its **static response at
  the current load** (static condensation, see :class:`StaticResidual`): its stiffness
  ``K_e - F_x(t) K_g`` couples it to the dynamic modes, so near and beyond F_x,cr it moves the
  first mode's stiffness and the strain the gauge reads. ``n_modes = 0`` (the default) takes the
  smallest number that meets :data:`CONVERGENCE` (the u -> y response within 1 % of the full FE's up
  to f_s / 2 at every load of the range); ``beamctl verify`` also checks the closed loop against the
  full FE (every coupled mode dynamic);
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
import functools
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
from synthesis.model.modal import build_modal_model
from synthesis.params import ModelParams, ParameterError, declare as _p, from_mapping as _from_mapping, validate_fields as _validate_fields

__all__ = ["PlantParams", "PlantConfig", "TruthModel", "BeamAtLoad", "StaticResidual", "build_truth_model",
           "load_plant_config", "DEFAULT_PLANT_PARAMS", "RK4_OMEGA_H_MAX", "CONVERGENCE", "ConvergenceCriterion",
           "response_error", "criterion_responses", "coupled_modes"]

#: the defaults written out as a commented example file (tests check it equals the defaults)
DEFAULT_PLANT_PARAMS = Path(__file__).with_name("data") / "plant_default.toml"

#: largest |lambda| h accepted for one RK4 sub-step. RK4 is stable to |lambda h| ~ 2.8 on the real
#: axis; its local relative error on a mode is ~ (|lambda| h)^5 / 120, 2e-5 at 0.3, so the fastest
#: continuous pole (the strain amplifier's Butterworth, 1.26e4 rad/s) stays accurate to ~1e-5.
RK4_OMEGA_H_MAX = 0.3


@dataclass(frozen=True)
class ConvergenceCriterion:
    """When a dynamic modal basis counts as converged to the full FE (all modes of the plane dynamic).

    ``response_rel``: the largest relative error of the u -> y response (strain per V at the stack; the
    electrical filters and the delay are common factors and cancel) over ``n_freq`` frequencies from
    ``f_min_hz`` to f_s / 2, at ``n_loads`` loads from 0 to the plant's ``F_x_max``.
    ``radius_abs``: the closed loop's spectral radius within this of the full FE's at every load
    (checked for a controller by ``beamctl verify``; the plant alone cannot check it).
    """

    response_rel: float = 0.01
    radius_abs: float = 1e-4
    f_min_hz: float = 1.0
    n_freq: int = 2500
    n_loads: int = 11


#: the criterion the emulator's default basis and ``beamctl verify`` use
CONVERGENCE = ConvergenceCriterion()
#: a mode counts as coupled when its input or output coefficient exceeds this fraction of the largest
#: (the antisymmetric modes give ~1e-13 of it: exact zeros up to round-off)
COUPLING_REL_TOL = 1e-8


@dataclass(frozen=True)
class PlantParams:
    """Emulator-only parameters (TOML table ``[plant]``). Units in the names.

    ``V_p_limit_V``: the paper does not give the actuator voltage limit. PI P-887 stacks run from
    -30 V to +120 V; with a +45 V bias the symmetric swing is +-75 V at the stack, i.e. +-2.5 V of
    real-time output before the x30 amplifier. ``noise_y_V`` is the rms of white noise added to each
    sampled strain-amplifier voltage (1 mV, about 1.2e-4 mm of q; our choice), ``noise_F_N`` the rms
    of the load cell noise (1 N; our choice).
    """

    n_modes: int = _p(0, "", 0, 10_000, integer=True,
                      doc="bending modes per plane integrated dynamically, counted among the modes the stacks, "
                          "the imperfection and the gauge couple to (the rest enter by their static response at "
                          "the current load); 0: the smallest number meeting the convergence criterion; "
                          "explicit: 2 up to all coupled modes (= the full FE)")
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
        if self.n_modes == 1:
            raise ParameterError("parameter 'plant.n_modes': expected 0 (chosen by the convergence criterion) or an "
                                 "integer >= 2 (the first and the third bending mode at least), got 1")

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
#: ends. The design model's default upper vertex is lower (3925 N, docs/synthesis.md).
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
class BeamAtLoad:
    """The beam of one plane at loads F_x (leading axis, N): ``n`` dynamic modes with the static
    response of the others folded in (:class:`StaticResidual`). mm, N, s, t, V::

        eta'' = -K eta - D_m eta' + b_u V_p + b_d d
        y_b   = c_strain . eta + r_u V_p + r_d d          (strain at x_s)
        q_true = c_mid . eta + q_u V_p + q_d d           (mid-span deflection, mm)
    """

    K: NDArray[np.float64]  #: (L, n, n) stiffness per unit modal mass, 1/s^2
    b_u: NDArray[np.float64]  #: (L, n)
    b_d: NDArray[np.float64]  #: (L, n)
    c_strain: NDArray[np.float64]  #: (L, n)
    c_mid: NDArray[np.float64]  #: (L, n)
    r_u: NDArray[np.float64]  #: (L,) strain per V of the statically responding modes
    r_d: NDArray[np.float64]  #: (L,) strain per N mm
    q_u: NDArray[np.float64]  #: (L,) mm per V
    q_d: NDArray[np.float64]  #: (L,) mm per N mm


@dataclass(frozen=True)
class StaticResidual:
    """The modes of the plane that are not integrated, responding statically at the current load.

    With the dynamic modes r and the others t of the full modal basis, ``K(F) = K_e - F K_g``, and the
    t modes' inertia and damping neglected (their frequencies are far above what the loop and the
    sampling reach), ``eta_t = K_tt(F)^-1 (b_t V_p + b_dt d - K_tr(F) eta_r)``. Substituted::

        K_eff = K_rr - K_rt K_tt^-1 K_tr,   b_eff = b_r - K_rt K_tt^-1 b_t,
        c_eff = c_r - c_t K_tt^-1 K_tr,     r_u = c_t K_tt^-1 b_t

    (Craig, "Structural dynamics", static condensation; exact at DC at every load). In the basis at
    F_x_m, ``K_rt(F) = -(F - F_x_m) K_g,rt``: the coupling grows with the distance from F_x_m, which is
    why a residual frozen at one load misses what the truncated modes do near F_x,cr.
    """

    K_e_rt: NDArray[np.float64]
    K_g_rt: NDArray[np.float64]
    K_e_tr: NDArray[np.float64]
    K_g_tr: NDArray[np.float64]
    K_e_tt: NDArray[np.float64]
    K_g_tt: NDArray[np.float64]
    b_u_t: NDArray[np.float64]
    b_d_t: NDArray[np.float64]
    c_strain_t: NDArray[np.float64]
    c_mid_t: NDArray[np.float64]

    @property
    def n(self) -> int:
        """Modes that respond statically."""
        return self.K_e_tt.shape[0]

    def corrections(self, F_x: NDArray) -> tuple[NDArray, ...]:
        """``(dK, db_u, db_d, dc_strain, dc_mid, r_u, r_d, q_u, q_d)`` at each load of ``F_x`` (N)."""
        F = np.atleast_1d(np.asarray(F_x, float))
        L, nr = len(F), self.K_e_rt.shape[0]
        if self.n == 0:  # every mode dynamic: nothing responds statically (a fresh array each, none shared)
            return (np.zeros((L, nr, nr)),) + tuple(np.zeros((L, nr)) for _ in range(4)) + tuple(np.zeros(L) for _ in range(4))
        Ktt = self.K_e_tt[None] - F[:, None, None] * self.K_g_tt[None]
        Krt = self.K_e_rt[None] - F[:, None, None] * self.K_g_rt[None]
        Ktr = self.K_e_tr[None] - F[:, None, None] * self.K_g_tr[None]
        rhs = np.concatenate([Ktr, np.broadcast_to(np.stack([self.b_u_t, self.b_d_t], axis=1), (L, self.n, 2))], axis=2)
        X = np.linalg.solve(Ktt, rhs)  # (L, t, nr + 2)
        KX = Krt @ X
        cX = np.einsum("t,ltk->lk", self.c_strain_t, X)
        mX = np.einsum("t,ltk->lk", self.c_mid_t, X)
        return (-KX[:, :, :nr], -KX[:, :, nr], -KX[:, :, nr + 1], -cX[:, :nr], -mX[:, :nr],
                cX[:, nr], cX[:, nr + 1], mX[:, nr], mX[:, nr + 1])


@dataclass(frozen=True)
class TruthModel:
    """Matrices of one plane of the truth plant (both planes are identical), mm, N, s, t, V.

    Per plane the integrated state is ``x = [eta (n), eta' (n), x_sg (n_sg)]`` with the
    mass-normalised modal coordinates ``eta`` of the ``n`` dynamic modes (with ``plant.omega_3_scale``
    != 1 the third bending mode's modal mass is 1 / scale^2, so its rows of the matrices are scaled and
    K_e_m, K_g_m are not symmetric); the reconstruction filter's state ``x_rf (n_rf)`` is propagated
    exactly (it is linear and driven by the held u). ``K_e_m``, ``K_g_m``, ``b_u``, ``b_d``,
    ``c_strain``, ``c_mid`` are the dynamic modes' own (load-affine) part; :meth:`beam_at` adds the
    static response of the other modes at the load (:class:`StaticResidual`). With ``V_p`` the limited
    stack voltage and the matrices of :meth:`beam_at`::

        eta'' = -K(F_x) eta - D_m eta' + b_u(F_x) V_p + b_d(F_x) d
        y_b   = c_strain(F_x) . eta + r_u(F_x) V_p + r_d(F_x) d     (strain at x_s)
        x_sg' = A_sg x_sg + B_sg y_b,      y = C_sg . x_sg            (V)
        V_p   = clip(G_pa (C_rf . x_rf + D_rf u), -V_p_limit, +V_p_limit)
        q_true = c_mid(F_x) . eta + q_u(F_x) V_p + q_d(F_x) d         (mid-span deflection, mm)

    ``C_y_m`` is the design model's modal output (eq. 18) used by eq. 53 to report q from strains.
    ``modes`` are the indices of the dynamic modes in the plane's full modal basis, ``n_coupled`` how
    many modes couple to an input or output at all, ``convergence`` how the basis was chosen.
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
    residual: StaticResidual
    rf: SS
    sg: SS
    C_y_m: float
    fe_critical_load_N: float
    modes: tuple[int, ...]
    n_coupled: int
    convergence: dict[str, Any]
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

    @property
    def is_full(self) -> bool:
        """Every coupled mode is dynamic: the full FE (the uncoupled modes never move)."""
        return self.n_modes == self.n_coupled

    def beam_at(self, F_x, corrections: tuple[NDArray, ...] | None = None) -> BeamAtLoad:
        """The beam at each load of ``F_x`` (N): dynamic modes plus the static response of the others
        (``corrections``: :meth:`StaticResidual.corrections` at these loads, when the caller has them)."""
        F = np.atleast_1d(np.asarray(F_x, float))
        dK, dbu, dbd, dc, dm, ru, rd, qu, qd = self.residual.corrections(F) if corrections is None else corrections
        K = self.K_e_m[None] - F[:, None, None] * self.K_g_m[None] + dK
        return BeamAtLoad(K=K, b_u=self.b_u[None] + dbu, b_d=self.b_d[None] + dbd, c_strain=self.c_strain[None] + dc,
                          c_mid=self.c_mid[None] + dm, r_u=ru, r_d=rd, q_u=qu, q_d=qd)

    def continuous_matrix(self, F_x: float) -> NDArray[np.float64]:
        """The linear state matrix of ``[eta, eta', x_sg]`` at load F_x (N), for step-size choice and checks."""
        n, ns = self.n_modes, self.sg.n
        b = self.beam_at(F_x)
        A = np.zeros((2 * n + ns, 2 * n + ns))
        A[:n, n:2 * n] = np.eye(n)
        A[n:2 * n, :n] = -b.K[0]
        A[n:2 * n, n:2 * n] = -self.D_m
        A[2 * n:, :n] = np.outer(self.sg.B[:, 0], b.c_strain[0])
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

    def beam_response(self, F_x: float, f_hz: NDArray) -> NDArray[np.complex128]:
        """Strain at x_s per V at the stack of one plane at load F_x (N), frequencies in Hz (no filters, no delay).

        Evaluated by the modes of the first-order system at that load (its damped modes are well
        conditioned): ``sum_i (C v_i)(w_i' B) / (j w - lambda_i) + r_u``.
        """
        w = 2 * np.pi * np.asarray(f_hz, float)
        b = self.beam_at(F_x)
        n = self.n_modes
        A = np.block([[np.zeros((n, n)), np.eye(n)], [-b.K[0], -self.D_m]])
        lam, V = np.linalg.eig(A)
        cv = np.concatenate([b.c_strain[0], np.zeros(n)]) @ V
        vb = np.linalg.solve(V, np.concatenate([np.zeros(n), b.b_u[0]]))
        return (1.0 / (1j * w[:, None] - lam[None, :])) @ (cv * vb) + b.r_u[0]

    def frequency_response_u_to_y(self, F_x: float, f_hz: NDArray) -> NDArray[np.complex128]:
        """Linear u -> y response of one plane at load F_x (N), frequencies in Hz (V/V, no voltage limit).

        Real-time output u -> G_rf -> G_pa -> beam (dynamic modes, static response of the others) ->
        G_sg, and the emulator's effective delay (:meth:`delay`, 1.5 samples by default) as
        exp(-d s T) (sampled at t_k, u_k held from t_k + (d - 0.5) T).
        """
        p = self.params
        w = 2 * np.pi * np.asarray(f_hz, float)
        rf, sg = (freqresp(g.A, g.B, g.C, g.D, w)[:, 0, 0] for g in (self.rf, self.sg))
        return sg * self.beam_response(F_x, f_hz) * p.G_pa * rf * np.exp(-1j * self.delay()[2] * w / p.f_s)

    def static_gains(self, F_x: float) -> tuple[float, float]:
        """Static response per N mm of disturbance moment at load F_x (N), u = 0.

        Returns ``(q_strain_mm, q_true_mm)`` per N mm: q reported from the steady strain by eq. 53
        (y / (G_sg C_y_m), the filters have unit DC gain) and the true mid-span deflection.
        """
        b = self.beam_at(F_x)
        eta = np.linalg.solve(b.K[0], b.b_d[0])
        y_b = float(b.c_strain[0] @ eta + b.r_d[0])
        return y_b / self.C_y_m, float(b.c_mid[0] @ eta + b.q_d[0])


def _mass_normalised_modes(fe: PlaneFE, F_x_m: float) -> tuple[NDArray, NDArray]:
    """Every mode of the plane at F_x_m (rad/s, columns mass-normalised)."""
    w2, V = scipy.linalg.eigh(fe.K_e - F_x_m * fe.K_g, fe.M)
    if w2[0] <= 0.0:
        raise ParameterError(f"parameter 'F_x_m': expected a load below the FE critical load, got {F_x_m} N")
    # sign convention: positive mid-span deflection for modes that move there
    s = fe.dof_v(fe.sensor_node)
    V = V * np.where(V[s] < 0.0, -1.0, 1.0)[None, :]
    return np.sqrt(w2), V


@dataclass(frozen=True)
class _FullBasis:
    """One plane in the basis of all its modes at F_x_m (the third one's modal mass scaled, see PlantParams)."""

    omega: NDArray
    phi: NDArray
    K_e: NDArray
    K_g: NDArray
    D: NDArray
    b_u: NDArray
    b_d: NDArray
    c_strain: NDArray
    c_mid: NDArray
    coupled: NDArray  # indices of the modes with an input or output coefficient

    def split(self, n: int) -> tuple[NDArray, NDArray]:
        """Indices of the n dynamic modes (the first n coupled ones) and of the rest."""
        r = self.coupled[:n]
        return r, np.setdiff1d(np.arange(len(self.omega)), r)


def _full_basis(config: PlantConfig, fe: PlaneFE) -> _FullBasis:
    omega, phi = _mass_normalised_modes(fe, config.model.F_x_m)
    K_e, K_g, D = phi.T @ fe.K_e @ phi, phi.T @ fe.K_g @ phi, phi.T @ fe.D_zeta @ phi
    b_u, b_d = phi.T @ fe.B_u0[:, 0], phi.T @ fe.B_d0[:, 0]
    s3 = config.plant.omega_3_scale
    if s3 != 1.0:
        # the third mode's modal mass becomes 1/s3^2: its equation is multiplied by s3^2, so at F_x_m
        # (K_e - F_x_m K_g = diag(omega^2)) omega_3 becomes s3 omega_3 exactly, while the stiffness and
        # so the static response (and the calibration) stay as they are. The damping is the symmetric
        # T D T, T_33 = s3^-1/2, times the new inverse mass: the damping ratio of the mode is kept.
        r = np.ones(len(omega))
        r[2] = s3 * s3
        t = np.ones(len(omega))
        t[2] = 1.0 / math.sqrt(s3)
        K_e, K_g = r[:, None] * K_e, r[:, None] * K_g
        D = r[:, None] * (t[:, None] * D * t[None, :])
        b_u, b_d = r * b_u, r * b_d
        omega = omega.copy()
        omega[2] *= s3
    c_strain, c_mid = (fe.C_y0 @ phi)[0], phi[fe.dof_v(fe.sensor_node)].copy()
    coef = np.stack([np.abs(v) / max(np.max(np.abs(v)), 1e-300) for v in (b_u, b_d, c_strain, c_mid)])
    coupled = np.flatnonzero(coef.max(axis=0) > COUPLING_REL_TOL)
    return _FullBasis(omega=omega, phi=phi, K_e=K_e, K_g=K_g, D=D, b_u=b_u, b_d=b_d, c_strain=c_strain, c_mid=c_mid,
                      coupled=coupled)


def _assemble(config: PlantConfig, fe: PlaneFE, fb: _FullBasis, n: int, convergence: dict[str, Any]) -> TruthModel:
    p = config.model
    r, t = fb.split(n)
    ix = np.ix_
    residual = StaticResidual(K_e_rt=fb.K_e[ix(r, t)], K_g_rt=fb.K_g[ix(r, t)], K_e_tr=fb.K_e[ix(t, r)],
                              K_g_tr=fb.K_g[ix(t, r)], K_e_tt=fb.K_e[ix(t, t)], K_g_tt=fb.K_g[ix(t, t)],
                              b_u_t=fb.b_u[t], b_d_t=fb.b_d[t], c_strain_t=fb.c_strain[t], c_mid_t=fb.c_mid[t])
    w2_cr = scipy.linalg.eigh(fe.K_g, fe.K_e, eigvals_only=True)
    # only C_y,m (q from strains, eq. 53) is used, which the FE fit keeps: take the plain projection
    design = build_modal_model(p.replace(design_model_fit=0), fe)
    c = np.ascontiguousarray
    return TruthModel(
        config=config, n_modes=n, omega_m=fb.omega[r].copy(), K_e_m=c(fb.K_e[ix(r, r)]), K_g_m=c(fb.K_g[ix(r, r)]),
        D_m=c(fb.D[ix(r, r)]), b_u=fb.b_u[r].copy(), b_d=fb.b_d[r].copy(), c_strain=fb.c_strain[r].copy(),
        c_mid=fb.c_mid[r].copy(), residual=residual, rf=reconstruction_filter(p),
        sg=strain_amplifier_filter(p).scaled(p.G_sg), C_y_m=design.C_y_m, fe_critical_load_N=float(1.0 / np.max(w2_cr)),
        modes=tuple(int(i) for i in r), n_coupled=len(fb.coupled), convergence=convergence, phi=fb.phi[:, r].copy())


def _criterion_grid(p: ModelParams, crit: ConvergenceCriterion) -> tuple[NDArray, NDArray]:
    return np.linspace(0.0, p.F_x_max, crit.n_loads), np.linspace(crit.f_min_hz, 0.5 * p.f_s, crit.n_freq)


def response_error(model: TruthModel, reference: TruthModel | list, crit: ConvergenceCriterion = CONVERGENCE) -> float:
    """Largest relative error of ``model``'s u -> y (beam strain per V) against ``reference``'s, on the
    criterion's loads and frequencies (the electrical filters and the delay are common factors).
    ``reference`` may also be its responses on that grid (:func:`criterion_responses`)."""
    loads, f = _criterion_grid(model.params, crit)
    ref = criterion_responses(reference, crit) if isinstance(reference, TruthModel) else reference
    return max(float(np.max(np.abs(model.beam_response(F, f) - H0) / np.abs(H0))) for F, H0 in zip(loads, ref))


def criterion_responses(model: TruthModel, crit: ConvergenceCriterion = CONVERGENCE) -> list[NDArray]:
    """``model``'s beam responses on the criterion's loads and frequencies."""
    loads, f = _criterion_grid(model.params, crit)
    return [model.beam_response(F, f) for F in loads]


@functools.lru_cache(maxsize=32)
def _chosen_basis(config_json: str) -> tuple[int, float]:
    """(n, error): the smallest dynamic basis meeting :data:`CONVERGENCE` for the plant file's content."""
    config = PlantConfig.from_dict(json.loads(config_json))
    fe = build_plane_fe(config.model)
    fb = _full_basis(config, fe)
    full = criterion_responses(_assemble(config, fe, fb, len(fb.coupled), {}))
    for n in range(2, len(fb.coupled) + 1):
        err = response_error(_assemble(config, fe, fb, n, {}), full)
        if err <= CONVERGENCE.response_rel:
            return n, err
    return len(fb.coupled), 0.0


def coupled_modes(config: PlantConfig) -> int:
    """How many modes of a plane couple to the stacks, the imperfection or the gauge: the largest
    explicit ``plant.n_modes`` (every coupled mode dynamic: the full FE)."""
    return len(_full_basis(config, build_plane_fe(config.model)).coupled)


def build_truth_model(config: PlantConfig | None = None) -> TruthModel:
    """Build the truth plant's matrices from a plant configuration (default: shipped parameters).

    ``plant.n_modes = 0`` chooses the dynamic basis by :data:`CONVERGENCE` (cached per parameter set);
    an explicit number is taken as it is (``convergence["chosen_by"] = "n_modes"``).

    Raises
    ------
    ParameterError
        ``plant.n_modes`` larger than the modes that couple to an input or output, or a modal basis
        load at/above buckling.
    """
    config = load_plant_config() if config is None else config
    fe = build_plane_fe(config.model)
    fb = _full_basis(config, fe)
    n = config.plant.n_modes
    if n > len(fb.coupled):
        raise ParameterError(f"parameter 'plant.n_modes': expected 0 (chosen by the convergence criterion) or an "
                             f"integer in [2, {len(fb.coupled)}] (the modes the stacks, the imperfection and the gauge "
                             f"couple to, of the plane's {fe.n_dof} with n_elements = {config.model.n_elements}), got {n}")
    crit = {"response_rel_max": CONVERGENCE.response_rel, "radius_abs_max": CONVERGENCE.radius_abs,
            "f_max_hz": 0.5 * config.model.f_s, "loads_N": [0.0, config.model.F_x_max]}
    if n == 0:
        n, err = _chosen_basis(config.to_json())
        conv = {"chosen_by": "criterion", "response_rel": err, **crit}
    else:
        conv = {"chosen_by": "n_modes", **crit}
    return _assemble(config, fe, fb, n, conv)
