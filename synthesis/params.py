"""Declared, validated parameters of the beam-column system (paper defaults).

One place declares every parameter once: its ASCII key (the paper's symbol), unit,
default (the paper's value, see ``shared/reference/paper-notes.md``), accepted range
and meaning. :class:`ModelParams` holds the mechanical and electrical parameters,
:class:`WeightParams` the H-infinity weights of section 4.2 (TOML table ``[weights]``).

Units are the consistent set mm, N, s with mass in tonnes (1 t = 1 N s^2/mm), with two
exceptions that follow the paper and are converted in exactly one place
(:meth:`ModelParams.rho_b_t_per_mm3` and friends): densities ``rho_b``, ``rho_ext`` are
given in g/mm^3 and the sensor mass ``m_s`` in g.

Example TOML file (every key optional, unknown keys are an error)::

    l_b = 400.0          # mm
    rho_b = 2.85e-3      # g/mm^3
    n_elements = 32
    [weights]
    W_d = 2.2            # N mm
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

__all__ = [
    "ParameterError",
    "ModelParams",
    "WeightParams",
    "DesignParams",
    "load_params",
    "G_PER_T",
    "DEFAULT_LOAD_RATE_N_PER_S",
    "declare",
    "validate_fields",
    "from_mapping",
    "read_toml",
]

#: N/s, the default bound on |dF_x/dt| of the synthesis (``SynthesisOptions.load_rate_N_per_s``): the
#: paper's step experiment peaks at 5.5e4 N/s (hil.profiles), its ramp runs at 20 N/s; 1e5 N/s covers
#: both with a factor 1.8 (docs/synthesis.md "Load rate"). Declared here, with no heavy imports, for the CLI.
DEFAULT_LOAD_RATE_N_PER_S = 1.0e5

#: grams per tonne: the one conversion from the paper's g and g/mm^3 to the model's t.
G_PER_T = 1.0e6


class ParameterError(ValueError):
    """A parameter is unknown, of the wrong type, non-finite or out of its accepted range."""


def declare(default: float | int, unit: str, lo: float, hi: float = math.inf, *,
       lo_open: bool = False, integer: bool = False, doc: str = "") -> Any:
    """Declare one parameter (a dataclass field): default, unit and the accepted interval [lo, hi] (or (lo, hi]).

    Used by every parameter set of beamctl (model, weights, the hil plant), so that one
    validator (:func:`validate_fields`) and one mapping loader (:func:`from_mapping`) serve all.
    """
    return field(default=default, metadata=dict(unit=unit, lo=lo, hi=hi, lo_open=lo_open,
                                                integer=integer, doc=doc))


def _range_text(meta: Mapping[str, Any]) -> str:
    lo_br = "(" if meta["lo_open"] else "["
    hi = "inf)" if math.isinf(meta["hi"]) else f"{meta['hi']!r}]"
    kind = "an integer" if meta["integer"] else "a finite number"
    return f"{kind} in {lo_br}{meta['lo']!r}, {hi} {meta['unit']}".rstrip()


def validate_fields(obj: Any, section: str) -> None:
    """Validate every declared field of a dataclass instance; raise ParameterError naming the key."""
    for f in dataclasses.fields(obj):
        meta = f.metadata
        if "unit" not in meta:
            continue
        value = getattr(obj, f.name)
        where = f"{section}{f.name}"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"parameter '{where}': expected {_range_text(meta)}, "
                                 f"got {value!r} of type {type(value).__name__}")
        if meta["integer"] and not isinstance(value, int):
            raise ParameterError(f"parameter '{where}': expected {_range_text(meta)}, got {value!r}")
        if not math.isfinite(value):
            raise ParameterError(f"parameter '{where}': expected {_range_text(meta)}, got {value!r}")
        lo_ok = value > meta["lo"] if meta["lo_open"] else value >= meta["lo"]
        if not lo_ok or value > meta["hi"]:
            raise ParameterError(f"parameter '{where}': expected {_range_text(meta)}, got {value!r}")
        if not meta["integer"]:
            object.__setattr__(obj, f.name, float(value))


def from_mapping(cls: type, data: Mapping[str, Any], section: str) -> Any:
    """Construct a declared dataclass from a mapping; unknown keys raise ParameterError listing the accepted ones."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ParameterError(f"unknown parameter(s) {', '.join(repr(section + u) for u in unknown)}; "
                             f"accepted keys{' in [' + section.rstrip('.') + ']' if section else ''}: "
                             f"{', '.join(sorted(known))}")
    return cls(**dict(data))


