"""Polytopic H-inf synthesis, discretisation, export and verification (issue 3).

Invariants, not realisations: solver statuses, LMI residuals, gamma bounds, closed-loop
stability, independently computed norms. Controller matrices are never compared entry
by entry (they are not unique).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
from pathlib import Path

import control
import numpy as np
import pytest

import synthesis.gainsched
from hil.cli import main as beamctl
from rt_core.artifact import schedule_through, FORMAT_VERSION, ControllerArtifact
from synthesis.discretize import tustin
from synthesis.export import DEFAULT_ARTIFACT, QUADRATIC_ARTIFACT, build_artifact
from synthesis.gainsched import (SynthesisError, SynthesisOptions, _closed_loop_lyapunov, bisect_gamma, design_coordinates,
                                 lyapunov_factors, synthesize)
from synthesis.genplant import build_generalized_plant
from synthesis.lmi import (SolverChoice, brl_residual, closed_loop, reconstruct_vertex, rs_balancing, rs_residual,
                           solve_rs)
from synthesis.model.lti import freqresp
from synthesis.params import DesignParams, ModelParams, ParameterError, WeightParams, load_params
from synthesis.verify import hinf_norm, lti_vertex_gammas, params_differing, verify_artifact
from synthesis.weights import W_r, weight_eq46

# The issue: the LMI gamma at a single vertex equals hinfsyn's within 1 %; the one-channel
# and 2x2 formulations agree within 1 %.
GAMMA_REL_TOL = 0.01
# Bisection resolution used in the comparisons: well inside GAMMA_REL_TOL.
FINE_RTOL = 0.002
# Tustin with exact arithmetic reproduces K_c(j c tan(w Ts/2)); only round-off remains.
TUSTIN_REL_TOL = 1e-9
# The paper's formulation (arbitrary load rate: one Lyapunov matrix, one affine controller) on the
# paper's projection: what rt_core/data/controller_quadratic.npz is. The default synthesis is
# bounded-rate (1e5 N/s, 7 loads) on the FE-fitted design model and takes ~3 min, so the tests
# of the LMI machinery use this one (~25 s) and the bounded-rate path is tested on a coarse grid.
QUADRATIC = SynthesisOptions(load_rate_N_per_s=None)
#: |L| at 1e-3 Hz and the step's loads, 1500 and 2050 N (issue 14's target for |L(0)|, which is infinite
#: with the integrator; the paper's weights gave 11-15)
DC_LOOP_GAIN_MIN = 100.0
PAPER_QUADRATIC_TOML = Path(__file__).resolve().parent.parent / "examples" / "paper_quadratic.toml"
#: the long numerical studies (each 0.5-2.5 min on the shared 2-core machine) run with BEAMCTL_FULL_TESTS=1,
#: so that the suite stays under 10 minutes; the shipped artifacts' certificates, the LMI machinery on
#: the quadratic path and the bounded-rate LMIs (feasibility, infeasible budgets) stay in every run
FULL = pytest.mark.skipif(os.environ.get("BEAMCTL_FULL_TESTS") != "1",
                          reason="a long numerical study (0.5-2.5 min); set BEAMCTL_FULL_TESTS=1")

#: a shipped artifact's gamma against a fresh synthesis on the same parameters: solver versions move
#: bisection decisions near their tolerance (1.1 % measured between solver releases, see below)
GAMMA_REPRO_RTOL = 0.02


@pytest.fixture(scope="module")
def design() -> DesignParams:
    return DesignParams()


@pytest.fixture(scope="module")
def paper_design() -> DesignParams:
    """The paper's problem exactly: one-mode design model, vertices 337 and 5000 N, the weights of
    Table 1 without our roll-off weight. The LMI machinery tests compare against hinfsyn on it."""
    return DesignParams(model=ModelParams(design_modes=1, design_model_fit=0, F_x_max=5000.0),
                        weights=WeightParams(W_d=2.2, W_y_fc_hz=400.0, W_r_p=0, W_y_a=1e-3, I_fc_hz=0.0))


@pytest.fixture(scope="module")
def quadratic_design() -> DesignParams:
    """What rt_core/data/controller_quadratic.npz was synthesised from (examples/paper_quadratic.toml)."""
    return load_params(PAPER_QUADRATIC_TOML)


def _cli_synthesize_argv(out: Path) -> list[str]:
    """`beamctl synthesize` of the quadratic artifact: what rt_core/data/controller_quadratic.npz came from."""
    return ["synthesize", "--params", str(PAPER_QUADRATIC_TOML), "--load-rate", "arbitrary", "--out", str(out), "--json"]


@pytest.fixture(scope="module")
def cli_synthesis(tmp_path_factory):
    """`beamctl synthesize` on examples/paper_quadratic.toml, arbitrary load rate, once for the module (~25 s):
    its exit status, its stdout, its artifact, and each ``synthesize(...)`` call it made with its result.

    The command's synthesis is synthesize(quadratic_design, options=QUADRATIC) (checked in ``result``), so
    the LMI tests use its result instead of running the same synthesis a second time. The calls are seen
    through a pass-through wrapper: the real synthesize runs with the command's own arguments."""
    real, calls = synthesis.gainsched.synthesize, []

    def recorded(design, **kwargs):
        res = real(design, **kwargs)
        calls.append({"design": design, "kwargs": kwargs, "result": res})
        return res

    out = tmp_path_factory.mktemp("cli_synthesize") / "k.npz"
    stdout = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(stdout):
        mp.setattr(synthesis.gainsched, "synthesize", recorded)
        rc = beamctl(_cli_synthesize_argv(out))
    return {"rc": rc, "stdout": stdout.getvalue(), "out": out, "calls": calls}


