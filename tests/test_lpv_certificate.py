"""The proof for every parameter value (synthesis.lpv.certificate) and verify's every-load certificate."""

import numpy as np
import pytest

from rt_core.artifact import ControllerArtifact
from rt_core.schedule import PiecewiseAffine
from synthesis.export import DEFAULT_ARTIFACT
from synthesis.lpv.certificate import interval_margin, refine_knots, segment_brl, segment_margin


def _lmax(L):
    return float(np.linalg.eigvalsh((L + L.T) / 2).max())


def test_segment_margin_of_a_scalar_polynomial_is_its_distance_from_zero():
    # L(t) = -1 + c t (1 - t): largest value -1 + c / 4 at t = 1/2
    for c, expect in ((3.6, 0.1), (4.4, -0.1)):
        margin, t = segment_margin(np.array([[-1.0]]), np.array([[c]]), np.array([[-c]]))
        assert margin == pytest.approx(expect, abs=1e-3)
        if expect < 0:
            assert t == pytest.approx(0.5)   # the counterexample's location


@pytest.mark.parametrize("seed", range(6))
def test_segment_margin_never_claims_more_than_the_polynomial_has(seed):
    """Random 6 x 6 matrix polynomials: a positive margin means every sampled L(t) is below -margin; a negative
    one comes with a t where L really is not negative, or a bound that could not be closed."""
    rng = np.random.default_rng(seed)
    m = 6
    sym = lambda M: (M + M.T) / 2  # noqa: E731
    L0 = sym(rng.normal(size=(m, m))) - (6 + 3 * seed) * np.eye(m)
    L1, L2 = sym(rng.normal(size=(m, m))) * 4, sym(rng.normal(size=(m, m))) * 4
    margin, t = segment_margin(L0, L1, L2)
    sampled = max(_lmax(L0 + s * L1 + s * s * L2) for s in np.linspace(0, 1, 2001))
    if margin > 0:   # a proof: no sample may contradict it
        assert sampled <= -margin + 1e-9
    else:            # a counterexample, at the t returned
        assert _lmax(L0 + t * L1 + t * t * L2) >= 0 and sampled >= 0


@pytest.fixture(scope="module")
def default_loops():
    """The shipped default's closed loops on the design model at its knots, as verify builds them, and the
    pieces to build them elsewhere."""
    from synthesis import verify as V
    from synthesis.genplant import build_generalized_plant
    from synthesis.integral import integral_gain
    from synthesis.params import DesignParams

    art = ControllerArtifact.load(DEFAULT_ARTIFACT)
    design = DesignParams()
    dm = art.meta["design_model"]
    W, Vm, X_cl = (np.asarray(dm[k], dtype=float) for k in ("W", "V", "X_cl"))
    ctrl = V._peeled(V.split_channels(art)[0], integral_gain(design.weights))
    return dict(art=art, gp=build_generalized_plant(design, 1), W=W, V=Vm, X_cl=X_cl,
                P1=np.asarray(dm["X_cl_1"]) - X_cl, w0=float(dm["omega_0"]), ys=float(dm["y_scale"]),
                rate=float(dm["rate_scaled"]), ctrl=ctrl)


def _certificate(d, ctrl):
    from synthesis.verify import _interval_certificate

    return _interval_certificate(d["art"], d["gp"], d["W"], d["V"], d["w0"], d["ys"], ctrl, d["X_cl"], d["P1"],
                                 d["art"].gamma, d["rate"])


def test_the_shipped_default_is_proven_for_every_load_and_its_grid_knots_alone_are_not(default_loops):
    d = default_loops
    cert = _certificate(d, d["ctrl"])
    assert cert["every_load"] and cert["level"] <= 1.1 * d["art"].gamma and cert["interval_min_margin"] > 0
    assert cert["affinity_error"] < 1e-9 and cert["interval_segments"] == d["art"].n_segments
    # the same controller at the synthesis grid's 7 loads only, interpolated affinely in between (the earlier
    # shipped schedule): the BRL fails between knots, and the proof finds where
    grid = np.linspace(d["art"].F_x_min, d["art"].F_x_max, 7)
    coarse = PiecewiseAffine.through(grid, [dict(zip("ABCD", d["ctrl"].at(F))) for F in grid]).select(tuple("ABCD"))
    bad = _certificate(d, coarse)
    assert not bad["every_load"] and bad["interval_min_margin"] < 0
    assert 3327 < bad["interval_worst_load_N"] < 3925   # the top segment


