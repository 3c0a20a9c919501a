"""Compiled step against the numpy reference; clamping, saturation, anti-windup, non-finite inputs, no allocation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from rt_core.artifact import ControllerArtifact, random_artifact
from rt_core.controller import DEFAULT_U_LIMIT_V, Controller
from rt_core.kernel import make_limits, new_work, pack_matrices, reference_step, step_kernel
from rt_core.status import StepStatus

#: relative agreement of compiled and numpy steps; the issue's figure. Both evaluate the same sums in
#: float64 (different order: BLAS vs. reassociated loops), so the difference is a few ulps per step and
#: does not grow for a contractive controller.
REL_TOL = 1e-12
#: absolute floor when the reference value is ~0 (outputs are O(1e-2..1) V here)
ABS_FLOOR = 1e-12


def _assert_close(got, ref):
    scale = max(float(np.max(np.abs(ref))), ABS_FLOOR / REL_TOL)
    assert np.max(np.abs(got - ref)) <= REL_TOL * scale, (got, ref)


def _kernel_state(art: ControllerArtifact, u_limit_V: float):
    return (pack_matrices(art), make_limits(art.F_x_min, art.F_x_max, u_limit_V, art.knots[1:-1]), np.zeros(art.n_states),
            np.zeros(art.n_u), new_work(art.n_states, art.n_u, art.n_y))


@pytest.mark.parametrize("n_states, seed, anti_windup, block, segments", [
    (44, 0, False, True, 1), (44, 1, True, True, 1), (20, 2, True, False, 1), (7, 3, False, False, 1),
    (1, 4, True, False, 1), (34, 5, True, True, 8), (6, 6, False, False, 2)])
def test_compiled_equals_numpy_reference_over_long_sequences(n_states, seed, anti_windup, block, segments):
    art = random_artifact(n_states, seed=seed, anti_windup=anti_windup, block_diagonal=block, n_segments=segments)
    u_limit = 0.3  # low enough that a part of the samples saturate
    mats, lims, x, u, work = _kernel_state(art, u_limit)
    xr = np.zeros(n_states)
    rng = np.random.default_rng(100 + seed)
    seen = StepStatus.OK
    for k in range(5000):
        y = rng.standard_normal(2) * (3.0 if k % 500 < 50 else 0.3)
        F = rng.uniform(0.0, 6000.0)  # beyond both ends of [337, 5000] N: clamping is exercised
        s = step_kernel(mats, lims, x, y, F, u, work)
        xr, ur, sr = reference_step(art, xr, y, F, u_limit)
        assert s == sr
        seen |= StepStatus(s)
        _assert_close(x, xr)
        _assert_close(u, ur)
    assert StepStatus.SATURATED in seen and StepStatus.FX_CLAMPED in seen


def test_clamping_uses_the_range_end_and_flags():
    art = random_artifact(6, seed=5)
    for F, F_end in ((100.0, art.F_x_min), (9000.0, art.F_x_max), (-5.0, art.F_x_min)):
        mats, lims, x, u, work = _kernel_state(art, 100.0)
        x[:] = 0.1
        s = step_kernel(mats, lims, x, np.array([0.2, -0.1]), F, u, work)
        x2, u2, w2 = (np.full(6, 0.1), np.zeros(2), new_work(6, 2))
        s2 = step_kernel(mats, lims, x2, np.array([0.2, -0.1]), F_end, u2, w2)
        assert s == StepStatus.FX_CLAMPED and s2 == StepStatus.OK
        np.testing.assert_array_equal(u, u2)
        np.testing.assert_array_equal(x, x2)


def test_saturation_clips_and_flags():
    art = random_artifact(6, seed=6)
    mats, lims, x, u, work = _kernel_state(art, 0.05)
    x[:] = 5.0
    s = step_kernel(mats, lims, x, np.array([10.0, -10.0]), 2500.0, u, work)
    assert s & StepStatus.SATURATED
    assert np.all(np.abs(u) <= 0.05) and np.any(np.abs(u) == 0.05)


@pytest.mark.parametrize("bad", [(np.nan, 0.0, 2500.0), (0.0, np.inf, 2500.0), (0.0, 0.0, np.nan),
                                 (0.0, 0.0, -np.inf)])
def test_nonfinite_input_outputs_zero_and_holds_state(bad):
    art = random_artifact(6, seed=7)
    mats, lims, x, u, work = _kernel_state(art, 10.0)
    x[:] = np.arange(6) * 0.1
    u[:] = 3.0
    before = x.copy()
    s = step_kernel(mats, lims, x, np.array(bad[:2]), bad[2], u, work)
    assert s == StepStatus.NONFINITE_INPUT
    np.testing.assert_array_equal(u, 0.0)
    np.testing.assert_array_equal(x, before)


def test_nonfinite_result_outputs_zero_and_holds_state():
    art = random_artifact(2, seed=8)
    arrays = art.to_arrays()
    huge = np.full((2, 2), 1e308)  # finite matrices whose product overflows to inf
    arrays.update(Ad_e=huge, Ad_g=np.zeros((2, 2)))
    arrays.pop("meta")
    bad = ControllerArtifact(**arrays, meta={})
    mats, lims, x, u, work = _kernel_state(bad, 10.0)
    x[:] = 10.0
    s = step_kernel(mats, lims, x, np.array([0.0, 0.0]), 2500.0, u, work)
    assert s & StepStatus.NONFINITE_STATE
    np.testing.assert_array_equal(u, 0.0)
    np.testing.assert_array_equal(x, 10.0)


@pytest.mark.parametrize("anti_windup", [False, True])
def test_recovery_after_saturation_returns_to_unsaturated_trajectory(anti_windup):
    art = random_artifact(12, seed=9, anti_windup=anti_windup)
    free = Controller(art, u_limit_V=1e6)  # never saturates
    sat = Controller(art, u_limit_V=0.05)
    rng = np.random.default_rng(9)
    pulse = 400
    flags = []
    diffs = []
    for k in range(3000):
        y = rng.standard_normal(2) * (5.0 if k < pulse else 1e-3)
        F = 2500.0
        uf = free.step(y, F)
        us = sat.step(y, F)
        flags.append(bool(sat.last_status & StepStatus.SATURATED))
        diffs.append(np.max(np.abs(us - uf)))
    assert any(flags[:pulse]) and not any(flags[pulse + 200:])
    # a contraction with norm <= 0.95 forgets the saturated episode geometrically: 0.95**2000 ~ 1e-45
    assert np.max(np.abs(sat.state - free.state)) <= 1e-12
    assert diffs[-1] <= 1e-12 and diffs[pulse] > 1e-6


def _integrator_artifact(Lw: float | None) -> ControllerArtifact:
    # two decoupled discrete integrators x+ = x + b y, u = c x: the textbook case of integrator windup
    b, c = 0.01, 1.0
    eye, z = np.eye(2), np.zeros((2, 2))
    kw = {} if Lw is None else {"Lw_e": Lw * eye, "Lw_g": z}
    return ControllerArtifact(A_e=z, A_g=z, B_e=b * eye / 2e-4, B_g=z, C_e=c * eye, C_g=z, D_e=z, D_g=z,
                              Ad_e=eye, Ad_g=z, Bd_e=b * eye, Bd_g=z, Cd_e=c * eye, Cd_g=z, Dd_e=z, Dd_g=z,
                              Ts=2e-4, F_x_min=337.0, F_x_max=5000.0, gamma=1.0, meta={}, **kw)


def test_anti_windup_keeps_state_bounded_under_sustained_saturation():
    u_limit = 1.0
    y = np.array([1.0, -1.0])
    plain = Controller(_integrator_artifact(None), u_limit_V=u_limit)
    aw = Controller(_integrator_artifact(0.5), u_limit_V=u_limit)
    for _ in range(20_000):
        plain.step(y, 2500.0)
        aw.step(y, 2500.0)
    # without anti-windup the integrator keeps integrating: x = 20000 * 0.01 = 200
    assert np.allclose(np.abs(plain.state), 200.0)
    # with it, x converges to the fixed point of x+ = x + b y + Lw (u_lim - c x): |x| = u_lim + b/Lw = 1.02
    assert np.allclose(np.abs(aw.state), 1.02)
    # when the error reverses, the anti-windup output leaves saturation within a few samples (|x| - 1 = 0.02,
    # 0.01 per sample); the wound-up one stays saturated for ~(200 - 1) / 0.01 samples
    for _ in range(5):
        plain.step(-y, 2500.0)
        u_aw = aw.step(-y, 2500.0)
    assert plain.last_status & StepStatus.SATURATED
    assert not aw.last_status & StepStatus.SATURATED and np.all(np.abs(u_aw) < u_limit)


@njit(cache=False)
def _many_steps(mats, lims, x, y, F, u, work, n):
    s = 0
    for k in range(n):
        s |= step_kernel(mats, lims, x, y, F + k * 1e-3, u, work)
    return s


def test_step_does_not_allocate():
    from numba.core.runtime import _nrt_python, rtsys

    art = random_artifact(44, seed=10, anti_windup=True)
    mats, lims, x, u, work = _kernel_state(art, 0.01)  # saturating: the anti-windup branch runs too
    y = np.array([0.5, -0.5])
    _many_steps(mats, lims, x, y, 2000.0, u, work, 1)
    _nrt_python.memsys_enable_stats()
    a0 = rtsys.get_allocation_stats().alloc
    _many_steps(mats, lims, x, y, 2000.0, u, work, 10)
    a1 = rtsys.get_allocation_stats().alloc
    _many_steps(mats, lims, x, y, 2000.0, u, work, 100_000)
    a2 = rtsys.get_allocation_stats().alloc
    # allocations of a call are the boxing of its arguments: the same for 10 and 100000 steps
    assert a2 - a1 == a1 - a0


# -- embedding API ------------------------------------------------------------------------------------

def test_controller_u_limit_defaults(tmp_path):
    with_meta = random_artifact(4, seed=11, u_limit_V=7.5)
    without = random_artifact(4, seed=11)
    assert Controller.from_artifact(with_meta.save(tmp_path / "a.npz")).u_limit_V == 7.5
    assert Controller.from_artifact(without.save(tmp_path / "b.npz")).u_limit_V == DEFAULT_U_LIMIT_V
    assert Controller(with_meta, u_limit_V=2.0).u_limit_V == 2.0
    with pytest.raises(ValueError, match="u_limit_V: expected a finite number > 0 V, got -1.0"):
        Controller(without, u_limit_V=-1.0)


#: the scheduling filter's peak rate on the paper's noisy step may use at most this share of the
#: synthesis' 1e5 N/s rate bound (issue 14: bound / 2); measured 0.34 with the 10 Hz default
SCHED_RATE_SHARE_MAX = 0.5


def test_scheduling_filter_limits_the_rate_of_a_noisy_step_and_matches_its_reference():
    from hil.profiles import step_profile
    from rt_core.kernel import DEFAULT_SCHED_LOWPASS_HZ, schedule_alpha, schedule_filter_reference

    art = random_artifact(4, seed=21, F_x_min=337.0, F_x_max=4300.0)
    Ts = art.Ts
    prof = step_profile()
    t = np.arange(0.0, prof.duration_s, Ts)
    F = np.array([float(np.ravel(prof.evaluate(tt))[0]) for tt in t])
    F_meas = F + np.random.default_rng(3).standard_normal(F.size)  # the load cell's 1 N rms
    raw_peak = float(np.abs(np.diff(F_meas)).max() / Ts)
    c = Controller(art)  # the default corner
    assert c.sched_lowpass_hz == DEFAULT_SCHED_LOWPASS_HZ
    F_s = np.empty_like(F)
    for k, f in enumerate(F_meas):
        c.step([0.0, 0.0], f)
        F_s[k] = c.scheduling_load_N
    # the compiled filter is the documented one, to rounding
    np.testing.assert_allclose(F_s, schedule_filter_reference(F_meas, schedule_alpha(DEFAULT_SCHED_LOWPASS_HZ, Ts)),
                               rtol=1e-12)
    peak = float(np.abs(np.diff(F_s)).max() / Ts)
    assert raw_peak > 0.6e5  # the raw signal is the problem the filter is for (7.2e4 N/s measured)
    assert peak <= SCHED_RATE_SHARE_MAX * 1e5, peak
    assert F_s[-1] == pytest.approx(F[-1], abs=10.0)  # and it follows the load
    c.reset()
    assert math.isnan(c.scheduling_load_N)
    c.step([0.0, 0.0], 2050.0)
    assert c.scheduling_load_N == 2050.0  # a restarted filter takes the first load as it is
    with pytest.raises(ValueError, match=r"scheduling low-pass: expected 0 \(off\) or a corner in"):
        Controller(art, sched_lowpass_hz=1e5)
    with pytest.raises(ValueError, match="sched_lowpass_hz: expected a number in Hz"):
        Controller(art, sched_lowpass_hz="20")


def test_controller_step_state_reset_and_status():
    art = random_artifact(8, seed=12)
    c = Controller(art, sched_lowpass_hz=0.0)  # the raw load schedules: the reference's convention
    out = np.zeros(2)
    u1 = c.step([0.1, 0.2], 2500.0)
    x1 = c.state
    c.reset()
    assert np.all(c.state == 0) and c.last_status == StepStatus.OK
    s = c.step_into(np.array([0.1, 0.2]), 2500.0, out)
    np.testing.assert_array_equal(out, u1)
    np.testing.assert_array_equal(c.state, x1)
    assert s == StepStatus.OK
    c.step([0.1, 0.2], 100.0)
    assert c.last_status == StepStatus.FX_CLAMPED
    # bumpless start: a state set from outside is the one the next step uses
    c.state = x1
    xr, ur, _ = reference_step(art, x1, np.array([0.0, 0.0]), 3000.0, c.u_limit_V)
    np.testing.assert_allclose(c.step([0.0, 0.0], 3000.0), ur, rtol=REL_TOL, atol=ABS_FLOOR)
    with pytest.raises(ValueError, match=r"state: expected shape \(8,\), got \(3,\)"):
        c.state = np.zeros(3)
    with pytest.raises(ValueError, match="state: expected all entries finite"):
        c.state = np.full(8, np.nan)
    with pytest.raises(ValueError, match=r"y: expected shape \(2,\), got \(3,\)"):
        c.step([0.0, 0.0, 0.0], 2500.0)
    c.state = x1
    returned = c.state
    returned[:] = 99.0  # a copy: the controller's state is untouched
    np.testing.assert_array_equal(c.state, x1)


def test_make_limits_rejects_knots_outside_or_out_of_order():
    with pytest.raises(ValueError, match="interior knots"):
        make_limits(337.0, 5000.0, 2.5, [6000.0])
    with pytest.raises(ValueError, match="interior knots"):
        make_limits(337.0, 5000.0, 2.5, [3000.0, 2000.0])
    assert make_limits(337.0, 5000.0, 2.5, [2000.0]).tolist() == [337.0, 5000.0, 2.5, 1.0, 0.0, 2000.0]


def test_more_knots_than_segments_never_reads_past_the_last_segment():
    art = random_artifact(4, seed=2, n_segments=2)
    mats, _, x, u, work = _kernel_state(art, 10.0)
    lims = make_limits(art.F_x_min, art.F_x_max, 10.0, [1000.0, 2000.0, 3000.0, 4000.0])  # 5 segments' worth
    x[:] = 0.1
    step_kernel(mats, lims, x, np.array([0.2, -0.1]), art.F_x_max, u, work)
    xr, ur, _ = reference_step(art, np.full(4, 0.1), np.array([0.2, -0.1]), art.F_x_max, 10.0)
    _assert_close(x, xr)  # the last segment, as at F_x_max
    _assert_close(u, ur)


#: the shipped default controller (an integrator in each output, unstable on its own: issue 14)
DEFAULT_ARTIFACT_PATH = __import__("pathlib").Path(__file__).resolve().parent.parent / "rt_core" / "data" / "controller_default.npz"


@pytest.mark.parametrize("broken", ["y frozen", "y disconnected", "load stuck"])
def test_a_broken_loop_stays_bounded_and_is_flagged(broken):
    """What a rig sees when the loop breaks (issue 14): outputs within the limit, the state bounded by
    the anti-windup, and SENSOR_STUCK / LOAD_STUCK from the DEFAULT_STUCK_SAMPLES-th repeat on."""
    from rt_core.kernel import DEFAULT_STUCK_SAMPLES

    art = ControllerArtifact.load(DEFAULT_ARTIFACT_PATH)
    c = Controller(art)
    rng = np.random.default_rng(5)
    live, dead = 1000, 5000  # 0.2 s closed-loop-like inputs, then 1 s broken
    y_frozen = np.array([0.02, -0.01])  # V: a strain amplifier stuck at an offset
    us, xs, sts = [], [], []
    for k in range(live + dead):
        y = 1e-3 * rng.standard_normal(2)
        F = 2500.0 + rng.standard_normal()
        if k >= live:
            if broken == "y frozen":
                y = y_frozen
            elif broken == "y disconnected":
                y = np.zeros(2)
            else:
                F = 2500.125
        us.append(c.step(y, F))
        xs.append(float(np.abs(c.state_array).max()))
        sts.append(int(c.last_status))
    u, x, st = np.array(us), np.array(xs), np.array(sts)
    bit = StepStatus.LOAD_STUCK if broken == "load stuck" else StepStatus.SENSOR_STUCK
    flagged = np.flatnonzero(st & int(bit))
    # the broken value arrives at sample `live` and repeats from live + 1 on
    assert flagged.size and flagged[0] == live + DEFAULT_STUCK_SAMPLES, flagged[:3]
    assert np.all(st[flagged[0]:] & int(bit))           # and it stays flagged
    assert not np.any(st[:live] & (int(StepStatus.SENSOR_STUCK) | int(StepStatus.LOAD_STUCK)))
    assert np.all(np.isfinite(u)) and np.abs(u).max() <= c.u_limit_V
    assert np.all(np.isfinite(x))
    # bounded: with y frozen the output saturates and the anti-windup observer (spectral radius < 1)
    # takes the state towards a fixed point, its increments shrinking; unsaturated (y = 0, load stuck)
    # the state stays small (measured over 5 s: 0.003 -> 0.022 and 0.064 where y frozen reaches 8.6)
    if broken == "y frozen":
        d_last, d_prev = x[-1] - x[-1001], x[-1001] - x[-2001]
        assert 0 <= d_last <= d_prev, (d_prev, d_last)
    else:
        assert x.max() < 0.05
