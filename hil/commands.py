"""``beamctl`` subcommands of the HIL side: ``emulator``, ``calibrate``, ``run``, ``demo``.

Handlers import their machinery lazily and return an exit status; user errors are raised as
``hil.cli.CLIError`` (or ``ParameterError``), printed with exit status 2.
"""

from __future__ import annotations

import argparse
import json
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from synthesis.commands import print_json

__all__ = ["add_subcommands"]


def _user_errors(fn):
    """Turn the hil packages' own ValueErrors (bad profile, bad recording) into CLIError."""
    def wrapped(args: argparse.Namespace) -> int:
        from hil.cli import CLIError
        from hil.profiles import ProfileError
        from hil.recording import RecordingError

        try:
            return fn(args)
        except (ProfileError, RecordingError, FileNotFoundError) as exc:
            raise CLIError(str(exc)) from exc
    return wrapped


def _add_emulator(sub: argparse._SubParsersAction) -> None:
    from hil.emulator import add_emulator_arguments

    p = sub.add_parser("emulator", help="the plant emulator as its own process (binds a ZeroMQ PAIR socket)",
                       description="Serve the truth plant over the rt_core frame protocol: lock-step (one sample per "
                                   "actuator frame) or real time (own 5 kHz clock). Prints JSON lines on stdout.")
    add_emulator_arguments(p)
    p.set_defaults(func=_user_errors(_cmd_emulator))


def _cmd_emulator(args: argparse.Namespace) -> int:
    from hil.emulator import emulator_main

    return emulator_main(args)


def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="compute the imperfection moments from the paper's passive data",
                       description="Calibrate M_0 and e of d = (M_0 + e F_x) to the paper's passive data (ramp: 0.5 mm "
                                   "at 3325 N; step: 0.039 mm at 1500 N, 0.067 mm at 2050 N) from the truth model's "
                                   "static response.")
    p.add_argument("--plant-params", metavar="FILE.toml", help="plant parameters (default: the shipped ones)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_calibrate)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from hil.calibration import calibrate
    from hil.truth import build_truth_model, load_plant_config

    cal = calibrate(build_truth_model(load_plant_config(args.plant_params)))
    if args.json:
        print_json(cal.to_dict())
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"imperfection d = (M_0 + e F_x) at {cal.direction_deg:g} deg from +y")
    for c in ("target", "F_x (N)", "paper (mm)", "model (mm)", "rel. error"):
        t.add_column(c, justify="right" if c != "target" else "left")
    for name, F, tgt, mod, err in cal.targets:
        t.add_row(name, f"{F:.0f}", f"{tgt:.3f}", f"{mod:.4f}", f"{100 * err:+.1f} %")
    con = Console()
    con.print(t)
    con.print(f"M_0 = {cal.M_0_Nmm:.1f} N mm, e = {cal.e_mm:.4f} mm")
    return 0


def _common_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", metavar="ARTIFACT.npz", type=Path,
                   help="controller artifact (default: rt_core/data/controller_default.npz)")
    p.add_argument("--plant-params", metavar="FILE.toml", type=Path, help="plant parameters of the emulator")
    p.add_argument("--out", metavar="DIR", type=Path, help="output folder (default: ./beamctl-runs/<timestamp>)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--seed", type=int, help="noise seed (default: plant.seed)")


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="the paper's ramp or step experiment as a HIL emulation run",
                       description="Run the ramp (337 N at 20 N/s until |q| > 0.5 mm, sustained saturation or "
                                   "F_x,max) or the step experiment against the emulator; HDF5 per run, figures, "
                                   "summary.json.")
    p.add_argument("experiment", choices=("ramp", "step"))
    p.add_argument("--mode", choices=("passive", "active", "both"), default="both")
    p.add_argument("--transport", choices=("inproc", "ipc", "tcp", "cosim"), default="ipc",
                   help="how plant and controller meet: ZeroMQ lock-step over inproc/ipc/tcp (the emulator in its "
                        "own process for ipc/tcp), or cosim: both in one compiled in-process loop, the same rows "
                        "20-50x faster (docs/hil.md)")
    p.add_argument("--realtime", action="store_true", help="emulator on its own 5 kHz clock instead of lock-step")
    p.add_argument("--duration", type=float, metavar="S", help=argparse.SUPPRESS)  # shorter runs (tests)
    _common_run_args(p)
    p.set_defaults(func=_user_errors(_cmd_run))


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the main job: ramp and step, passive and active, against the emulator",
                       description="The paper's section 5 on the defaults: the shipped controller, ramp and step, "
                                   "passive and active, lock-step over ipc with the emulator in its own process; "
                                   "HDF5, figures and a comparison table in ./beamctl-runs/<timestamp>/.")
    _common_run_args(p)
    p.set_defaults(func=_user_errors(_cmd_demo))


