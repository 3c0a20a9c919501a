"""Soak benchmark of the rig daemon (``beamctl soak``): the real processes for minutes to hours.

Not part of CI (tests/test_soak_smoke.py runs it for 30 s). What runs, all in their own processes:

- the plant: ``python -m hil.emulator --mode realtime --quiet`` (constant 337 N profile, so it streams
  until stopped; its own 5 kHz clock and plant-side fail-safe),
- the rig daemon: ``python -m hil.rig --config DIR/rig.toml --configure``, written by this module:
  ipc endpoints in DIR, ``[realtime] lock_memory = false``, no recording, the shipped default
  controller and a second one beside it (the default with its output matrices scaled by
  :data:`SWAP_GAIN`) in ``controller_dir``,

and here, after ``activate``: a **stalled telemetry subscriber** (SUB, RCVHWM 1, a small RCVBUF,
never read), a live subscriber that counts telemetry frames and collects events, a **controller swap**
every ``--swap-every-s`` (``load_controller`` alternating the two files), and every
``--sample-every-s`` a ``stats`` request and the daemon's and emulator's memory (``/proc/PID/status``).

The figures are over the soak only (from the first sample after activation to the last): counter
differences and latency percentiles from the difference of the loop's latency histograms (sensor
frame sent by the plant -> actuator frame sent by the daemon, rt_core's accounting; one bin of
resolution, upper bin edges). The baseline beside the candidate is the soak's own start: the first
quarter after warm-up against the last quarter (``drift``). Memory growth is the least-squares slope
of VmRSS over the samples after warm-up, MiB/h.

Teardown: ``deactivate`` (0 V), then the emulator is stopped (SIGINT: its ``done`` line with its
counters), then ``shutdown``. The plant stops before the daemon so that its fail-safe counter holds
the soak only (a daemon that stops first leaves the plant without frames: one fail-safe entry that is
the teardown's, not the soak's). Exit 0 when the daemon stayed active with no false watchdog trip
(a trip while the emulator runs), 1 otherwise (the reasons are printed and in the JSON), 2 for bad
arguments, 130 when interrupted (Ctrl-C, SIGTERM: the report so far is written). docs/benchmarks.md
documents the JSON. Importing this module is cheap; the heavy imports happen in :func:`run`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

__all__ = ["add_subcommands", "add_arguments", "run", "main", "hist_percentiles_us", "hist_diff", "rss_slope_mib_per_h",
           "DEFAULT_JSON", "SWAP_GAIN"]

REPO = Path(__file__).resolve().parents[1]
DEFAULT_JSON = "bench_soak.json"
#: the second controller is the default one with Cd and Dd scaled by this (a different gain, the same
#: structure: the swap under test, as tests/test_daemon_process.py does with 0.8)
SWAP_GAIN = 0.9
#: the latency histogram of the soak's daemon: 250 ns bins (the rig default) over 5 ms (the default
#: range is 1 ms; beyond it everything lands in the last bin and a percentile there is a lower bound)
HIST_BIN_NS = 250
HIST_BINS = 20_000
#: bound on the daemon process printing its ready line (imports, JIT of the loop on a loaded 2-core machine), s
DAEMON_READY_TIMEOUT_S = 180.0
#: bound on the emulator printing its ready line (imports, calibration, JIT), s
EMULATOR_READY_TIMEOUT_S = 180.0
#: how long activate is retried while the daemon says the plant has not streamed long enough, s
ACTIVATE_TIMEOUT_S = 60.0
#: one command round trip (stats, activate, ...), ms
REQUEST_TIMEOUT_MS = 10_000
#: one load_controller round trip (load, check, warm-up, step timing, swap), ms
SWAP_TIMEOUT_MS = 60_000
#: consecutive unanswered requests after which the daemon counts as not answering (the soak ends)
MAX_REQUEST_TIMEOUTS = 3
#: the stalled subscriber: receive high-water mark (messages) and kernel receive buffer (bytes)
STALLED_RCVHWM = 1
STALLED_RCVBUF_BYTES = 4096
#: how long each step of the teardown may take before the next, harder one, s
TEARDOWN_TIMEOUT_S = 30.0
#: an ipc:// path must fit sun_path (108 bytes with its terminating NUL)
IPC_PATH_MAX = 107
#: a change of the daemon's VmRSS between two samples at least this large is listed in memory.steps, KiB
RSS_STEP_KIB = 256
#: without a progress bar, one status line this often, s
PLAIN_STATUS_PERIOD_S = 60.0
#: environment of the child processes: one BLAS thread each (2 shared cores)
CHILD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


# -- arguments ------------------------------------------------------------------------------------

def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return v


def _non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the soak's options to ``p`` (used by ``beamctl soak``)."""
    p.add_argument("--minutes", type=_positive, required=True, metavar="M", help="length of the soak after activate")
    p.add_argument("--json", metavar="PATH", default=DEFAULT_JSON, help=f"result file (default {DEFAULT_JSON})")
    p.add_argument("--swap-every-s", type=_non_negative, default=60.0, metavar="S",
                   help="load_controller alternating the two controllers every S seconds (default 60; 0: no swaps)")
    p.add_argument("--sample-every-s", type=_positive, default=10.0, metavar="S",
                   help="stats and memory sample period (default 10)")
    p.add_argument("--warmup-s", type=_non_negative, default=60.0, metavar="S",
                   help="samples of the first S seconds are left out of the memory slope and the drift windows "
                        "(default 60; at most a quarter of the soak)")
    p.add_argument("--watchdog-periods", type=int, default=None, metavar="N",
                   help="watchdog.timeout_periods of the daemon (default: the rig default, 25 = 5 ms)")
    p.add_argument("--recover", action="store_true",
                   help="when the daemon leaves state active (a watchdog trip, a fault), record it, reset, activate "
                        "again and go on (the soak still fails); default: end the soak there")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="folder for rig.toml, the sockets, the controllers and the logs (kept); default: a "
                        "temporary folder, removed after a passing soak, kept (and named) after a failing one")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (a status line every minute instead)")


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """Register ``beamctl soak`` (``hil.cli._COMMAND_MODULES``)."""
    p = sub.add_parser("soak", help="soak benchmark of the rig daemon against the real-time emulator (not in CI)",
                       description=(__doc__ or "").strip().splitlines()[0])
    add_arguments(p)
    p.set_defaults(func=run)


# -- figures (pure functions, tested without processes) ---------------------------------------------

