"""The numbers and figures of ``beamctl model``: critical loads, first resonances, Fig. 5a/5b."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from synthesis.model.analysis import fe_critical_load, fe_first_resonance_hz
from synthesis.model.fe import build_plane_fe
from synthesis.model.modal import build_modal_model
from synthesis.model.plant import build_plant
from synthesis.params import ModelParams

__all__ = ["model_report", "write_model_figures", "PAPER_VALUES"]

#: The paper's reported values (section 3.4), for the side-by-side table.
PAPER_VALUES = {"critical_load_N": 3864.0, "first_resonance_hz": {337.0: 190.0, 2500.0: 119.0, 3000.0: 95.0}}


def model_report(p: ModelParams, loads_N: Sequence[float] = (337.0, 2500.0, 3000.0)) -> dict[str, Any]:
    """Critical loads (modal eq. 31 and full FE), first resonance per load (eq. 30 and FE), plant order.

    Returns a JSON-ready dict with keys ``critical_load_N`` ({modal, fe}),
    ``first_resonance_hz`` (list of {load_N, modal, fe, paper}), ``plant_order`` (both
    channels), ``fe_dofs`` and ``paper`` (the paper's values).
    """
    fe = build_plane_fe(p)
    modal = build_modal_model(p, fe)
    plant = build_plant(p, modal=modal)
    loads = [float(F) for F in loads_N]
    f_modal = modal.first_resonance_hz(np.array(loads))
    f_fe = fe_first_resonance_hz(fe, loads)

    def num(x: float) -> float | None:
        return None if not np.isfinite(x) else float(x)

    return {
        "critical_load_N": {"modal": float(modal.critical_load), "fe": fe_critical_load(fe)},
        "first_resonance_hz": [
            {"load_N": F, "modal": num(fm), "fe": num(ff), "paper": PAPER_VALUES["first_resonance_hz"].get(F)}
            for F, fm, ff in zip(loads, np.atleast_1d(f_modal), f_fe)
        ],
        "plant_order": plant.order,
        "fe_dofs": 2 * fe.n_dof,
        "paper": {"critical_load_N": PAPER_VALUES["critical_load_N"]},
    }


def write_model_figures(p: ModelParams, out_dir: str | Path, loads_N: Sequence[float] = (337.0, 2500.0, 3000.0)
                        ) -> list[Path]:
    """Write Fig. 5a (|P| and arg P at the given loads) and Fig. 5b (first resonance, 0-4000 N) as PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fe = build_plane_fe(p)
    modal = build_modal_model(p, fe)
    plant = build_plant(p, n_channels=1, modal=modal)
    f = np.linspace(1.0, 250.0, 1000)
    fig, (ax_a, ax_p) = plt.subplots(2, 1, sharex=True, figsize=(7, 6))
    for F in loads_N:
        H = plant.freqresp_u_to_y(F, f)[:, 0, 0]
        ax_a.semilogy(f, np.abs(H), label=f"$F_x$ = {F:.0f} N")
        ax_p.plot(f, np.degrees(np.unwrap(np.angle(H))))
    ax_a.set_ylabel(r"$|P_{y/z}|$ in V/V")
    ax_a.legend()
    ax_a.grid(True, which="both", alpha=0.3)
    ax_p.set_ylabel(r"arg $P_{y/z}$ in deg")
    ax_p.set_xlabel("frequency in Hz")
    ax_p.grid(True, alpha=0.3)
    fig.suptitle("Plant $P_{y/z}(F_x)$ with electrical components (cf. paper Fig. 5a)")
    fig.tight_layout()
    path_a = out / "fig5a_plant_bode.png"
    fig.savefig(path_a, dpi=120)
    plt.close(fig)

    F = np.linspace(0.0, 4000.0, 161)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(F, modal.first_resonance_hz(F), label="modal model, eq. 30")
    ax.plot(F, fe_first_resonance_hz(fe, F), "--", label="full FE model, eq. 10")
    paper = PAPER_VALUES["first_resonance_hz"]
    ax.plot(list(paper), list(paper.values()), "kv", label="paper (sec. 3.4)")
    ax.axvline(modal.critical_load, color="0.5", lw=0.8)
    ax.set_xlabel("axial load $F_x$ in N")
    ax.set_ylabel(r"$\omega_1/2\pi$ in Hz")
    ax.set_title(f"First resonance versus load (cf. Fig. 5b); modal $F_{{x,cr}}$ = {modal.critical_load:.0f} N")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path_b = out / "fig5b_first_resonance.png"
    fig.savefig(path_b, dpi=120)
    plt.close(fig)
    return [path_a, path_b]
