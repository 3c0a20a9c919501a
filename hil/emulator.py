"""The plant emulator: the truth plant (:mod:`hil.truth`) behind the rt_core frame protocol.

``Emulator`` holds the truth model, the calibrated imperfection and a load profile, and serves a
controller over one ZeroMQ PAIR socket that it **binds** (the controller connects):

- lock-step (deterministic, as fast as the controller answers): sample k, send sensor frame k,
  integrate [t_k, t_k+1) with the held output, wait for the answer to frame k, hold it over
  [t_k+1, t_k+2). The output computed from sample k thus acts one sample later, held by a ZOH:
  1.5 samples of effective delay (one sample of computation/transport, half a sample of ZOH), the
  true delay that the design model approximates by a Padé term.
- real time: own 5 kHz clock (absolute ``clock_nanosleep`` then a short spin); at each tick the
  answer to the previous frame is applied if it arrived in time, otherwise u is held and a miss is
  counted. After ``max_frame_age`` periods without an applied frame the plant-side fail-safe of
  docs/protocol.md applies 0 V until a frame is applied again.

The compiled loop (:func:`hil._kernel.serve_loop`) runs in its own thread with the GIL released and
hands rows to the writer (this thread) through a ring buffer; the writer appends them to the HDF5
recording (:mod:`hil.recording`), flushes, and reports progress. The process entry point
``beamctl emulator`` (or ``python -m hil.emulator``) prints JSON lines on stdout: ``ready`` (with
the bound endpoint), ``progress``, ``failsafe`` / ``failsafe_cleared`` (real time) and ``done``.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import scipy.linalg
import zmq
from numpy.typing import NDArray

from hil import _kernel as K
from hil.calibration import Calibration, calibrate
from hil.profiles import LoadProfile, parse_profile
from hil.truth import BeamAtLoad, PlantConfig, TruthModel, build_truth_model, load_plant_config
from rt_core.protocol import MAX_ACTUATOR_FRAME_AGE_PERIODS

__all__ = ["Emulator", "EmulatorResult", "pack_model", "new_state", "profile_bundle", "plane_system", "plane_systems", "add_emulator_arguments", "emulator_main",
           "serve_and_record", "warm_up", "wait_for_peer", "check_max_frame_age", "RING_ROWS", "HANDSHAKE_TIMEOUT_S",
           "MAX_FRAME_AGE_LIMIT_PERIODS"]

#: rows of the ring between the compiled loop and the writer (13 s at 5 kHz)
RING_ROWS = 1 << 16
#: how long the emulator waits for a controller to connect, s
HANDSHAKE_TIMEOUT_S = 60.0
#: the connecting side attaches its pipe just after the bound side's handshake event
HANDSHAKE_SETTLE_S = 0.05
#: receive timeout of the compiled loop's blocking receive (then it checks stop and the lock-step timeout), ms
RECV_POLL_MS = 50
#: real time: sleep until this long before a tick, then spin, ns (as the benchmark pacer)
SPIN_NS = 30_000
#: grid step of the tabulated exact discretisation, N. The transition matrices are analytic in F_x;
#: linear interpolation over 5 N errs by ~1.5e-8 of the largest entry at mid-grid (6e-8 over 10 N,
#: quadratic in the step; checked against expm in tests/test_hil_emulator.py), far below the y noise
F_TABLE_STEP_N = 5.0
#: real time: SCHED_FIFO priority of the emulator's pacing thread and of its libzmq I/O thread (below
#: the pacer of the benchmarks, 70, and above the controller loop's default, 50)
REALTIME_FIFO_PRIORITY = 60
#: writer poll period, s
WRITER_POLL_S = 0.05
#: the largest accepted ``max_frame_age`` (periods; 1 s at 5 kHz): holding a voltage longer than that without
#: a command is no fail-safe (default: rt_core.protocol.MAX_ACTUATOR_FRAME_AGE_PERIODS)
MAX_FRAME_AGE_LIMIT_PERIODS = 5000


def _stage_matrices(A: NDArray, B: NDArray, T: float, nsub: int) -> tuple[NDArray, NDArray]:
    """exp(A tau) and int_0^tau exp(A s) ds B at tau = i T / (2 nsub), i = 0..2 nsub (Van Loan's block exponential)."""
    n = A.shape[0]
    E = np.empty((2 * nsub + 1, n, n))
    G = np.empty((2 * nsub + 1, n))
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = A
    aug[:n, n] = B[:, 0]
    for i in range(2 * nsub + 1):
        ex = scipy.linalg.expm(aug * (i * T / (2 * nsub)))
        E[i] = ex[:n, :n]
        G[i] = ex[:n, n]
    return E, G


def plane_systems(model: TruthModel, F_x, beam: BeamAtLoad | None = None) -> tuple[NDArray, NDArray, NDArray]:
    """Continuous linear systems of one plane at each load of ``F_x`` (N) without the voltage limit.

    States ``[x_rf, eta, eta', x_sg]``, inputs u (V, real-time output) and d (N mm); the beam's matrices
    at each load (:meth:`hil.truth.TruthModel.beam_at`: dynamic modes and the others' static
    response; ``beam``: :meth:`~hil.truth.TruthModel.beam_at` at these loads, when the caller has it).
    Returns (A, B_u, B_d) with a leading load axis.
    """
    F = np.atleast_1d(np.asarray(F_x, float))
    L = len(F)
    rf, sg, n = model.rf, model.sg, model.n_modes
    nrf, ns = rf.n, sg.n
    nz = nrf + 2 * n + ns
    G_pa = model.params.G_pa
    b = model.beam_at(F) if beam is None else beam
    A = np.zeros((L, nz, nz))
    Bu = np.zeros((L, nz))
    Bd = np.zeros((L, nz))
    r, e, v, s = slice(0, nrf), slice(nrf, nrf + n), slice(nrf + n, nrf + 2 * n), slice(nrf + 2 * n, nz)
    A[:, r, r] = rf.A
    Bu[:, r] = rf.B[:, 0]
    A[:, e, v] = np.eye(n)
    A[:, v, e] = -b.K
    A[:, v, v] = -model.D_m
    A[:, v, r] = G_pa * b.b_u[:, :, None] * rf.C[0][None, None, :]  # V_p = G_pa (C_rf x_rf + D_rf u)
    Bu[:, v] = G_pa * b.b_u * rf.D[0, 0]
    Bd[:, v] = b.b_d
    bsg = sg.B[:, 0]
    A[:, s, e] = bsg[None, :, None] * b.c_strain[:, None, :]
    A[:, s, r] = G_pa * b.r_u[:, None, None] * np.outer(bsg, rf.C[0])[None]
    A[:, s, s] = sg.A
    Bu[:, s] = G_pa * rf.D[0, 0] * b.r_u[:, None] * bsg[None]
    Bd[:, s] = b.r_d[:, None] * bsg[None]
    return A, Bu, Bd


def plane_system(model: TruthModel, F_x: float) -> tuple[NDArray, NDArray, NDArray]:
    """:func:`plane_systems` at one load F_x (N): (A, B_u, B_d)."""
    A, Bu, Bd = plane_systems(model, [float(F_x)])
    return A[0], Bu[0], Bd[0]


def _discretise(model: TruthModel, F_x: NDArray, T: float, late_fraction: float = 1.0,
                beam: BeamAtLoad | None = None) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """Exact discretisation over T at each load of ``F_x``: ZOH of u, first-order hold of d.

    ``x(T) = Phi x + Gu u + Ga d(0) + Gb (d(T) - d(0))``, from one block exponential per load
    (Van Loan, "Computing integrals involving the matrix exponential", IEEE TAC 1978), batched.
    Returns ``(Phi, Gu, Ga, Gb, Gu_late)`` with ``Gu_late = int_0^{late_fraction T} exp(A s) ds B_u``:
    the part of Gu due to a u held over the last ``late_fraction`` of the sample (the delay line's
    u_b; 1.0: all of Gu).
    """
    A, Bu, Bd = plane_systems(model, F_x, beam)
    L, nz = A.shape[0], A.shape[1]
    M = np.zeros((L, nz + 3, nz + 3))
    M[:, :nz, :nz] = A
    M[:, :nz, nz] = Bu
    M[:, :nz, nz + 1] = Bd
    M[:, nz + 1, nz + 2] = 1.0 / T  # d' = (d(T) - d(0)) / T carried by the last state
    ex = scipy.linalg.expm(M * T)
    Gu = ex[:, :nz, nz]
    Gu_late = Gu if late_fraction == 1.0 else scipy.linalg.expm(M[:, :nz + 1, :nz + 1] * (late_fraction * T))[:, :nz, nz]
    return ex[:, :nz, :nz], Gu, ex[:, :nz, nz + 1], ex[:, :nz, nz + 2], Gu_late


def _node_voltage_forms(E: NDArray, G: NDArray, C_rf: NDArray, D_rf: float, G_pa: float, i_s: int
                        ) -> tuple[NDArray, NDArray, NDArray, NDArray, float]:
    """The stack voltage at each stage node as a linear form of the filter state at t_k, u_a and u_b.

    u_a acts until node ``i_s``, u_b from it (``i_s`` = 0: u_b throughout). Precomputed so that the
    per-sample probes and the RK4 stage voltages are one dot product each (docs/hil.md).
    """
    n_nodes, nrf = G.shape
    V_z = np.zeros((n_nodes, nrf))
    V_a = np.zeros(n_nodes)
    V_b = np.zeros(n_nodes)
    for i in range(n_nodes):
        if i_s == 0 or i < i_s:
            V_z[i] = G_pa * C_rf @ E[i]
            (V_b if i_s == 0 else V_a)[i] = G_pa * (D_rf + C_rf @ G[i])
        else:
            ii = i - i_s
            V_z[i] = G_pa * C_rf @ E[ii] @ E[i_s]
            V_a[i] = G_pa * C_rf @ E[ii] @ G[i_s]
            V_b[i] = G_pa * (D_rf + C_rf @ G[ii])
    return V_z, V_a, V_b, G_pa * C_rf @ E[i_s], float(G_pa * (D_rf + C_rf @ G[i_s]))


def pack_model(model: TruthModel, calib: Calibration, noise: bool = True,
               F_table_max_N: float | None = None, F_table_min_N: float = 0.0) -> K.PlantModel:
    """The named bundle the compiled kernel reads (:class:`hil._kernel.PlantModel`).

    The exact discretisation is tabulated every ``F_TABLE_STEP_N`` from ``F_table_min_N`` (rounded
    down to the step: the nodes are those of the full table, so the values are too) to
    ``F_table_max_N`` (default 1.2 F_x,max of the parameters); loads outside the table use the RK4
    path, with the static response of the other modes held at the table's end. The delay is the model's (:meth:`hil.truth.TruthModel.delay`).
    """
    p, pl = model.params, model.plant
    T = 1.0 / p.f_s
    nsub = model.substeps()
    m_whole, j_sub, _ = model.delay()
    if m_whole + 2 > K.DELAY_ROWS:  # the line must hold u_k-m-1 .. u_k (hil.truth.DELAY_SAMPLES_RANGE keeps it so)
        raise ValueError(f"pack_model: a delay of {m_whole} whole samples needs a delay line of {m_whole + 2} rows, "
                         f"the kernel has {K.DELAY_ROWS}")
    E, G = _stage_matrices(model.rf.A, model.rf.B, T, nsub)
    th = math.radians(calib.direction_deg)
    F_hi = 1.2 * p.F_x_max if F_table_max_N is None else F_table_max_N
    F_lo = max(0.0, math.floor(F_table_min_N / F_TABLE_STEP_N)) * F_TABLE_STEP_N
    Fgrid = np.arange(F_lo, F_hi + F_TABLE_STEP_N, F_TABLE_STEP_N)
    # the static response of the modes not integrated, on the table's grid: in the transition matrices, and
    # for the RK4 path and q_true (computed once: a batched solve per load)
    corrections = model.residual.corrections(Fgrid)
    Phi, Gu, Ga, Gb, Gu_late = _discretise(model, Fgrid, T, late_fraction=1.0 - j_sub / nsub,
                                           beam=model.beam_at(Fgrid, corrections))
    Gu_early = np.zeros_like(Gu) if j_sub == 0 else Gu - Gu_late
    dK, dbu, dbd, dc, dm, ru, rd, qu, qd = corrections
    V_z, V_a, V_b, V_z_left, V_a_left = _node_voltage_forms(E, G, model.rf.C[0], float(model.rf.D[0, 0]),
                                                            float(p.G_pa), 2 * j_sub)
    c = np.ascontiguousarray
    return K.PlantModel(
        K_e_m=c(model.K_e_m), K_g_m=c(model.K_g_m), D_m=c(model.D_m), b_u=c(model.b_u), b_d=c(model.b_d),
        c_strain=c(model.c_strain), c_mid=c(model.c_mid), A_sg=c(model.sg.A), B_sg=c(model.sg.B[:, 0]),
        C_sg=c(model.sg.C[0]), E_nodes=c(E), G_nodes=c(G), C_rf=c(model.rf.C[0]), D_rf=float(model.rf.D[0, 0]),
        V_z=c(V_z), V_a=c(V_a), V_b=c(V_b), V_z_left=c(V_z_left), V_a_left=V_a_left,
        dK=c(dK), db_u=c(dbu), db_d=c(dbd), dc_strain=c(dc), dc_mid=c(dm), r_u=c(ru), r_d=c(rd), q_u=c(qu),
        q_d=c(qd), G_pa=float(p.G_pa), V_p_limit_V=float(pl.V_p_limit_V),
        M_0_Nmm=float(calib.M_0_Nmm), e_mm=float(calib.e_mm), dir_y=math.cos(th), dir_z=math.sin(th),
        q_per_V=1.0 / (p.G_sg * model.C_y_m),  # eq. 53 with y_b = y / G_sg
        T_s=T, noise_y_V=float(pl.noise_y_V) if noise else 0.0, noise_F_N=float(pl.noise_F_N) if noise else 0.0,
        delay_whole=int(m_whole), delay_substep=int(j_sub),
        F_grid=Fgrid, Phi=c(Phi), Gu_early=c(Gu_early), Gu_late=c(Gu_late), Ga=c(Ga), Gb=c(Gb))


def new_state(pm: K.PlantModel, Z: NDArray) -> K.PlantState:
    """A fresh :class:`hil._kernel.PlantState` from the planes' state Z (2, nz): empty delay line (0 V)."""
    w = max(Z.shape[1], pm.E_nodes.shape[0])
    return K.PlantState(Z=np.ascontiguousarray(Z, float), u_line=np.zeros((K.DELAY_ROWS, 2)),
                        info_line=np.full((K.DELAY_ROWS, 3), -1, np.int64) * np.array([0, 1, 1]),
                        work=np.zeros((10, w)))


def profile_bundle(profile: LoadProfile) -> K.Profile:
    """The load profile as the compiled code takes it."""
    code, par, tt, tF = profile.as_arrays()
    return K.Profile(code=int(code), par=par, t_s=tt, F_N=tF)


@dataclass
class EmulatorResult:
    """How a served run ended: ``reason`` (see ``hil._kernel.REASON_NAMES``), rows, counters."""

    reason: str
    rows: int
    counters: dict[str, int]
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"reason": self.reason, "rows": self.rows, "counters": self.counters, "wall_s": self.wall_s, **self.extra}