def hist_diff(later: dict[int, int], earlier: dict[int, int]) -> dict[int, int]:
    """Bin counts of ``later`` minus ``earlier`` (cumulative histograms as ``{bin: count}``), non-zero bins."""
    out = {b: n - earlier.get(b, 0) for b, n in later.items()}
    return {b: n for b, n in out.items() if n}


def hist_percentiles_us(hist: dict[int, int], bin_ns: int, qs: tuple[float, ...] = (50.0, 99.0, 99.9)
                        ) -> list[float | None]:
    """Percentiles (0..100) of a sparse fixed-bin histogram as upper bin edges, us (None when empty).

    The convention of :func:`rt_core.loop.hist_percentile_ns`: the smallest bin whose cumulative count
    reaches the rank ``ceil(q/100 * total)`` (at least 1), reported as its upper edge. The rank is an
    integer taken with a 1e-9 tolerance, so that round-off (99.9 / 100 * 1000 = 999.0000000000001)
    does not move it to the next count.
    """
    import numpy as np

    if not hist:
        return [None for _ in qs]
    bins = np.array(sorted(hist), dtype=np.int64)
    cum = np.cumsum([hist[int(b)] for b in bins])
    total = int(cum[-1])
    out: list[float | None] = []
    for q in qs:
        rank = max(1, math.ceil(q * total / 100.0 - 1e-9))
        idx = int(np.searchsorted(cum, rank, side="left"))
        out.append(float((bins[idx] + 1) * bin_ns) / 1e3)
    return out


def rss_slope_mib_per_h(t_s: list[float], rss_kib: list[float]) -> dict[str, float | int | None]:
    """Ordinary least-squares line through (t, RSS): slope in MiB/h and its standard error.

    ``slope = sum((t - t̄)(r - r̄)) / sum((t - t̄)^2)``; standard error from the residuals with n - 2
    degrees of freedom. Fewer than 3 points (or all at one time): None.
    """
    import numpy as np

    t = np.asarray(t_s, float)
    r = np.asarray(rss_kib, float) / 1024.0  # MiB
    n = int(t.size)
    if n < 3 or float(np.ptp(t)) == 0.0:
        return {"n": n, "slope_mib_per_h": None, "slope_stderr_mib_per_h": None}
    tc = t - t.mean()
    sxx = float(tc @ tc)
    slope = float(tc @ (r - r.mean())) / sxx  # MiB/s
    resid = r - r.mean() - slope * tc
    se = math.sqrt(float(resid @ resid) / (n - 2) / sxx)
    return {"n": n, "slope_mib_per_h": slope * 3600.0, "slope_stderr_mib_per_h": se * 3600.0}


def _pct(values: list[float]) -> dict[str, float | int | None]:
    import numpy as np

    v = np.asarray(values, float)
    if v.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(v, [50, 99])
    return {"n": int(v.size), "p50": float(p50), "p99": float(p99), "max": float(v.max())}


# -- processes and sockets -------------------------------------------------------------------------

def write_rig(out: Path, watchdog_periods: int | None) -> dict[str, Any]:
    """Write the two controllers and ``rig.toml`` into ``out``; returns the configuration written."""
    import dataclasses

    from hil.experiments import default_controller_path
    from rt_core.artifact import ControllerArtifact

    ctrls = out / "ctrls"
    ctrls.mkdir(parents=True, exist_ok=True)
    art = ControllerArtifact.load(default_controller_path())
    art.save(ctrls / "a.npz")
    g = SWAP_GAIN
    dataclasses.replace(art, Cd_e=g * art.Cd_e, Cd_g=g * art.Cd_g, Dd_e=g * art.Dd_e, Dd_g=g * art.Dd_g,
                        sha256=None).save(ctrls / "b.npz")
    cfg: dict[str, Any] = {
        "controller": str(ctrls / "a.npz"),
        "controller_dir": str(ctrls),
        "endpoints": {"data": f"ipc://{out}/plant", "command": f"ipc://{out}/cmd", "telemetry": f"ipc://{out}/tel",
                      "estop": f"ipc://{out}/estop"},
        "realtime": {"lock_memory": False, "hist_bin_ns": HIST_BIN_NS, "hist_bins": HIST_BINS},
        "recording": {"directory": str(out / "rec")},
        "log": {"file": str(out / "daemon.log"), "level": "info"},
    }
    if watchdog_periods is not None:
        cfg["watchdog"] = {"timeout_periods": int(watchdog_periods)}
    from hil.rig.config import to_toml

    (out / "rig.toml").write_text(to_toml(cfg))
    return cfg


def _child_setup() -> None:  # pragma: no cover - runs in the forked child
    """A session of its own (a terminal's Ctrl-C reaches the soak only, which tears down in order) and
    SIGTERM when the soak dies (Linux prctl PR_SET_PDEATHSIG), so that no plant streams on unattended."""
    os.setsid()
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


class _Child:
    """A child process whose stdout (JSON lines) goes to a file that is read as it grows."""

    def __init__(self, name: str, argv: list[str], out: Path) -> None:
        self.name = name
        self.argv = argv
        self.stdout_path = out / f"{name}.stdout"
        self.stderr_path = out / f"{name}.stderr"
        self._stdout = open(self.stdout_path, "w")
        self._stderr = open(self.stderr_path, "w")
        self._reader = open(self.stdout_path, "r")
        self._partial = ""
        self.lines: list[dict[str, Any]] = []
        # no threads exist yet when the children start (preexec_fn is then safe)
        self.proc = subprocess.Popen(argv, stdout=self._stdout, stderr=self._stderr, stdin=subprocess.DEVNULL,
                                     cwd=REPO, env=dict(os.environ, **CHILD_ENV), preexec_fn=_child_setup)
        self.pid = self.proc.pid

    def read_lines(self) -> list[dict[str, Any]]:
        """New complete JSON lines since the last call (also kept in ``lines``)."""
        self._partial += self._reader.read()
        *done, self._partial = self._partial.split("\n")
        new = []
        for line in done:
            if line.strip():
                try:
                    obj = json.loads(line)
                except ValueError:
                    obj = {"event": "unparsed", "text": line[:500]}
                obj["_t_mono"] = time.monotonic()
                new.append(obj)
        self.lines += new
        return new

    def wait_for(self, event: str, timeout_s: float) -> dict[str, Any]:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            for obj in self.read_lines():
                if obj.get("event") == event:
                    return obj
            if self.proc.poll() is not None:
                self.read_lines()
                break
            time.sleep(0.05)
        raise RuntimeError(f"{self.name}: expected a {event!r} line within {timeout_s:g} s, got none "
                           f"(exit status {self.proc.poll()}); stderr: {self.stderr_tail()}")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stderr_tail(self, n: int = 2000) -> str:
        try:
            return self.stderr_path.read_text()[-n:]
        except OSError:
            return ""

    def stop(self, sig: int, timeout_s: float) -> int | None:
        """Send ``sig``, wait; then SIGKILL. Returns the exit status."""
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(TEARDOWN_TIMEOUT_S)
        self.read_lines()
        return self.proc.returncode

    def close(self) -> None:
        for f in (self._stdout, self._stderr, self._reader):
            f.close()