@pytest.fixture(scope="module")
def result(cli_synthesis, quadratic_design):
    """synthesize(quadratic_design, options=QUADRATIC): the one the CLI ran (the same call, asserted)."""
    assert cli_synthesis["rc"] == 0 and len(cli_synthesis["calls"]) == 1, cli_synthesis
    call = cli_synthesis["calls"][0]
    assert call["design"] == quadratic_design
    assert call["kwargs"]["options"] == QUADRATIC and call["kwargs"].get("n_channels", 1) == 1, call["kwargs"]
    return call["result"]


def _hinfsyn_gamma(v) -> float:
    P = control.ss(v.A, np.hstack([v.B1, v.B2]), np.vstack([v.C1, v.C2]),
                   np.block([[v.D11, v.D12], [v.D21, np.zeros((v.C2.shape[0], v.B2.shape[1]))]]))
    return float(control.hinfsyn(P, v.C2.shape[0], v.B2.shape[1])[2])


def test_weights_have_the_documented_gains():
    w = WeightParams()
    for a, b, p in ((w.W_n_a, w.W_n_b, w.W_n_p), (w.W_y_a, w.W_y_b, w.W_y_p)):
        W = weight_eq46(a, b, p, 2 * np.pi * 400)
        H = np.abs(freqresp(W.A, W.B, W.C, W.D, np.array([0.0, 1e9]))[:, 0, 0])
        assert H[0] == pytest.approx(1 / a, rel=1e-9)
        assert H[1] == pytest.approx(1 / b, rel=1e-6)


def test_roll_off_weight_rises_through_the_third_mode_band_and_can_be_switched_off(design):
    w = WeightParams()
    W = W_r(w)
    f = np.array([0.0, 50.0, 150.0, 500.0, 800.0, 1e9])
    H = np.abs(freqresp(W.A, W.B, W.C, W.D, 2 * np.pi * f)[:, 0, 0])
    assert H[0] == pytest.approx(1 / w.W_r_a, rel=1e-9) and H[-1] == pytest.approx(1 / w.W_r_b, rel=1e-6)
    # the documented shape (b = 1/60): 0.42 at 50 Hz, 3.5 at 150 Hz, 25 at 500 Hz, 38 at 800 Hz
    assert H[1] < 0.5 and 2.0 < H[2] < 5.0 and H[3] > 20.0 and H[4] > 30.0
    # z = [W_y y_t; W_u u; W_r u] per channel; W_r_p = 0 gives the paper's z = [W_y y_t; W_u u]
    gp = build_generalized_plant(design, 2)
    off = build_generalized_plant(DesignParams(model=design.model, weights=WeightParams(W_r_p=0)), 2)
    assert gp.C1.shape[0] == 6 and off.C1.shape[0] == 4 and gp.order == off.order + 2 * W.n
    # the W_r rows see only u: r_t,y = W_r u_y, r_t,z = W_r u_z
    np.testing.assert_array_equal(gp.D12[4:], np.diag([W.D[0, 0]] * 2))
    with pytest.raises(ParameterError, match="W_r_b < W_r_a"):
        WeightParams(W_r_a=0.1, W_r_b=1.0)


#: plant variants the default must be stable against at every load of its range (the design range earned):
#: the third mode's damping halved, the delay from 1.0 to 2.5 samples (the robustness campaign's span)
TRUTH_VARIANTS = {"nominal": {}, "zeta_3 halved": {"zeta_3": 3.1e-3}, "delay 1.0": {"delay_samples": 1.0},
                  "delay 2.0": {"delay_samples": 2.0}, "delay 2.5": {"delay_samples": 2.5}}


@pytest.mark.parametrize("variant", list(TRUTH_VARIANTS))
def test_the_default_is_stable_against_the_converged_truth_over_its_whole_range(variant):
    # 200 loads of the artifact's range, the 5 kHz loop with the emulator's delay (the runtime clamps F_x)
    from threadpoolctl import threadpool_limits

    from hil._linear import closed_loop_radius
    from hil.truth import PlantConfig, build_truth_model

    art = ControllerArtifact.load(DEFAULT_ARTIFACT)
    with threadpool_limits(1):
        m = build_truth_model(PlantConfig.from_dict(TRUTH_VARIANTS[variant]))
        radii = closed_loop_radius(m, art, list(np.linspace(art.F_x_min, art.F_x_max, 200)))
    worst = max(radii, key=lambda r: r["radius"])
    assert worst["radius"] < 1.0, worst


def test_the_quadratic_controller_is_stable_against_the_converged_truth_over_its_whole_range():
    from threadpoolctl import threadpool_limits

    from hil._linear import closed_loop_radius
    from hil.truth import build_truth_model

    art = ControllerArtifact.load(QUADRATIC_ARTIFACT)
    with threadpool_limits(1):
        radii = closed_loop_radius(build_truth_model(), art, list(np.linspace(art.F_x_min, art.F_x_max, 200)))
    worst = max(radii, key=lambda r: r["radius"])
    assert worst["radius"] < 1.0, worst