class Emulator:
    """The truth plant with its imperfection and load profile, ready to serve.

    Parameters
    ----------
    config
        Plant parameters (:func:`hil.truth.load_plant_config`); default: the shipped defaults.
    profile
        The load profile; default: constant 337 N.
    noise
        False switches the measurement noise off (tests against a reference solver).
    F_table_N
        ``(lo, hi)`` loads (N) of the exact discretisation's table (default 0 to 1.2 F_x,max); loads
        outside it take the RK4 path. A co-simulation that knows its profile's range tabulates that.
    """

    def __init__(self, config: PlantConfig | None = None, profile: LoadProfile | None = None, noise: bool = True,
                 F_table_N: tuple[float, float] | None = None) -> None:
        from threadpoolctl import threadpool_limits

        self.config = config or load_plant_config()
        self.profile = profile or parse_profile(None)
        lo, hi = (0.0, None) if F_table_N is None else F_table_N
        # ~1300 small matrix exponentials and solves (the table and the static response of the modes not
        # integrated): one BLAS thread, as the emulator process runs (hil.experiments.SINGLE_THREAD_BLAS).
        # Threads only contend on these sizes: 0.39 s against 10 s measured on the loaded 2-core machine
        with threadpool_limits(1):
            self.model = build_truth_model(self.config)
            self.calibration = calibrate(self.model)
            self.pm = pack_model(self.model, self.calibration, noise=noise, F_table_max_N=hi, F_table_min_N=lo)
        self.ctl = np.zeros(K.N_CTL, np.int64)
        self.f_s = self.model.params.f_s

    def initial_state(self) -> NDArray:
        """Static equilibrium at F_x(0) with u = 0: the beam deformed by the imperfection, filters settled.

        Returns Z (2, n_z): per plane ``[x_rf, eta, eta', x_sg]``.
        """
        F0 = float(self.profile.evaluate(0.0))
        A, _, Bd = plane_system(self.model, F0)
        th = math.radians(self.calibration.direction_deg)
        Z = np.zeros((2, A.shape[0]))
        for p, dirp in enumerate((math.cos(th), math.sin(th))):
            Z[p] = -np.linalg.solve(A, Bd * self.calibration.moment_Nmm(F0) * dirp)
        return Z

    def simulate(self, u_seq: NDArray, Z: NDArray | None = None, force_rk4: bool = False, delayed: bool = False
                 ) -> tuple[NDArray, NDArray, NDArray]:
        """Open-loop run without sockets (noise not applied): u_seq (n, 2) V held per sample.

        ``delayed``: u_seq[k] is the output computed from sample k, applied through the plant's delay
        (:meth:`hil.truth.TruthModel.delay`) instead of held over [t_k, t_k+1).

        Returns y (n, 2) V, q_true (n, 2) mm, F_x (n,) N at the sample times t_k = k / f_s.
        """
        Z = self.initial_state() if Z is None else np.array(Z, float)
        u_seq = np.ascontiguousarray(u_seq, float)
        n = u_seq.shape[0]
        y, q, F = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n)
        K.simulate(self.pm, Z, profile_bundle(self.profile), u_seq, 0, bool(force_rk4), bool(delayed), y, q, F)
        return y, q, F

    def request_stop(self) -> None:
        """Ask the loop to leave at the next sample (safe from a signal handler or another thread)."""
        self.ctl[K.K_STOP] = 1

    def serve(self, sock: zmq.Socket, *, realtime: bool = False, duration_s: float | None = None,
              q_stop_mm: float = 0.0, sat_hold_s: float = 0.0, timeout_s: float = 10.0,
              recorder: Any = None, progress: Callable[[dict], None] | None = None,
              progress_period_s: float = 0.5, max_frame_age: int = MAX_ACTUATOR_FRAME_AGE_PERIODS,
              events: Callable[[dict], None] | None = None) -> EmulatorResult:
        """Serve a connected controller on a PAIR socket until the duration, a stop condition or a stop request.

        ``duration_s`` None: the profile's duration (a constant profile runs until stopped).
        ``q_stop_mm`` > 0: stop when |q| from strains exceeds it; ``sat_hold_s`` > 0: stop after that long
        of continuous actuator saturation (stack limit or controller limit). ``timeout_s``: lock-step
        limit on one answer. ``recorder``: a :class:`hil.recording.RunRecorder` (or None).
        ``max_frame_age``: real time, the plant-side fail-safe (docs/protocol.md): after that many
        periods without an applied actuator frame 0 V is applied until a frame is applied again (0:
        off; lock-step: not applicable, plant time waits for each answer). ``events`` receives the
        ``failsafe`` / ``failsafe_cleared`` events (dicts) while the run goes, from the writer thread.

        Raises
        ------
        ValueError
            A delay under 1.5 samples in real time, or ``max_frame_age`` outside
            ``[0, MAX_FRAME_AGE_LIMIT_PERIODS]``.
        """
        max_frame_age = check_max_frame_age(max_frame_age)
        from rt_core._native import timespec
        from rt_core.protocol import actuator_buffer, sensor_buffer

        if realtime and self.pm.delay_whole < 1:
            raise ValueError(f"emulator: real time needs delay_samples >= 1.5 (the answer to frame k can only act "
                             f"from sample k+1), got {self.model.params.delay_samples} (effective "
                             f"{self.model.delay()[2]:.4g}); use lock-step")
        fbuf = np.zeros((RING_ROWS, K.N_FCOLS))
        ibuf = np.zeros((RING_ROWS, K.N_ICOLS), np.int64)
        ps = new_state(self.pm, self.initial_state())
        prof = profile_bundle(self.profile)
        run = self.run_limits(duration_s, q_stop_mm, sat_hold_s)
        tm = K.Timing(realtime=int(realtime), timeout_ns=int(timeout_s * 1e9), period_ns=int(round(1e9 / self.f_s)),
                      spin_ns=SPIN_NS, max_frame_age=max_frame_age)
        frames = K.Frames(*sensor_buffer(), *actuator_buffer(), timespec())
        rings = K.Rings(fbuf=fbuf, ibuf=ibuf, ctl=self.ctl)
        self.ctl[[K.K_SAT_RUN, K.K_FAILSAFES, K.K_FS_CLEARS, K.K_FS_ACTIVE, K.K_GAP_MAX]] = 0
        scan = _FailsafeEvents(events)
        sock.setsockopt(zmq.RCVTIMEO, RECV_POLL_MS)
        sock.setsockopt(zmq.SNDTIMEO, int(timeout_s * 1000))
        ctl = self.ctl
        err: list[BaseException] = []
        hygiene: dict[str, Any] = {}

        def body() -> None:
            if realtime:  # own clock: SCHED_FIFO for the pacing thread when permitted (refusals recorded)
                from rt_core.rt_hygiene import apply_rt_hygiene

                hygiene["emulator_thread"] = apply_rt_hygiene(fifo_priority=REALTIME_FIFO_PRIORITY,
                                                              lock_memory=False).as_dict()
            try:
                K.serve_loop(sock.underlying, self.pm, ps, prof, run, tm, frames, rings)
            except BaseException as exc:  # pragma: no cover - reported below
                err.append(exc)
                ctl[K.K_REASON] = K.R_RECV_ERROR

        t_wall = time.monotonic()
        th = threading.Thread(target=body, name="hil-emulator", daemon=True)
        th.start()
        last_progress = 0.0
        while True:
            alive = th.is_alive()
            self._drain(fbuf, ibuf, recorder, scan)
            now = time.monotonic()
            if progress is not None and (now - last_progress >= progress_period_s or not alive):
                last_progress = now
                progress(self._progress(fbuf))
            if not alive:
                break
            th.join(WRITER_POLL_S)
        if err:
            raise err[0]
        self._drain(fbuf, ibuf, recorder, scan)
        counters = {"misses": int(ctl[K.K_MISSES]), "late_frames": int(ctl[K.K_LATE]),
                    "overruns": int(ctl[K.K_OVERRUNS]), "send_failures": int(ctl[K.K_SEND_FAIL]),
                    "lost_rows": int(ctl[K.K_LOST]), "bad_frames": int(ctl[K.K_BAD]),
                    "failsafes": int(ctl[K.K_FAILSAFES]), "failsafe_clears": int(ctl[K.K_FS_CLEARS]),
                    "longest_frame_gap_periods": int(ctl[K.K_GAP_MAX])}
        return EmulatorResult(reason=K.REASON_NAMES[int(ctl[K.K_REASON])], rows=int(ctl[K.K_ROWS]),
                              counters=counters, wall_s=time.monotonic() - t_wall,
                              extra={"hygiene": hygiene} if hygiene else {})

    def run_limits(self, duration_s: float | None, q_stop_mm: float, sat_hold_s: float) -> K.RunLimits:
        """When a run ends (``duration_s`` None: the profile's duration) and its noise seed."""
        dur = self.profile.duration_s if duration_s is None else duration_s
        n_max = -1 if math.isinf(dur) else int(round(dur * self.f_s))
        return K.RunLimits(n_max=n_max, q_stop_mm=float(q_stop_mm), sat_hold_samples=int(round(sat_hold_s * self.f_s)),
                           seed=int(self.config.plant.seed))

    def _drain(self, fbuf: NDArray, ibuf: NDArray, recorder: Any, scan: "_FailsafeEvents | None" = None) -> None:
        ctl = self.ctl
        rows, written = int(ctl[K.K_ROWS]), int(ctl[K.K_WRITTEN])
        R = fbuf.shape[0]
        if rows - written > R:  # real time only: the loop overwrote rows the writer had not taken
            written = rows - R
        while written < rows:
            lo = written % R
            hi = min(lo + (rows - written), R)
            if recorder is not None:
                recorder.append(fbuf[lo:hi], ibuf[lo:hi])
            if scan is not None:
                scan.rows(written, fbuf[lo:hi], ibuf[lo:hi])
            written += hi - lo
        ctl[K.K_WRITTEN] = written

    def _progress(self, fbuf: NDArray) -> dict:
        rows = int(self.ctl[K.K_ROWS])
        if rows == 0:
            return {"event": "progress", "rows": 0}
        r = fbuf[(rows - 1) % fbuf.shape[0]]
        return {"event": "progress", "rows": rows, "t_s": float(r[K.C_T]), "F_x_N": float(r[K.C_F]),
                "q_mm": float(math.hypot(r[K.C_Q0], r[K.C_Q1]))}

    def describe(self) -> dict[str, Any]:
        """Attributes for the recording: parameters, calibration, profile, integration."""
        m = self.model
        return {"plant_params": self.config.to_dict(), "plant_params_source": self.config.source,
                "calibration": self.calibration.to_dict(), "profile": self.profile.describe(),
                "n_modes_per_plane": m.n_modes, "truth_modes": list(m.modes), "truth_static_modes": m.residual.n,
                "truth_convergence": m.convergence, "rk4_substeps": m.substeps(),
                "mode_frequencies_hz_at_F_x_m": (m.omega_m / (2 * math.pi)).tolist(),
                "fe_critical_load_N": m.fe_critical_load_N, "C_y_m": m.C_y_m, "G_sg": m.params.G_sg,
                "f_s_Hz": self.f_s, "delay_samples": m.params.delay_samples,
                "effective_delay_samples": m.delay()[2], "seed": int(self.config.plant.seed),
                "noise_y_V_rms": m.plant.noise_y_V, "noise_F_N_rms": m.plant.noise_F_N,
                "V_p_limit_V": m.plant.V_p_limit_V}


