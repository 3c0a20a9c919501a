"""The LPV example of Wu, Yang, Packard & Becker (1996), LPVTools' "Grid_Synthesis" tutorial, with beamctl.

Writes the tutorial's gridded plant (8 states; rho on linspace(-pi, pi, 7); |rho_dot| <= 5; basis
{1, cos rho, sin rho}) as a plant file, synthesises it through the Python API, analyses the closed
loop, and compares with LPVTools' published result (normlpv = 0.9250 at BackOffFactor 1.02, so its
minimum is at most 0.925 and about 0.925 / 1.02 = 0.907). The same with the command line::

    python examples/lpv/wu1996.py --write-only wu1996.npz
    beamctl lpvsyn wu1996.npz --out K_wu.npz --json
    beamctl lpvnorm wu1996.npz K_wu.npz --json
"""

from __future__ import annotations

import argparse
import json

from synthesis.lpv import lpvnorm, lpvsyn, wu1996
from synthesis.lpv.files import save_plant


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write-only", metavar="PLANT.npz", help="only write the plant file")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    plant = wu1996.plant()
    if args.write_only:
        print(save_plant(plant, args.write_only, {"source": "Wu, Yang, Packard & Becker 1996; LPVTools Grid_Synthesis"}))
        return
    res = lpvsyn(plant)
    ana = lpvnorm(plant, res.controller)
    out = {"gamma_min": res.gamma_min, "gamma": res.gamma, "backoff": res.backoff_used, "gamma_lti": res.gamma_lti,
           "lpvnorm": ana.gamma, "max_frozen_hinf": ana.max_frozen_hinf, "synthesis_s": res.seconds["total"],
           "lpvnorm_s": ana.seconds["total"], "published_normlpv": wu1996.PUBLISHED_NORMLPV,
           "published_backoff": wu1996.PUBLISHED_BACKOFF,
           "published_min_estimate": wu1996.PUBLISHED_NORMLPV / wu1996.PUBLISHED_BACKOFF}
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(f"frozen LTI optimum (hinfsyn, every grid point): {res.gamma_lti:.4f}")
    print(f"rate-bounded minimum gamma: {res.gamma_min:.4f}   LPVTools: <= {wu1996.PUBLISHED_NORMLPV} "
          f"(published at back-off {wu1996.PUBLISHED_BACKOFF}; minimum ~{out['published_min_estimate']:.3f})")
    print(f"controller at back-off {res.backoff_used:g}: gamma {res.gamma:.4f}; lpvnorm of the closed loop "
          f"{ana.gamma:.4f}; largest frozen H-inf norm {ana.max_frozen_hinf:.4f}")
    print(f"seconds: synthesis {res.seconds['total']:.1f}, analysis {ana.seconds['total']:.1f}")


if __name__ == "__main__":
    main()