def proc_status(pid: int) -> dict[str, int] | None:
    """VmRSS, VmHWM (KiB), threads and open file descriptors of a process (None when it is gone)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    out = {"fds": fds}
    for line in text.splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key.lower() + "_kib"] = int(rest.split()[0])
        elif key == "Threads":
            out["threads"] = int(rest.split()[0])
    return out


class _Client:
    """A command client (REQ, relaxed and correlated, so that a lost reply does not wedge it)."""

    def __init__(self, ctx: Any, endpoint: str) -> None:
        import zmq

        self.zmq = zmq
        self.sock = ctx.socket(zmq.REQ)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.REQ_RELAXED, 1)
        self.sock.setsockopt(zmq.REQ_CORRELATE, 1)
        self.sock.connect(endpoint)
        self.timeouts = 0
        self.timeouts_in_row = 0

    def __call__(self, cmd: str, timeout_ms: int = REQUEST_TIMEOUT_MS, **args: Any) -> dict[str, Any] | None:
        """The reply, or None when none came within ``timeout_ms`` (counted)."""
        self.sock.setsockopt(self.zmq.RCVTIMEO, int(timeout_ms))
        self.sock.send(json.dumps({"cmd": cmd, **args}).encode())
        try:
            reply = json.loads(self.sock.recv())
        except self.zmq.Again:
            self.timeouts += 1
            self.timeouts_in_row += 1
            return None
        self.timeouts_in_row = 0
        return reply

    def close(self) -> None:
        self.sock.close(0)


class _Watcher(threading.Thread):
    """A live telemetry subscriber: counts telemetry frames and gaps in ``msg_seq``, keeps the events."""

    #: events kept in the report (the last ones); every event is counted by name
    KEEP = 200

    def __init__(self, ctx: Any, endpoint: str) -> None:
        super().__init__(name="soak-watcher", daemon=True)
        self.ctx, self.endpoint = ctx, endpoint
        self.stop_flag = threading.Event()
        self.frames = 0
        self.msg_gaps = 0
        self.msgs_lost = 0
        self.events: list[dict[str, Any]] = []
        self.event_counts: dict[str, int] = {}
        self.faults: list[dict[str, Any]] = []
        self.error: str | None = None
        self.active_frames = 0
        self.q_abs_max_mm = 0.0  # over telemetry frames in state active: the closed loop stays bounded
        self.u_abs_max_V = 0.0

    def run(self) -> None:
        import zmq

        s = self.ctx.socket(zmq.SUB)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.SUBSCRIBE, b"")
        s.connect(self.endpoint)
        last = None
        try:
            while not self.stop_flag.is_set():
                if not s.poll(200):
                    continue
                topic, body = s.recv_multipart()
                msg = json.loads(body)
                seq = msg.get("msg_seq")
                if isinstance(seq, int):
                    if last is not None and seq != last + 1:
                        self.msg_gaps += 1
                        self.msgs_lost += max(seq - last - 1, 0)
                    last = seq
                if topic == b"telemetry":
                    self.frames += 1
                    if msg.get("state") == "active":
                        self.active_frames += 1
                        for key, attr in (("q_mm", "q_abs_max_mm"), ("u_V", "u_abs_max_V")):
                            vals = [abs(v) for v in msg.get(key) or () if isinstance(v, (int, float))]
                            if vals and max(vals) > getattr(self, attr):
                                setattr(self, attr, max(vals))
                else:
                    name = str(msg.get("event"))
                    self.event_counts[name] = self.event_counts.get(name, 0) + 1
                    if name != "controller_swapped":  # those are in the swap list, with more detail
                        self.events.append(msg)
                        del self.events[:-self.KEEP]
                    if name == "fault":
                        self.faults.append(msg)
        except Exception as exc:  # the watcher is evidence, not the soak: its failure is reported
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            s.close(0)

    def summary(self) -> dict[str, Any]:
        return {"telemetry_frames": self.frames, "active_frames": self.active_frames,
                "q_abs_max_mm": self.q_abs_max_mm, "u_abs_max_V": self.u_abs_max_V, "msg_seq_gaps": self.msg_gaps,
                "msgs_lost": self.msgs_lost,
                "event_counts": dict(self.event_counts), "events": list(self.events), "faults": list(self.faults),
                "error": self.error}


class _Progress:
    """A rich progress bar over the soak's seconds, or a plain status line every minute."""

    def __init__(self, enabled: bool, total_s: float) -> None:
        self.p = None
        self.task = None
        self.total_s = total_s
        self.t_plain = -math.inf
        if enabled:
            try:
                from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

                self.p = Progress(TextColumn("soak"), BarColumn(), TimeElapsedColumn(), TextColumn("/"),
                                  TimeRemainingColumn(), TextColumn("{task.fields[info]}"))
            except ImportError:
                self.p = None

    def __enter__(self) -> "_Progress":
        if self.p is not None:
            self.p.__enter__()
            self.task = self.p.add_task("soak", total=self.total_s, info="")
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.p is not None:
            self.p.__exit__(*exc)

    def update(self, t_s: float, info: str) -> None:
        if self.p is not None:
            self.p.update(self.task, completed=min(t_s, self.total_s), info=info)
        elif t_s - self.t_plain >= PLAIN_STATUS_PERIOD_S:
            self.t_plain = t_s
            self.log(f"soak {t_s / 60:6.1f}/{self.total_s / 60:g} min  {info}")

    def log(self, msg: str) -> None:
        if self.p is not None:
            self.p.console.print(msg)
        else:
            print(msg, flush=True)


# -- the soak -------------------------------------------------------------------------------------