class _FailsafeEvents:
    """The rows' FLAG_FAILSAFE transitions as ``failsafe`` / ``failsafe_cleared`` events (writer side, not
    real-time safe: the compiled loop cannot print, it flags its rows and counts).

    ``failsafe``: ``age_periods`` (rows since the last row with an applied frame: the rule's age, exact
    unless rows were lost), ``t_s`` and ``row`` of the first row at 0 V. ``failsafe_cleared``: ``t_s`` and
    ``row`` of the first row with an applied frame again, ``failsafe_periods`` the rows at 0 V before it.
    """

    def __init__(self, emit: Callable[[dict], None] | None) -> None:
        self.emit = emit
        self.active = False
        self.last_applied = 0  # row 0 expects no frame
        self.entry_row = -1

    def rows(self, row0: int, fbuf: NDArray, ibuf: NDArray) -> None:
        """Scan the rows ``row0 .. row0 + len - 1`` (in order, each once)."""
        flags = ibuf[:, K.I_FLAGS]
        fs = (flags & K.FLAG_FAILSAFE) != 0
        applied = np.flatnonzero((flags & K.FLAG_MISS) == 0)
        if fs.any() or self.active:
            prev = np.concatenate(([self.active], fs[:-1]))
            for i in np.flatnonzero(fs != prev):
                row = row0 + int(i)
                if fs[i]:
                    j = int(np.searchsorted(applied, i)) - 1
                    last = row0 + int(applied[j]) if j >= 0 else self.last_applied
                    self.entry_row = row
                    ev = {"event": "failsafe", "age_periods": row - last, "t_s": float(fbuf[i, K.C_T]), "row": row}
                else:
                    ev = {"event": "failsafe_cleared", "failsafe_periods": row - self.entry_row,
                          "t_s": float(fbuf[i, K.C_T]), "row": row}
                if self.emit is not None:
                    self.emit(ev)
            self.active = bool(fs[-1])
        if applied.size:
            self.last_applied = row0 + int(applied[-1])


