"""Latency benchmarks of the runtime (``beamctl bench``).

Three parts, each running the candidate beside its baseline in the same process:

1. **step**: the compiled step (timed inside compiled code) against a numpy
   per-sample step and against scipy.signal.dlsim / control.forced_response
   one sample at a time, same artifact; plus an allocation check.
2. **roundtrip**: sensor -> actuator -> sensor over inproc, ipc and tcp, the
   plant in another process (inproc: another thread), for both loops and
   every wait strategy.
3. **paced**: a pacer sends sensor frames at 1/Ts (5 kHz) on absolute deadlines
   (clock_nanosleep TIMER_ABSTIME, then a short spin) and times each actuator
   frame; a short survey of every transport and wait strategy, then the long
   run (60 s; 5 s with --quick) on the best one, a histogram PNG.
4. **cosim**: the in-process co-simulation of the active ramp against the same
   ramp in ZeroMQ lock-step over ipc (:mod:`benchmarks.cosim_bench`).

Results go to a JSON file (``--json``), documented in docs/benchmarks.md.
Importing this module is cheap; the heavy imports happen in :func:`run`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any, Callable

__all__ = ["add_arguments", "run", "MODES", "DEFAULT_JSON"]

DEFAULT_JSON = "bench_latency.json"
TRANSPORTS = ("inproc", "ipc", "tcp")
WAITS = ("block", "spin", "spin_then_block")
LOOPS = ("compiled", "python")

#: sample counts and durations per mode
MODES: dict[str, dict[str, float]] = {
    "full": {"step_n": 200_000, "numpy_n": 20_000, "lib_n": 300, "ping_n": 20_000, "paced_s": 60.0, "survey_s": 5.0},
    "quick": {"step_n": 50_000, "numpy_n": 5_000, "lib_n": 100, "ping_n": 3_000, "paced_s": 5.0, "survey_s": 1.0},
    "smoke": {"step_n": 5_000, "numpy_n": 300, "lib_n": 10, "ping_n": 200, "paced_s": 0.4, "survey_s": 0.15},
}
#: the spin of the pacer before each absolute deadline, us (covers the wake-up latency of clock_nanosleep)
PACER_SPIN_US = 30.0
#: SCHED_FIFO priority requested for libzmq's I/O threads (benchmark and plant processes)
ZMQ_IO_FIFO_PRIORITY = 55
#: how long to wait for a plant process to import and compile, s
PLANT_START_TIMEOUT_S = 90.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options to ``parser`` (used by ``beamctl bench``)."""
    parser.add_argument("--quick", action="store_true", help="fewer samples, 5 s paced run")
    parser.add_argument("--smoke", action="store_true", help=argparse.SUPPRESS)  # tests: seconds, not minutes
    parser.add_argument("--json", metavar="PATH", default=DEFAULT_JSON, help=f"result file (default {DEFAULT_JSON})")
    parser.add_argument("--png", metavar="PATH", default=None,
                        help="paced-run histogram (default: beside the JSON, <stem>_paced.png)")
    parser.add_argument("--enforce", action="store_true",
                        help="exit 1 when the paced miss rate or p99.9 latency or the allocation check fails")
    parser.add_argument("--budget-us", type=float, default=200.0, help="deadline budget, us (default 200 = 1/5 kHz)")
    parser.add_argument("--max-miss-rate", type=float, default=1e-3, help="--enforce threshold (default 1e-3)")
    parser.add_argument("--controller", metavar="PATH", default=None,
                        help="artifact to benchmark (default rt_core/data/controller_default.npz if present, "
                             "else a random stable 44-state artifact)")
    parser.add_argument("--transports", default=",".join(TRANSPORTS), help="comma list of inproc, ipc, tcp")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--no-cosim", action="store_true",
                        help="skip the co-simulation section (cosim.realtime_factor against the lock-step ipc run)")


# -- helpers ----------------------------------------------------------------------------------

def _pct(values_ns, scale: float = 1e-3) -> dict[str, float | int]:
    import numpy as np

    v = np.asarray(values_ns, dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "p50_us": math.nan, "p99_us": math.nan, "p999_us": math.nan, "max_us": math.nan, "mean_us": math.nan}
    p50, p99, p999 = np.percentile(v, [50, 99, 99.9])
    return {"n": int(v.size), "p50_us": p50 * scale, "p99_us": p99 * scale, "p999_us": p999 * scale,
            "max_us": float(v.max()) * scale, "mean_us": float(v.mean()) * scale}


