"""The test-rig daemon: rt_core embedded in a rig process, with lifecycle, commands, telemetry, watchdog,
recording and access control (docs/daemon.md).

:class:`RigDaemon` is the library; ``beamctl daemon --config rig.toml`` (or ``python -m hil.daemon``)
runs one as a process. Threads of one daemon:

- the **loop thread** (real time): :func:`hil._daemon_loop.daemon_loop`, compiled, GIL released,
  SCHED_FIFO when permitted. It owns the data socket (PAIR, connected to the plant) from configure
  to shutdown; while the lifecycle is not *active* it answers every sensor frame with 0 V. It leaves
  the compiled code only to swap controllers at a cycle boundary.
- the **command thread**: the REP socket; JSON requests, validated, one at a time, always answered.
- the **monitor thread**, at the telemetry rate: faults raised by the loop -> state *error*;
  telemetry and events on the PUB socket (non-blocking, dropped at the high-water mark); rows from
  the loop's ring to the HDF5 recording (:mod:`hil.recording`); signal-requested shutdown.

Inputs cross into the loop only through word-sized slots of its control arrays, read at cycle
boundaries; nothing on the loop's path waits for another thread. Not real-time safe: everything in
this module except what runs inside :func:`~hil._daemon_loop.daemon_loop`.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
import signal
import sys
import threading
import time
from collections import deque
from datetime import datetime, timezone
from enum import Enum
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import zmq

from hil import _kernel as K
from hil._daemon_loop import (BLOCK_RCVTIMEO_MS, N_DCTL, N_DPAR, DCtl, DPar, Fault, LoopExit, daemon_loop)
from hil.daemon_config import DaemonConfig, DaemonConfigError, load_daemon_config
from rt_core.artifact import ArtifactError, ControllerArtifact
from rt_core.controller import Controller
from rt_core.loop import Counter, Ctl, LoopStats
from rt_core.protocol import actuator_buffer, sensor_buffer
from rt_core.rt_hygiene import HygieneReport, apply_rt_hygiene

__all__ = ["RigDaemon", "DaemonState", "DaemonError", "COMMANDS", "ALLOWED", "TELEMETRY_TOPIC", "EVENT_TOPIC",
           "add_daemon_arguments", "daemon_main",
           "RING_ROWS", "MAX_REQUEST_BYTES", "main"]

#: rows of the ring between the loop and the monitor thread (13 s at 5 kHz)
RING_ROWS = 1 << 16
#: requests longer than this are refused by libzmq (ZMQ_MAXMSGSIZE: the peer is disconnected), bytes
MAX_REQUEST_BYTES = 65536
#: command socket poll period (shutdown is seen within it), ms
COMMAND_POLL_MS = 100
#: how long load_controller waits for the loop to reach a cycle boundary (the loop's blocking receive
#: returns within BLOCK_RCVTIMEO_MS = 1 ms, so this only bounds a wedged loop), s
SWAP_TIMEOUT_S = 2.0
#: how long shutdown waits for the loop thread, s
JOIN_TIMEOUT_S = 5.0
#: Ts of a new controller must equal the running one to this relative tolerance (both come from
#: float64 artifacts written as 1/f_s; a different rate would be a different plant clock)
TS_REL_TOL = 1e-9
#: counters are logged at this period, s
COUNTER_LOG_PERIOD_S = 10.0
TELEMETRY_TOPIC = b"telemetry"
EVENT_TOPIC = b"event"
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class DaemonError(RuntimeError):
    """A command cannot be carried out (wrong state, a file outside the controller folder, ...)."""


class DaemonState(str, Enum):
    """Lifecycle states (ros2_control's, plus the latching emergency stop)."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    ERROR = "error"
    ESTOP = "estop"
    FINALIZED = "finalized"


S = DaemonState
_ANY = tuple(s for s in S if s is not S.FINALIZED)
#: command -> states in which it is accepted (any other state: an error reply, nothing changes)
ALLOWED: dict[str, tuple[DaemonState, ...]] = {
    "status": _ANY,
    "stats": _ANY,
    "configure": (S.UNCONFIGURED,),
    "activate": (S.INACTIVE,),
    "deactivate": (S.ACTIVE,),
    "estop": _ANY,  # always accepted (latched again when already latched): a safety command never fails
    "reset": (S.ERROR, S.ESTOP),
    "load_controller": (S.INACTIVE, S.ACTIVE),
    "set": (S.INACTIVE, S.ACTIVE),
    "record": (S.INACTIVE, S.ACTIVE, S.ERROR, S.ESTOP),
    "shutdown": _ANY,
}
_NUM = (int, float)
#: command -> argument -> (accepted JSON types, required, text of the accepted values)
COMMANDS: dict[str, dict[str, tuple[tuple[type, ...], bool, str]]] = {
    "status": {}, "stats": {}, "configure": {}, "activate": {}, "deactivate": {}, "estop": {}, "reset": {},
    "shutdown": {},
    "load_controller": {"path": ((str,), True, "a .npz path under controller_dir (relative to it or absolute)")},
    "set": {"u_limit_V": (_NUM, False, "a finite number in (0, u_limit_max_V] V"),
            "F_x_source": ((str,), False, '"measured" or "fixed"'),
            "F_x_fixed_N": (_NUM, False, "a finite number inside the plausible F_x range, N")},
    "record": {"action": ((str,), True, '"start" or "stop"'),
               "name": ((str,), False, "1-64 characters of A-Z a-z 0-9 _ . - (file name without .h5)")},
}


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {"ts": datetime.fromtimestamp(record.created, timezone.utc).isoformat(timespec="milliseconds"),
               "level": record.levelname.lower(), "event": record.getMessage()}
        out.update(getattr(record, "fields", {}))
        return json.dumps(out, default=str)


def _make_logger(cfg: DaemonConfig, name: str) -> logging.Logger:
    log = logging.getLogger(f"beamctl.daemon.{name}")
    log.propagate = False
    log.setLevel(cfg["log.level"].upper())
    for h in list(log.handlers):
        log.removeHandler(h)
        h.close()
    h: logging.Handler = logging.FileHandler(cfg["log.file"]) if cfg["log.file"] else logging.StreamHandler(sys.stderr)
    h.setFormatter(_JsonFormatter())
    log.addHandler(h)
    return log


def _reject_constant(name: str) -> float:
    raise ValueError(f"expected finite numbers, got {name}")


def _bumpless_state(old: Controller, x_old: np.ndarray, new: Controller, y: np.ndarray, F_x_N: float) -> np.ndarray:
    """The new controller's state whose output at the next sample matches the old one's (minimum norm).

    With the old controller's next output estimated as ``u = C_o(F) x_o + D_o(F) y`` (x_o: the state
    after the last step, y: the last measurement, held), the new state solves
    ``C_n(F) x_n = clip(u) - D_n(F) y`` in the least-squares, minimum-norm sense. The output at the
    first sample after the swap then differs from the old controller's by ``(D_n - D_o)(y_k+1 - y_k)``
    plus what the least-squares residual leaves (zero when ``C_n(F)`` has full row rank).
    """
    def cd(c: Controller, F: float) -> tuple[np.ndarray, np.ndarray]:
        Fc = min(max(F, c.artifact.F_x_min), c.artifact.F_x_max)  # the runtime clamps F_x
        _, _, C, D = c.artifact.discrete_at(Fc)                   # F_x's segment of a segmented artifact
        return C, D

    C_o, D_o = cd(old, F_x_N)
    u = np.clip(C_o @ x_old + D_o @ y, -new.u_limit_V, new.u_limit_V)
    C_n, D_n = cd(new, F_x_N)
    x_n, *_ = np.linalg.lstsq(C_n, u - D_n @ y, rcond=None)
    return x_n if np.all(np.isfinite(x_n)) else np.zeros(new.artifact.n_states)


class RigDaemon:
    """The runtime embedded in a rig process: lifecycle, command and telemetry sockets, watchdog, recording.

    Parameters
    ----------
    config
        A :class:`~hil.daemon_config.DaemonConfig`, a ``rig.toml`` path, a mapping of the same
        structure, or ``None`` (every default).

    Examples
    --------
    >>> d = RigDaemon({"endpoints": {"data": "ipc:///tmp/plant"}}).start()  # doctest: +SKIP
    >>> d.configure(); d.activate()                                           # doctest: +SKIP
    >>> d.status()["state"]                                                   # doctest: +SKIP
    'active'
    >>> d.shutdown()                                                          # doctest: +SKIP

    Notes
    -----
    Every public method may be called from any thread (they take one lock); the same requests
    arrive as JSON on the command socket (:meth:`handle_request`). Not real-time safe.
    """

    def __init__(self, config: DaemonConfig | str | Path | Mapping[str, Any] | None = None) -> None:
        self.cfg = config if isinstance(config, DaemonConfig) else load_daemon_config(config)
        self.log = _make_logger(self.cfg, str(id(self)))
        self.state = S.UNCONFIGURED
        self._lock = threading.RLock()
        self._events: deque[dict[str, Any]] = deque(maxlen=1000)
        self._ctx: zmq.Context | None = None
        self._auth: Any = None
        self._cmd: zmq.Socket | None = None
        self._pub: zmq.Socket | None = None
        self._data: zmq.Socket | None = None
        self._threads: list[threading.Thread] = []
        self._loop_thread: threading.Thread | None = None
        self._finalized = threading.Event()
        self._shutdown_requested: str | None = None
        self._ctrl: Controller | None = None
        self._pending: Controller | None = None
        self._swap_done = threading.Event()
        self._swap_info: dict[str, Any] = {}
        self._swaps: list[float] = []
        self._recorder: Any = None
        self._rec_next = 0
        self._rec_info: dict[str, Any] = {}
        self._rec_last_flush = 0.0
        self._loop_error: BaseException | None = None
        self._hygiene: HygieneReport | None = None
        self._fault_seen = 0
        self._overruns_seen = 0
        self._fault_info: dict[str, Any] | None = None
        self.counters = {"requests": 0, "rejected_requests": 0, "telemetry_sent": 0, "telemetry_dropped": 0,
                         "events_sent": 0, "lost_rows": 0, "telemetry_send_max_us": 0.0}
        self.command_endpoint = ""
        self.telemetry_endpoint = ""
        self._t_start = time.monotonic()
        self._u_limit_max_V = 0.0
        self._paths: dict[int, str] = {}  # id(controller) -> the file it came from
        self._closed = threading.Event()
        # the loop's arrays exist from the start so that status/stats read zeros before configure
        self.stats = LoopStats(bin_ns=self.cfg["realtime.hist_bin_ns"], n_bins=self.cfg["realtime.hist_bins"])
        self.ctl = np.zeros(N_DCTL, dtype=np.int64)
        self.fpar = np.zeros(N_DPAR, dtype=np.float64)

    # -- start / stop ----------------------------------------------------------------
    def start(self) -> "RigDaemon":
        """Bind the command and telemetry sockets (CurveZMQ when configured) and start the threads.

        Returns
        -------
        RigDaemon
            ``self``, state *unconfigured*.

        Raises
        ------
        DaemonConfigError
            The key files are missing or unusable.
        zmq.ZMQError
            An endpoint cannot be bound (in use, bad address).
        """
        cfg = self.cfg
        self._ctx = zmq.Context()
        try:
            self._cmd = self._ctx.socket(zmq.REP)
            self._pub = self._ctx.socket(zmq.PUB)
            if cfg.curve_enabled:
                self._setup_curve()
            self._cmd.setsockopt(zmq.LINGER, 0)
            self._cmd.setsockopt(zmq.MAXMSGSIZE, MAX_REQUEST_BYTES)
            self._pub.setsockopt(zmq.LINGER, 0)
            self._pub.setsockopt(zmq.SNDHWM, cfg["telemetry.hwm"])
            self._cmd.bind(cfg["endpoints.command"])
            self._pub.bind(cfg["endpoints.telemetry"])
            self.command_endpoint = self._cmd.getsockopt_string(zmq.LAST_ENDPOINT)
            self.telemetry_endpoint = self._pub.getsockopt_string(zmq.LAST_ENDPOINT)
        except BaseException:
            self._close_sockets()
            raise
        for target, name in ((self._command_main, "daemon-command"), (self._monitor_main, "daemon-monitor")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        self._log("info", "started", command=self.command_endpoint, telemetry=self.telemetry_endpoint,
                  curve=cfg.curve_enabled, config=str(cfg.source) if cfg.source else None)
        return self

    def _setup_curve(self) -> None:
        import zmq.auth
        from zmq.auth.thread import ThreadAuthenticator

        key_file = Path(self.cfg["access.server_secret_key"])
        keys_dir = Path(self.cfg["access.authorized_keys_dir"])
        if not key_file.is_file():
            raise DaemonConfigError(f"access.server_secret_key: expected a zmq.auth .key_secret file, "
                                    f"{str(key_file)!r} does not exist")
        if not keys_dir.is_dir() or not any(keys_dir.glob("*.key")):
            raise DaemonConfigError(f"access.authorized_keys_dir: expected a folder with at least one client public "
                                    f"key (*.key), got none in {str(keys_dir)!r}")
        try:
            public, secret = zmq.auth.load_certificate(key_file)
        except (ValueError, OSError) as exc:
            raise DaemonConfigError(f"access.server_secret_key: expected a zmq.auth certificate, got: {exc}") from exc
        if secret is None:
            raise DaemonConfigError(f"access.server_secret_key: expected a secret key file (.key_secret), "
                                    f"{str(key_file)!r} holds only a public key")
        self._auth = ThreadAuthenticator(self._ctx)
        self._auth.start()
        self._auth.configure_curve(domain="*", location=str(keys_dir))
        for s in (self._cmd, self._pub):
            s.curve_secretkey = secret
            s.curve_publickey = public
            s.curve_server = True

    def install_signal_handlers(self) -> None:
        """SIGTERM and SIGINT: 0 V at once, then a graceful shutdown (recording closed). Main thread only."""
        def on_signal(signum: int, frame: Any) -> None:
            # no lock here (the main thread may hold it): word writes only, the monitor does the rest
            self.ctl[DCtl.ACTIVE] = 0
            self.ctl[DCtl.WD_ARMED] = 0
            self._shutdown_requested = signal.Signals(signum).name

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the daemon is finalized (True) or the timeout passed (False)."""
        if timeout_s is None:
            while not self._closed.wait(0.2):  # short waits so that signal handlers run
                pass
            return True
        return self._closed.wait(timeout_s)

    def __enter__(self) -> "RigDaemon":
        return self.start() if self._ctx is None else self

    def __exit__(self, *exc: Any) -> None:
        if self.state is not S.FINALIZED:
            self.shutdown()

    # -- logging and events ----------------------------------------------------------
    def _log(self, level: str, event: str, **fields: Any) -> None:
        getattr(self.log, level)(event, extra={"fields": fields})

    def _event(self, event: str, level: str = "info", **fields: Any) -> None:
        """Log an event and queue it for the telemetry socket (published by the monitor thread)."""
        self._log(level, event, **fields)
        self._events.append({"event": event, "t_wall": time.time(), "state": self.state.value, **fields})

    def _transition(self, to: DaemonState, cause: str, **fields: Any) -> None:
        frm = self.state
        self.state = to
        self._event("transition", **{"from": frm.value, "to": to.value, "cause": cause, **fields})

    # -- lifecycle -------------------------------------------------------------------
    def _require(self, cmd: str) -> None:
        if self.state not in ALLOWED[cmd]:
            raise DaemonError(f"{cmd}: not allowed in state {self.state.value!r}; allowed in "
                              f"{[s.value for s in ALLOWED[cmd]]}")

    def configure(self) -> dict[str, Any]:
        """unconfigured -> inactive: load and check the artifact, warm the JIT, connect to the plant, start the loop.

        Returns
        -------
        dict
            The controller's description.

        Raises
        ------
        DaemonError, ArtifactError, FileNotFoundError, ValueError
            Wrong state, or the artifact is missing, invalid or not 2-in/2-out; the state is unchanged.
        """
        from hil.experiments import passive_artifact

        with self._lock:
            self._require("configure")
            cfg = self.cfg
            u_lim = cfg["actuator.u_limit_V"] or None
            ctrl = Controller.from_artifact(cfg.controller_path, u_limit_V=u_lim)
            self._check_controller(ctrl, None)
            self._u_limit_max_V = cfg["actuator.u_limit_max_V"] or ctrl.u_limit_V
            if ctrl.u_limit_V > self._u_limit_max_V:
                raise ValueError(f"actuator.u_limit_V: expected <= u_limit_max_V = {self._u_limit_max_V} V, "
                                 f"got {ctrl.u_limit_V} V")
            a = ctrl.artifact
            zero = Controller(passive_artifact(u_limit_V=ctrl.u_limit_V))
            self._ctrl, self._zero = ctrl, zero
            self._paths[id(ctrl)] = str(cfg.controller_path.resolve())
            ctl, fpar = self.ctl, self.fpar
            ctl[:] = 0
            ctl[Ctl.BUDGET_NS] = int(cfg["overrun.budget_us"] * 1e3)
            ctl[Ctl.BIN_NS] = cfg["realtime.hist_bin_ns"]
            ctl[DCtl.WD_TIMEOUT_NS] = int(round(cfg["watchdog.timeout_periods"] * a.Ts * 1e9))
            ctl[DCtl.HALT_ON_OVERRUN] = int(cfg["overrun.policy"] == "halt")
            ctl[DCtl.CONSEC_LIMIT] = cfg["overrun.consecutive"]
            ctl[DCtl.SWAP_SEQ] = -1
            ctl[DCtl.T0_NS] = time.monotonic_ns()
            fpar[DPar.FX_FIXED_N] = cfg["scheduling.F_x_fixed_N"]
            fpar[DPar.FX_PLAUS_MIN_N] = cfg["scheduling.F_x_plausible_min_N"]
            fpar[DPar.FX_PLAUS_MAX_N] = cfg["scheduling.F_x_plausible_max_N"]
            fpar[DPar.Q_MM_PER_V] = cfg["telemetry.q_mm_per_V"]
            ctl[DCtl.FX_FIXED] = int(cfg["scheduling.F_x_source"] == "fixed")
            self.stats.reset()
            self._fring = np.full((RING_ROWS, K.N_FCOLS), np.nan)
            self._iring = np.zeros((RING_ROWS, K.N_ICOLS), np.int64)
            self._bufs = (*sensor_buffer(), *actuator_buffer())
            self._y, self._u, self._ts = np.zeros(2), np.zeros(2), np.zeros(2, np.int64)
            t0 = time.monotonic()
            ctl[Ctl.STOP] = 1  # compile now: with STOP set the loop returns without touching a socket
            daemon_loop(0, *self._loop_args()[1:])
            ctl[Ctl.STOP] = 0
            self.stats.reset()
            jit_s = time.monotonic() - t0
            assert self._ctx is not None
            data = self._ctx.socket(zmq.PAIR)
            data.setsockopt(zmq.LINGER, 0)
            data.setsockopt(zmq.RCVTIMEO, BLOCK_RCVTIMEO_MS)
            data.connect(cfg["endpoints.data"])
            self._data = data
            self._loop_error = None
            self._loop_thread = threading.Thread(target=self._loop_main, name="daemon-loop", daemon=True)
            self._loop_thread.start()
            info = self._controller_info(ctrl)
            self._transition(S.INACTIVE, "configure", controller=info, jit_s=round(jit_s, 3),
                             data=cfg["endpoints.data"])
            return {"controller": info, "jit_s": jit_s}

    def activate(self) -> dict[str, Any]:
        """inactive -> active: controller state zeroed, watchdog armed, overrun grace started, outputs live."""
        with self._lock:
            self._require("activate")
            assert self._ctrl is not None
            ctl = self.ctl
            self._ctrl.reset()  # the loop does not read the state while not active
            ctl[DCtl.FAULT] = 0
            ctl[DCtl.CONSEC] = 0
            now = time.monotonic_ns()
            ctl[DCtl.GRACE_UNTIL_NS] = now + int(self.cfg["overrun.grace_s"] * 1e9)
            ctl[DCtl.T_ARMED_NS] = now
            self._fault_seen = 0
            ctl[DCtl.WD_ARMED] = 1
            ctl[DCtl.ACTIVE] = 1
            self._transition(S.ACTIVE, "activate")
            return {}

    def deactivate(self) -> dict[str, Any]:
        """active -> inactive: 0 V from the next sensor frame on, watchdog disarmed."""
        with self._lock:
            self._require("deactivate")
            self._zero_outputs()
            self._transition(S.INACTIVE, "deactivate")
            return {}

    def _zero_outputs(self) -> None:
        self.ctl[DCtl.ACTIVE] = 0
        self.ctl[DCtl.WD_ARMED] = 0

    def estop(self) -> dict[str, Any]:
        """Any -> estop (latched): 0 V from the next sensor frame on (set before taking the lock); needs reset."""
        self._zero_outputs()
        with self._lock:
            self._require("estop")
            if self.state is not S.ESTOP:
                self._transition(S.ESTOP, "estop", level_hint="warning")
            return {}

    def reset(self) -> dict[str, Any]:
        """error | estop -> inactive (unconfigured when never configured or the loop has died)."""
        with self._lock:
            self._require("reset")
            self._zero_outputs()
            self.ctl[DCtl.FAULT] = 0
            self._fault_seen = 0
            self._fault_info = None
            alive = self._loop_thread is not None and self._loop_thread.is_alive()
            if not alive and self._loop_thread is not None:
                self._stop_loop()
            self._transition(S.INACTIVE if alive else S.UNCONFIGURED, "reset")
            return {}

    def load_controller(self, path: str) -> dict[str, Any]:
        """Load, validate and swap in a controller at a cycle boundary, bumpless (see :func:`_bumpless_state`).

        Parameters
        ----------
        path
            A ``.npz`` artifact under ``controller_dir`` (relative to it, or absolute). Artifacts are
            read with ``allow_pickle=False`` (:meth:`ControllerArtifact.load`).

        Returns
        -------
        dict
            The new controller, the seq of the last frame answered by the old one, the swap duration.

        Raises
        ------
        DaemonError
            Wrong state, a path outside ``controller_dir``, not a ``.npz`` file, a wedged loop.
        ArtifactError, FileNotFoundError, ValueError
            The artifact is invalid, missing, or does not fit (n_y, n_u, Ts, u limit).
        """
        with self._lock:
            self._require("load_controller")
            root = self.cfg.controller_dir
            p = Path(path)
            resolved = (p if p.is_absolute() else root / p).resolve()
            if not resolved.is_relative_to(root):
                raise DaemonError(f"load_controller: expected a file under controller_dir {str(root)!r}, got "
                                  f"{str(resolved)!r}")
            if resolved.suffix != ".npz":
                raise DaemonError(f"load_controller: expected a .npz artifact, got {resolved.name!r}")
            if not resolved.is_file():
                raise FileNotFoundError(f"load_controller: expected an artifact at {str(resolved)!r}, none there")
            assert self._ctrl is not None
            new = Controller(ControllerArtifact.load(resolved), u_limit_V=self._ctrl.u_limit_V)
            self._check_controller(new, self._ctrl)
            self._paths[id(new)] = str(resolved)
            self._pending = new
            self._swap_done.clear()
            self.ctl[DCtl.SWAP] = 1
            if not self._swap_done.wait(SWAP_TIMEOUT_S):
                self.ctl[DCtl.SWAP] = 0
                self._pending = None
                raise DaemonError(f"load_controller: expected the loop at a cycle boundary within {SWAP_TIMEOUT_S} s, "
                                  f"it did not get there (loop alive: {self._loop_alive()})")
            info = {"controller": self._controller_info(new), **self._swap_info}
            self._event("controller_swapped", **info)
            return info

    def _check_controller(self, ctrl: Controller, current: Controller | None) -> None:
        a = ctrl.artifact
        if a.n_y != 2 or a.n_u != 2:
            raise ValueError(f"controller: expected n_y = n_u = 2 (the frame layout), got n_y={a.n_y}, n_u={a.n_u}")
        if current is not None and abs(a.Ts - current.Ts) > TS_REL_TOL * current.Ts:
            raise ValueError(f"controller: expected Ts = {current.Ts} s (the running rate), got {a.Ts} s")

    def _controller_info(self, ctrl: Controller) -> dict[str, Any]:
        a = ctrl.artifact
        return {"path": self._paths.get(id(ctrl)), "sha256": a.sha256,
                "n_states": a.n_states, "Ts_s": a.Ts, "F_x_range_N": [a.F_x_min, a.F_x_max],
                "u_limit_V": ctrl.u_limit_V, "gamma": a.gamma}

    def set(self, u_limit_V: float | None = None, F_x_source: str | None = None,
            F_x_fixed_N: float | None = None) -> dict[str, Any]:
        """Change the actuator limit and/or the scheduling source; takes effect at the next cycle.

        Parameters
        ----------
        u_limit_V
            New symmetric output limit, in (0, ``actuator.u_limit_max_V``], V.
        F_x_source
            ``"measured"`` or ``"fixed"``.
        F_x_fixed_N
            F_x used while the source is fixed, inside the plausible range, N.

        Raises
        ------
        DaemonError, ValueError
            Wrong state, nothing to set, a value outside its range; nothing is changed.
        """
        with self._lock:
            self._require("set")
            if u_limit_V is None and F_x_source is None and F_x_fixed_N is None:
                raise ValueError("set: expected at least one of u_limit_V, F_x_source, F_x_fixed_N, got none")
            if u_limit_V is not None and not (math.isfinite(u_limit_V) and 0 < u_limit_V <= self._u_limit_max_V):
                raise ValueError(f"set u_limit_V: expected a finite number in (0, {self._u_limit_max_V}] V, "
                                 f"got {u_limit_V}")
            if F_x_source is not None and F_x_source not in ("measured", "fixed"):
                raise ValueError(f"set F_x_source: expected 'measured' or 'fixed', got {F_x_source!r}")
            lo, hi = self.fpar[DPar.FX_PLAUS_MIN_N], self.fpar[DPar.FX_PLAUS_MAX_N]
            if F_x_fixed_N is not None and not (math.isfinite(F_x_fixed_N) and lo <= F_x_fixed_N <= hi):
                raise ValueError(f"set F_x_fixed_N: expected a finite number in [{lo}, {hi}] N, got {F_x_fixed_N}")
            assert self._ctrl is not None
            if u_limit_V is not None:
                self._ctrl.lims[2] = float(u_limit_V)  # one aligned word, read by the next step
            if F_x_fixed_N is not None:
                self.fpar[DPar.FX_FIXED_N] = float(F_x_fixed_N)
            if F_x_source is not None:
                self.ctl[DCtl.FX_FIXED] = int(F_x_source == "fixed")
            out = self._settings()
            self._event("settings", **out)
            return out

    def _settings(self) -> dict[str, Any]:
        return {"u_limit_V": float(self._ctrl.lims[2]) if self._ctrl is not None else None,
                "u_limit_max_V": self._u_limit_max_V,
                "F_x_source": "fixed" if self.ctl[DCtl.FX_FIXED] else "measured",
                "F_x_fixed_N": float(self.fpar[DPar.FX_FIXED_N])}

    def record(self, action: str, name: str | None = None) -> dict[str, Any]:
        """Start or stop an HDF5 recording (layout of hil.recording) under ``recording.directory``.

        Parameters
        ----------
        action
            ``"start"`` or ``"stop"``.
        name
            File name without ``.h5`` (start only; default: a UTC timestamp). Existing files are not overwritten.
        """
        with self._lock:
            self._require("record")
            if action == "start":
                return self._record_start(name)
            if action == "stop":
                if name is not None:
                    raise ValueError("record stop: expected no name, got one")
                return self._record_stop("record_stop", complete=True)
            raise ValueError(f"record: expected action 'start' or 'stop', got {action!r}")

    def _record_start(self, name: str | None) -> dict[str, Any]:
        from hil.recording import RunRecorder

        if self._recorder is not None:
            raise DaemonError(f"record start: already recording to {self._rec_info['path']!r}; stop it first")
        name = name or datetime.now(timezone.utc).strftime("daemon-%Y%m%dT%H%M%S")
        if not _NAME_RE.match(name) or name in (".", ".."):
            raise ValueError(f"record start name: expected {COMMANDS['record']['name'][2]}, got {name!r}")
        path = Path(self.cfg["recording.directory"]) / f"{name}.h5"
        if path.exists():
            raise DaemonError(f"record start: expected a new file, {str(path)!r} exists")
        assert self._ctrl is not None
        a = self._ctrl.artifact
        f_s = 1.0 / a.Ts
        attrs = {"experiment": "daemon", "configuration": self.state.value, "transport": self.cfg["endpoints.data"]
                 .split("://")[0], "emulator_mode": "daemon", "recorder": "beamctl-daemon",
                 "controller": self._controller_info(self._ctrl)["path"] or "", "artifact_sha256": a.sha256,
                 "u_limit_V": self._ctrl.u_limit_V, "f_s_Hz": f_s, "endpoint": self.cfg["endpoints.data"],
                 "q_mm_per_V": self.cfg["telemetry.q_mm_per_V"], "daemon_config": self.cfg.to_dict(),
                 "flush_interval_s": self.cfg["recording.flush_interval_s"],
                 "row_flags": "4 missed budget, 16 saturated, 32 0 V (not active or fault), 64 F_x implausible"}
        flush_rows = max(1, int(round(self.cfg["recording.flush_interval_s"] * f_s)))
        self._recorder = RunRecorder(path, attrs, flush_rows=flush_rows)
        self._rec_next = int(self.ctl[DCtl.ROWS])
        self._rec_last_flush = time.monotonic()
        self._rec_info = {"path": str(path), "t_start": time.monotonic(), "first_row": self._rec_next}
        self._event("record_started", path=str(path), flush_rows=flush_rows)
        return {"path": str(path)}

    def _record_stop(self, reason: str, complete: bool) -> dict[str, Any]:
        if self._recorder is None:
            raise DaemonError("record stop: expected a recording in progress, none is")
        self._drain_ring()
        rec, self._recorder = self._recorder, None
        rec.close({"complete": complete, "stop_reason": reason, "counters": self._counter_summary(),
                   "wall_time_s": time.monotonic() - self._rec_info["t_start"]})
        info = {"path": self._rec_info["path"], "rows": rec.rows, "stop_reason": reason}
        self._event("record_stopped", **info)
        return info

    def shutdown(self, cause: str = "shutdown") -> dict[str, Any]:
        """Any -> finalized: 0 V, loop stopped, recording closed, sockets closed (the command reply goes first)."""
        self._zero_outputs()
        with self._lock:
            if self.state is S.FINALIZED:
                return {}
            self._stop_loop()
            if self._recorder is not None:
                self._record_stop("interrupted", complete=False)
            self._transition(S.FINALIZED, cause)
            self._log("info", "counters", **self._counter_summary())
        self._finalized.set()
        closer = threading.Thread(target=self._closer_main, name="daemon-closer", daemon=True)
        closer.start()
        if threading.current_thread() not in self._threads:
            self._closed.wait(JOIN_TIMEOUT_S * 2)
        return {}

    def _closer_main(self) -> None:
        """After shutdown: wait for the command and monitor threads to close their sockets, then the rest."""
        for th in self._threads:
            th.join(JOIN_TIMEOUT_S)
        self._close_sockets()
        self._closed.set()

    def _stop_loop(self) -> None:
        self.ctl[Ctl.STOP] = 1
        if self._loop_thread is not None:
            self._loop_thread.join(JOIN_TIMEOUT_S)
        if self._data is not None and not self._loop_alive():
            self._data.close(0)
            self._data = None

    def _close_sockets(self) -> None:
        for s in (self._cmd, self._pub, self._data):
            if s is not None and not s.closed:
                s.close(0)
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None

    def _loop_alive(self) -> bool:
        return self._loop_thread is not None and self._loop_thread.is_alive()

    # -- the loop thread ---------------------------------------------------------------
    def _loop_args(self) -> tuple:
        assert self._ctrl is not None and self._data is not None or self.ctl[Ctl.STOP] == 1
        mats, lims, x, work = self._ctrl.kernel_args
        zm, zl, zx, zw = self._zero.kernel_args
        raw_rx, rec_rx, raw_tx, rec_tx = self._bufs
        handle = self._data.underlying if self._data is not None else 0
        return (handle, mats, lims, x, work, zm, zl, zx, zw, self._y, self._u, raw_rx, rec_rx, raw_tx, rec_tx,
                self._ts, self.ctl, self.fpar, self.stats.stats, self.stats.hist_lat, self.stats.hist_comp,
                self._fring, self._iring)

    def _loop_main(self) -> None:
        cfg = self.cfg
        prio = cfg["realtime.fifo_priority"] or None
        cpus = cfg["realtime.cpus"] or None
        self._hygiene = apply_rt_hygiene(fifo_priority=prio, cpus=cpus, lock_memory=cfg["realtime.lock_memory"])
        try:
            while True:
                code = daemon_loop(*self._loop_args())
                if code == LoopExit.SWAP:
                    self._do_swap()
                    continue
                break
        except BaseException as exc:  # reported by the monitor as a fault; the thread must not die silently
            self._loop_error = exc
            self.ctl[DCtl.FAULT] = Fault.RECV_ERROR

    def _do_swap(self) -> None:
        """At a cycle boundary, in the loop thread: bumpless state, then the new controller is the one stepped."""
        t0 = time.monotonic_ns()
        new, old = self._pending, self._ctrl
        assert new is not None and old is not None
        if self.ctl[DCtl.ACTIVE]:
            y = np.array([self.fpar[DPar.LAST_Y0], self.fpar[DPar.LAST_Y1]])
            new.state = _bumpless_state(old, old.state_array, new, y, float(self.fpar[DPar.LAST_F]))
        self._ctrl = new
        self._pending = None
        self.ctl[DCtl.SWAP_SEQ] = self.stats.stats[Counter.LAST_SEQ]
        self.ctl[DCtl.SWAP] = 0
        dur_us = (time.monotonic_ns() - t0) / 1e3
        self._swaps.append(dur_us)
        self._swap_info = {"last_seq_old": int(self.ctl[DCtl.SWAP_SEQ]), "swap_us": dur_us,
                           "bumpless": bool(self.ctl[DCtl.ACTIVE])}
        self._swap_done.set()

    # -- the monitor thread -----------------------------------------------------------------
    def _monitor_main(self) -> None:
        period = 1.0 / self.cfg["telemetry.rate_Hz"]
        t_next = time.monotonic()
        t_counters = time.monotonic() + COUNTER_LOG_PERIOD_S
        while not self._finalized.is_set():
            try:
                if self._shutdown_requested:
                    self.shutdown(cause=f"signal {self._shutdown_requested}")
                    break
                self._check_faults()
                self._publish()
                if self._recorder is not None:
                    with self._lock:
                        if self._recorder is not None:
                            self._drain_ring()
                if time.monotonic() >= t_counters:
                    t_counters += COUNTER_LOG_PERIOD_S
                    self._log("info", "counters", **self._counter_summary())
            except Exception as exc:  # the monitor must keep running; what failed is logged
                self._log("error", "monitor_error", error=f"{type(exc).__name__}: {exc}")
            t_next += period
            delay = t_next - time.monotonic()
            if delay < 0:
                t_next = time.monotonic()
                delay = 0.0
            self._finalized.wait(delay)
        self._close_pub()

    def _close_pub(self) -> None:
        if self._pub is not None and not self._pub.closed:
            self._publish()
            self._pub.close(0)

    def _check_faults(self) -> None:
        ctl = self.ctl
        fault = int(ctl[DCtl.FAULT])
        if fault and fault != self._fault_seen:
            with self._lock:
                self._fault_seen = fault
                info: dict[str, Any] = {"fault": Fault(fault).name.lower()}
                if fault == Fault.WATCHDOG:
                    info.update(t_last_rx_ns=int(ctl[DCtl.T_LAST_RX_NS]), t_trip_ns=int(ctl[DCtl.T_TRIP_NS]),
                                reaction_us=(ctl[DCtl.T_TRIP_NS] - max(ctl[DCtl.T_LAST_RX_NS], ctl[DCtl.T_ARMED_NS]))
                                / 1e3, timeout_us=ctl[DCtl.WD_TIMEOUT_NS] / 1e3)
                if fault == Fault.RECV_ERROR and self._loop_error is not None:
                    info["error"] = f"{type(self._loop_error).__name__}: {self._loop_error}"
                self._fault_info = info
                self._event("fault", level="error", **info)
                if self.state in (S.ACTIVE, S.INACTIVE):
                    self._transition(S.ERROR, info["fault"])
        ovr = int(ctl[DCtl.OVERRUNS])
        if ovr != self._overruns_seen:
            self._overruns_seen = ovr
            if self.cfg["overrun.policy"] == "warn":
                self._event("overrun", level="warning", overruns=ovr, consecutive=self.cfg["overrun.consecutive"],
                            consec_max=int(ctl[DCtl.CONSEC_MAX]))

    def _drain_ring(self) -> None:
        rows = int(self.ctl[DCtl.ROWS])
        nxt = self._rec_next
        if rows - nxt > RING_ROWS:  # the writer fell behind by more than the ring: those rows are gone
            self.counters["lost_rows"] += rows - RING_ROWS - nxt
            nxt = rows - RING_ROWS
        while nxt < rows:
            lo = nxt % RING_ROWS
            hi = min(lo + (rows - nxt), RING_ROWS)
            self._recorder.append(self._fring[lo:hi], self._iring[lo:hi])
            nxt += hi - lo
        self._rec_next = nxt
        now = time.monotonic()
        if now - self._rec_last_flush >= self.cfg["recording.flush_interval_s"]:
            self._recorder.flush()
            self._rec_last_flush = now

    def _send(self, topic: bytes, obj: dict[str, Any]) -> bool:
        assert self._pub is not None
        t0 = time.perf_counter()
        try:
            self._pub.send_multipart([topic, json.dumps(obj, default=float).encode()], flags=zmq.NOBLOCK)
            ok = True
        except zmq.Again:
            ok = False
        dt = (time.perf_counter() - t0) * 1e6
        if dt > self.counters["telemetry_send_max_us"]:
            self.counters["telemetry_send_max_us"] = dt
        return ok

    def _publish(self) -> None:
        if self._pub is None or self._pub.closed:
            return
        while self._events:
            if self._send(EVENT_TOPIC, self._events.popleft()):
                self.counters["events_sent"] += 1
        frame = self.telemetry_frame()
        if self._send(TELEMETRY_TOPIC, frame):
            self.counters["telemetry_sent"] += 1
        else:
            self.counters["telemetry_dropped"] += 1

    def telemetry_frame(self) -> dict[str, Any]:
        """The latest row of the loop with the state and counters (the telemetry frame, docs/daemon.md)."""
        rows = int(self.ctl[DCtl.ROWS])
        out: dict[str, Any] = {"state": self.state.value, "rows": rows}
        if rows > 0:
            k = (rows - 1) % RING_ROWS
            r, i = self._fring[k], self._iring[k]
            out.update(t_s=float(r[K.C_T]), seq=int(self.stats.stats[Counter.LAST_SEQ]), F_x_N=_num(r[K.C_FM]),
                       y_V=[_num(r[K.C_Y0]), _num(r[K.C_Y1])], u_V=[_num(r[K.C_U0]), _num(r[K.C_U1])],
                       q_mm=[_num(r[K.C_Q0]), _num(r[K.C_Q1])], status=int(i[K.I_STATUS]), flags=int(i[K.I_FLAGS]))
        out["counters"] = self._counter_summary()
        return out

    def _counter_summary(self) -> dict[str, Any]:
        s, c = self.stats.stats, self.ctl
        cycles = int(s[Counter.CYCLES])
        return {"cycles": cycles, "misses": int(s[Counter.MISSES]),
                "miss_rate": int(s[Counter.MISSES]) / cycles if cycles else 0.0,
                "malformed": int(s[Counter.MALFORMED]) + int(c[DCtl.FX_IMPLAUSIBLE]),
                "fx_implausible": int(c[DCtl.FX_IMPLAUSIBLE]), "dropped": int(s[Counter.DROPPED]),
                "seq_gaps": int(s[Counter.SEQ_GAPS]), "overruns": int(c[DCtl.OVERRUNS]),
                "consec_max": int(c[DCtl.CONSEC_MAX]), "watchdog_trips": int(c[DCtl.WD_TRIPS]),
                "sensor_faults": int(c[DCtl.SENSOR_FAULTS]),
                "zero_answers": int(c[DCtl.ZERO_ANSWERS]), "swaps": len(self._swaps), **self.counters}

    # -- queries ----------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """State, fault, controller, settings, recording, counters."""
        with self._lock:
            return {"fault": self._fault_info, "uptime_s": time.monotonic() - self._t_start,
                    "controller": self._controller_info(self._ctrl) if self._ctrl is not None else None,
                    "settings": self._settings(), "loop_alive": self._loop_alive(),
                    "recording": self._rec_info.get("path") if self._recorder is not None else None,
                    "endpoints": {"command": self.command_endpoint, "telemetry": self.telemetry_endpoint,
                                  "data": self.cfg["endpoints.data"]},
                    "counters": self._counter_summary()}

    def stats_snapshot(self) -> dict[str, Any]:
        """rt_core's loop snapshot, the daemon's counters, the watchdog, swaps and the histograms (non-empty bins)."""
        snap = self.stats.snapshot()
        c = self.ctl
        hist = {name: [[int(b), int(n)] for b, n in zip(np.flatnonzero(h), h[np.flatnonzero(h)])]
                for name, h in (("latency", self.stats.hist_lat.copy()), ("compute", self.stats.hist_comp.copy()))}
        return {"loop": {k: _num(v) if isinstance(v, float) else v for k, v in snap.items()},
                "daemon": self._counter_summary(),
                "watchdog": {"timeout_us": c[DCtl.WD_TIMEOUT_NS] / 1e3, "trips": int(c[DCtl.WD_TRIPS]),
                             "t_last_rx_ns": int(c[DCtl.T_LAST_RX_NS]), "t_trip_ns": int(c[DCtl.T_TRIP_NS])},
                "swaps_us": list(self._swaps), "swap_last_seq_old": int(c[DCtl.SWAP_SEQ]),
                "histograms": {"bin_ns": self.stats.bin_ns, **hist},
                "hygiene": self._hygiene.as_dict() if self._hygiene is not None else None}

    # -- requests ---------------------------------------------------------------------
    def handle_request(self, raw: bytes | str | Mapping[str, Any]) -> dict[str, Any]:
        """Validate and carry out one request; always returns a reply, never raises.

        Parameters
        ----------
        raw
            JSON text (bytes or str) or an already decoded mapping: ``{"cmd": NAME, ...arguments}``.

        Returns
        -------
        dict
            ``{"ok": true, "state": ..., ...}`` or ``{"ok": false, "state": ..., "error": ...}``;
            an invalid request changes nothing.
        """
        self.counters["requests"] += 1
        try:
            req = self._parse(raw)
            cmd = req.pop("cmd")
            result = self._dispatch(cmd, req)
            return {"ok": True, "state": self.state.value, **result}
        except (DaemonError, DaemonConfigError, ArtifactError, ValueError, TypeError, FileNotFoundError,
                OSError) as exc:
            self.counters["rejected_requests"] += 1
            self._log("debug", "request_rejected", error=str(exc))
            return {"ok": False, "state": self.state.value, "error": str(exc)}
        except Exception as exc:  # never crash on a request; log what happened
            self.counters["rejected_requests"] += 1
            self._log("error", "request_failed", error=f"{type(exc).__name__}: {exc}")
            return {"ok": False, "state": self.state.value, "error": f"internal error: {type(exc).__name__}: {exc}"}

    @staticmethod
    def _parse(raw: bytes | str | Mapping[str, Any]) -> dict[str, Any]:
        if isinstance(raw, Mapping):
            req = dict(raw)
        else:
            try:
                text = raw.decode("utf-8") if isinstance(raw, (bytes, bytearray, memoryview)) else raw
                text = bytes(text).decode("utf-8") if isinstance(text, memoryview) else text
            except UnicodeDecodeError as exc:
                raise ValueError(f"request: expected UTF-8 JSON text, got undecodable bytes ({exc.reason})") from None
            try:
                req = json.loads(text, parse_constant=_reject_constant)
            except RecursionError:
                raise ValueError("request: expected a JSON object, got JSON nested too deeply") from None
            except ValueError as exc:
                raise ValueError(f"request: expected a JSON object, got invalid JSON ({exc})") from None
        if not isinstance(req, dict):
            raise ValueError(f"request: expected a JSON object {{\"cmd\": ...}}, got {type(req).__name__}")
        cmd = req.get("cmd")
        if not isinstance(cmd, str):
            raise ValueError(f"request: expected \"cmd\" as a string, got {cmd!r:.60}")
        if cmd not in COMMANDS:
            raise ValueError(f"cmd: unknown command {cmd!r:.60}; expected one of {sorted(COMMANDS)}")
        spec = COMMANDS[cmd]
        for key, val in req.items():
            if key == "cmd":
                continue
            if key not in spec:
                raise ValueError(f"{cmd}: unknown argument {key!r:.60}; expected "
                                 f"{sorted(spec) if spec else 'no arguments'}")
            kinds, _, accepted = spec[key]
            if isinstance(val, bool) or not isinstance(val, kinds):
                raise ValueError(f"{cmd} {key}: expected {accepted}, got {type(val).__name__} {val!r:.60}")
        for key, (_, required, accepted) in spec.items():
            if required and key not in req:
                raise ValueError(f"{cmd}: missing argument {key!r} ({accepted})")
        return req

    def _dispatch(self, cmd: str, args: dict[str, Any]) -> dict[str, Any]:
        if self.state not in ALLOWED[cmd]:
            raise DaemonError(f"{cmd}: not allowed in state {self.state.value!r}; allowed in "
                              f"{[s.value for s in ALLOWED[cmd]]}")
        if cmd == "status":
            return self.status()
        if cmd == "stats":
            return self.stats_snapshot()
        if cmd == "shutdown":
            return {}  # carried out by the command thread after the reply is sent
        fn = getattr(self, cmd)
        return fn(**args)

    def _command_main(self) -> None:
        sock = self._cmd
        assert sock is not None
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        while not self._finalized.is_set():
            try:
                if not poller.poll(COMMAND_POLL_MS):
                    continue
                msg = sock.recv(copy=True)
            except zmq.ZMQError as exc:
                if self._finalized.is_set() or exc.errno == zmq.ETERM:
                    break
                self._log("error", "command_socket_error", error=str(exc))
                continue
            reply = self.handle_request(msg)
            shutdown = reply.get("ok") and _is_cmd(msg, "shutdown")
            if shutdown:
                self.shutdown(cause="shutdown command")
                reply["state"] = self.state.value
            try:
                sock.send(json.dumps(reply, default=str).encode())
            except zmq.ZMQError as exc:
                self._log("error", "command_reply_failed", error=str(exc))
            if shutdown:
                break
        sock.close(0)


def _is_cmd(msg: bytes, name: str) -> bool:
    try:
        return json.loads(msg).get("cmd") == name
    except (ValueError, AttributeError):
        return False


def _num(v: float) -> float | None:
    """JSON has no NaN: not-a-number becomes null."""
    v = float(v)
    return v if math.isfinite(v) else None


# -- the process ----------------------------------------------------------------------

def add_daemon_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``beamctl daemon`` (also ``python -m hil.daemon``)."""
    p.add_argument("--config", required=True, metavar="rig.toml", help="daemon configuration (examples/rig.toml)")
    p.add_argument("--configure", action="store_true", help="configure at start (else wait for the command)")
    p.add_argument("--activate", action="store_true", help="configure and activate at start")


def daemon_main(args: argparse.Namespace) -> int:
    """Run a daemon process until shutdown or SIGTERM/SIGINT; prints one ``ready`` JSON line on stdout."""
    d = RigDaemon(args.config).start()
    d.install_signal_handlers()
    try:
        if args.configure or args.activate:
            d.configure()
        if args.activate:
            d.activate()
        sys.stdout.write(json.dumps({"event": "ready", "command": d.command_endpoint,
                                     "telemetry": d.telemetry_endpoint, "state": d.state.value}) + "\n")
        sys.stdout.flush()
        d.wait()
    finally:
        if d.state is not S.FINALIZED:
            d.shutdown(cause="exit")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.daemon --config rig.toml``: the same as ``beamctl daemon``."""
    p = argparse.ArgumentParser(prog="beamctl daemon", description=__doc__.strip().splitlines()[0])
    add_daemon_arguments(p)
    args = p.parse_args(argv)
    try:
        return daemon_main(args)
    except (DaemonConfigError, ArtifactError, FileNotFoundError, ValueError) as exc:
        print(f"beamctl daemon: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