def test_verify_names_parameters_that_differ_from_the_artifacts(quadratic_design):
    shipped = ControllerArtifact.load(DEFAULT_ARTIFACT)
    assert params_differing(shipped, DesignParams()) == []  # shipped = what the defaults synthesise
    older = DesignParams(model=ModelParams(F_x_max=5000.0), weights=WeightParams(W_r_p=0))
    assert params_differing(shipped, older) == ["F_x_max", "weights.W_r_p"]
    quadratic = ControllerArtifact.load(QUADRATIC_ARTIFACT)
    assert params_differing(quadratic, quadratic_design) == []
    assert params_differing(quadratic, DesignParams()) == ["weights.I_fc_hz", "weights.W_d", "weights.W_r_b", "weights.W_y_a"]
    # an artifact older than a parameter key counts with the value the code had before the key
    # (design_model_fit arrived as 0, the paper's projection), else with the key's default
    params = {k: v for k, v in quadratic.meta["params"].items() if k != "design_model_fit"}
    fields = {k: getattr(quadratic, k) for k in quadratic.__dataclass_fields__ if k != "sha256"}
    predating = ControllerArtifact(**{**fields, "meta": {**quadratic.meta, "params": params}})
    # the shipped quadratic is on the FE-fitted model (1): without the key it reads as the projection (0)
    assert params_differing(predating, quadratic_design) == ["design_model_fit"]
    assert params_differing(predating, DesignParams()) == ["design_model_fit", "weights.I_fc_hz", "weights.W_d", "weights.W_r_b", "weights.W_y_a"]
    # an artifact that records no parameters at all predates design_model_fit too
    bare = ControllerArtifact(**{**fields, "meta": {k: v for k, v in quadratic.meta.items() if k != "params"}})
    assert params_differing(bare, DesignParams()) == ["design_model_fit", "weights.I_fc_hz", "weights.W_d", "weights.W_r_b", "weights.W_y_a"]
    assert params_differing(bare, quadratic_design) == ["design_model_fit"]


def test_a_bounded_load_rate_admits_a_gamma_the_arbitrary_rate_problem_does_not(design):
    # What the paper's arbitrary-rate (quadratic) guarantee costs on the default design problem:
    # with S(F_x) affine and |dF_x/dt| <= 1e5 N/s (the step's 55 000 N/s peak rate, with margin),
    # gamma = 6 is feasible on a 7-point grid (the default's bisection ends at 4.83), while the quadratic
    # problem is not (its bisection ends near 12-15).
    from synthesis.lmi import solve_rs_rate_bounded

    opts = SynthesisOptions()
    gp = build_generalized_plant(design, 1)
    verts, _ = design_coordinates(gp, opts)
    rate = 1e5 / (opts.omega_0 * (gp.F_x_max - gp.F_x_min))  # d lambda / d(scaled time)
    sol = solve_rs_rate_bounded(verts, 6.0, rate=rate)
    assert sol.feasible and sol.status == "optimal" and sol.residual < -1e-6
    assert not solve_rs(verts, 6.0).feasible
    with pytest.raises(ValueError, match="rate"):
        solve_rs_rate_bounded(verts, 6.0, rate=-1.0)


def test_joint_spectral_reconstruction_is_certified_and_no_larger_than_a_feasible_one(design):
    # On 2 loads any pair of per-load controllers is SGC-affine in lam, so the per-load reconstruction
    # (the LPV API's) is a feasible point of the joint problem: the joint minimum of the largest
    # ||A_K(lam_i)||_2 (the dense solver) is at most its largest one (measured 26.883 against 26.908)
    from synthesis.lmi import _as_gridded, reconstruct_rate_bounded, solve_rs_rate_bounded
    from synthesis.lpv.lmis import reconstruct

    opts = SynthesisOptions()
    gp = build_generalized_plant(design, 1)
    verts, _ = design_coordinates(gp, opts)
    rate = 1e5 / (opts.omega_0 * (gp.F_x_max - gp.F_x_min))
    gamma = 8.0
    sol = solve_rs_rate_bounded(verts, gamma, rate=rate, grid=2, alpha=1.2, beta_max=1e4)
    assert sol.feasible
    M, _ = lyapunov_factors(sol.S0 + 0.5 * sol.S1, sol.R)
    k = reconstruct_rate_bounded(verts, sol.R, sol.S0, sol.S1, M, gamma, rate=rate, grid=2)
    assert max(k.residuals) < 0 and k.A.shape[0] == 2
    parts, bR, bS, rates, _ = _as_gridded(verts, np.array([0.0, 1.0]), rate)
    per_load = reconstruct(parts, bR, bS, rates, gamma, (sol.R,), (sol.S0, sol.S1), M)
    joint_max = max(np.linalg.norm(A, 2) for A in k.A)
    assert joint_max <= max(np.linalg.norm(A, 2) for A in per_load.A) * (1 + 1e-3)
    for i in range(2):  # the frozen closed loops at the grid loads (design coordinates) are stable
        assert np.linalg.eigvals(closed_loop(parts[i], k.A[i], k.B[i], k.C[i], k.D[i])[0]).real.max() < 0
    with pytest.raises(ValueError, match="objective"):
        reconstruct_rate_bounded(verts, sol.R, sol.S0, sol.S1, M, gamma, rate=rate, grid=2, objective="nuclear")