def _load_controller(path: str | None):
    from rt_core.artifact import random_artifact
    from rt_core.controller import Controller

    if path is None:
        default = pathlib.Path(__file__).resolve().parent.parent / "rt_core" / "data" / "controller_default.npz"
        if default.exists():
            path = str(default)
    if path is not None:
        ctrl = Controller.from_artifact(path)
        return ctrl, {"path": str(path), "sha256": ctrl.artifact.sha256}
    art = random_artifact(44, seed=0, u_limit_V=10.0)
    return Controller(art), {"path": None, "source": "rt_core.artifact.random_artifact(44, seed=0)"}


class _Progress:
    """rich progress when available and wanted; otherwise silent."""

    def __init__(self, enabled: bool) -> None:
        self.p = None
        if enabled:
            try:
                from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

                self.p = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                                  TimeElapsedColumn(), transient=False)
            except ImportError:
                self.p = None

    def __enter__(self) -> "_Progress":
        if self.p is not None:
            self.p.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.p is not None:
            self.p.__exit__(*exc)

    def task(self, desc: str, total: float) -> Any:
        return self.p.add_task(desc, total=total) if self.p is not None else None

    def update(self, task: Any, **kw: Any) -> None:
        if self.p is not None and task is not None:
            self.p.update(task, **kw)

    def log(self, msg: str) -> None:
        if self.p is not None:
            self.p.console.print(msg)


# -- part 1: step compute ------------------------------------------------------------------------

def bench_step(ctrl, n_compiled: int, n_numpy: int, n_lib: int) -> dict[str, Any]:
    """Time the compiled step against the numpy, scipy and python-control baselines (same artifact, same inputs)."""
    import numpy as np
    from numba.core.runtime import _nrt_python, rtsys

    from benchmarks._stepbench import NumpyStep, clock_overhead, control_step, scipy_step, time_compiled_steps
    from rt_core._native import timespec
    from rt_core.kernel import step_kernel

    art = ctrl.artifact
    n, nu = art.n_states, art.n_u
    rng = np.random.default_rng(0)
    N = int(n_compiled)
    Y = np.ascontiguousarray(0.05 * rng.standard_normal((N, art.n_y)))
    F = rng.uniform(art.F_x_min, art.F_x_max, N)
    U = np.zeros((N, nu))
    mats, lims, _, work = ctrl.kernel_args
    ts = timespec()
    dt = np.zeros(N, np.int64)

    # warm-up (compile / load cache), then measure
    x = np.zeros(n)
    time_compiled_steps(mats, lims, x, Y[:10], F[:10], U[:10], work, dt[:10], ts)
    clock = np.zeros(10_000, np.int64)
    clock_overhead(clock, ts)
    x[:] = 0.0
    time_compiled_steps(mats, lims, x, Y, F, U, work, dt, ts)
    U_compiled = U.copy()  # outputs from the zero state, compared with the numpy baseline below
    out: dict[str, Any] = {"order": n, "n_y": art.n_y, "n_u": nu}
    out["compiled"] = _pct(dt)
    out["compiled"]["clock_overhead_p50_ns"] = float(np.median(clock))

    # allocation check: NRT allocations of a compiled call are the boxing of its arguments, so they must
    # not depend on how many steps the call makes.
    _nrt_python.memsys_enable_stats()
    short, long_ = 10, N
    a0 = rtsys.get_allocation_stats()
    time_compiled_steps(mats, lims, x, Y[:short], F[:short], U[:short], work, dt[:short], ts)
    a1 = rtsys.get_allocation_stats()
    time_compiled_steps(mats, lims, x, Y[:long_], F[:long_], U[:long_], work, dt[:long_], ts)
    a2 = rtsys.get_allocation_stats()
    per_call_short = a1.alloc - a0.alloc
    per_call_long = a2.alloc - a1.alloc
    out["allocation"] = {
        "method": "numba NRT allocation counter around one compiled call of 10 steps and one of N steps",
        "alloc_call_10_steps": int(per_call_short),
        "alloc_call_N_steps": int(per_call_long),
        "N": int(long_),
        "allocations_per_step": (per_call_long - per_call_short) / (long_ - short),
        "leaked": int((a2.alloc - a2.free) - (a0.alloc - a0.free)),
    }

    # numpy per-sample baseline, and an agreement check with the compiled outputs on the same inputs
    step_np = NumpyStep(art, ctrl.u_limit_V)
    M = min(int(n_numpy), N)
    xn = np.zeros(n)
    t_np = np.zeros(M, np.int64)
    u_np = np.zeros((M, nu))
    pc = time.perf_counter_ns
    for k in range(M):
        t0 = pc()
        xn, u = step_np(xn, Y[k], F[k])
        t_np[k] = pc() - t0
        u_np[k] = u
    out["numpy"] = _pct(t_np)
    scale = max(float(np.max(np.abs(u_np))), 1e-300)
    out["agreement_max_abs_diff_over_max_abs_u"] = float(np.max(np.abs(u_np - U_compiled[:M])) / scale)

    # the compiled step called from Python through the embedding API (dispatch included)
    xr = ctrl.state_array
    xr[:] = 0.0
    t_py = np.zeros(M, np.int64)
    ub = np.zeros(nu)
    for k in range(M):
        t0 = pc()
        step_kernel(mats, lims, xr, Y[k], F[k], ub, work)
        t_py[k] = pc() - t0
    ctrl.reset()
    out["compiled_called_from_python"] = _pct(t_py)

    for name, fn in (("scipy_dlsim", scipy_step), ("python_control", control_step)):
        L = min(int(n_lib), N)
        xs = np.zeros(n)
        t_l = np.zeros(L, np.int64)
        try:
            fn(art, xs, Y[0], F[0])  # first call imports
            for k in range(L):
                t0 = pc()
                xs, _ = fn(art, xs, Y[k], F[k])
                t_l[k] = pc() - t0
            out[name] = _pct(t_l)
        except Exception as exc:  # a baseline failing must not hide the candidate's figures
            out[name] = {"error": f"{type(exc).__name__}: {exc}"}
    c50 = out["compiled"]["p50_us"]
    out["ratio_numpy_over_compiled"] = out["numpy"]["p50_us"] / c50
    for name in ("scipy_dlsim", "python_control"):
        if "p50_us" in out[name]:
            out[f"ratio_{name}_over_compiled"] = out[name]["p50_us"] / c50
    return out


