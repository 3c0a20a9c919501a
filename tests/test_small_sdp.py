"""synthesis.lpv.small_sdp: the dense primal-dual solver of the controller reconstructions, against Clarabel and CVXOPT."""

import numpy as np
import pytest

from synthesis.lpv.small_sdp import (INFEASIBLE_RADIUS, affine_coefficients, affine_lmi_blocks, certificate_radius,
                                 min_linear_lmi, min_linear_lmi_cvxopt, min_norm_lmi, min_norm_lmi_clarabel, svec)

#: optimum values of the two dense solvers on the random feasible problems: both run to a relative duality gap of
#: 1e-9, so 1e-6 (relative; 1e-7 absolute for optima near 0) leaves room for the gap and for CVXOPT's feasibility
#: tolerance (1e-8) at the boundary where the optimum lies
OPTIMUM_RTOL, OPTIMUM_ATOL = 1e-6, 1e-7


def _random_problem(seed: int, n_vars: int = 12, sizes=(6, 5), n_obj: int = 9):
    """Affine LMIs with a known strictly feasible point h_f (L(h_f) <= -I) and an objective whose
    unconstrained minimum is infeasible, so the constraints are active at the optimum."""
    rng = np.random.default_rng(seed)
    h_f = rng.normal(size=n_vars)
    mats = []
    for m in sizes:
        lin = rng.normal(size=(n_vars, m, m))
        lin = lin + lin.transpose(0, 2, 1)
        at_f = np.tensordot(h_f, lin, axes=1)
        # L0 = -I - sum h_f,i L_i: L(h_f) = -I
        mats.append((-np.eye(m) - at_f, lin))
    F = rng.normal(size=(n_obj, n_vars))
    f0 = -F @ (h_f + 3.0 * rng.normal(size=n_vars))   # minimum of ||f0 + F h|| away from h_f

    def lmis(h):
        return [L0 + np.tensordot(h, lin, axes=1) for L0, lin in mats]

    return lmis, (lambda h: f0 + F @ h), n_vars


def _worst(lmis, h):
    return max(float(np.linalg.eigvalsh((L + L.T) / 2).max()) for L in lmis(h))


def test_svec_is_clarabels_upper_triangle_by_columns():
    S = np.array([[1.0, 2.0, 4.0], [2.0, 3.0, 5.0], [4.0, 5.0, 6.0]])
    r2 = np.sqrt(2.0)
    assert np.allclose(svec(S), [1.0, 2.0 * r2, 3.0, 4.0 * r2, 5.0 * r2, 6.0])