def check_max_frame_age(value: Any) -> int:
    """``max_frame_age`` as an int, or ValueError naming what is accepted (see :func:`Emulator.serve`)."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool) and (
        value == 0 or 1 <= value <= MAX_FRAME_AGE_LIMIT_PERIODS)
    if not ok:
        raise ValueError(f"max_frame_age: expected an integer number of sample periods in "
                         f"[1, {MAX_FRAME_AGE_LIMIT_PERIODS}], or 0 to switch the plant-side fail-safe off, got {value!r}")
    return int(value)


def _max_frame_age_arg(text: str) -> int:
    try:
        return check_max_frame_age(int(text))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected an integer number of sample periods in [1, {MAX_FRAME_AGE_LIMIT_PERIODS}] "
            f"(default {MAX_ACTUATOR_FRAME_AGE_PERIODS}), or 0 to switch the plant-side fail-safe off, "
            f"got {text!r}") from None


def wait_for_peer(sock: zmq.Socket, mon: zmq.Socket, timeout_s: float = HANDSHAKE_TIMEOUT_S,
                  stop: Callable[[], bool] | None = None) -> None:
    """Block until a peer has connected to the bound socket and completed the ZMTP handshake.

    ``mon`` is ``sock.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED)``, attached *before* the
    endpoint is announced (an event before the monitor exists is lost).

    Raises
    ------
    TimeoutError
        No peer within ``timeout_s``.
    """
    from zmq.utils.monitor import recv_monitor_message

    try:
        t_end = time.monotonic() + timeout_s
        while True:
            if mon.poll(100):
                recv_monitor_message(mon)
                break
            if time.monotonic() > t_end:
                raise TimeoutError(f"emulator: expected a controller to connect within {timeout_s} s, none did")
            if stop is not None and stop():
                raise InterruptedError("emulator: stopped while waiting for a controller")
    finally:
        sock.disable_monitor()
        mon.close(0)
    time.sleep(HANDSHAKE_SETTLE_S)


def add_emulator_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``beamctl emulator`` (also ``python -m hil.emulator``)."""
    p.add_argument("--bind", required=True, metavar="ENDPOINT",
                   help="ZeroMQ endpoint the emulator binds a PAIR socket on (ipc://..., tcp://127.0.0.1:PORT or :*)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--duration", type=float, metavar="S", help="seconds of plant time (default: the profile's; "
                                                               "constant: until stopped)")
    p.add_argument("--profile", metavar="SPEC", help="constant[:F0], ramp[:F0[:rate[:F_end]]], step or a CSV file "
                                                     "of t_s,F_x_N (default: constant 337 N)")
    p.add_argument("--plant-params", metavar="FILE.toml", help="plant parameters (default: hil/data/plant_default.toml)")
    p.add_argument("--record", metavar="FILE.h5", help="write the run to this HDF5 file")
    p.add_argument("--q-stop-mm", type=float, default=0.0, help="stop when |q| exceeds this (0: never)")
    p.add_argument("--sat-hold-s", type=float, default=0.0, help="stop after this long of continuous saturation (0: never)")
    p.add_argument("--timeout-s", type=float, default=10.0, help="lock-step: longest wait for one answer")
    p.add_argument("--max-frame-age", type=_max_frame_age_arg, default=MAX_ACTUATOR_FRAME_AGE_PERIODS, metavar="N",
                   help=f"real time: plant-side fail-safe, apply 0 V after N sample periods without an applied "
                        f"actuator frame, until one is applied again (default {MAX_ACTUATOR_FRAME_AGE_PERIODS}; "
                        f"1..{MAX_FRAME_AGE_LIMIT_PERIODS}; 0: off, with a warning; lock-step: not applicable)")
    p.add_argument("--seed", type=int, help="noise seed (overrides plant.seed)")
    p.add_argument("--attrs", default="{}", help=argparse.SUPPRESS)  # JSON attributes from `beamctl run`
    p.add_argument("--quiet", action="store_true", help="no progress lines on stdout (ready, failsafe events and done "
                                                        "still)")


