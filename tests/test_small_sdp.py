"""synthesis.small_sdp: the dense primal-dual solver of the controller reconstructions, against Clarabel."""

import numpy as np
import pytest

from synthesis.small_sdp import affine_coefficients, min_norm_lmi, min_norm_lmi_clarabel, svec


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