def test_reconstruction_is_certified_when_the_lyapunov_variables_do_not_commute(design):
    # In synthesize's coordinates X and Y are diagonal; here a non-orthogonal change of
    # coordinates makes them non-commuting, where the order of the factorisation N M' = I - X Y
    # decides whether the rebuilt closed loop is the certified one (M N' = I - X Y: unstable).
    gp = build_generalized_plant(design, 1)
    v = design_coordinates(gp, SynthesisOptions())[0][0]
    # any level shown feasible will do (the bracket to 50 %: 5 solves instead of 8 to 5 %), with margin
    _, hi, _, _ = bisect_gamma([v], SynthesisOptions(gamma_start=0.5, gamma_rtol=0.5))
    gamma = 1.5 * hi
    sol = solve_rs([v], gamma, alpha=1.2, beta_max=1e4)
    T, _ = rs_balancing(sol.R, sol.S)
    T = T @ (np.eye(v.n) + 0.3 * np.random.default_rng(0).standard_normal((v.n, v.n)) / math.sqrt(v.n))
    Ti = np.linalg.inv(T)
    v, X, Y = v.transformed(T), T.T @ sol.S @ T, Ti @ sol.R @ Ti.T
    assert np.linalg.norm(X @ Y - Y @ X) > 0.1 * np.linalg.norm(X @ Y)
    M, N = lyapunov_factors(X, Y)
    np.testing.assert_allclose(N @ M.T, np.eye(v.n) - X @ Y, atol=1e-9 * np.linalg.norm(X @ Y))
    k = reconstruct_vertex(v, X, Y, M, N, gamma)
    loop = closed_loop(v, k.A, k.B, k.C, k.D)
    assert np.linalg.eigvals(loop[0]).real.max() < 0
    assert brl_residual([loop], _closed_loop_lyapunov(X, Y, M, N), gamma) < 0


def test_generalized_plant_is_affine_with_constant_input_output_matrices(design):
    gp = build_generalized_plant(design, 2)
    v0, v1 = gp.vertices()
    for name in ("B1", "B2", "C1", "C2", "D11", "D12", "D21"):
        np.testing.assert_array_equal(getattr(v0, name), getattr(v1, name))
    mid = gp.at(0.5 * (gp.F_x_min + gp.F_x_max))
    np.testing.assert_allclose(mid.A, 0.5 * (v0.A + v1.A), rtol=0, atol=1e-9)
    # D12 and D21 full rank: the regular H-inf problem
    assert np.linalg.matrix_rank(v0.D12) == 2 and np.linalg.matrix_rank(v0.D21) == 2


@FULL
def test_single_vertex_lmi_gamma_equals_hinfsyn(paper_design):
    gp = build_generalized_plant(paper_design, 1)
    verts, _ = design_coordinates(gp, SynthesisOptions())
    for v in verts:
        lo, hi, best, _ = bisect_gamma([v], SynthesisOptions(gamma_rtol=FINE_RTOL, gamma_start=0.5))
        ref = _hinfsyn_gamma(v)
        assert hi == pytest.approx(ref, rel=GAMMA_REL_TOL), (lo, hi, ref)
        assert rs_residual([v], hi, best.R, best.S) < 0


def test_polytopic_gamma_is_never_below_the_vertex_gammas(quadratic_design, result):
    gp = build_generalized_plant(quadratic_design, 1)
    # hinfsyn in verify's balanced, scaled coordinates (the same gammas: state transformations, time and
    # measurement scaling leave them unchanged): 7.7 s against ~150 s in the design coordinates (slycot's
    # gamma iteration on the worse-conditioned realisation), and cached for the verify tests (the arguments
    # as verify_artifact passes them: functools.lru_cache keys on the argument list, omega_0 included)
    vertex_gammas = list(lti_vertex_gammas(quadratic_design, gp.F_x_min, gp.F_x_max, SynthesisOptions().omega_0))
    assert result.gamma_infeasible >= max(vertex_gammas) * (1 - GAMMA_REL_TOL) or \
        result.gamma_bisection >= max(vertex_gammas)
    assert result.gamma_bisection >= max(vertex_gammas)
    assert result.gamma >= result.gamma_bisection


def test_synthesis_result_invariants(result):
    assert result.status in ("optimal", "verified_inaccurate")
    assert all(k.residual < 0 for k in result.controllers)      # vertex BRLs hold a posteriori
    # the design level: the back-off asked for, or the 1.5 fallback when its controller LMI failed
    assert result.backoff_used in (result.options.backoff, 1.5)
    assert result.gamma == pytest.approx(result.backoff_used * result.gamma_bisection)
    assert result.order == result.design_order
    assert result.sigma_RS[0] >= result.options.alpha * (1 - 1e-6)  # R S >= alpha^2 enforced
    assert np.isfinite(result.cond_I_minus_XY) and result.cond_I_minus_XY < 1e10


def test_frozen_loops_on_the_unreduced_plant_are_stable_and_within_gamma(quadratic_design, result):
    gp = build_generalized_plant(quadratic_design, 1)
    aff = result.affine()
    for F in np.linspace(gp.F_x_min, gp.F_x_max, 9):
        K = [aff[f"{n}_e"] + F * aff[f"{n}_g"] for n in "ABCD"]
        A, B, C, D = closed_loop(gp.at(F), *K)
        assert np.linalg.eigvals(A).real.max() < 0
        assert hinf_norm(A, B, C, D) <= result.gamma