# -- plants ----------------------------------------------------------------------------------------

class _RemotePlant:
    """The plant in another process, driven over a PAIR control socket."""

    def __init__(self, ctx, sensor_ep: str, actuator_ep: str, tmpdir: str, tag: str) -> None:
        import zmq

        self.zmq = zmq
        self.cmd = ctx.socket(zmq.PAIR)
        self.cmd.setsockopt(zmq.LINGER, 0)
        ep = f"ipc://{tmpdir}/{tag}-ctl"
        self.cmd.bind(ep)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "benchmarks._plant", "--ctl", ep, "--sensor", sensor_ep, "--actuator", actuator_ep],
            stdin=subprocess.DEVNULL,
        )
        self.ready = False

    def wait_ready(self, timeout_s: float) -> None:
        if self.ready:
            return
        self.cmd.setsockopt(self.zmq.RCVTIMEO, int(timeout_s * 1e3))
        try:
            self.cmd.recv_json()
        except self.zmq.Again:
            raise TimeoutError(f"plant process: expected 'ready' within {timeout_s} s, got nothing "
                               f"(exit code {self.proc.poll()})") from None
        self.ready = True

    def _call(self, req: dict, timeout_s: float) -> list[bytes]:
        self.cmd.setsockopt(self.zmq.RCVTIMEO, int(timeout_s * 1e3))
        self.cmd.send_json(req)
        try:
            return self.cmd.recv_multipart()
        except self.zmq.Again:
            raise TimeoutError(f"plant process: expected an answer to {req['cmd']} within {timeout_s} s") from None

    def ping(self, n: int, wait: int):
        import numpy as np

        parts = self._call({"cmd": "ping", "n": n, "wait": wait}, timeout_s=30.0 + n * 0.25)
        return np.frombuffer(parts[1], np.int64), json.loads(parts[0])

    def paced(self, n: int, rate_hz: float, spin_us: float):
        import numpy as np

        parts = self._call({"cmd": "paced", "n": n, "rate_hz": rate_hz, "spin_us": spin_us}, timeout_s=30.0 + n / rate_hz)
        return np.frombuffer(parts[1], np.int64), np.frombuffer(parts[2], np.int64), json.loads(parts[0])

    def close(self) -> None:
        try:
            if self.proc.poll() is None and self.ready:
                self._call({"cmd": "quit"}, timeout_s=5.0)
        except (TimeoutError, self.zmq.ZMQError):
            pass
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5.0)
        self.cmd.close(0)


