"""The beam-column model against physics and against the paper (issue 2)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hil.cli import main as beamctl
from synthesis.model import (build_fe_model, build_modal_model, build_plane_fe, build_plant, fe_critical_load,
                             fe_first_resonance_hz)
from synthesis.model.electrical import pade_coefficients, reconstruction_filter, strain_amplifier_filter
from synthesis.model.lti import freqresp
from synthesis.params import ModelParams, ParameterError

# Paper section 3.4: F_x,cr = 3864 N; the issue accepts 1 %.
PAPER_F_CR_N = 3864.0
F_CR_REL_TOL = 0.01
# Paper section 3.4 / Fig. 5: first resonances; the issue accepts 3 %.
PAPER_RESONANCES_HZ = {337.0: 190.0, 2500.0: 119.0, 3000.0: 95.0}
RESONANCE_REL_TOL = 0.03
# Euler buckling with 256 beam elements: the FE error of cubic Hermite elements is O(h^4),
# far below 0.1 %; the remaining gap comes from the finite "very stiff" springs.
EULER_REL_TOL = 2e-3
# A(F_x) is assembled from constant blocks and one affine block: only round-off may differ.
AFFINE_ABS_TOL = 1e-9

PHYSICS = dict(k_p=0.0, k_s=0.0, k_l_g=0.0, k_r_g=0.0, m_s=0.0, k_l_e=1e10)


def _euler(p: ModelParams, K: float) -> float:
    return math.pi**2 * p.EI_b / (K * p.l_b) ** 2


@pytest.fixture(scope="module")
def paper():
    # the paper's projection (eq. 10-18); the default design model is its FE-fitted version
    p = ModelParams(design_model_fit=0)
    fe = build_plane_fe(p)
    return p, fe, build_modal_model(p, fe)


def test_modal_critical_load_matches_paper(paper):
    _, _, modal = paper
    assert modal.critical_load == pytest.approx(PAPER_F_CR_N, rel=F_CR_REL_TOL)


@pytest.mark.parametrize("load, f_paper", sorted(PAPER_RESONANCES_HZ.items()))
def test_first_resonance_matches_paper(paper, load, f_paper):
    _, _, modal = paper
    assert float(modal.first_resonance_hz(load)) == pytest.approx(f_paper, rel=RESONANCE_REL_TOL)


def test_modal_critical_load_is_an_upper_bound_of_the_fe_one(paper):
    # One-mode Rayleigh-Ritz overestimates the lowest eigenvalue: F_cr,modal >= F_cr,FE.
    _, fe, modal = paper
    F_fe = fe_critical_load(fe)
    assert F_fe <= modal.critical_load * (1 + 1e-12)
    assert F_fe == pytest.approx(modal.critical_load, rel=0.02)


def test_fe_has_140_dofs_and_both_planes_identical():
    p = ModelParams()
    full = build_fe_model(p)
    assert full.n_dof == 140
    y = np.arange(0, 140, 4)
    y = np.sort(np.concatenate([y, y + 2]))
    z = y + 1
    for name in ("M", "D_zeta", "K_e", "K_g"):
        m = getattr(full, name)
        np.testing.assert_array_equal(m[np.ix_(y, y)], m[np.ix_(z, z)])
        assert not np.any(m[np.ix_(y, z)]), f"{name} couples the planes"
    np.testing.assert_array_equal(full.B_u0[y, 0], full.B_u0[z, 1])
    np.testing.assert_array_equal(full.C_y0[0, y], full.C_y0[1, z])
    # eq. 5: actuators on the lateral DOFs of the first and last node only
    assert set(np.flatnonzero(full.B_u0[:, 0])) == {0, 136}
    # eq. 7: disturbance moments on slope DOFs of nodes 2 and 34, opposite signs
    nz = np.flatnonzero(full.B_d0[:, 0])
    assert set(nz) == {4 + 2, 4 * 33 + 2} and full.B_d0[nz, 0].sum() == 0.0


def test_plant_channels_identical_and_decoupled():
    P = build_plant(ModelParams())
    n = P.order // 2
    for F in (337.0, 3000.0, 5000.0):
        A = P.A(F)
        np.testing.assert_array_equal(A[:n, :n], A[n:, n:])
        assert not np.any(A[:n, n:]) and not np.any(A[n:, :n])
    f = np.array([1.0, 100.0, 500.0])
    H = P.freqresp_u_to_y(2500.0, f)
    np.testing.assert_allclose(H[:, 0, 0], H[:, 1, 1], rtol=1e-8)  # same matrices; the joint solve differs at round-off
    assert np.all(np.abs(H[:, 0, 1]) == 0.0)


def test_plant_is_affine_in_the_load():
    p = ModelParams()
    P = build_plant(p)
    # Build the plant from scratch at each load's modal matrices: A(F) must equal A_e + F A_g
    # and the midpoint of two vertices must equal the vertex average.
    A_mid = 0.5 * (P.A(p.F_x_min) + P.A(p.F_x_max))
    np.testing.assert_allclose(P.A(0.5 * (p.F_x_min + p.F_x_max)), A_mid, rtol=0, atol=AFFINE_ABS_TOL)
    # Only the modal stiffness block depends on F_x (design_modes^2 entries per channel).
    assert np.count_nonzero(P.A_g) == 2 * p.design_modes ** 2
    assert P.order == 2 * (p.rf_order + 2 * p.design_modes + p.sg_order + p.pade_order)
    P2 = build_plant(ModelParams(design_model_fit=0, design_modes=2))
    assert np.count_nonzero(P2.A_g) == 8 and P2.order == P.order + 4


def test_plant_stability_changes_at_the_critical_load(paper):
    p, _, modal = paper
    P = build_plant(p, n_channels=1, modal=modal)
    assert np.linalg.eigvals(P.A(0.98 * modal.critical_load)).real.max() < 0
    assert np.linalg.eigvals(P.A(1.02 * modal.critical_load)).real.max() > 0


def test_plant_static_gain_equals_electrical_times_beam(paper):
    # DC gain of the chain = G_pa * G_sg * (beam static strain per actuator volt)
    p, fe, modal = paper
    P = build_plant(ModelParams(design_modes=1), n_channels=1, modal=modal)  # the paper's one-mode model
    F = 1000.0
    dc = freqresp(P.A(F), P.B_u, P.C_y, np.zeros((1, 1)), np.array([0.0]))[0, 0, 0].real
    beam = modal.C_y_m * modal.B_u_m / (modal.K_e_m - F * modal.K_g_m) + modal.D_u_b
    assert dc == pytest.approx(p.G_pa * p.G_sg * beam, rel=1e-9)


def test_two_design_modes_restore_the_fe_static_strain_and_add_the_third_resonance(paper):
    # design_modes = 2: at F_x = 0 the DC gain is the FE static strain (residual flexibility of the
    # modes above the third), and the third mode's resonance near 1 kHz appears in u -> y.
    p, fe, modal = paper
    p = p.replace(design_modes=2)
    P = build_plant(p, n_channels=1, modal=modal)
    dc = freqresp(P.A(0.0), P.B_u, P.C_y, np.zeros((1, 1)), np.array([0.0]))[0, 0, 0].real
    eps_fe = (fe.C_y0 @ np.linalg.solve(fe.K_e, fe.B_u0))[0, 0]
    assert dc == pytest.approx(p.G_pa * p.G_sg * eps_fe, rel=1e-9)
    f3 = np.abs(np.linalg.eigvals(P.A(337.0)[P.blocks["beam"], P.blocks["beam"]]).imag).max() / (2 * np.pi)
    assert 900.0 < f3 < 1100.0
    P1 = build_plant(ModelParams(design_modes=1), n_channels=1, modal=modal)
    f = np.array([50.0, f3])
    H2, H1 = (abs(X.freqresp_u_to_y(337.0, f)[:, 0, 0]) for X in (P, P1))
    assert H2[0] == pytest.approx(H1[0], rel=0.15)   # same low-frequency behaviour
    assert H2[1] > 10 * H1[1]                         # the resonance the one-mode model lacks


def test_static_correction_restores_the_fe_static_strain(paper):
    # At F_x = 0, modal + residual flexibility reproduces the FE static strain exactly (eq. 15/16).
    p, fe, modal = paper
    eps_fe = (fe.C_y0 @ np.linalg.solve(fe.K_e, fe.B_u0))[0, 0]
    eps_modal = modal.C_y_m * modal.B_u_m / modal.K_e_m + modal.D_u_b
    assert eps_modal == pytest.approx(eps_fe, rel=1e-9)
    eps_fe_d = (fe.C_y0 @ np.linalg.solve(fe.K_e, fe.B_d0))[0, 0]
    assert modal.C_y_m * modal.B_d_m / modal.K_e_m + modal.D_d_b == pytest.approx(eps_fe_d, rel=1e-9)


def test_q_is_the_midspan_deflection(paper):
    _, fe, modal = paper
    assert modal.phi[fe.dof_v(fe.sensor_node)] == 1.0
    assert fe.x_nodes[fe.sensor_node] == pytest.approx(200.0)


def test_clamped_clamped_euler_load():
    p = ModelParams(n_elements=64).replace(**PHYSICS, k_r_e=1e13)
    assert fe_critical_load(build_plane_fe(p)) == pytest.approx(_euler(p, 0.5), rel=EULER_REL_TOL)


def test_pinned_pinned_euler_load():
    p = ModelParams(n_elements=64).replace(**PHYSICS, k_r_e=0.0)
    assert fe_critical_load(build_plane_fe(p)) == pytest.approx(_euler(p, 1.0), rel=EULER_REL_TOL)


def test_mesh_convergence_of_the_critical_load():
    loads = [fe_critical_load(build_plane_fe(ModelParams(n_elements=n))) for n in (4, 8, 16, 32, 64)]
    diffs = np.abs(np.diff(loads))
    assert np.all(diffs[1:] < diffs[:-1]), f"not converging: {loads}"
    # cubic Hermite elements converge like h^4 for eigenvalues: each halving cuts the change ~16x
    assert diffs[-1] < diffs[-2] / 8
    assert abs(loads[-1] - loads[-2]) / loads[-1] < 1e-5


def test_first_resonance_fe_matches_modal_at_the_modal_load(paper):
    p, fe, modal = paper
    # 1.3e-9 apart in one run on a loaded machine (eigensolver rounding with threaded BLAS): 1e-8
    assert float(fe_first_resonance_hz(fe, p.F_x_m)[0]) == pytest.approx(float(modal.first_resonance_hz(p.F_x_m)),
                                                                         rel=1e-8)


def test_other_geometry_changes_results_as_it_should():
    base = ModelParams()
    # a twice as thick beam: EI x 16, so the critical load rises by roughly an order of magnitude
    thick = base.replace(r_b=2 * base.r_b)
    longer = base.replace(l_b=1.5 * base.l_b, F_x_m=1000.0)
    F0 = build_modal_model(base).critical_load
    assert build_modal_model(thick).critical_load > 5 * F0
    assert build_modal_model(longer).critical_load < F0 / 1.5
    # stiffer material: critical load and frequencies up
    stiffer = base.replace(E_b=2 * base.E_b)
    assert build_modal_model(stiffer).critical_load > 1.3 * F0
    # heavier: lower frequency at the same load
    heavy = base.replace(rho_b=2 * base.rho_b)
    assert float(build_modal_model(heavy).first_resonance_hz(337.0)) < 0.8 * float(
        build_modal_model(base).first_resonance_hz(337.0))


def test_other_geometry_from_a_toml_file_through_the_cli(tmp_path, capsys):
    path = tmp_path / "short.toml"
    path.write_text("l_b = 300.0\nn_elements = 24\n")
    assert beamctl(["model", "--params", str(path), "--json"]) == 0
    short = json.loads(capsys.readouterr().out)
    assert beamctl(["model", "--json"]) == 0
    default = json.loads(capsys.readouterr().out)
    assert short["critical_load_N"]["fe"] > 1.3 * default["critical_load_N"]["fe"]


def test_modal_load_above_buckling_is_a_parameter_error():
    with pytest.raises(ParameterError, match="'F_x_m'"):
        build_modal_model(ModelParams(F_x_m=4500.0))


def test_filters_have_the_documented_shape():
    p = ModelParams()
    rf = reconstruction_filter(p)
    sg = strain_amplifier_filter(p)
    assert rf.n == 6 and sg.n == 7
    f = np.array([0.0, p.rf_cutoff_hz, 4 * p.rf_cutoff_hz])
    H = np.abs(freqresp(rf.A, rf.B, rf.C, rf.D, 2 * np.pi * f)[:, 0, 0])
    assert H[0] == pytest.approx(1.0, rel=1e-9)
    # even-order elliptic: DC and the passband edge both sit at the ripple trough, the peaks rp above
    assert H[1] == pytest.approx(H[0], rel=1e-9)
    fp = np.linspace(0.0, p.rf_cutoff_hz, 4001)
    Hp = np.abs(freqresp(rf.A, rf.B, rf.C, rf.D, 2 * np.pi * fp)[:, 0, 0])
    assert 20 * np.log10(Hp.max()) == pytest.approx(p.rf_ripple_db, abs=1e-3)
    assert 20 * np.log10(H[2]) < -p.rf_attenuation_db + 1e-6
    Hs = np.abs(freqresp(sg.A, sg.B, sg.C, sg.D, 2 * np.pi * np.array([0.0, p.sg_cutoff_hz]))[:, 0, 0])
    assert Hs[0] == pytest.approx(1.0, rel=1e-9) and Hs[1] == pytest.approx(2**-0.5, rel=1e-9)


def test_pade_delay_phase():
    # [2/2] Pade of exp(-s tau): all-pass with phase close to -w tau at low frequency
    num, den = pade_coefficients(2, 0.3e-3)
    w = 2 * np.pi * 100.0
    h = np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
    assert abs(h) == pytest.approx(1.0, rel=1e-12)
    assert np.angle(h) == pytest.approx(-w * 0.3e-3, rel=1e-4)


def test_model_json_output(capsys):
    assert beamctl(["model", "--json", "--loads", "337,2500,3000"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["critical_load_N"]) == {"modal", "fe"}
    assert [r["load_N"] for r in out["first_resonance_hz"]] == [337.0, 2500.0, 3000.0]
    assert out["plant_order"] == 34  # 17 per channel: the paper's one-mode design model (design_modes = 1)
    assert all(isinstance(r["modal"], float) and isinstance(r["fe"], float) for r in out["first_resonance_hz"])


def test_model_plots(tmp_path, capsys):
    assert beamctl(["model", "--plot", str(tmp_path)]) == 0
    for name in ("fig5a_plant_bode.png", "fig5b_first_resonance.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_model_buckled_load_reported_not_crashing(capsys):
    assert beamctl(["model", "--json", "--loads", "4500"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["first_resonance_hz"][0]["modal"] is None and out["first_resonance_hz"][0]["fe"] is None


@pytest.mark.parametrize("loads", ["abc", "-5", ""])
def test_model_rejects_bad_loads(loads, capsys):
    with pytest.raises(SystemExit) as exc:
        beamctl(["model", "--loads", loads])
    assert exc.value.code == 2
    assert "loads" in capsys.readouterr().err


def test_design_model_fitted_to_the_fe_response_is_closer_to_it_than_the_projection(paper):
    from synthesis.model.modal import FIT_FREQUENCIES_HZ, fe_strain_response, fit_to_fe_response

    p, fe, modal = paper
    fitted, info = fit_to_fe_response(modal, fe, design_top_N=p.F_x_max)  # fitted up to the design range's top
    assert info["loads_N"][-1] == p.F_x_max
    assert info["rms_log_error"] < 0.8 * info["rms_log_error_projection"]  # measured: 0.144 against 0.198
    assert fitted.C_y_m == modal.C_y_m and fitted.M_m == modal.M_m  # q from strains (eq. 53) unchanged
    via_params = build_modal_model(p.replace(design_model_fit=1), fe)
    assert (via_params.K_e_m, via_params.K_g_m, via_params.B_u_m, via_params.D_u_b) == \
        (fitted.K_e_m, fitted.K_g_m, fitted.B_u_m, fitted.D_u_b)
    # near F_x,cr, at 100-150 Hz (where the bounded-rate designs lost stability), the fitted model's
    # actuator-to-strain gain is closer to the FE's than the projection's
    f = np.array([100.0, 120.0, 150.0])
    w = 2 * np.pi * f
    for F in (3500.0, 3700.0):
        fe_g = np.abs(fe_strain_response(fe, F, f, fe.B_u0[:, 0]))

        def model_gain(m):
            return np.abs(m.C_y_m * m.B_u_m / (m.K_e_m - F * m.K_g_m - w ** 2 * m.M_m + 1j * w * m.D_zeta_m) + m.D_u_b)

        err_fit = np.abs(np.log(model_gain(fitted) / fe_g)).max()
        err_proj = np.abs(np.log(model_gain(modal) / fe_g)).max()
        assert err_fit < err_proj, (F, err_fit, err_proj)
    assert len(FIT_FREQUENCIES_HZ) >= 5


@pytest.mark.parametrize("changes", [dict(l_b=600.0, F_x_m=1000.0), dict(r_b=5.0)], ids=["longer", "thicker"])
def test_fit_loads_follow_the_critical_load_of_another_geometry(changes):
    from synthesis.model.analysis import fe_critical_load
    from synthesis.model.modal import FIT_LOADS_N, fit_loads_N, fit_to_fe_response

    p = ModelParams(design_model_fit=0, **changes)
    fe = build_plane_fe(p)
    modal = build_modal_model(p, fe)
    F_cr = fe_critical_load(fe)
    fitted, info = fit_to_fe_response(modal, fe)
    # the top fit load stays at the paper beam's 0.966 F_x,cr, not on a buckled beam or far below buckling
    assert max(info["loads_N"]) == pytest.approx(0.9658 * F_cr, rel=1e-3)
    assert info["rms_log_error"] < info["rms_log_error_projection"]
    assert fitted.critical_load == pytest.approx(F_cr, rel=0.03)
    assert list(fit_loads_N(build_plane_fe(ModelParams()))) == list(FIT_LOADS_N)  # the paper beam: unchanged


def test_fitted_design_model_needs_one_design_mode():
    with pytest.raises(ParameterError, match="design_model_fit"):
        build_modal_model(ModelParams(design_model_fit=1, design_modes=2))