def test_affine_coefficients_are_exact_for_an_affine_function():
    rng = np.random.default_rng(3)
    A, b = rng.normal(size=(4, 3, 5)), rng.normal(size=(4, 3))
    f0, F = affine_coefficients(lambda h: b + np.tensordot(A, h, axes=1), 5)
    h = rng.normal(size=5)
    assert np.allclose(f0 + F @ h, (b + np.tensordot(A, h, axes=1)).ravel(), atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_min_norm_lmi_matches_clarabel_and_holds_with_the_margin(seed):
    lmis, obj, n = _random_problem(seed)
    margin = 1e-6
    ours = min_norm_lmi(lmis, obj, n, margin=margin, gap_tol=1e-9)
    ref = min_norm_lmi_clarabel(lmis, obj, n, margin=margin)
    assert ours.status == "optimal" and ref.status in ("optimal", "optimal_inaccurate")
    assert _worst(lmis, ours.h) <= -margin * (1 - 1e-3)
    v_ours, v_ref = np.linalg.norm(obj(ours.h)), np.linalg.norm(obj(ref.h))
    assert v_ours == pytest.approx(v_ref, rel=1e-5)
    # the constraints are active: the unconstrained least-squares point violates them
    h_ls = np.linalg.lstsq(affine_coefficients(obj, n)[1], -obj(np.zeros(n)), rcond=None)[0]
    assert _worst(lmis, h_ls) > 0 and v_ours > np.linalg.norm(obj(h_ls)) + 1e-6


def test_min_norm_lmi_from_an_infeasible_start_and_a_warm_one():
    lmis, obj, n = _random_problem(7)
    cold = min_norm_lmi(lmis, obj, n, margin=1e-6, gap_tol=1e-9)
    assert _worst(lmis, np.zeros(n)) > 0  # 0 is not feasible: the infeasible start is exercised
    warm = min_norm_lmi(lmis, obj, n, margin=1e-6, gap_tol=1e-9, x0=cold.h)
    assert warm.status == "optimal"
    assert np.linalg.norm(obj(warm.h)) == pytest.approx(np.linalg.norm(obj(cold.h)), rel=1e-6)


def test_min_norm_lmi_on_infeasible_lmis_is_not_optimal():
    # [[1 + h, 0], [0, 1 - h]] <= -margin I has no solution
    def lmis(h):
        return [np.diag([1.0 + h[0], 1.0 - h[0]])]

    out = min_norm_lmi(lmis, lambda h: h, 1, margin=1e-6, max_iter=60)
    assert out.status != "optimal"
    assert out.h is None or _worst(lmis, out.h) > 0


def _random_linear_problem(seed: int, n_vars: int = 8, sizes=(5, 4)):
    """min c'x over affine LMIs (margin 1e-6) with a known interior point x_f and a box |x_i| <= 10
    (bounded); the second block leaves out the last two variables."""
    rng = np.random.default_rng(seed)
    x_f = rng.uniform(-1, 1, n_vars)
    mats = []
    for k, m in enumerate(sizes):
        lin = rng.normal(size=(n_vars, m, m))
        lin = lin + lin.transpose(0, 2, 1)
        if k == 1:
            lin[-2:] = 0.0
        mats.append((-np.eye(m) - np.tensordot(x_f, lin, axes=1), lin))
    c = rng.normal(size=n_vars)

    def lmis(x):
        return [L0 + np.tensordot(x, lin, axes=1) + 1e-6 * np.eye(L0.shape[0]) for L0, lin in mats] + [
            np.diag(x - 10.0), np.diag(-x - 10.0)]

    return lmis, c, n_vars


def _clarabel_status(lmis, c, n):
    """(cvxpy status, optimum) of min c'x subject to every matrix of ``lmis(x)`` <= 0, by Clarabel."""
    import cvxpy as cp

    x = cp.Variable(n)
    L0s = lmis(np.zeros(n))
    cons = []
    for j, L0 in enumerate(L0s):
        expr = L0 + sum(x[i] * (lmis(np.eye(n)[i])[j] - L0) for i in range(n))
        cons.append((expr + expr.T) / 2 << 0)
    problem = cp.Problem(cp.Minimize(c @ x), cons)
    problem.solve(solver="CLARABEL")
    return problem.status, problem.value


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_min_linear_lmi_matches_clarabel(seed):
    lmis, c, n = _random_linear_problem(seed)
    ours = min_linear_lmi(lmis, c, n, gap_tol=1e-9, slack=1e-9)
    # the optimum is on the boundary: it may be approached from outside by at most the slack
    assert ours.status == "optimal" and _worst(lmis, ours.h) <= 1e-9
    _, value = _clarabel_status(lmis, c, n)
    assert float(c @ ours.h) == pytest.approx(value, rel=1e-6, abs=1e-7)


def test_affine_lmi_blocks_keep_only_the_variables_a_block_depends_on():
    lmis, _, n = _random_linear_problem(4)
    blocks = affine_lmi_blocks(lmis, n)
    assert list(blocks[0][2]) == list(range(n)) and list(blocks[1][2]) == list(range(n - 2))
    x = np.random.default_rng(5).normal(size=n)
    for (L0, A, idx), L in zip(blocks, lmis(x)):
        assert np.allclose(L0 + np.tensordot(x[idx], A, axes=1), L, atol=1e-12)


def test_min_linear_lmi_on_degenerate_problems_reports_what_it_found():
    # a constant block that is not negative definite: infeasible, before any iteration
    out = min_linear_lmi(lambda x: [np.array([[x[0] - 1.0]]), np.eye(2)], np.array([1.0]), 1)
    assert out.status == "infeasible" and out.h is None
    # a constant block that holds is ignored; the rest is solved
    out = min_linear_lmi(lambda x: [np.array([[-x[0] - 1.0]]), np.array([[x[0] - 3.0]]), -np.eye(2)],
                         np.array([1.0]), 1, gap_tol=1e-9, slack=1e-9)
    assert out.status == "optimal" and out.h[0] == pytest.approx(-1.0, abs=1e-6)
    # unbounded below (x0 -> -inf keeps [[x0, x1], [x1, x0]] negative definite): never "optimal"
    out = min_linear_lmi(lambda x: [np.array([[x[0], x[1]], [x[1], x[0]]])], np.array([1.0, 0.3]), 2, max_iter=60)
    assert out.status in ("user_limit", "error")
    # a variable in no block with a cost: unbounded, an answer but not "optimal"
    out = min_linear_lmi(lambda x: [np.array([[x[0] - 1.0]])], np.array([0.0, 1.0]), 2, max_iter=40)
    assert out.status != "optimal"


def test_min_norm_lmi_from_a_start_where_the_objective_is_zero():
    # ||h|| is 0 at h = 0, which is infeasible; the optimum of 1 - h0 - h1 < 0 is (0.5, 0.5)
    out = min_norm_lmi(lambda h: [np.array([[1.0 - h[0] - h[1]]])], lambda h: h, 2, margin=1e-6, gap_tol=1e-9)
    assert out.status == "optimal" and np.allclose(out.h, [0.5, 0.5], atol=1e-4)


def _random_infeasible_problem(seed: int, n_vars: int = 8, sizes=(5, 4), depth: float = 1e-2):
    """Affine LMIs L_j(x) < 0 with a built-in certificate of infeasibility: Z_j > 0 with sum_j <A_j[i], Z_j> = 0
    for every variable and sum_j <F_j(0), Z_j> = -depth (F_j = -L_j), so sum_j <F_j(x), Z_j> = -depth for
    every x and no x makes every F_j positive semidefinite. ``depth`` small: only just infeasible."""
    rng = np.random.default_rng(seed)
    Zs = []
    for m in sizes:
        W = rng.normal(size=(m, m))
        Zs.append(W @ W.T / m + 0.1 * np.eye(m))
    lins = []
    for m in sizes:
        lin = rng.normal(size=(n_vars, m, m))
        lins.append(lin + lin.transpose(0, 2, 1))
    zz = sum(float(np.vdot(Z, Z)) for Z in Zs)
    for i in range(n_vars):  # remove each variable's component along Z: A*(Z) = 0
        dot = sum(float(np.vdot(lin[i], Z)) for lin, Z in zip(lins, Zs))
        for lin, Z in zip(lins, Zs):
            lin[i] -= dot / zz * Z
    F0 = []
    for m in sizes:
        S = rng.normal(size=(m, m))
        F0.append(S + S.T)
    shift = (sum(float(np.vdot(S, Z)) for S, Z in zip(F0, Zs)) + depth) / zz
    F0 = [S - shift * Z for S, Z in zip(F0, Zs)]

    def lmis(x):
        return [-(S + np.tensordot(x, lin, axes=1)) for S, lin in zip(F0, lins)]

    return lmis, rng.normal(size=n_vars), n_vars, Zs


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_min_linear_lmi_and_cvxopt_agree_on_random_feasible_problems(seed):
    lmis, c, n = _random_linear_problem(seed)
    ours = min_linear_lmi(lmis, c, n, gap_tol=1e-9, slack=1e-9)
    ref = min_linear_lmi_cvxopt(lmis, c, n, gap_tol=1e-9)
    assert ours.status == "optimal" and ref.status == "optimal"
    assert float(c @ ours.h) == pytest.approx(float(c @ ref.h), rel=OPTIMUM_RTOL, abs=OPTIMUM_ATOL)
    assert _worst(lmis, ours.h) <= 1e-9 and _worst(lmis, ref.h) <= 1e-7


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_infeasible_problems_are_proved_infeasible_by_both_and_by_clarabel(seed):
    lmis, c, n, Zs = _random_infeasible_problem(seed)
    blocks = [(-L0, -A, idx) for L0, A, idx in affine_lmi_blocks(lmis, n)]
    # the built-in certificate, exact up to rounding: depth 1e-2 over an adjoint of ~1e-14 (2.9e11 at seed 0, measured)
    assert certificate_radius(blocks, Zs, n) > 1e10
    ours = min_linear_lmi(lmis, c, n)
    assert ours.status == "infeasible" and ours.h is None and ours.certificate_radius >= INFEASIBLE_RADIUS
    feas = min_linear_lmi(lmis, None, n)  # the feasibility problem: the same verdict
    assert feas.status == "infeasible"
    ref = min_linear_lmi_cvxopt(lmis, c, n)
    assert ref.status == "infeasible" and ref.certificate_radius >= INFEASIBLE_RADIUS
    assert _clarabel_status(lmis, c, n)[0] == "infeasible"  # a third solver, independent of both
    # the reconstruction's problem on the same LMIs (margin 1e-6): infeasible too
    out = min_norm_lmi(lmis, lambda x: x - 1.0, n, margin=1e-6)
    assert out.status == "infeasible" and out.h is None


def test_certificate_radius_of_a_hand_made_certificate():
    # F(h) = [[-1 - h, 0], [0, -1 + h]] >= 0 is impossible: Z = I gives <F(h), Z> = -2 for every h
    blocks = [(-np.eye(2), np.array([[[-1.0, 0.0], [0.0, 1.0]]]), np.array([0]))]
    assert certificate_radius(blocks, [np.eye(2)], 1) == np.inf
    # a Z that does not cancel the variable: any x with |x| >= 2 / 0.5 might be feasible, by this Z
    Z = np.diag([1.0, 0.5])
    assert certificate_radius(blocks, [Z], 1) == pytest.approx(1.5 / 0.5)
    # <S0, Z> >= 0: no certificate at all
    assert certificate_radius([(np.eye(2),) + blocks[0][1:]], [np.eye(2)], 1) == 0.0


def test_dense_backends_benchmark_smoke():
    """benchmarks.synthesis_bench --dense-backends on one small problem: it records, runs both and reports sane
    numbers (no timing asserted: a shared machine)."""
    from benchmarks.synthesis_bench import _compare_dense, _record_dense_problems

    lmis, c, n = _random_linear_problem(0)
    calls = _record_dense_problems(lambda: min_linear_lmi(lmis, c, n, gap_tol=1e-9, slack=1e-9))
    assert len(calls) == 1
    row = _compare_dense(*calls[0], repeats=1)
    assert row["small_sdp"]["status"] == row["cvxopt"]["status"] == "optimal"
    assert row["small_sdp"]["objective"] == pytest.approx(row["cvxopt"]["objective"], rel=OPTIMUM_RTOL, abs=OPTIMUM_ATOL)
    assert row["ratio_cvxopt_over_small_sdp"] > 0
