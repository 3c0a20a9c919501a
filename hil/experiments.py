"""The paper's experiments (section 5) as HIL emulation runs: ramp and step, passive and active.

One run = the emulator (its own process for ipc/tcp, a thread of this process for inproc) serving
the controller of rt_core (:class:`rt_core.loop.ControllerLoop`, compiled loop) in this process.
Passive runs use the zero controller through the same loop (u = 0 V), so both configurations take
the same path. The emulator writes one HDF5 file per run (:mod:`hil.recording`); the summary is
computed from the files.

- ramp: 337 N at 20 N/s up to F_x,max; stops at |q| > 0.5 mm (q from strains, eq. 53), after
  ``SAT_HOLD_S`` of continuous actuator saturation, or at F_x,max. F_x,p (passive) and F_x,a
  (active) are the loads at the stop.
- step: the fitted step profile for 2.5 s, after ``hil.profiles.STEP_SETTLE_S`` of closed loop at
  1500 N (as in the paper, where the loop was closed long before the step); Table 2: the mean q_1,y
  before the step (``TABLE2_BEFORE_S``), the q_1,y of largest magnitude around the peak
  (``TABLE2_PEAK_S``) and the mean after 1.5 s (``TABLE2_AFTER_S``), times on the paper's axis (the
  recording's ``t_s`` minus the profile's ``t_origin_s``).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = ["RunSpec", "RunOutcome", "run_one", "run_experiment", "summarise", "passive_artifact",
           "default_controller_path", "PAPER", "EXPERIMENTS", "MODES", "TRANSPORTS", "ExperimentError"]

EXPERIMENTS = ("ramp", "step")
MODES = ("passive", "active")
TRANSPORTS = ("inproc", "ipc", "tcp", "cosim")

#: the paper's values (section 5, Table 2)
PAPER = {"F_x_p_N": 3325.0, "F_x_a_N": 3950.0, "ratio": 1.19, "buckling_direction_deg": 16.0,
         "table2": {"passive": [0.039, 0.134, 0.067], "active": [0.001, 0.027, 0.001]}}
#: ramp stop: maximum admissible deformation (paper 5.1), mm
Q_STOP_MM = 0.5
#: ramp stop: continuous actuator saturation for this long ends the active run (the paper stopped at
#: voltage saturation); 0.1 s is 500 samples and ~10 periods of the first mode near F_x,cr
SAT_HOLD_S = 0.1
#: Table 2 windows (s, on the paper's axis: the step at 0.27 s): before the step, around the peak, after settling
TABLE2_BEFORE_S = (0.1, 0.27)
TABLE2_PEAK_S = (0.27, 1.0)
TABLE2_AFTER_S = (1.5, 2.5)
#: loads of the linear closed-loop check reported beside each active run, N
LINEAR_CHECK_LOADS_N = (337.0, 1000.0, 1500.0, 2050.0, 2600.0, 3325.0, 3950.0)
#: real time: SCHED_FIFO priority of this process's libzmq I/O thread (the benchmarks' choice)
REALTIME_IO_FIFO_PRIORITY = 55
#: the emulator process's start-up builds ~1000 small matrix exponentials; multi-threaded BLAS on
#: these 27x27 products is 15-40x slower than one thread on a loaded 2-core machine (measured 0.23 s
#: against 3.5-10 s), and the emulator needs no BLAS threads afterwards
SINGLE_THREAD_BLAS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: the longest a run may take before it is abandoned (wall clock), s
RUN_TIMEOUT_S = 1800.0
#: bound on waiting for the emulator process to announce readiness (compiles first), s
READY_TIMEOUT_S = 180.0


class ExperimentError(RuntimeError):
    """A run could not be carried out (emulator failed to start, controller missing, ...)."""


def default_controller_path() -> Path:
    """The shipped controller artifact (may not exist yet)."""
    import rt_core

    return Path(rt_core.__file__).with_name("data") / "controller_default.npz"


def passive_artifact(u_limit_V: float = 10.0):
    """The zero controller (one state, every matrix 0): u = 0 V through the same loop as the active runs."""
    from rt_core.artifact import ControllerArtifact

    z = {k: np.zeros(s) for k, s in (("A", (1, 1)), ("B", (1, 2)), ("C", (2, 1)), ("D", (2, 2)))}
    mats = {}
    for k, v in z.items():
        for suffix in ("_e", "_g"):
            mats[k + suffix] = v
            mats[k + "d" + suffix] = v
    return ControllerArtifact(**mats, Ts=2e-4, F_x_min=337.0, F_x_max=5000.0, gamma=1.0,
                              meta={"u_limit_V": u_limit_V, "kind": "passive (zero controller)"})


@dataclass
class RunSpec:
    """One run: experiment, configuration, transport and the files it uses."""

    experiment: str
    mode: str
    out: Path
    transport: str = "ipc"
    realtime: bool = False
    controller: Path | None = None
    plant_params: Path | None = None
    seed: int | None = None
    duration_s: float | None = None  # None: the experiment's own
    F_end_N: float | None = None  # ramp end; None: F_x_max of the plant parameters
    u_limit_V: float | None = None  # controller output limit, V; None: the artifact's meta u_limit_V
    record: bool = True  # cosim only: False runs without an HDF5 file (campaign cases that need no recording)
    profile: str | None = None  # experiment "profile": a hil.profiles spec (constant:F0, a CSV path, ...)
    linear_check: bool = True  # active runs: the closed-loop spectral radius at LINEAR_CHECK_LOADS_N

    @property
    def name(self) -> str:
        return f"{self.experiment}_{self.mode}"

    @property
    def h5(self) -> Path:
        return self.out / f"{self.name}.h5"


@dataclass
class RunOutcome:
    """What one run produced: its file, how it ended, the loop's counters."""

    spec: RunSpec
    path: Path
    emulator: dict[str, Any]
    loop: dict[str, Any]
    wall_s: float
    metrics: dict[str, Any] = field(default_factory=dict)
    linear_check: list[dict] | None = None
    run_data: Any = None  #: the rows in memory (hil.recording.RunData) when the run was not recorded to a file

    @property
    def source(self):
        """What the metrics read: the rows in memory, else the recording's path."""
        return self.run_data if self.run_data is not None else self.path