def _out_dir(args: argparse.Namespace, suffix: str = "") -> Path:
    if args.out is not None:
        return args.out
    return Path("beamctl-runs") / (datetime.now().strftime("%Y%m%d-%H%M%S") + suffix)


def _check_controller(args: argparse.Namespace, modes: list[str]) -> None:
    """Refuse an unusable controller before the first run (not after the passive one)."""
    from hil.experiments import check_controller

    if "active" in modes:
        check_controller(args.controller)


def _execute(args: argparse.Namespace, plan: list[tuple[str, str]], out: Path, transport: str, realtime: bool,
             duration: float | None) -> dict[str, Any]:
    """Run the plan with progress bars; write figures and summary.json; return the summary."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from hil.experiments import RunSpec, run_one, summarise
    from hil.figures import write_figures
    from hil.profiles import RAMP_F0_N
    from hil.truth import load_plant_config

    F_max = load_plant_config(args.plant_params).model.F_x_max
    con = Console(stderr=True)
    outcomes = []
    t0 = time.monotonic()
    with Progress(TextColumn("{task.description:<14}"), BarColumn(), TextColumn("{task.fields[info]}"),
                  TimeElapsedColumn(), console=con, transient=False) as prog:
        tasks = {}
        for exp, mode in plan:
            total = (F_max - RAMP_F0_N) if exp == "ramp" else (duration or 2.5)
            tasks[(exp, mode)] = prog.add_task(f"{exp} {mode}", total=total, info="waiting")
        for exp, mode in plan:
            tid = tasks[(exp, mode)]

            def cb(msg: dict, tid=tid, exp=exp) -> None:
                if "t_s" not in msg:
                    return
                done = msg["F_x_N"] - RAMP_F0_N if exp == "ramp" else msg["t_s"]
                prog.update(tid, completed=done, info=f"F_x {msg['F_x_N']:7.1f} N  |q| {msg['q_mm']:.4f} mm")

            spec = RunSpec(experiment=exp, mode=mode, out=out, transport=transport, realtime=realtime,
                           controller=args.controller, plant_params=args.plant_params, seed=args.seed,
                           duration_s=duration)
            prog.update(tid, info="starting")
            o = run_one(spec, cb)
            outcomes.append(o)
            prog.update(tid, info=f"{o.emulator.get('reason', '?')} after {o.wall_s:.0f} s")
    summary = summarise(outcomes)
    summary["wall_time_s"] = time.monotonic() - t0
    files = {o.spec.name: o.path for o in outcomes}
    summary["figures"] = [str(p) for p in write_figures(files, out)]
    summary["out"] = str(out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
    return summary


def _fmt(v: Any, f: str = "{:.0f}") -> str:
    return "-" if v is None else f.format(v)


def print_summary(summary: dict[str, Any]) -> None:
    """The comparison table (emulation beside the paper)."""
    from rich.console import Console
    from rich.table import Table

    P = summary["paper"]
    t = Table(title="HIL emulation against the paper (section 5)")
    t.add_column("quantity")
    t.add_column("emulation", justify="right")
    t.add_column("paper", justify="right")
    if "F_x_p_N" in summary:
        t.add_row("ramp: passive F_x,p at |q| = 0.5 mm (N)", _fmt(summary["F_x_p_N"]), _fmt(P["F_x_p_N"]))
        t.add_row(f"ramp: active F_x,a (N) [{summary.get('F_x_a_stop_reason') or '-'}]", _fmt(summary["F_x_a_N"]),
                  _fmt(P["F_x_a_N"]))
        t.add_row("ramp: F_x,a / F_x,p", _fmt(summary["ratio"], "{:.3f}"), _fmt(P["ratio"], "{:.2f}"))
        t.add_row("ramp: passive deflection direction (deg from +y)", _fmt(summary["buckling_direction_deg"], "{:.1f}"),
                  _fmt(P["buckling_direction_deg"]))
    if "table2" in summary:
        for m in ("passive", "active"):
            v = summary["table2"][m]
            for i, label in enumerate(("t <= t_step", "t ~ 0.3 s (peak)", "t > 1.5 s")):
                t.add_row(f"step: {m} q_1,y {label} (mm)", _fmt(v[i] if v else None, "{:.4f}"),
                          f"{P['table2'][m][i]:.3f}")
        t.add_row("step: active peak / passive peak", _fmt(summary["table2"]["peak_ratio_active_over_passive"], "{:.3f}"),
                  f"{summary['table2']['paper_peak_ratio']:.3f}")
    con = Console()
    con.print(t)
    for name, run in summary["runs"].items():
        lc = run.get("linear_closed_loop")
        if lc:
            inside = [r for r in lc if r.get("in_design_range", True)]
            beyond = [r for r in lc if not r.get("in_design_range", True)]
            if inside:
                worst = max(inside, key=lambda r: r["radius"])
                verdict = "stable" if worst["radius"] < 1.0 else f"UNSTABLE (dominant {worst['frequency_hz']:.0f} Hz)"
                con.print(f"{name}: linear closed loop with the truth plant over the controller's range, largest "
                          f"spectral radius {worst['radius']:.4f} at {worst['F_x_N']:.0f} N: {verdict}")
            for r in beyond:
                state = "stable" if r["radius"] < 1.0 else "unstable"
                con.print(f"{name}: at {r['F_x_N']:.0f} N, beyond the controller's range (the runtime clamps F_x): "
                          f"spectral radius {r['radius']:.4f}, {state}")
    if "wall_time_s" in summary:
        con.print(f"wall time {summary['wall_time_s']:.0f} s; output in {summary['out']}")


def _cmd_run(args: argparse.Namespace) -> int:
    from hil.cli import CLIError

    if args.transport == "cosim" and args.realtime:
        raise CLIError("--transport cosim is a simulation (it runs as fast as it can); --realtime needs --transport "
                       "inproc, ipc or tcp")
    modes = ["passive", "active"] if args.mode == "both" else [args.mode]
    _check_controller(args, modes)
    out = _out_dir(args, f"-{args.experiment}")
    summary = _execute(args, [(args.experiment, m) for m in modes], out, args.transport, args.realtime, args.duration)
    if args.json:
        print_json(summary)
    else:
        print_summary(summary)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    _check_controller(args, ["active"])
    out = _out_dir(args)
    plan = [("ramp", "passive"), ("ramp", "active"), ("step", "passive"), ("step", "active")]
    summary = _execute(args, plan, out, "ipc", False, None)
    if args.json:
        print_json(summary)
    else:
        print_summary(summary)
    return 0


#: the name of the truth plant's check in ``beamctl verify`` (its ``checks_passed``)
TRUTH_CHECK_NAME = "converged truth plant: stability and disk margins"


def _truth_margins(art, design, loads_N) -> dict:
    from hil.margins import truth_margins_check

    return truth_margins_check(art, design, loads_N)


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """Register the HIL subcommands, and the truth plant's disk margins as a ``beamctl verify`` check."""
    from synthesis import commands as offline

    if not any(name == TRUTH_CHECK_NAME for name, _ in offline.VERIFY_EXTENSIONS):
        offline.VERIFY_EXTENSIONS.append((TRUTH_CHECK_NAME, _truth_margins))
    _add_emulator(sub)
    _add_calibrate(sub)
    _add_run(sub)
    _add_demo(sub)
    from hil.campaign.command import add_subcommand as _add_campaign

    _add_campaign(sub)
