"""Infeasibility as a verdict: the quadratic (constant Lyapunov matrix) problem of the Wu et al. example has no
solution at any level; lpvsyn and ``beamctl lpvsyn`` say so, from the solver's certificate, within seconds."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from synthesis.gainsched import SynthesisError
from synthesis.lpv import LPVInfeasible, lpvsyn, wu1996
from synthesis.lpv.files import save_plant
from synthesis.lpv.small_sdp import INFEASIBLE_RADIUS

#: the verdict's time budget: the level-free solve and its certificate took 1.4-2.3 s in-process (measured; the
#: bisection that it replaces gave up after 21 solves, 3.2 s here); 30 s leaves room for a loaded machine
VERDICT_BUDGET_S = 30.0


def test_quadratic_wu_problem_is_infeasible_at_every_level():
    t0 = time.perf_counter()
    with pytest.raises(LPVInfeasible) as info:
        lpvsyn(wu1996.plant(), quadratic=True)
    seconds = time.perf_counter() - t0
    exc = info.value
    assert isinstance(exc, SynthesisError) and exc.status == "infeasible"
    assert "quadratic LMIs are infeasible at every level" in str(exc) and "level free" in str(exc)
    assert exc.certificate_radius >= INFEASIBLE_RADIUS
    print(f"verdict in {seconds:.2f} s: {exc}")
    assert seconds < VERDICT_BUDGET_S


def test_cli_lpvsyn_on_the_quadratic_wu_plant_exits_1_with_status_infeasible(tmp_path):
    plant_file = save_plant(wu1996.plant(), tmp_path / "wu.npz")
    run = subprocess.run([sys.executable, "-m", "hil.cli", "lpvsyn", str(plant_file), "--quadratic", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 1, run.stderr
    out = json.loads(run.stdout)
    assert out["status"] == "infeasible" and out["gamma"] is None
    assert out["certificate_radius"] >= INFEASIBLE_RADIUS and "infeasible at every level" in out["error"]
    plain = subprocess.run([sys.executable, "-m", "hil.cli", "lpvsyn", str(plant_file), "--quadratic"],
                           capture_output=True, text=True, timeout=120)
    assert plain.returncode == 1 and "lpvsyn: infeasible:" in plain.stderr
