"""The Wu et al. (1996) plant built from python-control pieces, then synthesised and simulated.

At every grid point: G(rho) by ``control.ss``, the weights by ``control.tf`` (converted with
``control.ss`` once per weight: the same realisation at every point), the error and the measurement by
``control.summing_junction``, joined by ``control.interconnect`` with named signals. The gridded plant is
``GriddedLPV.from_statespace`` of those systems. Its frozen systems have the transfer functions of
``synthesis.lpv.wu1996.plant()`` (the state coordinates differ, so the frequency responses are compared),
and lpvsyn reaches the same gamma_min on it. Then ``lpvlsim`` runs the closed loop along a slow rho(t)::

    python examples/lpv/wu1996_from_control.py [--json]
"""

from __future__ import annotations

import argparse
import json

import control
import numpy as np

from synthesis.lpv import GriddedLPV, lpvsyn, trig_basis, wu1996

#: frequencies (rad/s) of the comparison with wu1996.plant(): below, at and above the weights' corners
FREQUENCIES = (0.01, 0.2, 1.0, 3.0, 10.0, 100.0, 1000.0, 1e4)
INPUTS = ["d_f", "d_r[0]", "d_r[1]", "d_n[0]", "d_n[1]", "u[0]", "u[1]"]
OUTPUTS = ["z_u[0]", "z_u[1]", "z_p[0]", "z_p[1]", "y[0]", "y[1]"]


def weights() -> list:
    """The tutorial's weights as named systems: W_r = 20/(s + 0.2), W_n = 10 (s + 10)/(s + 1000) per channel,
    W_u = 1/280, W_p = 1, W_f = 1."""
    s = control.tf("s")

    def two(name):
        return [f"{name}[0]", f"{name}[1]"]

    W_r = control.ss(control.append(*[control.ss(20 / (s + 0.2))] * 2), inputs=two("d_r"), outputs=two("r"),
                     name="W_r")
    W_n = control.ss(control.append(*[control.ss(10 * (s + 10) / (s + 1000))] * 2), inputs=two("d_n"),
                     outputs=two("n"), name="W_n")
    W_u = control.ss([], [], [], np.eye(2) / 280, inputs=two("u"), outputs=two("z_u"), name="W_u")
    W_p = control.ss([], [], [], np.eye(2), inputs=two("e"), outputs=two("z_p"), name="W_p")
    return [W_r, W_n, W_u, W_p]


def G(rho: float):
    """The plant G(rho) (4 states): inputs [f, u[0], u[1]], outputs v[0], v[1]."""
    c, s_ = np.cos(rho), np.sin(rho)
    A = [[0.75, 2.0, c, s_], [0.0, 0.5, -s_, c], [0.0, 0.0, -10.0, 0.0], [0.0, 0.0, 0.0, -10.0]]
    B = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]]
    C = [[1.0, 0, 0, 0], [0, 1.0, 0, 0]]
    return control.ss(A, B, C, np.zeros((2, 3)), inputs=["f", "u[0]", "u[1]"], outputs=["v[0]", "v[1]"], name="G")


def interconnection(rho: float, blocks: list | None = None):
    """The weighted interconnection at rho: inputs ``INPUTS`` (w then u), outputs ``OUTPUTS`` (z then y)."""
    blocks = weights() if blocks is None else blocks
    W_f = control.ss([], [], [], [[1.0]], inputs="d_f", outputs="f", name="W_f")
    e = control.summing_junction(inputs=["v", "-r"], output="e", dimension=2, name="err")
    y = control.summing_junction(inputs=["e", "n"], output="y", dimension=2, name="meas")
    return control.interconnect([G(rho), W_f, *blocks, e, y], inplist=INPUTS, outlist=OUTPUTS, inputs=INPUTS,
                                outputs=OUTPUTS)


def plant(grid=None) -> GriddedLPV:
    """The gridded plant from the python-control interconnections (the tutorial's grid, rate and basis)."""
    grid = wu1996.GRID if grid is None else np.asarray(grid, dtype=float)
    blocks = weights()
    systems = [interconnection(float(r), blocks) for r in grid]
    return GriddedLPV.from_statespace(systems, grid, n_u=2, n_y=2, rate_bounds=(-wu1996.RATE_BOUND, wu1996.RATE_BOUND),
                                      basis=trig_basis, name="rho")


def largest_response_difference(a: GriddedLPV, b: GriddedLPV, frequencies=FREQUENCIES) -> float:
    """max over the grid points and ``frequencies`` of |H_a(jw) - H_b(jw)| / max(1, |H_b(jw)|), entrywise."""
    worst = 0.0
    for i in range(a.n_points):
        Ha, Hb = a.frozen(i)(1j * np.asarray(frequencies)), b.frozen(i)(1j * np.asarray(frequencies))
        worst = max(worst, float((np.abs(Ha - Hb) / np.maximum(1.0, np.abs(Hb))).max()))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    from synthesis.lpv.sim import lpvlsim
    from synthesis.lpv.syn import controller_on

    built, ref = plant(), wu1996.plant()
    diff = largest_response_difference(built, ref)
    res = lpvsyn(built)
    # a slow trajectory (|rho_dot| <= 0.2, bound 5) and a unit-energy burst at 3 rad/s, knots on 25 points
    dense = plant(np.linspace(-np.pi, np.pi, 25))
    K25, _ = controller_on(res, dense)
    t = np.linspace(0.0, 60.0, 3001)
    phases = np.arange(dense.n_w)

    def burst(s):
        return np.sin(np.pi * s / 60) ** 2 * np.sin(3.0 * s + phases)

    scale = 1 / np.sqrt(np.trapezoid([burst(s) @ burst(s) for s in t], t))
    sim = lpvlsim(dense, K25, lambda s: 0.4 * np.sin(0.5 * s), t, lambda s: scale * burst(s))
    ref_min = lpvsyn(ref).gamma_min
    out = {"frequency_response_difference": diff, "gamma_min": res.gamma_min, "gamma": res.gamma,
           "gamma_min_of_wu1996_plant": ref_min, "sim_l2_gain": sim.l2_gain(), "sim_seconds": sim.seconds,
           "synthesis_s": res.seconds["total"]}
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(f"frozen systems against wu1996.plant(): largest relative difference of H(jw) {diff:.2e} "
          f"at {len(FREQUENCIES)} frequencies x {built.n_points} points")
    print(f"lpvsyn: gamma_min {res.gamma_min:.6f} (wu1996.plant(): {ref_min:.6f}), gamma {res.gamma:.6f} "
          f"({res.seconds['total']:.1f} s)")
    print(f"lpvlsim, rho = 0.4 sin(0.5 t), knots on 25 points: ||z|| / ||w|| = {sim.l2_gain():.4f} "
          f"(gamma {res.gamma:.4f}; {sim.seconds:.1f} s)")


if __name__ == "__main__":
    main()
