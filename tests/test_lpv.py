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
from synthesis.lpv import GriddedLPV, LPVError, lpvsyn, wu1996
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
#: 1.0226 with the knots on the 25 points, docs/lpv.md "Between the grid points")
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
      <= 1.1 x gamma (measured 0.94422 = 1.0226 x gamma);
    - the 7-point design's own knots: certified, but the linear interpolation of rho-trigonometric matrices
      between knots 60 degrees apart costs the loop (measured 8.567, frozen norms up to 7.84 at the midpoints),
      so the bound is asserted only to be certified."""
    from synthesis.lpv import lpvnorm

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
