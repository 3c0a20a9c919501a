"""The beam-column model: FE (eq. 1-9) -> modal (eq. 10-21) -> electrical (eq. 22-26) -> LPV plant (eq. 27-28)."""

from synthesis.model.analysis import fe_critical_load, fe_first_resonance_hz, modal_first_resonance_hz
from synthesis.model.fe import FEModel, PlaneFE, build_fe_model, build_plane_fe
from synthesis.model.modal import ModalModel, build_modal_model
from synthesis.model.plant import LPVPlant, build_plant

__all__ = ["FEModel", "PlaneFE", "build_fe_model", "build_plane_fe", "ModalModel", "build_modal_model",
           "LPVPlant", "build_plant", "fe_critical_load", "fe_first_resonance_hz", "modal_first_resonance_hz"]
