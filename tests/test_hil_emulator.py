"""The emulator's integration against an independent reference (scipy DOP853), the truth model, profiles."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

sys.path.insert(0, str(Path(__file__).parent))
from _hil_helpers import reference_run  # noqa: E402

from hil.emulator import F_TABLE_STEP_N, Emulator, _discretise, plane_system
from hil.profiles import ProfileError, constant_profile, parse_profile, ramp_profile, step_profile, table_profile
from hil.truth import DEFAULT_PLANT_PARAMS, PlantConfig, PlantParams, build_truth_model, load_plant_config
from synthesis.params import ParameterError

#: exact path, load on a table node: only round-off (measured 1e-12)
TOL_EXACT_REL = 1e-9
#: exact path between table nodes: linear interpolation of the transition matrices (measured 4e-8 at 1 N
#: from a node of the 5 N grid)
TOL_INTERP_REL = 1e-7
#: fastest load change of the experiments (the step, ~57 kN/s): F_x frozen at each sample's midpoint
#: on the exact path, RK4 sub-steps on the voltage-limited path; measured 5e-5 (linear) and 2.3e-4
#: (limited) of the largest |y|. The sampled y carries 1 mV of noise, ~1e-3 of this range.
TOL_STEP_REL = 5e-4
#: RK4 path alone at constant load: (|lambda| h)^5 / 120 per sub-step (hil.truth.RK4_OMEGA_H_MAX); measured 1e-5
TOL_RK4_REL = 5e-5
#: samples of the reference comparisons: 30 ms, several first-mode periods, seconds of solve_ivp
N_REF = 150


def _u(amp: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.repeat(rng.uniform(-amp, amp, (N_REF // 5, 2)), 5, axis=0)


def _rel(a: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(a - ref)) / np.max(np.abs(ref)))


@pytest.mark.parametrize("F, tol", [(1000.0, TOL_EXACT_REL), (1001.0, TOL_INTERP_REL)])
def test_exact_path_matches_reference_at_constant_load(F, tol):
    emu = Emulator(profile=constant_profile(F), noise=False)
    u = _u(0.5)
    y_ref, q_ref = reference_run(emu, u)
    y, q, _ = emu.simulate(u)
    assert _rel(y, y_ref) <= tol and _rel(q, q_ref) <= tol
    y4, q4, _ = emu.simulate(u, force_rk4=True)
    assert _rel(y4, y_ref) <= TOL_RK4_REL and _rel(q4, q_ref) <= TOL_RK4_REL


@pytest.mark.parametrize("amp", [0.5, 4.0])  # 4 V of real-time output: the +-75 V stack limit is hit
def test_matches_reference_during_the_step_load(amp):
    emu = Emulator(profile=step_profile(t_step_s=0.01, t_peak_s=0.04, t_settled_s=1.24), noise=False)
    u = _u(amp)
    y_ref, q_ref = reference_run(emu, u)
    y, q, F = emu.simulate(u)
    assert _rel(y, y_ref) <= TOL_STEP_REL and _rel(q, q_ref) <= TOL_STEP_REL
    assert F.max() - F.min() > 500.0  # the load really moved during the comparison
    if amp > 2.5:
        Vp = emu.model.params.G_pa * amp
        assert Vp > emu.model.plant.V_p_limit_V  # the limit was active


def test_table_interpolation_against_expm_at_mid_grid():
    m = build_truth_model()
    F = np.array([2500.0, 2500.0 + F_TABLE_STEP_N, 2500.0 + F_TABLE_STEP_N / 2])
    Phi = _discretise(m, F, 2e-4)[0]
    lin = 0.5 * (Phi[0] + Phi[1])
    assert np.max(np.abs(lin - Phi[2])) <= 1e-7 * np.max(np.abs(Phi[2]))
    A = plane_system(m, float(F[2]))[0]
    assert np.allclose(scipy.linalg.expm(A * 2e-4), Phi[2], rtol=1e-10, atol=1e-10 * np.abs(Phi[2]).max())


def test_initial_state_is_static_and_unforced_run_stays():
    emu = Emulator(profile=constant_profile(1500.0), noise=False)
    y, q, _ = emu.simulate(np.zeros((500, 2)))
    assert np.max(np.abs(y - y[0])) <= 1e-9 * np.max(np.abs(y[0]))
    # direction of the imperfection
    assert math.degrees(math.atan2(q[0, 1], q[0, 0])) == pytest.approx(16.0, abs=1e-6)


def test_truth_model_fidelity_and_limits():
    m = build_truth_model()
    assert m.n_modes >= 2 and m.omega_m[0] / (2 * np.pi) == pytest.approx(116.8, abs=0.5)  # FE at 2500 N
    full = build_truth_model(PlantConfig(plant=PlantParams(n_modes=m.n_coupled)))
    assert full.is_full and full.residual.n == 70 - m.n_coupled and full.substeps() > m.substeps()
    # the static response of the other modes makes the buckling load that of the FE (condensation is
    # exact at DC): K(F) of the dynamic modes is singular at F_x,cr, for any dynamic basis
    F_cr = m.fe_critical_load_N
    for cfg in (m, full, build_truth_model(PlantConfig(plant=PlantParams(n_modes=2)))):
        lam0 = np.min(np.abs(np.linalg.eigvals(cfg.beam_at(0.0).K[0])))
        assert np.min(np.abs(np.linalg.eigvals(cfg.beam_at(F_cr).K[0]))) <= 1e-7 * lam0
    with pytest.raises(ParameterError, match=r"plant.n_modes.*\[2, 36\].*got 71"):
        build_truth_model(PlantConfig(plant=PlantParams(n_modes=71)))
    with pytest.raises(ParameterError, match=r"plant.n_modes.*got 1"):
        PlantParams(n_modes=1)


def test_shipped_plant_file_equals_defaults():
    assert load_plant_config(DEFAULT_PLANT_PARAMS).to_dict() == PlantConfig().to_dict()


@pytest.mark.parametrize("text, match", [
    ("[plant]\nbogus = 1\n", r"unknown parameter.*'plant.bogus'"),
    ("[plant]\nV_p_limit_V = -1\n", r"'plant.V_p_limit_V'.*\(0.0, inf\) V, got -1"),
    ("[plant]\nn_modes = 1\n", r"'plant.n_modes'.*got 1"),
    ("[plant]\nn_modes = -1\n", r"'plant.n_modes'.*got -1"),
    ("[other]\nx = 1\n", r"unknown table.*'other'"),
    ("l_b = -3\n", r"'l_b'.*got -3"),
    ("not toml = = 1\n", r"not valid TOML"),
])
def test_bad_plant_parameters_are_rejected(tmp_path, text, match):
    p = tmp_path / "plant.toml"
    p.write_text(text)
    with pytest.raises(ParameterError, match=match):
        load_plant_config(p)


def test_missing_plant_file():
    with pytest.raises(ParameterError, match="cannot read plant parameter file"):
        load_plant_config("/nonexistent/plant.toml")


def test_profiles():
    s = step_profile()
    t = np.linspace(0, 2.5, 25001)
    F = s.evaluate(t)
    assert F[t <= 0.27].max() == 1500.0 and t[F.argmax()] == pytest.approx(0.30, abs=1e-3)
    assert 2500.0 < F.max() < 2600.0
    assert np.all(np.abs(F[t >= 1.5] - 2050.0) <= 0.02 * 550.0 + 1e-9)
    r = ramp_profile()
    assert r.evaluate(0.0) == 337.0 and r.evaluate(10.0) == 537.0 and r.evaluate(1e4) == 5000.0
    assert parse_profile(None).evaluate(3.0) == 337.0
    assert parse_profile("ramp:400:10:600").duration_s == 20.0


def test_compiled_profile_equals_numpy(tmp_path):
    from hil._kernel import eval_profile

    csv = tmp_path / "p.csv"
    csv.write_text("t_s,F_x_N\n0,337\n1,1000\n2.5,1200\n")
    for prof in (step_profile(), ramp_profile(), constant_profile(700.0), table_profile(csv)):
        code, par, tt, tF = prof.as_arrays()
        for t in (0.0, 0.1, 0.27, 0.3, 0.77, 1.0, 2.0, 3.0):
            assert eval_profile(code, par, tt, tF, t) == pytest.approx(float(prof.evaluate(t)), rel=1e-14)


@pytest.mark.parametrize("text, match", [
    ("", r"at least 2 rows"),
    ("0,337\n", r"at least 2 rows"),
    ("0,337\n1,2,3\n", r"line 2: expected 2 columns"),
    ("0,337\n1,abc\n", r"line 2: expected two numbers"),
    ("0,337\n0,400\n", r"line 2: expected t > 0.0 s"),
    ("0,337\n1,nan\n", r"line 2: expected finite"),
    ("0,337\n1,-5\n", r"line 2: expected F_x in \[0"),
    ("-1,337\n1,400\n", r"line 1: expected t >= 0"),
])
def test_bad_profile_files_are_rejected(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ProfileError, match=match):
        table_profile(p)


def test_bad_profile_specs():
    with pytest.raises(ProfileError, match="expected constant"):
        parse_profile("sine")
    with pytest.raises(ProfileError, match=r"ramp\[:F0_N"):
        parse_profile("ramp:1:2:3:4")
    with pytest.raises(ProfileError, match="cannot read"):
        parse_profile("/nonexistent/profile.csv")


def test_truth_frequency_response_is_the_fe_static_strain_at_dc_and_has_the_third_resonance():
    from synthesis.model.fe import build_plane_fe

    m = build_truth_model()
    p = m.params
    fe = build_plane_fe(p)
    eps_fe = (fe.C_y0 @ np.linalg.solve(fe.K_e, fe.B_u0))[0, 0]  # modes + residual flexibility = FE at F_x = 0
    H = m.frequency_response_u_to_y(0.0, np.array([0.0]))[0]
    assert H.real == pytest.approx(p.G_pa * p.G_sg * eps_fe, rel=1e-9) and abs(H.imag) < 1e-12
    f = np.arange(700.0, 1200.0, 1.0)
    for F, f3 in ((337.0, 1019.0), (5000.0, 818.0)):  # the FE's third mode at these loads (docs/model.md)
        peak = f[np.argmax(np.abs(m.frequency_response_u_to_y(F, f)))]
        assert peak == pytest.approx(f3, abs=15.0)


def test_linear_check_reduces_to_the_plant_without_a_controller():
    from hil._linear import closed_loop_radius
    from hil.experiments import passive_artifact

    m = build_truth_model()
    below, above = closed_loop_radius(m, passive_artifact(), [337.0, 3950.0])
    # the zero controller leaves the sampled plant: stable below the critical load, one real mode > 1 above
    assert below["radius"] < 1.0 and below["frequency_hz"] == pytest.approx(188.0, abs=2.0)  # first mode at 337 N
    assert above["radius"] > 1.0 and above["frequency_hz"] == 0.0
