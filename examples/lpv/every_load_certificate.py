"""The shipped default's bounded-rate BRL along the whole load range, as the runtime schedules it.

For every load of 337-3925 N: the largest eigenvalue of the rate-bounded BRL (both rate signs) with the
synthesis' recorded Lyapunov matrix X_cl(F_x), for (a) the shipped schedule (the knots the synthesis'
refinement chose) and (b) the same controller at the 7 synthesis loads only, interpolated affinely in
between (how the schedule was before the refinement). Negative everywhere: the BRL holds; the proof
itself (``beamctl verify``, ``synthesis.lpv.certificate``) covers every load, this plot samples 800.

    python examples/lpv/every_load_certificate.py [OUT.png]    # default docs/figures/every_load_certificate.png
"""

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rt_core.artifact import ControllerArtifact  # noqa: E402
from rt_core.schedule import PiecewiseAffine  # noqa: E402
from synthesis import verify as V  # noqa: E402
from synthesis.export import DEFAULT_ARTIFACT  # noqa: E402
from synthesis.genplant import build_generalized_plant  # noqa: E402
from synthesis.integral import integral_gain  # noqa: E402
from synthesis.lmi import closed_loop  # noqa: E402
from synthesis.lpv.certificate import brl_matrix, identity_coordinates  # noqa: E402
from synthesis.params import DesignParams  # noqa: E402


def main(out: Path) -> None:
    art = ControllerArtifact.load(DEFAULT_ARTIFACT)
    design = DesignParams()
    dm = art.meta["design_model"]
    W, Vm, X_cl = (np.asarray(dm[k], dtype=float) for k in ("W", "V", "X_cl"))
    P1 = np.asarray(dm["X_cl_1"]) - X_cl
    w0, ys, rate = float(dm["omega_0"]), float(dm["y_scale"]), float(dm["rate_scaled"])
    gp = build_generalized_plant(design, 1)
    shipped = V._peeled(V.split_channels(art)[0], integral_gain(design.weights))
    grid = np.linspace(art.F_x_min, art.F_x_max, 7)
    coarse = PiecewiseAffine.through(grid, [dict(zip("ABCD", shipped.at(F))) for F in grid]).select(tuple("ABCD"))
    T, Ti = identity_coordinates(X_cl + 0.5 * P1)  # coordinates where X_cl at the middle load is I (the proof's)
    F = np.linspace(art.F_x_min, art.F_x_max, 800)

    def worst(ctrl, Fx):
        lam = (Fx - art.F_x_min) / (art.F_x_max - art.F_x_min)
        A, B, C, D = closed_loop(gp.at(Fx).scaled(w0, ys).projected(W, Vm), *V._scaled_controller(ctrl.at(Fx), w0, ys))
        P, dP = T.T @ (X_cl + lam * P1) @ T, T.T @ P1 @ T
        return max(float(np.linalg.eigvalsh(brl_matrix(Ti @ A @ T, Ti @ B, C @ T, D, P, dP, nu, art.gamma)).max())
                   for nu in (rate, -rate))

    fig, ax = plt.subplots(figsize=(8, 4.2))
    for ctrl, label, style in ((coarse, "7 synthesis loads, interpolated (before)", "C3-"),
                               (shipped, f"shipped schedule, {art.n_segments + 1} knots", "C0-")):
        ax.plot(F, [worst(ctrl, f) for f in F], style, lw=1.4, label=label)
    ax.axhline(0.0, color="k", lw=0.8)
    for k in art.knots:
        ax.axvline(k, color="0.8", lw=0.6, zorder=0)
    ax.set_yscale("symlog", linthresh=1e-5)
    ax.set_xlabel("axial load F_x (N)")
    ax.set_ylabel("largest eigenvalue of the BRL at gamma (< 0: holds)")
    ax.set_title("Bounded-rate BRL of the default controller along the design range (grey: knots)")
    ax.legend(loc="upper left")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[2] / "docs/figures/every_load_certificate.png")
