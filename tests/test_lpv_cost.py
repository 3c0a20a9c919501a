"""What an LPV problem costs before it is solved: the budget refuses, the time limit stops (real CLI processes)."""

import json
import os
import subprocess
import time

import numpy as np
import pytest

from synthesis.lpv import GriddedLPV, wu1996
from synthesis.lpv.cost import BudgetError, analysis_size, synthesis_size, time_limit, TimeLimitReached
from synthesis.lpv.files import save_plant

CLI = ["beamctl"]


def _run(args, timeout=120):
    t0 = time.perf_counter()
    r = subprocess.run(CLI + args, capture_output=True, text=True, timeout=timeout,
                       env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    return r, time.perf_counter() - t0


def test_sizes_count_the_lmis_lpvsyn_and_lpvnorm_build():
    p = wu1996.plant()                       # 8 states, basis of 3, 7 points, 2 rates
    s = synthesis_size(p)
    assert s.variables == 6 * 36 + 1 and s.blocks == 2 * 2 * 7 + 7 + 1
    assert synthesis_size(p, quadratic=True).variables == 2 * 36 + 1
    a = analysis_size(p, 8)                  # closed loop 16 states
    assert a.variables == 3 * 136 + 1 and a.bytes > s.bytes
    with pytest.raises(BudgetError, match=r"217 variables .* the budget is"):
        s.check(1e6)
    assert s.check() is s


def _random_plant(n, N=7, seed=0):
    rng = np.random.default_rng(seed)
    rho = np.linspace(-np.pi, np.pi, N)
    A = rng.normal(size=(N, n, n)) / np.sqrt(n) - 2 * np.eye(n)
    B = rng.normal(size=(N, n, 4))
    C = rng.normal(size=(N, 4, n))
    D = np.zeros((N, 4, 4))
    D[:, 0, 2] = 1.0   # D12 full rank
    D[:, 2, 0] = 1.0   # D21 full rank
    D[:, 3, 1] = 1.0
    D[:, 1, 3] = 1.0
    return GriddedLPV.from_arrays(rho, A, B, C, D, n_u=2, n_y=2, rate_bounds=(-5, 5), basis=wu1996.trig_basis)


def test_cli_refuses_a_plant_beyond_the_budget_at_once(tmp_path):
    """64 states on the Wu grid and basis: ~12,500 variables; refused with exit 2 before any solve."""
    path = tmp_path / "big.npz"
    save_plant(_random_plant(64), path)
    r, dt = _run(["lpvsyn", str(path), "--json"])
    assert r.returncode == 2 and dt < 30
    assert "12,481 variables" in r.stderr and "GiB" in r.stderr and "--max-memory-gib" in r.stderr


def test_cli_time_limit_stops_lpvnorm_with_status_time_limit(tmp_path):
    plant = tmp_path / "wu.npz"
    save_plant(wu1996.plant(np.linspace(-np.pi, np.pi, 25)), plant)
    ctrl = tmp_path / "k.npz"
    design = tmp_path / "wu7.npz"
    save_plant(wu1996.plant(), design)
    r, _ = _run(["lpvsyn", str(design), "--json", "--out", str(ctrl)])
    assert r.returncode == 0, r.stderr
    r, dt = _run(["lpvnorm", str(plant), str(ctrl), "--json", "--time-limit", "2"])
    out = json.loads(r.stdout)
    assert r.returncode == 3 and out["status"] == "time_limit" and out["problem_size"]["what"] == "lpvnorm"
    assert dt < 60   # 2 s of limit, the interpreter's start and one solver iteration's overrun


def test_time_limit_context_raises_and_restores():
    with pytest.raises(TimeLimitReached):
        with time_limit(0.2):
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < 5:
                sum(range(1000))
    with time_limit(5):    # no alarm left behind
        time.sleep(0.01)
    with pytest.raises(ValueError, match="seconds > 0"):
        with time_limit(-1):
            pass