def _beamctl_version() -> str:
    try:
        from importlib.metadata import version

        return version("beamctl")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        return "unknown"


def _profile_spec(spec: RunSpec, F_x_max: float) -> str:
    if spec.experiment == "profile":
        return str(spec.profile)
    if spec.experiment == "ramp":
        return f"ramp:337:20:{spec.F_end_N if spec.F_end_N is not None else F_x_max}"
    return "step"


def check_controller(path: Path | None) -> None:
    """Load and check the active runs' controller (default: the shipped one) as a run would.

    Raises
    ------
    hil.cli.CLIError
        Missing, unreadable or invalid artifact, or not 2 inputs and 2 outputs: one line, exit 2.
    """
    _controller(RunSpec(experiment="step", mode="active", out=Path("."), controller=path))


def _controller(spec: RunSpec):
    from rt_core.artifact import ArtifactError, ControllerArtifact
    from rt_core.controller import Controller

    if spec.mode == "passive":
        art = passive_artifact()
        return Controller(art, u_limit_V=spec.u_limit_V), {"controller": "passive (zero controller)",
                                                           "artifact_sha256": "none"}
    path = spec.controller or default_controller_path()
    if not Path(path).is_file():
        from hil.cli import CLIError

        raise CLIError(f"controller artifact {str(path)!r} does not exist: expected the shipped controller "
                       f"(rt_core/data/controller_default.npz, written by the synthesis) or --controller FILE.npz")
    try:
        art = ControllerArtifact.load(path)
    except (ArtifactError, OSError) as exc:
        from hil.cli import CLIError

        raise CLIError(f"cannot use controller {str(path)!r}: {exc}") from None
    if (art.n_y, art.n_u) != (2, 2):
        from hil.cli import CLIError

        raise CLIError(f"controller {str(path)!r}: expected 2 inputs and 2 outputs, got n_y={art.n_y}, n_u={art.n_u}")
    ctrl = Controller(art, u_limit_V=spec.u_limit_V)  # make_limits validates an explicit limit
    return ctrl, {"controller": str(path), "artifact_sha256": art.sha256, "u_limit_V": ctrl.u_limit_V,
                  "sched_lowpass_hz": ctrl.sched_lowpass_hz}


