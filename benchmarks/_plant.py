"""Plant side of the latency benchmarks: a compiled pinger and a compiled 5 kHz pacer.

Runs in another process for ipc/tcp (``python -m benchmarks._plant``, driven by
JSON commands over a PAIR control socket) or in the benchmark's own process for
inproc. The controller binds; this side connects:

* sensor channel: this side PUSH -> controller PULL
* actuator channel: controller PUSH -> this side PULL
"""

from __future__ import annotations

import argparse
import sys
import threading

import numpy as np
import zmq
from numba import njit

from rt_core._native import ZMQ_DONTWAIT, now_ns, recv_block, recv_nowait, sleep_until_ns, timespec, zmq_send
from rt_core.protocol import (
    SENSOR_FRAME_SIZE,
    actuator_buffer,
    nb_check_actuator,
    nb_pack_sensor,
    sensor_buffer,
)
from rt_core.rt_hygiene import apply_rt_hygiene
from rt_core.status import WaitStrategy

# plant control array slots
P_STOP = 0
P_SENDER_DONE = 1
P_SENT = 2
P_RECEIVED = 3
P_SEND_FAIL = 4
P_BAD = 5
_W_SPIN = int(WaitStrategy.SPIN)

#: how long a pinger waits for one answer before counting it lost, ns
PING_TIMEOUT_NS = 200_000_000
#: receive timeout of the plant's blocking sockets, ms
RECV_TIMEOUT_MS = 10
#: after the last paced frame, how long late answers are still collected, ns
PACED_GRACE_NS = 100_000_000


@njit(nogil=True)
def _sensor_values(k):  # pragma: no cover - compiled
    # a slowly varying load inside the design range and small voltages: realistic, finite
    return 2500.0 + 1000.0 * np.sin(k * 1e-4), 0.01 * np.sin(k * 0.05), -0.01 * np.cos(k * 0.03)


@njit(nogil=True)
def _recv_one(sock, raw, spin, deadline_ns, ts):  # pragma: no cover - compiled
    """Receive one message: spin with DONTWAIT (until deadline) or block (RCVTIMEO). -1 on timeout, -2 error."""
    if spin:
        while now_ns(ts) < deadline_ns:
            n = recv_nowait(sock, raw)
            if n != -1:
                return n
        return -1
    return recv_block(sock, raw)


@njit(nogil=True)
def ping(tx, rx, n, wait, raw_s, rec_s, raw_a, rec_a, ts, rtt_out, ctl):  # pragma: no cover - compiled
    """Send sensor frame k, wait for actuator frame k, record the round trip in ns (-1: lost)."""
    spin = wait == _W_SPIN
    answered = 0
    for k in range(n):
        fx, yy, yz = _sensor_values(k)
        t0 = now_ns(ts)
        nb_pack_sensor(rec_s, k, t0, fx, yy, yz)
        if zmq_send(tx, raw_s.ctypes.data, SENSOR_FRAME_SIZE, 0) != SENSOR_FRAME_SIZE:
            ctl[P_SEND_FAIL] += 1
            rtt_out[k] = -1
            continue
        rtt_out[k] = -1
        deadline = t0 + PING_TIMEOUT_NS
        while now_ns(ts) < deadline:
            m = _recv_one(rx, raw_a, spin, deadline, ts)
            if m == -2:
                return answered
            if m < 0:
                continue
            if nb_check_actuator(rec_a, m) != 0:
                ctl[P_BAD] += 1
                continue
            if np.int64(rec_a[0].seq) == k:
                rtt_out[k] = now_ns(ts) - t0
                answered += 1
                break
    return answered


