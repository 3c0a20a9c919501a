"""``beamctl`` subcommands of the offline side: ``model`` (and the synthesis commands).

Each ``add_*`` function registers one subcommand on the ``beamctl`` parser (see
``hil/cli.py``); handlers import their machinery lazily and return an exit status.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any, Callable

from synthesis.params import DEFAULT_LOAD_RATE_N_PER_S

__all__ = ["add_subcommands", "parse_loads", "print_json", "UsageError", "VERIFY_EXTENSIONS"]

#: checks other packages add to ``beamctl verify``: ``(name, f)`` with ``f(artifact, design, loads_N) -> dict``
#: merged into the report; a ``"passed"`` key in it is taken out and and-ed into the report's ``passed``
#: (listed under ``checks_passed``). ``hil.commands`` registers the truth plant's check (stability against
#: the converged truth, disk margins); synthesis never imports hil, the CLI composes them
VERIFY_EXTENSIONS: list[tuple[str, Callable[..., dict]]] = []


def parse_loads(text: str) -> list[float]:
    """argparse type: comma-separated axial loads in N."""
    try:
        loads = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated loads in N, e.g. 337,2500,3000; got {text!r}")
    if not loads or any(not (F >= 0.0 and F < 1e7) for F in loads):
        raise argparse.ArgumentTypeError(f"expected loads in N in [0, 1e7), got {text!r}")
    return loads


def _finite_or_none(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    return obj


def print_json(obj: Any) -> None:
    """Print one JSON object on stdout; NaN and inf (not JSON) become null."""
    json.dump(_finite_or_none(obj), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def _add_model(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model", help="build the beam-column model; critical loads, resonances, Fig. 5",
                       description="Build the FE -> modal -> electrical -> LPV plant chain of the paper "
                                   "(section 3) and report critical loads and first resonance frequencies.")
    p.add_argument("--params", metavar="FILE.toml", help="parameter file (default: the shipped defaults, docs/model.md)")
    p.add_argument("--loads", type=parse_loads, default=[337.0, 2500.0, 3000.0], metavar="F1,F2,...",
                   help="axial loads in N for the resonance table (default 337,2500,3000)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--plot", metavar="DIR", help="write Fig. 5a and 5b as PNG into DIR")
    p.set_defaults(func=_cmd_model)


def _cmd_model(args: argparse.Namespace) -> int:
    from synthesis.model.report import PAPER_VALUES, model_report, write_model_figures
    from synthesis.params import load_params

    params = load_params(args.params).model
    report = model_report(params, args.loads)
    if args.plot:
        report["figures"] = [str(p) for p in write_model_figures(params, args.plot, args.loads)]
    if args.json:
        print_json(report)
        return 0
    from rich.console import Console
    from rich.table import Table

    con = Console()
    t = Table(title="beam-column model")
    t.add_column("quantity")
    t.add_column("modal model", justify="right")
    t.add_column("full FE", justify="right")
    t.add_column("paper", justify="right")
    cl = report["critical_load_N"]
    t.add_row("critical load F_x,cr (N)", f"{cl['modal']:.0f}", f"{cl['fe']:.0f}",
              f"{PAPER_VALUES['critical_load_N']:.0f}")
    for row in report["first_resonance_hz"]:
        fmt = lambda v: "buckled" if v is None else f"{v:.1f}"  # noqa: E731
        t.add_row(f"first resonance at {row['load_N']:.0f} N (Hz)", fmt(row["modal"]), fmt(row["fe"]),
                  "" if row["paper"] is None else f"{row['paper']:.0f}")
    con.print(t)
    con.print(f"plant order (2 channels): {report['plant_order']}   FE DOFs: {report['fe_dofs']}")
    for fig in report.get("figures", []):
        con.print(f"wrote {fig}")
    return 0




# --------------------------------------------------------------------------- synthesize / verify
def _progress():
    """A rich progress bar on stderr and a callback ``(message, fraction)`` feeding it."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    prog = Progress(TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(),
                    console=Console(stderr=True), transient=True)
    task = prog.add_task("starting", total=1.0)

    def update(msg: str, frac: float) -> None:
        prog.update(task, description=msg, completed=frac)

    return prog, update