def _emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def serve_and_record(emu: Emulator, sock: zmq.Socket, *, record: str | Path | None, attrs: dict[str, Any],
                     mode: str = "lockstep", duration_s: float | None = None, q_stop_mm: float = 0.0,
                     sat_hold_s: float = 0.0, timeout_s: float = 10.0,
                     progress: Callable[[dict], None] | None = None,
                     max_frame_age: int = MAX_ACTUATOR_FRAME_AGE_PERIODS,
                     events: Callable[[dict], None] | None = None) -> EmulatorResult | None:
    """Serve a connected controller and record the run; the recording is closed whatever happens.

    ``max_frame_age``, ``events``: the plant-side fail-safe (:meth:`Emulator.serve`). Returns None when
    interrupted before the loop finished (an exception propagated).
    """
    from hil.recording import RunRecorder

    max_frame_age = check_max_frame_age(max_frame_age)
    attrs = dict(attrs)
    attrs.update(emu.describe())
    attrs["emulator_mode"] = mode
    attrs["max_frame_age_periods"] = max_frame_age
    rec = RunRecorder(record, attrs) if record else None
    res = None
    try:
        res = emu.serve(sock, realtime=mode == "realtime", duration_s=duration_s, q_stop_mm=q_stop_mm,
                        sat_hold_s=sat_hold_s, timeout_s=timeout_s, recorder=rec, progress=progress,
                        max_frame_age=max_frame_age, events=events)
    finally:
        if rec is not None:
            rec.close(recording_results(res))
    return res