class _LocalPlant:
    """The plant in this process (inproc), same calls as :class:`_RemotePlant`."""

    def __init__(self, ctx, sensor_ep: str, actuator_ep: str) -> None:
        from benchmarks._plant import PlantSide

        self.side = PlantSide(ctx, sensor_ep, actuator_ep)
        self.side.warm_up()

    def wait_ready(self, timeout_s: float) -> None:
        pass

    def ping(self, n: int, wait: int):
        return self.side.ping(n, wait)

    def paced(self, n: int, rate_hz: float, spin_us: float):
        from benchmarks._plant import restore_normal_scheduling

        try:
            return self.side.paced(n, rate_hz, spin_us)
        finally:
            restore_normal_scheduling()

    def close(self) -> None:
        self.side.close()


class _Rig:
    """Controller-side sockets (PULL sensor, PUSH actuator, both bound) and the plant for one transport."""

    def __init__(self, ctx, transport: str, tmpdir: str) -> None:
        import zmq

        self.transport = transport
        self.rx = ctx.socket(zmq.PULL)
        self.tx = ctx.socket(zmq.PUSH)
        for s in (self.rx, self.tx):
            s.setsockopt(zmq.LINGER, 0)
        if transport == "tcp":
            ps = self.rx.bind_to_random_port("tcp://127.0.0.1")
            pa = self.tx.bind_to_random_port("tcp://127.0.0.1")
            sensor_ep, actuator_ep = f"tcp://127.0.0.1:{ps}", f"tcp://127.0.0.1:{pa}"
            for s in (self.rx, self.tx):
                s.setsockopt(zmq.TCP_KEEPALIVE, 0)
        elif transport == "ipc":
            sensor_ep, actuator_ep = f"ipc://{tmpdir}/sensor", f"ipc://{tmpdir}/actuator"
            self.rx.bind(sensor_ep)
            self.tx.bind(actuator_ep)
        elif transport == "inproc":
            sensor_ep, actuator_ep = f"inproc://bench-sensor-{id(self)}", f"inproc://bench-actuator-{id(self)}"
            self.rx.bind(sensor_ep)
            self.tx.bind(actuator_ep)
        else:
            raise ValueError(f"transport: expected one of {TRANSPORTS}, got {transport!r}")
        if transport == "inproc":
            self.plant: Any = _LocalPlant(ctx, sensor_ep, actuator_ep)
        else:
            self.plant = _RemotePlant(ctx, sensor_ep, actuator_ep, tmpdir, transport)

    def close(self) -> None:
        self.plant.close()
        self.rx.close(0)
        self.tx.close(0)


def _with_loop(ctrl, rig: _Rig, impl: str, wait: str, budget_us: float, fn: Callable[[], Any],
               on_tick: Callable[[Any], None] | None = None):
    """Serve ``rig`` with a fresh loop while ``fn`` drives the plant; returns (fn's result, loop snapshot, loop)."""
    from rt_core.loop import ControllerLoop, LoopConfig
    from rt_core.status import WaitStrategy

    ctrl.reset()
    loop = ControllerLoop(ctrl, rig.rx, rig.tx, LoopConfig(impl=impl, wait=WaitStrategy[wait.upper()], budget_us=budget_us))
    loop.prepare()
    loop.start()
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["result"] = fn()
        except BaseException as exc:
            box["error"] = exc

    th = threading.Thread(target=target, daemon=True)
    th.start()
    while th.is_alive():
        th.join(0.2)
        if on_tick is not None:
            on_tick(loop)
    loop.stop()
    if not loop.join(10.0):
        raise RuntimeError(f"{impl} loop: expected to stop within 10 s, still running")
    if "error" in box:
        raise box["error"]
    if loop.error is not None:
        raise loop.error
    return box["result"], loop.stats.snapshot(), loop


