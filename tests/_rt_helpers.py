"""Helpers for the rt_core tests: a Python plant process that talks to a loop over real sockets.

Run as ``python tests/_rt_helpers.py SENSOR_EP ACTUATOR_EP ARTIFACT N OUT_JSON``. It is written with
pyzmq and the Python codec only (not the compiled plant of the benchmarks), and checks each answer
against the numpy reference controller stepped in this process.
"""

from __future__ import annotations

import json
import struct
import sys
import time

#: bound of every receive in the plant, ms; a test never hangs longer
RECV_TIMEOUT_MS = 10_000


def main(sensor_ep: str, actuator_ep: str, artifact: str, n: int, out: str) -> int:
    import numpy as np
    import zmq
    from zmq.utils.monitor import recv_monitor_message

    from rt_core.artifact import ControllerArtifact
    from rt_core.controller import DEFAULT_U_LIMIT_V
    from rt_core.kernel import DEFAULT_SCHED_LOWPASS_HZ, reference_step, schedule_alpha
    from rt_core.protocol import PROTOCOL_VERSION, SensorFrame, pack_sensor, unpack_actuator

    art = ControllerArtifact.load(artifact)
    u_limit = float(art.meta.get("u_limit_V", DEFAULT_U_LIMIT_V))
    ctx = zmq.Context()
    tx = ctx.socket(zmq.PUSH)
    rx = ctx.socket(zmq.PULL)
    for s in (tx, rx):
        s.setsockopt(zmq.LINGER, 0)
    rx.setsockopt(zmq.RCVTIMEO, RECV_TIMEOUT_MS)
    tx.setsockopt(zmq.SNDTIMEO, RECV_TIMEOUT_MS)
    mons = [s.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED) for s in (tx, rx)]
    tx.connect(sensor_ep)
    rx.connect(actuator_ep)
    # the loop drops an actuator frame it cannot queue (no connected peer yet): wait until both
    # connections have completed their handshake before the first frame
    for m in mons:
        if not m.poll(RECV_TIMEOUT_MS):
            raise TimeoutError(f"handshake: expected within {RECV_TIMEOUT_MS} ms, got none")
        recv_monitor_message(m)
    for s in (tx, rx):
        s.disable_monitor()
    for m in mons:
        m.close(0)
    time.sleep(0.05)  # the bound side attaches its pipe just after its own half of the handshake
    rng = np.random.default_rng(0)
    x_ref = np.zeros(art.n_states)
    # the loop's controller schedules on the low-passed load (rt_core.kernel, default corner)
    alpha = schedule_alpha(float(art.meta.get("scheduling_lowpass_hz", DEFAULT_SCHED_LOWPASS_HZ)), art.Ts)
    F_s = None
    res: dict = {"answers": 0, "seq_ok": True, "max_rel_err": 0.0, "statuses": []}

    def exchange(seq: int, F: float, y: tuple[float, float]):
        nonlocal x_ref, F_s
        tx.send(pack_sensor(SensorFrame(seq=seq, t_send_ns=seq * 1000, F_x_N=F, y_V=y)))
        a = unpack_actuator(rx.recv())
        if np.all(np.isfinite([F, *y])):  # the kernel leaves F_s alone on a non-finite input
            F_s = F if F_s is None else F_s + alpha * (F - F_s)
        x_ref, u_ref, st = reference_step(art, x_ref, np.array(y), F if F_s is None else F_s, u_limit)
        res["answers"] += 1
        res["seq_ok"] &= a.seq == seq and a.t_sensor_ns == seq * 1000
        scale = max(float(np.max(np.abs(u_ref))), 1.0)
        res["max_rel_err"] = max(res["max_rel_err"], float(np.max(np.abs(np.array(a.u_V) - u_ref))) / scale)
        res["statuses"].append([int(a.status), int(st)])
        return a

    # loads held for 100 samples, beyond both ends of the range and inside, so that the scheduling
    # filter's output (the clamped one) crosses the range's ends
    loads = np.resize(np.repeat([6000.0, 2500.0, 0.0, 4000.0], 100), n)
    for k in range(n):
        exchange(k, float(loads[k] + rng.standard_normal()), tuple(float(v) for v in 0.1 * rng.standard_normal(2)))
    # malformed frames: no answer for size, magic, version ...
    good = pack_sensor(SensorFrame(seq=n, t_send_ns=0, F_x_N=1000.0, y_V=(0.0, 0.0)))
    tx.send(good[:20])
    tx.send(b"ZZZZ" + good[4:])
    tx.send(good[:4] + struct.pack("<H", PROTOCOL_VERSION + 1) + good[6:])
    # ... the safe output for non-finite numbers ...
    a = exchange(n, 1000.0, (float("nan"), 0.0))
    res["nonfinite_answer"] = {"u": list(a.u_V), "status": int(a.status)}
    # ... and a sequence gap of 4 frames
    a = exchange(n + 5, 1000.0, (0.01, 0.02))
    res["gap_status"] = int(a.status)
    with open(out, "w") as fh:
        json.dump(res, fh)
    tx.close(0)
    rx.close(0)
    ctx.term()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]))