def recording_results(res: EmulatorResult | None) -> dict[str, Any]:
    """The result attributes a recording is closed with (``res`` None: the run was interrupted)."""
    results: dict[str, Any] = {"complete": res is not None and res.reason != "stopped",
                               "stop_reason": "interrupted" if res is None or res.reason == "stopped" else res.reason}
    if res is not None:
        results.update({"counters": res.counters, "wall_time_s": res.wall_s})
    return results


def warm_up(emu: Emulator) -> None:
    """Compile the kernel and the serving loop now (not on the first frame)."""
    from rt_core._native import timespec
    from rt_core.protocol import actuator_buffer, sensor_buffer

    emu.simulate(np.zeros((2, 2)))
    K.serve_loop(0, emu.pm, new_state(emu.pm, emu.initial_state()), profile_bundle(emu.profile),
                 K.RunLimits(n_max=0, q_stop_mm=0.0, sat_hold_samples=0, seed=0),
                 K.Timing(realtime=0, timeout_ns=1, period_ns=200_000, spin_ns=SPIN_NS, max_frame_age=0),
                 K.Frames(*sensor_buffer(), *actuator_buffer(), timespec()),
                 K.Rings(fbuf=np.zeros((1, K.N_FCOLS)), ibuf=np.zeros((1, K.N_ICOLS), np.int64),
                         ctl=np.zeros(K.N_CTL, np.int64)))


