"""Calibration of the imperfection moments to the paper's passive data only.

The imperfections (pre-deformation, eccentric loading, clamping moments) are modelled as the
disturbance moments of eq. 6/7, ``d = (M_0 + e F_x) [cos theta, sin theta]`` (N mm): a constant part
``M_0`` and a part proportional to the load, ``e`` (mm, an eccentricity), in the direction theta
(default 16 deg from +y, the paper's passive buckling direction).

The targets are the paper's **passive** measurements, q reported from strains (eq. 53):

- ramp (5.1): ``|q| = 0.5 mm`` at ``F_x,p = 3325 N``;
- step (5.2, Table 2, passive): ``q_1,y = 0.039 mm`` at 1500 N (before the step) and ``0.067 mm`` at
  2050 N (settled).

All three are quasi-static (20 N/s is slow against a first mode above 60 Hz; the step values are read
before the step and after it settled), so the truth model's *static* response is used:
``q(F) = g(F) (M_0 + e F)`` with ``g`` from :meth:`hil.truth.TruthModel.static_gains`. Three targets,
two unknowns: the ramp target, the one the acceptance check of the ramp rests on, is met exactly, and
``e`` minimises the squared relative errors of the two step targets (closed form, one linear
least-squares unknown). The residuals are reported; the active results are predictions and never
enter the calibration.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from hil.truth import TruthModel

__all__ = ["Calibration", "calibrate", "CALIBRATION_TARGETS"]

#: (name, F_x in N, target in mm, component) of the paper's passive data; "abs" is |q|, "y" is q_1,y
CALIBRATION_TARGETS = (
    ("ramp_F_x_p", 3325.0, 0.5, "abs"),
    ("step_before", 1500.0, 0.039, "y"),
    ("step_after", 2050.0, 0.067, "y"),
)


@dataclass(frozen=True)
class Calibration:
    """Calibrated imperfection: ``M_0_Nmm``, ``e_mm``, ``direction_deg``, and how well each target is met.

    ``targets`` rows: name, F_x (N), target (mm), model (mm), relative error.
    """

    M_0_Nmm: float
    e_mm: float
    direction_deg: float
    targets: tuple[tuple[str, float, float, float, float], ...]

    def moment_Nmm(self, F_x: float) -> float:
        """Magnitude of the imperfection moment at load F_x (N), N mm."""
        return self.M_0_Nmm + self.e_mm * F_x

    def to_dict(self) -> dict:
        d = asdict(self)
        d["targets"] = [dict(zip(("name", "F_x_N", "target_mm", "model_mm", "rel_error"), row)) for row in self.targets]
        return d


def calibrate(model: TruthModel) -> Calibration:
    """Compute M_0 and e from the truth model's static response (see the module docstring)."""
    theta = math.radians(model.plant.direction_deg)
    comp = {"abs": 1.0, "y": math.cos(theta)}
    rows = [(name, F, tgt, comp[c] * model.static_gains(F)[0]) for name, F, tgt, c in CALIBRATION_TARGETS]
    (_, F_r, t_r, g_r), step_rows = rows[0], rows[1:]
    # constraint g_r (M_0 + e F_r) = t_r  =>  M_0 = t_r / g_r - e F_r
    # relative residual of a step target: (g (M_0 + e F) - t)/t = a + b e
    a = np.array([(g * t_r / g_r - t) / t for _, F, t, g in step_rows])
    b = np.array([g * (F - F_r) / t for _, F, t, g in step_rows])
    e = float(-(a @ b) / (b @ b))
    M_0 = t_r / g_r - e * F_r
    out = tuple((name, F, t, g * (M_0 + e * F), (g * (M_0 + e * F) - t) / t) for name, F, t, g in rows)
    return Calibration(M_0_Nmm=float(M_0), e_mm=e, direction_deg=model.plant.direction_deg, targets=out)
