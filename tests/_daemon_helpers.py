"""Helpers for the daemon tests: a paced plant process, a daemon process, a command client.

The plant (``python tests/_daemon_helpers.py plant ...``) binds a PAIR socket like the emulator, waits
for the daemon's handshake, sends sensor frames at ``--rate`` Hz (absolute sleeps) for ``--duration`` s
with an optional malformed frame every ``--bad-every`` frames, collects every actuator frame, and
writes them (seq, u, status, arrival) to ``--out`` as .npz. Written with pyzmq and the Python codec
only, independent of the daemon's compiled loop.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import zmq

REPO = Path(__file__).resolve().parents[1]
#: bound on a daemon process becoming ready (import, JIT of the loop on a loaded 2-core machine), s
DAEMON_READY_TIMEOUT_S = 90.0
#: bound on one command round trip, ms
REQUEST_TIMEOUT_MS = 5000
#: kinds of bad frames the plant cycles through: a short frame, a wrong magic, a NaN, an implausible F_x,
#: an implausible y (1e300 V), a stale frame (sent time 50 ms ago), a replay (the previous frame again)
BAD_KINDS = ("size", "magic", "nan", "fx", "y", "old", "replay")


def toml_text(cfg: dict[str, Any]) -> str:
    """A rig.toml file from a two-level dict (hil.rig.config.to_toml)."""
    from hil.rig.config import to_toml

    return to_toml(cfg)


def base_config(tmp: Path, **tables: dict[str, Any]) -> dict[str, Any]:
    """A test configuration: ipc endpoints in ``tmp``, no memory locking, the log in ``tmp/daemon.log``."""
    cfg: dict[str, Any] = {
        "endpoints": {"data": f"ipc://{tmp}/plant", "command": f"ipc://{tmp}/cmd", "telemetry": f"ipc://{tmp}/tel",
                      "estop": f"ipc://{tmp}/estop"},
        "realtime": {"lock_memory": False},
        "recording": {"directory": str(tmp / "rec")},
        "log": {"file": str(tmp / "daemon.log"), "level": "info"},
        "watchdog": {"timeout_periods": 250},  # 50 ms: the Python plant's own hiccups must not trip it
    }
    for t, kv in tables.items():
        cfg.setdefault(t, {}).update(kv)
    return cfg


class Client:
    """A command client (REQ, relaxed so that a lost reply does not wedge it)."""

    def __init__(self, ctx: zmq.Context, endpoint: str, curve: tuple[bytes, bytes, bytes] | None = None,
                 timeout_ms: int = REQUEST_TIMEOUT_MS) -> None:
        self.timeout_ms = timeout_ms
        self.sock = ctx.socket(zmq.REQ)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.REQ_RELAXED, 1)
        self.sock.setsockopt(zmq.REQ_CORRELATE, 1)
        self.sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
        # a REQ socket whose only peer is gone or never completed its CurveZMQ handshake blocks in send()
        # forever (measured: a hung suite); with a send timeout it raises zmq.Again like a lost reply
        self.sock.setsockopt(zmq.SNDTIMEO, timeout_ms)
        if curve is not None:
            pub, sec, server_pub = curve
            self.sock.curve_publickey, self.sock.curve_secretkey, self.sock.curve_serverkey = pub, sec, server_pub
        self.sock.connect(endpoint)

    def raw(self, data: bytes, timeout_ms: int | None = None) -> dict[str, Any]:
        self.sock.send(data)
        if timeout_ms is not None:
            self.sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
        try:
            return json.loads(self.sock.recv())
        finally:
            if timeout_ms is not None:
                self.sock.setsockopt(zmq.RCVTIMEO, self.timeout_ms)

    def __call__(self, cmd: str, timeout_ms: int | None = None, **args: Any) -> dict[str, Any]:
        if cmd == "configure" and timeout_ms is None:
            timeout_ms = int(DAEMON_READY_TIMEOUT_S * 1000)  # configure compiles the loop
        return self.raw(json.dumps({"cmd": cmd, **args}).encode(), timeout_ms)

    def close(self) -> None:
        self.sock.close(0)


class DaemonProcess:
    """``python -m hil.rig --config FILE`` in its own process, with its ready line read."""

    def __init__(self, tmp: Path, cfg: dict[str, Any], *extra: str) -> None:
        self.cfg_path = tmp / "rig.toml"
        self.cfg_path.write_text(toml_text(cfg))
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self.stdout = open(tmp / "daemon.stdout", "w+")
        self.stderr_path = tmp / "daemon.stderr"
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.rig", "--config", str(self.cfg_path), *extra],
                                     stdout=self.stdout, stderr=open(self.stderr_path, "w"), cwd=REPO, env=env)
        self.ready: dict[str, Any] = {}
        t_end = time.monotonic() + DAEMON_READY_TIMEOUT_S
        while time.monotonic() < t_end and self.proc.poll() is None:
            self.stdout.seek(0)
            line = self.stdout.readline()
            if line.endswith("\n"):
                self.ready = json.loads(line)
                break
            time.sleep(0.05)
        if not self.ready:
            self.kill()
            raise RuntimeError(f"daemon: expected a ready line within {DAEMON_READY_TIMEOUT_S} s, got none; "
                               f"rc={self.proc.returncode}, stderr: {self.stderr_path.read_text()[-2000:]}")

    def terminate(self, timeout_s: float = 20.0) -> int:
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout_s)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


class PlantProcess:
    """The paced plant of this module in its own process."""

    def __init__(self, endpoint: str, out: Path, rate_hz: float = 5000.0, duration_s: float = 3.0,
                 bad_every: int = 0, y_amp_V: float = 0.01, freeze: str = "none", freeze_after_s: float = 0.0) -> None:
        self.out = out
        self.proc = subprocess.Popen([sys.executable, __file__, "plant", "--bind", endpoint, "--out", str(out),
                                      "--rate", str(rate_hz), "--duration", str(duration_s),
                                      "--bad-every", str(bad_every), "--y-amp", str(y_amp_V),
                                      "--freeze", freeze, "--freeze-after", str(freeze_after_s)],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        line = self.proc.stdout.readline()  # "bound" once the socket is bound
        if not line.startswith("bound"):
            raise RuntimeError(f"plant: expected 'bound', got {line!r}; stderr: {self.proc.stderr.read()}")

    def result(self, timeout_s: float = 60.0) -> dict[str, np.ndarray]:
        rc = self.proc.wait(timeout_s)
        if rc != 0:
            raise RuntimeError(f"plant: exit status {rc}; stderr: {self.proc.stderr.read()}")
        with np.load(self.out) as f:
            return {k: f[k] for k in f.files}

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def _bind_and_wait(endpoint: str) -> tuple[zmq.Context, zmq.Socket]:
    """Bind the plant's PAIR socket, print ``bound``, wait for the daemon's handshake."""
    from zmq.utils.monitor import recv_monitor_message

    ctx = zmq.Context()
    s = ctx.socket(zmq.PAIR)
    s.setsockopt(zmq.LINGER, 0)
    mon = s.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED)
    s.bind(endpoint)
    print("bound", flush=True)
    if not mon.poll(120_000):
        raise TimeoutError("plant: expected the daemon to connect within 120 s, it did not")
    recv_monitor_message(mon)
    s.disable_monitor()
    mon.close(0)
    return ctx, s


def activate_when_streaming(c: "Client", timeout_s: float = 15.0) -> dict[str, Any]:
    """``activate`` once the plant has streamed long enough (sensor.activate_after_stream_s); the reply."""
    t_end = time.monotonic() + timeout_s
    while True:
        r = c("activate")
        if r["ok"] or "streaming" not in r.get("error", "") or time.monotonic() > t_end:
            return r
        time.sleep(0.05)


def _plant_main(a: argparse.Namespace) -> int:
    sys.path.insert(0, str(REPO))
    from rt_core.protocol import SensorFrame, pack_sensor, unpack_actuator

    ctx, s = _bind_and_wait(a.bind)
    time.sleep(0.05)
    period = 1.0 / a.rate
    n = int(round(a.duration * a.rate))
    seqs, us, sts, t_arr, sent_ns = [], [], [], [], np.zeros(n, np.int64)
    t0 = time.monotonic()
    bad = 0
    unsent = 0
    prev = b""
    for k in range(n):
        t_k = t0 + k * period
        dt = t_k - time.monotonic()
        if dt > 0:
            time.sleep(dt)
        F_new = 2500.0 + 1000.0 * math.sin(2 * math.pi * 0.5 * k * period)
        y_new = (a.y_amp * math.sin(2 * math.pi * 7.0 * k * period), a.y_amp * math.cos(2 * math.pi * 5.0 * k * period))
        # a broken loop on demand: from --freeze-after on, the strain channel y or the load cell holds its value
        frozen = a.freeze != "none" and k * period >= a.freeze_after
        F = F if frozen and a.freeze == "F" else F_new
        y = (y[0], y_new[1]) if frozen and a.freeze == "y" else y_new
        frame = pack_sensor(SensorFrame(seq=k, t_send_ns=time.monotonic_ns(), F_x_N=F, y_V=y))
        good = frame
        if a.bad_every and k % a.bad_every == a.bad_every - 1:
            kind = BAD_KINDS[bad % len(BAD_KINDS)]
            bad += 1
            if kind == "size":
                frame = frame[:40]
            elif kind == "magic":
                frame = b"XXXX" + frame[4:]
            elif kind == "nan":
                frame = frame[:32] + struct.pack("<d", float("nan")) + frame[40:]
            elif kind == "fx":
                frame = frame[:24] + struct.pack("<d", 1e9) + frame[32:]
            elif kind == "y":
                frame = frame[:32] + struct.pack("<d", 1e300) + frame[40:]
            elif kind == "old":
                frame = frame[:16] + struct.pack("<q", time.monotonic_ns() - 50_000_000) + frame[24:]
            else:
                frame = prev  # the previous frame again: its seq repeats
        prev = good
        sent_ns[k] = time.monotonic_ns()
        try:
            s.send(frame, zmq.NOBLOCK)  # a plant never waits for its controller (a dead one fills the queue)
        except zmq.Again:
            unsent += 1
        while True:
            try:
                m = s.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            af = unpack_actuator(m) if len(m) == 64 else None
            if af is not None:
                seqs.append(af.seq)
                us.append(af.u_V)
                sts.append(af.status)
                t_arr.append(time.monotonic_ns())
    t_end = time.monotonic() + 0.2
    while time.monotonic() < t_end:
        if s.poll(20):
            af = unpack_actuator(s.recv())
            seqs.append(af.seq)
            us.append(af.u_V)
            sts.append(af.status)
            t_arr.append(time.monotonic_ns())
    np.savez(a.out, seq=np.array(seqs, np.int64), u=np.array(us, float).reshape(-1, 2),
             status=np.array(sts, np.int64), t_arrival_ns=np.array(t_arr, np.int64), sent_ns=sent_ns,
             n_sent=np.array(n), n_bad=np.array(bad), n_unsent=np.array(unsent), wall_s=np.array(time.monotonic() - t0))
    s.close(0)
    ctx.term()
    return 0


#: what the frame fuzzer sends, in proportion: valid frames keep the loop armed, the rest attack it
FUZZ_KINDS = ("valid", "valid", "valid", "replay", "reorder", "seq_huge", "seq_zero", "big", "subnormal", "nan",
              "flip", "size")


def _fuzz_main(a: argparse.Namespace) -> int:
    """Send ``--n`` mutated sensor frames as fast as the daemon answers; write counts and answers' extremes."""
    import random

    sys.path.insert(0, str(REPO))
    from rt_core.protocol import SensorFrame, pack_sensor, unpack_actuator

    rng = random.Random(a.seed)
    ctx, s = _bind_and_wait(a.bind)
    # valid frames first (paced at 5 kHz), so that the test can activate the daemon; counted like the rest
    print("streaming", flush=True)
    answered, u_max, nonfinite_u = 0, 0.0, 0
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < a.warmup:
        ph = 2 * math.pi * k / 5000.0  # varying signals: a constant y would be flagged as a frozen sensor
        s.send(pack_sensor(SensorFrame(seq=k, t_send_ns=time.monotonic_ns(), F_x_N=2500.0 + 100.0 * math.sin(ph),
                                       y_V=(0.01 * math.sin(7 * ph), 0.01 * math.cos(5 * ph)))))
        k += 1
        while s.poll(0):
            s.recv()
            answered += 1
        time.sleep(0.0002)
    seq = k + 10
    sent = {kind: 0 for kind in set(FUZZ_KINDS)}
    sent["warm_up"] = k
    prev, pending = b"", None
    big = (1e308, -1e308, 1.7976931348623157e308, 1e300, -1e300)
    sub = (5e-324, -5e-324, 2.2250738585072014e-308)

    def drain(block_ms: int = 0) -> None:
        nonlocal answered, u_max, nonfinite_u
        while s.poll(block_ms):
            m = s.recv()
            block_ms = 0
            af = unpack_actuator(m)
            answered += 1
            for v in af.u_V:
                if math.isfinite(v):
                    u_max = max(u_max, abs(v))
                else:
                    nonfinite_u += 1

    for i in range(a.n):
        kind = rng.choice(FUZZ_KINDS)
        F = 337.0 + 4663.0 * rng.random()
        y = (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5))
        seq += 1
        frame = pack_sensor(SensorFrame(seq=seq, t_send_ns=time.monotonic_ns(), F_x_N=F, y_V=y))
        good = frame
        if kind == "replay" and prev:
            frame = prev
        elif kind == "reorder":
            pending, frame = frame, None  # held back: sent after the next one (then it is backwards)
        elif kind == "seq_huge":
            frame = frame[:8] + struct.pack("<Q", rng.choice((2**64 - 1, 2**63, 2**63 + 5))) + frame[16:]
        elif kind == "seq_zero":
            frame = frame[:8] + struct.pack("<Q", 0) + frame[16:]
        elif kind in ("big", "subnormal", "nan"):
            vals = big if kind == "big" else sub if kind == "subnormal" else (math.nan, math.inf, -math.inf)
            off = rng.choice((24, 32, 40))
            frame = frame[:off] + struct.pack("<d", rng.choice(vals)) + frame[off + 8:]
        elif kind == "flip":
            b = bytearray(frame)
            for _ in range(rng.randint(1, 3)):
                # any byte but seq's top one: a seq pushed towards 2^63 would leave no room for valid frames
                # after it (seq_huge probes the top of the range on its own)
                i = rng.choice([j for j in range(len(b)) if j != 15])
                b[i] ^= 1 << rng.randrange(8)
            frame = bytes(b)
        elif kind == "size":
            frame = frame[:rng.randrange(len(frame))] if rng.random() < 0.5 else frame + b"\0" * rng.randint(1, 16)
        if frame is not None:
            s.send(frame)
            sent[kind] += 1
            if len(frame) >= 16:  # a flip may have moved seq forward: valid frames stay ahead of it
                s_ = struct.unpack_from("<Q", frame, 8)[0]
                if s_ < 2**63:
                    seq = max(seq, s_)
        if pending is not None and kind != "reorder":
            s.send(pending)
            sent["reorder"] += 1
            pending = None
        prev = good
        drain()
    drain(500)
    while s.poll(200):
        drain()
    total = sum(sent.values())
    print(json.dumps({"sent": total, "by_kind": sent, "answered": answered, "u_abs_max": u_max,
                      "nonfinite_u": nonfinite_u}), flush=True)
    s.close(0)
    ctx.term()
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="what", required=True)
    pf = sub.add_parser("fuzz")
    pf.add_argument("--bind", required=True)
    pf.add_argument("--n", type=int, default=10000)
    pf.add_argument("--seed", type=int, default=0)
    pf.add_argument("--warmup", type=float, default=1.5)
    pp = sub.add_parser("plant")
    pp.add_argument("--bind", required=True)
    pp.add_argument("--out", required=True)
    pp.add_argument("--rate", type=float, default=5000.0)
    pp.add_argument("--duration", type=float, default=3.0)
    pp.add_argument("--bad-every", type=int, default=0)
    pp.add_argument("--y-amp", type=float, default=0.01)
    pp.add_argument("--freeze", choices=["none", "y", "F"], default="none")
    pp.add_argument("--freeze-after", type=float, default=0.0)
    ns = p.parse_args()
    sys.exit(_fuzz_main(ns) if ns.what == "fuzz" else _plant_main(ns))
