"""The truth plant's modal basis is converged to the full FE by the stated criterion (hil.truth.CONVERGENCE).

The full FE here is the plane's mass, damping and stiffness matrices themselves (140 DOFs, 70 per plane),
not a modal model: an independent check of the modal basis, the uncoupled modes and the static
condensation. The criterion must fail when the basis is cut below the one it chose.
"""

from __future__ import annotations

import numpy as np
import pytest

from hil._linear import closed_loop_radius
from hil.truth import CONVERGENCE, PlantConfig, PlantParams, build_truth_model, response_error
from rt_core.artifact import ControllerArtifact
from synthesis.model.fe import build_plane_fe

SHIPPED = "rt_core/data/controller_default.npz"
#: relative agreement of the modal model with every coupled mode dynamic and the FE's own matrices (round-off
#: of the eigenvectors and of the uncoupled modes' coefficients, ~1e-13 of the largest: measured 3e-10)
FE_AGREEMENT_REL = 1e-7


def _fe_strain_per_V(fe, F: float, f_hz: np.ndarray) -> np.ndarray:
    """C_y0 (K_e - F K_g - w^2 M + j w D)^-1 B_u0 straight from the FE matrices."""
    out = []
    for f in f_hz:
        w = 2 * np.pi * f
        Z = fe.K_e - F * fe.K_g - w * w * fe.M + 1j * w * fe.D_zeta
        out.append((fe.C_y0 @ np.linalg.solve(Z, fe.B_u0))[0, 0])
    return np.array(out)


@pytest.fixture(scope="module")
def models():
    m = build_truth_model()
    return m, build_truth_model(PlantConfig(plant=PlantParams(n_modes=m.n_coupled)))


def test_every_coupled_mode_dynamic_is_the_fe_itself(models):
    _, full = models
    fe = build_plane_fe(full.params)
    f = np.array([0.0, 20.0, 117.0, 460.0, 933.0, 1500.0, 2500.0])
    for F in (0.0, 2500.0, 3700.0, 4300.0, 5000.0):  # not at F_x,cr itself, where K is singular
        H, H_fe = full.beam_response(F, f), _fe_strain_per_V(fe, F, f)
        assert np.max(np.abs(H - H_fe) / np.abs(H_fe)) <= FE_AGREEMENT_REL, F


def test_the_default_basis_meets_the_criterion_and_one_mode_fewer_does_not(models):
    m, full = models
    assert m.convergence["chosen_by"] == "criterion"
    assert response_error(m, full) <= CONVERGENCE.response_rel
    fewer = build_truth_model(PlantConfig(plant=PlantParams(n_modes=m.n_modes - 1)))
    assert response_error(fewer, full) > CONVERGENCE.response_rel  # measured 2.2 % at 4 dynamic modes
    # the modes left out of the dynamics respond statically: at DC the response is the FE's at every load
    fe = build_plane_fe(m.params)
    for F in (0.0, 3000.0, 4300.0):
        assert m.beam_response(F, np.array([0.0]))[0].real == pytest.approx(_fe_strain_per_V(fe, F, [0.0])[0].real,
                                                                             rel=1e-9)


def test_the_shipped_loop_on_the_converged_truth_is_the_loop_on_the_full_fe(models):
    m, full = models
    art = ControllerArtifact.load(SHIPPED)
    loads = list(np.linspace(art.F_x_min, art.F_x_max, 25))
    r_m = np.array([r["radius"] for r in closed_loop_radius(m, art, loads)])
    r_full = np.array([r["radius"] for r in closed_loop_radius(full, art, loads)])
    assert np.max(np.abs(r_m - r_full)) <= CONVERGENCE.radius_abs  # measured 3.5e-7 on 201 loads


def test_verify_refuses_a_loop_that_is_unstable_only_against_the_converged_truth(capsys):
    # the top two segments of the default controller shipped until 2026-12: the design model (continuous
    # and sampled) finds the loop stable, the converged truth (and the full FE) unstable from ~4216 N
    import json

    from hil.cli import main as beamctl
    from hil.commands import TRUTH_CHECK_NAME

    assert beamctl(["verify", "tests/data/controller_unstable_on_truth.npz", "--quick", "--loads", "8", "--json"]) == 1
    r = json.loads(capsys.readouterr().out)
    assert r["stable_continuous"] and r["stable_discrete"]  # what the design model says
    tr = r["truth"]
    assert r["checks_passed"][TRUTH_CHECK_NAME] is False and not r["passed"]
    assert tr["converged"] and not tr["stable"] and tr["loads"] >= 200
    assert tr["radius_max"] > 1.005 and 4150.0 < tr["unstable_loads_N"][0] < 4250.0  # measured 1.0078, 4216 N
    assert tr["full_fe_n_modes"] == 36 and tr["radius_abs_diff_max"] <= CONVERGENCE.radius_abs