def _add_synthesize(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synthesize", help="gain-scheduled H-inf synthesis (bounded load rate by default); writes the "
                                          "controller artifact",
                       description="Synthesise the gain-scheduled H-infinity controller (the paper's section 4) as "
                                   "LMIs in cvxpy, discretise it for f_s, and write one .npz artifact. Default: "
                                   f"|dF_x/dt| <= {DEFAULT_LOAD_RATE_N_PER_S:g} N/s, piecewise affine in F_x (~3 min); "
                                   "--load-rate arbitrary: the paper's polytopic design, one affine controller (~25 s).")
    p.add_argument("--params", metavar="FILE.toml", help="parameter file with a [weights] table (default: the shipped defaults)")
    p.add_argument("--out", metavar="PATH", default="controller.npz", help="artifact path (default controller.npz)")
    p.add_argument("--solver", choices=["clarabel", "scs"], default="clarabel", help="conic solver (default clarabel)")
    p.add_argument("--channels", type=int, choices=[1, 2], default=1,
                   help="1: synthesise one channel and assemble y/z (default); 2: the full 2x2 problem")
    p.add_argument("--load-rate", type=parse_load_rate, metavar="N_PER_S|arbitrary", default=DEFAULT_LOAD_RATE_N_PER_S,
                   help="bound on |dF_x/dt| in N/s: a load-dependent Lyapunov matrix, the controller scheduled "
                        f"piecewise-affinely on --rate-grid loads (default {DEFAULT_LOAD_RATE_N_PER_S:g} N/s, "
                        "the paper's step peaks at 5.5e4 N/s); 'arbitrary': one Lyapunov matrix for arbitrarily "
                        "fast loads and one affine controller (the paper's formulation)")
    p.add_argument("--rate-grid", type=int, default=None, metavar="N",
                   help="loads of the bounded-rate LMIs and knots of the schedule (default 7, >= 2)")
    p.add_argument("--reconstruction", choices=["spectral", "frobenius"], default="spectral",
                   help="bounded rate: the controller reconstruction minimises the largest ||A_K|| over the grid in "
                        "the spectral norm (default, ~14 s) or the Frobenius norm (~50 s; the shipped "
                        "controller_default.npz's route); docs/synthesis.md")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_synthesize)


def parse_load_rate(text: str) -> float | None:
    """``--load-rate``: a finite number > 0 (N/s), or ``arbitrary`` (None: the quadratic synthesis)."""
    if text.strip().lower() == "arbitrary":
        return None
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0 (N/s) or 'arbitrary', got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0 (N/s) or 'arbitrary', got {text!r}")
    return v


def _cmd_synthesize(args: argparse.Namespace) -> int:
    from pathlib import Path

    from synthesis.export import build_artifact
    from synthesis.gainsched import SynthesisError, SynthesisOptions, synthesize
    from synthesis.params import load_params

    design = load_params(args.params)
    out = Path(args.out)
    if out.exists() and out.is_dir():
        raise _cli_error(f"--out {str(out)!r} is a directory; give a file path ending in .npz")
    prog, update = _progress()
    try:
        with prog:
            if args.rate_grid is not None and args.load_rate is None:
                raise _cli_error("--rate-grid needs a bounded --load-rate (the arbitrary-rate synthesis has no "
                                 "load grid)")
            grid = SynthesisOptions.rate_grid if args.rate_grid is None else args.rate_grid
            if grid < 2:
                raise _cli_error(f"--rate-grid: expected >= 2 loads, got {grid}")
            options = SynthesisOptions(solver=args.solver, load_rate_N_per_s=args.load_rate, rate_grid=grid,
                                       reconstruction=args.reconstruction)
            result = synthesize(design, n_channels=args.channels, options=options, progress=update)
    except SynthesisError as exc:
        print(f"beamctl synthesize: synthesis failed: {exc}", file=sys.stderr)
        return 1
    art, _ = build_artifact(result, design, extra_meta={"params_file": args.params})
    path = art.save(out)
    summary = {"gamma": result.gamma, "gamma_bisection": result.gamma_bisection, "solver": result.solver,
               "status": result.status, "seconds": result.seconds["total"], "order": art.n_states,
               "order_per_channel": result.order, "artifact": str(path), "cond_I_minus_XY": result.cond_I_minus_XY,
               "u_limit_V": art.meta["u_limit_V"], "load_rate_N_per_s": args.load_rate,
               "segments": art.n_segments}
    if args.json:
        print_json(summary)
    else:
        print(f"gamma = {result.gamma:.4g} (bisection {result.gamma_bisection:.4g}, {result.solver}, "
              f"{result.status}), {art.n_states} controller states, {result.seconds['total']:.1f} s -> {path}")
    return 0