# -- part 2: round trip -------------------------------------------------------------------------

def bench_roundtrip(ctrl, rigs: dict[str, _Rig], n: int, budget_us: float, prog: _Progress) -> dict[str, Any]:
    """Ping-pong n frames per transport x loop x wait strategy."""
    import numpy as np

    from rt_core.status import WaitStrategy

    out: dict[str, Any] = {"n": n, "plant": "inproc: a compiled thread of this process mirroring the wait strategy; "
                                            "ipc/tcp: a compiled pinger in another process, blocking"}
    task = prog.task("round trip", total=len(rigs) * len(LOOPS) * len(WAITS))
    for tname, rig in rigs.items():
        rig.plant.wait_ready(PLANT_START_TIMEOUT_S)
        out[tname] = {}
        for impl in LOOPS:
            by_wait: dict[str, Any] = {}
            for wait in WAITS:
                w = int(WaitStrategy[wait.upper()])
                plant_wait = w if tname == "inproc" else int(WaitStrategy.BLOCK)
                (rtt, info), snap, loop = _with_loop(ctrl, rig, impl, wait, budget_us, lambda: rig.plant.ping(n, plant_wait))
                rtt = np.asarray(rtt)
                ok = rtt[rtt >= 0]
                fig = _pct(ok)
                fig.update({"lost": int(np.sum(rtt < 0)), "in_loop_lat_p50_us": snap["lat_p50_us"],
                            "in_loop_comp_p50_us": snap["comp_p50_us"], "in_loop_cycles": snap["cycles"], **info})
                by_wait[wait] = fig
                prog.update(task, advance=1)
            best = min(by_wait, key=lambda k: (by_wait[k]["lost"] > 0, by_wait[k]["p50_us"]))
            out[tname][impl] = {**{k: v for k, v in by_wait[best].items()}, "wait": best, "by_wait": by_wait}
    wins = {impl: 0 for impl in LOOPS}
    for tname in rigs:
        wins[min(LOOPS, key=lambda impl: out[tname][impl]["p50_us"])] += 1
    out["faster_loop"] = max(wins, key=wins.get)
    out["wins_by_transport"] = wins
    return out


# -- part 3: paced --------------------------------------------------------------------------------

def _paced_figures(lat, late, info, snap, budget_us: float) -> dict[str, Any]:
    import numpy as np

    lat = np.asarray(lat)
    late = np.asarray(late)
    ok = lat[lat >= 0]
    budget_ns = budget_us * 1e3
    misses = int(np.sum((lat < 0) | (lat > budget_ns)))
    cycles = int(lat.size)
    fig: dict[str, Any] = {"cycles": cycles, "answered": int(ok.size), "lost": int(cycles - ok.size), "misses": misses,
                           "miss_rate": misses / cycles if cycles else math.nan}
    fig.update(_pct(ok))
    fig["pacer_lateness"] = _pct(late)
    fig["in_loop"] = {k: snap[k] for k in ("cycles", "misses", "miss_rate", "dropped", "malformed", "seq_gaps",
                                            "lat_p50_us", "lat_p999_us", "lat_max_ns", "comp_p50_us", "comp_p999_us")}
    fig["plant"] = {k: v for k, v in info.items() if k != "hygiene"}
    return fig