def run_one(spec: RunSpec, progress: Callable[[dict], None] | None = None, config=None) -> RunOutcome:
    """Carry out one run; the recording is at ``spec.h5``.

    ``config``: a :class:`hil.truth.PlantConfig` to use instead of ``spec.plant_params`` (cosim only:
    the other transports hand the emulator process a file).

    Raises
    ------
    hil.cli.CLIError
        Missing controller artifact.
    ExperimentError
        The emulator did not start or failed.
    KeyboardInterrupt
        After forwarding SIGINT to the emulator and waiting for it to close its file.
    """
    import zmq

    from hil.truth import load_plant_config
    from rt_core.loop import ControllerLoop, LoopConfig
    from rt_core.status import WaitStrategy

    known = EXPERIMENTS + (("profile",) if spec.profile is not None else ())
    if spec.experiment not in known or spec.mode not in MODES or spec.transport not in TRANSPORTS:
        raise ValueError(f"run: expected experiment in {EXPERIMENTS} (or 'profile' with a profile spec), mode in "
                         f"{MODES}, transport in {TRANSPORTS}; got {spec.experiment!r}, {spec.mode!r}, "
                         f"{spec.transport!r}")
    if config is not None and spec.transport != "cosim":
        raise ValueError("run: a PlantConfig object is for --transport cosim; the emulator process takes a file")
    config = load_plant_config(spec.plant_params) if config is None else config
    ctrl, ctrl_attrs = _controller(spec)
    spec.out.mkdir(parents=True, exist_ok=True)
    profile = _profile_spec(spec, config.model.F_x_max)
    ramp = spec.experiment == "ramp"
    q_stop = Q_STOP_MM if spec.experiment != "step" else 0.0  # the rig's admissible deformation
    sat_hold = SAT_HOLD_S if ramp else 0.0
    mode = "realtime" if spec.realtime else "lockstep"
    attrs = {"experiment": spec.experiment, "configuration": spec.mode, "transport": spec.transport,
             "beamctl_version": _beamctl_version(), "created_utc": datetime.now(timezone.utc).isoformat(),
             "q_stop_mm": q_stop, "sat_hold_s": sat_hold, **ctrl_attrs}
    if spec.transport == "cosim":
        if spec.realtime:
            raise ValueError("run: --transport cosim is a simulation (as fast as it goes); --realtime needs "
                             "inproc, ipc or tcp")
        return _run_cosim(spec, config, ctrl, profile, attrs, q_stop, sat_hold, progress)
    cfg = LoopConfig(impl="compiled", wait=WaitStrategy.BLOCK, lock_memory=False,
                     fifo_priority=50 if spec.realtime else None, recv_timeout_ms=20)
    ctx = zmq.Context()
    if spec.realtime:
        from rt_core.rt_hygiene import set_context_thread_priority

        set_context_thread_priority(ctx, REALTIME_IO_FIFO_PRIORITY)  # before any socket
    csock = ctx.socket(zmq.PAIR)
    csock.setsockopt(zmq.LINGER, 0)
    loop = ControllerLoop(ctrl, csock, config=cfg)
    t0 = time.monotonic()
    emu_info: dict[str, Any] = {}
    proc = None
    thread = None
    tmpdir = None
    try:
        if spec.transport == "inproc":
            thread, endpoint, emu_result = _start_inproc(ctx, spec, config, profile, attrs, mode, q_stop, sat_hold,
                                                          progress)
            loop.prepare()
        else:
            if spec.transport == "ipc":
                tmpdir = tempfile.mkdtemp(prefix="beamctl-")
                bind = f"ipc://{tmpdir}/emu"
            else:
                bind = "tcp://127.0.0.1:*"
            cmd = [sys.executable, "-m", "hil.emulator", "--bind", bind, "--mode", mode, "--profile", profile,
                   "--record", str(spec.h5), "--q-stop-mm", str(q_stop), "--sat-hold-s", str(sat_hold),
                   "--attrs", json.dumps(attrs)]
            if spec.plant_params is not None:
                cmd += ["--plant-params", str(spec.plant_params)]
            if spec.seed is not None:
                cmd += ["--seed", str(spec.seed)]
            if spec.duration_s is not None:
                cmd += ["--duration", str(spec.duration_s)]
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    start_new_session=True,  # SIGINT reaches it through us, once
                                    env={**os.environ, **SINGLE_THREAD_BLAS})
            loop.prepare()  # compiles while the emulator compiles
            ready = _read_event(proc, "ready", READY_TIMEOUT_S)
            endpoint = ready["endpoint"]
        csock.connect(endpoint)
        loop.start()
        if proc is not None:
            emu_info = _follow(proc, progress)
        else:
            thread.join(RUN_TIMEOUT_S)
            emu_info = emu_result.get("result") or {}
            if "error" in emu_result:
                raise ExperimentError(f"emulator failed: {emu_result['error']!r}")
    except KeyboardInterrupt:
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
        if thread is not None:
            emu_result["emu"].request_stop()
            thread.join(30)
        raise
    finally:
        loop.stop()
        loop.join(5.0)
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
        csock.close(0)
        ctx.term()
        if tmpdir is not None:
            for f in Path(tmpdir).iterdir():
                f.unlink()
            os.rmdir(tmpdir)
    outcome = RunOutcome(spec=spec, path=spec.h5, emulator=emu_info, loop=loop.stats.snapshot(),
                         wall_s=time.monotonic() - t0)
    if spec.mode == "active" and spec.linear_check:
        outcome.linear_check = linear_check(spec, config)
    return outcome


