"""The Wu et al. (1996) design between its grid points: the interpolated controller's frozen loops over rho.

Three controllers, each evaluated by ``LPVController.at`` (the knots interpolated linearly, as the
runtime does) on a 16x finer grid than the design's (97 points):

- the 7 knots of the per-point SDP reconstruction (``synthesis.lpv.lmis.reconstruct``, the route before);
- the 7 knots of the explicit formulas (``reconstruct_explicit``, what ``lpvsyn`` returns);
- the explicit formulas with knots on the 25-point grid (``controller_on``: knot refinement).

For each: the largest real part of the frozen closed loop and its H-inf norm, beside the design level.
Writes docs/figures/lpv_between_grid_points.png and prints a JSON summary (``--json PATH`` to keep it).

    python examples/lpv/between_grid_points.py [--out docs/figures/lpv_between_grid_points.png] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import control
import numpy as np

from synthesis.lmi import closed_loop
from synthesis.lpv import lpvsyn, wu1996
from synthesis.lpv.lmis import reconstruct
from synthesis.lpv.syn import LPVController, _normalised, _unscaled, bases_of, controller_on

FINE = np.linspace(-np.pi, np.pi, 16 * (len(wu1996.GRID) - 1) + 1)
KNOTS_25 = np.linspace(-np.pi, np.pi, 25)


def per_point_sdp_controller(res, plant) -> LPVController:
    """The design's controller by the per-point SDP of ``reconstruct`` (the route before the explicit formulas)."""
    ly = res.lyapunov
    parts, T_u, T_y = _normalised(plant.partitions())
    bR, bS = bases_of(plant, res.quadratic, res.constant_R)
    k = reconstruct([v.transformed(ly["T"]) for v in parts], bR, bS, ly["rates"], res.gamma, ly["R"], ly["S"], ly["M"])
    return LPVController.from_grid(plant.rho, _unscaled(k, T_u, T_y), plant.name)


def frozen(K: LPVController, plant) -> tuple[np.ndarray, np.ndarray]:
    """(largest real part, H-inf norm or inf) of the frozen closed loop at every grid point of ``plant``."""
    re, hinf = [], []
    for i, rho in enumerate(plant.rho):
        A, B, C, D = closed_loop(plant.partition(i), *K.at(float(rho)))
        re.append(float(np.linalg.eigvals(A).real.max()))
        hinf.append(float(control.norm(control.ss(A, B, C, D), p="inf", tol=1e-6)) if re[-1] < 0 else np.inf)
    return np.array(re), np.array(hinf)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/figures/lpv_between_grid_points.png")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = lpvsyn(wu1996.plant())
    fine = wu1996.plant(FINE)
    ctrls = {"per-point SDP, 7 knots (before)": per_point_sdp_controller(res, wu1996.plant()),
             "explicit, 7 knots (lpvsyn)": res.controller,
             "explicit, 25 knots (controller_on)": controller_on(res, wu1996.plant(KNOTS_25))[0]}
    data = {name: frozen(K, fine) for name, K in ctrls.items()}
    summary = {"gamma": res.gamma, "gamma_min": res.gamma_min, "n_points": len(FINE),
               "controllers": {name: {"max_real_part": float(re.max()), "n_unstable": int((re >= 0).sum()),
                                      "max_frozen_hinf": float(h.max()), "max_frozen_hinf_over_gamma": float(h.max() / res.gamma)}
                               for name, (re, h) in data.items()},
               "seconds": time.perf_counter() - t0}
    print(json.dumps(summary, indent=2))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(summary, indent=2))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7.5, 6.5), sharex=True)
    for (name, (re, h)), style in zip(data.items(), ("C3-", "C1-", "C0-")):
        ax1.plot(FINE, re, style, label=name)
        ax2.semilogy(FINE, np.where(np.isfinite(h), h, np.nan), style, label=name)
    for ax in (ax1, ax2):
        for r in wu1996.GRID:
            ax.axvline(r, color="0.85", lw=0.8, zorder=0)
    ax1.axhline(0.0, color="k", lw=0.8)
    ax1.set_ylabel("largest real part of\nthe frozen closed loop")
    ax1.legend(fontsize=8, loc="upper right")
    ax2.axhline(res.gamma, color="k", ls="--", lw=0.8, label=f"design gamma {res.gamma:.4f}")
    ax2.axhline(1.1 * res.gamma, color="k", ls=":", lw=0.8, label="1.1 gamma")
    ax2.set_ylabel("frozen H-inf norm\n(missing: unstable)")
    ax2.set_xlabel("rho (rad); grey lines: the design's grid points")
    ax2.legend(fontsize=8, loc="upper right")
    fig.suptitle("Wu et al. 1996 design, controller interpolated between its knots", fontsize=10)
    fig.tight_layout()
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