def bench_paced(ctrl, rigs: dict[str, _Rig], survey_s: float, main_s: float, budget_us: float,
                prog: _Progress) -> tuple[dict[str, Any], Any]:
    """Survey transport x wait strategy briefly, then the long paced run on the best; returns (results, latencies)."""
    from rt_core.loop import DEFAULT_IMPL

    rate = 1.0 / ctrl.Ts
    out: dict[str, Any] = {"rate_hz": rate, "budget_us": budget_us, "loop": DEFAULT_IMPL, "pacer_spin_us": PACER_SPIN_US,
                           "survey_s": survey_s, "survey": {}}
    n_survey = max(1, int(round(survey_s * rate)))
    task = prog.task("paced survey", total=len(rigs) * len(WAITS))
    for tname, rig in rigs.items():
        out["survey"][tname] = {}
        for wait in WAITS:
            (lat, late, info), snap, _ = _with_loop(ctrl, rig, DEFAULT_IMPL, wait, budget_us,
                                                   lambda: rig.plant.paced(n_survey, rate, PACER_SPIN_US))
            out["survey"][tname][wait] = _paced_figures(lat, late, info, snap, budget_us)
            prog.update(task, advance=1)
    cands = [(t, w) for t in out["survey"] for w in out["survey"][t]]
    best_t, best_w = min(cands, key=lambda tw: (out["survey"][tw[0]][tw[1]]["miss_rate"],
                                                out["survey"][tw[0]][tw[1]]["p999_us"]))
    n_main = max(1, int(round(main_s * rate)))
    task = prog.task(f"paced {main_s:g} s on {best_t}/{best_w}", total=n_main)
    rig = rigs[best_t]
    (lat, late, info), snap, loop = _with_loop(
        ctrl, rig, DEFAULT_IMPL, best_w, budget_us, lambda: rig.plant.paced(n_main, rate, PACER_SPIN_US),
        on_tick=lambda lp: prog.update(task, completed=int(lp.stats.stats[0])))
    prog.update(task, completed=n_main)
    main = _paced_figures(lat, late, info, snap, budget_us)
    out.update({"transport": best_t, "wait": best_w, "seconds": main_s, **main})
    out["loop_hygiene"] = loop.hygiene.as_dict() if loop.hygiene else None
    out["pacer_hygiene"] = info.get("hygiene")
    # the baseline loop beside it, on the same transport and wait strategy, for the survey duration
    (lat_p, late_p, info_p), snap_p, _ = _with_loop(ctrl, rig, "python" if DEFAULT_IMPL == "compiled" else "compiled",
                                                   best_w, budget_us, lambda: rig.plant.paced(n_survey, rate, PACER_SPIN_US))
    out["baseline_loop"] = {"loop": "python" if DEFAULT_IMPL == "compiled" else "compiled",
                            **_paced_figures(lat_p, late_p, info_p, snap_p, budget_us)}
    return out, lat