def emulator_main(args: argparse.Namespace) -> int:
    """Run the emulator process: bind, wait for a controller, serve, record; returns an exit status."""
    config = load_plant_config(args.plant_params).with_seed(args.seed)
    profile = parse_profile(args.profile)
    emu = Emulator(config, profile)
    stop_flag = {"stop": False}

    def on_signal(signum: int, frame: Any) -> None:
        stop_flag["stop"] = True
        emu.request_stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    if args.mode == "realtime" and args.max_frame_age == 0:
        print("beamctl emulator: warning: --max-frame-age 0 switches the plant-side fail-safe off: a controller "
              "that stops answering leaves its last u applied (docs/protocol.md requires the fail-safe of every "
              "plant)", file=sys.stderr, flush=True)
    ctx = zmq.Context()
    if args.mode == "realtime":
        from rt_core.rt_hygiene import set_context_thread_priority

        set_context_thread_priority(ctx, REALTIME_FIFO_PRIORITY)  # before any socket
    sock = ctx.socket(zmq.PAIR)
    sock.setsockopt(zmq.LINGER, 0)
    mon = None
    try:
        mon = sock.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED)
        try:
            sock.bind(args.bind)
        except zmq.ZMQError as exc:
            from hil.cli import CLIError

            raise CLIError(f"--bind {args.bind!r}: cannot bind ({exc.strerror}); expected an endpoint of this "
                           f"machine, e.g. ipc:///tmp/beamctl-plant, tcp://127.0.0.1:5555 or tcp://*:5555") from None
        endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        # after the bind, so that a bad endpoint is refused at once instead of after ~10 s of compiling; before
        # "ready", which is what the controller waits for: the first frame must not wait for numba
        warm_up(emu)
        _emit({"event": "ready", "endpoint": endpoint, "calibration": emu.calibration.to_dict(),
               "rk4_substeps": emu.model.substeps(), "max_frame_age_periods": args.max_frame_age})
        try:
            wait_for_peer(sock, mon, stop=lambda: stop_flag["stop"])
        except InterruptedError:
            _emit({"event": "done", "reason": "stopped", "rows": 0})
            return 130
        attrs = dict(json.loads(args.attrs))
        attrs["endpoint"] = endpoint
        res = serve_and_record(emu, sock, record=args.record, attrs=attrs, mode=args.mode, duration_s=args.duration,
                               q_stop_mm=args.q_stop_mm, sat_hold_s=args.sat_hold_s, timeout_s=args.timeout_s,
                               progress=None if args.quiet else _emit, max_frame_age=args.max_frame_age,
                               events=_emit)
        assert res is not None
        _emit({"event": "done", **res.to_dict()})
        return 130 if res.reason == "stopped" else 0
    finally:
        if mon is not None:  # an open monitor socket would keep ctx.term() waiting for ever
            mon.close(0)
        sock.close(0)
        ctx.term()


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.emulator ...``: the same as ``beamctl emulator ...``."""
    from hil.cli import CLIError
    from synthesis.params import ParameterError

    p = argparse.ArgumentParser(prog="beamctl emulator", description=__doc__.strip().splitlines()[0])
    add_emulator_arguments(p)
    args = p.parse_args(argv)
    try:
        return emulator_main(args)
    except (ParameterError, CLIError, ValueError) as exc:
        print(f"beamctl emulator: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
