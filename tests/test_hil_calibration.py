"""Calibration reproduces its targets, statically and in a passive ramp through the emulator kernel."""

from __future__ import annotations

import numpy as np
import pytest

from hil.calibration import CALIBRATION_TARGETS, calibrate
from hil.emulator import Emulator
from hil.profiles import constant_profile, ramp_profile
from hil.truth import PlantConfig, PlantParams, build_truth_model

#: the ramp target is met exactly by construction (round-off)
TOL_RAMP_STATIC = 1e-9
#: the two step targets share one least-squares unknown: residuals 1.9 % and 3.0 % with the defaults
TOL_STEP_REL = 0.05
#: the issue's acceptance: the passive ramp reaches 0.5 mm within 3 % of 3325 N
TOL_RAMP_LOAD_REL = 0.03


def test_static_targets():
    cal = calibrate(build_truth_model())
    by = {row[0]: row for row in cal.targets}
    assert abs(by["ramp_F_x_p"][4]) <= TOL_RAMP_STATIC
    for name in ("step_before", "step_after"):
        assert abs(by[name][4]) <= TOL_STEP_REL
    assert cal.M_0_Nmm > 0 and cal.e_mm > 0 and cal.direction_deg == 16.0
    assert [r[:3] for r in cal.targets] == [t[:3] for t in CALIBRATION_TARGETS]


@pytest.mark.parametrize("name, F, target", [(n, F, t) for n, F, t, _ in CALIBRATION_TARGETS])
def test_emulator_static_state_reproduces_the_model(name, F, target):
    cal = calibrate(build_truth_model())
    model_mm = {r[0]: r[3] for r in cal.targets}[name]
    emu = Emulator(profile=constant_profile(F), noise=False)
    y, _, _ = emu.simulate(np.zeros((50, 2)))
    q = y[-1] / (emu.model.params.G_sg * emu.model.C_y_m)  # eq. 53
    got = np.hypot(*q) if name.startswith("ramp") else q[0]
    assert got == pytest.approx(model_mm, rel=1e-7)


def test_passive_ramp_reaches_half_a_millimetre_near_3325_N():
    emu = Emulator(profile=ramp_profile(F_end_N=3600.0), noise=False)
    n = int(emu.profile.duration_s * emu.f_s)
    y, _, F = emu.simulate(np.zeros((n, 2)))
    q = np.hypot(y[:, 0], y[:, 1]) / (emu.model.params.G_sg * emu.model.C_y_m)
    k = int(np.argmax(q > 0.5))
    assert q[k] > 0.5 and abs(F[k] / 3325.0 - 1.0) <= TOL_RAMP_LOAD_REL


def test_direction_follows_the_parameter():
    cal = calibrate(build_truth_model(PlantConfig(plant=PlantParams(direction_deg=40.0))))
    base = calibrate(build_truth_model())
    assert cal.direction_deg == 40.0 and cal.e_mm != base.e_mm  # q_1,y targets depend on the direction
