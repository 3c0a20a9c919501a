"""HIL runs with real processes, sockets and HDF5 files: reproducibility, transports, interruption, real time."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import zmq

from hil.cli import main as beamctl
from hil.experiments import SINGLE_THREAD_BLAS, RunSpec, passive_artifact, run_one
from hil.recording import DATASETS, read_run
from rt_core.artifact import random_artifact
from rt_core.kernel import reference_step

#: short lock-step runs: 0.4 s of plant time across the step (2000 samples)
SHORT_S = 0.4
#: datasets that hold wall-clock timing, not plant data
TIMING = {"rtt_ns", "compute_ns"}
#: bound on any process of these tests, s (the emulator compiles its loop at start, ~10 s)
PROC_TIMEOUT_S = 120.0
#: rows a recording must hold before the tests interrupt the run (1 s of plant time)
ROWS_BEFORE_INTERRUPT = 5000


@pytest.fixture(scope="module")
def controller(tmp_path_factory) -> Path:
    return random_artifact(8, seed=3, u_limit_V=2.5).save(tmp_path_factory.mktemp("ctrl") / "c.npz")


def _plant_data(path: Path) -> dict:
    d = {k: v for k, v in read_run(path).data.items() if k not in TIMING}
    d["status"] = d["status"] & 0xFF  # the high byte is LoopStatus: PREV_MISS depends on wall-clock timing
    return d


def test_lockstep_is_reproducible_and_identical_over_transports(tmp_path, controller):
    def run(name: str, transport: str):
        return run_one(RunSpec("step", "active", tmp_path / name, transport=transport, controller=controller,
                               duration_s=SHORT_S))

    # the ipc and tcp runs side by side: each has its own context, sockets, controller loop and emulator
    # process, so the emulators' start-ups (each compiles its serving loop, ~8 s) overlap; lock-step makes
    # the plant data independent of timing. The inproc runs come after them, one by one (their emulator
    # compiles its serving loop in this process, once)
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {name: pool.submit(run, name, name) for name in ("ipc", "tcp")}
        outcomes = {name: f.result() for name, f in futures.items()}
    for name in ("inproc", "inproc_again"):
        outcomes[name] = run(name, "inproc")
    runs = {}
    for name, o in outcomes.items():
        assert o.emulator["reason"] == "duration" and o.loop["cycles"] == int(SHORT_S * 5000), name
        runs[name] = _plant_data(o.path)
    ref = runs["ipc"]
    assert ref["t_s"].shape == (int(SHORT_S * 5000),)
    assert np.max(np.abs(ref["u_V"])) > 0.0  # the controller acted
    for name, data in runs.items():
        for k in DATASETS:
            if k not in TIMING:
                assert np.array_equal(data[k], ref[k]), f"{name}: {k} differs from ipc"
    other = run_one(RunSpec("step", "active", tmp_path / "seed1", transport="inproc", controller=controller,
                            duration_s=SHORT_S, seed=1))
    assert not np.array_equal(_plant_data(other.path)["y_V"], ref["y_V"])  # the seed drives the noise


def _wait_rows(path: Path, rows: int, proc: subprocess.Popen) -> int:
    t_end = time.monotonic() + PROC_TIMEOUT_S
    while time.monotonic() < t_end:
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        if path.exists():
            try:
                n = read_run(path).n_rows
            except (OSError, KeyError):
                n = 0
            if n >= rows:
                return n
        time.sleep(0.2)
    raise TimeoutError(f"expected {rows} rows in {path} within {PROC_TIMEOUT_S} s")


def test_sigint_to_the_run_keeps_the_recording(tmp_path):
    out = tmp_path / "run"
    # SIGINT at its default in the child: a shell's background job (pytest started with `&`) runs with
    # SIGINT ignored, the child would inherit that and Python would then not turn it into KeyboardInterrupt
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "ramp", "--mode", "passive", "--out", str(out),
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        seen = _wait_rows(out / "ramp_passive.h5", ROWS_BEFORE_INTERRUPT, proc)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(PROC_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 130
    run = read_run(out / "ramp_passive.h5")
    assert run.attrs["complete"] is False or run.attrs["complete"] == 0
    assert run.attrs["stop_reason"] == "interrupted"
    assert run.n_rows >= seen
    t = run["t_s"]
    assert np.all(np.diff(t) > 0) and t[0] == 0.0
    assert np.allclose(run["F_x_N"], 337.0 + 20.0 * t)  # the ramp up to the interruption
    assert run.n_rows < 200_000  # stopped long before |q| = 0.5 mm


def test_killed_emulator_leaves_a_readable_file(tmp_path):
    from rt_core.controller import Controller
    from rt_core.loop import ControllerLoop, LoopConfig

    rec = tmp_path / "killed.h5"
    ep = f"ipc://{tmp_path}/emu"
    proc = subprocess.Popen([sys.executable, "-m", "hil.emulator", "--bind", ep, "--profile", "ramp",
                             "--record", str(rec)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **SINGLE_THREAD_BLAS})
    ctx = zmq.Context()
    sock = ctx.socket(zmq.PAIR)
    sock.setsockopt(zmq.LINGER, 0)
    loop = ControllerLoop(Controller(passive_artifact()), sock, config=LoopConfig(lock_memory=False, fifo_priority=None))
    try:
        loop.prepare()
        assert json.loads(proc.stdout.readline())["event"] == "ready"
        sock.connect(ep)
        loop.start()
        seen = _wait_rows(rec, ROWS_BEFORE_INTERRUPT, proc)
        proc.kill()
        proc.wait(PROC_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
        loop.stop()
        loop.join(5.0)
        sock.close(0)
        ctx.term()
    run = read_run(rec)
    assert "complete" not in run.attrs  # never finalised: the process was killed
    assert run.n_rows >= seen and np.all(np.diff(run["t_s"]) > 0)
    assert run.attrs["experiment" if "experiment" in run.attrs else "emulator_mode"]
    assert np.all(np.isfinite(run["q_mm"]))


def test_realtime_step_reports_deadline_misses(tmp_path, controller):
    o = run_one(RunSpec("step", "active", tmp_path / "rt", transport="ipc", realtime=True, controller=controller,
                        duration_s=0.5))
    c = o.emulator["counters"]
    assert o.emulator["reason"] == "duration" and o.emulator["rows"] == 2500
    assert isinstance(c["misses"], int) and 0 <= c["misses"] <= 2500
    run = read_run(o.path)
    assert int(np.sum(run["flags"] & 4 != 0)) == c["misses"]  # FLAG_MISS per row = the counter
    assert json.loads(json.dumps(run.attrs["counters"]))["misses"] == c["misses"]
    print(f"real-time step, 0.5 s at 5 kHz: {c['misses']} misses, {c['overruns']} overruns, "
          f"{c['late_frames']} late frames")


def test_cli_rejects_bad_input(tmp_path, capsys):
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("0,337\n0.5,abc\n")
    assert beamctl(["emulator", "--bind", f"ipc://{tmp_path}/x", "--profile", str(bad_csv)]) == 2
    assert "line 2: expected two numbers" in capsys.readouterr().err
    bad_toml = tmp_path / "p.toml"
    bad_toml.write_text("[plant]\nnoise_y_V = -1\n")
    assert beamctl(["calibrate", "--plant-params", str(bad_toml)]) == 2
    assert "'plant.noise_y_V'" in capsys.readouterr().err
    assert beamctl(["run", "step", "--mode", "active", "--controller", str(tmp_path / "none.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert beamctl(["calibrate", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["targets"][0]["target_mm"] == 0.5


def test_bad_controller_file_and_bad_endpoint_exit_2_with_one_line(tmp_path):
    """Tried as a new user would (issue 15): a TOML file as --controller, an address not of this machine
    as --bind. Each exits 2 with one line on stderr, before any run and without hanging."""
    notes = tmp_path / "notes.toml"
    notes.write_text("a = 1\n")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    for argv in (["run", "step", "--controller", str(notes)], ["emulator", "--bind", "tcp://1.2.3.4:1"]):
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "hil.cli", *argv], capture_output=True, text=True, timeout=120,
                           cwd=Path(__file__).resolve().parent.parent, env=env)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2, r.stderr
        assert len(lines) == 1 and "error:" in lines[0] and "Traceback" not in r.stderr, r.stderr
        assert ("notes.toml" in lines[0]) if argv[0] == "run" else ("tcp://1.2.3.4:1" in lines[0])
        assert time.monotonic() - t0 < 60.0


def test_a_segmented_controller_runs_over_ipc_and_its_outputs_replay_from_the_recording(tmp_path):
    # three segments with knots at 337, 1891, 3446, 5000 N: the step's load (1500 -> ~2550 -> 2050 N)
    # crosses from the first into the second, so a wrong segment choice would show in u
    art = random_artifact(8, seed=4, u_limit_V=2.5, n_segments=3)
    path = art.save(tmp_path / "seg.npz")
    from hil.profiles import STEP_SETTLE_S  # the step comes after the closed loop's settle

    o = run_one(RunSpec("step", "active", tmp_path / "run", transport="ipc", controller=path,
                        duration_s=STEP_SETTLE_S + SHORT_S))
    d = read_run(o.path).data
    F = d["F_x_meas_N"].astype(float)
    from rt_core.kernel import DEFAULT_SCHED_LOWPASS_HZ, schedule_alpha, schedule_filter_reference

    segs = {art.segment_of(f) for f in F}
    assert segs == {0, 1}
    # lock-step: u_V[k+1] answers sensor frame k; replay the numpy reference on the recorded inputs,
    # scheduled on the runtime's low-passed load (rt_core.kernel.schedule_filter_reference; the
    # inputs are stored as float32, so the replay agrees to float32 rounding, far below the segments'
    # difference)
    F_s = schedule_filter_reference(F, schedule_alpha(DEFAULT_SCHED_LOWPASS_HZ, art.Ts))
    x = np.zeros(art.n_states)
    err = 0.0
    for k in range(len(F) - 1):
        x, u, _ = reference_step(art, x, d["y_V"][k].astype(float), F_s[k], 2.5)
        err = max(err, float(np.max(np.abs(u - d["u_V"][k + 1]))))
    assert err < 1e-4, err
    assert np.max(np.abs(d["u_V"])) > 1e-3  # the controller acted