def _write_png(path: pathlib.Path, lat_ns, budget_us: float, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    lat = np.asarray(lat_ns)
    ok = lat[lat >= 0] / 1e3
    fig, ax = plt.subplots(figsize=(8, 4.5))
    if ok.size:
        hi = max(float(np.max(ok)), budget_us) * 1.05
        ax.hist(ok, bins=np.linspace(0, hi, 400), log=True, color="tab:blue")
    ax.axvline(budget_us, color="tab:red", ls="--", label=f"budget {budget_us:g} us")
    ax.set_xlabel("sensor sent -> actuator received, us")
    ax.set_ylabel("cycles")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- entry point ----------------------------------------------------------------------------------

def _versions() -> dict[str, str]:
    import numba
    import numpy
    import zmq

    return {"python": platform.python_version(), "numpy": numpy.__version__, "numba": numba.__version__,
            "pyzmq": zmq.__version__, "libzmq": zmq.zmq_version()}


def _enforce(res: dict[str, Any], budget_us: float, max_miss_rate: float) -> list[str]:
    failed = []
    p = res["paced"]
    if not p["miss_rate"] <= max_miss_rate:
        failed.append(f"paced.miss_rate = {p['miss_rate']:.3g} > {max_miss_rate:g}")
    if not p["p999_us"] <= budget_us:
        failed.append(f"paced.p999_us = {p['p999_us']:.1f} us > budget {budget_us:g} us")
    if res["step"]["allocation"]["allocations_per_step"] != 0:
        failed.append(f"step.allocation.allocations_per_step = {res['step']['allocation']['allocations_per_step']} != 0")
    return failed


def _summary(res: dict[str, Any]) -> str:
    s = res["step"]
    lines = [f"step (order {s['order']}): compiled p50 {s['compiled']['p50_us']:.2f} us, numpy p50 "
             f"{s['numpy']['p50_us']:.2f} us, ratio {s['ratio_numpy_over_compiled']:.1f}x, "
             f"allocations/step {s['allocation']['allocations_per_step']}"]
    for t in TRANSPORTS:
        by = res["roundtrip"].get(t)
        if by is not None:
            for impl in LOOPS:
                f = by[impl]
                lines.append(f"roundtrip {t:6s} {impl:8s} ({f['wait']}): p50 {f['p50_us']:.1f} us, p99.9 {f['p999_us']:.1f} us")
    p = res["paced"]
    lines.append(f"paced {p['seconds']:g} s {p['transport']}/{p['wait']} ({p['loop']}): cycles {p['cycles']}, misses "
                 f"{p['misses']}, miss rate {p['miss_rate']:.2e}, p99.9 {p['p999_us']:.1f} us")
    c = res.get("cosim")
    if c is not None:
        lines.append(f"cosim ramp: {c['realtime_factor']:.1f}x real time (median of {len(c['cosim_runs'])}), "
                     f"lock-step ipc {c['lockstep_ipc_realtime_factor']:.2f}x, ratio {c['ratio_cosim_over_lockstep']:.0f}x; "
                     f"{c['us_per_sample']['p50']:.2f} us/sample p50")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark per ``args`` (from :func:`add_arguments`); write JSON (and PNG); return the exit code."""
    import zmq

    mode = "smoke" if getattr(args, "smoke", False) else ("quick" if args.quick else "full")
    m = MODES[mode]
    transports = [t.strip() for t in args.transports.split(",") if t.strip()]
    for t in transports:
        if t not in TRANSPORTS:
            print(f"--transports: expected a comma list of {TRANSPORTS}, got {t!r}", file=sys.stderr)
            return 2
    json_path = pathlib.Path(args.json)
    png_path = pathlib.Path(args.png) if args.png else json_path.with_name(json_path.stem + "_paced.png")
    ctrl, source = _load_controller(args.controller)
    res: dict[str, Any] = {"meta": {"mode": mode, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                    "host": platform.node(), "cpus": os.cpu_count(), "versions": _versions(),
                                    "controller": source, "budget_us": args.budget_us, "counts": m}}
    from rt_core.rt_hygiene import set_context_thread_priority

    ctx = zmq.Context()
    # libzmq's I/O thread carries every ipc/tcp frame: keep it from being preempted by ordinary load
    res["meta"]["zmq_io_threads"] = set_context_thread_priority(ctx, ZMQ_IO_FIFO_PRIORITY).as_dict()
    rigs: dict[str, _Rig] = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="beamctl-bench-") as tmp, _Progress(not args.no_progress) as prog:
        try:
            for t in transports:  # plant processes start (import, compile) while the step benchmark runs
                rigs[t] = _Rig(ctx, t, tmp)
            prog.log("step compute ...")
            res["step"] = bench_step(ctrl, int(m["step_n"]), int(m["numpy_n"]), int(m["lib_n"]))
            res["roundtrip"] = bench_roundtrip(ctrl, rigs, int(m["ping_n"]), args.budget_us, prog)
            res["paced"], lat = bench_paced(ctrl, rigs, m["survey_s"], m["paced_s"], args.budget_us, prog)
            if not args.no_cosim:
                from benchmarks.cosim_bench import bench_cosim

                prog.log("co-simulation against lock-step ...")
                res["cosim"] = bench_cosim(mode, args.controller, log=prog.log)
        finally:
            for rig in rigs.values():
                rig.close()
            ctx.term()
    res["meta"]["elapsed_s"] = time.perf_counter() - t0
    try:
        _write_png(png_path, lat, args.budget_us,
                   f"paced {res['paced']['seconds']:g} s at {res['paced']['rate_hz']:g} Hz, "
                   f"{res['paced']['transport']}/{res['paced']['wait']}")
        res["paced"]["png"] = str(png_path)
    except Exception as exc:  # the figure is a by-product; the numbers are already measured
        res["paced"]["png_error"] = f"{type(exc).__name__}: {exc}"
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(res, indent=2, sort_keys=True, default=float))
    print(_summary(res))
    print(f"wrote {json_path}" + (f" and {png_path}" if "png" in res["paced"] else ""))
    if args.enforce:
        failed = _enforce(res, args.budget_us, args.max_miss_rate)
        for f in failed:
            print(f"FAILED: {f}", file=sys.stderr)
        if failed:
            return 1
    return 0