@njit(nogil=True)
def pace_send(tx, n, period_ns, t_start, spin_ns, raw_s, rec_s, ts, late_out, ctl):  # pragma: no cover - compiled
    """Send sensor frame k at t_start + k period (absolute sleep, then spin); record lateness in ns."""
    for k in range(n):
        t_k = t_start + k * period_ns
        if now_ns(ts) < t_k - spin_ns:
            sleep_until_ns(t_k - spin_ns, ts)
        t = now_ns(ts)
        while t < t_k:
            t = now_ns(ts)
        fx, yy, yz = _sensor_values(k)
        nb_pack_sensor(rec_s, k, t, fx, yy, yz)
        if zmq_send(tx, raw_s.ctypes.data, SENSOR_FRAME_SIZE, ZMQ_DONTWAIT) == SENSOR_FRAME_SIZE:
            ctl[P_SENT] += 1
        else:
            ctl[P_SEND_FAIL] += 1
        late_out[k] = t - t_k
    ctl[P_SENDER_DONE] = now_ns(ts)


@njit(nogil=True)
def pace_recv(rx, n, raw_a, rec_a, ts, lat_out, ctl):  # pragma: no cover - compiled
    """Collect actuator frames: lat_out[seq] = arrival - t_sensor_ns in ns (stays -1 when never answered)."""
    got = 0
    while got < n:
        m = _recv_one(rx, raw_a, False, 0, ts)
        t = now_ns(ts)
        if m == -2:
            break
        if m < 0:
            done = ctl[P_SENDER_DONE]
            if done != 0 and t > done + PACED_GRACE_NS:
                break
            continue
        if nb_check_actuator(rec_a, m) != 0:
            ctl[P_BAD] += 1
            continue
        r = rec_a[0]
        seq = np.int64(r.seq)
        if 0 <= seq < n and lat_out[seq] < 0:
            lat_out[seq] = t - r.t_sensor_ns
            got += 1
    ctl[P_RECEIVED] = got


def restore_normal_scheduling() -> None:
    """Put the calling thread back to SCHED_OTHER (after a paced run raised it to SCHED_FIFO)."""
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass


class PlantSide:
    """The benchmark's plant on a pair of connected sockets (sensor PUSH, actuator PULL)."""

    def __init__(self, ctx: zmq.Context, sensor_ep: str, actuator_ep: str) -> None:
        self.tx = ctx.socket(zmq.PUSH)
        self.rx = ctx.socket(zmq.PULL)
        for s in (self.tx, self.rx):
            s.setsockopt(zmq.LINGER, 0)
        self.rx.setsockopt(zmq.RCVTIMEO, RECV_TIMEOUT_MS)
        self.tx.setsockopt(zmq.SNDTIMEO, 1000)
        self.tx.connect(sensor_ep)
        self.rx.connect(actuator_ep)
        self.raw_s, self.rec_s = sensor_buffer()
        self.raw_a, self.rec_a = actuator_buffer()
        self.ts = timespec()
        self.ts2 = timespec()

    def warm_up(self) -> None:
        """Compile the plant functions (no frames are sent)."""
        ctl = np.zeros(8, np.int64)
        ping(0, 0, 0, 0, self.raw_s, self.rec_s, self.raw_a, self.rec_a, self.ts, np.zeros(0, np.int64), ctl)
        pace_send(0, 0, 1, 0, 0, self.raw_s, self.rec_s, self.ts, np.zeros(0, np.int64), ctl)
        pace_recv(0, 0, self.raw_a, self.rec_a, self.ts, np.zeros(0, np.int64), ctl)

    def drain(self) -> int:
        """Discard answers left over from a previous session."""
        k = 0
        while True:
            try:
                self.rx.recv(flags=zmq.DONTWAIT)
                k += 1
            except zmq.Again:
                return k

    def ping(self, n: int, wait: int) -> tuple[np.ndarray, dict]:
        """Ping-pong n frames; returns round trips in ns (-1 lost) and counters."""
        self.drain()
        rtt = np.full(n, -1, np.int64)
        ctl = np.zeros(8, np.int64)
        ping(self.tx.underlying, self.rx.underlying, n, int(wait), self.raw_s, self.rec_s, self.raw_a, self.rec_a,
             self.ts, rtt, ctl)
        return rtt, {"send_fail": int(ctl[P_SEND_FAIL]), "bad_frames": int(ctl[P_BAD])}

    def paced(self, n: int, rate_hz: float, spin_us: float, rt: bool = True) -> tuple[np.ndarray, np.ndarray, dict]:
        """Send n frames at rate_hz on absolute deadlines, collect answers in a second thread."""
        self.drain()
        lat = np.full(n, -1, np.int64)
        late = np.zeros(n, np.int64)
        ctl = np.zeros(8, np.int64)
        period = int(round(1e9 / rate_hz))
        hyg: dict = {}

        def receiver() -> None:
            if rt:
                hyg["receiver"] = apply_rt_hygiene(fifo_priority=60, lock_memory=False).as_dict()
            pace_recv(self.rx.underlying, n, self.raw_a, self.rec_a, self.ts2, lat, ctl)

        th = threading.Thread(target=receiver, daemon=True)
        th.start()
        if rt:
            hyg["sender"] = apply_rt_hygiene(fifo_priority=70, lock_memory=True).as_dict()
        t_start = int(now_ns(self.ts)) + 20_000_000
        pace_send(self.tx.underlying, n, period, t_start, int(spin_us * 1e3), self.raw_s, self.rec_s, self.ts, late, ctl)
        th.join(timeout=n * period * 1e-9 + 10.0)
        if rt:
            restore_normal_scheduling()
        return lat, late, {"sent": int(ctl[P_SENT]), "send_fail": int(ctl[P_SEND_FAIL]), "received": int(ctl[P_RECEIVED]),
                           "bad_frames": int(ctl[P_BAD]), "hygiene": hyg}

    def close(self) -> None:
        """Close both sockets."""
        self.tx.close(0)
        self.rx.close(0)