#: margin of the co-simulation's exact-discretisation table around the profile's loads, N (the true load,
#: not the noisy reading, selects the table entry)
TABLE_MARGIN_N = 100.0


def _table_range(profile, duration_s: float | None) -> tuple[float, float]:
    """The loads the profile visits (sampled every 1 ms over the run) with a margin: what the table needs."""
    dur = profile.duration_s if duration_s is None else duration_s
    if not math.isfinite(dur):
        dur = 1.0
    F = profile.evaluate(np.linspace(0.0, dur, max(2, int(dur * 1000) + 1)))
    return max(0.0, float(F.min()) - TABLE_MARGIN_N), float(F.max()) + TABLE_MARGIN_N


def _run_cosim(spec: RunSpec, config, ctrl, profile: str, attrs: dict, q_stop: float, sat_hold: float,
               progress) -> RunOutcome:
    """One run as an in-process co-simulation (hil.cosim), recorded in the same HDF5 layout."""
    from hil.cosim import cosimulate
    from hil.emulator import Emulator, recording_results
    from hil.profiles import parse_profile
    from hil.recording import MemoryRecorder, RunRecorder

    config = config.with_seed(spec.seed)
    t0 = time.monotonic()
    prof = parse_profile(profile, F_end_N=config.model.F_x_max)
    emu = Emulator(config, prof, F_table_N=_table_range(prof, spec.duration_s))
    attrs = {**attrs, **emu.describe(), "emulator_mode": "cosim", "endpoint": "none (in-process co-simulation)"}
    rec = RunRecorder(spec.h5, attrs) if spec.record else MemoryRecorder(attrs)
    res = None
    try:
        res = cosimulate(emu, ctrl, duration_s=spec.duration_s, q_stop_mm=q_stop, sat_hold_s=sat_hold, recorder=rec,
                         progress=progress)
    finally:
        rec.close(recording_results(res))
    loop = {"cycles": res.rows, "misses": 0, "dropped": 0, "malformed": 0, "saturated": None, "fx_clamped": None,
            "lat_p50_us": None, "lat_p99_us": None, "comp_p50_us": None}
    outcome = RunOutcome(spec=spec, path=spec.h5, emulator=res.to_dict(), loop=loop, wall_s=time.monotonic() - t0,
                         run_data=None if spec.record else rec.run_data())
    if spec.mode == "active" and spec.linear_check:
        outcome.linear_check = linear_check(spec, config)
    return outcome


