"""Compiled core of the emulator: one sample of the truth plant, the load profile, the serving loop.

Everything here is numba nopython code over preallocated float64/int64 arrays (no allocation in the
per-sample path). :func:`advance` and :func:`eval_profile` are cached; :func:`serve_loop` calls libzmq
through ctypes pointers and is compiled once per process (numba cannot cache it).

Integration of one sample ``[t_k, t_k + T)`` (see docs/hil.md):

- the reconstruction filter is linear and driven by the held u, so its state is propagated exactly
  with the matrix exponential, precomputed at the ``2 N + 1`` RK4 stage times of the sample
  (``E_nodes``, ``G_nodes``); the stack voltage at those times is limited to +-V_p_limit;
- the beam (F_x-dependent stiffness, F_x linear within the sample between the profile's values at t_k
  and t_k + T) and the strain amplifier are integrated with N classical RK4 sub-steps.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from rt_core._native import ZMQ_DONTWAIT, now_ns, recv_block, recv_nowait, sleep_until_ns, zmq_send
from rt_core.protocol import SENSOR_FRAME_SIZE, nb_check_actuator, nb_pack_sensor

# --- scalar slots of the model's parameter vector `sc` ---
S_RU, S_RD, S_DRF, S_GPA, S_VLIM, S_M0, S_E, S_DIRY, S_DIRZ, S_QSCALE, S_T, S_NOISE_Y, S_NOISE_F = range(13)
N_SCALARS = 13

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

# --- control / counter slots (int64 array shared with Python) ---
K_STOP, K_ROWS, K_WRITTEN, K_REASON, K_MISSES, K_LATE, K_OVERRUNS, K_SEND_FAIL, K_LOST, K_BAD, K_T0, K_STOP_ROW = range(12)
N_CTL = 12

# --- stop reasons ---
R_RUNNING, R_DURATION, R_Q_LIMIT, R_SATURATION, R_STOPPED, R_CTRL_TIMEOUT, R_SEND_FAILED, R_RECV_ERROR = range(8)
REASON_NAMES = ("running", "duration", "q_limit", "saturation", "stopped", "controller_timeout", "send_failed",
                "recv_error")

#: the exact path is used while the stack voltage stays below this fraction of the limit at five probe
#: times of the sample; the filter output is band-limited to ~2.2 kHz, so between probes 40 us apart
#: it cannot climb the remaining 10 % of the limit unless it moves at ~4 kV/ms (RK4 path then)
LIMIT_MARGIN = 0.9

_SATURATED_BIT = 0x04  # rt_core.status.StepStatus.SATURATED (not imported: an IntEnum is not a numba constant)


@njit(cache=True)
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


@njit(cache=True)
def _deriv(Ke, Kg, Dm, bu, bd, cs, Asg, Bsg, sc, x, F, Vp, d, out):  # pragma: no cover - compiled
    n = bu.shape[0]
    ns = Bsg.shape[0]
    yb = sc[S_RU] * Vp + sc[S_RD] * d
    for i in range(n):
        out[i] = x[n + i]
        yb += cs[i] * x[i]
    for i in range(n):
        acc = bu[i] * Vp + bd[i] * d
        for j in range(n):
            acc -= (Ke[i, j] - F * Kg[i, j]) * x[j] + Dm[i, j] * x[n + j]
        out[n + i] = acc
    for i in range(ns):
        acc = Bsg[i] * yb
        for j in range(ns):
            acc += Asg[i, j] * x[2 * n + j]
        out[2 * n + i] = acc


@njit(cache=True)
def _rf_voltage(E, G, Crf, sc, Z, p, u, i):  # pragma: no cover - compiled
    """Unlimited stack voltage of plane p at stage node i of the sample (exact filter response)."""
    nrf = Crf.shape[0]
    v = sc[S_DRF] * u
    for a in range(nrf):
        xa = G[i, a] * u
        for b in range(nrf):
            xa += E[i, a, b] * Z[p, b]
        v += Crf[a] * xa
    return v * sc[S_GPA]


@njit(cache=True)
def _advance_rk4(mdl, Z, p, u, F0, F1, d0, d1, work):  # pragma: no cover - compiled
    """One sample of plane p with the stack voltage limited at every RK4 stage time; returns 1 if limited."""
    Ke, Kg, Dm, bu, bd, cs, cm, Asg, Bsg, Csg, E, G, Crf, sc = mdl[:14]
    n_nodes = E.shape[0]
    nsub = (n_nodes - 1) // 2
    nrf = Crf.shape[0]
    nz = Z.shape[1]
    T = sc[S_T]
    h = T / nsub
    lim = 0
    vp = work[0]
    k1 = work[1]
    k2 = work[2]
    k3 = work[3]
    k4 = work[4]
    xt = work[5]
    tmp = work[6]
    for i in range(n_nodes):
        v = _rf_voltage(E, G, Crf, sc, Z, p, u, i)
        if v > sc[S_VLIM]:
            v = sc[S_VLIM]
            lim = 1
        elif v < -sc[S_VLIM]:
            v = -sc[S_VLIM]
            lim = 1
        vp[i] = v
    for a in range(nrf):
        xa = G[n_nodes - 1, a] * u
        for b in range(nrf):
            xa += E[n_nodes - 1, a, b] * Z[p, b]
        tmp[a] = xa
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
        _deriv(Ke, Kg, Dm, bu, bd, cs, Asg, Bsg, sc, x, Fa, vp[2 * j], da, k1)
        for i in range(ns):
            xt[i] = x[i] + 0.5 * h * k1[i]
        _deriv(Ke, Kg, Dm, bu, bd, cs, Asg, Bsg, sc, xt, Fm, vp[2 * j + 1], dm, k2)
        for i in range(ns):
            xt[i] = x[i] + 0.5 * h * k2[i]
        _deriv(Ke, Kg, Dm, bu, bd, cs, Asg, Bsg, sc, xt, Fm, vp[2 * j + 1], dm, k3)
        for i in range(ns):
            xt[i] = x[i] + h * k3[i]
        _deriv(Ke, Kg, Dm, bu, bd, cs, Asg, Bsg, sc, xt, Fb, vp[2 * j + 2], db, k4)
        for i in range(ns):
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    for a in range(nrf):
        Z[p, a] = tmp[a]
    return lim


@njit(cache=True)
def advance(mdl, Z, u, F0, F1, work, force_rk4):  # pragma: no cover - compiled
    """Advance both planes over one sample with the held real-time output u (V); returns the limit flags.

    ``mdl`` (see ``hil.emulator.pack_model``): the continuous matrices, the filter's stage matrices
    ``E_nodes, G_nodes``, scalars ``sc``, and the exact discretisation tabulated over F_x
    (``Fgrid``, ``Phi, Gu, Ga, Gb``). Per plane ``Z[p] = [x_rf, eta, eta', x_sg]``; F0/F1 the load (N)
    at the start and end of the sample, ``work`` (8, >= max(nz, 2N+1)) scratch.

    When the stack voltage stays below ``LIMIT_MARGIN`` times the limit at the probe times, the plane is
    linear over the sample and is advanced exactly (zero-order hold of u, first-order hold of the
    moment d, F_x frozen at the sample's midpoint, the transition matrices interpolated linearly in F_x
    from the table); otherwise it is integrated with RK4 sub-steps and the voltage limited at every
    stage time. ``force_rk4`` selects the RK4 path always (tests).
    """
    E = mdl[10]
    G = mdl[11]
    Crf = mdl[12]
    sc = mdl[13]
    Fgrid = mdl[14]
    Phi = mdl[15]
    Gu = mdl[16]
    Ga = mdl[17]
    Gb = mdl[18]
    n_nodes = E.shape[0]
    nsub = (n_nodes - 1) // 2
    nz = Z.shape[1]
    Fmid = 0.5 * (F0 + F1)
    ng = Fgrid.shape[0]
    dF = Fgrid[1] - Fgrid[0]
    pos = (Fmid - Fgrid[0]) / dF
    in_table = pos >= 0.0 and pos <= ng - 1.0
    flags = 0
    xn = work[7]
    for p in range(2):
        dirp = sc[S_DIRY] if p == 0 else sc[S_DIRZ]
        d0 = (sc[S_M0] + sc[S_E] * F0) * dirp
        d1 = (sc[S_M0] + sc[S_E] * F1) * dirp
        near = force_rk4 or not in_table
        if not near:
            for i in (0, nsub // 2, nsub, (3 * nsub) // 2, 2 * nsub):
                if abs(_rf_voltage(E, G, Crf, sc, Z, p, u[p], i)) > LIMIT_MARGIN * sc[S_VLIM]:
                    near = True
                    break
        if near:
            flags |= _advance_rk4(mdl, Z, p, u[p], F0, F1, d0, d1, work) << p
            continue
        j = min(int(pos), ng - 2)
        w = pos - j
        for a in range(nz):
            acc0 = Gu[j, a] * u[p] + Ga[j, a] * d0 + Gb[j, a] * (d1 - d0)
            acc1 = Gu[j + 1, a] * u[p] + Ga[j + 1, a] * d0 + Gb[j + 1, a] * (d1 - d0)
            for b in range(nz):
                acc0 += Phi[j, a, b] * Z[p, b]
                acc1 += Phi[j + 1, a, b] * Z[p, b]
            xn[a] = (1.0 - w) * acc0 + w * acc1
        for a in range(nz):
            Z[p, a] = xn[a]
    return flags


@njit(cache=True)
def outputs(mdl, Z, p):  # pragma: no cover - compiled
    """(y in V, true mid-span deflection in mm) of plane p at the current state."""
    cm = mdl[6]
    Csg = mdl[9]
    nrf = mdl[12].shape[0]
    n = cm.shape[0]
    y = 0.0
    for i in range(Csg.shape[0]):
        y += Csg[i] * Z[p, nrf + 2 * n + i]
    q = 0.0
    for i in range(n):
        q += cm[i] * Z[p, nrf + i]
    return y, q


@njit(cache=True)
def voltage_now(mdl, Z, u, p):  # pragma: no cover - compiled
    """Stack voltage of plane p (V, limited) at the start of a sample with held u."""
    sc = mdl[13]
    Crf = mdl[12]
    v = sc[S_DRF] * u[p]
    for a in range(Crf.shape[0]):
        v += Crf[a] * Z[p, a]
    v *= sc[S_GPA]
    return min(max(v, -sc[S_VLIM]), sc[S_VLIM])


@njit(cache=True)
def simulate(mdl, Z, prof_code, prof_par, tt, tF, u_seq, k0, force_rk4, y_out, q_out, F_out):  # pragma: no cover
    """Open-loop run without sockets or noise: row k holds y, q_true, F at t_k; u_seq[k] is held over [t_k, t_k+1)."""
    T = mdl[13][S_T]
    n_nodes = mdl[10].shape[0]
    w = max(Z.shape[1], n_nodes)
    work = np.zeros((8, w))
    u = np.zeros(2)
    for k in range(u_seq.shape[0]):
        t = (k0 + k) * T
        F0 = eval_profile(prof_code, prof_par, tt, tF, t)
        F1 = eval_profile(prof_code, prof_par, tt, tF, t + T)
        for p in range(2):
            y_out[k, p], q_out[k, p] = outputs(mdl, Z, p)
        F_out[k] = F0
        u[0] = u_seq[k, 0]
        u[1] = u_seq[k, 1]
        advance(mdl, Z, u, F0, F1, work, force_rk4)


@njit(nogil=True)
def serve_loop(sock, realtime, mdl, Z, prof_code, prof_par, tt, tF, seed, n_max, q_stop, sat_hold,
               timeout_ns, period_ns, spin_ns, raw_s, rec_s, raw_a, rec_a, ts, fbuf, ibuf, ctl):  # pragma: no cover
    """The emulator's loop over one PAIR socket (compiled, GIL released).

    Lock-step (``realtime == 0``): per sample k, sample the outputs at t_k, send sensor frame k (blocking),
    integrate [t_k, t_k+1) with the held u (the answer to frame k-1), then wait for the answer to
    frame k, which is held over [t_k+1, t_k+2): 1.5 samples of effective delay. Real time: sample k
    starts at t0 + k period; the answer to frame k-1 is applied if it arrived before that, else u is
    held and a miss counted; frames are sent without waiting.

    Rows go to the ring buffers ``fbuf`` (R, N_FCOLS) and ``ibuf`` (R, N_ICOLS); ``ctl[K_ROWS]`` is
    published after each row. Lock-step waits for the writer when the ring is full; real time
    overwrites and counts lost rows. Returns the number of rows.
    """
    np.random.seed(seed)
    sc = mdl[13]
    T = sc[S_T]
    nY = sc[S_NOISE_Y]
    nF = sc[S_NOISE_F]
    R = fbuf.shape[0]
    n_nodes = mdl[10].shape[0]
    w = max(Z.shape[1], n_nodes)
    work = np.zeros((8, w))
    u = np.zeros(2)
    status_applied = 0
    rtt_applied = -1
    comp_applied = -1
    sat_run = 0
    t_send = 0
    t0 = now_ns(ts) + 2 * period_ns
    ctl[K_T0] = t0
    k = 0
    reason = R_DURATION
    while n_max < 0 or k < n_max:
        if ctl[K_STOP] != 0:
            reason = R_STOPPED
            break
        flags = 0
        if realtime:
            t_k = t0 + k * period_ns
            if now_ns(ts) < t_k - spin_ns:
                sleep_until_ns(t_k - spin_ns, ts)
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
                    u[0] = r.u_y_V
                    u[1] = r.u_z_V
                    status_applied = np.int64(r.status)
                    rtt_applied = now_ns(ts) - r.t_sensor_ns
                    comp_applied = r.compute_ns
                else:
                    ctl[K_LATE] += 1
            if k > 0 and not got:
                flags |= FLAG_MISS
                ctl[K_MISSES] += 1
                rtt_applied = -1
                comp_applied = -1
        t = k * T
        F0 = eval_profile(prof_code, prof_par, tt, tF, t)
        F1 = eval_profile(prof_code, prof_par, tt, tF, t + T)
        Fm = F0 + nF * np.random.standard_normal() if nF > 0.0 else F0
        row = k % R
        if not realtime:
            while k - ctl[K_WRITTEN] >= R and ctl[K_STOP] == 0:  # the writer is behind: wait, never overwrite
                sleep_until_ns(now_ns(ts) + 1000000, ts)
        elif k - ctl[K_WRITTEN] >= R:
            ctl[K_LOST] += 1
        fr = fbuf[row]
        fr[C_T] = t
        fr[C_F] = F0
        fr[C_FM] = Fm
        for p in range(2):
            y, qt = outputs(mdl, Z, p)
            if nY > 0.0:
                y += nY * np.random.standard_normal()
            fr[C_Y0 + p] = y
            fr[C_Q0 + p] = y * sc[S_QSCALE]
            fr[C_QT0 + p] = qt
            fr[C_U0 + p] = u[p]
            fr[C_VP0 + p] = voltage_now(mdl, Z, u, p)
        t_send = now_ns(ts)
        nb_pack_sensor(rec_s, k, t_send, Fm, fr[C_Y0], fr[C_Y1])
        rc = zmq_send(sock, raw_s.ctypes.data, SENSOR_FRAME_SIZE, ZMQ_DONTWAIT if realtime else 0)
        if rc != SENSOR_FRAME_SIZE:
            ctl[K_SEND_FAIL] += 1
            if not realtime:
                reason = R_SEND_FAILED
                break
        if status_applied & _SATURATED_BIT:
            flags |= FLAG_CTRL_SAT
        flags |= advance(mdl, Z, u, F0, F1, work, False)
        if realtime and now_ns(ts) > t0 + (k + 1) * period_ns:
            flags |= FLAG_OVERRUN
            ctl[K_OVERRUNS] += 1
        ir = ibuf[row]
        ir[I_STATUS] = status_applied
        ir[I_FLAGS] = flags
        ir[I_RTT] = rtt_applied
        ir[I_COMP] = comp_applied
        if not realtime:
            # wait for the answer to frame k; it is applied over [t_k+1, t_k+2)
            t_wait = now_ns(ts)
            answered = False
            while not answered:
                m = recv_block(sock, raw_a)
                if m == -2:
                    reason = R_RECV_ERROR
                    break
                if m == -1:
                    if ctl[K_STOP] != 0 or now_ns(ts) - t_wait > timeout_ns:
                        break
                    continue
                if nb_check_actuator(rec_a, m) != 0:
                    ctl[K_BAD] += 1
                    continue
                r = rec_a[0]
                if np.int64(r.seq) != k:
                    ctl[K_LATE] += 1
                    continue
                answered = True
                u[0] = r.u_y_V
                u[1] = r.u_z_V
                status_applied = np.int64(r.status)
                rtt_applied = now_ns(ts) - t_send
                comp_applied = r.compute_ns
            if not answered:
                k += 1
                ctl[K_ROWS] = k
                if reason != R_RECV_ERROR:
                    reason = R_STOPPED if ctl[K_STOP] != 0 else R_CTRL_TIMEOUT
                break
        k += 1
        ctl[K_ROWS] = k
        # stop conditions of the experiment, checked on the recorded row
        if q_stop > 0.0 and np.sqrt(fr[C_Q0] ** 2 + fr[C_Q1] ** 2) > q_stop:
            reason = R_Q_LIMIT
            break
        if sat_hold > 0:
            if flags & (FLAG_SAT_Y | FLAG_SAT_Z | FLAG_CTRL_SAT):
                sat_run += 1
            else:
                sat_run = 0
            if sat_run >= sat_hold:
                reason = R_SATURATION
                break
    ctl[K_REASON] = reason
    ctl[K_STOP_ROW] = k
    return k