def _load_1m() -> float | None:
    """The machine's 1-minute load average (the soak shares its cores with whatever else runs)."""
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _hist_of(stats: dict[str, Any]) -> dict[int, int]:
    return {int(b): int(n) for b, n in stats["histograms"]["latency"]}


class _Soak:
    """State of one soak: processes, sockets, samples, swaps; :meth:`report` builds the JSON."""

    def __init__(self, args: argparse.Namespace, out: Path, log: Callable[[str], None]) -> None:
        self.args = args
        self.out = out
        self.log = log
        self.daemon: _Child | None = None
        self.emu: _Child | None = None
        self.ctx: Any = None
        self.client: _Client | None = None
        self.stalled: Any = None
        self.watcher: _Watcher | None = None
        self.cfg: dict[str, Any] = {}
        self.ready: dict[str, Any] = {}
        self.emu_ready: dict[str, Any] = {}
        self.activate_reply: dict[str, Any] | None = None
        self.t0: float | None = None  # monotonic time of the first sample after activation
        self.samples: list[dict[str, Any]] = []
        self.hists: list[dict[int, int]] = []
        self.first_stats: dict[str, Any] | None = None
        self.last_stats: dict[str, Any] | None = None
        self.swaps: list[dict[str, Any]] = []
        self.false_trips = 0
        self.trips_after_plant_died = 0
        self.ended_early: str | None = None
        self.interrupted = False
        self.state_end: str | None = None
        self.teardown: dict[str, Any] = {}
        self.incidents: list[dict[str, Any]] = []  # departures from state active (with --recover: and the way back)
        self.bin_ns = HIST_BIN_NS

    # -- start ------------------------------------------------------------------------------------
    def start(self) -> None:
        import zmq

        self.cfg = write_rig(self.out, self.args.watchdog_periods)
        self.log(f"soak: folder {self.out}; starting the daemon (configure compiles its loop) ...")
        self.daemon = _Child("daemon", [sys.executable, "-m", "hil.rig", "--config", str(self.out / "rig.toml"),
                                        "--configure"], self.out)
        self.ready = self.daemon.wait_for("ready", DAEMON_READY_TIMEOUT_S)
        if self.ready.get("state") != "inactive":
            raise RuntimeError(f"daemon: expected state 'inactive' after --configure, got {self.ready.get('state')!r}")
        self.log("soak: daemon ready (inactive); starting the real-time emulator ...")
        self.emu = _Child("emulator", [sys.executable, "-m", "hil.emulator", "--bind", self.cfg["endpoints"]["data"],
                                       "--mode", "realtime", "--quiet"], self.out)
        self.emu_ready = self.emu.wait_for("ready", EMULATOR_READY_TIMEOUT_S)
        self.ctx = zmq.Context()
        self.client = _Client(self.ctx, self.ready["command"])
        # the stalled subscriber: connected and subscribed to everything, never read
        s = self.ctx.socket(zmq.SUB)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.RCVHWM, STALLED_RCVHWM)
        s.setsockopt(zmq.RCVBUF, STALLED_RCVBUF_BYTES)
        s.setsockopt(zmq.SUBSCRIBE, b"")
        s.connect(self.ready["telemetry"])
        self.stalled = s
        self.watcher = _Watcher(self.ctx, self.ready["telemetry"])
        self.watcher.start()
        self.log("soak: emulator ready; activating ...")
        self.activate_reply = self._activate()

    def _activate(self) -> dict[str, Any]:
        """``activate``, retried while the daemon says the plant has not streamed long enough; the reply."""
        assert self.client is not None and self.emu is not None
        t_end = time.monotonic() + ACTIVATE_TIMEOUT_S
        while True:
            r = self.client("activate")
            if r is not None and r.get("ok"):
                return r
            streaming = r is not None and "streaming" in str(r.get("error", ""))
            if not (streaming or r is None) or time.monotonic() > t_end or not self.emu.alive():
                raise RuntimeError(f"activate: expected an ok reply within {ACTIVATE_TIMEOUT_S:g} s, got {r!r} "
                                   f"(emulator alive: {self.emu.alive()})")
            time.sleep(0.1)

    # -- one sample ---------------------------------------------------------------------------------
    def sample(self) -> dict[str, Any] | None:
        assert self.client is not None and self.daemon is not None and self.emu is not None
        t_mono = time.monotonic()
        st = self.client("stats")
        emu_alive = self.emu.alive()
        if st is None or not st.get("ok"):
            return None
        if self.t0 is None:
            self.t0 = t_mono
            self.first_stats = st
        self.bin_ns = int(st["histograms"]["bin_ns"])
        hist = _hist_of(st)
        prev_stats = self.last_stats or st
        prev_hist = self.hists[-1] if self.hists else hist
        trips = int(st["watchdog"]["trips"]) - int(prev_stats["watchdog"]["trips"])
        if trips > 0:
            if emu_alive:
                self.false_trips += trips
            else:
                self.trips_after_plant_died += trips
        lp, dp = st["loop"], st["daemon"]
        win = hist_diff(hist, prev_hist)
        mem = proc_status(self.daemon.pid) or {}
        emem = proc_status(self.emu.pid) or {}
        rec = {"t_s": round(t_mono - self.t0, 3), "state": st.get("state"), "cycles": lp["cycles"],
               "misses": lp["misses"], "stale": dp["stale"], "watchdog_trips": int(st["watchdog"]["trips"]),
               "swaps": dp["swaps"], "window_cycles": lp["cycles"] - prev_stats["loop"]["cycles"],
               "window_misses": lp["misses"] - prev_stats["loop"]["misses"],
               "window_lat_p999_us": hist_percentiles_us(win, self.bin_ns, (99.9,))[0],
               "rss_kib": mem.get("vmrss_kib"), "hwm_kib": mem.get("vmhwm_kib"), "threads": mem.get("threads"),
               "fds": mem.get("fds"), "emulator_rss_kib": emem.get("vmrss_kib"), "emulator_alive": emu_alive,
               "telemetry_dropped": dp.get("telemetry_dropped"), "telemetry_sent": dp.get("telemetry_sent"),
               "load_1m": _load_1m()}
        self.samples.append(rec)
        self.hists.append(hist)
        self.last_stats = st
        return rec

    # -- one swap ------------------------------------------------------------------------------------
    def swap(self) -> dict[str, Any]:
        assert self.client is not None and self.t0 is not None
        done = sum(1 for x in self.swaps if x["ok"])  # a refused swap is tried again, not skipped
        path = "b.npz" if done % 2 == 0 else "a.npz"
        t = time.monotonic()
        r = self.client("load_controller", timeout_ms=SWAP_TIMEOUT_MS, path=path)
        rec: dict[str, Any] = {"t_s": round(t - self.t0, 3), "path": path, "request_s": time.monotonic() - t,
                               "ok": bool(r and r.get("ok"))}
        if r is None:
            rec["error"] = f"no reply within {SWAP_TIMEOUT_MS / 1e3:g} s"
        elif r.get("ok"):
            rec.update(swap_us=r.get("swap_us"), jit_s=r.get("jit_s"), bumpless=r.get("bumpless"),
                       last_seq_old=r.get("last_seq_old"))
        else:
            rec["error"] = r.get("error")
        self.swaps.append(rec)
        return rec

    # -- the soak loop -----------------------------------------------------------------------------
    def soak(self, prog: _Progress) -> None:
        assert self.daemon is not None and self.emu is not None and self.client is not None
        a = self.args
        total_s = a.minutes * 60.0
        first = self.sample()
        if first is None:
            raise RuntimeError("stats: expected a reply after activate, got none")
        t_end = self.t0 + total_s
        next_sample = self.t0 + a.sample_every_s
        next_swap = self.t0 + a.swap_every_s if a.swap_every_s > 0 else math.inf
        last = first
        faults_seen = 0
        while True:
            now = time.monotonic()
            if now >= t_end:
                break
            if self.watcher is not None and len(self.watcher.faults) > faults_seen:
                faults_seen = len(self.watcher.faults)
                next_sample = now  # a fault event: sample (and check the state) now, not at the next period
            if now >= next_swap:
                rec = self.swap()
                if not rec["ok"]:
                    prog.log(f"soak: swap to {rec['path']} at {rec['t_s']:.0f} s failed: {rec['error']}")
                while next_swap <= time.monotonic():
                    next_swap += a.swap_every_s
            if time.monotonic() >= next_sample:
                rec = self.sample()
                while next_sample <= time.monotonic():
                    next_sample += a.sample_every_s
                if rec is not None:
                    last = rec
                if self._check(last, prog):
                    return
                last = self.samples[-1]  # after a recovery: the sample taken on the way back
            self.emu.read_lines()  # fail-safe events as they come
            prog.update(time.monotonic() - self.t0, self._info(last))
            wake = min(next_sample, next_swap, t_end)
            time.sleep(max(0.0, min(0.5, wake - time.monotonic())))
        rec = self.sample()  # the closing sample, at the end of the soak
        if rec is not None:
            last = rec
        self._check(last, prog, final=True)
        prog.update(total_s, self._info(last))

    def _check(self, last: dict[str, Any], prog: _Progress, final: bool = False) -> bool:
        """True (and ``ended_early`` set) when the soak cannot go on; with --recover (not at the end) a
        departure from state active is recorded and undone."""
        assert self.daemon is not None and self.emu is not None and self.client is not None
        if not self.daemon.alive():
            self.ended_early = f"the daemon process exited (status {self.daemon.proc.returncode})"
        elif self.client.timeouts_in_row >= MAX_REQUEST_TIMEOUTS:
            self.ended_early = f"the daemon did not answer {self.client.timeouts_in_row} requests in a row"
        elif not self.emu.alive():
            self.ended_early = f"the emulator exited (status {self.emu.proc.returncode})"
        elif last.get("state") != "active":
            incident = self._incident(last)
            prog.log(f"soak: the daemon left state active at {last['t_s']:.1f} s: {incident.get('state')!r}, "
                     f"fault {incident.get('fault')}")
            if self.args.recover and not final:
                self._recover(incident)
                prog.log(f"soak: recovered (reset, activate) in {incident['down_s']:.2f} s")
                return False
            else:
                self.ended_early = f"the daemon left state active: {last.get('state')!r} at {last['t_s']:.1f} s"
        if self.ended_early:
            prog.log(f"soak: ending early: {self.ended_early}")
            return True
        return False

    def _incident(self, last: dict[str, Any]) -> dict[str, Any]:
        assert self.client is not None
        st = self.client("status")
        inc = {"t_s": last["t_s"], "state": st.get("state") if st else last.get("state"),
               "fault": st.get("fault") if st else None, "emulator_alive": self.emu.alive() if self.emu else None,
               "t_mono": time.monotonic()}
        self.incidents.append(inc)
        return inc

    def _recover(self, inc: dict[str, Any]) -> None:
        """reset (error/estop -> inactive), activate again; the time away from active is ``down_s``."""
        assert self.client is not None
        r = self.client("reset")
        inc["reset"] = r.get("state") if r else "no reply"
        try:
            inc["activate"] = self._activate().get("state")
        except RuntimeError as exc:
            inc["activate"] = str(exc)
            self.ended_early = f"recovery failed: {exc}"
        t_back = time.monotonic()
        inc["down_s"] = t_back - inc.pop("t_mono")
        self.sample()  # the state after recovery, so that the next check does not see the old one

    @staticmethod
    def _info(s: dict[str, Any]) -> str:
        rss = f"{s['rss_kib'] / 1024:.1f} MiB" if s.get("rss_kib") else "?"
        rate = s["misses"] / s["cycles"] if s["cycles"] else 0.0
        return (f"{s['state']}  cycles {s['cycles']}  misses {s['misses']} ({rate:.1e})  stale {s['stale']}  "
                f"trips {s['watchdog_trips']}  swaps {s['swaps']}  RSS {rss}")

    # -- teardown ------------------------------------------------------------------------------------
    def stop(self) -> None:
        """deactivate, stop the emulator (its done line), shutdown the daemon; each bounded, then harder."""
        td = self.teardown
        if self.client is not None and self.daemon is not None and self.daemon.alive():
            st = self.client("status")
            self.state_end = st.get("state") if st else None
            td["state_before_deactivate"] = self.state_end
            td["fault"] = st.get("fault") if st else None
            if self.state_end == "active":
                r = self.client("deactivate")
                td["deactivate"] = r.get("state") if r else "no reply"
        if self.emu is not None:
            td["emulator_exit"] = self.emu.stop(signal.SIGINT, TEARDOWN_TIMEOUT_S)
        if self.client is not None and self.daemon is not None and self.daemon.alive():
            r = self.client("shutdown", timeout_ms=int(TEARDOWN_TIMEOUT_S * 1e3))
            td["shutdown"] = r.get("state") if r else "no reply"
            try:
                self.daemon.proc.wait(TEARDOWN_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                td["daemon_forced"] = True
        if self.daemon is not None:
            td["daemon_exit"] = self.daemon.stop(signal.SIGTERM, TEARDOWN_TIMEOUT_S)
        if self.watcher is not None:
            self.watcher.stop_flag.set()
            self.watcher.join(5.0)
        for s in (self.stalled,):
            if s is not None:
                s.close(0)
        if self.client is not None:
            self.client.close()
        if self.ctx is not None:
            self.ctx.term()
        for ch in (self.daemon, self.emu):
            if ch is not None:
                ch.close()

    # -- the report ----------------------------------------------------------------------------------
    def report(self) -> dict[str, Any]:
        a = self.args
        res: dict[str, Any] = {"meta": self._meta()}
        s0, s1 = self.first_stats, self.last_stats
        duration = self.samples[-1]["t_s"] if self.samples else 0.0
        res["duration_s"] = duration
        res["interrupted"] = self.interrupted
        res["ended_early"] = self.ended_early
        if s0 is not None and s1 is not None:
            l0, l1, d0, d1 = s0["loop"], s1["loop"], s0["daemon"], s1["daemon"]
            cycles = l1["cycles"] - l0["cycles"]
            misses = l1["misses"] - l0["misses"]
            res["loop"] = {"cycles": cycles, "misses": misses, "miss_rate": misses / cycles if cycles else None,
                           "rate_hz": cycles / duration if duration > 0 else None,
                           **{k: d1[k] - d0[k] for k in ("stale", "malformed", "dropped", "seq_gaps", "overruns",
                                                         "seq_rejected", "zero_answers", "sensor_faults")},
                           "consec_max_since_configure": d1["consec_max"],
                           "since_configure": {k: l1[k] for k in ("cycles", "misses", "dropped", "seq_gaps")}}
            lat = hist_diff(self.hists[-1], self.hists[0])
            p50, p99, p999 = hist_percentiles_us(lat, self.bin_ns)
            beyond = lat.get(HIST_BINS - 1, 0)
            range_us = HIST_BINS * self.bin_ns / 1e3
            res["latency"] = {"p50_us": p50, "p99_us": p99, "p999_us": p999, "n": int(sum(lat.values())),
                              "lower_bounds": [k for k, v in (("p50_us", p50), ("p99_us", p99), ("p999_us", p999))
                                               if v is not None and v >= range_us],
                              "bin_ns": self.bin_ns, "range_us": range_us,
                              "beyond_range": beyond,
                              "max_since_configure_us": (l1["lat_max_ns"] / 1e3 if l1.get("lat_max_ns") is not None
                                                         else None),
                              "what": "sensor frame sent by the plant -> actuator frame sent by the daemon (the "
                                      "loop's histogram over the soak; upper bin edges)"}
            res["drift"] = self._drift()
            res["watchdog"] = {"trips": int(s1["watchdog"]["trips"]) - int(s0["watchdog"]["trips"]),
                               "false_trips": self.false_trips, "trips_after_plant_died": self.trips_after_plant_died,
                               "timeout_us": s1["watchdog"]["timeout_us"]}
            res["daemon"] = {"pid": self.daemon.pid if self.daemon else None, "state_end": self.state_end,
                             "hygiene": s1.get("hygiene"), "counters_end": d1,
                             "estop_reply_max_us": s1.get("estop_reply_max_us"),
                             "controller_state_max_abs": s1.get("controller_state_max_abs"),
                             "request_timeouts": self.client.timeouts if self.client else None,
                             "activate": self.activate_reply, "teardown": self.teardown,
                             "errors_in_log": self._log_errors()}
        else:
            res["daemon"] = {"state_end": self.state_end, "teardown": self.teardown, "errors_in_log": self._log_errors()}
        ok = [s for s in self.swaps if s["ok"]]
        res["swaps"] = {"requested": len(self.swaps), "done": len(ok), "failed": len(self.swaps) - len(ok),
                        "every_s": a.swap_every_s, "swap_us": _pct([s["swap_us"] for s in ok if s.get("swap_us")]),
                        "request_s": _pct([s["request_s"] for s in ok]),
                        "jit_s": _pct([s["jit_s"] for s in ok if s.get("jit_s") is not None]),
                        "all_bumpless": all(s.get("bumpless") for s in ok) if ok else None,
                        "errors": [s for s in self.swaps if not s["ok"]], "list": self.swaps}
        res["incidents"] = [{k: v for k, v in i.items() if k != "t_mono"} for i in self.incidents]
        res["recover"] = bool(a.recover)
        loads = [x["load_1m"] for x in self.samples if x.get("load_1m") is not None]
        res["machine"] = {"cpus": os.cpu_count(), "load_1m_mean": sum(loads) / len(loads) if loads else None,
                          "load_1m_max": max(loads) if loads else None}
        res["memory"] = self._memory()
        res["telemetry"] = {"stalled_subscriber": {"rcvhwm": STALLED_RCVHWM, "rcvbuf_bytes": STALLED_RCVBUF_BYTES,
                                                   "read": False},
                            "live_subscriber": self.watcher.summary() if self.watcher else None}
        if s0 is not None and s1 is not None:
            res["telemetry"]["daemon"] = {k: s1["daemon"].get(k, 0) - s0["daemon"].get(k, 0)
                                          for k in ("telemetry_sent", "telemetry_dropped", "events_sent",
                                                    "events_dropped")}
            res["telemetry"]["daemon"]["telemetry_send_max_us"] = s1["daemon"].get("telemetry_send_max_us")
        res["emulator"] = self._emulator()
        res["samples"] = self.samples
        res["passed"], res["failures"] = self._verdict(res)
        return res

    def _drift(self) -> dict[str, Any]:
        """First quarter after warm-up against the last quarter: latency p99.9 and miss rate, and their ratios."""
        t = [s["t_s"] for s in self.samples]
        if len(t) < 3:
            return {"windows_s": None}
        warm = min(self.args.warmup_s, t[-1] / 4.0)
        span = t[-1] - warm
        bounds = ((warm, warm + span / 4.0), (t[-1] - span / 4.0, t[-1]))
        out: dict[str, Any] = {"windows_s": [list(b) for b in bounds]}
        for name, (lo, hi) in zip(("first", "last"), bounds):
            i0 = max(i for i, x in enumerate(t) if x <= lo + 1e-9)
            i1 = min(i for i, x in enumerate(t) if x >= hi - 1e-9)
            h = hist_diff(self.hists[i1], self.hists[i0])
            cyc = self.samples[i1]["cycles"] - self.samples[i0]["cycles"]
            mis = self.samples[i1]["misses"] - self.samples[i0]["misses"]
            p99, p999 = hist_percentiles_us(h, self.bin_ns, (99.0, 99.9))
            out[name] = {"t_s": [t[i0], t[i1]], "cycles": cyc, "miss_rate": mis / cyc if cyc else None,
                         "p99_us": p99, "p999_us": p999}
        f, l_ = out["first"], out["last"]
        out["ratio_last_over_first_p999"] = (l_["p999_us"] / f["p999_us"]
                                             if f["p999_us"] and l_["p999_us"] is not None else None)
        out["ratio_last_over_first_miss_rate"] = (l_["miss_rate"] / f["miss_rate"]
                                                  if f["miss_rate"] and l_["miss_rate"] is not None else None)
        return out

    def _memory(self) -> dict[str, Any]:
        pts = [(s["t_s"], s["rss_kib"]) for s in self.samples if s.get("rss_kib")]
        epts = [(s["t_s"], s["emulator_rss_kib"]) for s in self.samples if s.get("emulator_rss_kib")]
        if not pts:
            return {"first_rss_mib": None, "last_rss_mib": None}
        warm = min(self.args.warmup_s, pts[-1][0] / 4.0)
        fit = [(t, r) for t, r in pts if t >= warm]
        efit = [(t, r) for t, r in epts if t >= warm]
        slope = rss_slope_mib_per_h([t for t, _ in fit], [r for _, r in fit])
        eslope = rss_slope_mib_per_h([t for t, _ in efit], [r for _, r in efit])
        fds = [s["fds"] for s in self.samples if s.get("fds") is not None]
        # RSS moves in steps (allocator arenas, pages touched once), not smoothly: where it moved
        steps = [{"t_s": t1, "delta_mib": (r1 - r0) / 1024} for (t0, r0), (t1, r1) in zip(pts, pts[1:])
                 if abs(r1 - r0) >= RSS_STEP_KIB]
        thr = [s["threads"] for s in self.samples if s.get("threads") is not None]
        return {"first_rss_mib": pts[0][1] / 1024, "last_rss_mib": pts[-1][1] / 1024,
                "max_rss_mib": max(r for _, r in pts) / 1024,
                "first_after_warmup_rss_mib": fit[0][1] / 1024 if fit else None,
                "hwm_mib_end": (self.samples[-1].get("hwm_kib") or 0) / 1024, "warmup_s": warm,
                "growth_mib_per_h": slope["slope_mib_per_h"], "growth_stderr_mib_per_h": slope["slope_stderr_mib_per_h"],
                "n_fit": slope["n"], "steps": steps[:100], "fds_first_last": [fds[0], fds[-1]] if fds else None,
                "threads_first_last": [thr[0], thr[-1]] if thr else None,
                "emulator": {"first_rss_mib": epts[0][1] / 1024 if epts else None,
                             "last_rss_mib": epts[-1][1] / 1024 if epts else None,
                             "growth_mib_per_h": eslope["slope_mib_per_h"]}}

    def _emulator(self) -> dict[str, Any]:
        if self.emu is None:
            return {}
        lines = self.emu.lines
        done = next((x for x in reversed(lines) if x.get("event") == "done"), None)
        fs = [x for x in lines if x.get("event") == "failsafe"]
        out: dict[str, Any] = {"exit_status": self.emu.proc.returncode,
                               "max_frame_age_periods": self.emu_ready.get("max_frame_age_periods"),
                               "failsafe_events": len(fs),
                               "failsafe_cleared_events": sum(1 for x in lines if x.get("event") == "failsafe_cleared"),
                               "failsafe_list": [{k: v for k, v in x.items() if k != "_t_mono"} for x in fs[:50]],
                               "done": {k: v for k, v in done.items() if k != "_t_mono"} if done else None,
                               "other_lines": [x for x in lines if x.get("event") not in
                                               ("ready", "done", "failsafe", "failsafe_cleared")][:20]}
        if done and done.get("rows"):
            c = done.get("counters", {})
            out["miss_rate"] = c.get("misses", 0) / done["rows"]
        return out

    def _log_errors(self) -> list[dict[str, Any]]:
        """The daemon log's warning and error lines (the last 50)."""
        path = self.out / "daemon.log"
        out = []
        try:
            for line in path.read_text().splitlines():
                try:
                    obj = json.loads(line)
                except ValueError:
                    continue
                if obj.get("level") in ("warning", "error"):
                    out.append(obj)
        except OSError:
            pass
        return out[-50:]

    def _verdict(self, res: dict[str, Any]) -> tuple[bool, list[str]]:
        failures = []
        if self.ended_early:
            failures.append(f"ended early: {self.ended_early}")
        if self.state_end != "active":
            failures.append(f"daemon state at the end: expected 'active', got {self.state_end!r}")
        if self.false_trips:
            failures.append(f"watchdog.false_trips = {self.false_trips}: expected 0 (trips while the emulator ran)")
        if not self.samples:
            failures.append("no stats sample was taken")
        if self.incidents and self.args.recover:
            failures.append(f"the daemon left state active {len(self.incidents)} times (recovered with --recover): "
                            + ", ".join(f"{i['state']} at {i['t_s']:.0f} s ({(i.get('fault') or {}).get('fault')})"
                                        for i in self.incidents[:10]))
        return not failures, failures

    def _meta(self) -> dict[str, Any]:
        import numpy
        import zmq

        a = self.args
        return {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": platform.node(), "cpus": os.cpu_count(),
                "versions": {"python": platform.python_version(), "numpy": numpy.__version__,
                             "pyzmq": zmq.__version__, "libzmq": zmq.zmq_version()},
                "minutes": a.minutes, "swap_every_s": a.swap_every_s, "sample_every_s": a.sample_every_s,
                "warmup_s": a.warmup_s, "out": str(self.out), "swap_gain": SWAP_GAIN,
                "daemon_argv": self.daemon.argv if self.daemon else None,
                "emulator_argv": self.emu.argv if self.emu else None, "rig_toml": self.cfg,
                "daemon_ready": {k: v for k, v in self.ready.items() if k != "_t_mono"},
                "emulator_ready": {k: v for k, v in self.emu_ready.items() if k not in ("_t_mono", "calibration")}}


def _summary(res: dict[str, Any]) -> str:
    def f(v: Any, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)

    lines = [f"soak {res['duration_s'] / 60:.1f} min" + (" (interrupted)" if res["interrupted"] else "")
             + (f" (ended early: {res['ended_early']})" if res["ended_early"] else "")]
    if "loop" in res:
        lp, lat, wd = res["loop"], res["latency"], res["watchdog"]
        lines.append(f"cycles {lp['cycles']}, misses {lp['misses']} (rate {f(lp['miss_rate'], '.2e')}), "
                     f"stale {lp['stale']}, dropped {lp['dropped']}, seq gaps {lp['seq_gaps']}")
        ge = {k: ">= " if k in lat["lower_bounds"] else "" for k in ("p50_us", "p99_us", "p999_us")}
        lines.append(f"latency p50 {ge['p50_us']}{f(lat['p50_us'], '.2f')} us, p99 {ge['p99_us']}"
                     f"{f(lat['p99_us'], '.2f')} us, p99.9 {ge['p999_us']}{f(lat['p999_us'], '.2f')} us "
                     f"({lat['beyond_range']} beyond the histogram's {lat['range_us']:g} us)")
        lines.append(f"watchdog trips {wd['trips']} (false {wd['false_trips']})")
    sw = res["swaps"]
    lines.append(f"swaps {sw['done']}/{sw['requested']} (failed {sw['failed']}), swap p50 "
                 f"{f(sw['swap_us']['p50'], '.0f')} us max {f(sw['swap_us']['max'], '.0f')} us, request p50 "
                 f"{f(sw['request_s']['p50'], '.2f')} s max {f(sw['request_s']['max'], '.2f')} s")
    m = res["memory"]
    lines.append(f"daemon RSS first {f(m.get('first_rss_mib'), '.1f')} MiB, last {f(m.get('last_rss_mib'), '.1f')} MiB, "
                 f"growth {f(m.get('growth_mib_per_h'), '.2f')} ± {f(m.get('growth_stderr_mib_per_h'), '.2f')} MiB/h "
                 f"(after {f(m.get('warmup_s'), '.0f')} s, {m.get('n_fit', 0)} samples)")
    e = res["emulator"]
    c = (e.get("done") or {}).get("counters", {})
    lines.append(f"emulator: fail-safe events {e.get('failsafe_events')}, misses {c.get('misses', 'n/a')}, "
                 f"late frames {c.get('late_frames', 'n/a')}, longest gap {c.get('longest_frame_gap_periods', 'n/a')} "
                 f"periods, exit {e.get('exit_status')}")
    live = res["telemetry"].get("live_subscriber") or {}
    if live:
        lines.append(f"telemetry (beside a stalled subscriber): live subscriber got {live['telemetry_frames']} frames, "
                     f"{live['msgs_lost']} lost; closed loop |q| max {live['q_abs_max_mm']:.3g} mm, "
                     f"|u| max {live['u_abs_max_V']:.3g} V")
    if res["incidents"]:
        lines.append(f"left state active {len(res['incidents'])} times: "
                     + ", ".join(f"{i['state']} at {i['t_s']:.0f} s" for i in res["incidents"][:5]))
    mc = res["machine"]
    lines.append(f"machine: {mc['cpus']} cpus, load (1 min) mean {f(mc['load_1m_mean'], '.2f')}, "
                 f"max {f(mc['load_1m_max'], '.2f')}")
    lines.append(f"daemon state at the end: {res['daemon'].get('state_end')}")
    verdict = "PASSED" if res["passed"] else "FAILED: " + "; ".join(res["failures"])
    lines.append(f"INTERRUPTED (so far: {verdict})" if res["interrupted"] else verdict)
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the soak per ``args`` (from :func:`add_arguments`); write JSON; return the exit status."""
    from hil.cli import CLIError

    if args.watchdog_periods is not None and not 2 <= args.watchdog_periods <= 100_000:
        raise CLIError(f"--watchdog-periods: expected an integer in [2, 100000], got {args.watchdog_periods}")
    if args.out is not None:
        out = Path(args.out).resolve()
        out.mkdir(parents=True, exist_ok=True)
        keep = True
    else:
        out = Path(tempfile.mkdtemp(prefix="beamctl-soak-"))
        keep = False
    longest = f"ipc://{out}/estop"
    if len(longest) - len("ipc://") > IPC_PATH_MAX:
        raise CLIError(f"--out {str(out)!r}: expected a folder path of at most {IPC_PATH_MAX - 6} characters "
                       f"(ipc socket paths must fit 107 bytes), got {len(str(out))}")
    json_path = Path(args.json)
    prog = _Progress(not args.no_progress, args.minutes * 60.0)
    soak = _Soak(args, out, prog.log)

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old_term = signal.signal(signal.SIGTERM, on_term)
    try:
        try:
            soak.start()
            with prog:
                soak.soak(prog)
        except KeyboardInterrupt:
            soak.interrupted = True
            prog.log("soak: interrupted; tearing down and writing the report so far")
        except RuntimeError as exc:
            soak.ended_early = str(exc)
            prog.log(f"soak: {exc}")
        except Exception as exc:  # anything else (a socket error, ...): torn down and reported like the rest
            import traceback

            soak.ended_early = f"{type(exc).__name__}: {exc}"
            prog.log(f"soak: unexpected error, ending: {traceback.format_exc()}")
        finally:
            # the teardown must finish: a second Ctrl-C or SIGTERM does not cut it short (each step is bounded)
            old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            try:
                soak.stop()
            finally:
                signal.signal(signal.SIGINT, old_int)
    finally:
        signal.signal(signal.SIGTERM, old_term)
    res = soak.report()
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(res, indent=2, sort_keys=True, default=str))
    print(_summary(res))
    if not keep and res["passed"]:
        shutil.rmtree(out, ignore_errors=True)
        print(f"wrote {json_path}")
    else:
        print(f"wrote {json_path}; daemon log, stdout and stderr of both processes in {out}")
    if soak.interrupted:
        return 130
    if not res["passed"]:
        for reason in res["failures"]:
            print(f"FAILED: {reason}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m benchmarks.rig_soak ...``: the same as ``beamctl soak ...``."""
    from hil.cli import CLIError

    p = argparse.ArgumentParser(prog="beamctl soak", description=(__doc__ or "").strip().splitlines()[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except CLIError as exc:
        print(f"beamctl soak: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
