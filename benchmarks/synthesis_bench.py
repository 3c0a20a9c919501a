"""Synthesis benchmark: wall time and gamma of the H-inf syntheses, side by side, against the speed targets of docs/lpv.md.

Default (no ``--cases``): the three timed targets, each beside the paper's arbitrary-rate route run
in the same process:

- the default bounded-rate synthesis of the beam (shipped defaults, one channel, Clarabel): target
  < 60 s (goal 20 s);
- a full ``beamctl verify`` of its artifact (60 loads, the fresh analysis LMI): target < 60 s;
- the textbook example, Wu et al. 1996 / LPVTools' Grid_Synthesis through ``synthesis.lpv.lpvsyn``:
  target < 10 s;

and the paper's route (its projection, arbitrary rate) synthesised and verified as the reference.
``--skip-beam`` times the textbook example only.

Formulations: one channel (the shipped route: y synthesised, z identical) and the full
2x2 problem; solvers Clarabel and SCS; all in one process on the same parameters. Each
case runs :func:`synthesis.gainsched.synthesize` and then :func:`synthesis.verify.verify_artifact`
on its artifact, and reports seconds for both, gamma, the bisection level and whether
verification passed. A case that fails reports its error instead of stopping the run.

Usage::

    python -m benchmarks.synthesis_bench [--quick] [--json PATH] [--cases 1:clarabel,2:clarabel,1:scs,2:scs]
        [--params FILE.toml] [--load-rate N_PER_S|arbitrary]

``--dense-backends``: the package's dense interior-point solver (``synthesis.lpv.small_sdp``) beside CVXOPT's cone
solver on the dense problems the shipped cases solve (recorded during one run of each: the Wu et al. example
rate-bounded and quadratic, the latter infeasible at every level, and unless ``--skip-beam`` the beam's
bounded-rate controller reconstruction), each solved ``--repeats`` times by both in this process: medians,
ratios, optimum values and statuses.

``--quick`` loosens the bisection tolerance to 5 % (fewer solves) and verifies on 20 loads.
The default is the paper's problem: ``--load-rate arbitrary`` (one Lyapunov matrix, one affine
controller) on the paper's projection (``design_model_fit = 0``), what
``rt_core/data/controller_quadratic.npz`` is. ``--load-rate 1e5`` without ``--params`` times the
default bounded-rate route on the shipped defaults (~40 s synthesis with the default spectral
reconstruction, which writes the shipped file, ~75 s with the Frobenius one, and ~10 s verify per case
with one channel); ``--params FILE`` sets the parameters for either. The target: the paper's problem
(one channel, Clarabel) synthesised and verified in under 30 s on this machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from synthesis.commands import parse_load_rate
from synthesis.params import DEFAULT_LOAD_RATE_N_PER_S, DesignParams, ModelParams

__all__ = ["run_case", "main"]

DEFAULT_CASES = "1:clarabel,2:clarabel,1:scs,2:scs"


def run_case(n_channels: int, solver: str, quick: bool, load_rate_N_per_s: float | None = None,
             design: "DesignParams | None" = None) -> dict[str, Any]:
    """Synthesise and verify one case; never raises (errors are reported in the dict).

    ``load_rate_N_per_s``: the synthesis' bound on |dF_x/dt|; None (default) is the paper's
    arbitrary-rate synthesis. ``design``: the parameters (default: the shipped defaults).
    """
    from synthesis.export import build_artifact
    from synthesis.gainsched import SynthesisOptions, synthesize
    from synthesis.params import DesignParams
    from synthesis.verify import verify_artifact

    design = DesignParams() if design is None else design
    opts = SynthesisOptions(solver=solver, gamma_rtol=0.05 if quick else 0.01, load_rate_N_per_s=load_rate_N_per_s)
    out: dict[str, Any] = {"n_channels": n_channels, "solver": solver, "load_rate_N_per_s": load_rate_N_per_s}
    t0 = time.perf_counter()
    try:
        res = synthesize(design, n_channels=n_channels, options=opts)
    except Exception as exc:  # a benchmark reports failures, it does not hide them
        out.update(ok=False, error=f"{type(exc).__name__}: {exc}"[:500], synth_s=time.perf_counter() - t0)
        return out
    out.update(synth_s=time.perf_counter() - t0, gamma=res.gamma, gamma_bisection=res.gamma_bisection,
               order_per_channel=res.order if n_channels == 1 else res.order / 2, status=res.status,
               feasibility_solves=len(res.bisection), cond_I_minus_XY=res.cond_I_minus_XY)
    art, _ = build_artifact(res, design)
    t1 = time.perf_counter()
    try:
        rep = verify_artifact(art, design, n_loads=20 if quick else 60, solver=solver)
        out.update(verify_s=time.perf_counter() - t1, verified=rep["passed"], max_frozen_hinf=rep["max_frozen_hinf"],
                   conservatism=rep["conservatism"], discretization_mismatch=rep["discretization_mismatch"])
    except Exception as exc:
        out.update(verify_s=time.perf_counter() - t1, verified=False, error=f"{type(exc).__name__}: {exc}"[:500])
    out["total_s"] = out["synth_s"] + out["verify_s"]
    out["ok"] = bool(out.get("verified"))
    return out


#: the speed targets on this machine (docs/lpv.md "Speed"), seconds
TARGETS_S = {"bounded_rate_synthesis": 60.0, "verify": 60.0, "textbook_lpvsyn": 10.0}
GOAL_BOUNDED_RATE_SYNTHESIS_S = 20.0


def textbook_case() -> dict[str, Any]:
    """Wu et al. 1996 through lpvsyn: seconds, gamma_min, gamma (LPVTools publishes 0.925 at back-off 1.02)."""
    from synthesis.lpv import lpvsyn, wu1996

    t0 = time.perf_counter()
    try:
        res = lpvsyn(wu1996.plant())
    except Exception as exc:
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}"[:500], "seconds": time.perf_counter() - t0}
    return {"ok": True, "seconds": time.perf_counter() - t0, "gamma_min": res.gamma_min, "gamma": res.gamma,
            "backoff": res.backoff_used, "gamma_lti": res.gamma_lti, "published_normlpv": wu1996.PUBLISHED_NORMLPV,
            "solves": len(res.log), "seconds_by_stage": res.seconds}


def _record_dense_problems(run) -> list[tuple]:
    """The arguments of every dense solve (``synthesis.lpv.small_sdp._pd_solve``) while ``run()`` runs."""
    import synthesis.lpv.small_sdp as small_sdp

    calls: list[tuple] = []
    original = small_sdp._pd_solve

    def recording(*args, **kwargs):
        calls.append((args, kwargs))
        return original(*args, **kwargs)

    small_sdp._pd_solve = recording
    try:
        run()
    except Exception:  # the infeasible case raises; its problems are what is wanted
        pass
    finally:
        small_sdp._pd_solve = original
    return calls


def _compare_dense(args: tuple, kwargs: dict, repeats: int) -> dict[str, Any]:
    """One recorded problem by small_sdp (its solve and, on failure, its certificate check) and by CVXOPT."""
    import statistics

    import numpy as np

    import synthesis.lpv.small_sdp as small_sdp

    blocks, Q, c, const, x0, max_iter, gap_tol, _ = args
    n = x0.size

    def ours():
        x, status, its, ray = small_sdp._pd_solve(*args, **kwargs)
        status, radius = small_sdp._infeasibility_verdict(blocks, n, status, c, ray)
        return x if status not in ("error", "infeasible") else None, status, its, radius

    def theirs():
        x, status, its, Zs, used = small_sdp._cvxopt_solve(blocks, Q, c, n, gap_tol=gap_tol, feas_tol=1e-8,
                                                            max_iter=max_iter)
        status = small_sdp._CVXOPT_STATUS.get(status, "error")
        radius = small_sdp.certificate_radius(used, Zs, n) if status == "infeasible" else float("nan")
        return x if status == "optimal" else None, status, its, radius

    def objective(x):
        return None if x is None else float(0.5 * x @ Q @ x + c @ x + const)

    def smallest_eig(x):  # of every F_j(x): >= 0 where the LMIs hold
        if x is None:
            return None
        return min(float(np.linalg.eigvalsh(S0 + np.tensordot(x[idx], A, axes=1)).min())
                   for S0, A, idx in small_sdp._used_blocks(blocks, n))

    out: dict[str, Any] = {"n_vars": n, "block_rows": [b[0].shape[0] for b in small_sdp._used_blocks(blocks, n)],
                           "kind": "feasibility" if kwargs.get("feasibility") else ("quadratic" if np.any(Q) else "linear")}
    with small_sdp.one_blas_thread():
        for name, solve in (("small_sdp", ours), ("cvxopt", theirs)):
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                x, status, its, radius = solve()
                times.append(time.perf_counter() - t0)
            out[name] = {"median_s": statistics.median(times), "status": status, "iterations": its,
                         "objective": objective(x), "smallest_eig": smallest_eig(x), "certificate_radius": radius}
    out["ratio_cvxopt_over_small_sdp"] = out["cvxopt"]["median_s"] / out["small_sdp"]["median_s"]
    return out


def dense_backends(repeats: int, with_beam: bool) -> dict[str, Any]:
    """small_sdp against CVXOPT on the recorded dense problems of the shipped cases (module docstring)."""
    import statistics

    from synthesis.lpv import lpvsyn, wu1996

    cases = {"textbook": lambda: lpvsyn(wu1996.plant()),
             "textbook_quadratic": lambda: lpvsyn(wu1996.plant(), quadratic=True)}
    if with_beam:
        cases["beam_bounded_rate"] = lambda: run_case(1, "clarabel", False, DEFAULT_LOAD_RATE_N_PER_S, DesignParams())
    out: dict[str, Any] = {"repeats": repeats, "cases": {}}
    for name, run in cases.items():
        problems = [_compare_dense(a, k, repeats) for a, k in _record_dense_problems(run)]
        ours = sum(p["small_sdp"]["median_s"] for p in problems)
        theirs = sum(p["cvxopt"]["median_s"] for p in problems)
        rel = [abs(p["small_sdp"]["objective"] - p["cvxopt"]["objective"]) / max(1e-9, abs(p["cvxopt"]["objective"]))
               for p in problems if p["small_sdp"]["objective"] is not None and p["cvxopt"]["objective"] is not None]
        out["cases"][name] = {
            "n_problems": len(problems), "small_sdp_s": ours, "cvxopt_s": theirs,
            "ratio_cvxopt_over_small_sdp": theirs / ours if ours > 0 else float("nan"),
            "median_problem_ratio": statistics.median(p["ratio_cvxopt_over_small_sdp"] for p in problems)
            if problems else float("nan"),
            "largest_relative_objective_difference": max(rel) if rel else None,
            "statuses_agree": sum(p["small_sdp"]["status"] == p["cvxopt"]["status"] for p in problems),
            "problems": problems}
    return out


def dense(args) -> int:
    from rich.console import Console
    from rich.table import Table

    out = dense_backends(args.repeats, not args.skip_beam)
    Path(args.json).write_text(json.dumps({"dense_backends": out}, indent=2, default=float))
    t = Table(title=f"dense solvers side by side (sums of per-problem medians of {args.repeats} runs)")
    for col in ("case", "problems", "small_sdp s", "CVXOPT s", "CVXOPT / small_sdp", "median per problem",
                "max rel. objective diff", "same status"):
        t.add_column(col)
    for name, c in out["cases"].items():
        diff = c["largest_relative_objective_difference"]
        t.add_row(name, str(c["n_problems"]), f"{c['small_sdp_s']:.3f}", f"{c['cvxopt_s']:.3f}",
                  f"{c['ratio_cvxopt_over_small_sdp']:.2f}", f"{c['median_problem_ratio']:.2f}",
                  "-" if diff is None else f"{diff:.1e}", f"{c['statuses_agree']}/{c['n_problems']}")
    Console().print(t)
    return 0


def targets(args) -> int:
    from rich.console import Console
    from rich.table import Table

    con = Console(stderr=True)
    out: dict[str, Any] = {"targets_s": TARGETS_S, "goal_bounded_rate_synthesis_s": GOAL_BOUNDED_RATE_SYNTHESIS_S}
    if not args.skip_beam:
        con.print("[bold]beam: default bounded-rate synthesis and verify[/] ...")
        out["bounded_rate"] = run_case(1, "clarabel", False, DEFAULT_LOAD_RATE_N_PER_S, DesignParams())
        con.print(out["bounded_rate"])
        con.print("[bold]beam: the paper's arbitrary-rate route (reference)[/] ...")
        out["paper_route"] = run_case(1, "clarabel", False, None, DesignParams(model=ModelParams(design_model_fit=0)))
        con.print(out["paper_route"])
    con.print("[bold]textbook: Wu et al. 1996 through lpvsyn[/] ...")
    out["textbook"] = textbook_case()
    con.print(out["textbook"])
    rows = []
    if not args.skip_beam:
        br, pr = out["bounded_rate"], out["paper_route"]
        rows += [("bounded-rate synthesis", br.get("synth_s"), pr.get("synth_s"), TARGETS_S["bounded_rate_synthesis"]),
                 ("verify (full)", br.get("verify_s"), pr.get("verify_s"), TARGETS_S["verify"])]
    rows.append(("textbook lpvsyn (Wu 1996)", out["textbook"].get("seconds"), None, TARGETS_S["textbook_lpvsyn"]))
    out["met"] = {name: (v is not None and v < target) for name, v, _, target in rows}
    Path(args.json).write_text(json.dumps(out, indent=2, default=float))
    t = Table(title="synthesis benchmark: the speed targets (one process, side by side)")
    for col in ("what", "seconds", "paper's route s", "target s", "met"):
        t.add_column(col)
    for name, v, ref, target in rows:
        t.add_row(name, "-" if v is None else f"{v:.1f}", "-" if ref is None else f"{ref:.1f}", f"{target:g}",
                  str(v is not None and v < target))
    Console().print(t)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.synthesis_bench", description=__doc__.splitlines()[0])
    p.add_argument("--skip-beam", action="store_true", help="targets and --dense-backends: the textbook example only")
    p.add_argument("--dense-backends", action="store_true",
                   help="the dense interior-point solver beside CVXOPT on the shipped cases' dense problems")
    p.add_argument("--repeats", type=int, default=3, help="--dense-backends: runs per problem and solver (median)")
    p.add_argument("--quick", action="store_true", help="5 %% bisection tolerance, 20 verification loads")
    p.add_argument("--json", metavar="PATH", default="bench_synthesis.json", help="output JSON")
    p.add_argument("--cases", default=None, help=f"comma list of channels:solver, e.g. {DEFAULT_CASES} (the "
                                                 f"formulation comparison; without it, the speed targets of docs/lpv.md)")
    p.add_argument("--load-rate", type=parse_load_rate, default=None, metavar="N_PER_S|arbitrary",
                   help=f"bound on |dF_x/dt| of the synthesis (default 'arbitrary': the paper's formulation; "
                        f"{DEFAULT_LOAD_RATE_N_PER_S:g} is the shipped default controller's route, ~12x slower)")
    p.add_argument("--params", metavar="FILE.toml",
                   help="parameter file (default: the paper's projection for --load-rate arbitrary, else the shipped "
                        "defaults)")
    args = p.parse_args(argv)
    if args.dense_backends:
        if args.repeats < 1:
            print(f"--repeats: expected an integer >= 1, got {args.repeats}", file=sys.stderr)
            return 2
        return dense(args)
    if args.cases is None and args.load_rate is None and args.params is None and not args.quick:
        return targets(args)
    args.cases = args.cases or DEFAULT_CASES
    cases = []
    for item in args.cases.split(","):
        try:
            ch, solver = item.split(":")
            cases.append((int(ch), solver.strip()))
        except ValueError:
            print(f"bad case {item!r}: expected channels:solver, e.g. 1:clarabel", file=sys.stderr)
            return 2
        if cases[-1][0] not in (1, 2) or cases[-1][1] not in ("clarabel", "scs"):
            print(f"bad case {item!r}: channels 1 or 2, solver clarabel or scs", file=sys.stderr)
            return 2
    from rich.console import Console
    from rich.table import Table

    from synthesis.params import ParameterError, load_params

    try:
        design = load_params(args.params)
    except (ParameterError, OSError) as exc:
        print(f"--params: {exc}", file=sys.stderr)
        return 2
    if args.params is None and args.load_rate is None:  # the paper's problem: its projection, not our fit
        design = DesignParams(model=ModelParams(design_model_fit=0))
    con = Console(stderr=True)
    results = []
    for ch, solver in cases:
        con.print(f"[bold]case {ch} channel(s), {solver}[/] ...")
        results.append(run_case(ch, solver, args.quick, args.load_rate, design))
        con.print(results[-1])
    Path(args.json).write_text(json.dumps({"quick": args.quick, "load_rate_N_per_s": args.load_rate,
                                           "params": args.params, "cases": results}, indent=2, default=float))
    t = Table(title="synthesis benchmark")
    for col in ("case", "gamma", "bisection", "synth s", "verify s", "total s", "verified"):
        t.add_column(col)
    for r in results:
        fmt = lambda k, f="{:.4g}": f.format(r[k]) if k in r else "-"  # noqa: E731
        t.add_row(f"{r['n_channels']}ch {r['solver']}", fmt("gamma"), fmt("gamma_bisection"), fmt("synth_s", "{:.1f}"),
                  fmt("verify_s", "{:.1f}"), fmt("total_s", "{:.1f}"), str(r.get("verified", r.get("error", ""))))
    Console().print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
