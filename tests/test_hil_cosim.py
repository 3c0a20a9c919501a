"""The in-process co-simulation against a lock-step ZeroMQ run, and the plant's delay against a reference."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _hil_helpers import reference_run  # noqa: E402

from hil.emulator import Emulator
from hil.experiments import RunSpec, default_controller_path, run_one
from hil.profiles import constant_profile
from hil.recording import read_run
from hil.truth import PlantConfig, build_truth_model, load_plant_config
from synthesis.params import ParameterError

#: exact path with the delay's sub-sample switch, against DOP853 (load on a table node: round-off and
#: the integrator's tolerance; measured 1e-10)
TOL_DELAY_EXACT_REL = 1e-8
#: the RK4 path with the voltage limit active against DOP853, constant load: the clipping's kink costs RK4
#: its order (measured 3.3e-4 of the largest |y| for delays 1.0, 1.5 and 2.25 alike: not the switch; the
#: same figure as test_hil_emulator.TOL_STEP_REL)
TOL_DELAY_RK4_REL = 5e-4
#: columns that are physics (identical between transports); rtt_ns and compute_ns are timings
PHYSICS = ("t_s", "F_x_N", "F_x_meas_N", "y_V", "u_V", "V_p_V", "q_mm", "q_true_mm", "flags")


def _config(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "plant.toml"
    p.write_text(text)
    return p


def _u(amp: float, n: int = 100, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.repeat(rng.uniform(-amp, amp, (n // 5, 2)), 5, axis=0)


def _rel(a: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(a - ref)) / np.max(np.abs(ref)))


@pytest.mark.parametrize("delay", [1.0, 2.25])  # 1.5 (no switch) against DOP853: tests/test_hil_emulator.py
@pytest.mark.parametrize("amp, tol", [(0.5, TOL_DELAY_EXACT_REL), (4.0, TOL_DELAY_RK4_REL)])
def test_delay_line_matches_a_reference_with_the_output_shifted(delay, amp, tol):
    cfg = PlantConfig(model=PlantConfig().model.replace(delay_samples=delay))
    emu = Emulator(cfg, profile=constant_profile(1000.0), noise=False)
    eff = emu.describe()["effective_delay_samples"]  # on the grid of 1/N sample (N RK4 sub-steps)
    assert abs(eff - delay) <= 0.5 / emu.model.substeps() + 1e-12
    u = _u(amp)
    y, q, _ = emu.simulate(u, delayed=True)
    y_ref, q_ref = reference_run(emu, u, delay_shift_s=(eff - 0.5) / emu.f_s)
    assert _rel(y, y_ref) <= tol and _rel(q, q_ref) <= tol
    if amp > 2.5:  # the stack limit was active: the RK4 path with the switch inside the sample
        assert emu.model.params.G_pa * amp > emu.model.plant.V_p_limit_V
    # and the delay is really there: without it the response differs by far more than the tolerance
    y0, _, _ = emu.simulate(u, delayed=False)
    assert _rel(y0, y_ref) > 100 * tol


def test_delay_is_quantised_to_the_substep_grid_and_recorded():
    m = build_truth_model(PlantConfig(model=PlantConfig().model.replace(delay_samples=1.3)))
    nsub = m.substeps()
    whole, j, eff = m.delay()
    assert eff == pytest.approx(0.5 + round(0.8 * nsub) / nsub) and whole == 0 and j == round(0.8 * nsub)
    assert abs(eff - 1.3) <= 0.5 / nsub + 1e-12


@pytest.mark.parametrize("text, match", [
    ("delay_samples = 0.2\n", r"'delay_samples'.*\[0.5, 8.5\].*got 0.2"),
    ("delay_samples = 9.0\n", r"'delay_samples'.*got 9.0"),
    ("pade_order = 1\n", r"'pade_order'.*does not apply it"),
    ("V_p_limit_V = 90.0\n", r"'V_p_limit_V'.*plant.V_p_limit_V"),
    ("design_model_fit = 0\n", r"'design_model_fit'.*does not apply"),
    ("[plant]\nomega_3_scale = 0.1\n", r"'plant.omega_3_scale'.*got 0.1"),
])
def test_plant_keys_the_emulator_does_not_apply_are_refused(tmp_path, text, match):
    with pytest.raises(ParameterError, match=match):
        load_plant_config(_config(tmp_path, text))


def test_third_mode_frequency_scale_moves_the_third_resonance_only():
    f = np.arange(600.0, 1400.0, 1.0)
    base = build_truth_model()
    cfg = PlantConfig()
    scaled = build_truth_model(dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, omega_3_scale=1.1)))
    i3 = base.modes.index(2)  # the third bending mode (FE mode index 2) among the dynamic ones
    assert scaled.modes == base.modes and scaled.omega_m[i3] == pytest.approx(1.1 * base.omega_m[i3])
    assert scaled.omega_m[0] == base.omega_m[0]
    for F in (337.0, 3000.0):
        p0 = f[np.argmax(np.abs(base.frequency_response_u_to_y(F, f)))]
        p1 = f[np.argmax(np.abs(scaled.frequency_response_u_to_y(F, f)))]
        assert p1 / p0 == pytest.approx(1.1, abs=0.02)
    # the first mode (and so the calibration's static response) is untouched
    assert scaled.static_gains(2000.0) == pytest.approx(base.static_gains(2000.0), rel=1e-12)


def test_realtime_emulation_refuses_a_delay_below_one_and_a_half_samples():
    import zmq

    cfg = PlantConfig(model=PlantConfig().model.replace(delay_samples=1.0))
    emu = Emulator(cfg, profile=constant_profile(1000.0))
    ctx = zmq.Context()
    s = ctx.socket(zmq.PAIR)
    try:
        with pytest.raises(ValueError, match=r"real time needs delay_samples >= 1.5.*got 1.0"):
            emu.serve(s, realtime=True, duration_s=0.01)
    finally:
        s.close(0)
        ctx.term()


@pytest.mark.parametrize("transport, plant", [
    ("inproc", ""),  # the shipped plant (the emulator in its own process over ipc: tests/test_hil_runs.py)
    ("inproc", "delay_samples = 1.0\n[plant]\nV_p_limit_V = 4.0\n"),  # the answer acts within its sample; limit hit
    ("inproc", "delay_samples = 2.25\n[plant]\nseed = 7\n"),  # a whole sample more and a switch at 3/4
])
def test_cosim_gives_the_rows_of_a_lockstep_zeromq_run_bit_for_bit(tmp_path, transport, plant):
    params = _config(tmp_path, plant) if plant else None
    runs = {}
    for tr in (transport, "cosim"):
        spec = RunSpec(experiment="step", mode="active", out=tmp_path / tr, transport=tr, plant_params=params,
                       duration_s=0.6, linear_check=False)
        out = run_one(spec)
        assert out.emulator["reason"] == "duration"
        runs[tr] = read_run(out.path)
    a, b = runs[transport], runs["cosim"]
    assert a.n_rows == b.n_rows == 3000
    for name in PHYSICS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    # the step status bits (the loop's own bits, << 8, carry lock-step timing): identical
    np.testing.assert_array_equal(a["status"] & 0xFF, b["status"] & 0xFF)
    assert b.attrs["emulator_mode"] == "cosim" and b.attrs["effective_delay_samples"] == a.attrs["effective_delay_samples"]
    if "V_p_limit_V = 4.0" in plant:
        assert np.any(a["flags"] & 3)  # the stack limit was hit: the RK4 path is in the comparison
    assert np.max(np.abs(b["u_V"])) > 0.0  # the controller acted


def test_the_cached_cosim_loop_is_pinned_to_the_current_rt_core_step():
    import hil._kernel as K

    assert K._rt_core_step_sha256() == K.RT_CORE_STEP_SHA256, (
        "rt_core/kernel.py or rt_core/status.py changed: set RT_CORE_STEP_SHA256 in hil/_kernel.py to "
        f"{K._rt_core_step_sha256()!r} (editing that file invalidates numba's cache of cosim_loop)")
    assert K.COSIM_CACHED


def test_cosim_refuses_an_endless_run_and_a_controller_of_another_rate():
    from hil.cosim import cosimulate
    from rt_core.controller import Controller

    emu = Emulator(profile=constant_profile(1000.0))
    ctrl = Controller.from_artifact(default_controller_path())
    with pytest.raises(ValueError, match="expected a finite duration"):
        cosimulate(emu, ctrl)
    fast = dataclasses.replace(PlantConfig(), model=PlantConfig().model.replace(f_s=10000.0))
    with pytest.raises(ValueError, match=r"Ts = 0.0001 s.*got Ts = 0.0002 s"):
        cosimulate(Emulator(fast, profile=constant_profile(1000.0)), ctrl, duration_s=0.01)


def test_beamctl_run_with_the_cosim_transport(tmp_path):
    import json
    import subprocess

    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "step", "--mode", "active", "--transport", "cosim",
                        "--duration", "0.4", "--out", str(tmp_path), "--json"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    run = s["runs"]["step_active"]
    assert run["emulator"]["reason"] == "duration" and run["emulator"]["rows"] == 2000
    assert run["emulator"]["realtime_factor"] > 0 and read_run(run["file"]).attrs["emulator_mode"] == "cosim"
    bad = subprocess.run([sys.executable, "-m", "hil.cli", "run", "step", "--transport", "cosim", "--realtime"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--transport cosim is a simulation" in bad.stderr and "Traceback" not in bad.stderr
