"""``beamctl`` subcommands of the offline side: ``model`` (and the synthesis commands).

Each ``add_*`` function registers one subcommand on the ``beamctl`` parser (see
``hil/cli.py``); handlers import their machinery lazily and return an exit status.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

__all__ = ["add_subcommands", "parse_loads", "print_json"]


def parse_loads(text: str) -> list[float]:
    """argparse type: comma-separated axial loads in N."""
    try:
        loads = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated loads in N, e.g. 337,2500,3000; got {text!r}")
    if not loads or any(not (F >= 0.0 and F < 1e7) for F in loads):
        raise argparse.ArgumentTypeError(f"expected loads in N in [0, 1e7), got {text!r}")
    return loads


def print_json(obj: Any) -> None:
    """Print one JSON object on stdout (NaN is not JSON: refuse it)."""
    json.dump(obj, sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def _add_model(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model", help="build the beam-column model; critical loads, resonances, Fig. 5",
                       description="Build the FE -> modal -> electrical -> LPV plant chain of the paper "
                                   "(section 3) and report critical loads and first resonance frequencies.")
    p.add_argument("--params", metavar="FILE.toml", help="parameter file (default: the paper's values)")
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


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """Register the offline subcommands."""
    _add_model(sub)