def _serve(ctl_ep: str, sensor_ep: str, actuator_ep: str, idle_timeout_ms: int) -> int:
    from benchmarks.latency import ZMQ_IO_FIFO_PRIORITY
    from rt_core.rt_hygiene import set_context_thread_priority

    ctx = zmq.Context()
    set_context_thread_priority(ctx, ZMQ_IO_FIFO_PRIORITY)  # before any socket: applies to the I/O thread
    cmd = ctx.socket(zmq.PAIR)
    cmd.setsockopt(zmq.LINGER, 0)
    cmd.setsockopt(zmq.RCVTIMEO, idle_timeout_ms)
    cmd.connect(ctl_ep)
    plant = PlantSide(ctx, sensor_ep, actuator_ep)
    plant.warm_up()
    cmd.send_json({"ready": True})
    try:
        while True:
            try:
                req = cmd.recv_json()
            except zmq.Again:
                return 2  # the benchmark went away: never linger as an orphan
            op = req.get("cmd")
            if op == "quit":
                cmd.send_json({"ok": True})
                return 0
            if op == "ping":
                rtt, info = plant.ping(int(req["n"]), int(req["wait"]))
                cmd.send_json(info, flags=zmq.SNDMORE)
                cmd.send(rtt.tobytes())
            elif op == "paced":
                lat, late, info = plant.paced(int(req["n"]), float(req["rate_hz"]), float(req["spin_us"]),
                                              bool(req.get("rt", True)))
                cmd.send_json(info, flags=zmq.SNDMORE)
                cmd.send(lat.tobytes(), flags=zmq.SNDMORE)
                cmd.send(late.tobytes())
            else:
                cmd.send_json({"error": f"unknown cmd {op!r}"})
    finally:
        plant.close()
        cmd.close(0)
        ctx.term()


def main(argv: list[str] | None = None) -> int:
    """Entry point of the plant process (``python -m benchmarks._plant``)."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--ctl", required=True)
    p.add_argument("--sensor", required=True)
    p.add_argument("--actuator", required=True)
    p.add_argument("--idle-timeout-ms", type=int, default=180_000)
    a = p.parse_args(argv)
    return _serve(a.ctl, a.sensor, a.actuator, a.idle_timeout_ms)


if __name__ == "__main__":
    sys.exit(main())