class UsageError(ValueError):
    """A user-facing error of a subcommand: ``beamctl`` prints it and exits with status 2."""


def _cli_error(msg: str) -> Exception:
    return UsageError(msg)


def _add_verify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("verify", help="check an artifact against the unreduced plant without trusting the LMIs",
                       description="Independent checks of a controller artifact: frozen H-inf norms on a load grid, "
                                   "continuous and discrete stability, the discrete weighted norm of the 5 kHz loop, "
                                   "LTI vertex bounds, the certificate of the artifact's kind (quadratic, eq. 51, or "
                                   "gridded rate-bounded, also on a dense grid), discretisation mismatch, controller "
                                   "poles, and disk margins against the emulator's truth plant. Exit 1 if a check fails.")
    p.add_argument("artifact", help="controller artifact (.npz)")
    p.add_argument("--params", metavar="FILE.toml", help="parameter file (default: the shipped defaults, docs/model.md)")
    p.add_argument("--loads", type=int, default=60, metavar="N", help="number of loads on the grid (default 60, >= 2)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="DIR", help="write Fig. 7 (fig7_disturbance_response.png) into DIR")
    p.add_argument("--quick", action="store_true",
                   help="skip the fresh analysis LMI of the certificate (173 of 184 s on the shipped bounded-rate "
                        "artifact); the recorded Lyapunov matrix is still re-checked by eigenvalues")
    p.set_defaults(func=_cmd_verify)


def _cmd_verify(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rt_core.artifact import ArtifactError, ControllerArtifact
    from synthesis.params import load_params
    from synthesis.verify import figure7, verify_artifact

    design = load_params(args.params)
    if args.loads < 2:
        raise _cli_error(f"--loads must be >= 2, got {args.loads}")
    try:
        art = ControllerArtifact.load(args.artifact)
    except (ArtifactError, OSError) as exc:
        raise _cli_error(f"cannot use artifact {args.artifact!r}: {exc}")
    prog, update = _progress()
    with prog:
        report = verify_artifact(art, design, n_loads=args.loads, analysis_lmi=not args.quick, progress=update)
        loads = [row["load_N"] for row in report["frozen_hinf"]]
        checks_passed = {"synthesis model": report["passed"]}
        for name, check in VERIFY_EXTENSIONS:
            update(f"{name}", 1.0)
            fragment = dict(check(art, design, loads))
            if "passed" in fragment:
                checks_passed[name] = bool(fragment.pop("passed"))
            report.update(fragment)
        report["checks_passed"] = checks_passed
        report["passed"] = all(checks_passed.values())
    if report["params_differing_from_artifact"]:
        print(f"warning: checked against parameters that differ from the artifact's recorded ones in "
              f"{', '.join(report['params_differing_from_artifact'])}; pass the artifact's --params file",
              file=sys.stderr)
    if args.plot:
        d = Path(args.plot)
        d.mkdir(parents=True, exist_ok=True)
        figure7(art, design, d / "fig7_disturbance_response.png")
        report["figures"] = [str(d / "fig7_disturbance_response.png")]
    if args.json:
        print_json(report)
    else:
        _print_verify_table(report)
    return 0 if report["passed"] else 1


def _print_verify_table(r: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"verification ({r['n_loads']} loads, {r['checked_as']})")
    t.add_column("check")
    t.add_column("value", justify="right")
    t.add_column("pass")
    ok = lambda b: "[green]yes[/]" if b else "[red]NO[/]"  # noqa: E731
    t.add_row("gamma (design)", f"{r['gamma']:.4g}", "")
    t.add_row("max frozen H-inf norm", f"{r['max_frozen_hinf']:.4g}", ok(r["max_frozen_hinf"] <= r["gamma"] * 1.001))
    t.add_row("stable, continuous", "", ok(r["stable_continuous"]))
    t.add_row("stable, discrete (ZOH + 1 sample)", f"rho = {r['discrete_spectral_radius_max']:.4f}",
              ok(r["stable_discrete"]))
    kind = r["certificate"].get("kind", "quadratic")
    label = "quadratic certificate (eq. 51)" if kind == "quadratic" else f"{kind} certificate (eq. 51 + dX/dt)"
    skipped = r["certificate"].get("analysis_lmi_status") == "skipped"
    t.add_row(label + (" (recorded X only, --quick)" if skipped else ""), f"at {r['certificate']['gamma']:.4g}",
              ok(r["certified"]))
    t.add_row("LTI vertex gammas (hinfsyn)", ", ".join(f"{g:.4g}" for g in r["lti_vertex_gamma"]), "")
    t.add_row("conservatism gamma / max LTI", f"{r['conservatism']:.3g}", "")
    t.add_row("max frozen H-inf norm, discrete (ZOH + delay)", f"{r['max_frozen_hinf_discrete']:.4g}",
              ok(r["discrete_certified"]))
    cert = r["certificate"]
    t.add_row("certificate for every load (the controller as the runtime evaluates it)",
              f"at {cert['level']:.4g}" if cert.get("every_load") else cert.get("interval_error", "not proven")
              if "interval_min_margin" not in cert else
              f"not proven: fails near {cert['interval_worst_load_N']:.0f} N", ok(cert.get("every_load", False)))
    if "dense_grid_residual" in cert:
        t.add_row(f"certificate between grid loads ({cert['dense_grid_points']} loads)",
                  f"{cert['dense_grid_residual']:.3g} at {cert['dense_grid_worst_load_N']:.0f} N", "")
    t.add_row(f"discretisation mismatch < {r['discretization_f_max_hz']:.0f} Hz (relative / loop-weighted)",
              f"{r['discretization_mismatch']:.3g} / {r['discretization_mismatch_loop']:.3g}", "")
    t.add_row("controller poles, max |s| / 2 pi", f"{r['controller_poles_max_hz']:.0f} Hz", "")
    t.add_row("controller itself, max real part", f"{r['controller_max_real_part_rad_s']:.4g} rad/s", "")
    if "disk_margin_min" in r:
        t.add_row("disk margin vs truth plant, min (gain, phase)",
                  f"{r['disk_margin_min']:.3g} ({r['disk_gain_margin_min_db']:.2f} dB, "
                  f"{r['disk_phase_margin_min_deg']:.1f} deg) at {r['disk_margin_min_load_N']:.0f} N, "
                  f"{r['disk_margin_min_f_hz']:.0f} Hz", "")
    if "truth" in r:
        tr = r["truth"]
        t.add_row(f"stable vs converged truth, 5 kHz ({tr['loads']} loads, {tr['n_modes']} dynamic modes)",
                  f"rho = {tr['radius_max']:.4f} at {tr['worst_load_N']:.0f} N, {tr['worst_f_hz']:.0f} Hz",
                  ok(tr["stable"]))
        t.add_row("truth converged (response; radius vs full FE)",
                  f"{tr['response_rel']:.2%}; {tr['radius_abs_diff_max']:.1e}" if tr["response_rel"] is not None
                  else f"{tr['radius_abs_diff_max']:.1e}", ok(tr["converged"]))
    t.add_row("passed", "", ok(r["passed"]))
    Console().print(t)


def _add_lpvsyn(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("lpvsyn", help="rate-bounded (or quadratic) LPV H-inf synthesis of a gridded plant file",
                       description="Synthesise an LPV controller for a gridded plant (.npz, docs/lpv.md): "
                                   "the smallest gamma of the gridded LMIs, then the controller at "
                                   "BACKOFF x gamma on the plant's grid.")
    p.add_argument("plant", metavar="PLANT.npz", help="gridded LPV plant file (docs/lpv.md)")
    p.add_argument("--quadratic", action="store_true",
                   help="one Lyapunov matrix, arbitrarily fast parameter (ignore the basis and the rate bound)")
    p.add_argument("--backoff", type=float, default=None, metavar="B",
                   help="design level B x gamma_min (>= 1; default 1.02, then 1.1 and 1.5 if the controller fails)")
    p.add_argument("--constant-R", action="store_true",
                   help="keep R constant: a controller that does not depend on the parameter's rate")
    p.add_argument("--confirm-min", action="store_true",
                   help="one more solve at gamma_min / 1.01 when the minimiser's answer is inaccurate (a check, "
                        "not needed for the controller's certified level)")
    p.add_argument("--solver", choices=["dense", "clarabel", "scs"], default="dense",
                   help="dense: the package's own interior-point method (default); clarabel, scs: through cvxpy")
    p.add_argument("--out", metavar="K.npz", help="write the controller file (docs/lpv.md)")
    p.add_argument("--json", action="store_true", help="print one JSON object (gamma, status, seconds, n_states, ...)")
    _add_cost_arguments(p)
    p.set_defaults(func=_cmd_lpvsyn)


def _cmd_lpvsyn(args: argparse.Namespace) -> int:
    from synthesis.gainsched import SynthesisError
    from synthesis.lpv import LPVError, lpvsyn
    from synthesis.lpv.cost import TimeLimitReached, synthesis_size, time_limit
    from synthesis.lpv.files import load_plant, save_controller
    from synthesis.lpv.syn import DEFAULT_BACKOFF

    if args.backoff is not None and not (math.isfinite(args.backoff) and args.backoff >= 1.0):
        raise _cli_error(f"--backoff: expected a number >= 1, got {args.backoff}")
    max_bytes, seconds = _cost_limits(args)
    try:
        plant = load_plant(args.plant)
        size = synthesis_size(plant, quadratic=args.quadratic, constant_R=args.constant_R).check(max_bytes)
    except LPVError as exc:
        raise _cli_error(str(exc)) from None
    kw = {} if args.backoff is None else {"backoff": args.backoff, "backoff_retry": ()}
    prog, update = _progress()
    try:
        with prog, time_limit(seconds):
            update(f"lpvsyn: {size.variables} variables, {size.blocks} LMI blocks", 0.0)
            res = lpvsyn(plant, quadratic=args.quadratic, constant_R=args.constant_R, solver=args.solver,
                         confirm_minimum=args.confirm_min, progress=update, **kw)
    except TimeLimitReached as exc:
        return _time_limit_reached("lpvsyn", exc, size, args.json, plant=args.plant, gamma=None)
    except (SynthesisError, LPVError) as exc:
        # "infeasible": the solver proved that no controller meets the LMIs (LPVInfeasible); "failed": none was found
        status = getattr(exc, "status", "failed")
        if args.json:
            out = {"plant": args.plant, "gamma": None, "status": status, "error": str(exc)}
            if status == "infeasible":
                out["certificate_radius"] = exc.certificate_radius
            print_json(out)
        elif status == "infeasible":
            print(f"lpvsyn: infeasible: {str(exc).removeprefix('lpvsyn: ')}. No controller can be certified with "
                  f"these LMIs: change the weights, the rate bounds or the Lyapunov basis (the quadratic problem "
                  f"is the most demanding)", file=sys.stderr)
        else:
            print(f"lpvsyn: {exc}", file=sys.stderr)
        return 1
    out = {"plant": args.plant, **res.summary(), "plant_summary": plant.summary(), "problem_size": size.summary()}
    if args.out:
        out["controller_file"] = str(save_controller(res, args.out, {"plant_file": str(args.plant)}))
    out.setdefault("default_backoff", DEFAULT_BACKOFF)
    if args.json:
        print_json(out)
    else:
        print(f"gamma = {res.gamma:.6g} (minimum {res.gamma_min:.6g}, frozen LTI bound {res.gamma_lti:.6g}, "
              f"back-off {res.backoff_used:g}); {res.n_states} controller states on {plant.n_points} grid points; "
              f"{res.status}; {res.seconds['total']:.1f} s" + (f"; written {out['controller_file']}" if args.out else ""))
    return 0


def _add_lpvnorm(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("lpvnorm", help="induced L2 gain bound of a gridded plant closed with an LPV controller",
                       description="Rate-bounded bounded-real-lemma analysis of lft(PLANT, K) on the plant's grid "
                                   "(P(rho) on the plant's basis), and the largest frozen H-inf norm there.")
    p.add_argument("plant", metavar="PLANT.npz")
    p.add_argument("controller", metavar="K.npz", help="controller file written by beamctl lpvsyn --out")
    p.add_argument("--quadratic", action="store_true", help="one constant P (arbitrary rate)")
    p.add_argument("--solver", choices=["dense", "clarabel", "scs"], default="dense",
                   help="dense: the package's own interior-point method (default); clarabel, scs: through cvxpy")
    p.add_argument("--between", choices=["grid", "affine"], default="grid",
                   help="what the plant is between its grid points: grid (unknown: certified at the points, the "
                        "default) or affine (e.g. A_0 + rho A_1 gridded: then proven for every rho, or where it fails)")
    p.add_argument("--json", action="store_true")
    _add_cost_arguments(p)
    p.set_defaults(func=_cmd_lpvnorm)


def _add_cost_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-memory-gib", type=float, default=None, metavar="GIB",
                   help="refuse (exit 2) a problem whose estimated size on the dense solver exceeds GIB "
                        "(default 4; the estimate is printed with --json as 'problem_size')")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="stop after S seconds of wall time (exit 3, status 'time_limit'); default: none")


def _cost_limits(args: argparse.Namespace) -> tuple[float, float | None]:
    """(memory budget in bytes, time limit in s) from the command line, checked."""
    from synthesis.lpv.cost import DEFAULT_MAX_BYTES

    gib = args.max_memory_gib
    if gib is not None and not (math.isfinite(gib) and gib > 0):
        raise _cli_error(f"--max-memory-gib: expected a number of GiB > 0, got {gib}")
    t = args.time_limit
    if t is not None and not (math.isfinite(t) and t > 0):
        raise _cli_error(f"--time-limit: expected a number of seconds > 0, got {t}")
    return (DEFAULT_MAX_BYTES if gib is None else gib * 2 ** 30), t


def _time_limit_reached(cmd: str, exc: Exception, size, as_json: bool, **extra) -> int:
    if as_json:
        print_json({**extra, "status": "time_limit", "error": str(exc), "problem_size": size.summary()})
    else:
        print(f"{cmd}: {exc} (estimated ~{size.seconds_estimate:.0f} s on one core for this size; "
              f"raise --time-limit or reduce the problem)", file=sys.stderr)
    return 3


def _cmd_lpvnorm(args: argparse.Namespace) -> int:
    from synthesis.lpv import LPVError, lpvnorm
    from synthesis.lpv.cost import TimeLimitReached, analysis_size, time_limit
    from synthesis.lpv.files import load_controller, load_plant

    max_bytes, seconds = _cost_limits(args)
    try:
        plant = load_plant(args.plant)
        K, gamma_design, _ = load_controller(args.controller)
        size = analysis_size(plant, K.n_states, quadratic=args.quadratic).check(max_bytes)
    except LPVError as exc:
        raise _cli_error(str(exc)) from None
    prog, update = _progress()
    try:
        with prog, time_limit(seconds):
            update(f"lpvnorm: {size.variables} variables, {size.blocks} LMI blocks", 0.0)
            res = lpvnorm(plant, K, quadratic=args.quadratic, solver=args.solver, progress=update,
                          between=args.between)
    except TimeLimitReached as exc:
        return _time_limit_reached("lpvnorm", exc, size, args.json, plant=args.plant, controller=args.controller,
                                   gamma=None)
    except LPVError as exc:
        raise _cli_error(str(exc)) from None
    out = {"plant": args.plant, "controller": args.controller, **res.summary(), "gamma_design": gamma_design,
           "n_states_controller": K.n_states, "problem_size": size.summary()}
    if args.json:
        print_json(out)
    elif res.status == "infeasible":
        print(f"lpvnorm: infeasible: the analysis LMIs have no solution (the solver returned a certificate of "
              f"infeasibility), so this closed loop has no bound of this form; largest frozen H-inf norm "
              f"{res.max_frozen_hinf:.6g}; {res.seconds['total']:.1f} s", file=sys.stderr)
    else:
        print(f"lpvnorm = {res.gamma:.6g} ({res.status}; certified {res.certified}); largest frozen H-inf norm "
              f"{res.max_frozen_hinf:.6g}; design gamma {gamma_design:.6g}; {res.seconds['total']:.1f} s")
    return 0 if res.certified else 1


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """Register the offline subcommands."""
    _add_model(sub)
    _add_synthesize(sub)
    _add_verify(sub)
    _add_lpvsyn(sub)
    _add_lpvnorm(sub)