def linear_check(spec: RunSpec, config) -> list[dict]:
    """Closed-loop spectral radius of truth plant and controller at frozen loads (see hil._linear), each
    with ``in_design_range``: the load lies in the controller's [F_x_min, F_x_max]."""
    from hil._linear import closed_loop_radius
    from hil.truth import build_truth_model
    from rt_core.artifact import ControllerArtifact

    art = ControllerArtifact.load(spec.controller or default_controller_path())
    out = closed_loop_radius(build_truth_model(config), art, list(LINEAR_CHECK_LOADS_N))
    for r in out:  # beyond its range the runtime clamps F_x: the controller of the range's end runs there
        r["in_design_range"] = bool(art.F_x_min <= r["F_x_N"] <= art.F_x_max)
    return out


def _start_inproc(ctx, spec: RunSpec, config, profile: str, attrs: dict, mode: str, q_stop: float,
                  sat_hold: float, progress):
    """The emulator in a thread of this process on an inproc endpoint (same ZeroMQ context)."""
    import zmq

    from hil.emulator import HANDSHAKE_SETTLE_S, Emulator, serve_and_record, warm_up
    from hil.profiles import parse_profile

    config = config.with_seed(spec.seed)
    emu = Emulator(config, parse_profile(profile))
    warm_up(emu)
    endpoint = f"inproc://beamctl-emulator-{uuid.uuid4().hex}"
    esock = ctx.socket(zmq.PAIR)
    esock.setsockopt(zmq.LINGER, 0)
    esock.bind(endpoint)
    box: dict[str, Any] = {"emu": emu}

    def body() -> None:
        try:
            time.sleep(HANDSHAKE_SETTLE_S)  # inproc connects synchronously; let the loop start first
            res = serve_and_record(emu, esock, record=spec.h5, attrs={**attrs, "endpoint": endpoint}, mode=mode,
                                   duration_s=spec.duration_s, q_stop_mm=q_stop, sat_hold_s=sat_hold,
                                   progress=progress)
            box["result"] = res.to_dict() if res is not None else None
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            box["error"] = exc
        finally:
            esock.close(0)

    th = threading.Thread(target=body, name="hil-emulator-writer", daemon=True)
    th.start()
    return th, endpoint, box


def _read_event(proc: subprocess.Popen, event: str, timeout_s: float) -> dict:
    t_end = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while time.monotonic() < t_end:
        line = proc.stdout.readline()
        if not line:
            err = proc.stderr.read() if proc.stderr else ""
            raise ExperimentError(f"emulator exited (status {proc.wait()}) before {event!r}: {err.strip()[-2000:]}")
        try:
            msg = json.loads(line)
        except ValueError:
            continue
        if msg.get("event") == event:
            return msg
    raise ExperimentError(f"emulator: expected {event!r} within {timeout_s} s, got nothing")


