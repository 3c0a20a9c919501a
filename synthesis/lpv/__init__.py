"""General LPV synthesis and analysis on a parameter grid (docs/lpv.md).

- :class:`GriddedLPV`: state-space data on a grid of rho, partition (w, u; z, y), rate bounds, basis.
- :func:`lpvsyn`: rate-bounded or quadratic H-inf output-feedback synthesis; :class:`LPVSynResult`;
  :class:`LPVInfeasible` when the solver proves the LMIs infeasible.
- :func:`lpvnorm`: induced L2 gain bound of a closed loop (rate-bounded BRL); :class:`LPVNormResult`.
- :func:`load_plant`, :func:`save_plant`, :func:`load_controller`, :func:`save_controller`: the ``.npz`` files.
- :func:`lpvlsim`: the time response along a parameter trajectory; :class:`LPVSimResult`.
- Several parameters: :func:`tensor_grid`, :func:`additive_basis`, :class:`GridInterpolant` (the rule between points).
"""

from synthesis.lpv.system import (GridInterpolant, GriddedLPV, LPVError, additive_basis, affine_basis, constant_basis,
                                  tensor_grid, trig_basis)
from synthesis.lpv.syn import LPVController, LPVInfeasible, LPVSynResult, lpvsyn
from synthesis.lpv.norm import LPVNormResult, lpvnorm
from synthesis.lpv.sim import LPVSimResult, RateBoundWarning, lpvlsim

__all__ = ["GriddedLPV", "LPVError", "affine_basis", "constant_basis", "trig_basis", "additive_basis", "tensor_grid",
           "GridInterpolant", "LPVController", "LPVSynResult", "LPVInfeasible", "lpvsyn", "LPVNormResult", "lpvnorm",
           "lpvlsim", "LPVSimResult", "RateBoundWarning"]
