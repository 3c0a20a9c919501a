"""rt_core.schedule.PiecewiseAffine: the one evaluation of "M_e + F_x M_g on segment s"."""

from __future__ import annotations

import numpy as np
import pytest

from rt_core.artifact import random_artifact, schedule_through
from rt_core.schedule import PiecewiseAffine
from synthesis.discretize import affine_through

#: knot values reproduced and segments agreeing at a knot: the interpolation's round-off, relative to the
#: largest entry (a few ulp of |M| ~ 1 scaled by F ~ 5e3 in the offset; 1e-12 leaves room)
ROUNDOFF_RTOL = 1e-12

KNOTS = np.array([337.0, 1000.0, 2500.5, 4300.0])


@pytest.fixture
def values() -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(4)
    return [{"A": rng.standard_normal((3, 3)), "B": rng.standard_normal((3, 2))} for _ in KNOTS]


@pytest.fixture
def sched(values) -> PiecewiseAffine:
    return PiecewiseAffine.through(KNOTS, values)


def test_through_reproduces_the_knot_values(sched, values):
    assert sched.names == ("A", "B") and sched.n_segments == 3
    assert sched.e["A"].shape == sched.g["A"].shape == (3, 3, 3) and sched.e["B"].shape == (3, 3, 2)
    for F, v in zip(KNOTS, values):
        for M, want in zip(sched.at(F), (v["A"], v["B"])):
            np.testing.assert_allclose(M, want, rtol=0, atol=ROUNDOFF_RTOL * np.abs(want).max())


def test_through_is_continuous_at_the_knots(sched):
    for s in range(1, sched.n_segments):
        for name in sched.names:
            (left,) = sched.at(KNOTS[s], name, segment=s - 1)
            (right,) = sched.at(KNOTS[s], name, segment=s)
            np.testing.assert_allclose(left, right, rtol=0, atol=ROUNDOFF_RTOL * np.abs(left).max())


def test_each_segment_is_affine_and_evaluates_its_own_matrices(sched):
    for F in (400.0, 999.9, 1000.0, 3000.0, 4300.0):
        s = sched.segment_of(F)
        Ae, Ag, Be, Bg = sched.segment(s, ("A", "B"))
        A, B = sched.at(F)
        np.testing.assert_array_equal(A, Ae + F * Ag)
        np.testing.assert_array_equal(B, Be + F * Bg)
        (B_only,) = sched.at(F, "B")
        np.testing.assert_array_equal(B_only, B)


def test_segment_of_at_the_knots_and_clamped_outside(sched):
    # an interior knot belongs to the segment on its right; the last knot to the last segment
    assert [sched.segment_of(F) for F in KNOTS] == [0, 1, 2, 2]
    assert [sched.segment_of(F) for F in np.nextafter(KNOTS[1:3], -np.inf)] == [0, 1]
    assert sched.segment_of(-1e9) == 0 and sched.segment_of(0.0) == 0
    assert sched.segment_of(1e9) == 2 and sched.segment_of(np.inf) == 2 and sched.segment_of(np.nan) == 2
    for F in (-50.0, 0.0, 336.0, 1200.0, 5000.0, 1e7):  # the rule of the artifact and of the compiled step
        assert sched.segment_of(F) == int(np.searchsorted(KNOTS[1:-1], F, side="right"))


def test_outside_the_knots_the_end_segment_is_extrapolated(sched):
    for F, s in ((100.0, 0), (6000.0, 2)):
        Ae, Ag = sched.segment(s, "A")
        np.testing.assert_array_equal(sched.at(F, "A")[0], Ae + F * Ag)


def test_affine_is_one_segment_through_both_ends():
    rng = np.random.default_rng(5)
    M0, M1 = rng.standard_normal((2, 4)), rng.standard_normal((2, 4))
    p = PiecewiseAffine.affine(337.0, {"M": M0}, 4300.0, {"M": M1})
    assert p.n_segments == 1 and p.segment_of(-1.0) == p.segment_of(1e6) == 0
    np.testing.assert_allclose(p.at(337.0)[0], M0, rtol=0, atol=ROUNDOFF_RTOL * 4300)
    np.testing.assert_allclose(p.at(4300.0)[0], M1, rtol=0, atol=ROUNDOFF_RTOL * 4300)
    np.testing.assert_allclose(p.at(0.5 * (337.0 + 4300.0))[0], 0.5 * (M0 + M1), rtol=0, atol=ROUNDOFF_RTOL * 4300)
    # the wrappers kept for existing callers are the same numbers
    e, g = affine_through(337.0, M0, 4300.0, M1)
    np.testing.assert_array_equal(e, p.e["M"][0])
    np.testing.assert_array_equal(g, p.g["M"][0])
    e, g = schedule_through([337.0, 4300.0], [M0, M1])
    assert e.shape == (2, 4)
    np.testing.assert_array_equal(e, p.e["M"][0])


def test_schedule_through_keeps_the_artifact_layout(values):
    e, g = schedule_through(KNOTS, [v["A"] for v in values])
    assert e.shape == g.shape == (3, 3, 3) and e.flags.writeable
    p = PiecewiseAffine.through(KNOTS, values)
    np.testing.assert_array_equal(e, p.e["A"])
    np.testing.assert_array_equal(g, p.g["A"])


