"""Compiled core of the emulator: one sample of the truth plant, the load profile, the loops.

Everything here is numba nopython code over preallocated arrays (no allocation in the per-sample
path). The data crossing the numba boundary travel in named bundles (``typing.NamedTuple``, read by
attribute in the compiled code): :class:`PlantModel` (what the plant is), :class:`PlantState` (what
changes: the state and the delay line), :class:`Profile` (the load profile), :class:`RunLimits`
(when a run stops), :class:`Rings` (rows handed to the writer and the shared counters) and, for the
in-process co-simulation, :class:`ControllerBundle` (the rt_core controller's arrays).

:func:`advance`, :func:`eval_profile`, :func:`simulate` and :func:`cosim_loop` are cached;
:func:`serve_loop` calls libzmq through ctypes pointers and is compiled once per process (numba
cannot cache it).

Integration of one sample ``[t_k, t_k + T)`` (see docs/hil.md):

- the reconstruction filter is linear and driven by the held u, so its state is propagated exactly
  with the matrix exponential, precomputed at the ``2 N + 1`` RK4 stage times of the sample
  (``E_nodes``, ``G_nodes``); the stack voltage at those times is limited to +-V_p_limit;
- the beam (F_x-dependent stiffness, F_x linear within the sample between the profile's values at t_k
  and t_k + T) and the strain amplifier are integrated with N classical RK4 sub-steps;
- away from the voltage limit the whole plane is linear over the sample and advanced exactly from a
  table of transition matrices over F_x.

Delay (``delay_samples`` d of the plant file, quantised to 1/N sample): the output the controller
computed from sensor frame k acts from ``t_k + (d - 0.5) T`` on, held (ZOH, half a sample of the
delay). With ``d - 0.5 = m + j/N`` the sample ``[t_k, t_k+1)`` sees ``u_{k-m-1}`` until sub-step j
and ``u_{k-m}`` after it (``u_a`` and ``u_b`` below; j = 0: ``u_{k-m}`` throughout). The lock-step
default, d = 1.5, is m = 1, j = 0: the answer to frame k-1 over the whole sample k.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from rt_core._native import ZMQ_DONTWAIT, now_ns, recv_block, recv_nowait, sleep_until_ns, zmq_send
from rt_core.kernel import step_kernel
from rt_core.protocol import SENSOR_FRAME_SIZE, nb_check_actuator, nb_pack_sensor

# --- ring buffer columns ---
C_T, C_F, C_FM, C_Y0, C_Y1, C_U0, C_U1, C_VP0, C_VP1, C_Q0, C_Q1, C_QT0, C_QT1 = range(13)
N_FCOLS = 13
I_STATUS, I_FLAGS, I_RTT, I_COMP = range(4)
N_ICOLS = 4

# --- plant flags (per row) ---
FLAG_SAT_Y = 1  #: the y stack voltage hit the limit during the sample
FLAG_SAT_Z = 2
FLAG_MISS = 4  #: real time: no answer to the previous sensor frame arrived in time; u held
FLAG_OVERRUN = 8  #: real time: the emulator finished the sample after its deadline
FLAG_CTRL_SAT = 16  #: the applied actuator frame carries StepStatus.SATURATED
#: real time: plant-side fail-safe (docs/protocol.md): no actuator frame applied for Timing.max_frame_age
#: periods, 0 V applied (the row also carries FLAG_MISS)
FLAG_FAILSAFE = 32

# --- control / counter slots (int64 array shared with Python) ---
# K_FAILSAFES: fail-safe entries; K_FS_CLEARS: exits (a frame applied again); K_FS_ACTIVE: 1 while in it;
# K_GAP_MAX: the longest run of periods without an applied actuator frame (real time)
(K_STOP, K_ROWS, K_WRITTEN, K_REASON, K_MISSES, K_LATE, K_OVERRUNS, K_SEND_FAIL, K_LOST, K_BAD, K_T0, K_STOP_ROW,
 K_SAT_RUN, K_FAILSAFES, K_FS_CLEARS, K_FS_ACTIVE, K_GAP_MAX) = range(17)
N_CTL = 17

# --- stop reasons ---
R_RUNNING, R_DURATION, R_Q_LIMIT, R_SATURATION, R_STOPPED, R_CTRL_TIMEOUT, R_SEND_FAILED, R_RECV_ERROR = range(8)
REASON_NAMES = ("running", "duration", "q_limit", "saturation", "stopped", "controller_timeout", "send_failed",
                "recv_error")

# --- delay line: info columns ---
D_STATUS, D_RTT, D_COMP = range(3)
#: rows of the delay line (a power of two, > the largest whole delay + 1)
DELAY_ROWS = 16

#: the exact path is used while the stack voltage stays below this fraction of the limit at every stage
#: node of the sample (2N+1 nodes, 3.0 us apart at N = 33; one dot product each). The filter output is
#: band-limited to ~2.2 kHz: between nodes 1/41 of that period apart a sinusoid of amplitude A rises at
#: most A (1 - cos(pi/41)) = 0.003 A above the larger node value (measured with random bang-bang
#: outputs: at most 0.55 %), inside the remaining 1 %
LIMIT_MARGIN = 0.99

#: the exact path's dot products may be reassociated and fused (vectorised): round-off only, the same in
#: every loop that calls it. Never 'nnan'/'ninf'.
_FASTMATH = {"reassoc", "contract"}

# _nrt=False on the per-sample functions: numba's flag (internal, in every release since 0.4x) that
# compiles a function without reference counting. They allocate nothing and only borrow arrays their
# caller owns, so there is nothing to count, and NRT would otherwise increment and decrement every
# array of the bundles (PlantModel has 27) with atomic operations on every call: measured 90 -> 24 ns
# for eval_profile alone, 5.4 -> 2.9 us per co-simulated sample with the shipped controller.

_SATURATED_BIT = 0x04  # rt_core.status.StepStatus.SATURATED (not imported: an IntEnum is not a numba constant)


class PlantModel(NamedTuple):
    """Everything the compiled plant reads (one plane; both planes are identical). Built by
    :func:`hil.emulator.pack_model`; units mm, N, s, t, V. Per plane the state is
    ``Z[p] = [x_rf (n_rf), eta (n), eta' (n), x_sg (n_sg)]``."""

    K_e_m: NDArray  #: (n, n) modal elastic stiffness per unit modal mass (mass-normalised at omega_3_scale = 1)
    K_g_m: NDArray  #: (n, n) modal geometric stiffness per N of axial load
    D_m: NDArray  #: (n, n) modal damping
    b_u: NDArray  #: (n,) modal force per V at the stack
    b_d: NDArray  #: (n,) modal force per N mm of imperfection moment
    c_strain: NDArray  #: (n,) strain at x_s per modal coordinate
    c_mid: NDArray  #: (n,) mid-span deflection (mm) per modal coordinate
    A_sg: NDArray  #: (n_sg, n_sg) strain amplifier (Butterworth, G_sg included)
    B_sg: NDArray  #: (n_sg,)
    C_sg: NDArray  #: (n_sg,)
    E_nodes: NDArray  #: (2N+1, n_rf, n_rf) reconstruction filter exp(A_rf tau_i), tau_i = i T / 2N
    G_nodes: NDArray  #: (2N+1, n_rf) int_0^tau_i exp(A_rf s) ds B_rf
    C_rf: NDArray  #: (n_rf,)
    D_rf: float
    V_z: NDArray  #: (2N+1, n_rf) unlimited stack voltage at node i = V_z[i] . x_rf(t_k) + V_a[i] u_a + V_b[i] u_b
    V_a: NDArray  #: (2N+1,)
    V_b: NDArray  #: (2N+1,) (at the switch node: the value just after it)
    V_z_left: NDArray  #: (n_rf,) the voltage just before the switch node: V_z_left . x_rf + V_a_left u_a
    V_a_left: float
    dK: NDArray  #: (G, n, n) static response of the modes not integrated (hil.truth.StaticResidual) on F_grid:
    db_u: NDArray  #: (G, n)   added to K_e_m - F K_g_m, b_u, b_d, c_strain, c_mid, interpolated linearly in F_x
    db_d: NDArray  #: (G, n)   (held at the table's ends outside it)
    dc_strain: NDArray  #: (G, n)
    dc_mid: NDArray  #: (G, n)
    r_u: NDArray  #: (G,) their strain per V at the stack
    r_d: NDArray  #: (G,) strain per N mm of moment
    q_u: NDArray  #: (G,) their mid-span deflection per V, mm
    q_d: NDArray  #: (G,) per N mm
    G_pa: float  #: piezo amplifier gain, V/V
    V_p_limit_V: float  #: stack voltage limit (+-), V
    M_0_Nmm: float  #: imperfection moment d = (M_0 + e F_x) [dir_y, dir_z], N mm
    e_mm: float
    dir_y: float
    dir_z: float
    q_per_V: float  #: eq. 53: q (mm) per V of y, 1 / (G_sg C_y,m)
    T_s: float  #: sample period, s
    noise_y_V: float  #: rms of the noise on each sampled y, V
    noise_F_N: float  #: rms of the load cell noise, N
    delay_whole: int  #: m: whole samples between the frame and the start of its output's action
    delay_substep: int  #: j: RK4 sub-step (0..N-1) of the sample at which u_a gives way to u_b
    F_grid: NDArray  #: (G,) loads of the exact-discretisation table and of the static response, N (uniform)
    Phi: NDArray  #: (G, nz, nz) transition matrix over one sample
    Gu_early: NDArray  #: (G, nz) response to u_a (held over the first j/N of the sample)
    Gu_late: NDArray  #: (G, nz) response to u_b (held over the rest)
    Ga: NDArray  #: (G, nz) response to d(t_k)
    Gb: NDArray  #: (G, nz) response to d(t_k+1) - d(t_k) (first-order hold)


class PlantState(NamedTuple):
    """What changes during a run: the planes' state and the delay line of controller outputs."""

    Z: NDArray  #: (2, nz) state of the y and z planes
    u_line: NDArray  #: (DELAY_ROWS, 2) controller output computed from sensor frame k, at row k % DELAY_ROWS, V
    info_line: NDArray  #: (DELAY_ROWS, 3) int64: its status word, round trip and compute time (ns, -1: none)
    work: NDArray  #: (10, max(nz, 2N+1)) scratch


class Profile(NamedTuple):
    """The load profile as the compiled code evaluates it (see :meth:`hil.profiles.LoadProfile.as_arrays`)."""

    code: int  #: 0 constant, 1 ramp, 2 step, 3 table
    par: NDArray  #: (5,) its numbers, N, N/s, s
    t_s: NDArray  #: table times, s
    F_N: NDArray  #: table loads, N


class RunLimits(NamedTuple):
    """When a run ends, and its noise seed."""

    n_max: int  #: samples (-1: until stopped)
    q_stop_mm: float  #: stop when |q| from strains exceeds this (0: never)
    sat_hold_samples: int  #: stop after this many samples of continuous saturation (0: never)
    seed: int  #: noise seed


class Rings(NamedTuple):
    """Rows handed to the writer and the counters shared with Python."""

    fbuf: NDArray  #: (R, N_FCOLS) float columns of each row
    ibuf: NDArray  #: (R, N_ICOLS) int64 columns
    ctl: NDArray  #: (N_CTL,) int64 control and counter slots (K_*)


class ControllerBundle(NamedTuple):
    """The rt_core controller's arrays for the co-simulation (:attr:`rt_core.controller.Controller.kernel_args`)."""

    mats: tuple  #: the 10 packed matrices of :func:`rt_core.kernel.pack_matrices`
    lims: NDArray  #: :func:`rt_core.kernel.make_limits`
    x: NDArray  #: controller state
    y: NDArray  #: (2,) scratch for the measured voltages
    u: NDArray  #: (2,) scratch for the output
    work: NDArray  #: the step's scratch


class Timing(NamedTuple):
    """Pacing of the served loop."""

    realtime: int  #: 1: own clock; 0: lock-step
    timeout_ns: int  #: lock-step: longest wait for one answer
    period_ns: int  #: real time: the sample period
    spin_ns: int  #: real time: sleep until this long before a tick, then spin
    max_frame_age: int  #: real time: periods without an applied actuator frame before 0 V is applied (0: never)


class Frames(NamedTuple):
    """Frame buffers of the served loop (rt_core.protocol) and the clock scratch."""

    raw_s: NDArray
    rec_s: NDArray
    raw_a: NDArray
    rec_a: NDArray
    ts: NDArray


@njit(cache=True, _nrt=False)
def eval_profile(code, par, tt, tF, t):  # pragma: no cover - compiled
    """F_x(t) in N: code 0 constant, 1 ramp, 2 step, 3 table (see hil.profiles)."""
    if code == 0:
        return par[0]
    if code == 1:
        return min(par[0] + par[1] * t, par[2])
    if code == 2:
        tau = t - par[2]
        if tau <= 0.0:
            return par[0]
        wn = par[3]
        z = par[4]
        s = np.sqrt(1.0 - z * z)
        wd = wn * s
        return par[0] + (par[1] - par[0]) * (1.0 - np.exp(-z * wn * tau) * (np.cos(wd * tau) + z / s * np.sin(wd * tau)))
    n = tt.shape[0]
    if t <= tt[0]:
        return tF[0]
    if t >= tt[n - 1]:
        return tF[n - 1]
    lo = 0
    hi = n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if tt[mid] <= t:
            lo = mid
        else:
            hi = mid
    w = (t - tt[lo]) / (tt[hi] - tt[lo])
    return tF[lo] + w * (tF[hi] - tF[lo])


@njit(cache=True, inline="always", _nrt=False)
def _load(prof, t):  # pragma: no cover - compiled
    return eval_profile(prof.code, prof.par, prof.t_s, prof.F_N, t)


@njit(cache=True, inline="always", _nrt=False)
def _grid_pos(pm, F):  # pragma: no cover - compiled
    """(j, w): F (N) between F_grid[j] and F_grid[j+1] at weight w, held at the table's ends."""
    ng = pm.F_grid.shape[0]
    pos = (F - pm.F_grid[0]) / (pm.F_grid[1] - pm.F_grid[0])
    pos = min(max(pos, 0.0), ng - 1.0)
    j = min(int(pos), ng - 2)
    return j, pos - j


@njit(cache=True, inline="always", _nrt=False)
def _deriv(pm, x, F, Vp, d, out):  # pragma: no cover - compiled
    """d/dt of [eta, eta', x_sg] at load F (N), stack voltage Vp (V) and moment d (N mm)."""
    n = pm.b_u.shape[0]
    ns = pm.B_sg.shape[0]
    j, w = _grid_pos(pm, F)
    v = 1.0 - w
    yb = (v * pm.r_u[j] + w * pm.r_u[j + 1]) * Vp + (v * pm.r_d[j] + w * pm.r_d[j + 1]) * d
    for i in range(n):
        out[i] = x[n + i]
        yb += (pm.c_strain[i] + v * pm.dc_strain[j, i] + w * pm.dc_strain[j + 1, i]) * x[i]
    for i in range(n):
        acc = (pm.b_u[i] + v * pm.db_u[j, i] + w * pm.db_u[j + 1, i]) * Vp \
            + (pm.b_d[i] + v * pm.db_d[j, i] + w * pm.db_d[j + 1, i]) * d
        for k in range(n):
            acc -= (pm.K_e_m[i, k] - F * pm.K_g_m[i, k] + v * pm.dK[j, i, k] + w * pm.dK[j + 1, i, k]) * x[k] \
                + pm.D_m[i, k] * x[n + k]
        out[n + i] = acc
    for i in range(ns):
        acc = pm.B_sg[i] * yb
        for k in range(ns):
            acc += pm.A_sg[i, k] * x[2 * n + k]
        out[2 * n + i] = acc


@njit(cache=True, inline="always", _nrt=False)
def _node_voltage(V_z, V_a, V_b, z, ua, ub, i):  # pragma: no cover - compiled
    """Unlimited stack voltage (V) at stage node i of the sample from the filter state z at its start."""
    v = V_a[i] * ua + V_b[i] * ub
    for a in range(z.shape[0]):
        v += V_z[i, a] * z[a]
    return v


@njit(cache=True, inline="always", _nrt=False)
def _limit(v, lim):  # pragma: no cover - compiled
    if v > lim:
        return lim, 1
    if v < -lim:
        return -lim, 1
    return v, 0


@njit(cache=True, _nrt=False)
def _advance_rk4(pm, Z, p, ua, ub, F0, F1, d0, d1, work):  # pragma: no cover - compiled
    """One sample of plane p with the stack voltage limited at every RK4 stage time; returns 1 if limited."""
    n_nodes = pm.E_nodes.shape[0]
    nsub = (n_nodes - 1) // 2
    nrf = pm.C_rf.shape[0]
    nz = Z.shape[1]
    T = pm.T_s
    h = T / nsub
    lim = 0
    vp = work[0]
    k1 = work[1]
    k2 = work[2]
    k3 = work[3]
    k4 = work[4]
    xt = work[5]
    tmp = work[6]
    zs = work[8]
    z = Z[p, :nrf]
    V_z = pm.V_z
    V_a = pm.V_a
    V_b = pm.V_b
    for i in range(n_nodes):
        v, hit = _limit(_node_voltage(V_z, V_a, V_b, z, ua, ub, i), pm.V_p_limit_V)
        lim |= hit
        vp[i] = v
    j_s = pm.delay_substep
    v_left = 0.0  # the voltage just before the switch (u_a), for the last stage of the sub-step before it
    if j_s > 0:
        acc = pm.V_a_left * ua
        for a in range(nrf):
            acc += pm.V_z_left[a] * z[a]
        v_left, hit = _limit(acc, pm.V_p_limit_V)
        lim |= hit
    # the filter state at the end of the sample: u_a over the first 2 j_s nodes, u_b over the rest
    E = pm.E_nodes
    G = pm.G_nodes
    i_s = 2 * j_s
    i_b = n_nodes - 1 - i_s
    for a in range(nrf):
        acc = G[i_s, a] * ua
        for b in range(nrf):
            acc += E[i_s, a, b] * z[b]
        zs[a] = acc
    for a in range(nrf):
        acc = G[i_b, a] * ub
        for b in range(nrf):
            acc += E[i_b, a, b] * zs[b]
        tmp[a] = acc
    x = Z[p, nrf:]
    ns = nz - nrf
    for j in range(nsub):
        ta = j * h / T
        tm = (j + 0.5) * h / T
        tb = (j + 1.0) * h / T
        Fa = F0 + (F1 - F0) * ta
        Fm = F0 + (F1 - F0) * tm
        Fb = F0 + (F1 - F0) * tb
        da = d0 + (d1 - d0) * ta
        dm = d0 + (d1 - d0) * tm
        db = d0 + (d1 - d0) * tb
        vb = v_left if j + 1 == j_s else vp[2 * j + 2]
        _deriv(pm, x, Fa, vp[2 * j], da, k1)
        for i in range(ns):
            xt[i] = x[i] + 0.5 * h * k1[i]
        _deriv(pm, xt, Fm, vp[2 * j + 1], dm, k2)
        for i in range(ns):
            xt[i] = x[i] + 0.5 * h * k2[i]
        _deriv(pm, xt, Fm, vp[2 * j + 1], dm, k3)
        for i in range(ns):
            xt[i] = x[i] + h * k3[i]
        _deriv(pm, xt, Fb, vb, db, k4)
        for i in range(ns):
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    for a in range(nrf):
        Z[p, a] = tmp[a]
    return lim


@njit(cache=True, fastmath=_FASTMATH, _nrt=False)
def advance(pm, Z, ua, ub, F0, F1, work, force_rk4):  # pragma: no cover - compiled
    """Advance both planes over one sample; returns the limit flags (FLAG_SAT_Y | FLAG_SAT_Z).

    ``ua``, ``ub`` (2,): the real-time outputs (V) acting before and after the sample's switch
    sub-step (see the module docstring; equal for an open-loop run). F0/F1 the load (N) at the start
    and end of the sample, ``work`` scratch (:class:`PlantState`).

    When the stack voltage stays below ``LIMIT_MARGIN`` times the limit at every stage node, the plane is
    linear over the sample and is advanced exactly (zero-order hold of u, first-order hold of the
    moment d, F_x frozen at the sample's midpoint, the transition matrices interpolated linearly in F_x
    from the table); otherwise it is integrated with RK4 sub-steps and the voltage limited at every
    stage time. ``force_rk4`` selects the RK4 path always (tests).
    """
    n_nodes = pm.E_nodes.shape[0]
    nsub = (n_nodes - 1) // 2
    nrf = pm.C_rf.shape[0]
    nz = Z.shape[1]
    Fgrid = pm.F_grid
    Fmid = 0.5 * (F0 + F1)
    ng = Fgrid.shape[0]
    dF = Fgrid[1] - Fgrid[0]
    pos = (Fmid - Fgrid[0]) / dF
    in_table = pos >= 0.0 and pos <= ng - 1.0
    flags = 0
    xn = work[7]
    V_z = pm.V_z
    V_a = pm.V_a
    V_b = pm.V_b
    Phi = pm.Phi
    Gue = pm.Gu_early
    Gul = pm.Gu_late
    Ga = pm.Ga
    Gb = pm.Gb
    i_s = 2 * pm.delay_substep
    vmax = LIMIT_MARGIN * pm.V_p_limit_V
    near0 = False
    near1 = False
    for p in range(2):
        z = Z[p, :nrf]
        near = force_rk4 or not in_table
        if not near:
            for i in range(2 * nsub + 1):
                if abs(_node_voltage(V_z, V_a, V_b, z, ua[p], ub[p], i)) > vmax:
                    near = True
                    break
            if not near and i_s > 0:
                acc = pm.V_a_left * ua[p]
                for a in range(nrf):
                    acc += pm.V_z_left[a] * z[a]
                near = abs(acc) > vmax
        if p == 0:
            near0 = near
        else:
            near1 = near
    m0 = pm.M_0_Nmm + pm.e_mm * F0  # N mm, before the direction
    m1 = pm.M_0_Nmm + pm.e_mm * F1
    if not (near0 and near1):
        # exact path, both planes in one pass over the interpolated transition matrices (they share them)
        j = min(int(pos), ng - 2)
        w = pos - j
        xn1 = work[9]
        d00 = m0 * pm.dir_y
        d01 = m0 * pm.dir_z
        dd0 = (m1 - m0) * pm.dir_y
        dd1 = (m1 - m0) * pm.dir_z
        for a in range(nz):
            gue = Gue[j, a] + w * (Gue[j + 1, a] - Gue[j, a])
            gul = Gul[j, a] + w * (Gul[j + 1, a] - Gul[j, a])
            ga = Ga[j, a] + w * (Ga[j + 1, a] - Ga[j, a])
            gb = Gb[j, a] + w * (Gb[j + 1, a] - Gb[j, a])
            s0 = gue * ua[0] + gul * ub[0] + ga * d00 + gb * dd0
            s1 = gue * ua[1] + gul * ub[1] + ga * d01 + gb * dd1
            for b in range(nz):
                pw = Phi[j, a, b] + w * (Phi[j + 1, a, b] - Phi[j, a, b])
                s0 += pw * Z[0, b]
                s1 += pw * Z[1, b]
            xn[a] = s0
            xn1[a] = s1
        if not near0:
            for a in range(nz):
                Z[0, a] = xn[a]
        if not near1:
            for a in range(nz):
                Z[1, a] = xn1[a]
    if near0:
        flags |= _advance_rk4(pm, Z, 0, ua[0], ub[0], F0, F1, m0 * pm.dir_y, m1 * pm.dir_y, work)
    if near1:
        flags |= _advance_rk4(pm, Z, 1, ua[1], ub[1], F0, F1, m0 * pm.dir_z, m1 * pm.dir_z, work) << 1
    return flags


@njit(cache=True, inline="always", _nrt=False)
def outputs(pm, Z, p, F, d):  # pragma: no cover - compiled
    """(y in V, true mid-span deflection in mm without its stack-voltage term) of plane p at the current
    state, load F (N) and moment d (N mm); :func:`q_true_voltage_term` adds the rest."""
    nrf = pm.C_rf.shape[0]
    n = pm.c_mid.shape[0]
    y = 0.0
    for i in range(pm.C_sg.shape[0]):
        y += pm.C_sg[i] * Z[p, nrf + 2 * n + i]
    j, w = _grid_pos(pm, F)
    v = 1.0 - w
    q = (v * pm.q_d[j] + w * pm.q_d[j + 1]) * d
    for i in range(n):
        q += (pm.c_mid[i] + v * pm.dc_mid[j, i] + w * pm.dc_mid[j + 1, i]) * Z[p, nrf + i]
    return y, q


@njit(cache=True, inline="always", _nrt=False)
def q_true_voltage_term(pm, F, Vp):  # pragma: no cover - compiled
    """The mid-span deflection (mm) of the statically responding modes due to the stack voltage Vp (V)."""
    j, w = _grid_pos(pm, F)
    return ((1.0 - w) * pm.q_u[j] + w * pm.q_u[j + 1]) * Vp


@njit(cache=True, inline="always", _nrt=False)
def voltage_now(pm, Z, u, p):  # pragma: no cover - compiled
    """Stack voltage of plane p (V, limited) at the start of a sample with u (2,) (V) acting."""
    v = pm.D_rf * u[p]
    for a in range(pm.C_rf.shape[0]):
        v += pm.C_rf[a] * Z[p, a]
    v *= pm.G_pa
    return min(max(v, -pm.V_p_limit_V), pm.V_p_limit_V)


# ------------------------------------------------------------------------- one sample, shared by the loops

@njit(cache=True, _nrt=False)
def _sense(pm, prof, Z, k, fr):  # pragma: no cover - compiled
    """Sample k at t_k: the load, the load cell, y (noise drawn in this order: F, y, z), q; returns (F0, F1).

    Fills the row's t, F_x, F_x_meas, y, q and q_true columns (u and V_p: :func:`_actuate`).
    """
    T = pm.T_s
    t = k * T
    F0 = _load(prof, t)
    F1 = _load(prof, t + T)
    fr[C_T] = t
    fr[C_F] = F0
    fr[C_FM] = F0 + pm.noise_F_N * np.random.standard_normal() if pm.noise_F_N > 0.0 else F0
    m0 = pm.M_0_Nmm + pm.e_mm * F0
    for p in range(2):
        y, qt = outputs(pm, Z, p, F0, m0 * (pm.dir_y if p == 0 else pm.dir_z))
        if pm.noise_y_V > 0.0:
            y += pm.noise_y_V * np.random.standard_normal()
        fr[C_Y0 + p] = y
        fr[C_Q0 + p] = y * pm.q_per_V
        fr[C_QT0 + p] = qt
    return F0, F1


@njit(cache=True, inline="always", _nrt=False)
def _line_rows(pm, k):  # pragma: no cover - compiled
    """Delay-line rows of u_a (= u_{k-m-1}) and u_b (= u_{k-m}) for sample k."""
    mask = DELAY_ROWS - 1
    m = pm.delay_whole
    return (k - m - 1) & mask, (k - m) & mask


@njit(cache=True, _nrt=False)
def _push(ps, k, u0, u1, status, rtt, comp):  # pragma: no cover - compiled
    """Store the controller output computed from sensor frame k in the delay line."""
    r = k & (DELAY_ROWS - 1)
    ps.u_line[r, 0] = u0
    ps.u_line[r, 1] = u1
    ps.info_line[r, D_STATUS] = status
    ps.info_line[r, D_RTT] = rtt
    ps.info_line[r, D_COMP] = comp


@njit(cache=True, _nrt=False)
def _actuate(pm, ps, k, F0, F1, fr, ir):  # pragma: no cover - compiled
    """Integrate [t_k, t_k+1) with the delayed outputs; fills the row's u, V_p and int columns; returns flags."""
    ra, rb = _line_rows(pm, k)
    ua = ps.u_line[ra]
    ub = ps.u_line[rb]
    # the row records the output in force at t_k (u_a when the switch is inside the sample), with that
    # frame's status and timings: each frame is recorded on exactly one row
    rf = ra if pm.delay_substep > 0 else rb
    first = ps.u_line[rf]
    for p in range(2):
        fr[C_U0 + p] = first[p]
        fr[C_VP0 + p] = voltage_now(pm, ps.Z, first, p)
        fr[C_QT0 + p] += q_true_voltage_term(pm, F0, fr[C_VP0 + p])  # q_true's V_p term (_sense has the rest)
    flags = 0
    status = ps.info_line[rf, D_STATUS]
    if status & _SATURATED_BIT:
        flags |= FLAG_CTRL_SAT
    flags |= advance(pm, ps.Z, ua, ub, F0, F1, ps.work, False)
    ir[I_STATUS] = status
    ir[I_RTT] = ps.info_line[rf, D_RTT]
    ir[I_COMP] = ps.info_line[rf, D_COMP]
    return flags


@njit(cache=True, _nrt=False)
def _stop_reason(run, fr, flags, ctl):  # pragma: no cover - compiled
    """The experiment's stop conditions on a recorded row; R_RUNNING to go on."""
    if run.q_stop_mm > 0.0 and np.sqrt(fr[C_Q0] ** 2 + fr[C_Q1] ** 2) > run.q_stop_mm:
        return R_Q_LIMIT
    if run.sat_hold_samples > 0:
        if flags & (FLAG_SAT_Y | FLAG_SAT_Z | FLAG_CTRL_SAT):
            ctl[K_SAT_RUN] += 1
        else:
            ctl[K_SAT_RUN] = 0
        if ctl[K_SAT_RUN] >= run.sat_hold_samples:
            return R_SATURATION
    return R_RUNNING


@njit(cache=True)
def simulate(pm, Z, prof, u_seq, k0, force_rk4, delayed, y_out, q_out, F_out):  # pragma: no cover
    """Open-loop run without noise: row k holds y, q_true, F at t_k.

    ``delayed`` False: u_seq[k] is held over [t_k, t_k+1). True: u_seq[k] is the output computed from
    sample k and acts through the plant's delay (u_a = u_seq[k-m-1], u_b = u_seq[k-m], 0 before the start).
    """
    T = pm.T_s
    n_nodes = pm.E_nodes.shape[0]
    w = max(Z.shape[1], n_nodes)
    work = np.zeros((10, w))
    ua = np.zeros(2)
    ub = np.zeros(2)
    m = pm.delay_whole
    for k in range(u_seq.shape[0]):
        t = (k0 + k) * T
        F0 = _load(prof, t)
        F1 = _load(prof, t + T)
        F_out[k] = F0
        for p in range(2):
            if delayed:
                ua[p] = u_seq[k - m - 1, p] if k - m - 1 >= 0 else 0.0
                ub[p] = u_seq[k - m, p] if k - m >= 0 else 0.0
            else:
                ua[p] = u_seq[k, p]
                ub[p] = u_seq[k, p]
        m0 = pm.M_0_Nmm + pm.e_mm * F0
        for p in range(2):
            y_out[k, p], q_out[k, p] = outputs(pm, Z, p, F0, m0 * (pm.dir_y if p == 0 else pm.dir_z))
            # the output in force at t_k: u_a when the switch is inside the sample (as _actuate records it)
            q_out[k, p] += q_true_voltage_term(pm, F0, voltage_now(pm, Z, ua if pm.delay_substep > 0 else ub, p))
        advance(pm, Z, ua, ub, F0, F1, work, force_rk4)


def _rt_core_step_sha256() -> str:
    """sha256 of the rt_core sources the co-simulation compiles in (the step and its status constants)."""
    import hashlib
    from pathlib import Path

    import rt_core

    h = hashlib.sha256()
    for name in ("kernel.py", "status.py"):
        h.update((Path(rt_core.__file__).with_name(name)).read_bytes())
    return h.hexdigest()


#: the rt_core step this file's cached co-simulation loop was written against. numba's disk cache
#: watches only this file: were rt_core/kernel.py edited, a cached cosim_loop would keep the old step
#: beside an up-to-date lock-step loop. So the loop is cached only while those sources hash to this
#: value; otherwise it is compiled per process (correct, ~6 s). tests/test_hil_cosim.py fails when the
#: pin is stale; updating it edits this file, which invalidates the cache.
RT_CORE_STEP_SHA256 = "f7a61b632e21008b5a7366dfe65902c12bb3d1003f9c497895769c2ea60167e0"
COSIM_CACHED = _rt_core_step_sha256() == RT_CORE_STEP_SHA256


@njit(nogil=True, cache=COSIM_CACHED, _nrt=False)
def cosim_loop(pm, ps, prof, run, ctrl, k0, k1, rings):  # pragma: no cover - compiled
    """In-process co-simulation of samples k0..k1-1: the truth plant and the rt_core step, no sockets.

    The same arithmetic and order as a lock-step run: per sample k, the outputs at t_k (noise drawn as
    the emulator draws it), the controller step on them (:func:`rt_core.kernel.step_kernel`, as the
    controller loop calls it for sensor frame k), its output into the delay line, then the sample
    integrated with the delayed outputs. Row k goes to ``rings.fbuf[k - k0]`` (the ring holds at least
    k1 - k0 rows). The noise generator is seeded at k0 == 0 and is numba's per-thread state: call the
    chunks of one run from one thread, in order. Returns the next k; ``ctl[K_REASON]`` is R_RUNNING
    while the run goes on.
    """
    if k0 == 0:
        np.random.seed(run.seed)
    fbuf = rings.fbuf
    ibuf = rings.ibuf
    ctl = rings.ctl
    k = k0
    reason = R_RUNNING
    while k < k1:
        if run.n_max >= 0 and k >= run.n_max:
            reason = R_DURATION
            break
        fr = fbuf[k - k0]
        ir = ibuf[k - k0]
        F0, F1 = _sense(pm, prof, ps.Z, k, fr)
        ctrl.y[0] = fr[C_Y0]
        ctrl.y[1] = fr[C_Y1]
        st = step_kernel(ctrl.mats, ctrl.lims, ctrl.x, ctrl.y, fr[C_FM], ctrl.u, ctrl.work)
        _push(ps, k, ctrl.u[0], ctrl.u[1], st, -1, -1)
        flags = _actuate(pm, ps, k, F0, F1, fr, ir)
        ir[I_FLAGS] = flags
        k += 1
        reason = _stop_reason(run, fr, flags, ctl)
        if reason != R_RUNNING:
            break
    if reason == R_RUNNING and run.n_max >= 0 and k >= run.n_max:
        reason = R_DURATION
    ctl[K_ROWS] = k
    ctl[K_REASON] = reason
    if reason != R_RUNNING:
        ctl[K_STOP_ROW] = k
    return k


@njit(nogil=True)
def _wait_answer(sock, fr_, k, t_send, timeout_ns, ps, ctl):  # pragma: no cover - compiled
    """Lock-step: block for the answer to frame k and push it into the delay line.

    Returns 1 answered, 0 not answered (stop requested or timeout), -2 receive error.
    """
    raw_a = fr_.raw_a
    rec_a = fr_.rec_a
    ts = fr_.ts
    t_wait = now_ns(ts)
    while True:
        m = recv_block(sock, raw_a)
        if m == -2:
            return -2
        if m == -1:
            if ctl[K_STOP] != 0 or now_ns(ts) - t_wait > timeout_ns:
                return 0
            continue
        if nb_check_actuator(rec_a, m) != 0:
            ctl[K_BAD] += 1
            continue
        r = rec_a[0]
        if np.int64(r.seq) != k:
            ctl[K_LATE] += 1
            continue
        _push(ps, k, r.u_y_V, r.u_z_V, np.int64(r.status), now_ns(ts) - t_send, r.compute_ns)
        return 1


@njit(cache=True, _nrt=False)
def _enter_failsafe(ps):  # pragma: no cover - compiled
    """Zero the whole delay line: 0 V acts from this sample on, whatever the delay, and stays until frames
    are applied again (an output from before the fail-safe is never applied after it)."""
    for r in range(DELAY_ROWS):
        ps.u_line[r, 0] = 0.0
        ps.u_line[r, 1] = 0.0
        ps.info_line[r, D_STATUS] = 0
        ps.info_line[r, D_RTT] = -1
        ps.info_line[r, D_COMP] = -1


@njit(nogil=True)
def serve_loop(sock, pm, ps, prof, run, tm, fr_, rings):  # pragma: no cover
    """The emulator's loop over one PAIR socket (compiled, GIL released).

    Lock-step (``tm.realtime == 0``): per sample k, sample the outputs at t_k, send sensor frame k
    (blocking), wait for the answer to frame k (before integrating when the delay is under 1.5
    samples, after otherwise), integrate [t_k, t_k+1) with the delayed outputs. With the default delay
    of 1.5 samples the answer to frame k is held over [t_k+1, t_k+2). Real time: sample k starts at
    t0 + k period; the answer to frame k-1 enters the delay line if it arrived before that, else the
    previous output is held and a miss counted; frames are sent without waiting (whole delays of at
    least one sample only: ``pm.delay_whole >= 1``).

    Plant-side fail-safe (real time, docs/protocol.md): the age is the number of ticks since one last
    applied an actuator frame (a valid answer to the previous sensor frame; late and malformed frames
    do not count). When it reaches ``tm.max_frame_age`` (> 0) the delay line is zeroed and 0 V is
    applied from that sample on, each row flagged FLAG_FAILSAFE, until a frame is applied again (the
    next in-time answer, applied as usual). ``ctl[K_FAILSAFES]``, ``ctl[K_FS_CLEARS]`` count entries
    and exits, ``ctl[K_FS_ACTIVE]`` is 1 while in it, ``ctl[K_GAP_MAX]`` is the longest age seen.
    Lock-step has no age: plant time does not advance without the answer (``tm.timeout_ns`` ends the run).

    Rows go to the ring buffers ``rings.fbuf`` (R, N_FCOLS) and ``rings.ibuf`` (R, N_ICOLS);
    ``ctl[K_ROWS]`` is published after each row. Lock-step waits for the writer when the ring is full;
    real time overwrites and counts lost rows. Returns the number of rows.
    """
    np.random.seed(run.seed)
    fbuf = rings.fbuf
    ibuf = rings.ibuf
    ctl = rings.ctl
    raw_s = fr_.raw_s
    rec_s = fr_.rec_s
    raw_a = fr_.raw_a
    rec_a = fr_.rec_a
    ts = fr_.ts
    realtime = tm.realtime
    period_ns = tm.period_ns
    R = fbuf.shape[0]
    early = pm.delay_whole == 0  # lock-step: the answer to frame k acts within sample k
    t_send = 0
    t0 = now_ns(ts) + 2 * period_ns
    ctl[K_T0] = t0
    age = 0  # real time: ticks since an actuator frame was last applied
    failsafe = False
    ctl[K_FS_ACTIVE] = 0
    k = 0
    reason = R_DURATION
    while run.n_max < 0 or k < run.n_max:
        if ctl[K_STOP] != 0:
            reason = R_STOPPED
            break
        flags = 0
        if realtime:
            t_k = t0 + k * period_ns
            if now_ns(ts) < t_k - tm.spin_ns:
                sleep_until_ns(t_k - tm.spin_ns, ts)
            while now_ns(ts) < t_k:
                pass
            got = False
            while True:
                m = recv_nowait(sock, raw_a)
                if m == -1:
                    break
                if m == -2:
                    break
                if nb_check_actuator(rec_a, m) != 0:
                    ctl[K_BAD] += 1
                    continue
                r = rec_a[0]
                if np.int64(r.seq) == k - 1:
                    got = True
                    _push(ps, k - 1, r.u_y_V, r.u_z_V, np.int64(r.status), now_ns(ts) - r.t_sensor_ns,
                          r.compute_ns)
                else:
                    ctl[K_LATE] += 1
            if got:
                age = 0
                if failsafe:  # resume on the first applied frame (pushed above, acting as usual)
                    failsafe = False
                    ctl[K_FS_ACTIVE] = 0
                    ctl[K_FS_CLEARS] += 1
            elif k > 0:
                flags |= FLAG_MISS
                ctl[K_MISSES] += 1
                age += 1
                if age > ctl[K_GAP_MAX]:
                    ctl[K_GAP_MAX] = age
                if tm.max_frame_age > 0 and age >= tm.max_frame_age:
                    if not failsafe:
                        failsafe = True
                        ctl[K_FS_ACTIVE] = 1
                        ctl[K_FAILSAFES] += 1
                        _enter_failsafe(ps)
                    flags |= FLAG_FAILSAFE
                    _push(ps, k - 1, 0.0, 0.0, 0, -1, -1)
                else:
                    prev = (k - 2) & (DELAY_ROWS - 1)  # hold the previous output
                    _push(ps, k - 1, ps.u_line[prev, 0], ps.u_line[prev, 1], ps.info_line[prev, D_STATUS], -1, -1)
        row = k % R
        if not realtime:
            while k - ctl[K_WRITTEN] >= R and ctl[K_STOP] == 0:  # the writer is behind: wait, never overwrite
                sleep_until_ns(now_ns(ts) + 1000000, ts)
        elif k - ctl[K_WRITTEN] >= R:
            ctl[K_LOST] += 1
        fr = fbuf[row]
        ir = ibuf[row]
        F0, F1 = _sense(pm, prof, ps.Z, k, fr)
        t_send = now_ns(ts)
        nb_pack_sensor(rec_s, k, t_send, fr[C_FM], fr[C_Y0], fr[C_Y1])
        rc = zmq_send(sock, raw_s.ctypes.data, SENSOR_FRAME_SIZE, ZMQ_DONTWAIT if realtime else 0)
        if rc != SENSOR_FRAME_SIZE:
            ctl[K_SEND_FAIL] += 1
            if not realtime:
                reason = R_SEND_FAILED
                break
        answered = 1
        if not realtime and early:
            answered = _wait_answer(sock, fr_, k, t_send, tm.timeout_ns, ps, ctl)
        if answered == 1:
            flags |= _actuate(pm, ps, k, F0, F1, fr, ir)
            if realtime and now_ns(ts) > t0 + (k + 1) * period_ns:
                flags |= FLAG_OVERRUN
                ctl[K_OVERRUNS] += 1
            ir[I_FLAGS] = flags
            if not realtime and not early:
                answered = _wait_answer(sock, fr_, k, t_send, tm.timeout_ns, ps, ctl)
        if answered != 1:
            if early:  # the row was never integrated: not recorded
                ctl[K_ROWS] = k
            else:
                k += 1
                ctl[K_ROWS] = k
            if answered == -2:
                reason = R_RECV_ERROR
            else:
                reason = R_STOPPED if ctl[K_STOP] != 0 else R_CTRL_TIMEOUT
            break
        k += 1
        ctl[K_ROWS] = k
        reason = _stop_reason(run, fr, flags, ctl)
        if reason != R_RUNNING:
            break
        reason = R_DURATION
    ctl[K_REASON] = reason
    ctl[K_STOP_ROW] = k
    return k