def test_refine_knots_from_the_synthesis_grid_finds_the_shipped_knots(default_loops):
    """Halving the segments whose proof fails, from the 7 grid loads, with the shipped controller as the
    'exact' one, ends on the shipped knots (the synthesis' refinement made them the same way), all proven."""
    from synthesis.lmi import closed_loop
    from synthesis.verify import _scaled_controller

    d = default_loops
    art, F0, F1 = d["art"], d["art"].F_x_min, d["art"].F_x_max
    w, U = np.linalg.eigh(d["X_cl"] + 0.5 * d["P1"])
    T = U / np.sqrt(w)
    Ti = np.linalg.inv(T)

    def loop_at(lam):
        F = F0 + lam * (F1 - F0)
        A, B, C, D = closed_loop(d["gp"].at(F).scaled(d["w0"], d["ys"]).projected(d["W"], d["V"]),
                                 *_scaled_controller(d["ctrl"].at(F), d["w0"], d["ys"]))
        return Ti @ A @ T, Ti @ B, C @ T, D

    knots, margins = refine_knots(np.linspace(0, 1, 7), loop_at, lambda lam: T.T @ (d["X_cl"] + lam * d["P1"]) @ T,
                                  (d["rate"], -d["rate"]), 1.01 * art.gamma)
    assert np.asarray(knots) * (F1 - F0) + F0 == pytest.approx(art.knots, abs=1e-6)
    assert all(m > 0 for m, _ in margins)


def _affine_plant(points: int):
    """The Wu interconnection at rho = 0 with A(rho) = A_0 + rho A_1 (affine), on ``points`` grid points of [-1, 1]."""
    from synthesis.lpv import GriddedLPV, wu1996

    A0, B, C, D = wu1996.plant_matrices(0.0)
    A1 = np.zeros_like(A0)
    A1[0, 0], A1[1, 2] = 0.6, 0.8
    return GriddedLPV.from_function(lambda r: (A0 + r * A1, B, C, D), np.linspace(-1, 1, points), n_u=2, n_y=2)


def test_lpvnorm_between_affine_proves_every_rho_of_an_affine_plant_and_says_where_it_cannot():
    from synthesis.lpv import lpvnorm, lpvsyn, wu1996

    plant = _affine_plant(5)
    K = lpvsyn(plant, quadratic=True).controller
    grid_only = lpvnorm(plant, K, quadratic=True)
    assert grid_only.certificate["every_load"] is False
    proven = lpvnorm(plant, K, quadratic=True, between="affine")
    cert = proven.certificate
    assert cert["every_load"] and cert["level"] == pytest.approx(proven.gamma) and cert["interval_min_margin"] > 0
    # a frozen loop between the grid points (plant and K interpolated, as assumed) stays below the level proven
    import control
    from synthesis.lpv.core import Vertex, closed_loop

    for r in (-0.9, -0.3, 0.1, 0.77):
        A, B, C, D = plant.at(r)
        v = Vertex(A=A, B1=B[:, :5], B2=B[:, 5:], C1=C[:4], C2=C[4:], D11=D[:4, :5], D12=D[:4, 5:], D21=D[4:, :5])
        assert float(control.norm(control.ss(*closed_loop(v, *K.at(r))), p="inf", tol=1e-8)) <= cert["level"]
    # a controller whose A depends on d rho/dt (the Wu design's): not what the proof takes, and it says so
    wu = wu1996.plant()
    bad = lpvnorm(wu, lpvsyn(wu).controller, between="affine").certificate
    assert bad["every_load"] is False and "rate-dependent controller" in bad["interval_error"]
