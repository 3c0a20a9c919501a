"""The rig daemon's compiled loop: rt_core's cycle plus watchdog, output modes, overrun policy and a row ring.

Why not :class:`rt_core.loop.ControllerLoop`: the daemon needs, inside the real-time loop, (1) a
no-frame watchdog that puts out 0 V within one period of its deadline (the rt_core loop only wakes
every ``recv_timeout_ms``, >= 1 ms, and has no such notion), (2) outputs forced to 0 V while the
lifecycle is not *active* without touching the controller state, (3) the consecutive-miss overrun
policy, (4) rows handed to the telemetry and recording threads through a ring, (5) a controller
swap at a cycle boundary, (6) the rig's input rules: replayed or backwards sequence numbers refused
while armed, a plausibility window on y and F_x, stale frames (older than ``DCtl.STALE_NS`` when
dequeued) answered with 0 V, lateness counted from the frame's send time, the latched e-stop, and a
0 V frame as the last one out when the loop stops. The cycle itself is rt_core's: :func:`rt_core.loop.serve_frame` (validate,
step, pack) and :func:`rt_core.loop.account` (counters, histograms, budget miss) are called as they
are, with the counters in rt_core's :class:`~rt_core.loop.Counter` layout, so
:meth:`rt_core.loop.LoopStats.snapshot` reads them.

Real-time safe: :func:`daemon_loop` (nopython, GIL released, no allocation). The control array
``ctl`` keeps rt_core's :class:`~rt_core.loop.Ctl` slots 0..6 (``account`` reads BUDGET_NS and BIN_NS
from them) and adds the daemon's slots (:class:`DCtl`); ``fpar`` holds floats (:class:`DPar`).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np
from numba import njit

from hil import _kernel as K
from rt_core._native import ZMQ_DONTWAIT, clock_gettime, now_ns, recv_block, recv_nowait, sleep_until_ns, zmq_send
from rt_core.kernel import step_kernel
from rt_core.loop import Counter, Ctl, account, serve_frame
from rt_core.protocol import ACTUATOR_FRAME_SIZE, nb_check_sensor, nb_pack_actuator
from rt_core.status import FrameError, StepStatus

__all__ = ["DCtl", "DPar", "Fault", "LoopExit", "daemon_loop", "N_DCTL", "N_DPAR", "ROW_FLAG_MISS",
           "ROW_FLAG_SATURATED", "ROW_FLAG_ZERO_OUTPUT", "ROW_FLAG_FX_IMPLAUSIBLE", "ROW_FLAG_STALE",
           "ROW_FLAG_Y_IMPLAUSIBLE", "BLOCK_RCVTIMEO_MS", "time_steps"]

#: RCVTIMEO of the data socket while the watchdog deadline is far, ms. Closer than this (plus
#: ``_NEAR_MARGIN_NS``) to the deadline the loop polls without blocking and sleeps ``_NEAR_SLEEP_NS``
#: between polls, so that a trip is seen within about that sleep after the deadline.
BLOCK_RCVTIMEO_MS = 1
_BLOCK_NS = BLOCK_RCVTIMEO_MS * 1_000_000
_NEAR_MARGIN_NS = 200_000
_NEAR_SLEEP_NS = 20_000


class DCtl(IntEnum):
    """The daemon's slots of the int64 control array, after rt_core's :class:`~rt_core.loop.Ctl` (0..6)."""

    SWAP = 7  #: non-zero: leave the compiled loop at the next cycle boundary (controller swap)
    ACTIVE = 8  #: 1: step the controller; 0: answer every frame with 0 V (zero controller), state untouched
    FX_FIXED = 9  #: 1: schedule on DPar.FX_FIXED_N instead of the measured F_x
    WD_ARMED = 10  #: 1: the watchdog is armed (lifecycle active)
    WD_TIMEOUT_NS = 11  #: no sensor frame for this long -> 0 V and Fault.WATCHDOG
    T_ARMED_NS = 12  #: when the watchdog was armed (deadline counts from max(this, last frame))
    T_LAST_RX_NS = 13  #: arrival of the last accepted sensor frame
    T_TRIP_NS = 14  #: when the watchdog tripped
    FAULT = 15  #: :class:`Fault` (set by the loop, cleared by Python on reset)
    HALT_ON_OVERRUN = 16  #: 1: overrun policy "halt"
    CONSEC_LIMIT = 17  #: consecutive misses that count as an overrun (policy warn / halt)
    GRACE_UNTIL_NS = 18  #: misses before this time do not count towards the policy
    CONSEC = 19  #: current run of consecutive misses (after the grace)
    CONSEC_MAX = 20  #: longest run seen
    OVERRUNS = 21  #: runs that reached CONSEC_LIMIT
    ROWS = 22  #: rows written to the ring so far
    FX_IMPLAUSIBLE = 23  #: frames rejected for an F_x outside the plausible range (answered with 0 V)
    WD_TRIPS = 24
    ZERO_ANSWERS = 25  #: frames answered with 0 V because the lifecycle was not active
    T0_NS = 26  #: time origin of the ring's t_s column
    SWAP_SEQ = 27  #: seq of the last frame answered before the last swap (-1: none)
    LAST_FRAME_OK = 28  #: 1 when the last message was a frame that got an answer
    SENSOR_FAULTS = 29  #: active steps that flagged a stuck strain or load signal (each one a Fault.SENSOR)
    ESTOP = 30  #: 1: latched emergency stop; every frame is answered with 0 V whatever ACTIVE says
    STALE_NS = 31  #: a frame older than this at dequeue (t_rx - t_send_ns) is answered with 0 V (0: off)
    STALE = 32  #: frames answered with 0 V because they were stale
    SEQ_REJECTED = 33  #: frames not answered while armed: seq repeated, backwards (replay) or >= 2^63
    Y_IMPLAUSIBLE = 34  #: frames with |y| above DPar.Y_PLAUS_MAX_V (answered with 0 V)
    T_STREAM_NS = 35  #: first frame of the current stream (no gap longer than WD_TIMEOUT_NS since)
    LAST_GOOD_SEQ = 36  #: seq of the last accepted frame
    HAVE_GOOD_SEQ = 37
    SEQ_RESTARTS = 38  #: a backwards seq while not armed: the plant restarted, the baseline follows it
    EXIT_ZERO = 39  #: 0 V frames sent as the loop stopped (shutdown, receive error)
    T_REF_AT_TRIP_NS = 40  #: the watchdog's reference (last frame or arming) when it tripped


N_DCTL = 41


class DPar(IntEnum):
    """Slots of the float64 parameter array ``fpar``."""

    FX_FIXED_N = 0  #: F_x used for scheduling when DCtl.FX_FIXED is 1, N
    FX_PLAUS_MIN_N = 1  #: sensor frames with F_x below this are rejected (answered with 0 V), N
    FX_PLAUS_MAX_N = 2
    Q_MM_PER_V = 3  #: eq. 53 scale for the q column: q = y * this, mm/V
    LAST_Y0 = 4  #: y, F_x (as stepped) and u of the last active step: the bumpless swap reads them
    LAST_Y1 = 5
    LAST_F = 6
    LAST_U0 = 7
    LAST_U1 = 8
    Y_PLAUS_MAX_V = 9  #: sensor frames with |y_y| or |y_z| above this are rejected (answered with 0 V), V


N_DPAR = 10


class Fault(IntEnum):
    """Why the loop forced 0 V and asks the lifecycle to enter *error*."""

    NONE = 0
    WATCHDOG = 1  #: no sensor frame for the watchdog timeout
    OVERRUN = 2  #: policy "halt": CONSEC_LIMIT consecutive misses after the grace
    CONTROLLER = 3  #: the step returned NONFINITE_STATE (a failed controller)
    RECV_ERROR = 4  #: zmq_recv failed (socket closed under the loop)
    SENSOR = 5  #: the step flagged SENSOR_STUCK or LOAD_STUCK: a frozen or disconnected strain or load signal
    LOOP_EXCEPTION = 6  #: the loop thread raised (outside the compiled loop): 0 V frame sent, loop ended


class LoopExit(IntEnum):
    """Return codes of :func:`daemon_loop`."""

    STOPPED = 0
    SWAP = 1
    RECV_ERROR = 2


#: row flags of the ring / recording (``flags`` column); the daemon's meanings (docs/daemon.md)
ROW_FLAG_MISS = 4  #: this cycle missed its budget
ROW_FLAG_SATURATED = 16  #: the step saturated
ROW_FLAG_ZERO_OUTPUT = 32  #: answered with 0 V (lifecycle not active, or a fault)
ROW_FLAG_FX_IMPLAUSIBLE = 64  #: F_x outside the plausible range: answered with 0 V
ROW_FLAG_STALE = 128  #: the frame was older than DCtl.STALE_NS when dequeued: answered with 0 V
ROW_FLAG_Y_IMPLAUSIBLE = 8  #: |y| above the plausible bound: answered with 0 V (the flags column is one byte)
#: a sensor frame's t_send_ns is used as the start of its latency when it lies in (t_rx - this, t_rx]
#: (same host, same clock); otherwise the dequeue time is (a plant on another host)
_SEND_TIME_WINDOW_NS = 1_000_000_000

_STOP, _BUDGET = int(Ctl.STOP), int(Ctl.BUDGET_NS)
_SWAP, _ACTIVE, _FX_FIXED, _WD_ARMED, _WD_TO = (int(DCtl.SWAP), int(DCtl.ACTIVE), int(DCtl.FX_FIXED),
                                                int(DCtl.WD_ARMED), int(DCtl.WD_TIMEOUT_NS))
_T_ARMED, _T_LAST, _T_TRIP, _FAULT = int(DCtl.T_ARMED_NS), int(DCtl.T_LAST_RX_NS), int(DCtl.T_TRIP_NS), int(DCtl.FAULT)
_HALT, _CLIM, _GRACE, _CONSEC, _CMAX, _OVR = (int(DCtl.HALT_ON_OVERRUN), int(DCtl.CONSEC_LIMIT),
                                              int(DCtl.GRACE_UNTIL_NS), int(DCtl.CONSEC), int(DCtl.CONSEC_MAX),
                                              int(DCtl.OVERRUNS))
_ROWS, _FXI, _TRIPS, _ZERO, _T0 = (int(DCtl.ROWS), int(DCtl.FX_IMPLAUSIBLE), int(DCtl.WD_TRIPS),
                                   int(DCtl.ZERO_ANSWERS), int(DCtl.T0_NS))
_SWAP_SEQ, _LAST_OK = int(DCtl.SWAP_SEQ), int(DCtl.LAST_FRAME_OK)
_P_FXF, _P_PMIN, _P_PMAX, _P_Q = (int(DPar.FX_FIXED_N), int(DPar.FX_PLAUS_MIN_N), int(DPar.FX_PLAUS_MAX_N),
                                  int(DPar.Q_MM_PER_V))
_P_Y0, _P_Y1, _P_F, _P_U0, _P_U1 = (int(DPar.LAST_Y0), int(DPar.LAST_Y1), int(DPar.LAST_F), int(DPar.LAST_U0),
                                    int(DPar.LAST_U1))
_F_WD, _F_OVR, _F_CTRL, _F_RECV = int(Fault.WATCHDOG), int(Fault.OVERRUN), int(Fault.CONTROLLER), int(Fault.RECV_ERROR)
_F_SENSOR, _SENSOR_FAULTS = int(Fault.SENSOR), int(DCtl.SENSOR_FAULTS)
_ST_STUCK = int(StepStatus.SENSOR_STUCK) | int(StepStatus.LOAD_STUCK)
_ST_Y_STUCK = int(StepStatus.SENSOR_STUCK)
_X_STOP, _X_SWAP, _X_RECV = int(LoopExit.STOPPED), int(LoopExit.SWAP), int(LoopExit.RECV_ERROR)
_C_CYCLES, _C_PREV_MISS, _C_LAST_STATUS, _C_RECV_ERR = (int(Counter.CYCLES), int(Counter.PREV_MISS),
                                                        int(Counter.LAST_STATUS), int(Counter.RECV_ERRORS))
_C_RUNNING, _C_LAST_SEQ = int(Counter.RUNNING), int(Counter.LAST_SEQ)
_FE_NONE, _FE_NONFINITE = int(FrameError.NONE), int(FrameError.NONFINITE)
_ST_SAT, _ST_NFS, _ST_CLAMPED = int(StepStatus.SATURATED), int(StepStatus.NONFINITE_STATE), int(StepStatus.FX_CLAMPED)
_ESTOP, _STALE_NS, _STALE, _SEQ_REJ, _YI = (int(DCtl.ESTOP), int(DCtl.STALE_NS), int(DCtl.STALE),
                                             int(DCtl.SEQ_REJECTED), int(DCtl.Y_IMPLAUSIBLE))
_T_STREAM, _LAST_GOOD, _HAVE_GOOD, _SEQ_RST, _EXIT_ZERO = (int(DCtl.T_STREAM_NS), int(DCtl.LAST_GOOD_SEQ),
                                                           int(DCtl.HAVE_GOOD_SEQ), int(DCtl.SEQ_RESTARTS),
                                                           int(DCtl.EXIT_ZERO))
_P_YMAX = int(DPar.Y_PLAUS_MAX_V)
_T_REF_TRIP = int(DCtl.T_REF_AT_TRIP_NS)
_ASIZE = ACTUATOR_FRAME_SIZE
_NAN = np.nan


@njit(nogil=True)
def _send_zero(sock, stats, raw_tx, rec_tx, t_now):  # pragma: no cover - compiled
    """One 0 V actuator frame (answering the last seq) for a plant that still listens; 1 when it went out."""
    nb_pack_actuator(rec_tx, stats[_C_LAST_SEQ], 0, 0, t_now, t_now, 0, 0.0, 0.0)
    return 1 if zmq_send(sock, raw_tx.ctypes.data, _ASIZE, ZMQ_DONTWAIT) == _ASIZE else 0


@njit(nogil=True)
def _trip(sock, ctl, stats, raw_tx, rec_tx, t_now):  # pragma: no cover - compiled
    """Watchdog: 0 V from now on, fault, and one 0 V actuator frame for a plant that still listens."""
    t_ref = ctl[_T_LAST]
    if ctl[_T_ARMED] > t_ref:
        t_ref = ctl[_T_ARMED]
    ctl[_T_REF_TRIP] = t_ref  # frames after the trip move T_LAST on; the reaction is measured from this
    ctl[_ACTIVE] = 0
    ctl[_WD_ARMED] = 0
    ctl[_T_TRIP] = t_now
    ctl[_TRIPS] += 1
    if ctl[_FAULT] == 0:
        ctl[_FAULT] = _F_WD
    _send_zero(sock, stats, raw_tx, rec_tx, t_now)


@njit(nogil=True)
def _wait_frame(sock, raw_rx, raw_tx, rec_tx, ctl, stats, ts):  # pragma: no cover - compiled
    """One message: its size, -1 (nothing: look at ctl again) or -2 (error). Runs the watchdog."""
    if ctl[_WD_ARMED] == 0:
        return recv_block(sock, raw_rx)
    t_ref = ctl[_T_LAST]
    if ctl[_T_ARMED] > t_ref:
        t_ref = ctl[_T_ARMED]
    deadline = t_ref + ctl[_WD_TO]
    now = now_ns(ts)
    if now >= deadline:
        _trip(sock, ctl, stats, raw_tx, rec_tx, now)
        return -1
    if deadline - now > _BLOCK_NS + _NEAR_MARGIN_NS:
        return recv_block(sock, raw_rx)  # returns within RCVTIMEO (1 ms), before the deadline
    n = recv_nowait(sock, raw_rx)
    if n != -1:
        return n
    t_wake = now + _NEAR_SLEEP_NS
    if t_wake > deadline:
        t_wake = deadline
    sleep_until_ns(t_wake, ts)
    return -1


@njit(nogil=True)
def daemon_loop(sock, mats, lims, x, work, zmats, zlims, zx, zwork, y, u, raw_rx, rec_rx, raw_tx, rec_tx, ts,
                ctl, fpar, stats, hist_lat, hist_comp, fring, iring):  # pragma: no cover - compiled
    """Serve the plant on one PAIR socket until STOP, a swap request or a receive error.

    Parameters
    ----------
    sock : int
        ``void*`` handle of the connected PAIR data socket.
    mats, lims, x, work
        The controller (:attr:`rt_core.controller.Controller.kernel_args`).
    zmats, zlims, zx, zwork
        The zero controller: its step answers 0 V with the full rt_core accounting.
    y, u
        float64[2] scratch.
    raw_rx, rec_rx, raw_tx, rec_tx, ts
        Frame buffers (:func:`rt_core.protocol.sensor_buffer` / ``actuator_buffer``), timespec.
    ctl, fpar
        Control (rt_core Ctl + :class:`DCtl`) and parameters (:class:`DPar`).
    stats, hist_lat, hist_comp
        rt_core :class:`~rt_core.loop.LoopStats` arrays.
    fring, iring
        Row ring (columns of ``hil._kernel``: C_*, I_*), rows counted in ``ctl[DCtl.ROWS]``.

    Returns
    -------
    int
        :class:`LoopExit`.
    """
    stats[_C_RUNNING] = 1
    code = _X_STOP
    R = fring.shape[0]
    while ctl[_STOP] == 0:
        if ctl[_SWAP] != 0:
            code = _X_SWAP
            break
        n = _wait_frame(sock, raw_rx, raw_tx, rec_tx, ctl, stats, ts)
        if n == -1:
            continue
        if n == -2:
            stats[_C_RECV_ERR] += 1
            ctl[_ACTIVE] = 0
            if ctl[_FAULT] == 0:
                ctl[_FAULT] = _F_RECV
            code = _X_RECV
            ctl[_EXIT_ZERO] += _send_zero(sock, stats, raw_tx, rec_tx, now_ns(ts))
            break
        t_rx = now_ns(ts)
        reason = nb_check_sensor(rec_rx, n)
        row_flags = 0
        fx_meas = _NAN
        active = ctl[_ACTIVE] != 0 and ctl[_ESTOP] == 0
        t_ref = t_rx  # start of this frame's latency: its send time when that is on our clock
        if reason == _FE_NONE or reason == _FE_NONFINITE:
            r = rec_rx[0]
            seq = np.int64(r.seq)  # a u64 >= 2^63 reads negative: refused like a replay
            if seq < 0 or (ctl[_HAVE_GOOD] != 0 and seq <= ctl[_LAST_GOOD]):
                if ctl[_WD_ARMED] != 0 or seq < 0:
                    ctl[_SEQ_REJ] += 1  # a repeated or backwards frame while armed: not stepped, not answered
                    ctl[_LAST_OK] = 0
                    continue
                ctl[_SEQ_RST] += 1  # not armed (0 V anyway): a restarted plant, the baseline follows it
            ctl[_LAST_GOOD] = seq
            ctl[_HAVE_GOOD] = 1
            if ctl[_WD_ARMED] != 0:
                t_wd = ctl[_T_LAST]
                if ctl[_T_ARMED] > t_wd:
                    t_wd = ctl[_T_ARMED]
                if t_rx - t_wd > ctl[_WD_TO]:
                    # a gap longer than the watchdog seen only now (this loop itself was stopped or starved,
                    # e.g. SIGSTOP): trip as if it had been seen in time; the state is too old to step on
                    _trip(sock, ctl, stats, raw_tx, rec_tx, t_rx)
                    active = False
            if ctl[_T_STREAM] == 0 or t_rx - ctl[_T_LAST] > ctl[_WD_TO]:
                ctl[_T_STREAM] = t_rx  # a new stream: the first frame, or after a watchdog-long gap
            ctl[_T_LAST] = t_rx  # a frame of the plant (even one with a NaN): the plant is alive
            t_send = r.t_send_ns
            if t_send <= t_rx and t_send > t_rx - _SEND_TIME_WINDOW_NS:
                t_ref = t_send
            fx_meas = r.F_x_N
            if reason == _FE_NONE and not (fx_meas >= fpar[_P_PMIN] and fx_meas <= fpar[_P_PMAX]):
                ctl[_FXI] += 1
                row_flags |= ROW_FLAG_FX_IMPLAUSIBLE
                active = False  # answered by the zero controller: 0 V, the controller state held
            elif reason == _FE_NONE and not (abs(r.y_y_V) <= fpar[_P_YMAX] and abs(r.y_z_V) <= fpar[_P_YMAX]):
                ctl[_YI] += 1
                row_flags |= ROW_FLAG_Y_IMPLAUSIBLE
                active = False
            elif ctl[_FX_FIXED] != 0:
                r.F_x_N = fpar[_P_FXF]
            if ctl[_STALE_NS] > 0 and t_send < t_rx - ctl[_STALE_NS]:
                ctl[_STALE] += 1  # older than allowed when dequeued: the safe answer, not a late step
                row_flags |= ROW_FLAG_STALE
                active = False
        if active:
            comp = serve_frame(rec_rx, n, t_rx, rec_tx, mats, lims, x, y, u, work, ctl, stats, ts)
        else:
            comp = serve_frame(rec_rx, n, t_rx, rec_tx, zmats, zlims, zx, y, u, zwork, ctl, stats, ts)
        if comp < 0:
            ctl[_LAST_OK] = 0
            continue  # size, magic, version: counted by serve_frame, no answer
        rc = zmq_send(sock, raw_tx.ctypes.data, _ASIZE, ZMQ_DONTWAIT)
        t_sent = now_ns(ts)
        account(stats, hist_lat, hist_comp, ctl, t_ref, t_sent, comp, rc == _ASIZE)
        ctl[_LAST_OK] = 1
        st = stats[_C_LAST_STATUS]
        if active:
            fpar[_P_Y0] = y[0]
            fpar[_P_Y1] = y[1]
            fpar[_P_F] = rec_rx[0].F_x_N
            fpar[_P_U0] = u[0]
            fpar[_P_U1] = u[1]
            if st & _ST_NFS:
                ctl[_ACTIVE] = 0  # a failed controller: 0 V from the next frame on
                ctl[_WD_ARMED] = 0
                if ctl[_FAULT] == 0:
                    ctl[_FAULT] = _F_CTRL
        else:
            row_flags |= ROW_FLAG_ZERO_OUTPUT
            ctl[_ZERO] += 1
        # the plausibility rule: a frozen sensor while the lifecycle is active, 0 V from the next frame on. Also
        # when this frame was answered with 0 V (stale or implausible: the zero path counts the repeats too);
        # otherwise the stepped frames after it kept their outputs until the controller's own count got there
        # (measured on a loaded machine: 5707 stale frames of 15000, non-zero outputs 5 frames after the flag).
        # A fixed F_x is constant on purpose.
        if ctl[_ACTIVE] != 0 and st & (_ST_STUCK if ctl[_FX_FIXED] == 0 else _ST_Y_STUCK):
            ctl[_ACTIVE] = 0
            ctl[_WD_ARMED] = 0
            ctl[_SENSOR_FAULTS] += 1
            if ctl[_FAULT] == 0:
                ctl[_FAULT] = _F_SENSOR
        if st & _ST_SAT:
            row_flags |= ROW_FLAG_SATURATED
        # overrun policy: runs of consecutive misses after the grace
        if stats[_C_PREV_MISS] != 0:
            row_flags |= ROW_FLAG_MISS
            if ctl[_WD_ARMED] != 0 and t_rx >= ctl[_GRACE]:
                ctl[_CONSEC] += 1
                if ctl[_CONSEC] > ctl[_CMAX]:
                    ctl[_CMAX] = ctl[_CONSEC]
                if ctl[_CONSEC] == ctl[_CLIM]:
                    ctl[_OVR] += 1
                    if ctl[_HALT] != 0:
                        ctl[_ACTIVE] = 0
                        ctl[_WD_ARMED] = 0
                        if ctl[_FAULT] == 0:
                            ctl[_FAULT] = _F_OVR
        else:
            ctl[_CONSEC] = 0
        # the row for telemetry and recording (written completely before ROWS is incremented)
        k = ctl[_ROWS] % R
        tr = rec_tx[0]
        fring[k, K.C_T] = (t_rx - ctl[_T0]) * 1e-9
        fring[k, K.C_F] = _NAN
        fring[k, K.C_FM] = fx_meas
        fring[k, K.C_Y0] = y[0]
        fring[k, K.C_Y1] = y[1]
        fring[k, K.C_U0] = tr.u_y_V
        fring[k, K.C_U1] = tr.u_z_V
        fring[k, K.C_VP0] = _NAN
        fring[k, K.C_VP1] = _NAN
        fring[k, K.C_Q0] = y[0] * fpar[_P_Q]
        fring[k, K.C_Q1] = y[1] * fpar[_P_Q]
        fring[k, K.C_QT0] = _NAN
        fring[k, K.C_QT1] = _NAN
        iring[k, K.I_STATUS] = st
        iring[k, K.I_FLAGS] = row_flags
        iring[k, K.I_RTT] = -1
        iring[k, K.I_COMP] = comp
        ctl[_ROWS] += 1
    if code == _X_STOP and sock != 0:
        ctl[_EXIT_ZERO] += _send_zero(sock, stats, raw_tx, rec_tx, now_ns(ts))  # the last frame out is 0 V
    stats[_C_RUNNING] = 0
    return code


_CLOCK_THREAD_CPUTIME_ID = 3  # <time.h> on Linux


@njit(nogil=True)
def _cpu_ns(ts):  # pragma: no cover - compiled
    clock_gettime(_CLOCK_THREAD_CPUTIME_ID, ts.ctypes.data)
    return ts[0] * 1000000000 + ts[1]


@njit(nogil=True)
def time_steps(mats, lims, x, work, y, u, F_lo, F_hi, y_amp, out_ns, ts):  # pragma: no cover - compiled
    """Time ``out_ns.shape[0]`` steps of a controller on copies of its state (y a slow sine, F_x a sweep).

    Writes each step's cost into ``out_ns``: the calling thread's CPU time (CLOCK_THREAD_CPUTIME_ID,
    ns), so that the figure is the controller's and not the preemptions of a shared machine (the
    timing thread is not the real-time one). ``x`` and ``work`` are the caller's copies: the live
    controller is not touched.
    """
    n = out_ns.shape[0]
    for k in range(n):
        s = k / n
        y[0] = y_amp * np.sin(6.283185307179586 * 7.0 * s)
        y[1] = y_amp * np.cos(6.283185307179586 * 5.0 * s)
        F = F_lo + (F_hi - F_lo) * s
        t0 = _cpu_ns(ts)
        step_kernel(mats, lims, x, y, F, u, work)
        out_ns[k] = _cpu_ns(ts) - t0
