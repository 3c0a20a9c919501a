"""The latency benchmark runs in smoke mode and writes sane JSON (no timing assertions)."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys

import pytest

#: the smoke run takes ~20 s on the 2-core CI machine; the bound keeps a hang from stalling the suite
SMOKE_TIMEOUT_S = 150


def _get(d: dict, dotted: str):
    for part in dotted.split("."):
        d = d[part]
    return d


def test_import_is_cheap_and_api_is_exact():
    code = ("import sys, benchmarks.latency as L, inspect\n"
            "heavy = [m for m in ('numba', 'scipy', 'control', 'matplotlib', 'rt_core.loop') if m in sys.modules]\n"
            "assert not heavy, heavy\n"
            "assert list(inspect.signature(L.add_arguments).parameters) == ['parser']\n"
            "assert list(inspect.signature(L.run).parameters) == ['args']\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_enforce_names_the_failed_figure():
    from benchmarks.latency import _enforce

    res = {"paced": {"miss_rate": 0.01, "p999_us": 250.0}, "step": {"allocation": {"allocations_per_step": 0.0}}}
    failed = _enforce(res, budget_us=200.0, max_miss_rate=1e-3)
    assert any("paced.miss_rate" in f for f in failed) and any("paced.p999_us" in f for f in failed)
    ok = {"paced": {"miss_rate": 0.0, "p999_us": 50.0}, "step": {"allocation": {"allocations_per_step": 0.0}}}
    assert _enforce(ok, 200.0, 1e-3) == []


def test_unknown_transport_is_an_error(capsys):
    from benchmarks import latency

    p = argparse.ArgumentParser()
    latency.add_arguments(p)
    assert latency.run(p.parse_args(["--transports", "udp", "--no-progress"])) == 2
    assert "expected a comma list" in capsys.readouterr().err


@pytest.mark.slow
def test_smoke_run_writes_sane_json(tmp_path):
    out = tmp_path / "bench.json"
    code = ("import argparse, sys, benchmarks.latency as L\n"
            "p = argparse.ArgumentParser(); L.add_arguments(p)\n"
            f"sys.exit(L.run(p.parse_args(['--smoke', '--no-progress', '--json', {str(out)!r}])))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=SMOKE_TIMEOUT_S)
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(out.read_text())
    positive = ["step.compiled.p50_us", "step.numpy.p50_us", "step.ratio_numpy_over_compiled", "step.order",
                "paced.cycles", "paced.p999_us", "paced.rate_hz", "cosim.realtime_factor",
                "cosim.lockstep_ipc_realtime_factor", "cosim.ratio_cosim_over_lockstep", "cosim.us_per_sample.p50"]
    for t in ("inproc", "ipc", "tcp"):
        for loop in ("compiled", "python"):
            positive += [f"roundtrip.{t}.{loop}.p50_us", f"roundtrip.{t}.{loop}.p999_us"]
    for key in positive:
        v = _get(res, key)
        assert isinstance(v, (int, float)) and math.isfinite(v) and v > 0, (key, v)
    from rt_core.artifact import ControllerArtifact
    from synthesis.export import DEFAULT_ARTIFACT

    # the benchmark steps the shipped controller when it exists, else a random 44-state one
    expected = ControllerArtifact.load(DEFAULT_ARTIFACT).n_states if DEFAULT_ARTIFACT.exists() else 44
    assert _get(res, "step.order") == expected
    assert _get(res, "paced.misses") >= 0 and 0.0 <= _get(res, "paced.miss_rate") <= 1.0
    assert _get(res, "step.allocation.allocations_per_step") == 0  # nothing allocated in the step
    assert _get(res, "paced.png").endswith(".png") and (tmp_path / "bench_paced.png").stat().st_size > 0
    # both ramps ran side by side, the co-simulation twice (smoke mode: 1 s of it, 0.3 s lock-step)
    assert [r["rows"] for r in _get(res, "cosim.cosim_runs")] == [5000, 5000]
    assert _get(res, "cosim.lockstep_ipc.rows") == 1500


def test_truth_robustness_study_runs_on_the_shipped_default(tmp_path, capsys):
    # the design-range study of docs/synthesis.md in a smoke size: it ran, the JSON is sane, bad input exits 2
    from benchmarks.truth_robustness import VARIANTS, main

    out = tmp_path / "tr.json"
    assert main(["rt_core/data/controller_default.npz", "--loads", "12", "--margin-loads", "5", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert set(r["variants"]) == set(VARIANTS) and r["loads"] == 12
    assert all(0.9 < v["radius_max"] < 1.1 for v in r["variants"].values())
    assert 0.0 <= r["disk_margin"]["min"] <= r["disk_margin"]["at_F_x_max"] < 2.0
    assert main(["rt_core/data/controller_default.npz", "--loads", "1"]) == 2
    assert "--loads" in capsys.readouterr().err
