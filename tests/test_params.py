"""Parameter declaration, TOML loading and validation (issue 2: every bad input raises the documented error)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from hil.cli import main as beamctl
from synthesis.params import G_PER_T, DesignParams, ModelParams, ParameterError, WeightParams, load_params

ISSUE_KEYS = ("l_b r_b E_b rho_b l_ext b_ext E_ext rho_ext m_s k_s k_p Theta k_l_e k_l_g k_r_e k_r_g "
              "zeta_1 zeta_3 n_elements F_x_m F_x_min F_x_max G_pa G_sg f_s delay_samples pade_order").split()


#: the roll-off weight's 1/|W_r(inf)|: 1/60 since the integral action (1/30 before, docs/synthesis.md)
W_R_B_DEFAULT = 1 / 60


def test_defaults_are_the_papers_values():
    p = ModelParams()
    assert (p.l_b, p.r_b, p.E_b, p.rho_b) == (400.0, 4.0, 71.0e3, 2.85e-3)
    assert (p.l_ext, p.b_ext, p.E_ext, p.rho_ext) == (8.9, 6.0, 210.0e3, 7.81e-3)
    assert (p.m_s, p.k_s, p.k_p, p.Theta) == (7.0, 6.2, 29.5e3, 5.0)
    assert (p.k_l_e, p.k_l_g, p.k_r_e, p.k_r_g) == (83.2e3, 22.1, 499.4e3, 63.9)
    assert (p.zeta_1, p.zeta_3, p.n_elements) == (6.3e-3, 6.2e-3, 32)
    # F_x_max: the design range stops at 3925 N (the paper: 5000 N; docs/synthesis.md "Design range")
    assert (p.F_x_m, p.F_x_min, p.F_x_max) == (2500.0, 337.0, 3925.0)
    assert (p.G_pa, p.G_sg, p.rf_order, p.rf_cutoff_hz, p.sg_order, p.sg_cutoff_hz) == (30.0, 2e4, 6, 2200.0, 7, 2000.0)
    assert (p.f_s, p.delay_samples, p.pade_order) == (5000.0, 1.5, 2)
    w = WeightParams()
    # W_d: the paper's 2.2 doubled (docs/synthesis.md "Design range")
    assert (w.W_d, w.W_u, w.W_n_a, w.W_n_b, w.W_n_p, w.W_n_fc_hz) == (4.4, 1.0, 1600.0, 1 / 75, 4, 400.0)
    # W_y's corner is 200 Hz (the paper: 400 Hz) and its DC gain 1e4 (the paper: 1000, with the
    # integrator I_fc_hz, issue 14); W_r is our addition (docs/synthesis.md)
    assert (w.W_y_a, w.W_y_b, w.W_y_p, w.W_y_fc_hz) == (1e-4, 5.0, 1, 200.0)
    assert (w.W_r_a, w.W_r_b, w.W_r_p, w.W_r_fc_hz) == (100.0, W_R_B_DEFAULT, 2, 60.0)
    assert w.I_fc_hz == 10.0


def test_every_issue_key_is_declared():
    names = {f.name for f in dataclasses.fields(ModelParams)}
    assert set(ISSUE_KEYS) <= names


def test_units_converted_from_grams():
    p = ModelParams()
    assert p.rho_b_t_per_mm3 == pytest.approx(2.85e-9)
    assert p.m_s_t == pytest.approx(7e-6)
    assert G_PER_T == 1e6


def test_toml_round_trip(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("l_b = 350\nrho_b = 2.7e-3\nn_elements = 16\n[weights]\nW_d = 3.0\n")
    d = load_params(path)
    assert isinstance(d, DesignParams)
    assert d.model.l_b == 350.0 and isinstance(d.model.l_b, float)
    assert d.model.rho_b == 2.7e-3 and d.model.n_elements == 16
    assert d.weights.W_d == 3.0 and d.weights.W_u == 1.0


def test_none_gives_defaults():
    assert load_params(None) == DesignParams()


@pytest.mark.parametrize("text, key, fragment", [
    ("l_bb = 3.0\n", "l_bb", "unknown parameter"),
    ("l_b = -3.0\n", "l_b", "(0.0, inf) mm"),
    ("l_b = 0.0\n", "l_b", "(0.0, inf) mm"),
    ("r_b = 'four'\n", "r_b", "of type str"),
    ("E_b = nan\n", "E_b", "finite"),
    ("E_b = inf\n", "E_b", "finite"),
    ("k_l_e = -1.0\n", "k_l_e", "(0.0, inf) N/mm"),
    ("k_p = -1.0\n", "k_p", "[0.0, inf) N/mm"),
    ("k_r_e = -5.0\n", "k_r_e", "[0.0, inf) N mm/rad"),
    ("zeta_1 = 1.5\n", "zeta_1", "(0.0, 1.0]"),
    ("n_elements = 31\n", "n_elements", "even"),
    ("n_elements = 32.0\n", "n_elements", "an integer"),
    ("pade_order = true\n", "pade_order", "of type bool"),
    ("F_x_min = 6000.0\n", "F_x_min", "F_x_min < F_x_max"),
    ("[weights]\nW_n_p = 0\n", "weights.W_n_p", "an integer in [1, 8]"),
    ("[weights]\nW_q = 1.0\n", "weights.W_q", "unknown parameter"),
    ("[plant]\nx = 1\n", "plant", "unknown table"),
    ("l_b = \n", "", "not valid TOML"),
])
def test_bad_values_name_the_key(tmp_path, text, key, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ParameterError) as exc:
        load_params(path)
    msg = str(exc.value)
    assert key in msg and fragment in msg, msg


def test_missing_file_is_a_parameter_error(tmp_path):
    with pytest.raises(ParameterError, match="cannot read parameter file"):
        load_params(tmp_path / "nope.toml")


def test_parameter_error_is_a_value_error():
    assert issubclass(ParameterError, ValueError)


def test_keyword_construction_is_validated():
    with pytest.raises(ParameterError, match="'r_b'"):
        ModelParams(r_b=-1.0)
    with pytest.raises(ParameterError, match="unknown parameter"):
        ModelParams().replace(nope=1.0)
    with pytest.raises(TypeError):
        ModelParams(nope=1.0)  # dataclass keyword check


def test_cli_reports_bad_parameter_file(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text("l_b = -1\n")
    assert beamctl(["model", "--params", str(path)]) == 2
    err = capsys.readouterr().err
    assert "l_b" in err and "error" in err


def test_all_declared_defaults_are_finite():
    for f in dataclasses.fields(ModelParams):
        assert math.isfinite(getattr(ModelParams(), f.name))