@dataclass(frozen=True)
class ModelParams:
    """Mechanical and electrical parameters of the beam-column plant (sections 2 and 3).

    Defaults are the paper's values, except ``F_x_max`` (3925 N, docs/synthesis.md) and the values
    the paper does not give (marked "our choice"). Construct with keywords or from a mapping/TOML
    (:meth:`from_dict`, :func:`load_params`); every value is validated on construction.
    """

    # --- beam-column (section 2) ---
    l_b: float = declare(400.0, "mm", 0.0, lo_open=True, doc="beam-column length between supports A and B")
    r_b: float = declare(4.0, "mm", 0.0, lo_open=True, doc="radius of the solid circular cross-section")
    E_b: float = declare(71.0e3, "N/mm^2", 0.0, lo_open=True, doc="Young's modulus of the beam (EN AW-7075)")
    rho_b: float = declare(2.85e-3, "g/mm^3", 0.0, lo_open=True, doc="density of the beam")
    # --- axial extensions (section 2) ---
    l_ext: float = declare(8.9, "mm", 0.0, lo_open=True, doc="length of each axial extension")
    b_ext: float = declare(6.0, "mm", 0.0, lo_open=True, doc="edge length of the square extension section")
    E_ext: float = declare(210.0e3, "N/mm^2", 0.0, lo_open=True, doc="Young's modulus of the extensions (1.4301)")
    rho_ext: float = declare(7.81e-3, "g/mm^3", 0.0, lo_open=True, doc="density of the extensions")
    # --- discrete masses and springs (section 3.1) ---
    m_s: float = declare(7.0, "g", 0.0, doc="sensor mass (strain gauges, cables) at x_s, lateral DOFs")
    k_s: float = declare(6.2, "N/mm", 0.0, doc="sensor cable stiffness at x_s, lateral DOFs")
    k_p: float = declare(29.5e3, "N/mm", 0.0, doc="short-circuited stack actuator stiffness at nodes 1 and N (K_e only)")
    Theta: float = declare(5.0, "N/V", 0.0, lo_open=True, doc="actuator force per volt (eq. 5)")
    k_l_e: float = declare(83.2e3, "N/mm", 0.0, lo_open=True, doc="lateral support stiffness, unloaded part (eq. 3)")
    k_l_g: float = declare(22.1, "1/mm", 0.0, doc="lateral support stiffening per newton of axial load (eq. 3)")
    k_r_e: float = declare(499.4e3, "N mm/rad", 0.0, doc="rotational support stiffness, unloaded part (eq. 3)")
    k_r_g: float = declare(63.9, "mm/rad", 0.0, doc="rotational support stiffening per newton of axial load (eq. 3)")
    zeta_1: float = declare(6.3e-3, "", 0.0, 1.0, lo_open=True, doc="modal damping ratio of bending mode 1 (eq. 2)")
    zeta_3: float = declare(6.2e-3, "", 0.0, 1.0, lo_open=True, doc="modal damping ratio of bending mode 3 (eq. 2)")
    n_elements: int = declare(32, "", 2, 2000, integer=True,
                         doc="Euler-Bernoulli elements on the beam (even: a node at x_s = l_b/2)")
    # --- design model (our addition, docs/model.md "Spillover mode") ---
    design_modes: int = declare(1, "", 1, 2, integer=True,
                                doc="bending modes per plane in the design model: 1 = the paper's first mode with "
                                    "static correction (default; spillover of the third mode is kept out by the "
                                    "roll-off weight W_r); 2 = also the third (second symmetric) mode, whose "
                                    "load-dependent frequency makes the quadratic (arbitrary-rate) gamma ~30x larger")
    design_model_fit: int = declare(1, "", 0, 1, integer=True,
                                    doc="1 = the paper's one-mode form with its modal stiffness, load coefficient, "
                                        "input gains and feedthroughs fitted to the FE frequency response over "
                                        "337-3700 N and 0-300 Hz (default, our choice: the projection is 15-20 % "
                                        "high at DC and up to 1.26x low at 100-150 Hz near F_x,cr; design_modes = 1 "
                                        "only; docs/model.md); 0 = the paper's projection at F_x,m with static "
                                        "correction")
    # --- loads (sections 2, 3.2) ---
    F_x_m: float = declare(2500.0, "N", 0.0, doc="axial load at which the modal basis is computed (eq. 10, 11)")
    F_x_min: float = declare(337.0, "N", 0.0, doc="lower vertex of the axial load range")
    F_x_max: float = declare(3925.0, "N", 0.0, lo_open=True,
                             doc="upper vertex of the axial load range (the paper: 5000 N, the rig's maximum; "
                                 "the design default is 3925 N = 1.02 F_x,cr, the largest range whose loop is stable "
                                 "against the converged truth plant at every load, also with zeta_3 halved and "
                                 "1.0-2.5 samples of delay: docs/synthesis.md \"Design range\"; "
                                 "the emulator's plant file keeps 5000 N as the ramp's end)")
    # --- electrical components (section 3.3) ---
    G_pa: float = declare(30.0, "V/V", 0.0, lo_open=True, doc="piezo amplifier gain")
    V_p_limit_V: float = declare(75.0, "V", 0.0, lo_open=True,
                            doc="actuator voltage limit +-V_p at the stacks (not given in the paper: our choice, "
                                "P-887 stacks run -30..+120 V, a symmetric swing around a +45 V bias)")
    G_sg: float = declare(2.0e4, "V/1", 0.0, lo_open=True, doc="strain gauge amplifier gain (V per unit strain)")
    rf_order: int = declare(6, "", 1, 12, integer=True, doc="order of the elliptic reconstruction filter")
    rf_cutoff_hz: float = declare(2200.0, "Hz", 0.0, lo_open=True, doc="reconstruction filter cut-off (passband edge)")
    rf_ripple_db: float = declare(0.1, "dB", 0.0, 3.0, lo_open=True,
                             doc="reconstruction filter passband ripple (not given in the paper: our choice)")
    rf_attenuation_db: float = declare(60.0, "dB", 10.0, 120.0,
                                  doc="reconstruction filter stopband attenuation (not given in the paper: our choice)")
    sg_order: int = declare(7, "", 1, 12, integer=True, doc="order of the strain gauge amplifier's Butterworth low-pass")
    sg_cutoff_hz: float = declare(2000.0, "Hz", 0.0, lo_open=True, doc="strain gauge amplifier low-pass cut-off")
    f_s: float = declare(5000.0, "Hz", 0.0, lo_open=True, doc="sampling rate of the real-time platform")
    delay_samples: float = declare(1.5, "samples", 0.0, 100.0, doc="input-output delay of the real-time platform")
    pade_order: int = declare(2, "", 0, 10, integer=True, doc="order of the Pade approximation of the delay (0: none)")

    def __post_init__(self) -> None:
        validate_fields(self, "")
        if self.n_elements % 2:
            raise ParameterError(f"parameter 'n_elements': expected an even integer (a FE node is needed at "
                                 f"x_s = l_b/2), got {self.n_elements}")
        if not self.F_x_min < self.F_x_max:
            raise ParameterError(f"parameters 'F_x_min', 'F_x_max': expected F_x_min < F_x_max, got "
                                 f"{self.F_x_min} and {self.F_x_max}")
        nyquist = self.f_s / 2.0
        if self.pade_order and self.delay_samples == 0.0:
            raise ParameterError("parameter 'pade_order': a Pade approximation needs delay_samples > 0; "
                                 "set pade_order = 0 for no delay")
        for key in ("rf_cutoff_hz", "sg_cutoff_hz"):
            if getattr(self, key) >= 50.0 * nyquist:
                raise ParameterError(f"parameter '{key}': expected a cut-off below 50 x f_s/2 = {50 * nyquist} Hz, "
                                     f"got {getattr(self, key)}")

    # --- unit conversions, the only place where g becomes t ---
    @property
    def rho_b_t_per_mm3(self) -> float:
        """Beam density in t/mm^3."""
        return self.rho_b / G_PER_T

    @property
    def rho_ext_t_per_mm3(self) -> float:
        """Extension density in t/mm^3."""
        return self.rho_ext / G_PER_T

    @property
    def m_s_t(self) -> float:
        """Sensor mass in t."""
        return self.m_s / G_PER_T

    @property
    def x_s(self) -> float:
        """Sensor position x_s = l_b / 2 in mm (section 2)."""
        return self.l_b / 2.0

    @property
    def T_s(self) -> float:
        """Sampling period 1/f_s in s."""
        return 1.0 / self.f_s

    @property
    def EI_b(self) -> float:
        """Bending stiffness of the beam in N mm^2."""
        return self.E_b * math.pi * self.r_b**4 / 4.0

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ModelParams":
        """Build from a mapping of parameter keys; unknown keys raise :class:`ParameterError`."""
        return from_mapping(cls, data, "")

    def replace(self, **changes: Any) -> "ModelParams":
        """A copy with some parameters changed (validated again)."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ParameterError(f"unknown parameter(s) {unknown}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float | int]:
        """All parameters as a plain dict (paper units, as in the TOML file)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class WeightParams:
    """H-infinity weights of section 4.2 (eq. 44-46, Table 1), TOML table ``[weights]``.

    The frequency-dependent weights have the form of eq. 46,
    ``W(s) = ((b^(-1/p) s + w_c) / (s + w_c a^(1/p)))^p`` with ``|W(0)| = 1/a`` and
    ``|W(inf)| = 1/b``; the cut-offs are given in Hz here (w_c = 2 pi f_c).
    """

    W_d: float = declare(4.4, "N mm", 0.0, lo_open=True,
                         doc="constant disturbance weight (eq. 45); the paper's 2.2 doubled (our choice): with it the "
                             "loop keeps a disk margin >= 0.15 up to F_x,cr and stays stable with 2.5 samples of delay at "
                             "the range's top, against the converged truth plant (docs/synthesis.md \"Design range\")")
    W_u: float = declare(1.0, "1/V", 0.0, lo_open=True, doc="constant control weight (eq. 45)")
    W_n_a: float = declare(1600.0, "1/V", 0.0, lo_open=True, doc="noise weight: 1/|W_n(0)|")
    W_n_b: float = declare(1.0 / 75.0, "1/V", 0.0, lo_open=True, doc="noise weight: 1/|W_n(inf)|")
    W_n_p: int = declare(4, "", 1, 8, integer=True, doc="noise weight order")
    W_n_fc_hz: float = declare(400.0, "Hz", 0.0, lo_open=True, doc="noise weight cut-off")
    W_y_a: float = declare(1.0e-4, "V", 0.0, lo_open=True,
                           doc="output weight: 1/|W_y(0)| (the paper: 1/1000; 1e-4 here, so that the low-frequency "
                               "performance binds and the synthesis keeps the integrator of I_fc_hz, docs/synthesis.md)")
    W_y_b: float = declare(5.0, "V", 0.0, lo_open=True, doc="output weight: 1/|W_y(inf)|")
    W_y_p: int = declare(1, "", 1, 8, integer=True, doc="output weight order")
    W_y_fc_hz: float = declare(200.0, "Hz", 0.0, lo_open=True,
                               doc="output weight cut-off (the paper: 400 Hz; 200 Hz here, docs/synthesis.md)")
    # --- roll-off weight on u (our addition, docs/synthesis.md "Roll-off weight W_r") ---
    W_r_a: float = declare(100.0, "V", 0.0, lo_open=True, doc="roll-off weight: 1/|W_r(0)|")
    W_r_b: float = declare(1.0 / 60.0, "V", 0.0, lo_open=True,
                           doc="roll-off weight: 1/|W_r(inf)| (1/30 before the integral action; 1/60 doubles the roll-off "
                               "against the larger gamma the integrator sets, docs/synthesis.md)")
    W_r_p: int = declare(2, "", 0, 8, integer=True,
                         doc="roll-off weight order (0: no roll-off weight, the paper's eq. 45 alone)")
    W_r_fc_hz: float = declare(60.0, "Hz", 0.0, lo_open=True,
                               doc="roll-off weight cut-off (|W_r| = 1 near 110 Hz, 1.8 at 150 Hz, 12 at 500 Hz, 19 at 800 Hz)")

    # --- integral action (our addition, docs/synthesis.md "Integral action") ---
    I_fc_hz: float = declare(10.0, "Hz", 0.0,
                             doc="integral action: the synthesis designs K' for the plant with F_i(s) = (s + w_i)/s, "
                                 "w_i = 2 pi I_fc_hz, at its input and the artifact holds K = F_i K', an integrator "
                                 "in every output (synthesis.integral; 0: none, the paper's controller)")

    def __post_init__(self) -> None:
        validate_fields(self, "weights.")
        if self.W_r_p and not self.W_r_b < self.W_r_a:
            raise ParameterError(f"parameters 'weights.W_r_a', 'weights.W_r_b': the roll-off weight must rise with "
                                 f"frequency (W_r_b < W_r_a), got {self.W_r_a} and {self.W_r_b}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "WeightParams":
        """Build from the ``[weights]`` mapping; unknown keys raise :class:`ParameterError`."""
        return from_mapping(cls, data, "weights.")

    def to_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class DesignParams:
    """Everything one TOML file declares: the model (top-level keys) and the weights ([weights])."""

    model: ModelParams = field(default_factory=ModelParams)
    weights: WeightParams = field(default_factory=WeightParams)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "DesignParams":
        tables = {"weights": WeightParams}
        flat = {k: v for k, v in data.items() if not isinstance(v, dict)}
        sub = {k: v for k, v in data.items() if isinstance(v, dict)}
        unknown_tables = sorted(set(sub) - set(tables))
        if unknown_tables:
            raise ParameterError(f"unknown table(s) {unknown_tables}; accepted tables: {sorted(tables)} "
                                 f"(model parameters are top-level keys)")
        return cls(model=ModelParams.from_dict(flat),
                   weights=WeightParams.from_dict(sub.get("weights", {})))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = self.model.to_dict()
        out["weights"] = self.weights.to_dict()
        return out


def load_params(path: str | Path | None = None) -> DesignParams:
    """Load a parameter TOML file; ``None`` gives the defaults (the paper's values and our documented choices).

    Raises
    ------
    ParameterError
        On a missing or unreadable file, TOML syntax errors, unknown keys, wrong types,
        non-finite values or values outside their accepted range; the message names the key.
    """
    if path is None:
        return DesignParams()
    return DesignParams.from_dict(read_toml(path, "parameter file"))


def read_toml(path: str | Path, what: str, error: type[ParameterError] = ParameterError) -> dict[str, Any]:
    """Read and parse a TOML file; ``error`` (naming ``what`` and the path) when it cannot be read or parsed."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise error(f"cannot read {what} {str(p)!r}: {exc.strerror or exc}") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{what} {str(p)!r} is not valid TOML: {exc}") from exc
