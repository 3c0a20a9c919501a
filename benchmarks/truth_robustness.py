"""How robust is a controller against the converged truth plant? The design-range study of docs/synthesis.md.

``python -m benchmarks.truth_robustness ARTIFACT.npz [--loads 200] [--margin-loads 81] [--json PATH]``

For the artifact's whole range [F_x,min, F_x,max]: the 5 kHz loop's spectral radius against the emulator's
converged truth plant (:func:`hil._linear.closed_loop_radius`) on ``--loads`` loads, on each plant variant
of :data:`VARIANTS` (the third mode's damping halved, 1.0 / 2.0 / 2.5 samples of delay: the span of the
robustness campaign), and the balanced disk margin (:func:`hil.margins.disk_margins`) on ``--margin-loads``
loads and at F_x,cr. Prints a table, writes JSON with ``--json``; exit 0 (a study, not a gate: ``beamctl
verify`` is the gate). Not real-time safe; one BLAS thread (many small matrices).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

__all__ = ["VARIANTS", "study", "main"]

#: plant-file overrides of each variant (model keys at top level)
VARIANTS: dict[str, dict[str, float]] = {"nominal": {}, "zeta_3 halved": {"zeta_3": 3.1e-3},
                                         "delay 1.0": {"delay_samples": 1.0}, "delay 2.0": {"delay_samples": 2.0},
                                         "delay 2.5": {"delay_samples": 2.5}}


def study(path: str, n_loads: int = 200, n_margin_loads: int = 81) -> dict[str, Any]:
    """The radius per variant (largest, where, the unstable loads' span) and the disk margins of one artifact."""
    from threadpoolctl import threadpool_limits

    from hil._linear import closed_loop_radius
    from hil.margins import disk_margins
    from hil.truth import PlantConfig, build_truth_model
    from rt_core.artifact import ControllerArtifact

    art = ControllerArtifact.load(path)
    loads = np.linspace(art.F_x_min, art.F_x_max, n_loads)
    out: dict[str, Any] = {"artifact": path, "sha256": art.sha256, "gamma": art.gamma,
                           "F_x_range_N": [art.F_x_min, art.F_x_max], "loads": n_loads, "variants": {}}
    with threadpool_limits(1):
        for name, extra in VARIANTS.items():
            r = closed_loop_radius(build_truth_model(PlantConfig.from_dict(dict(extra))), art, list(loads))
            rad = np.array([x["radius"] for x in r])
            k = int(np.argmax(rad))
            bad = loads[rad >= 1.0]
            out["variants"][name] = {"radius_max": float(rad[k]), "at_N": float(loads[k]),
                                     "frequency_hz": r[k]["frequency_hz"],
                                     "unstable_N": [float(bad.min()), float(bad.max())] if len(bad) else None}
        model = build_truth_model()
        F_cr = model.fe_critical_load_N
        mloads = sorted(set(np.linspace(art.F_x_min, art.F_x_max, n_margin_loads).tolist()
                            + ([F_cr] if art.F_x_min <= F_cr <= art.F_x_max else [])))
        dm = disk_margins(model, art, mloads)
    alpha = np.array([d["alpha"] for d in dm])
    F = np.array(mloads)
    upto = F <= F_cr
    out["disk_margin"] = {"min": float(alpha.min()), "min_at_N": float(F[int(np.argmin(alpha))]),
                          "min_up_to_F_x_cr": float(alpha[upto].min()) if upto.any() else None,
                          "at_F_x_cr": float(alpha[np.argmin(np.abs(F - F_cr))]) if upto.any() else None,
                          "F_x_cr_N": F_cr, "at_F_x_max": float(alpha[-1]),
                          "profile": [[float(f), float(a)] for f, a in zip(F, alpha)]}
    out["stable_on_every_variant"] = all(v["unstable_N"] is None for v in out["variants"].values())
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.truth_robustness", description=__doc__.split("\n\n")[0])
    p.add_argument("artifact", help="controller artifact (.npz)")
    p.add_argument("--loads", type=int, default=200, help="loads of the radius scan per variant (default 200, >= 2)")
    p.add_argument("--margin-loads", type=int, default=81, help="loads of the disk margins (default 81, >= 2)")
    p.add_argument("--json", metavar="PATH", help="write the result as JSON")
    a = p.parse_args(argv)
    if a.loads < 2 or a.margin_loads < 2:
        print(f"error: --loads and --margin-loads must be >= 2, got {a.loads} and {a.margin_loads}", file=sys.stderr)
        return 2
    try:
        r = study(a.artifact, a.loads, a.margin_loads)
    except (OSError, ValueError) as exc:  # ArtifactError and ParameterError are ValueErrors
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for name, v in r["variants"].items():
        span = "stable" if v["unstable_N"] is None else f"unstable {v['unstable_N'][0]:.0f}-{v['unstable_N'][1]:.0f} N"
        print(f"{name:14s} radius max {v['radius_max']:.5f} at {v['at_N']:.0f} N ({v['frequency_hz']:.1f} Hz): {span}")
    d = r["disk_margin"]
    print(f"disk margin: min {d['min']:.3f} at {d['min_at_N']:.0f} N; at F_x,cr ({d['F_x_cr_N']:.0f} N) "
          f"{d['at_F_x_cr'] if d['at_F_x_cr'] is not None else float('nan'):.3f}; at F_x,max {d['at_F_x_max']:.3f}")
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(r, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
