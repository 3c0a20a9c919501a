"""Issue 15: the rig daemon's failure paths end in 0 V, a clear error or a counted rejection (real processes).

One daemon process serves the module (``python -m hil.rig``, its loop compiled once); plants are the
Python plant and the frame fuzzer of tests/_daemon_helpers.py. Long counts run behind environment
variables (the closing note of issue 15 gives the counts it ran):

- ``BEAMCTL_FRAME_FUZZ_N`` mutated sensor frames (default 20,000; the issue's 1,000,000),
- ``BEAMCTL_CMD_FUZZ_N`` boundary-value commands (default 2,000; the issue's 100,000),
- ``BEAMCTL_LIFECYCLE_N`` random lifecycle sequences from two clients (default 200; the issue's 10,000),
- ``BEAMCTL_SWAP_ROUNDS`` rounds through the 12 swap-matrix artifacts (default 2; the issue's 200),
- ``BEAMCTL_ESTOP_MB`` the rig's ``limits.max_unpacked_MB`` and so the largest accepted artifact
  loaded during the e-stop test (default 16 MB; the rig default is 64).

Figures are printed (``-s``) and asserted against the bounds the issue gives or generous ones named here.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from _daemon_helpers import REPO, Client, DaemonProcess, PlantProcess, activate_when_streaming, base_config
from hil.experiments import default_controller_path
from hil.rig.lifecycle import ALLOWED, TRANSITIONS, DaemonState
from hil.recording import read_run
from rt_core.artifact import ControllerArtifact, random_artifact

FRAME_FUZZ_N = int(os.environ.get("BEAMCTL_FRAME_FUZZ_N", "20000"))
CMD_FUZZ_N = int(os.environ.get("BEAMCTL_CMD_FUZZ_N", "2000"))
LIFECYCLE_N = int(os.environ.get("BEAMCTL_LIFECYCLE_N", "200"))
SWAP_ROUNDS = int(os.environ.get("BEAMCTL_SWAP_ROUNDS", "2"))
ESTOP_MB = float(os.environ.get("BEAMCTL_ESTOP_MB", "16"))
#: the e-stop endpoint's bound (the issue's), ms
ESTOP_BOUND_MS = 10.0
WD_PERIODS = 500  # 100 ms: the Python plant's own hiccups must not trip it
U_CEILING_V = 10.0
#: peak memory a refused artifact may add to the daemon (the issue's bound), bytes
ARTIFACT_PEAK_BYTES = 256 * 2**20


def _vm_hwm_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM")


def _swap_artifacts(folder: Path) -> list[str]:
    """(affine, segmented) x (with, without anti-windup) x (n = 2, 34, 256): 12 files."""
    names = []
    for n in (2, 34, 256):
        for segs in (1, 4):
            for aw in (False, True):
                name = f"m_n{n}_s{segs}_{'aw' if aw else 'plain'}.npz"
                random_artifact(n, seed=n + segs + aw, n_segments=segs, anti_windup=aw, u_limit_V=2.5).save(folder / name)
                names.append(name)
    return names


def _largest_accepted(folder: Path, max_unpacked_MB: float) -> str:
    """A 256-state segmented artifact with anti-windup, as many segments as fit under the unpacked limit."""
    one = random_artifact(256, n_segments=2, anti_windup=True, u_limit_V=2.5)
    per_seg = sum(v.nbytes for v in one.to_arrays().values()) / 2
    segs = max(1, int(max_unpacked_MB * 1e6 * 0.97 // per_seg))
    art = random_artifact(256, n_segments=segs, anti_windup=True, u_limit_V=2.5)
    while sum(v.nbytes for v in art.to_arrays().values()) > max_unpacked_MB * 1e6:
        segs -= 1
        art = random_artifact(256, n_segments=segs, anti_windup=True, u_limit_V=2.5)
    art.save(folder / "largest.npz")
    return "largest.npz"


def _bad_artifacts(folder: Path) -> dict[str, str]:
    """File -> a text its refusal must contain."""
    art = ControllerArtifact.load(default_controller_path())
    out = {}
    # a zip bomb: the valid keys, A_e a 4 x 3000 x 3000 block of compressed zeros (1 MB on disk, 288 MB unpacked)
    arrays = art.to_arrays()
    arrays["A_e"] = np.zeros((4, 3000, 3000))
    np.savez_compressed(folder / "bomb.npz", **arrays)
    out["bomb.npz"] = "unpacked"
    a2 = {k: np.array(v) for k, v in art.to_arrays().items()}
    a2["Ad_e"].flat[0] = 1e307  # written as arrays: the in-memory artifact would refuse it already
    np.savez(folder / "e307.npz", **a2)
    out["e307.npz"] = "1e+307"
    dataclasses.replace(art, Ts=1e-4, sha256=None).save(folder / "ts.npz")
    out["ts.npz"] = "rig.Ts_s"
    random_artifact(4, u_limit_V=50.0).save(folder / "ulim.npz")
    out["ulim.npz"] = "u_limit"
    return out


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rigsafety")
    ctrls = tmp / "ctrls"
    ctrls.mkdir()
    ControllerArtifact.load(default_controller_path()).save(ctrls / "a.npz")
    swap_names = _swap_artifacts(ctrls)
    largest = _largest_accepted(ctrls, ESTOP_MB)
    bad = _bad_artifacts(ctrls)
    cfg = base_config(tmp, watchdog={"timeout_periods": WD_PERIODS}, telemetry={"rate_Hz": 200.0},
                      limits={"max_unpacked_MB": ESTOP_MB, "max_file_MB": ESTOP_MB * 2},
                      actuator={"u_limit_max_V": U_CEILING_V}, recording={"reserve_MB": 1.0})
    cfg["controller"] = str(ctrls / "a.npz")
    d = DaemonProcess(tmp, cfg, "--configure")
    ctx = zmq.Context()
    c = Client(ctx, d.ready["command"], timeout_ms=60_000)
    yield {"tmp": tmp, "daemon": d, "ctx": ctx, "client": c, "ready": d.ready, "cfg": cfg, "swap": swap_names,
           "largest": largest, "bad": bad}
    c.close()
    d.kill()
    ctx.destroy(linger=0)  # not term(): it waits forever on a socket a failed test left open (test_daemon_process)


def _plant(rig, name: str, **kw) -> PlantProcess:
    return PlantProcess(rig["cfg"]["endpoints"]["data"], rig["tmp"] / f"{name}.npz", **kw)


def _estop_socket(rig) -> zmq.Socket:
    es = rig["ctx"].socket(zmq.REQ)
    es.setsockopt(zmq.LINGER, 0)
    es.setsockopt(zmq.RCVTIMEO, 5000)
    es.connect(rig["ready"]["estop"])
    return es


def _back_to_inactive(c: Client) -> None:
    s = c("status")["state"]
    if s == "active":
        assert c("deactivate")["ok"]
    elif s in ("error", "estop"):
        assert c("reset")["ok"]
    assert c("status")["state"] == "inactive"


def test_refused_artifacts_name_the_reason_and_stay_small(rig):
    c, pid = rig["client"], rig["daemon"].proc.pid
    _back_to_inactive(c)
    hwm0 = _vm_hwm_bytes(pid)
    for name, text in rig["bad"].items():
        r = c("load_controller", path=name)
        assert r["ok"] is False and text in r["error"] and "expected" in r["error"], (name, r)
        print(f"\n{name}: {r['error'][:160]}")
    grown = _vm_hwm_bytes(pid) - hwm0
    print(f"daemon peak memory grew {grown / 2**20:.1f} MiB over the four refusals (bound 256 MiB)")
    assert grown < ARTIFACT_PEAK_BYTES
    assert c("status")["controller"]["path"].endswith("a.npz")


def test_estop_endpoint_answers_within_10ms_during_the_largest_load(rig):
    c = rig["client"]
    _back_to_inactive(c)
    size_MB = (rig["tmp"] / "ctrls" / rig["largest"]).stat().st_size / 1e6
    p = _plant(rig, "estop", duration_s=120.0, y_amp_V=0.05)
    es = _estop_socket(rig)
    try:
        assert (r := activate_when_streaming(c))["ok"], r
        time.sleep(0.3)
        result: dict = {}

        def load() -> None:
            t0 = time.monotonic()
            result["reply"] = Client(rig["ctx"], rig["ready"]["command"], timeout_ms=120_000)(
                "load_controller", path=rig["largest"])
            result["s"] = time.monotonic() - t0

        th = threading.Thread(target=load)
        th.start()
        rtts, t_estop_ns = [], None
        t_start = time.monotonic()
        while th.is_alive():
            cmd = "estop" if t_estop_ns is None and time.monotonic() - t_start > 0.05 else "ping"
            t0 = time.perf_counter_ns()
            es.send_json({"cmd": cmd})
            rep = es.recv_json()
            rtts.append((time.perf_counter_ns() - t0) / 1e6)
            assert rep["ok"], rep
            if cmd == "estop":
                t_estop_ns = time.monotonic_ns()
                assert rep["latched"] is True
            time.sleep(0.02)
        th.join()
        assert t_estop_ns is not None, "the load ended before the e-stop was sent"
        time.sleep(0.2)
        state = c("status")
        hyg = c("stats")["estop_hygiene"]
    finally:
        es.close(0)
        p.kill()
        c("reset")
    res_path = rig["tmp"] / "estop.npz"
    rtts_a = np.array(rtts)
    print(f"\ne-stop during load_controller of a {size_MB:.1f} MB artifact ({result.get('s', 0):.1f} s): "
          f"{len(rtts)} requests, round trip median {np.median(rtts_a):.2f} ms, max {rtts_a.max():.2f} ms; "
          f"load reply: {str(result.get('reply'))[:120]}; e-stop thread: {hyg}")
    assert rtts_a.max() <= ESTOP_BOUND_MS
    assert state["state"] == "estop" and state["estop_latched"] is True
    assert result["reply"]["ok"] is False and "estop" in result["reply"]["error"]  # the swap did not happen
    del res_path


def test_estop_zeroes_outputs_from_the_next_frame(rig):
    c = rig["client"]
    _back_to_inactive(c)
    p = _plant(rig, "estop0", duration_s=4.0, y_amp_V=0.05)
    es = _estop_socket(rig)
    try:
        assert (r := activate_when_streaming(c))["ok"], r
        time.sleep(0.5)
        es.send_json({"cmd": "estop"})
        assert es.recv_json()["latched"]
        t_latched = time.monotonic_ns()
        res = p.result()
        state = c("status")["state"]
    finally:
        es.close(0)
        p.kill()
        c("reset")
    assert state == "estop"
    sent = res["sent_ns"][res["seq"]]
    after = sent > t_latched
    before = sent < t_latched - 50_000_000
    assert after.sum() > 1000 and np.all(res["u"][after] == 0.0)
    assert np.any(res["u"][before] != 0.0)  # it was live before


def test_swap_matrix_under_5kHz_load(rig):
    c = rig["client"]
    _back_to_inactive(c)
    names = rig["swap"]
    n_swaps = SWAP_ROUNDS * len(names)
    p = _plant(rig, "swaps", duration_s=3.0 + 0.6 * n_swaps, y_amp_V=0.05)
    try:
        assert (r := activate_when_streaming(c))["ok"], r
        a = c("stats")["loop"]
        swap_us, refused = [], []
        for k in range(n_swaps):
            r = c("load_controller", path=names[k % len(names)])
            if r["ok"]:
                swap_us.append(r["swap_us"])
            else:
                refused.append(r["error"])
        b = c("stats")["loop"]
        st = c("status")
        assert st["state"] == "active", (st["state"], st["fault"])
        assert (r := c("load_controller", path="a.npz"))["ok"], r
        assert c("deactivate")["ok"]
    finally:
        p.kill()
    assert not refused, refused[:3]
    cycles, misses = b["cycles"] - a["cycles"], b["misses"] - a["misses"]
    print(f"\nswap matrix: {len(swap_us)} swaps over 12 artifacts; swap (loop thread) median {np.median(swap_us):.0f} us, "
          f"max {max(swap_us):.0f} us; {cycles} cycles meanwhile, {misses} misses ({misses / cycles:.2e}), "
          f"latency max {b['lat_max_ns'] / 1e3:.0f} us (from the sensor's send time)")
    # nothing slow in the loop thread: the swap itself is the bumpless solve, not a load or a compile
    assert max(swap_us) < 20_000


def test_frame_fuzz_keeps_outputs_bounded_and_counters_consistent(rig):
    c = rig["client"]
    _back_to_inactive(c)
    a_loop = c("stats")["loop"]
    a_cnt = c("status")["counters"]
    fz = subprocess.Popen([sys.executable, str(REPO / "tests" / "_daemon_helpers.py"), "fuzz", "--bind",
                           rig["cfg"]["endpoints"]["data"], "--n", str(FRAME_FUZZ_N), "--seed", "15"],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert fz.stdout.readline().startswith("bound")
        assert fz.stdout.readline().startswith("streaming"), fz.stderr.read()
        assert (r := activate_when_streaming(c))["ok"], r
        t0 = time.monotonic()
        line = fz.stdout.readline()
        assert line, fz.stderr.read()
        out = json.loads(line)
        wall = time.monotonic() - t0
        assert fz.wait(60) == 0
    finally:
        if fz.poll() is None:
            fz.kill()
    b_loop = c("stats")
    b_cnt = b_loop["daemon"]
    loop = b_loop["loop"]
    d = {k: loop[k] - a_loop[k] for k in ("cycles", "malformed_size", "malformed_magic", "malformed_version")}
    rej = b_cnt["seq_rejected"] - a_cnt["seq_rejected"]
    print(f"\nframe fuzz: {out['sent']} frames ({out['by_kind']}) in {wall:.1f} s; answered {out['answered']}, "
          f"|u| max {out['u_abs_max']:.3f} V, seq rejected {rej}, malformed {d['malformed_size']} size / "
          f"{d['malformed_magic']} magic / {d['malformed_version']} version; controller |x| max "
          f"{b_loop['controller_state_max_abs']}; watchdog trips {b_cnt['watchdog_trips'] - a_cnt['watchdog_trips']}; "
          f"state {c('status')['state']}")
    assert out["nonfinite_u"] == 0 and out["u_abs_max"] <= 2.5 + 1e-12
    x_max = b_loop["controller_state_max_abs"]
    assert x_max is not None and np.isfinite(x_max)
    # every frame is accounted for once: answered (a cycle), malformed (not answered) or refused (seq);
    # the plant also got one 0 V frame per watchdog trip
    trips = b_cnt["watchdog_trips"] - a_cnt["watchdog_trips"]
    assert d["cycles"] + trips == out["answered"]
    assert d["malformed_size"] + d["malformed_magic"] + d["malformed_version"] + rej + d["cycles"] == out["sent"]
    assert loop["dropped"] == a_loop["dropped"]
    _back_to_inactive(c)


def test_disk_full_while_recording_ends_loudly_and_recovers(rig):
    c, pid = rig["client"], rig["daemon"].proc.pid
    _back_to_inactive(c)
    p = _plant(rig, "diskfull", duration_s=30.0, y_amp_V=0.05)
    limit = 3 * 2**20  # 3 MiB per file: with recording.reserve_MB = 1, ~4 s of rows
    try:
        assert (r := activate_when_streaming(c))["ok"], r
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
        r = c("record", action="start", name="full")
        assert r["ok"], r
        t_end = time.monotonic() + 25.0
        while (st := c("status"))["recording_failure"] is None:
            assert time.monotonic() < t_end, "expected the recording to fail at the file-size limit"
            time.sleep(0.1)
        fail = st["recording_failure"]
        assert st["recording"] is None and st["counters"]["record_failures"] >= 1
        assert st["state"] == "active"  # the loop goes on; only the recording ended
        r = c("record", action="stop")
        assert r["ok"] is False and "disk full" in r["error"] and "record start" in r["error"], r
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
        r = c("record", action="start", name="after")
        assert r["ok"], r
        time.sleep(1.0)
        r2 = c("record", action="stop")
        assert r2["ok"] and r2["rows"] > 2000, r2
        assert c("deactivate")["ok"]
    finally:
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
        p.kill()
    print(f"\ndisk full: {fail['error'][:100]}; the file held {fail['rows']} rows; the next recording "
          f"{r2['rows']} rows")
    run = read_run(r2["path"])
    assert run.n_rows == r2["rows"] and run.attrs["complete"] is True
    full = read_run(fail["path"])  # the stopped file is closed cleanly and readable
    assert full.n_rows == fail["rows"] > 1000 and full.attrs["stop_reason"] == "disk_full"


def test_telemetry_messages_carry_a_sequence_number(rig):
    ctx = rig["ctx"]
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RCVTIMEO, 5000)
    sub.connect(rig["ready"]["telemetry"])
    seqs = []
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end or len(seqs) < 20:
        topic, body = sub.recv_multipart()
        seqs.append(json.loads(body)["msg_seq"])
    # a stalled subscriber: the high-water mark drops messages, and the numbers show the gap
    sub.setsockopt(zmq.RCVHWM, 1)
    stalled = ctx.socket(zmq.SUB)
    stalled.setsockopt(zmq.SUBSCRIBE, b"")
    stalled.setsockopt(zmq.RCVHWM, 1)
    stalled.setsockopt(zmq.RCVBUF, 4096)
    stalled.connect(rig["ready"]["telemetry"])
    stalled.setsockopt(zmq.RCVTIMEO, 5000)
    time.sleep(2.0)  # ~400 messages at 200 Hz, beyond the high-water marks: PUB drops the newest
    got = [json.loads(stalled.recv_multipart()[1])["msg_seq"] for _ in range(600)]
    sub.close(0)
    stalled.close(0)
    d = np.diff(seqs)
    gaps = np.diff(got)
    print(f"\ntelemetry: {len(seqs)} messages read, msg_seq steps {sorted(set(d.tolist()))}; a stalled subscriber "
          f"then read {len(got)} with {int(np.sum(gaps > 1))} gaps (largest {int(gaps.max()) - 1} messages lost)")
    assert np.all(d == 1)
    assert gaps.max() > 1 and np.all(gaps >= 1)  # the drops show as gaps, and nothing goes backwards


# -- commands: boundary values and the lifecycle under two clients ----------------------------------------

_BOUNDARY_U = [0.0, -0.0, 5e-324, 1e-300, 1e-9, 2.5, U_CEILING_V, U_CEILING_V * (1 + 1e-15), U_CEILING_V + 1e-9,
               11.0, 1e308, -1e308, -1.0, 2**53, -(2**63), 2**64]


def _expected_set_ok(v: float) -> bool:
    return 0 < v <= U_CEILING_V


def test_command_fuzz_with_boundary_values(rig):
    c = rig["client"]
    _back_to_inactive(c)
    rng = random.Random(15)
    n_ok = n_err = 0
    t0 = time.monotonic()
    for i in range(CMD_FUZZ_N):
        kind = rng.randrange(5)
        if kind == 0:
            v = rng.choice(_BOUNDARY_U)
            r = c("set", u_limit_V=v)
            assert r["ok"] is _expected_set_ok(v), (v, r)
        elif kind == 1:
            v = rng.choice((-1000.0, -1000.0 - 1e-9, 20000.0, 20000.0 + 1e-9, 0.0, 337.0, 1e308))
            r = c("set", F_x_fixed_N=v)
            assert r["ok"] is (-1000.0 <= v <= 20000.0), (v, r)
        elif kind == 2:
            name = rng.choice(("", "a" * 64, "a" * 65, "..", ".", "x/y", "ok_name", "\u00e9", "a b", "-"))
            r = c("record", action="start", name=name)
            if r["ok"]:
                assert c("record", action="stop")["ok"]
            else:
                assert "record start" in r["error"], r
        elif kind == 3:
            path = rng.choice(("", "/", "..", "../ctrls/a.npz", "a.npz\0", "a" * 300 + ".npz", "ts.npz", "nope.npz"))
            r = c("load_controller", path=path)
            assert r["ok"] is False or path in ("../ctrls/a.npz",), (path, r)
        else:
            r = c.raw(json.dumps({"cmd": "set", "u_limit_V": rng.choice(_BOUNDARY_U),
                                  "F_x_source": rng.choice(("measured", "fixed", "MEASURED", ""))}).encode())
        n_ok += r["ok"]
        n_err += not r["ok"]
        assert r["state"] == "inactive"
    wall = time.monotonic() - t0
    assert c("set", u_limit_V=2.5)["ok"] and c("set", F_x_source="measured")["ok"]
    print(f"\ncommand fuzz: {CMD_FUZZ_N} boundary-value commands in {wall:.1f} s: {n_ok} accepted, {n_err} refused, "
          f"every reply as the model says, state inactive throughout")


_LIFECYCLE_CMDS = ("activate", "deactivate", "estop", "reset", "status", "set")


def _model(state: DaemonState, cmd: str, streaming: bool) -> DaemonState | None:
    """The state after ``cmd`` when accepted (None: refused), per hil.rig.lifecycle."""
    if state not in ALLOWED[cmd]:
        return None
    if cmd in ("status", "set"):
        return state
    if cmd == "activate" and not streaming:
        return None
    return TRANSITIONS[(state, cmd)]


def test_lifecycle_from_two_concurrent_clients_follows_the_model(rig):
    c = rig["client"]
    _back_to_inactive(c)
    p = _plant(rig, "lifecycle", duration_s=3600.0, y_amp_V=0.01)  # killed at the end
    replies: list[dict] = []
    lock = threading.Lock()

    def client(seed: int) -> None:
        rng = random.Random(seed)
        cl = Client(rig["ctx"], rig["ready"]["command"], timeout_ms=30_000)
        try:
            for _ in range(LIFECYCLE_N):
                for _ in range(rng.randint(1, 6)):  # one random sequence
                    cmd = rng.choice(_LIFECYCLE_CMDS)
                    r = cl(cmd, **({"u_limit_V": 2.5} if cmd == "set" else {}))
                    with lock:
                        replies.append({"cmd": cmd, **{k: r.get(k) for k in ("ok", "state", "request", "error")}})
        finally:
            cl.close()

    try:
        t_end = time.monotonic() + 15
        while c("status")["counters"]["cycles"] < 2000 and time.monotonic() < t_end:
            time.sleep(0.05)
        time.sleep(0.3)  # streaming for longer than sensor.activate_after_stream_s
        t0 = time.monotonic()
        ths = [threading.Thread(target=client, args=(s,)) for s in (1, 2)]
        for th in ths:
            th.start()
        for th in ths:
            th.join()
        wall = time.monotonic() - t0
        _back_to_inactive(c)
    finally:
        p.kill()
    replies.sort(key=lambda r: r["request"])
    assert [r["request"] for r in replies] == sorted(set(r["request"] for r in replies))
    state = DaemonState.INACTIVE
    for r in replies:
        nxt = _model(state, r["cmd"], streaming=True)
        if r["cmd"] == "activate" and r["ok"] is False and nxt is not None:
            # refusals the model cannot see (the plant's stream, the step timing) must say why
            assert "streaming" in r["error"] or "step p99.9" in r["error"], r
            nxt = None
        assert r["ok"] is (nxt is not None), (state, r)
        if nxt is not None:
            state = nxt
        assert r["state"] == state.value, (r, state)
    counts = {cmd: sum(r["cmd"] == cmd for r in replies) for cmd in _LIFECYCLE_CMDS}
    print(f"\nlifecycle: {LIFECYCLE_N} sequences from each of two clients, {len(replies)} requests in {wall:.1f} s, "
          f"every reply as the model says ({counts})")


def test_a_fixed_scheduling_load_is_not_a_frozen_sensor(rig):
    """`set F_x_source fixed` makes the scheduling input constant on purpose: no LOAD_STUCK fault."""
    c = rig["client"]
    _back_to_inactive(c)
    p = _plant(rig, "fixed", duration_s=3.0, y_amp_V=0.05)
    try:
        assert (r := activate_when_streaming(c))["ok"], r
        faults0 = c("status")["counters"]["sensor_faults"]
        assert c("set", F_x_source="fixed", F_x_fixed_N=1000.0)["ok"]
        time.sleep(0.5)  # 2500 frames at the same F_x, ten times the stuck count
        s = c("status")
        assert c("set", F_x_source="measured")["ok"]
        assert c("deactivate")["ok"]
    finally:
        p.kill()
    assert s["state"] == "active" and s["counters"]["sensor_faults"] == faults0, s
