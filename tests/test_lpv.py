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