def _follow(proc: subprocess.Popen, progress) -> dict:
    assert proc.stdout is not None
    done: dict = {}
    for line in proc.stdout:
        try:
            msg = json.loads(line)
        except ValueError:
            continue
        if msg.get("event") == "progress" and progress is not None:
            progress(msg)
        elif msg.get("event") == "done":
            done = msg
    rc = proc.wait()
    if not done:
        err = proc.stderr.read() if proc.stderr else ""
        raise ExperimentError(f"emulator exited with status {rc} without finishing: {err.strip()[-2000:]}")
    return done


# ----------------------------------------------------------------------------------------------- summary

def t_origin_s(run) -> float:
    """Where the paper's t = 0 lies on a recording's time axis (s): the profile's settle (0 before it existed)."""
    prof = run.attrs.get("profile")
    if isinstance(prof, str):
        prof = json.loads(prof)
    return float((prof or {}).get("t_origin_s", 0.0) or 0.0)


def _window(run, lo: float, hi: float) -> np.ndarray:
    t = run["t_s"] - t_origin_s(run)
    return (t >= lo) & (t <= hi)


def _run(source):
    from hil.recording import RunData, read_run

    return source if isinstance(source, RunData) else read_run(source)


def ramp_metrics(source) -> dict[str, Any]:
    """Load at the stop of a ramp run, why it stopped, and the deflection direction there.

    ``source``: a recording's path or a :class:`hil.recording.RunData`.
    """
    run = _run(source)
    n = run.n_rows
    if n == 0:
        return {"F_x_stop_N": None, "stop_reason": run.attrs.get("stop_reason", "unknown")}
    q = run["q_mm"].astype(float)
    last = n - 1
    qn = np.hypot(q[:, 0], q[:, 1])
    # direction of the deformation at its largest (averaged over the last 0.1 s against noise)
    sl = slice(max(0, last - 500), n)
    qy, qz = float(np.mean(q[sl, 0])), float(np.mean(q[sl, 1]))
    return {"F_x_stop_N": float(run["F_x_N"][last]), "stop_reason": run.attrs.get("stop_reason", "interrupted"),
            "q_stop_mm": float(qn[last]), "direction_deg": math.degrees(math.atan2(qz, qy)),
            "max_abs_u_V": float(np.max(np.abs(run["u_V"]))), "rows": n,
            "saturated_fraction": float(np.mean(run["flags"] & 3 != 0))}


def _schedule_rate(run) -> dict[str, Any]:
    """Peak |dF/dt| (N/s) of the measured load and of the scheduling signal the controller used.

    The scheduling signal is recomputed from the recorded ``F_x_meas_N`` with the run's filter corner
    (attribute ``sched_lowpass_hz``; the kernel's filter, ``rt_core.kernel.schedule_filter_reference``).
    """
    from rt_core.kernel import schedule_alpha, schedule_filter_reference

    if "F_x_meas_N" not in run.data or run.n_rows < 2 or "sched_lowpass_hz" not in run.attrs:
        return {}
    Fm = run["F_x_meas_N"].astype(float)
    Ts = float(np.median(np.diff(run["t_s"][:100])))
    Fs = schedule_filter_reference(Fm, schedule_alpha(float(run.attrs["sched_lowpass_hz"]), Ts))
    return {"F_x_meas_rate_peak_N_per_s": float(np.nanmax(np.abs(np.diff(Fm))) / Ts),
            "sched_rate_peak_N_per_s": float(np.nanmax(np.abs(np.diff(Fs))) / Ts),
            "sched_lowpass_hz": float(run.attrs["sched_lowpass_hz"])}


