"""The general LPV API (synthesis.lpv): plant type, files, lpvsyn, lpvnorm and the CLI, on the Wu et al. example.

Published reference (docs/notes/lpvtools_grid_synthesis.md): LPVTools' Grid_Synthesis prints
normlpv = 0.9250 at BackOffFactor 1.02, so its minimum is at most 0.925 and about 0.907.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile

import control
import numpy as np
import pytest

from synthesis.lmi import closed_loop
from synthesis.lpv import GriddedLPV, LPVError, lpvnorm, lpvsyn, wu1996
from synthesis.lpv.files import load_controller, load_plant, save_controller, save_plant
from synthesis.lpv.syn import controller_on, min_gamma

FULL = os.environ.get("BEAMCTL_FULL_TESTS") == "1"
#: a small version of the example for the sanity relations and the CLI: 2 grid points, -0.5 and 0.5 rad
SMALL_GRID = np.linspace(-0.5, 0.5, 2)
PUBLISHED_MIN_ESTIMATE = wu1996.PUBLISHED_NORMLPV / wu1996.PUBLISHED_BACKOFF  # 0.907


@pytest.fixture(scope="module")
def wu_result():
    return lpvsyn(wu1996.plant())


def test_wu_example_reproduces_lpvtools(wu_result):
    r = wu_result
    # the frozen LTI optimum is the same at every grid point and bounds every LPV level from below
    assert r.gamma_lti == pytest.approx(0.7983, abs=2e-3)
    assert r.gamma_lti <= r.gamma_min <= wu1996.PUBLISHED_NORMLPV
    assert r.gamma_min == pytest.approx(PUBLISHED_MIN_ESTIMATE, rel=0.02)
    assert r.gamma >= r.gamma_min and r.gamma == pytest.approx(r.backoff_used * r.gamma_min)
    assert max(r.residuals) < 0
    assert r.controller.n_states == 8 and r.controller.rate_dependent  # R and S on the basis: A_K depends on rho_dot


def test_wu_controller_within_gamma_at_the_grid_points(wu_result):
    """Frozen closed loops at the grid points stay within the design gamma."""
    K = wu_result.controller
    plant = wu1996.plant()
    worst = 0.0
    for i, rho in enumerate(plant.rho):
        A, B, C, D = closed_loop(plant.partition(i), *K.at(float(rho)))
        assert np.linalg.eigvals(A).real.max() < 0, f"unstable frozen closed loop at rho = {rho}"
        worst = max(worst, float(control.norm(control.ss(A, B, C, D), p="inf", tol=1e-6)))
    print(f"largest frozen H-inf norm at the {plant.n_points} grid points: {worst:.4f} (gamma {wu_result.gamma:.4f})")
    assert worst <= wu_result.gamma * (1 + 1e-3)


def test_wu_controller_on_a_4x_denser_grid(wu_result):
    """controller_on: the design's R(rho), S(rho) on 25 points; each frozen loop within its certified level.

    Between the design's grid points the gridded LMIs need not hold at gamma itself: the level per point
    is the first of 1, 1.05, 1.1, 1.25, ... x gamma that admits a controller (measured: up to 1.050 x on
    all 25 points, reached in the first two intervals). Interpolating the 7 grid controllers' matrices
    instead left all 18 points in between unstable.
    """
    dense = np.linspace(-np.pi, np.pi, 4 * (len(wu1996.GRID) - 1) + 1)
    if not FULL:  # CI: the first two intervals of the design grid (9 of the 25 points, ~10 s instead of ~27 s)
        dense = dense[:9]
    plant = wu1996.plant(dense)
    K, levels = controller_on(wu_result, plant)
    worst = 0.0
    for i, rho in enumerate(dense):
        A, B, C, D = closed_loop(plant.partition(i), *K.at(float(rho)))
        assert np.linalg.eigvals(A).real.max() < 0, f"unstable frozen closed loop at rho = {rho}"
        norm = float(control.norm(control.ss(A, B, C, D), p="inf", tol=1e-6))
        assert norm <= levels[i] * (1 + 1e-3), f"rho = {rho}: frozen norm {norm} above the certified {levels[i]}"
        worst = max(worst, norm)
    np.testing.assert_allclose(levels[::4], wu_result.gamma)  # the design's own grid points at gamma
    print(f"{len(dense)} points: largest frozen norm {worst:.4f}, levels {levels.min():.4f}..{levels.max():.4f} "
          f"(gamma {wu_result.gamma:.4f})")
    assert levels.max() <= 1.1 * wu_result.gamma


def test_duplicated_grid_points_are_solved_once():
    """rho = -pi and pi carry the same plant and basis (sin differs by 2e-16): one set of LMIs for both."""
    from synthesis.lpv.syn import _distinct_points

    assert _distinct_points(wu1996.plant()) == ([0, 1, 2, 3, 4, 5], [0, 1, 2, 3, 4, 5, 0])
    assert _distinct_points(wu1996.plant(SMALL_GRID)) == ([0, 1], [0, 1])
    half = np.linspace(-np.pi, 0.0, 4)  # no period closed: every point distinct
    assert _distinct_points(wu1996.plant(half))[0] == [0, 1, 2, 3]


def test_sanity_relations_of_gamma():
    """gamma >= frozen LTI bound; not decreasing in the rate bound; quadratic >= rate-bounded."""
    rtol = 0.02  # bisection tolerance: the relations below are tested to it
    slow, lti = min_gamma(wu1996.plant(SMALL_GRID, 0.5), gamma_rtol=rtol)
    fast, _ = min_gamma(wu1996.plant(SMALL_GRID, 5.0), gamma_rtol=rtol)
    quad, _ = min_gamma(wu1996.plant(SMALL_GRID, 5.0), quadratic=True, gamma_rtol=rtol)
    print(f"LTI {lti:.4f} <= rate 0.5: {slow:.4f} <= rate 5: {fast:.4f} <= quadratic {quad:.4f}")
    tol = 1 + rtol
    assert lti <= slow * tol and slow <= fast * tol and fast <= quad * tol


def test_plant_constructors_agree_and_bad_input_is_named():
    by_function = wu1996.plant()
    systems = [control.ss(*wu1996.plant_matrices(r)) for r in wu1996.GRID]
    by_ss = GriddedLPV.from_statespace(systems, wu1996.GRID, n_u=2, n_y=2, rate_bounds=(-5, 5),
                                       basis=(by_function.basis, by_function.basis_deriv))
    for k in "ABCD":
        np.testing.assert_array_equal(getattr(by_ss, k), getattr(by_function, k))
    A, B, C, D = (getattr(by_function, k) for k in "ABCD")
    with pytest.raises(LPVError, match="strictly increasing"):
        GriddedLPV.from_arrays(wu1996.GRID[::-1], A, B, C, D, n_u=2, n_y=2)
    with pytest.raises(LPVError, match="n_u"):
        GriddedLPV.from_arrays(wu1996.GRID, A, B, C, D, n_u=7, n_y=2)
    bad = np.array(A)
    bad[3, 0, 0] = np.nan
    with pytest.raises(LPVError, match=r"A: expected finite numbers"):
        GriddedLPV.from_arrays(wu1996.GRID, bad, B, C, D, n_u=2, n_y=2)
    with pytest.raises(LPVError, match="rate_bounds"):
        GriddedLPV.from_arrays(wu1996.GRID, A, B, C, D, n_u=2, n_y=2, rate_bounds=(1, 5))
    D22 = np.array(D)
    D22[:, -1, -1] = 1.0
    with pytest.raises(LPVError, match="D22"):
        GriddedLPV.from_arrays(wu1996.GRID, A, B, C, D22, n_u=2, n_y=2).partition(0)


def test_plant_file_round_trip_and_refusals(tmp_path):
    plant = wu1996.plant()
    path = save_plant(plant, tmp_path / "wu.npz")
    back = load_plant(path)
    for k in ("rho", "A", "B", "C", "D", "rate_bounds", "basis", "basis_deriv"):
        np.testing.assert_array_equal(getattr(back, k), getattr(plant, k))
    assert (back.n_u, back.n_y) == (2, 2)
    arrays = dict(np.load(path))

    def write(name, **change):
        d = {**arrays, **change}
        d = {k: v for k, v in d.items() if v is not None}
        p = tmp_path / name
        np.savez(p, **d)
        return p

    with pytest.raises(LPVError, match="missing key.*basis_deriv"):
        load_plant(write("a.npz", basis_deriv=None))
    with pytest.raises(LPVError, match="unknown key.*extra"):
        load_plant(write("b.npz", extra=np.zeros(1)))
    with pytest.raises(LPVError, match=r"D: expected shape .*m = 3 inputs"):
        load_plant(write("c.npz", B=arrays["B"][:, :, :3]))
    with pytest.raises(LPVError, match="object|pickle"):
        p = tmp_path / "d.npz"
        np.savez(p, **{**arrays, "A": np.array([None, 1], dtype=object)}, allow_pickle=True)
        load_plant(p)
    (tmp_path / "e.npz").write_bytes(b"not a zip")
    with pytest.raises(LPVError, match="zip"):
        load_plant(tmp_path / "e.npz")
    with zipfile.ZipFile(tmp_path / "f.npz", "w") as zf:
        zf.writestr("rho.npy", b"\x93NUMPY garbage")
    with pytest.raises(LPVError):
        load_plant(tmp_path / "f.npz")


def test_cli_lpvsyn_and_lpvnorm_on_a_plant_file(tmp_path, capsys):
    """The commands in-process (``hil.cli.main``, the parser and handlers ``beamctl`` runs; the
    console script itself is exercised by the other CLI tests)."""
    from hil.cli import main

    plant_file = save_plant(wu1996.plant(SMALL_GRID, 5.0), tmp_path / "small.npz")
    k_file = tmp_path / "K.npz"
    capsys.readouterr()
    assert main(["lpvsyn", str(plant_file), "--quadratic", "--out", str(k_file), "--json"]) == 0
    syn = json.loads(capsys.readouterr().out)
    assert {"gamma", "status", "seconds", "n_states"} <= set(syn)
    assert syn["n_states"] == 8 and syn["gamma"] >= syn["gamma_min"] >= syn["gamma_lti"] * (1 - 1e-3)
    K, gamma, meta = load_controller(k_file)
    assert gamma == pytest.approx(syn["gamma"]) and meta["quadratic"] is True
    assert main(["lpvnorm", str(plant_file), str(k_file), "--quadratic", "--json"]) == 0
    norm = json.loads(capsys.readouterr().out)
    # lpvnorm is an upper bound of the frozen norms; the quadratic design's closed-loop P is constant, so it is
    # in lpvnorm's basis: at most the design level (unbalanced coordinates gave 3.43 against 2.50, measured),
    # to lpvnorm's bisection tolerance of 1 % (measured 2.4987 against 2.4949 on these 2 points)
    assert norm["certified"] and norm["max_frozen_hinf"] <= norm["gamma"] <= syn["gamma"] * 1.01
    assert main(["lpvsyn", str(tmp_path / "missing.npz")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = subprocess.run([sys.executable, "-m", "hil.cli", "lpvsyn", str(plant_file), "--backoff", "0.5"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--backoff: expected a number >= 1" in bad.stderr


def test_controller_file_round_trip(tmp_path, wu_result):
    p = save_controller(wu_result, tmp_path / "K.npz")
    K, gamma, meta = load_controller(p)
    assert gamma == wu_result.gamma and meta["gamma_min"] == wu_result.gamma_min
    for k in ("A", "A_rate", "B", "C", "D"):
        np.testing.assert_array_equal(getattr(K, k), getattr(wu_result.controller, k))
    ss = K.to_control(0.3, rate=2.0)
    np.testing.assert_allclose(ss.A, K.at(0.3, 2.0)[0])


#: the 4x denser grid of the checks between the grid points (18 points between the design's 7)
DENSE_GRID = np.linspace(-np.pi, np.pi, 4 * (len(wu1996.GRID) - 1) + 1)
#: the certificate on the dense grid may exceed the design level by this factor (the task's bound; measured
#: 1.0180 with the knots on the 25 points, docs/lpv.md "Between the grid points")
DENSE_LEVEL_FACTOR = 1.1


def _closed_loop_brl_eigenvalue(v, K, P, dP, nu, gamma, Pi):
    """Largest eigenvalue of Pi_e' [A'P + PA + nu dP, PB, C'; B'P, -g I, D'; C, D, -g I] Pi_e, Pi_e = diag(Pi, I, I),
    for the closed loop of v and K = (A_K, B_K, C_K, D_K). The congruence with Pi (non-singular) keeps the sign;
    without it the largest eigenvalue sits below the round-off of entries of 1e6 (P up to 3e4)."""
    from synthesis.lmi import _brl

    A, B, C, D = closed_loop(v, *K)
    L = _brl(A, B, C, D, P, gamma, np)
    n = A.shape[0]
    L[:n, :n] += nu * dP
    Pi_e = np.eye(L.shape[0])
    Pi_e[:n, :n] = Pi
    L = Pi_e.T @ L @ Pi_e
    return float(np.linalg.eigvalsh((L + L.T) / 2).max())


def test_wu_explicit_controller_certified_at_the_grid_points_and_stable_between(wu_result):
    """The explicit controller: the closed-loop BRL at each grid point and both rates, in the coordinates of the
    synthesis (the states' T, the normalised u and y), with the closed-loop Lyapunov matrix
    P = [[S, R^-1 - S], [R^-1 - S, S - R^-1]] and its rho-derivative built here from R(rho), S(rho) and the
    shipped controller's matrices (independently of the SGC form lpvsyn checks); and the knots interpolated
    (LPVController.at, the runtime's rule) keep every frozen loop of the 4x denser grid stable (the per-point
    SDP's knots left all 18 in-between points unstable, largest real part +7.4, measured)."""
    from synthesis.lpv.syn import _normalised

    r, plant = wu_result, wu1996.plant()
    ly = r.lyapunov
    assert ly["controller_route"] == "explicit"
    parts, T_u, T_y = _normalised(plant.partitions())
    n = plant.n_states
    worst = -np.inf
    for i, rho in enumerate(plant.rho):
        S, R = ly["basis_S"].at(ly["S"], i), ly["basis_R"].at(ly["R"], i)
        dS, dR = ly["basis_S"].rate_at(ly["S"], i), ly["basis_R"].rate_at(ly["R"], i)
        Ri = np.linalg.inv(R)
        dRi = -Ri @ dR @ Ri
        P = np.block([[S, Ri - S], [Ri - S, S - Ri]])
        dP = np.block([[dS, dRi - dS], [dRi - dS, dS - dRi]])
        Pi = np.block([[R, np.eye(n)], [R, np.zeros((n, n))]])  # [[R, I], [M', 0]] with M = R
        Tu_i, Ty_i = np.linalg.inv(T_u[i]), np.linalg.inv(T_y[i])
        for nu in plant.rates:
            A_K, B_K, C_K, D_K = r.controller.at(float(rho), nu)
            K = (A_K, B_K @ Ty_i, Tu_i @ C_K, Tu_i @ D_K @ Ty_i)
            worst = max(worst, _closed_loop_brl_eigenvalue(parts[i].transformed(ly["T"]), K, P, dP, nu, r.gamma, Pi))
    assert worst < 0, f"closed-loop BRL at gamma {r.gamma}: largest eigenvalue {worst}"
    dense = wu1996.plant(DENSE_GRID)
    re = [np.linalg.eigvals(closed_loop(dense.partition(i), *r.controller.at(float(x)))[0]).real.max()
          for i, x in enumerate(DENSE_GRID)]
    print(f"closed-loop BRL at the grid points: largest eigenvalue {worst:.3g}; interpolated loops on "
          f"{len(DENSE_GRID)} points: largest real part {max(re):.4f}")
    assert max(re) < 0


@pytest.mark.skipif(not FULL, reason="two 25-point lpvnorm runs (70-250 s each, 11 min in all beside "
                                          "other jobs); set BEAMCTL_FULL_TESTS=1")
def test_wu_lpvnorm_on_a_4x_denser_grid(wu_result):
    """lpvnorm on the 25-point grid, the controller evaluated there by LPVController.at:
    - with its knots on the 25 points (controller_on: the explicit formulas there, no solve), certified at
      <= 1.1 x gamma (measured 0.93997 = 1.0180 x gamma);
    - the 7-point design's own knots: certified, but the linear interpolation of rho-trigonometric matrices
      between knots 60 degrees apart costs the loop (measured 8.558, frozen norms up to 7.84 at the midpoints),
      so the bound is asserted only to be certified."""
    r = wu_result
    dense = wu1996.plant(DENSE_GRID)
    K, levels = controller_on(r, dense)
    np.testing.assert_allclose(levels, r.gamma)  # the explicit controller meets the BRL at gamma at all 25 knots
    fine = lpvnorm(dense, K)
    own = lpvnorm(dense, r.controller)
    print(f"lpvnorm on {len(DENSE_GRID)} points: knots there {fine.gamma:.5f} ({fine.gamma / r.gamma:.4f} x gamma, "
          f"{fine.seconds['total']:.0f} s); the design's 7 knots {own.gamma:.4f} (frozen {own.max_frozen_hinf:.4f})")
    assert fine.certified and fine.max_frozen_hinf <= fine.gamma <= DENSE_LEVEL_FACTOR * r.gamma
    assert own.certified


# --- several parameters -----------------------------------------------------------------------------------------

#: the two-parameter problems below must give the one-parameter gamma_min to this (relative; the task's tolerance)
TWO_PARAMETER_RTOL = 1e-4


def _wu_with_a_dummy_parameter():
    """The Wu plant on a 7 x 2 tensor grid of (rho, dummy): the plant and the basis do not depend on the dummy,
    whose rate is bounded too (|d dummy/dt| <= 2)."""
    from synthesis.lpv.system import additive_basis, tensor_grid, trig_basis

    return GriddedLPV.from_function(lambda r: wu1996.plant_matrices(r[0]), tensor_grid(wu1996.GRID, (0.0, 1.0)),
                                    n_u=2, n_y=2, rate_bounds=[(-5, 5), (-2, 2)],
                                    basis=additive_basis(trig_basis, None), name=("rho", "dummy"))


def test_a_dummy_second_parameter_gives_the_one_parameter_gamma(wu_result):
    plant = _wu_with_a_dummy_parameter()
    assert plant.n_params == 2 and plant.basis_deriv.shape == (14, 3, 2) and len(plant.rates) == 4
    r = lpvsyn(plant)
    print(f"7 x 2 grid: gamma_min {r.gamma_min:.7f} (one parameter {wu_result.gamma_min:.7f}), gamma {r.gamma:.5f}, "
          f"{r.seconds['total']:.1f} s")
    assert r.gamma_min == pytest.approx(wu_result.gamma_min, rel=TWO_PARAMETER_RTOL)
    K = r.controller
    assert K.A_rate.shape == (14, 8, 8, 2) and not np.any(K.A_rate[..., 1])  # no rate term from the dummy
    # between the grid points (multilinear): the frozen loop is the one-parameter controller's at the same rho
    for point in ((0.3, 0.5), (-2.0, 0.9)):
        cl2 = closed_loop(wu1996.plant(np.array([point[0]])).partition(0), *K.at(point))
        cl1 = closed_loop(wu1996.plant(np.array([point[0]])).partition(0), *wu_result.controller.at(point[0]))
        n2 = float(control.norm(control.ss(*cl2), p="inf", tol=1e-8))
        n1 = float(control.norm(control.ss(*cl1), p="inf", tol=1e-8))
        assert n2 == pytest.approx(n1, rel=1e-6)


def test_two_parameters_entering_as_their_sum_give_the_one_parameter_gamma(wu_result):
    """The Wu plant at rho = a + b on 7 scattered points (a = b = rho / 2), |da/dt|, |db/dt| <= 2.5 and the basis in
    a + b: every rate term is (da/dt + db/dt) dX/ds, over the 4 vertices {-5, 0, 0, 5}, so the LMIs are the one-
    parameter ones plus a redundant rate 0. Both partial derivatives are non-zero: the vertex sums are exercised."""
    from synthesis.lpv.system import trig_basis

    def basis(points):
        v, d = trig_basis(points.sum(axis=1))
        return v, np.stack([d, d], axis=2)

    plant = GriddedLPV.from_function(lambda r: wu1996.plant_matrices(r[0] + r[1]),
                                     np.column_stack([wu1996.GRID / 2, wu1996.GRID / 2]), n_u=2, n_y=2,
                                     rate_bounds=[(-2.5, 2.5), (-2.5, 2.5)], basis=basis, name=("a", "b"))
    r = lpvsyn(plant)
    print(f"a + b: gamma_min {r.gamma_min:.9f} (one parameter {wu_result.gamma_min:.9f})")
    assert r.gamma_min == pytest.approx(wu_result.gamma_min, rel=TWO_PARAMETER_RTOL)
    assert max(r.residuals) < 0
    with pytest.raises(LPVError, match="not one of the 7 grid points.*tensor grid"):
        r.controller.at((0.1, 0.2))


def test_several_parameters_shapes_and_refusals(tmp_path):
    from synthesis.lpv.system import tensor_grid

    plant = _wu_with_a_dummy_parameter()
    lo_eq = plant.with_rate_bounds([-5, 0], [5, 0])  # a parameter with lower == upper contributes one value
    assert [nu.tolist() for nu in lo_eq.rates] == [[-5, 0], [5, 0]]
    assert plant.quadratic_variant().rates == (0.0,)
    A, B, C, D = (getattr(plant, k) for k in "ABCD")
    pts = plant.rho
    with pytest.raises(LPVError, match=r"rate_bounds: expected shape \(p, 2\) = \(2, 2\)"):
        GriddedLPV.from_arrays(pts, A, B, C, D, n_u=2, n_y=2, rate_bounds=(-5, 5), basis=(plant.basis,
                                                                                          plant.basis_deriv))
    with pytest.raises(LPVError, match=r"basis_deriv: expected shape \(N, k, p\) = \(14, 3, 2\)"):
        GriddedLPV.from_arrays(pts, A, B, C, D, n_u=2, n_y=2, rate_bounds=plant.rate_bounds,
                               basis=(plant.basis, plant.basis_deriv[:, :, 0]))
    dup = np.array(pts)
    dup[1] = dup[0]
    with pytest.raises(LPVError, match="distinct grid points"):
        GriddedLPV.from_arrays(dup, A, B, C, D, n_u=2, n_y=2, rate_bounds=plant.rate_bounds,
                               basis=(plant.basis, plant.basis_deriv))
    # multilinear between the points of a tensor grid: exact for a plant bilinear in the parameters
    bil = GriddedLPV.from_function(lambda r: (np.array([[-1 - r[0] * r[1]]]), np.ones((1, 2)), np.ones((2, 1)),
                                              np.array([[0.0, 1.0], [1.0, 0.0]])), tensor_grid((0, 1, 3), (-1, 2)),
                                   n_u=1, n_y=1)
    assert bil.at((2.0, 0.5))[0][0, 0] == pytest.approx(-2.0)
    # files: (N, p) arrays written and read back
    back = load_plant(save_plant(plant, tmp_path / "two.npz"))
    for k in ("rho", "rate_bounds", "basis", "basis_deriv", "A"):
        np.testing.assert_array_equal(getattr(back, k), getattr(plant, k))
    assert back.names == ("rho", "dummy")
    arrays = dict(np.load(tmp_path / "two.npz"))
    np.savez(tmp_path / "bad.npz", **{**arrays, "basis_deriv": arrays["basis_deriv"][:, :, :1]})
    with pytest.raises(LPVError, match=r"basis_deriv: expected shape \(N, k, p\)"):
        load_plant(tmp_path / "bad.npz")


def test_two_parameter_controller_file_round_trip(tmp_path):
    r = lpvsyn(_wu_with_a_dummy_parameter())
    K, gamma, meta = load_controller(save_controller(r, tmp_path / "K2.npz"))
    assert gamma == r.gamma and K.A_rate.shape == (14, 8, 8, 2) and meta["parameter"] == ["rho", "dummy"]
    np.testing.assert_allclose(K.at((0.3, 0.5), (1.0, 1.0))[0], r.controller.at((0.3, 0.5), (1.0, 1.0))[0])


# --- python-control and simulation ------------------------------------------------------------------------------

def _example():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "lpv" / "wu1996_from_control.py"
    spec = importlib.util.spec_from_file_location("wu1996_from_control", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


#: frozen transfer functions of the python-control build against wu1996.plant(): round-off (measured 1.8e-15)
RESPONSE_RTOL = 1e-9


def test_wu_plant_from_python_control_pieces():
    ex = _example()
    built, ref = ex.plant(), wu1996.plant()
    assert built.n_states == ref.n_states and (built.n_u, built.n_y) == (2, 2)
    diff = ex.largest_response_difference(built, ref)
    print(f"python-control build: largest relative H(jw) difference {diff:.2e}")
    assert diff < RESPONSE_RTOL
    # a nested list on a tensor grid and a dict keyed by grid point give the same plant as the flat list
    blocks = ex.weights()
    systems = {(float(a), float(b)): ex.interconnection(float(a), blocks) for a in wu1996.GRID[:3] for b in (0.0, 1.0)}
    nested = [[systems[(float(a), b)] for b in (0.0, 1.0)] for a in wu1996.GRID[:3]]
    kw = dict(n_u=2, n_y=2, rate_bounds=[(-5, 5), (-1, 1)])
    by_dict = GriddedLPV.from_statespace(systems, **kw)
    by_nested = GriddedLPV.from_statespace(nested, (wu1996.GRID[:3], (0.0, 1.0)), **kw)
    np.testing.assert_array_equal(by_dict.rho, by_nested.rho)
    np.testing.assert_array_equal(by_dict.A, by_nested.A)
    renamed = list(systems.values())
    renamed[1] = control.ss(renamed[1].A, renamed[1].B, renamed[1].C, renamed[1].D)  # default signal names
    with pytest.raises(LPVError, match=r"systems\[1\]: inputs .* expected the names of the first"):
        GriddedLPV.from_statespace(renamed, by_dict.rho, **kw)
    with pytest.raises(LPVError, match="TransferFunction"):
        GriddedLPV.from_statespace([control.tf([1], [1, 1])] * 2, [0.0, 1.0], n_u=1, n_y=1)
    with pytest.raises(LPVError, match=r"expected a list of 2 \(axis 1 of rho\)"):
        GriddedLPV.from_statespace([row[:1] for row in nested], (wu1996.GRID[:3], (0.0, 1.0)), **kw)


#: lpvlsim against python-control's forced_response of the frozen closed loop (the task's tolerance; measured 1.3e-8
#: with solve_ivp's rtol 1e-9, atol 1e-12)
FROZEN_SIM_ATOL = 1e-6


def test_lpvlsim_frozen_matches_forced_response(wu_result):
    from synthesis.lpv.sim import lpvlsim

    plant, K = wu1996.plant(), wu_result.controller
    t = np.linspace(0.0, 10.0, 401)
    W = np.column_stack([np.sin((j + 1) * t) * np.exp(-0.2 * t) for j in range(plant.n_w)])
    rho0 = float(plant.rho[2])
    sim = lpvlsim(plant, K, lambda s: rho0, t, W, x0=np.full(plant.n_states, 0.1))
    A, B, C, D = closed_loop(plant.partition(2), *K.at(rho0))
    ref = control.forced_response(control.ss(A, B, C, D), T=t, U=W.T,
                                  X0=np.concatenate([np.full(plant.n_states, 0.1), np.zeros(K.n_states)]))
    err = float(np.abs(ref.outputs.T - sim.z).max())
    print(f"frozen lpvlsim against forced_response: largest |dz| {err:.2e} (|z| up to {np.abs(sim.z).max():.3f})")
    assert err < FROZEN_SIM_ATOL
    np.testing.assert_allclose(sim.x, ref.states.T[:, :plant.n_states], atol=FROZEN_SIM_ATOL)


def test_lpvlsim_slow_trajectory_within_the_certified_gamma(wu_result):
    """rho(t) = 0.4 sin(0.5 t) (|rho_dot| <= 0.2 against the bound 5), the disturbance a unit-energy burst at the peak
    frequency of the frozen loop at rho = 0 in its worst input direction (so the ratio comes near the frozen norm,
    0.9148, and could exceed gamma). The design's controller with knots on the 25-point grid (controller_on: the
    same R, S, no solve). Measured: 0.9215 against gamma 0.9234; with the 7 design knots the same run gives 1.0698
    (the interpolated controller between knots is not certified; docs/lpv.md)."""
    from synthesis.lpv.sim import lpvlsim

    r = wu_result
    dense = wu1996.plant(DENSE_GRID)
    K, _ = controller_on(r, dense)
    A, B, C, D = closed_loop(dense.partition(12), *K.at(0.0))
    om = np.logspace(-2, 3, 1500)
    H = control.ss(A, B, C, D)(1j * om)
    k = int(np.argmax([np.linalg.svd(H[:, :, i], compute_uv=False)[0] for i in range(len(om))]))
    v = np.linalg.svd(H[:, :, k])[2][0].conj()
    T = 60.0
    t = np.linspace(0.0, T, 6001)

    def burst(s):
        return np.sin(np.pi * s / T) ** 2 * np.real(v * np.exp(1j * om[k] * s))

    scale = 1 / np.sqrt(np.trapezoid([burst(s) @ burst(s) for s in t], t))
    sim = lpvlsim(dense, K, lambda s: 0.4 * np.sin(0.5 * s), t, lambda s: scale * burst(s))
    gain = sim.l2_gain()
    seven = lpvlsim(wu1996.plant(), r.controller, lambda s: 0.4 * np.sin(0.5 * s), t, lambda s: scale * burst(s))
    print(f"slow rho(t): ||z|| / ||w|| = {gain:.4f} (gamma {r.gamma:.4f}, frozen peak at {om[k]:.3f} rad/s; "
          f"{sim.seconds:.1f} s); with the 7 design knots {seven.l2_gain():.4f} (not asserted: not certified)")
    assert np.trapezoid((sim.w ** 2).sum(axis=1), t) == pytest.approx(1.0, rel=1e-9)
    assert sim.max_rate_excess == 0.0 and np.abs(sim.rho_dot).max() <= 0.2 + 1e-6
    assert gain <= r.gamma


def test_lpvlsim_refuses_a_trajectory_outside_the_grid_and_warns_on_the_rate(wu_result):
    from synthesis.lpv.sim import RateBoundWarning, lpvlsim

    plant, K = wu1996.plant(SMALL_GRID), wu_result.controller
    t = np.linspace(0.0, 1.0, 11)
    with pytest.raises(LPVError, match=r"outside the grid's range \[-0.5, 0.5\]"):
        lpvlsim(plant, None, lambda s: s, t, np.zeros((11, plant.n_w)))
    with pytest.warns(RateBoundWarning, match="rate bounds by up to 1"):
        out = lpvlsim(plant, None, lambda s: 0.1 * np.sin(60 * s), t, np.zeros((11, plant.n_w)))  # rate 6 at t = 0
    assert out.max_rate_excess == pytest.approx(1.0, abs=1e-3)


@pytest.mark.skipif(os.environ.get("BEAMCTL_FULL_TESTS") != "1",
                    reason="two lpvnorm runs on the Wu example (~1-2 min); set BEAMCTL_FULL_TESTS=1")
def test_lpvnorm_with_a_dummy_second_parameter_certifies_the_one_parameter_level(wu_result):
    """lpvnorm on the 7 x 2 dummy grid, the controller evaluated at each point (a vector of rho), certifies the
    level it certifies on the one-parameter grid."""
    plant = _wu_with_a_dummy_parameter()
    two = lpvnorm(plant, lpvsyn(plant).controller)
    one = lpvnorm(wu1996.plant(), wu_result.controller)
    print(f"lpvnorm: 7 x 2 grid {two.gamma:.6g} ({two.seconds['total']:.0f} s), one parameter {one.gamma:.6g}")
    assert two.certified and one.certified
    assert two.gamma == pytest.approx(one.gamma, rel=1e-3)
    assert two.certificate["every_load"] is False and two.certificate["points"] == 14