def test_hinf_norm_agrees_with_a_frequency_sweep(quadratic_design, result):
    # the norm routine against a dense sweep: the sweep can only be lower (it samples)
    gp = build_generalized_plant(quadratic_design, 1)
    aff = result.affine()
    F = 3000.0
    K = [aff[f"{n}_e"] + F * aff[f"{n}_g"] for n in "ABCD"]
    A, B, C, D = closed_loop(gp.at(F), *K)
    f = np.geomspace(0.01, 1e5, 4000)
    sweep = np.linalg.norm(freqresp(A, B, C, D, 2 * np.pi * f), ord=2, axis=(1, 2)).max()
    norm = hinf_norm(A, B, C, D)
    assert sweep <= norm * (1 + 1e-6)
    assert sweep >= 0.95 * norm


@FULL
def test_one_channel_matches_the_full_two_by_two_problem(paper_design):
    design = paper_design
    # The 2x2 problem is block diagonal, so it is feasible exactly where the one-channel
    # problem is. Near the optimum the solver's "not feasible" is unreliable (failures), so
    # compare the smallest *feasible* levels found: bisect the one-channel problem finely,
    # then bisect the 2x2 problem a few steps below it and re-test every 2x2-feasible level
    # on one channel. Both smallest feasible levels must agree within 1 %.
    opts = SynthesisOptions(gamma_rtol=FINE_RTOL)
    v1 = design_coordinates(build_generalized_plant(design, 1), opts)[0]
    v2 = design_coordinates(build_generalized_plant(design, 2), opts)[0]
    _, hi1, _, _ = bisect_gamma(v1, opts)
    lo, hi = 0.95 * hi1, hi1 * (1 + GAMMA_REL_TOL / 2)
    assert solve_rs(v2, hi, beta_max=opts.beta_max).feasible
    g2 = hi
    for _ in range(3):
        mid = math.sqrt(lo * hi)
        if solve_rs(v2, mid, beta_max=opts.beta_max).feasible:
            hi = g2 = mid
            if solve_rs(v1, mid, beta_max=opts.beta_max).feasible:
                hi1 = min(hi1, mid)
        else:
            lo = mid
    assert g2 == pytest.approx(hi1, rel=GAMMA_REL_TOL), (hi1, g2)


def test_tustin_reproduces_the_continuous_response_at_the_warped_frequency():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(5, 5)) - 6 * np.eye(5)
    B, C, D = rng.normal(size=(5, 2)), rng.normal(size=(2, 5)), rng.normal(size=(2, 2))
    Ts = 2e-4
    for pw in (None, 150.0):
        Ad, Bd, Cd, Dd = tustin(A, B, C, D, Ts, pw)
        c = 2 / Ts if pw is None else 2 * np.pi * pw / np.tan(np.pi * pw * Ts)
        for f in (10.0, 300.0, 2000.0):
            z = np.exp(2j * np.pi * f * Ts)
            Hd = Cd @ np.linalg.solve(z * np.eye(5) - Ad, Bd) + Dd
            Hc = freqresp(A, B, C, D, np.array([c * np.tan(np.pi * f * Ts)]))[0]
            np.testing.assert_allclose(Hd, Hc, rtol=TUSTIN_REL_TOL, atol=1e-12)