def step_metrics(source) -> dict[str, Any]:
    """Table 2 values of a step run: [before, peak, after] of q_1,y in mm (``source`` as :func:`ramp_metrics`)."""
    run = _run(source)
    qy = run["q_mm"][:, 0].astype(float)
    b = _window(run, *TABLE2_BEFORE_S)
    pk = _window(run, *TABLE2_PEAK_S)
    a = _window(run, *TABLE2_AFTER_S)
    if not (b.any() and pk.any() and a.any()):
        return {"table2": None, "rows": run.n_rows}
    i = int(np.argmax(np.abs(np.where(pk, qy, 0.0))))
    F = np.where(_window(run, 0.0, np.inf), run["F_x_N"], -np.inf)  # from the paper's t = 0 on
    t0 = t_origin_s(run)
    return {**_schedule_rate(run),
            "table2": [float(np.mean(qy[b])), float(qy[i]), float(np.mean(qy[a]))],
            "t_peak_s": float(run["t_s"][i] - t0), "F_x_peak_N": float(np.max(F)),
            "t_F_x_peak_s": float(run["t_s"][int(np.argmax(F))] - t0), "t_origin_s": t0,
            "after_abs_max_mm": float(np.max(np.abs(qy[a]))), "rows": run.n_rows}


def summarise(outcomes: list[RunOutcome]) -> dict[str, Any]:
    """The summary of a set of runs with the paper's values beside each (see docs/hil.md)."""
    s: dict[str, Any] = {"paper": PAPER, "runs": {}}
    by = {(o.spec.experiment, o.spec.mode): o for o in outcomes}
    for o in outcomes:
        o.metrics = ramp_metrics(o.source) if o.spec.experiment == "ramp" else step_metrics(o.source)
        s["runs"][o.spec.name] = {"file": str(o.path), "wall_s": o.wall_s, "emulator": o.emulator,
                                  "loop": {k: o.loop.get(k) for k in ("cycles", "misses", "dropped", "malformed",
                                                                     "saturated", "fx_clamped", "lat_p50_us",
                                                                     "lat_p99_us", "comp_p50_us")},
                                  **o.metrics}
        if o.linear_check is not None:
            s["runs"][o.spec.name]["linear_closed_loop"] = o.linear_check
    if any(e == "ramp" for e, _ in by):
        p, a = by.get(("ramp", "passive")), by.get(("ramp", "active"))
        Fp = p.metrics["F_x_stop_N"] if p else None
        Fa = a.metrics["F_x_stop_N"] if a else None
        s["F_x_p_N"] = Fp
        s["F_x_a_N"] = Fa
        s["ratio"] = Fa / Fp if Fp and Fa else None
        s["F_x_p_stop_reason"] = p.metrics["stop_reason"] if p else None
        s["F_x_a_stop_reason"] = a.metrics["stop_reason"] if a else None
        s["buckling_direction_deg"] = p.metrics.get("direction_deg") if p else None
    if any(e == "step" for e, _ in by):
        s["table2"] = {m: (by[("step", m)].metrics["table2"] if ("step", m) in by else None) for m in MODES}
        tp, ta = s["table2"]["passive"], s["table2"]["active"]
        s["table2"]["peak_ratio_active_over_passive"] = abs(ta[1] / tp[1]) if tp and ta and tp[1] else None
        s["table2"]["paper_peak_ratio"] = PAPER["table2"]["active"][1] / PAPER["table2"]["passive"][1]
    return s


def run_experiment(experiment: str, modes: list[str], out: Path, *, transport: str = "ipc", realtime: bool = False,
                   controller: Path | None = None, plant_params: Path | None = None, seed: int | None = None,
                   duration_s: float | None = None, progress_factory: Callable[[RunSpec], Callable] | None = None
                   ) -> list[RunOutcome]:
    """Run one experiment in the given configurations, one after the other.

    A controller that cannot be used is refused before the first run (``hil.cli.CLIError``), not
    after the passive one.
    """
    if "active" in modes:
        check_controller(controller)
    outs = []
    for mode in modes:
        spec = RunSpec(experiment=experiment, mode=mode, out=out, transport=transport, realtime=realtime,
                       controller=controller, plant_params=plant_params, seed=seed, duration_s=duration_s)
        cb = progress_factory(spec) if progress_factory else None
        outs.append(run_one(spec, cb))
    return outs