def test_two_dimensional_arrays_are_one_segment_and_arrays_are_read_only_views():
    Ae, Ag = np.eye(2), np.ones((2, 2))
    p = PiecewiseAffine(knots=[1.0, 2.0], e={"A": Ae}, g={"A": Ag})
    assert p.e["A"].shape == (1, 2, 2) and np.shares_memory(p.e["A"], Ae)
    assert not p.e["A"].flags.writeable and Ae.flags.writeable  # the caller's array keeps its flags
    np.testing.assert_array_equal(p.at(1.5)[0], Ae + 1.5 * Ag)
    assert p == PiecewiseAffine(knots=np.array([1.0, 2.0]), e={"A": Ae[None]}, g={"A": Ag[None]})
    assert p != PiecewiseAffine(knots=[1.0, 3.0], e={"A": Ae}, g={"A": Ag})
    assert p.select(["A"]) == p


@pytest.mark.parametrize("knots, match", [
    ([337.0], r"knots: expected a 1-D array of at least 2 loads in N \(2: one affine segment\), got shape \(1,\)"),
    ([[337.0, 4300.0]], r"knots: expected a 1-D array .* got shape \(1, 2\)"),
    ([337.0, np.nan], r"knots: expected finite loads in N, got \[337.0, nan\]"),
    ([337.0, np.inf], r"knots: expected finite loads in N"),
    ([337.0, 2000.0, 2000.0, 4300.0],
     r"knots: expected strictly increasing loads in N, got 2000.0 then 2000.0 at index 1"),
    ([4300.0, 337.0], r"knots: expected strictly increasing loads in N, got 4300.0 then 337.0 at index 0"),
    (["a", "b"], r"knots: expected real loads in N, got dtype <U1"),
])
def test_invalid_knots_are_refused_with_a_message(knots, match):
    # the knots are checked first, whatever the matrices
    with pytest.raises(ValueError, match=match):
        PiecewiseAffine(knots=knots, e={"A": np.zeros((1, 1, 1))}, g={"A": np.zeros((1, 1, 1))})
    with pytest.raises(ValueError, match=match):
        PiecewiseAffine.through(knots, [{"A": np.zeros((1, 1))}] * 2)


@pytest.mark.parametrize("e, g, match", [
    ({"A": np.zeros((2, 1, 1))}, {"A": np.zeros((2, 1, 1))}, r"e\['A'\]: expected shape \(3, rows, cols\) for 4 knots"),
    ({"A": np.zeros((3, 1))}, {"A": np.zeros((3, 1))}, r"e\['A'\]: expected shape \(3, rows, cols\)"),
    ({"A": np.zeros((3, 1, 1))}, {"A": np.zeros((3, 1, 2))}, r"e\['A'\], g\['A'\]: expected equal shapes"),
    ({"A": np.zeros((3, 1, 1))}, {"B": np.zeros((3, 1, 1))}, r"e, g: expected the same names, got \['A'\] and \['B'\]"),
    ({"A": np.zeros((3, 1, 1), dtype=complex)}, {"A": np.zeros((3, 1, 1))}, r"e\['A'\]: expected a real matrix"),
])
def test_invalid_matrices_are_refused_with_a_message(e, g, match):
    with pytest.raises(ValueError, match=match):
        PiecewiseAffine(knots=KNOTS, e=e, g=g)


def test_bad_names_and_segments_are_named(sched, values):
    with pytest.raises(KeyError, match=r"unknown matrix 'C'; expected one of \('A', 'B'\)"):
        sched.at(1000.0, "C")
    with pytest.raises(IndexError, match=r"segment: expected an integer in \[0, 2\], got 3"):
        sched.segment(3)
    with pytest.raises(IndexError, match=r"segment: expected an integer in \[0, 2\], got -1"):
        sched.at(1000.0, segment=-1)
    with pytest.raises(ValueError, match=r"values_per_knot: expected one mapping per knot \(4\), got 3"):
        PiecewiseAffine.through(KNOTS, values[:3])
    with pytest.raises(ValueError, match=r"values_per_knot\[2\]: expected the names \['A', 'B'\] of knot 0"):
        PiecewiseAffine.through(KNOTS, values[:2] + [{"A": values[2]["A"]}] + values[3:])


def test_the_artifact_evaluates_through_its_schedule():
    art = random_artifact(6, seed=3, n_segments=3, anti_windup=True)
    sched = art.schedule
    assert sched.names == ("A", "B", "C", "D", "Ad", "Bd", "Cd", "Dd", "Lw")
    np.testing.assert_array_equal(sched.knots, art.knots)
    assert np.shares_memory(sched.e["Ad"], art.Ad_e)  # views of the file's arrays, no copy
    for F in (200.0, 337.0, 2000.0, 4999.0, 6000.0):
        assert art.segment_of(F) == sched.segment_of(F)
        for got, want in zip(art.discrete_at(F), sched.at(F, ("Ad", "Bd", "Cd", "Dd"))):
            np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(art.anti_windup_at(F), sched.at(F, "Lw")[0])
    affine = random_artifact(4, seed=1).schedule
    assert affine.n_segments == 1 and affine.names == ("A", "B", "C", "D", "Ad", "Bd", "Cd", "Dd")


def test_schedules_and_artifacts_pickle(sched):
    import pickle

    assert pickle.loads(pickle.dumps(sched)) == sched
    art = random_artifact(6, seed=3, n_segments=3, anti_windup=True)
    back = pickle.loads(pickle.dumps(art))
    assert back == art and back.schedule == art.schedule
    assert np.shares_memory(back.schedule.e["Ad"], back.Ad_e)  # rebuilt as views, not pickled twice