def test_artifact_round_trip_and_metadata(tmp_path, quadratic_design, result):
    art, disc = build_artifact(result, quadratic_design)
    path = art.save(tmp_path / "k.npz")
    back = ControllerArtifact.load(path)
    assert back == art or all(np.array_equal(getattr(back, k), getattr(art, k)) for k in ("A_e", "Ad_g", "Lw_e"))
    assert back.n_states == 2 * result.order and back.n_y == 2 and back.n_u == 2
    assert back.Ts == pytest.approx(1 / 5000)
    assert back.meta["u_limit_V"] == pytest.approx(75.0 / 30.0)
    assert back.meta["format_version"] == FORMAT_VERSION and back.meta["solver"] == "clarabel"
    # discrete matrices interpolate affinely through the Tustin vertices
    for F in (back.F_x_min, back.F_x_max):
        Ad, Bd, Cd, Dd = back.discrete_at(F)
        ref = tustin(*back.continuous_at(F), back.Ts)
        np.testing.assert_allclose(Ad, ref[0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(Dd, ref[3], rtol=1e-9, atol=1e-12)


def test_shipped_quadratic_artifact_is_reproduced_by_synthesize(result):
    shipped = ControllerArtifact.load(QUADRATIC_ARTIFACT)
    # same parameters, same algorithm: the same gamma up to the solver's version. A bisection decision
    # near its tolerance can flip with the solver's accuracy: with cvxpy 1.9.4 / Clarabel 0.11.1 the
    # shipped 16.78 comes out as 16.96 (1.1 %), identically on the commit that shipped it
    assert shipped.gamma == pytest.approx(result.gamma, rel=GAMMA_REPRO_RTOL)
    assert shipped.n_states == 2 * result.order and shipped.n_segments == 1


def test_shipped_default_artifact_records_the_default_synthesis():
    # what `beamctl synthesize` on the defaults writes: bounded rate 1e5 N/s, 7 loads = 6 segments,
    # the FE-fitted design model; its full reproduction takes ~3 min (the test below, not in CI)
    from synthesis.params import DEFAULT_LOAD_RATE_N_PER_S

    shipped = ControllerArtifact.load(DEFAULT_ARTIFACT)
    assert shipped.meta["synthesis"]["options"]["load_rate_N_per_s"] == DEFAULT_LOAD_RATE_N_PER_S == \
        SynthesisOptions().load_rate_N_per_s
    # the synthesis grid among the knots, and the knots the refinement added where the proof for every load
    # needed them (synthesis.lpv.certificate.refine_knots): the recorded grid is the knots'
    grid = np.linspace(shipped.F_x_min, shipped.F_x_max, SynthesisOptions().rate_grid)
    lams = np.asarray(shipped.meta["design_model"]["grid"])
    assert shipped.knots == pytest.approx(shipped.F_x_min + lams * (shipped.F_x_max - shipped.F_x_min))
    assert all(np.min(np.abs(shipped.knots - F)) < 1e-9 for F in grid) and shipped.n_segments > len(grid) - 1
    proof = shipped.meta["design_model"]["interval_proof"]
    assert proof["proven"] and proof["knots"] == shipped.n_segments + 1 <= SynthesisOptions().max_knots
    assert shipped.meta["weights"]["I_fc_hz"] == WeightParams().I_fc_hz > 0  # the integrator
    assert shipped.meta["params"]["design_model_fit"] == 1 == ModelParams().design_model_fit


#: the shipped default against `beamctl synthesize` on the defaults: the frozen controller responses agree
#: to this (relative, 2-norm of the 2x2 response) at REPRO_LOADS x REPRO_FREQS; bit-identical where the solver
#: and BLAS allow (one thread: the dense interior-point solver is deterministic)
REPRO_RESPONSE_RTOL = 1e-3
REPRO_LOADS, REPRO_FREQS = 12, 40


@pytest.mark.skipif(os.environ.get("BEAMCTL_FULL_TESTS") != "1",
                    reason="the default synthesis takes ~1.5 min; set BEAMCTL_FULL_TESTS=1")
def test_shipped_default_artifact_is_reproduced_by_synthesize(design):
    # one route: what `beamctl synthesize` writes on the defaults is the shipped file
    res = synthesize(design)
    art, _ = build_artifact(res, design)
    shipped = ControllerArtifact.load(DEFAULT_ARTIFACT)
    assert shipped.gamma == pytest.approx(res.gamma, rel=GAMMA_REPRO_RTOL)
    assert shipped.n_states == art.n_states and np.allclose(shipped.knots, art.knots, rtol=0, atol=1e-9)
    w = 2 * np.pi * np.geomspace(0.1, 2500.0, REPRO_FREQS)
    worst = 0.0
    for F in np.linspace(shipped.F_x_min, shipped.F_x_max, REPRO_LOADS):
        H0, H1 = freqresp(*shipped.continuous_at(F), w), freqresp(*art.continuous_at(F), w)
        rel = np.linalg.norm(H1 - H0, ord=2, axis=(1, 2)) / np.linalg.norm(H0, ord=2, axis=(1, 2))
        worst = max(worst, float(rel.max()))
    assert worst <= REPRO_RESPONSE_RTOL, worst


def test_verify_rejects_a_destabilising_controller(tmp_path, quadratic_design, result):
    art, _ = build_artifact(result, quadratic_design)
    flipped = ControllerArtifact(**{**{k: getattr(art, k) for k in art.__dataclass_fields__ if k != "sha256"},
                                    "D_e": -art.D_e, "D_g": -art.D_g, "C_e": -art.C_e, "C_g": -art.C_g,
                                    "Dd_e": -art.Dd_e, "Dd_g": -art.Dd_g, "Cd_e": -art.Cd_e, "Cd_g": -art.Cd_g})
    rep = verify_artifact(flipped, quadratic_design, n_loads=5)
    assert not rep["passed"]
    assert not rep["stable_continuous"]


def test_verify_rejects_a_mis_discretised_controller(design):
    """The discrete certificate (issue 14): the same continuous K(F_x), its knots discretised by forward
    Euler instead of Tustin, passes every continuous check and fails max_frozen_hinf_discrete."""
    art = ControllerArtifact.load(DEFAULT_ARTIFACT)
    knots = art.knots
    Ts = art.Ts
    euler = []
    for F in knots:
        A, B, C, D = art.continuous_at(float(F))
        euler.append((np.eye(A.shape[0]) + Ts * A, Ts * B, C, D))
    parts = [schedule_through(knots, [k[i] for k in euler]) for i in range(4)]
    fields = {k: getattr(art, k) for k in art.__dataclass_fields__ if k != "sha256"}
    bad = ControllerArtifact(**{**fields, **{f"{n}d_{eg}": parts[i][j] for i, n in enumerate("ABCD")
                                             for j, eg in enumerate("eg")}})
    rep = verify_artifact(bad, design, n_loads=6, analysis_lmi=False)
    assert rep["max_frozen_hinf"] <= bad.gamma * (1 + 1e-3) and rep["stable_continuous"] and rep["certified"]
    assert not rep["discrete_certified"] and not rep["passed"]
    assert not rep["max_frozen_hinf_discrete"] <= bad.gamma * (1 + 0.05)


def test_the_default_controller_integrates_and_its_dc_loop_gain_is_large():
    """Integral action (issue 14): an integrator in each output (K = F_i K', synthesis.integral), so the
    loop gain against the truth plant exceeds 100 at the step's loads at 1e-3 Hz (and grows as 1/f)."""
    from hil._linear import loop_gain
    from hil.truth import build_truth_model
    from synthesis.integral import integral_gain, peel
    from synthesis.verify import split_channels

    art = ControllerArtifact.load(DEFAULT_ARTIFACT)
    w_i = integral_gain(DesignParams().weights)
    assert w_i is not None
    ch = split_channels(art)[0]
    for s in range(art.n_segments):  # the structure: the last state of each channel integrates v
        peel(*(ch.e[n][s] for n in "ABCD"), w_i)
        peel(*(ch.g[n][s] for n in "ABCD"), 0.0)
    m = build_truth_model()
    for F in (1500.0, 2050.0):
        L = np.abs(loop_gain(m, art, F, np.array([1e-3, 1e-2]))[1])
        assert L[0] >= DC_LOOP_GAIN_MIN and L[0] > 5 * L[1], (F, L)


def test_cli_synthesize_and_verify_the_shipped_artifacts(tmp_path, capsys, cli_synthesis):
    # the synthesis: `beamctl synthesize ... --json` run once for the module (the fixture; its result is the
    # LMI tests' `result`)
    out = cli_synthesis["out"]
    assert cli_synthesis["rc"] == 0
    summary = json.loads(cli_synthesis["stdout"])
    for key in ("gamma", "solver", "status", "seconds", "order", "artifact", "load_rate_N_per_s", "segments"):
        assert key in summary
    assert summary["order"] == 2 * summary["order_per_channel"] and math.isfinite(summary["gamma"])
    assert summary["load_rate_N_per_s"] is None and summary["segments"] == 1
    assert ControllerArtifact.load(out).gamma == pytest.approx(summary["gamma"])
    assert ControllerArtifact.load(out).gamma == pytest.approx(ControllerArtifact.load(QUADRATIC_ARTIFACT).gamma,
                                                               rel=GAMMA_REPRO_RTOL)
    keys = ("gamma", "max_frozen_hinf", "stable_continuous", "stable_discrete", "lti_vertex_gamma",
            "conservatism", "certified", "quadratic_certificate", "discretization_mismatch", "controller_poles_max_hz",
            "max_frozen_hinf_discrete", "discrete_certified", "discretization_mismatch_loop", "disk_margin_min",
            "disk_margins")
    # both shipped controllers pass every check (exit status 0 means passed); the default one with
    # --quick: its recorded bounded-rate certificate re-checked, without the ~2 min analysis LMI
    assert beamctl(["verify", str(DEFAULT_ARTIFACT), "--quick", "--loads", "50", "--json",
                    "--plot", str(tmp_path)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert all(key in rep for key in keys) and rep["passed"] and rep["params_differing_from_artifact"] == []
    assert rep["max_frozen_hinf"] <= rep["gamma"] * (1 + 1e-3)
    assert rep["stable_continuous"] and rep["stable_discrete"] and rep["certified"]
    assert rep["certificate"]["kind"] == "rate-bounded (gridded)" and rep["quadratic_certificate"] is None
    assert rep["certificate"]["recorded_X_residual"] < 0 and rep["certificate"]["analysis_lmi_status"] == "skipped"
    assert len(rep["frozen_hinf"]) == 50
    assert rep["conservatism"] >= 1.0          # no scheduled design can beat the LTI bounds
    assert rep["anti_windup_spectral_radius_max"] < 1.0
    assert rep["discrete_certified"] and rep["max_frozen_hinf_discrete"] <= rep["gamma"] * 1.05
    shipped = ControllerArtifact.load(DEFAULT_ARTIFACT)
    assert rep["certificate"]["dense_grid_points"] == 8 * shipped.n_segments + 1
    assert rep["certificate"]["dense_grid_residual"] < 0      # a sample between the knots ...
    # ... and the proof for every load, for the schedule the runtime evaluates, at gamma itself
    assert rep["certificate"]["every_load"] and rep["certificate"]["level"] == pytest.approx(rep["gamma"])
    assert rep["certificate"]["interval_segments"] == shipped.n_segments
    assert len(rep["disk_margins"]) == 50 and 0.0 <= rep["disk_margin_min"] < 2.0
    assert (tmp_path / "fig7_disturbance_response.png").read_bytes()[:4] == b"\x89PNG"
    assert beamctl(["verify", str(QUADRATIC_ARTIFACT), "--params", str(PAPER_QUADRATIC_TOML), "--loads", "20",
                    "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["passed"] and rep["quadratic_certificate"] and rep["certificate"]["analysis_lmi_certified"]
    assert rep["certificate"]["every_load"] and rep["certificate"]["method"].startswith("one P")
    assert rep["params_differing_from_artifact"] == []


@pytest.mark.parametrize("argv, fragment", [
    (["verify", "/nonexistent/k.npz"], "cannot use artifact"),
    (["verify", "__CORRUPT__"], "cannot use artifact"),
    (["verify", str(DEFAULT_ARTIFACT), "--loads", "1"], "--loads must be >= 2"),
    (["synthesize", "--out", "__DIR__"], "is a directory"),
    (["synthesize", "--load-rate", "arbitrary", "--rate-grid", "5"], "--rate-grid needs a bounded --load-rate"),
])
def test_cli_bad_input(tmp_path, capsys, argv, fragment):
    corrupt = tmp_path / "bad.npz"
    corrupt.write_bytes(b"PK\x03\x04 not really a zip")
    argv = [str(corrupt) if a == "__CORRUPT__" else str(tmp_path) if a == "__DIR__" else a for a in argv]
    assert beamctl(argv) == 2
    assert fragment in capsys.readouterr().err


@pytest.mark.parametrize("argv, fragment", [
    (["synthesize", "--load-rate", "-5"], "expected a finite number > 0 (N/s) or 'arbitrary', got '-5'"),
    (["synthesize", "--load-rate", "fast"], "expected a number > 0 (N/s) or 'arbitrary', got 'fast'"),
])
def test_cli_rejects_a_bad_load_rate(capsys, argv, fragment):
    with pytest.raises(SystemExit) as exc:
        beamctl(argv)
    assert exc.value.code == 2
    assert fragment in capsys.readouterr().err


# Rate-bounded synthesis on a coarse grid (3 loads, 2 segments) to keep the test short; the
# default-size problem (7 loads) is measured in docs/synthesis.md.
RATE_TEST = SynthesisOptions(load_rate_N_per_s=3e5, rate_grid=3, gamma_rtol=0.1)


@pytest.fixture(scope="module")
def rate_result(design):
    return synthesize(design, options=RATE_TEST)


@FULL
def test_rate_bounded_synthesis_beats_the_arbitrary_rate_level_and_is_scheduled_on_its_grid(design, rate_result):
    rb = rate_result
    # on the same design the arbitrary-rate problem is infeasible at 6 (the test above; measured 5.19 here)
    assert rb.gamma_bisection < 6.0
    F0, F1 = design.model.F_x_min, design.model.F_x_max
    # the grid's loads are knots, and the refinement added knots until the BRL was proven for every load
    assert all(min(abs(k - F) for k in rb.schedule_knots) < 1e-9 for F in (F0, 0.5 * (F0 + F1), F1))
    assert rb.projection["interval_proof"]["proven"] and len(rb.schedule_knots) == rb.projection["interval_proof"]["knots"]
    assert len(rb.controllers) == len(rb.schedule_knots) and all(k.residual < 0 for k in rb.controllers)
    with pytest.raises(ValueError, match="piecewise affine"):
        rb.affine()
    art, disc = build_artifact(rb, design)
    assert art.n_segments == len(rb.schedule_knots) - 1 and art.meta["format_version"] == FORMAT_VERSION
    assert len(disc) == len(rb.schedule_knots)
    two = build_artifact(rb, design)[0]
    for F, k in zip(rb.schedule_knots, rb.controllers):  # the schedule passes through the knot controllers
        A, B, C, D = two.continuous_at(F)
        np.testing.assert_allclose(A[:rb.order, :rb.order], k.A, rtol=0, atol=1e-9 * np.abs(k.A).max())
        np.testing.assert_allclose(D[0, 0], k.D[0, 0], rtol=1e-12)


@FULL
def test_verify_certifies_a_rate_bounded_artifact_on_its_grid(tmp_path, design, rate_result):
    art, _ = build_artifact(rate_result, design)
    back = ControllerArtifact.load(art.save(tmp_path / "rb.npz"))
    rep = verify_artifact(back, design, n_loads=20)
    assert rep["certificate"]["kind"] == "rate-bounded (gridded)"
    assert rep["certified"] and rep["quadratic_certificate"] is None
    assert rep["certificate"]["recorded_X_residual"] < 0
    assert rep["certificate"]["grid_N"] == pytest.approx(rate_result.schedule_knots)
    assert rep["passed"] and rep["max_frozen_hinf"] <= back.gamma * (1 + 1e-3)


def test_cli_rejects_unknown_solver(capsys):
    with pytest.raises(SystemExit) as exc:
        beamctl(["synthesize", "--solver", "mosek"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_options_are_validated():
    with pytest.raises(ValueError, match="backoff"):
        SynthesisOptions(backoff=0.5)
    with pytest.raises(ValueError, match="solver must be one of"):
        SolverChoice("mosek")
    with pytest.raises(ValueError, match="alpha"):
        SynthesisOptions(alpha=0.5)
    with pytest.raises(ValueError, match="load_rate_N_per_s must be a finite number > 0"):
        SynthesisOptions(load_rate_N_per_s=-1.0)
    with pytest.raises(ValueError, match="rate_grid must be an integer >= 2"):
        SynthesisOptions(load_rate_N_per_s=1e5, rate_grid=1)
    with pytest.raises(ValueError, match="rate_backoff must be a non-empty list of numbers >= 1, got \\(0.9,\\)"):
        SynthesisOptions(rate_backoff=(0.9,))


@pytest.mark.parametrize("load_rate", [None, 1e5], ids=["arbitrary-rate", "bounded-rate"])
def test_infeasible_budget_raises(design, load_rate):
    # with a single solve allowed and a start far below the optimum, no feasible gamma is found (the bracketing
    # search: the bounded-rate route's minimising solve would find one)
    with pytest.raises(SynthesisError, match="no feasible gamma"):
        synthesize(design, options=SynthesisOptions(max_bisections=1, gamma_start=1e-3, load_rate_N_per_s=load_rate,
                                                    minimise_gamma=False))
